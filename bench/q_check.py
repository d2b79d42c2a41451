"""Does the search pick better macro-actions? Checked against the simulator (not a test).

    python bench/q_check.py --checkpoint runs/<run> [--episodes 24] [--pause-at 30 90 150]

The I-TAP agent itself (the run's planner, ``evaluate.decide``) drives R episodes. At a few
times it pauses, and for every paused state the root children of its own search tree (with
their tree scores ``G^(L) + gamma^L G(next)``, searched Q values and visit counts) and the
prior's greedy stack (the H = 0 choice) are *executed* from exact copies of the simulator
(``envs.clone_env``: same hidden force and force noise), each followed by the dataset's
behavior policy to the episode's end (``--horizon 0``; common random numbers across the
candidates of a state). That gives the true discounted Q of every candidate, so we can ask:
does the score, the searched Q or the visit count rank the candidates within a state, and is
the executed choice (the most-visited root child) better than the greedy stack? A second
rollout with other behavior-policy noise gives the noise ceiling: how much of the true Q's
spread within a state the candidate itself decides.
"""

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
import envs  # noqa: E402
import evaluate  # noqa: E402


@dataclass
class QCheckConfig:
    checkpoint: str
    """Run directory written by train.py (a Stochastic MuJoCo run)."""
    episodes: int = 24
    """Episodes driven by the I-TAP agent (spread over --regimes)."""
    pause_at: tuple[int, ...] = (30, 90, 150)
    """Primitive steps at which the agent pauses (states of episodes still running)."""
    regimes: tuple[float, ...] = (0.0, 2.5, 5.0)
    horizon: int = 0
    """Behavior-policy steps after the candidate's macro-action (0 = to the episode's end)."""
    seed: int = 1
    """Episode seeds (keep them apart from the evaluation seeds, 0)."""
    threads: int = 1
    out: str = ""
    """Save the per-candidate arrays here (.npz)."""


def within_corr(x, y, mask):
    """Mean over rows of the Pearson correlation of x and y over the row's ``mask`` entries
    (rows with fewer than 3 entries or no spread are skipped)."""
    m = mask.astype(float)
    n = m.sum(1, keepdims=True)
    xm = x - (x * m).sum(1, keepdims=True) / np.maximum(n, 1)
    ym = y - (y * m).sum(1, keepdims=True) / np.maximum(n, 1)
    num = (xm * ym * m).sum(1)
    den = np.sqrt((xm**2 * m).sum(1) * (ym**2 * m).sum(1))
    ok = (den > 1e-12) & (n[:, 0] >= 3)
    return float((num[ok] / den[ok]).mean()) if ok.any() else float("nan")


def behavior_actor(name: str):
    pdir = collect.POLICY_DIR / name
    scores = json.loads((pdir / "snapshots.json").read_text())
    _, medium, _ = collect.pick_snapshots(name, scores)
    return collect.load_actor(pdir / f"{medium}.pt")


def rollout_q(name, batch, live, acts, actor, steps, gamma, seed):
    """True discounted return of each candidate macro-action ``acts`` ``(P, S, L, a)`` from
    the states of ``batch.envs[live]``, then ``steps`` behavior-policy steps -> ``(P, S)``."""
    P, S, L = acts.shape[:3]
    sims = [envs.clone_env(name, batch.envs[i]) for i in live for _ in range(S)]
    alive = np.ones(P * S, dtype=bool)
    ret = np.zeros(P * S)
    g = torch.Generator().manual_seed(seed % 2**31)
    obs = np.zeros((P * S, batch.envs[0].observation_space.shape[0]))
    for k in range(L + steps):
        if not alive.any():
            break
        if k < L:
            a = acts[:, :, k].reshape(P * S, -1)
        else:  # the same policy noise for all candidates of a state (common random numbers)
            eps = torch.randn(P, 1, acts.shape[-1], generator=g).expand(-1, S, -1)
            a = actor.act(obs, eps=eps.reshape(P * S, -1))
        for i in np.flatnonzero(alive):
            obs[i], r, term, trunc, _ = sims[i].step(a[i])
            ret[i] += gamma**k * r
            alive[i] = not (term or trunc)
    for e in sims:
        e.close()
    return ret.reshape(P, S)


