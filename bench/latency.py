"""Decision latency of the planner (Sec. 4.3, "Decision Time vs Context Length").

    python bench/latency.py [--repeats 5] [--out bench/results] [--profile]
    python bench/latency.py --cell-only --repeats 30 --threads 1 [--width 16] [--compile [--bf16]]
    python bench/latency.py --cell-only --repeats 60 --threads 1 --checkpoint runs/<run>
    python bench/latency.py --cell-only --repeats 60 --threads 1 --setting leaf_value=current

Randomly initialized real models on the ``cpu`` preset (Hopper sizes), the paper's search
(N 4, B 4, kappa 50 %, 100 iterations). Measures seconds per decision against context length
C in {1, 3, 6, 12} and tree depth H in {1, 2, 3} for 16 and 32 root candidates, and decisions
per second with R = 1 and R = 20 roots planned in one batched call, with the split between
tree construction (model calls) and search (compiled loops), and at C = 6, M = 16, H = 3 the
time in each ``PlannerModel`` call (``breakdown_ms``). Writes latency.json and latency.png
(``latency_w<width>.*`` with ``--width``; ``--cell-only``: that cell alone, each of its single
decisions in order, their median and minimum, ``latency[_w<width>]_cell.json``; with
``--compile`` the planner's model calls run as ``torch.compile`` graphs, ``_compiled`` /
``_compiled_bf16`` in the name, and the decisions are checked against the eager planner's).
``--checkpoint``: that cell for a trained run instead, its own planner settings, each
decision at another node of its validation episodes (``latency_<run>_cell.json``): a trained
prior repeats stacks, so its trees have fewer live nodes than a random model's.
"""

import collections
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.utils._pytree as pytree
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import config  # noqa: E402
import data  # noqa: E402
import evaluate  # noqa: E402
import mcts  # noqa: E402
import prior  # noqa: E402
import rqvae  # noqa: E402


def models(context_len: int, width: int = 0):
    """The ``cpu`` preset's RQ-VAE and prior at Hopper's sizes, randomly initialized; ``width``
    > 0 replaces both models' width (and the code size) and keeps every other size: the same
    operators on smaller matrices, to tell the per-operator cost from the arithmetic."""
    torch.manual_seed(0)
    rq_kw, pr_kw = dict(rqvae.RQVAE_PRESETS["cpu"]), dict(prior.PRIOR_PRESETS["cpu"])
    if width:
        rq_kw.update(width=width, code_dim=width)
        pr_kw.update(width=width)
    rq_cfg = rqvae.RQVAEConfig(obs_dim=11, act_dim=3, context_len=context_len, **rq_kw)
    pr_cfg = prior.PriorConfig(
        obs_dim=11, codebook_size=rq_cfg.codebook_size, depth=1, context_len=context_len, **pr_kw
    )
    return prior.planner_model(rqvae.RQVAE(rq_cfg), prior.build(pr_cfg))


def roots(R: int, c: int):
    """R random decision nodes of context length c -> obs, ctx, pad, one generator each."""
    obs, ctx = torch.randn(R, 11), torch.randint(512, (R, c, 1))
    pad = torch.zeros(R, c, dtype=torch.bool)
    return obs, ctx, pad, [torch.Generator().manual_seed(i) for i in range(R)]


def run_roots(run: config.Run, n: int) -> list[tuple]:
    """n decision nodes (R = 1 each: obs, ctx, pad, generator, seen) of a trained run: the
    current observations and context codes of chunks of its validation episodes."""
    cfg, model = run.cfg, run.model
    _, val = data.split_episodes(config.load_episodes(cfg), cfg.val_frac, cfg.seed)
    sampler = data.ChunkSampler(val, cfg.macro_len, cfg.context_len, cfg.gamma, run.norm,
                                cfg.absorbing)  # fmt: skip
    ch = sampler.chunk_of(sampler.sample_index(n, np.random.default_rng(0)))
    c, lay = cfg.context_len, cfg.rqvae.layout
    with torch.no_grad():
        codes = model.rq.encode(ch.tokens[:, :c], ch.pad[:, :c])
    tokens = run.norm.unnormalize(ch.tokens)
    seen = None
    if model.prior.cfg.reads_seen:
        seen = data.seen_features(lay, tokens[:, :c], ch.rewards[:, :c], ch.step_obs[:, :c])
    return [(tokens[i : i + 1, c, lay.obs], codes[i : i + 1], ch.pad[i : i + 1, :c],
             [torch.Generator().manual_seed(i)], None if seen is None else seen[i : i + 1])
            for i in range(n)]  # fmt: skip


