"""Decision latency of two versions of the planner, paired decision by decision.

    python bench/latency_ab.py --base 66d8220 [--repeats 120] [--threads 1]
    python bench/latency_ab.py --base 66d8220 --checkpoint runs/<run> --repeats 120
    python bench/latency_ab.py --base 66d8220 --roots 9 --repeats 40     # batched, as evaluate.py
    python bench/latency_ab.py --base 2c0e9c6 --repeats 60   # the planner when issue 20 was filed

On a shared VM the speed of one core drifts by 1.5x within minutes (other guests' load:
``steal`` in ``/proc/stat``), so two versions timed one after the other differ by whichever
phase each ran in. This script loads the planner of git revision ``--base`` (exported with
``git archive`` into a temporary folder) and of the working tree side by side in one process,
each with its own copy of the modules, and times them in turns, decision by decision, who
goes first alternating (``latency.in_turns``): a phase falls on both alike and the
per-decision difference is paired. At the C = 6, M = 16, H = 3 cell (``latency.py``'s random
models, the same weights in both), or with ``--checkpoint`` a trained run at nodes of its
validation episodes (``latency.run_roots``, built by the working tree's code) with its own
planner settings; ``--roots R``: R nodes planned in one batched call, as the evaluation plans
its running episodes. Prints and writes (``latency_ab[_<run>][_R<R>].json``) both medians,
the paired difference +- its standard error and how often both chose the same stack.
"""

import importlib
import json
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
# numba loads its compiled search loops' cache by module name ("mcts") at the first call,
# after load() has taken both versions' folders off the path: this one stays findable
sys.path.append(str(ROOT))
MODULES = ("latency", "mcts", "prior", "rqvae", "data", "config", "envs", "collect", "synthetic",
           "evaluate")  # fmt: skip


@dataclass
class ABConfig:
    base: str
    """The git revision to compare the working tree against (e.g. HEAD~1)."""
    checkpoint: str = ""
    """A trained run to time instead of random models (its validation data must be at hand)."""
    repeats: int = 120
    """Paired decisions (one of each version per decision)."""
    roots: int = 1
    """R: decision nodes planned in one batched call (the evaluation plans all its running
    episodes at once: about 9 in the default's)."""
    threads: int = 1
    out: str = "bench/results"


def load(repo: Path, checkpoint: str):
    """The planner of the code in ``repo``: its own freshly imported modules (the previous
    version's stay alive through the objects built from them) -> (mcts, model, planner cfg,
    latency module)."""
    for name in MODULES:
        sys.modules.pop(name, None)
    sys.path[:0] = [str(repo), str(repo / "bench")]
    try:
        lat, mcts, config = (importlib.import_module(m) for m in ("latency", "mcts", "config"))
        if checkpoint:
            run = config.load_run(checkpoint)
            model, cfg = run.model, run.cfg.planner
        else:
            model, cfg = lat.models(6), mcts.PlannerConfig(**mcts.PLANNER_PRESETS["paper"])
    finally:
        del sys.path[:2]
    return mcts, model, cfg, lat


def batched(nodes: list[tuple]) -> tuple:
    """``latency.run_roots``' single nodes (obs, ctx, pad, generator, seen) as one batch of R
    roots (the generators are the caller's: one per root)."""
    obs, ctx, pad, _, seen = zip(*nodes)
    cat = lambda xs: None if xs[0] is None else torch.cat(xs)
    return cat(obs), cat(ctx), cat(pad), None, cat(seen)


def exported(rev: str, into: Path) -> Path:
    """The files of git revision ``rev`` of this repository, unpacked into ``into``."""
    try:
        tar = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True,
                             capture_output=True).stdout  # fmt: skip
    except subprocess.CalledProcessError as e:
        raise SystemExit(f"git archive {rev}: {e.stderr.decode().strip()}") from None
    subprocess.run(["tar", "-x", "-C", str(into)], input=tar, check=True)
    return into


def main(args: ABConfig):
    torch.set_num_threads(args.threads)
    before = {name: sys.modules[name] for name in MODULES if name in sys.modules}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            base = load(exported(args.base, Path(tmp)), args.checkpoint)
        new = load(ROOT, args.checkpoint)
        lat = new[3]  # the nodes, while its modules are the imported ones (type hints)
        lat.config.keep_freed_memory()  # the allocator's policy, the same for both versions
        R = args.roots
        nodes = [(*lat.roots(R, 6), None)]
        if args.checkpoint:
            each = lat.run_roots(lat.config.load_run(args.checkpoint), args.repeats * R)
            nodes = [batched(each[i * R : (i + 1) * R]) for i in range(args.repeats)]
    finally:  # the caller's modules back (a test's, say): only the two planners hold these
        for name in MODULES:
            sys.modules.pop(name, None)
        sys.modules.update(before)
    chosen = ({}, {})  # decision i -> the stack each version chose

    def decider(version, j):
        mcts, model, cfg, _ = version

        def decide(i):
            obs, ctx, pad, _, seen = nodes[i % len(nodes)]
            gens = [torch.Generator().manual_seed(i * len(obs) + r) for r in range(len(obs))]
            more = () if seen is None else (seen,)  # (planners before ``seen`` take none)
            chosen[j][i] = mcts.plan(model, obs, ctx, pad, cfg, gens, *more).stack

        return decide

    times = lat.in_turns([decider(base, 0), decider(new, 1)], args.repeats)
    same = sum(bool(torch.equal(chosen[0][i], chosen[1][i])) for i in range(args.repeats))
    a, b = (1000 * np.array(t) for t in times)
    d = b - a
    res = {"base": args.base, "checkpoint": args.checkpoint, "repeats": args.repeats,
           "roots": args.roots,
           "threads": args.threads, "base_median_ms": float(np.median(a)),
           "new_median_ms": float(np.median(b)), "base_min_ms": float(a.min()),
           "new_min_ms": float(b.min()), "new_minus_base_ms": float(d.mean()),
           "new_minus_base_se": lat.evaluate.standard_error(d),
           "same_decisions": same / args.repeats, "base_ms": a.tolist(),
           "new_ms": b.tolist()}  # fmt: skip
    print(
        f"{args.base}: median {res['base_median_ms']:.1f} ms (min {a.min():.1f}); working "
        f"tree: median {res['new_median_ms']:.1f} ms (min {b.min():.1f}); working tree - "
        f"{args.base}: {d.mean():+.2f} +- {res['new_minus_base_se']:.2f} ms per decision "
        f"({args.repeats} paired, R = {args.roots}); the same chosen stacks in {same} of "
        f"{args.repeats}"
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = "latency_ab" + (f"_{Path(args.checkpoint).name}" if args.checkpoint else "")
    name += f"_R{args.roots}" if args.roots > 1 else ""
    (out / f"{name}.json").write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main(tyro.cli(ABConfig))
