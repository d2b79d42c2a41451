"""Does pen's masked observation tell the hidden goal only because the expert moved toward it?
(pen expert POMDP; a diagnostic, not a test.)

    python bench/goal_leak.py --checkpoint runs/<pen POMDP run> [--before 12] [--episodes 50]

A ridge probe from the masked current observation to the hidden goal (the goal orientation's
x and y, obs 36 / 37 of the full observation) is fitted on the run's training episodes at
steps 1 .. before-1 and scored (R²) on the same steps of: the held-out data episodes; the
DAPG expert's own rollouts, seeing the goal (the data's distribution: the data is its noisy
rollouts); the DAPG expert given the masked observation; and the run's memoryless clone
rolled out in the masked env (``evaluate.memoryless_clone``) -- the states an agent that
does not know the goal reaches. If the probe reads the goal in the data but not in the
clone's rollouts, the data's observations carry the goal only through the expert's
goal-directed motion, so a model trained on them learns to read it from states its own play
does not produce (the "copycat" problem of imitation from partial observations): on this data
neither a clone nor a prior is taught to look at the rewards, which would tell it.

Shapes: ``E`` episodes, ``k = before - 1`` probed steps each, ``o`` observation size.
Writes ``<run>/eval/goal_leak/results.{json,md}``.
"""

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import collect  # noqa: E402
import config  # noqa: E402
import data  # noqa: E402
import envs  # noqa: E402
import evaluate  # noqa: E402

GOAL = [36, 37]
"""The goal orientation's x and y in pen's full observation (hidden by the POMDP mask)."""


@dataclass
class LeakConfig:
    checkpoint: str
    """A pen POMDP run directory (its data, split, seed and memoryless clone are used)."""
    before: int = 12
    """Probe steps 1 .. before-1 of each episode: before the expert has turned the pen."""
    episodes: int = 50
    eval_seed: int = 0
    """Episode set of the rollouts (as ``evaluate.py`` seeds them)."""
    lam: float = 1e-3
    """Ridge penalty per row, on standardized features."""
    threads: int = 1


def probe_rows(obs: np.ndarray, before: int) -> tuple[np.ndarray, np.ndarray]:
    """Full observations ``(E, >= before, o)`` -> masked features ``(E k, o)`` and the goal
    ``(E k, 2)`` at steps 1 .. before-1."""
    o = obs[:, 1:before]
    x = envs.mask_observations("pen", o).reshape(-1, o.shape[-1])
    return x, o[..., GOAL].reshape(-1, len(GOAL))


def fit_ridge(x: np.ndarray, y: np.ndarray, lam: float):
    """A ridge read-out of standardized x -> a function of new rows."""
    mu, sd = x.mean(0), x.std(0) + 1e-8
    X = np.c_[(x - mu) / sd, np.ones(len(x))]
    w = np.linalg.solve(X.T @ X + lam * len(x) * np.eye(X.shape[1]), X.T @ y)
    return lambda z: np.c_[(z - mu) / sd, np.ones(len(z))] @ w


def r2(pred: np.ndarray, y: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """Per target, against the training targets' mean: ``(2,)``."""
    return 1 - ((pred - y) ** 2).sum(0) / np.maximum(((y - mean) ** 2).sum(0), 1e-12)


def rollout_obs(act, seeds, before: int, masked_input: bool) -> np.ndarray:
    """Full observations ``(E, before, o)`` of pen episodes driven by ``act(obs) -> actions``,
    which sees the masked observation when ``masked_input``."""
    batch = envs.EnvBatch("pen", [0.0] * len(seeds), pomdp=False)
    obs = [batch.reset(seeds)]
    for _ in range(before - 1):
        seen = envs.mask_observations("pen", obs[-1]) if masked_input else obs[-1]
        obs.append(batch.step(np.clip(act(seen), -1.0, 1.0))[0])
    batch.close()
    return np.stack(obs, 1)


def main(args: LeakConfig) -> dict:
    config.setup_process(args.threads)
    cfg = config.load_config(args.checkpoint)
    if cfg.env != "pen" or not cfg.pomdp:
        raise ValueError(f"{args.checkpoint} is a {cfg.env} run (pomdp {cfg.pomdp}); this "
                         "diagnostic is for pen POMDP runs")  # fmt: skip
    if args.before < 2:
        raise ValueError(f"--before {args.before}: probe at least step 1 (give 2 or more)")
    full = config.load_episodes(dataclasses.replace(cfg, pomdp=False))
    train_eps, val_eps = data.split_episodes(full, cfg.val_frac, cfg.seed)
    stack = lambda eps: np.stack([e.observations[: args.before] for e in eps])
    x, y = probe_rows(stack(train_eps), args.before)
    probe, mean = fit_ridge(x, y, args.lam), y.mean(0)
    seeds = evaluate.episode_seeds(args.eval_seed, args.episodes)
    expert = collect.DapgPolicy.load("pen")
    gen = torch.Generator().manual_seed(args.eval_seed)
    clone, _ = evaluate.memoryless_clone(args.checkpoint)

    sources = {
        "held-out data episodes": stack(val_eps),
        "DAPG expert (noisy, as the data), seeing the goal": rollout_obs(
            lambda o: expert.act(o, gen), seeds, args.before, False),
        "DAPG expert given the masked observation": rollout_obs(
            expert.mean, seeds, args.before, True),
        "the run's memoryless clone, masked env": rollout_obs(
            clone.mean, seeds, args.before, True),
    }  # fmt: skip
    rows = {}
    for name, obs in sources.items():
        xs, ys = probe_rows(obs, args.before)
        rows[name] = r2(probe(xs), ys, mean).tolist()
    md = [
        f"# Goal leak: {args.checkpoint}",
        "",
        f"Ridge probe masked observation -> hidden goal x / y, fitted on {len(train_eps)} "
        f"training episodes at steps 1-{args.before - 1}; rollouts: {args.episodes} episodes "
        f"(set {args.eval_seed}).",
        "",
        "| observations from | R² goal x | R² goal y |",
        "|---|---|---|",
    ] + [f"| {k} | {a:.3f} | {b:.3f} |" for k, (a, b) in rows.items()]
    text = "\n".join(md) + "\n"
    print(text)
    out = Path(args.checkpoint) / "eval" / "goal_leak"
    res = {"before": args.before, "episodes": args.episodes, "eval_seed": args.eval_seed,
           "seeds": seeds, "r2": rows}  # fmt: skip
    data.write_report(out / "results", res, text)
    return res


if __name__ == "__main__":
    try:
        main(tyro.cli(LeakConfig))
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