def time_decision(model, cfg, R, c, repeats):
    """-> (seconds per ``mcts.plan`` call, of which building the tree, and searching it)."""
    obs, ctx, pad, gens = roots(R, c)
    mcts.plan(model, obs, ctx, pad, cfg, gens)  # warm-up (and numba's compile, once)
    total = build = search = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        mcts.plan(model, obs, ctx, pad, cfg, gens)
        t1 = time.perf_counter()
        tree = mcts.build_tree(model, obs, ctx, pad, cfg, gens)
        t2 = time.perf_counter()
        mcts.search(tree, cfg)
        t3 = time.perf_counter()
        total, build, search = total + t1 - t0, build + t2 - t1, search + t3 - t2
    return total / repeats, build / repeats, search / repeats


def in_turns(deciders, repeats: int) -> list[list[float]]:
    """Seconds of each of ``repeats`` calls ``decide(i)`` per decider, after two warm-ups each,
    in order; the deciders take turns call by call (who goes first alternates), so that a
    shared machine's phases of speed, which the series shows and a mean hides, fall on all of
    them alike and their per-call differences are paired."""
    for decide in deciders:
        for _ in range(2):
            decide(0)
    times = [[] for _ in deciders]
    for i in range(repeats):
        for j in range(len(deciders))[:: 1 if i % 2 == 0 else -1]:
            t = time.perf_counter()
            deciders[j](i)
            times[j].append(time.perf_counter() - t)
    return times


def single_decisions(models_, cfg, c, repeats, nodes=None, own=None) -> list[list[float]]:
    """Seconds of each of ``repeats`` single decisions (R = 1) per planner model, the models
    in turns (``in_turns``). ``nodes``: the roots to decide at, one after the other
    (``run_roots``); None: one random. ``own``: a (planner cfg, nodes) per model instead
    (trained runs, each at its own nodes)."""
    nodes = nodes or [(*roots(1, c), None)]
    own = own or [(cfg, nodes)] * len(models_)

    def decider(model, cfg_j, nodes_j):
        def decide(i):
            obs, ctx, pad, gens, seen = nodes_j[i % len(nodes_j)]
            mcts.plan(model, obs, ctx, pad, cfg_j, gens, seen)

        return decide

    return in_turns([decider(m, *o) for m, o in zip(models_, own)], repeats)


def same_decisions(eager, other, cfg, c, n: int, nodes=None) -> float:
    """Share of n decisions (R = 1, each root its own random context and stream, or the
    ``nodes`` of ``run_roots``) in which two planners of the same models choose the same
    root stack."""
    same = 0
    for i in range(n):
        torch.manual_seed(1000 + i)
        obs, ctx, pad, _, seen = nodes[i % len(nodes)] if nodes else (*roots(1, c), None)
        a, b = (mcts.plan(m, obs, ctx, pad, cfg, [torch.Generator().manual_seed(i)], seen).stack
                for m in (eager, other))  # fmt: skip
        same += bool(torch.equal(a, b))
    return same / n


class Timed:
    """A ``mcts.PlannerModel`` that adds up the seconds of each call of the one it wraps."""

    def __init__(self, model):
        self.model, self.seconds = model, collections.Counter()

    def __getattr__(self, name):
        call = getattr(self.model, name)

        def timed(*args, **kw):
            t = time.perf_counter()
            out = call(*args, **kw)
            self.seconds[name] += time.perf_counter() - t
            return out

        return timed


class Compiled:
    """A ``mcts.PlannerModel`` whose queries are ``torch.compile`` graphs (``--compile``): each
    ``prior.LatentModel`` query becomes one inductor graph per input shape (a tree level has
    its own), which fuses the elementwise operators between the matrix products (those stay
    library calls) and drops the modules' Python overhead. The math is the model's; ``bf16``
    autocasts inside the graphs (pays only where the CPU has bf16 units). A benchmark, not
    the evaluation's planner: the first decision compiles for half a minute (bf16: minutes),
    and every new batch size compiles again, so ``--compile`` times both planners on whole
    trees (``mcts.live_rows`` off: the number of live nodes of a level would be a new size).

    Compiled graphs do not take ``torch.inference_mode`` tensors, in which the planner runs:
    each query clones its inference-tensor inputs into normal ones and runs under
    ``no_grad``, on a copy of the model class whose queries are undecorated. (``backend``:
    torch.compile's; the tests trace with ``aot_eager``, no C++ compiler.)"""

    def __init__(self, model, bf16: bool = False, backend: str = "inductor"):
        plain = type("PlainLatentModel", (type(model),), {})
        for name, f in vars(type(model)).items():  # inference_mode off inside the graphs
            if hasattr(f, "__wrapped__"):
                setattr(plain, name, f.__wrapped__)
        self.model = object.__new__(plain)
        self.model.__dict__.update(model.__dict__)
        self.bf16, self.backend, self.fns = bf16, backend, {}
        torch._dynamo.config.recompile_limit = 64  # one graph per level and query

    def __getattr__(self, name):
        if name not in self.fns:
            self.fns[name] = torch.compile(
                getattr(type(self.model), name), dynamic=False, backend=self.backend
            )
        fn = self.fns[name]

        def query(*args, **kw):
            normal = lambda t: t.clone() if t.is_inference() else t
            as_f32 = lambda t: t.float() if t.dtype == torch.bfloat16 else t
            with (torch.inference_mode(False), torch.no_grad(),
                  torch.autocast("cpu", torch.bfloat16, enabled=self.bf16)):  # fmt: skip
                args, kw = pytree.tree_map_only(torch.Tensor, normal, (args, kw))
                return pytree.tree_map_only(torch.Tensor, as_f32, fn(self.model, *args, **kw))

        return query


