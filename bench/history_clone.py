"""Does any history help on this data? A behaviour clone that sees the last k steps against
the memoryless one (a diagnostic, not a test).

    python bench/history_clone.py --checkpoint runs/<run> [--history 18] [--episodes 50]
    python bench/history_clone.py --checkpoint runs/<run> --clone-draw d   # d = 1, 2, ...
    python bench/history_clone.py --checkpoint runs/<run> --summary 5      # draws 0-4 pooled

Both clones are the same MLP (``collect.fit_clone``, ``evaluate.BC_STEPS`` Adam steps) fitted
to the run's own training episodes (POMDP-masked as the run is). The history clone's input is
the current observation and, for each of the last ``--history`` steps, that step's
observation, action and reward (zeros before the episode start): the agent's context window
(c L steps) without the codes. Both act every step on the run's evaluation episodes (episode
set ``--eval-seed``, as ``evaluate.py`` seeds them), paired. If the history clone does not
beat the memoryless one, the data itself gives a memory no use on these episodes, and an
in-context planner has nothing to infer that the current observation does not say.

Shapes: ``k`` history steps, ``R`` episodes, ``o`` / ``a`` observation / action sizes;
features ``o + k (o + a + 1)``.

Writes ``<run>/eval/history_clone[_no_rewards][_block<n>][_obs<n>][_set<s>][_draw<d>]/``
``results.{json,md}``.
"""

import dataclasses
import json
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


@dataclass
class HistoryConfig:
    checkpoint: str
    """Run directory written by train.py (its data, seed, POMDP flag and split are used)."""
    history: int = 18
    """k: past steps the history clone sees (the agent's context: c L = 18)."""
    episodes: int = 50
    rewards: bool = True
    """The history clone sees the past rewards (--no-rewards: observations and actions only,
    to tell what the rewards add)."""
    reward_block: int = 1
    """The past rewards as sums over blocks of this many steps, counted back from the current
    step (3 = L: what the context tokens' G^(L) give the prior; 1: each step's own reward), to
    tell whether per-step rewards carry what their macro-step sums do not."""
    obs_block: int = 1
    """Keep the past observations only at the starts of blocks of this many steps counted
    back from the current step (t-3, t-6, ..: with 3 = L, a context token's first
    observation, what ``--prior.context-obs`` gives the prior; 1: every step's), to tell
    whether the per-step rewards need the per-step observations beside them."""
    eval_seed: int = 0
    clone_draw: int = 0
    """Fit both clones with seed ``seed + clone_draw`` on the same episodes (the memoryless
    one is then ``evaluate.py --compare bc=N``'s clone ``clone_draw``): one clone's score
    moves by tens of points with its seed on pen POMDP."""
    steps: int = evaluate.BC_STEPS
    threads: int = 1
    summary: int = 0
    """Fit nothing: pool the saved results of draws 0 .. summary-1 (these flags otherwise)
    into one table, each draw's paired difference and their mean over the draws."""


def block_sums(rew: np.ndarray, t, k: int, block: int) -> np.ndarray:
    """The rewards of steps t-1 .. t-k of ``rew`` ``(R, k + T)`` (k zeros in front, so step s
    is column s + k), each replaced by the sum over its block of ``block`` steps counted back
    from t (steps t-1 .. t-block, then t-block-1 ..; the oldest block cut at t-k) -> k arrays
    ``(R, [n])``, step t-j's at j-1."""
    C = np.concatenate([np.zeros((rew.shape[0], 1)), np.cumsum(rew, 1)], 1)  # C[:, i] = sum_<i
    out = []
    for j in range(1, k + 1):
        lo = (j - 1) // block * block + 1  # the block's most recent step back, and its oldest
        hi = min(lo + block - 1, k)
        out.append(C[:, t + k - lo + 1] - C[:, t + k - hi])
    return out


