"""Does the search pick macro-actions for the return their codes remember? (not a test)

    python bench/optimism.py --checkpoint runs/<run> [--compare tree_depth=3 tree_depth=0]
        [--episodes 50] [--seed 0]

A code stack is a whole token: the encoder saw the chunk's rewards, so a stack carries the
G^(L) its chunks earned in the data, and the decoder reads it back whatever the current
episode will pay. Where the observation tells what the episode pays, the prior proposes
stacks that fit it; where it hides it (pen POMDP: the goal), the candidates span what the
data did for every goal, and a search that ranks them by their decoded G^(L) (Alg. steps
2-4) can pick the stacks that remember a high return rather than those the hidden state
rewards. This drives the run's agent (``evaluate.decide``, the evaluation's episodes) with
each planner setting and, at every decision, compares the decoder's G^(L) of the executed
stack (the tree's ``GL`` for it) with the G^(L) the env then paid over its L steps
(``data.macro_returns``, discounted as in the data; decisions whose L steps the episode's end
cuts are left out). The optimism of a setting is the mean of predicted − paid over its
decisions (± SE over episodes, each episode's mean first); a search that exploits what the
codes remember shows it larger than the prior's greedy stack (H = 0) does.

Shapes: ``R`` running episodes, ``D`` code depth, ``T`` the env's horizon.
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
import config  # noqa: E402
import data  # noqa: E402
import envs  # noqa: E402
import evaluate  # noqa: E402


@dataclass
class OptimismConfig:
    checkpoint: str
    """Run directory written by train.py."""
    compare: tuple[str, ...] = ("tree_depth=3", "tree_depth=0")
    """Planner settings (``evaluate.py --compare`` syntax; planner settings only)."""
    episodes: int = 0
    """Episodes per regime (0 = the run's evaluation count)."""
    seed: int = 0
    """Episode set (``--eval.seed``)."""
    threads: int = 1
    out: str = ""
    """Where to write optimism.json / optimism.md (default:
    <checkpoint>/eval/optimism/<settings>/seed<seed>)."""


def chosen_returns(run: config.Run, decision) -> np.ndarray:
    """The decoder's G^(L) ``(R,)`` (env units) of each executed stack ``(R, D)``, from the
    decision's own context: what the tree scored the chosen root child with."""
    m = run.model
    node = m.node(decision.obs, decision.codes, decision.pad, decision.seen)
    GL, _ = m.current_return(node, decision.plan.stack[:, None])
    return GL[:, 0].cpu().numpy()


def paid_returns(rewards: np.ndarray, lengths: np.ndarray, slot, t: int, gamma: float, L: int):
    """G^(L) the env paid after step t for the episodes ``slot`` ``(R,)`` (NaN where the
    episode ended before t + L): rewards ``(slots, T)``."""
    paid = np.full(len(slot), np.nan)
    for j, i in enumerate(slot):
        if t + L <= lengths[i]:
            paid[j] = data.macro_returns(rewards[i, t : t + L], gamma, L)[0]
    return paid


def optimism(run: config.Run, slots, seeds, label: str, max_steps: int = 0) -> dict:
    """Drive the agent with one planner setting; -> its score, the mean predicted and paid
    G^(L) over the decisions, their correlation, and predicted − paid per episode (its mean
    and SE: the optimism)."""
    pcfg, every = evaluate.label_settings(run.cfg.planner, label, 0)
    if every not in (0, run.cfg.macro_len):
        raise ValueError(f"--compare {label}: the paid G^(L) needs whole macro-actions")
    rows = []
    record = lambda live, t, d: rows.append((live.copy(), t, chosen_returns(run, d)))
    ep = evaluate.run_episodes(run, slots, seeds, pcfg, max_steps, desc=label, on_decision=record)
    L, gamma = run.cfg.macro_len, run.cfg.gamma
    epi, pred, paid = [], [], []
    for live, t, gl in rows:
        p = paid_returns(ep["rewards"], ep["lengths"], live, t, gamma, L)
        ok = ~np.isnan(p)
        epi += live[ok].tolist()
        pred += gl[ok].tolist()
        paid += p[ok].tolist()
    epi, pred, paid = np.array(epi), np.array(pred), np.array(paid)
    gap = np.array([(pred - paid)[epi == i].mean() for i in np.unique(epi)])
    score = envs.normalized_score(run.cfg.env, ep["returns"])
    return {
        "score": float(score.mean()),
        "score_se": evaluate.standard_error(score),
        "predicted": float(pred.mean()),
        "paid": float(paid.mean()),
        "optimism": float(gap.mean()),
        "optimism_se": evaluate.standard_error(gap),
        "corr": float(np.corrcoef(pred, paid)[0, 1]) if len(pred) > 2 else float("nan"),
        "decisions": int(len(pred)),
        "optimism_per_episode": gap.tolist(),
    }


def main(args: OptimismConfig) -> dict:
    torch.set_num_threads(args.threads)
    run = config.load_run(args.checkpoint)
    for label in args.compare:
        if evaluate.clone_draws(label):
            raise ValueError(f"--compare {label}: a clone has no planner value to check")
    settings = run.cfg.eval
    if args.episodes:
        settings = dataclasses.replace(settings, episodes=args.episodes)
    settings = dataclasses.replace(settings, seed=args.seed, replan_every=0)
    regimes, slots, seeds = evaluate.episode_slots(run.cfg.env, settings)
    res = {lab: optimism(run, slots, seeds, lab, settings.max_steps) for lab in args.compare}
    md = [f"# Predicted against paid G^(L) of the executed stacks: {args.checkpoint}", "",
          f"{len(slots)} episodes (regimes {', '.join(map(str, regimes))}), episode set "
          f"{args.seed}; G^(L) in env units, mean over decisions; optimism = predicted − paid, "
          "± SE over episodes.", "",
          "| setting | score | predicted G^(L) | paid G^(L) | optimism | corr |",
          "|---|---|---|---|---|---|"]  # fmt: skip
    md += [f"| {k} | {v['score']:.1f} ± {v['score_se']:.1f} | {v['predicted']:.2f} | "
           f"{v['paid']:.2f} | {v['optimism']:+.2f} ± {v['optimism_se']:.2f} | {v['corr']:.2f} |"
           for k, v in res.items()]  # fmt: skip
    text = "\n".join(md) + "\n"
    print(text)
    sub = evaluate.folder_name(args.compare)  # one folder per list of settings, as evaluate's
    out = Path(args.out or Path(args.checkpoint) / "eval" / "optimism" / sub / f"seed{args.seed}")
    data.atomic_write_text(out / "optimism.json", json.dumps({"slots": slots, **res}, indent=1))
    data.atomic_write_text(out / "optimism.md", text)
    print(f"wrote {out}/optimism.json, optimism.md")
    return res


if __name__ == "__main__":
    try:
        main(tyro.cli(OptimismConfig))
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