def breakdown(model, cfg, c, repeats, nodes=None) -> dict:
    """ms per decision in each ``PlannerModel`` call (all levels), the rest in ``other``
    (``nodes``: as ``single_decisions``)."""
    timed = Timed(model)
    nodes = nodes or [(*roots(1, c), None)]
    decide = lambda i: mcts.plan(timed, *nodes[i % len(nodes)][:3], cfg,
                                 *nodes[i % len(nodes)][3:])  # fmt: skip
    decide(0)  # warm-up
    timed.seconds.clear()
    t = time.perf_counter()
    for i in range(repeats):
        decide(i)
    out = {k: v / repeats * 1000 for k, v in sorted(timed.seconds.items())}
    out["other"] = (time.perf_counter() - t) / repeats * 1000 - sum(out.values())
    return out


def op_profile(model, cfg, c, decisions: int = 10, top: int = 12) -> list[dict]:
    """The top aten operators by self CPU time over ``decisions`` decisions (R = 1): ms and
    calls per decision, share of the self time."""
    from torch.profiler import ProfilerActivity, profile

    obs, ctx, pad, gens = roots(1, c)
    mcts.plan(model, obs, ctx, pad, cfg, gens)  # warm-up
    with profile(activities=[ProfilerActivity.CPU]) as p:
        for _ in range(decisions):
            mcts.plan(model, obs, ctx, pad, cfg, gens)
    events = sorted(p.key_averages(), key=lambda e: -e.self_cpu_time_total)
    total = sum(e.self_cpu_time_total for e in events)
    rows = [{"op": e.key, "ms": e.self_cpu_time_total / 1e3 / decisions,
             "calls": e.count / decisions, "share": e.self_cpu_time_total / total}
            for e in events[:top]]  # fmt: skip
    calls = sum(e.count for e in events) / decisions
    print(f"top operators, self CPU time per decision ({decisions} decisions, profiled: "
          f"{total / 1e3 / decisions:.1f} ms and {calls:.0f} operator calls a decision, "
          "nested ones included)")  # fmt: skip
    print("| operator | ms | calls | share |\n|---|---|---|---|")
    for r in rows:
        print(f"| `{r['op']}` | {r['ms']:.2f} | {r['calls']:.0f} | {100 * r['share']:.0f} % |")
    return rows


@dataclass
class LatencyConfig:
    repeats: int = 5
    """Timed decisions per setting (after one warm-up)."""
    out: str = "bench/results"
    """Folder for latency.json and latency.png."""
    threads: int = 0
    """torch threads (0 = torch's default; 1 when another job shares the cores)."""
    profile: bool = False
    """Also profile 10 decisions at C = 6, M = 16, H = 3 and print the top operators."""
    width: int = 0
    """Both models' width (0 = the ``cpu`` preset's 128). A small one (e.g. 16: about 1 % of
    the arithmetic, the same operators) measures what a decision costs without its matmuls."""
    cell_only: bool = False
    """Only the C = 6, M = 16, H = 3 cell (median of ``--repeats`` decisions) and its
    breakdown, not the whole grid, R = 20 or the plot."""
    compile: bool = False
    """With ``--cell-only``: the planner's model calls as ``torch.compile`` graphs
    (``Compiled``; half a minute or more of compiling first), checked against the eager
    planner and timed in turns with it."""
    bf16: bool = False
    """With ``--compile``: bfloat16 autocast inside the graphs."""
    checkpoint: str = ""
    """With ``--cell-only``: a trained run (``train.py``'s folder) instead of random models,
    with its own planner settings, deciding at ``--repeats`` nodes of its validation data."""
    against: str = ""
    """With ``--checkpoint``: another trained run (e.g. a narrower model) deciding in turns with
    it, each at its own validation nodes: both medians and the paired difference."""
    setting: str = ""
    """With ``--cell-only``: a planner setting in ``evaluate.py --compare`` form (e.g.
    ``leaf_value=current``) timed in turns with the cell's own planner, at the same nodes:
    both medians and the paired difference."""