def stack_history(
    obs: np.ndarray, act: np.ndarray, rew: np.ndarray, t, k: int, block: int = 1, obs_block=1
):
    """Features at step t of R episodes with logs obs ``(R, T+1, o)``, act ``(R, T, a)``, rew
    ``(R, T)`` -> ``(R, o + k (o + a + 1))`` (or ``(R, n, ...)`` for steps t ``(n,)``): o_t,
    then (o, a, r) of steps t-1 .. t-k, zero before the start; with ``block`` > 1 each r is
    its block's sum (``block_sums``); with ``obs_block`` > 1 the o of step t-j is zero unless
    ``obs_block`` divides j."""
    front = lambda x: np.concatenate([np.zeros((x.shape[0], k, *x.shape[2:]), x.dtype), x], 1)
    O, A, Rw = front(obs), front(act), front(rew[..., None])
    back = range(1, k + 1)
    if block > 1:
        r = [x[..., None] for x in block_sums(Rw[..., 0], t, k, block)]
    else:
        r = [Rw[:, t + k - j] for j in back]
    o = lambda j: O[:, t + k - j] * (j % obs_block == 0)
    past = [np.concatenate([o(j), A[:, t + k - j], rj], -1) for j, rj in zip(back, r)]
    return np.concatenate([obs[:, t], *past], -1).astype(np.float32)


def history_episodes(
    episodes: list[data.Episode], k: int, block: int = 1, obs_block: int = 1
) -> list[data.Episode]:
    """Episodes whose observations are the ``stack_history`` features at every step
    (``fit_clone``'s input)."""
    steps = lambda e: np.arange(len(e.observations))
    return [dataclasses.replace(e, observations=stack_history(
                e.observations[None], e.actions[None], e.rewards[None], steps(e), k, block,
                obs_block)[0])
            for e in episodes]  # fmt: skip


@torch.no_grad()
def rollout(name: str, pi, seeds, k: int, pomdp: bool, rewards: bool = True, block=1, obs_block=1):
    """The clone's mean action every step on the episodes ``seeds`` -> returns ``(R,)``
    (``rewards`` False: the clone's history holds zeros for the rewards)."""
    T = envs.get_spec(name).max_steps
    batch = envs.EnvBatch(name, [0.0] * len(seeds), pomdp)
    hist = evaluate.History.start(batch, seeds, T, 1)  # the agent's own step logs
    every = np.arange(len(seeds))
    for t in range(T):
        rew = hist.rew if rewards else np.zeros_like(hist.rew)
        x = stack_history(hist.obs, hist.act, rew, t, k, block, obs_block)
        hist.step(batch, every, np.clip(pi.mean(x), -1.0, 1.0), t)
        if batch.done.all():
            break
    batch.close()
    return hist.rew[:, :T].sum(1)


def result_dir(args: HistoryConfig, draw: int) -> Path:
    """``<run>/eval/history_clone<tags>``: one folder per flag setting and clone draw."""
    tag = ("" if args.rewards else "_no_rewards") + (
        f"_block{args.reward_block}" if args.reward_block > 1 else "") + (
        f"_obs{args.obs_block}" if args.obs_block > 1 else "") + (
        f"_set{args.eval_seed}" if args.eval_seed else "") + (
        f"_draw{draw}" if draw else "")  # fmt: skip
    return Path(args.checkpoint) / "eval" / ("history_clone" + tag)