@torch.no_grad()
def main(args: QCheckConfig) -> dict:
    config.setup_process(args.threads)
    run = config.load_run(args.checkpoint)
    cfg, model = run.cfg, run.model
    name, L, gamma = cfg.env, cfg.macro_len, cfg.gamma
    if cfg.planner.tree_depth == 0:
        raise ValueError("q_check inspects the search tree: the run's planner has tree_depth 0")
    actor = behavior_actor(name)
    spec = envs.get_spec(name)
    regimes = [args.regimes[i % len(args.regimes)] for i in range(args.episodes)]
    batch = envs.EnvBatch(name, regimes, cfg.pomdp)
    seeds = evaluate.episode_seeds(args.seed, batch.num)
    T = max(args.pause_at) + 1
    hist = evaluate.History.start(batch, seeds, T + L, L)  # room for the last macro-action
    gens = evaluate.planner_generators(seeds)
    rec = {k: [] for k in "score q visits valid Q Q2 executed regime".split()}
    t = 0
    while t < T and not batch.done.all():
        live = np.flatnonzero(~batch.done)
        d = evaluate.decide(run, hist, live, t, cfg.planner, [gens[i] for i in live])
        if t in args.pause_at:
            plan, tree = d.plan, d.plan.tree
            kids = tree.children(np.zeros(len(live), dtype=np.int64))
            rows = np.arange(len(live))[:, None]
            node = model.node(d.obs, d.codes, d.pad, d.seen)
            greedy = model.greedy(node).unsqueeze(1)  # (P, 1, D): candidate 0
            stacks = torch.cat([greedy, torch.from_numpy(plan.root_stacks)], 1)
            acts = model.decode_current(node, stacks)["actions"].cpu().numpy()
            steps = args.horizon or spec.max_steps - t - L
            Q = rollout_q(name, batch, live, acts, actor, steps, gamma, args.seed * 31 + t)
            rec["Q2"].append(rollout_q(name, batch, live, acts, actor, steps, gamma, -1 - t))
            rec["Q"].append(Q)
            rec["valid"].append(tree.valid[rows, kids])
            rec["score"].append(tree.score[rows, kids])
            rec["q"].append(plan.q)
            rec["visits"].append(plan.visits.astype(float))
            same = (plan.root_stacks == plan.stack.cpu().numpy()[:, None]).all(-1)
            rec["executed"].append((same & tree.valid[rows, kids]).argmax(1))
            rec["regime"].append(np.array(batch.regimes)[live])
        actions = d.plan.actions.cpu().numpy()
        for j in range(L):
            hist.step(batch, live, actions[:, j], t)
            t += 1
    batch.close()
    res = {k: np.concatenate(v) for k, v in rec.items()}
    summary = report(res)
    if args.out:
        np.savez(args.out, **res)
    return summary


def report(d) -> dict:
    """Print and return the within-state rankings and the executed choice's true Q."""
    Q, valid, ex = d["Q"], d["valid"], d["executed"]
    P = len(Q)
    rows = np.arange(P)
    kids_Q = Q[:, 1:]  # column 0 is the greedy stack
    n_kids = valid.sum(1)
    mean_kid = (kids_Q * valid).sum(1) / np.maximum(n_kids, 1)
    best_kid = np.where(valid, kids_Q, -np.inf).max(1)
    executed = kids_Q[rows, ex]
    se = evaluate.standard_error
    out = {
        "states": P,
        "root_children": float(n_kids.mean()),
        "corr_score_Q": within_corr(d["score"], kids_Q, valid),
        "corr_searchQ_Q": within_corr(d["q"], kids_Q, valid),
        "corr_visits_Q": within_corr(d["visits"], kids_Q, valid),
        "noise_ceiling": within_corr(kids_Q, d["Q2"][:, 1:], valid),
        "Q_executed": float(executed.mean()),
        "Q_greedy": float(Q[:, 0].mean()),
        "Q_mean_child": float(mean_kid.mean()),
        "Q_best_child": float(best_kid.mean()),
        "executed_minus_greedy": [float((executed - Q[:, 0]).mean()), se(executed - Q[:, 0])],
        "executed_minus_mean_child": [float((executed - mean_kid).mean()), se(executed - mean_kid)],
    }
    print(f"{P} states of I-TAP's own episodes, {out['root_children']:.1f} root children each")
    print("within-state correlation with the true Q over the root children:")
    print(
        f"  tree score {out['corr_score_Q']:+.3f} | searched Q {out['corr_searchQ_Q']:+.3f} | "
        f"visits {out['corr_visits_Q']:+.3f} | noise ceiling {out['noise_ceiling']:+.3f}"
    )
    print(
        f"true Q: executed {out['Q_executed']:.2f} | greedy (H = 0) {out['Q_greedy']:.2f} | "
        f"mean root child {out['Q_mean_child']:.2f} | best root child {out['Q_best_child']:.2f}"
    )
    for k in ("executed_minus_greedy", "executed_minus_mean_child"):
        print(f"{k.replace('_', ' ')}: {out[k][0]:+.2f} +- {out[k][1]:.2f}")
    return out


if __name__ == "__main__":
    try:
        main(tyro.cli(QCheckConfig))
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
