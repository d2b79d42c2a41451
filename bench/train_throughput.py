"""Training throughput of both stages at a preset, on the run's real data (a benchmark, not a test).

    python bench/train_throughput.py [--env hopper] [--preset cpu] [--steps 300] [--threads 1]
    python bench/train_throughput.py --profile          # + the top operators of each stage
    python bench/train_throughput.py --no-bf16 --out bench/results/train_throughput_fp32.json

Runs ``train.fit`` itself (the real loop: sampling, forward, backward, clipping, AdamW, the
periodic logs and validation) for ``--steps`` steps per stage and times each stage, then
reports per stage: steps/s and chunks/s, the model FLOPs of one step (``torch.utils.
flop_counter``: matmuls and attention, counted as the difference between a 10-step and a
5-step run, so that one-time work cancels), the achieved GFLOP/s, and a plain
2048x128x384 matmul's GFLOP/s on the same threads for scale, and the stage's time at the
preset's full steps (per-step x steps + the first steps). The first ``--warm`` steps
(``torch.compile`` compiles in the first one) are timed apart. Stage 2 encodes only the
chunks it has not drawn before (``train.CodeTable``); a short run draws few repeats, while
about half of the preset's 6000 x 256 draws from Hopper's 1M chunks are repeats, so its
projection is pessimistic.

Measure a change before / after back to back on the same machine: check the old commit out
into a worktree and run this file from there (``--repo``). The script only calls functions
that older commits have too.
"""

import contextlib
import json
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro
from torch.utils.flop_counter import FlopCounterMode


@dataclass
class ThroughputConfig:
    env: str = "hopper"
    preset: str = "cpu"
    steps: int = 300
    """Timed steps per stage (the rate is steady after a few)."""
    threads: int = 1
    profile: bool = False
    """Also profile 20 steps of each stage and print the top operators (self CPU time)."""
    warm: int = 20
    """Steps run before the timed ones (compiling, first allocations), timed apart."""
    compile: bool = True
    """torch.compile the losses (``train.py``'s default; ``--no-compile``: eager)."""
    bf16: bool = True
    """Train under bf16 autocast where bf16 is native (``config.native_bf16``), as
    ``train.py``'s presets do; fp32 on a CPU that would emulate it; ``--no-bf16``: fp32."""
    repo: str = ""
    """Measure the code of this checkout instead (e.g. a worktree of an older commit)."""
    out: str = "bench/results/train_throughput.json"
    data_dir: str = "data"


def matmul_gflops(repeats: int = 200, dtype=torch.float32) -> float:
    a, b = torch.randn(2048, 128, dtype=dtype), torch.randn(128, 384, dtype=dtype)
    a @ b
    t0 = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * 2048 * 128 * 384 * repeats / (time.perf_counter() - t0) / 1e9


def run_fit(train, cfg, episodes, steps, wrap=None, warm: int = 0):
    """``train.fit`` with ``steps`` per stage in a temporary run folder; ``wrap(name)``
    gives a context manager to run each stage in. -> {stage: seconds after the first
    ``warm`` steps}, {stage: seconds of those first steps (compiling, first allocations)}."""
    seconds, first, real_stage = {}, {}, train.train_stage

    def timed_stage(*a, **k):
        # train_stage([job,] name, model, step_fn, ...): older commits have no job first
        at = next(i for i, x in enumerate(a) if isinstance(x, str))
        name, a, calls, step_fn = a[at], list(a), [0], a[at + 2]

        def counted(*sa, **sk):
            if calls[0] == warm:
                first[name] = time.perf_counter() - t0
            calls[0] += 1
            return step_fn(*sa, **sk)

        a[at + 2] = counted
        with wrap(name) if wrap else contextlib.nullcontext():
            t0 = time.perf_counter()
            real_stage(*a, **k)
            seconds[name] = time.perf_counter() - t0 - first.get(name, 0.0)

    cfg.stage1.steps = cfg.stage2.steps = steps
    cfg.stage1.warmup = cfg.stage2.warmup = min(cfg.stage1.warmup, steps)
    train.train_stage = timed_stage
    try:
        with tempfile.TemporaryDirectory() as d:
            cfg.run_dir = d
            train.fit(cfg, episodes)
    finally:
        train.train_stage = real_stage
    return seconds, first