def main(args: LatencyConfig):
    if args.compile and not args.cell_only:
        raise SystemExit("--compile times the C = 6, M = 16, H = 3 cell only: add --cell-only")
    if args.bf16 and not args.compile:
        raise SystemExit("--bf16 autocasts inside the compiled graphs: add --compile")
    if args.checkpoint and not args.cell_only:
        raise SystemExit("--checkpoint times the C = 6, M = 16, H = 3 cell only: add --cell-only")
    if args.against and (not args.checkpoint or args.compile):
        raise SystemExit("--against times a second run beside --checkpoint's (not --compile)")
    if args.setting and (not args.cell_only or args.compile or args.against):
        raise SystemExit("--setting times a planner setting in the cell (--cell-only), "
                         "without --compile or --against")  # fmt: skip
    base = mcts.PlannerConfig(**mcts.PLANNER_PRESETS["paper"])
    if args.setting:  # a misspelt one fails here, before anything runs (apply_overrides checks)
        try:
            evaluate.apply_overrides(base, args.setting)
        except ValueError as e:
            raise SystemExit(f"--setting: {e}") from None
    config.setup_process(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = "latency" + (f"_w{args.width}" if args.width else "")
    name += f"_{Path(args.checkpoint).name}" if args.checkpoint else ""
    name += f"_vs_{Path(args.against).name}" if args.against else ""
    name += f"_{args.setting.replace('=', '').replace(',', '_')}" if args.setting else ""
    if args.compile:
        name += "_compiled" + ("_bf16" if args.bf16 else "")
    if args.cell_only:
        return cell(args, base, out / f"{name}_cell.json")
    rows = []
    for M in (16, 32):
        for C in (1, 3, 6, 12):
            model = models(C, args.width)
            for H in (1, 2, 3):
                cfg = mcts.PlannerConfig(**{**base.__dict__, "n_coarse": M, "tree_depth": H})
                t, b, s = time_decision(model, cfg, 1, C, args.repeats)
                rows.append(
                    dict(candidates=M, context=C, depth=H, R=1, seconds=t, build=b, search=s)
                )
                print(
                    f"M={M:2d} C={C:2d} H={H}: {t * 1000:6.1f} ms per decision "
                    f"(tree {b * 1000:.1f} ms, search {s * 1000:.1f} ms)"
                )
    model = models(6, args.width)
    cfg = mcts.PlannerConfig(**base.__dict__)
    throughput = {}
    for R in (1, 20):
        t, b, s = time_decision(model, cfg, R, 6, args.repeats)
        throughput[R] = dict(seconds_per_call=t, decisions_per_second=R / t, build=b, search=s)
        print(
            f"R={R:2d}: {t * 1000:.1f} ms per call, {R / t:.1f} decisions/s "
            f"(tree {b * 1000:.1f} ms, search {s * 1000:.1f} ms)"
        )
    parts = breakdown(model, cfg, 6, args.repeats)
    print("C=6, M=16, H=3, R=1, ms per decision by call: "
          + ", ".join(f"{k} {v:.1f}" for k, v in parts.items()))  # fmt: skip
    result = {
        "profile": op_profile(model, cfg, 6) if args.profile else [],
        "threads": torch.get_num_threads(),
        "breakdown_ms": parts,
        "preset": "cpu",
        "width": model.rq.cfg.width,
        "rows": rows,
        "throughput": throughput,
        "speedup_R20_vs_R1": throughput[20]["decisions_per_second"]
        / throughput[1]["decisions_per_second"],
    }
    (out / f"{name}.json").write_text(json.dumps(result, indent=1))
    plot(rows, out / f"{name}.png")
    print(
        f"R=20 gives {result['speedup_R20_vs_R1']:.1f}x the decisions/s of R=1; "
        f"wrote {out}/{name}.json and {name}.png"
    )


def cell(args: LatencyConfig, base: mcts.PlannerConfig, path: Path) -> dict:
    """``--cell-only``: the C = 6, M = 16, H = 3 cell's median decision and its breakdown."""
    model, cfg, nodes = models(6, args.width), mcts.PlannerConfig(**base.__dict__), None
    if args.checkpoint:
        run = config.load_run(args.checkpoint)
        model, cfg = run.model, run.cfg.planner
        nodes = run_roots(run, args.repeats)
        c, M, H = run.cfg.context_len, cfg.n_coarse, cfg.tree_depth
        print(f"{args.checkpoint}: C = {c}, M = {M}, H = {H}, {args.repeats} validation nodes")
    width, agree, t0, turns = model.rq.cfg.width, None, time.perf_counter(), None
    if args.compile:  # fixed shapes: every slot runs (Compiled), in both planners alike
        mcts.live_rows = lambda ok, device: None
        model, eager = Compiled(model, args.bf16), model
        agree = same_decisions(eager, model, cfg, 6, 20, nodes)  # compiles every level's graphs
        print(f"compiled in {time.perf_counter() - t0:.0f} s; the same chosen stack as the "
              f"eager planner in {100 * agree:.0f} % of 20 decisions")  # fmt: skip
        times = single_decisions([model, eager], cfg, 6, args.repeats, nodes)
        ms, eager_ms = (np.array(t) * 1000 for t in times)
    elif args.setting:
        nodes = nodes or [(*roots(1, 6), None)]
        own = [(cfg, nodes), (evaluate.apply_overrides(cfg, args.setting), nodes)]
        times = single_decisions([model, model], cfg, 6, args.repeats, own=own)
        ms, other = (np.array(t) * 1000 for t in times)
        turns = ("setting", args.setting, "the cell's planner", other)
    elif args.against:
        other = config.load_run(args.against)
        own = [(cfg, nodes), (other.cfg.planner, run_roots(other, args.repeats))]
        times = single_decisions([model, other.model], cfg, 6, args.repeats, own=own)
        ms, other = (np.array(t) * 1000 for t in times)
        turns = ("against", args.against, args.checkpoint, other)
    else:
        ms = np.array(single_decisions([model], cfg, 6, args.repeats, nodes)[0]) * 1000
    parts = breakdown(model, cfg, 6, args.repeats, nodes)
    result = {"median_ms": float(np.median(ms)), "min_ms": float(ms.min()),
              "times_ms": ms.tolist(), "repeats": args.repeats, "breakdown_ms": parts,
              "threads": torch.get_num_threads(), "width": width, "compile": args.compile,
              "bf16": args.bf16, "same_decisions_as_eager": agree,
              "checkpoint": args.checkpoint}  # fmt: skip
    if args.profile:  # (random roots of the run's model with --checkpoint)
        result["profile"] = op_profile(model, cfg, 6)
    print(f"C=6, M=16, H=3, R=1, width {result['width']}: median {result['median_ms']:.1f} ms "
          f"(min {ms.min():.1f}) per decision over {args.repeats}; by call: "
          + ", ".join(f"{k} {v:.1f}" for k, v in parts.items()))  # fmt: skip
    if args.compile:  # the eager planner's decisions, taken in turns with the compiled ones
        diff = ms - eager_ms
        se = evaluate.standard_error(diff)
        result.update(eager_median_ms=float(np.median(eager_ms)),
                      eager_times_ms=eager_ms.tolist(), compiled_minus_eager_ms=float(diff.mean()),
                      compiled_minus_eager_se=se)  # fmt: skip
        print(
            f"eager, in turns with it: median {np.median(eager_ms):.1f} ms; compiled - eager "
            f"{diff.mean():+.1f} +- {se:.1f} ms per decision"
        )
    if turns:  # --against's run or --setting's planner, its decisions in turns with these
        key, name, these, other = turns
        diff = other - ms
        se = evaluate.standard_error(diff)
        result.update({key: name, f"{key}_median_ms": float(np.median(other)),
                       f"{key}_times_ms": other.tolist(), f"{key}_minus_ms": float(diff.mean()),
                       f"{key}_minus_se": se})  # fmt: skip
        print(f"{name}, in turns with it: median {np.median(other):.1f} ms (min "
              f"{other.min():.1f}); it - {these}: {diff.mean():+.1f} +- {se:.1f} ms per "
              "decision")  # fmt: skip
    path.write_text(json.dumps(result, indent=1))
    return result


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2), sharey=True)
    for ax, M in zip(axes, (16, 32)):
        for H in (1, 2, 3):
            pts = [
                (r["context"], r["seconds"])
                for r in rows
                if r["candidates"] == M and r["depth"] == H
            ]
            ax.plot(*np.array(pts).T, marker="o", label=f"horizon {3 * H}")
        ax.set_title(f"{M} action candidates")
        ax.set_xlabel("context length C")
    axes[0].set_ylabel("seconds per decision (R = 1)")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main(tyro.cli(LatencyConfig))
