"""What the search's root choice is made of, decision by decision (not a test).

    python bench/root_check.py --checkpoint runs/<run> [--episodes 10] [--seed 2]

Where the search adds nothing over the prior's greedy stack (H = 0) on one training draw and
much on another, the difference is in how the tree picks among its root candidates. This
drives the run's I-TAP agent (``evaluate.decide``, the run's planner; ``--compare`` settings
on top) over an episode set and, at every decision, sets the executed root child (most
visits) against the greedy stack the H = 0 agent would play from the same context:

* ``distinct``: how many root children the tree kept (of the M x J proposals, duplicates
  merged, the top kappa kept);
* ``greedy kept``: how often the greedy stack is one of them, and ``chosen = greedy`` how
  often it is the one executed;
* ``nats below``: the prior's log-probability of the greedy stack minus the executed one's
  (how far from the prior's mode the search goes);
* ``score gap``: the executed child's tree score ``G^(L) + gamma^L G(next)`` minus the greedy
  stack's, scored the same way (its own outcome draws), in env units, and the spread (std)
  of the kept root children's scores: how much the value claims the search gains (with
  ``prior_weight`` the tree's scores carry its bonus, the greedy stack's do not).

Means over decisions, ± SE over episodes (each episode's mean first). Shapes: ``R`` running
episodes, ``S`` root children, ``D`` code depth.
"""

import dataclasses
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
import mcts  # noqa: E402

FIELDS = ("distinct", "greedy_kept", "chosen_greedy", "nats_below", "score_gap", "score_std")


@dataclass
class RootCheckConfig:
    checkpoint: str
    """Run directory written by train.py."""
    compare: tuple[str, ...] = ("default",)
    """Planner settings (``evaluate.py --compare`` syntax; searching settings only)."""
    episodes: int = 10
    """Episodes per regime."""
    seed: int = 2
    """Episode set (``--eval.seed``; keep it apart from the reported sets 0 and 1)."""
    heldout: bool = True
    """Held-out regimes too (as ``--eval.heldout``)."""
    threads: int = 1
    out: str = ""
    """Where to write root_check.json / .md (default:
    <checkpoint>/eval/root_check/<settings>/seed<seed>)."""


@torch.no_grad()
def root_stats(run: config.Run, decision, cfg: mcts.PlannerConfig, generators) -> np.ndarray:
    """Per running episode ``(R, len(FIELDS))``: the executed root child against the greedy
    stack (module docstring)."""
    m, tree = run.model, decision.plan.tree
    R = tree.valid.shape[0]
    kids = tree.children(np.zeros(R, dtype=np.int64))  # (R, S)
    rows = np.arange(R)[:, None]
    ok, stacks = tree.valid[rows, kids], tree.stack[rows, kids]
    logit, score = tree.logit[rows, kids], tree.score[rows, kids]
    chosen = decision.plan.stack.cpu().numpy()  # (R, D)
    at = (stacks == chosen[:, None]).all(-1) & ok  # (R, S): the executed child
    node = decision.plan.root  # the decision's own root pass
    D, dev = chosen.shape[1], decision.obs.device
    g, g_logit = mcts.greedy_candidate(m, node, R, D, dev)  # (R, 1, D), (R, 1)
    u = mcts.uniforms(generators, (1, cfg.n_outcomes, D)).to(dev)  # (R, 1, N, D)
    g_score = mcts.score_candidates(m, node, g, u, cfg)[0][:, 0].cpu().numpy()
    g = g[:, 0].cpu().numpy()
    is_g = (stacks == g[:, None]).all(-1) & ok
    pick = lambda x: (x * at).sum(1)  # the executed child's entry
    masked = np.where(ok, score, np.nan)
    return np.stack(
        [ok.sum(1), is_g.any(1), (chosen == g).all(1), g_logit[:, 0].cpu().numpy() - pick(logit),
         pick(score) - g_score, np.nanstd(masked, 1)], 1
    )  # fmt: skip


def root_check(run: config.Run, slots, seeds, label: str, max_steps: int = 0) -> dict:
    """Drive the agent with one planner setting -> its score and the per-decision statistics
    (mean over decisions, ± SE over episodes)."""
    pcfg, every = evaluate.label_settings(run.cfg.planner, label, 0)
    if pcfg.tree_depth == 0:
        raise ValueError(f"--compare {label}: H = 0 has no tree to check")
    rows = []
    stream = evaluate.planner_generators(seeds, stream=23)  # the greedy stack's outcome draws

    def record(live, t, d):
        rows.append((live.copy(), root_stats(run, d, pcfg, [stream[i] for i in live])))

    ep = evaluate.run_episodes(run, slots, seeds, pcfg, max_steps, every, desc=label,
                               on_decision=record)  # fmt: skip
    epi = np.concatenate([live for live, _ in rows])
    stats = np.concatenate([s for _, s in rows])
    score = envs.normalized_score(run.cfg.env, ep["returns"])
    out = {"score": float(score.mean()), "score_se": evaluate.standard_error(score),
           "decisions": int(len(epi))}  # fmt: skip
    for j, f in enumerate(FIELDS):
        per = np.array([np.nanmean(stats[epi == i, j]) for i in np.unique(epi)])
        out[f] = float(per.mean())
        out[f + "_se"] = evaluate.standard_error(per)
    return out


def main(args: RootCheckConfig) -> dict:
    config.setup_process(args.threads)
    run = config.load_run(args.checkpoint)
    settings = dataclasses.replace(run.cfg.eval, episodes=args.episodes, seed=args.seed,
                                   heldout=args.heldout, replan_every=0)  # fmt: skip
    regimes, slots, seeds = evaluate.episode_slots(run.cfg.env, settings)
    res = {lab: root_check(run, slots, seeds, lab, settings.max_steps) for lab in args.compare}
    md = [f"# The search's root choice against the greedy stack: {args.checkpoint}", "",
          f"{len(slots)} episodes (regimes {', '.join(map(str, regimes))}), episode set "
          f"{args.seed}; means over decisions ± SE over episodes; scores in env units.", "",
          "| setting | score | distinct | greedy kept | chosen = greedy | nats below greedy "
          "| score gap | score std |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for k, v in res.items():
        cells = [f"{v[f]:.2f} ± {v[f + '_se']:.2f}" for f in FIELDS]
        md.append(f"| {k} | {v['score']:.1f} ± {v['score_se']:.1f} | " + " | ".join(cells) + " |")
    text = "\n".join(md) + "\n"
    print(text)
    sub = evaluate.folder_name(args.compare)
    out = Path(args.out or Path(args.checkpoint) / "eval" / "root_check" / sub / f"seed{args.seed}")
    data.write_report(out / "root_check", {"slots": slots, **res}, text)
    return res


if __name__ == "__main__":
    try:
        main(tyro.cli(RootCheckConfig))
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