def main(args: ThroughputConfig):
    root = Path(args.repo).resolve() if args.repo else Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root))
    import config
    import train

    if hasattr(config, "setup_process"):
        config.setup_process(args.threads)
    else:  # a commit from before config.keep_freed_memory: for a fair comparison run it with
        # MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=1073741824 (glibc's switches)
        torch.set_num_threads(args.threads)
    base = config.preset_config(args.preset, args.env)
    bf16 = args.bf16 and getattr(base, "bf16", False)  # (older commits: fp32 only)
    base.data_dir = str(Path(args.data_dir).resolve())
    episodes = config.load_episodes(base)

    def fresh(compile=args.compile):
        cfg = config.preset_config(args.preset, args.env)
        cfg.data_dir, cfg.ckpt_every = base.data_dir, 10**9
        # (an older commit's config has neither field: it trains fp32, eagerly)
        cfg.bf16, cfg.compile = bf16, compile
        return cfg

    # FLOPs per step: a 10-step minus a 5-step run, per stage
    totals = {}
    for n in (5, 10):
        counters = {}

        def wrap(name):
            counters[name] = FlopCounterMode(display=False)
            return counters[name]

        run_fit(train, fresh(compile=False), episodes, n, wrap)  # the same math, counted eagerly
        totals[n] = {name: fc.get_total_flops() for name, fc in counters.items()}
    flops = {k: (totals[10][k] - totals[5][k]) / 5 for k in totals[10]}

    mm = matmul_gflops()
    seconds, first = run_fit(train, fresh(), episodes, args.steps + args.warm, warm=args.warm)
    mm = (mm + matmul_gflops()) / 2
    # what AMX gives a bf16 matmul (none where bf16 is emulated: 200 of them take 13 s there)
    mm16 = matmul_gflops(dtype=torch.bfloat16) if bf16 else None
    full = fresh()
    rows = {}
    for name, s_cfg in (("rqvae", full.stage1), ("prior", full.stage2)):
        per_step = seconds[name] / args.steps
        rows[name] = {
            "steps_per_s": 1 / per_step,
            "chunks_per_s": s_cfg.batch_size / per_step,
            "gflop_per_step": flops[name] / 1e9,
            "achieved_gflops": flops[name] / 1e9 / per_step,
            "first_steps_s": first[name],
            "projected_stage_min": (s_cfg.steps * per_step + first[name]) / 60,
            "preset_steps": s_cfg.steps,
        }
    result = {"repo": str(root), "env": args.env, "preset": args.preset, "bf16": bf16,
              "compile": args.compile, "warm": args.warm,
              "threads": args.threads, "steps": args.steps, "matmul_gflops": mm,
              "matmul_gflops_bf16": mm16,
              "stages": rows}  # fmt: skip
    try:
        import subprocess

        result["commit"] = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        ).stdout.strip()
    except OSError:
        pass
    print(
        f"{root} ({result.get('commit', '?')}), {args.env} {args.preset}, "
        f"{args.threads} thread(s){', bf16 autocast' if bf16 else ''}"
        f"{', compiled' if args.compile else ''}; plain 2048x128x384 "
        f"matmul {mm:.0f} GFLOP/s" + (f" (bf16: {mm16:.0f})" if mm16 else "")
    )
    print(f"| stage | steps/s | chunks/s | GFLOP/step | GFLOP/s | first {args.warm} steps (s) | "
          "stage at preset steps (min) |\n|---|---|---|---|---|---|---|")  # fmt: skip
    for name, r in rows.items():
        print(
            f"| {name} | {r['steps_per_s']:.2f} | {r['chunks_per_s']:.0f} | "
            f"{r['gflop_per_step']:.2f} | {r['achieved_gflops']:.1f} | {r['first_steps_s']:.1f} | "
            f"{r['projected_stage_min']:.1f} ({r['preset_steps']} steps) |"
        )
    if args.profile:
        result["profile"] = profile(train, fresh, episodes)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))


def profile(train, fresh, episodes, steps: int = 20, top: int = 12) -> dict:
    """The top operators by self CPU time over ``steps`` steps of each stage (eager, so that
    the operators have their names; ``--compile`` fuses the small ones)."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    profs = {}

    def wrap(name):
        profs[name] = torch_profile(activities=[ProfilerActivity.CPU])
        return profs[name]

    run_fit(train, fresh(compile=False), episodes, steps, wrap)  # eager: op names
    out = {}
    for name, p in profs.items():
        events = sorted(p.key_averages(), key=lambda e: -e.self_cpu_time_total)
        total = sum(e.self_cpu_time_total for e in events)
        out[name] = [{"op": e.key, "ms_per_step": e.self_cpu_time_total / 1e3 / steps,
                      "share": e.self_cpu_time_total / total} for e in events[:top]]  # fmt: skip
        print(f"\n{name}: top operators, self CPU time per step ({steps} steps, profiled)")
        print("| operator | ms/step | share |\n|---|---|---|")
        for r in out[name]:
            print(f"| `{r['op']}` | {r['ms_per_step']:.1f} | {100 * r['share']:.0f} % |")
    return out


if __name__ == "__main__":
    main(tyro.cli(ThroughputConfig))