def summarize(args: HistoryConfig) -> dict:
    """``--summary N``: the saved draws 0 .. N-1 of these flags -> per draw both clones'
    scores and their paired difference; the mean difference ± its SE over the draws, and
    ± the SE over episodes of each episode's mean over the draws."""
    draws = []
    for d in range(args.summary):
        f = result_dir(args, d) / "results.json"
        if not f.is_file():
            raise FileNotFoundError(f"{f} is missing; run this command with --clone-draw {d} "
                                    "first (without --summary)")  # fmt: skip
        draws.append(json.loads(f.read_text())["scores"])
    (a, b), n = list(draws[0]), len(draws)
    x = np.array([d[a] for d in draws])  # (draws, episodes)
    y = np.array([d[b] for d in draws])
    diff = (y - x).mean(1)
    se = lambda v: float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else float("nan")
    cells = lambda v: " | ".join(f"{m:.1f}" for m in v)
    md = [f"# History clone over {n} clone draws: {args.checkpoint}", "",
          "| clone draw | " + " | ".join(str(d) for d in range(n)) + " | mean |",
          "|---|" + "---|" * (n + 1),
          f"| {a} | {cells(x.mean(1))} | {x.mean():.1f} |",
          f"| {b} | {cells(y.mean(1))} | {y.mean():.1f} |",
          f"| {b} − {a} (paired) | " + " | ".join(
              f"{m:+.1f} ± {evaluate.standard_error(v):.1f}" for m, v in zip(diff, y - x))
          + f" | {diff.mean():+.1f} ± {se(diff):.1f} over the draws |", "",
          f"Each episode scored by the mean of the {n} clones: {b} − {a} "
          f"{(y - x).mean():+.1f} ± {evaluate.standard_error((y - x).mean(0)):.1f} over "
          f"{x.shape[1]} episodes."]  # fmt: skip
    text = "\n".join(md) + "\n"
    print(text)
    first = result_dir(args, 0)
    out = first.with_name(first.name + f"_summary{n}")
    res = {"draws": n, "labels": [a, b], "mean_diff": float(diff.mean()),
           "se_over_draws": se(diff), "per_draw_diff": diff.tolist(),
           "se_over_episodes": evaluate.standard_error((y - x).mean(0))}  # fmt: skip
    data.write_report(out / "results", res, text)
    return res


def main(args: HistoryConfig) -> dict:
    if args.summary:
        return summarize(args)
    config.setup_process(args.threads)
    cfg = config.load_config(args.checkpoint)
    if cfg.env not in envs.ADROIT:
        raise ValueError(f"{cfg.env}: this diagnostic is for the Adroit POMDP runs")
    for flag, n in (("--reward-block", args.reward_block), ("--obs-block", args.obs_block)):
        if n < 1:
            raise ValueError(f"{flag} {n}: give a block of 1 step or more")
    train_eps, _ = data.split_episodes(config.load_episodes(cfg), cfg.val_frac, cfg.seed)
    seeds = evaluate.episode_seeds(args.eval_seed, args.episodes)
    clone_seed = cfg.seed + args.clone_draw
    scores = {}
    if not args.rewards:  # the past rewards read as zeros, in training and in the rollout
        train_eps = [dataclasses.replace(e, rewards=np.zeros_like(e.rewards)) for e in train_eps]
    name = f"history {args.history}" + ("" if args.rewards else ", no rewards")
    name += f", rewards summed over {args.reward_block} steps" if args.reward_block > 1 else ""
    name += f", observations every {args.obs_block} steps" if args.obs_block > 1 else ""
    for label, k in (("memoryless", 0), (name, args.history)):
        block, ob = (args.reward_block, args.obs_block) if k else (1, 1)
        x = history_episodes(train_eps, k, block, ob)
        pi = collect.fit_clone(x, args.steps, clone_seed).eval()
        returns = rollout(cfg.env, pi, seeds, k, cfg.pomdp, args.rewards, block, ob)
        scores[label] = envs.normalized_score(cfg.env, returns)
        print(f"[{label}] mean normalized score {scores[label].mean():.1f}")
    (a, x), (b, y) = scores.items()
    d = y - x
    md = [f"# History clone: {args.checkpoint}", "",
          f"{args.episodes} paired episodes (set {args.eval_seed}), {args.steps} Adam steps "
          f"per clone (seed {clone_seed}), POMDP {cfg.pomdp}.", "",
          "| clone | score | vs memoryless |",
          "|---|---|---|", f"| {a} | {x.mean():.1f} ± {evaluate.standard_error(x):.1f} | |",
          f"| {b} | {y.mean():.1f} ± {evaluate.standard_error(y):.1f} | "
          f"{d.mean():+.1f} ± {evaluate.standard_error(d):.1f} |"]  # fmt: skip
    text = "\n".join(md) + "\n"
    print(text)
    out = result_dir(args, args.clone_draw)
    res = {"seeds": seeds, "history": args.history, "steps": args.steps, "rewards": args.rewards,
           "clone_seed": clone_seed,
           "reward_block": args.reward_block, "obs_block": args.obs_block,
           "scores": {k: v.tolist() for k, v in scores.items()}}  # fmt: skip
    data.write_report(out / "results", res, text)
    return res


if __name__ == "__main__":
    try:
        main(tyro.cli(HistoryConfig))
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
