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
codes remember shows it larger than the prior's greedy stack (H = 0) does. For a prior with
the value read-out (``--prior.value-loss``) the read-out's G^(L) of the same stacks (what
``--compare value=context`` scores them with) is set against the paid one as well.

Shapes: ``R`` running episodes, ``D`` code depth, ``T`` the env's horizon.
"""

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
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


def chosen_returns(run: config.Run, decision) -> dict:
    """The G^(L) ``(R,)`` (env units) of each executed stack ``(R, D)``, from the decision's
    own context: ``code``, what the decoder reads from the stack (what the tree scored the
    chosen root child with), and for a prior with the value read-out (``--prior.value-loss``)
    ``context``, what the read-out predicts (what ``value=context`` scores it with)."""
    m = run.model
    node = decision.plan.root  # the decision's own root pass
    stack = decision.plan.stack[:, None]
    out = {"code": m.current_return(node, stack)[:, 0].cpu().numpy()}
    if hasattr(m.prior, "value_head"):
        GL = m.current_return(node, stack, source="context")[0]  # (its G^(L), G)
        out["context"] = GL[:, 0].cpu().numpy()
    return out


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
    epi, paid, pred = [], [], {k: [] for k in rows[0][2]} if rows else {"code": []}
    for live, t, gl in rows:
        p = paid_returns(ep["rewards"], ep["lengths"], live, t, gamma, L)
        ok = ~np.isnan(p)
        epi += live[ok].tolist()
        paid += p[ok].tolist()
        for k, v in gl.items():
            pred[k] += v[ok].tolist()
    epi, paid = np.array(epi), np.array(paid)
    score = envs.normalized_score(run.cfg.env, ep["returns"])
    out = {"score": float(score.mean()), "score_se": evaluate.standard_error(score),
           "paid": float(paid.mean()), "decisions": int(len(paid))}  # fmt: skip
    for k, v in pred.items():  # code: the decoder's G^(L); context: the value read-out's
        v = np.array(v)
        gap = np.array([(v - paid)[epi == i].mean() for i in np.unique(epi)])
        pre = "" if k == "code" else "context_"
        out[pre + "predicted"] = float(v.mean())
        out[pre + "optimism"] = float(gap.mean())
        out[pre + "optimism_se"] = evaluate.standard_error(gap)
        out[pre + "corr"] = float(np.corrcoef(v, paid)[0, 1]) if len(v) > 2 else float("nan")
        out[pre + "optimism_per_episode"] = gap.tolist()
    return out


def main(args: OptimismConfig) -> dict:
    config.setup_process(args.threads)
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
    if any("context_predicted" in v for v in res.values()):  # the prior's value read-out
        md += ["", "The prior's value read-out (`--prior.value-loss`) of the same stacks:", "",
               "| setting | read-out G^(L) | paid G^(L) | read-out optimism | corr |",
               "|---|---|---|---|---|"]  # fmt: skip
        md += [f"| {k} | {v['context_predicted']:.2f} | {v['paid']:.2f} | "
               f"{v['context_optimism']:+.2f} ± {v['context_optimism_se']:.2f} | "
               f"{v['context_corr']:.2f} |" for k, v in res.items()]  # fmt: skip
    text = "\n".join(md) + "\n"
    print(text)
    sub = evaluate.folder_name(args.compare)  # one folder per list of settings, as evaluate's
    out = Path(args.out or Path(args.checkpoint) / "eval" / "optimism" / sub / f"seed{args.seed}")
    data.write_report(out / "optimism", {"slots": slots, **res}, text)
    return res


if __name__ == "__main__":
    try:
        main(tyro.cli(OptimismConfig))
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
