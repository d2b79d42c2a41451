"""Does the planner's score pick better macro-actions? Checked against the simulator (not a test).

    python bench/q_check.py --checkpoint runs/<run> [--episodes 24] [--horizon 150]

The H = 0 agent drives R episodes; at a few times it pauses and, for every paused state, the
prior's greedy stack and ``--candidates`` sampled stacks are scored exactly as
``mcts.build_tree`` scores them (``G^(L) + gamma^L G(next)`` over N outcomes). Each candidate
is then *executed* from a copy of the simulator state (same hidden force and force noise),
followed by ``--horizon`` steps of the dataset's behavior policy (common random numbers across
the candidates of a state). That gives the true discounted Q of every candidate, so we can
ask: does the predicted score rank candidates within a state, and does the top-scored one
beat the greedy one? A second rollout with other behavior-policy noise gives the noise
ceiling: how much of the true Q spread within a state the candidate itself decides.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import collect  # noqa: E402
import envs  # noqa: E402
import evaluate  # noqa: E402
import mcts  # noqa: E402
import train  # noqa: E402


def within_corr(x, y):
    """Mean over rows of the Pearson correlation of x and y along the last axis."""
    x = x - x.mean(1, keepdims=True)
    y = y - y.mean(1, keepdims=True)
    den = np.sqrt((x**2).sum(1) * (y**2).sum(1))
    ok = den > 0
    return float(((x * y).sum(1)[ok] / den[ok]).mean())


@torch.no_grad()
def main():
    p = argparse.ArgumentParser()
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--episodes", type=int, default=24, help="episodes driven by the H=0 agent")
    p.add_argument("--pause-at", type=int, nargs="+", default=[30, 90, 150])
    p.add_argument("--candidates", type=int, default=16)
    p.add_argument("--horizon", type=int, default=150)
    p.add_argument("--regimes", type=float, nargs="+", default=[0.0, 2.5, 5.0])
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", default="", help="save the per-candidate arrays (.npz)")
    args = p.parse_args()
    torch.set_num_threads(1)
    model, norm, saved = evaluate.load_run(args.checkpoint)
    cfg = train.from_dict(saved)
    pl, rq = cfg.planner, model.rq
    L, c, gamma = cfg.macro_len, cfg.context_len, cfg.gamma
    name = saved["env"]
    spec = envs.get_spec(name)
    scores = json.loads((Path("policies") / name / "snapshots.json").read_text())
    _, medium, _ = collect.pick_snapshots(name, scores)
    actor = collect.load_actor(Path("policies") / name / f"{medium}.pt")

    regimes = [args.regimes[i % len(args.regimes)] for i in range(args.episodes)]
    batch = envs.EnvBatch(name, regimes)
    R, T = batch.num, max(args.pause_at) + 1
    obs_h = np.zeros((R, T + L + 1, spec.obs_dim), np.float32)
    act_h = np.zeros((R, T + L, spec.act_dim), np.float32)
    rew_h = np.zeros((R, T + L))
    obs_h[:, 0] = batch.reset([args.seed * 1000 + i for i in range(R)])
    gens = [torch.Generator().manual_seed(args.seed * 1000 + i) for i in range(R)]
    h0 = mcts.PlannerConfig(**{**vars(pl), "tree_depth": 0})
    keys = "pred pred2 crn crn2 GL Gn Gcur logit Q Q2 GLtrue regime".split()
    rec = {k: [] for k in keys}
    t = 0
    while t < T and not batch.done.all():
        live = np.flatnonzero(~batch.done)
        tok, pad = evaluate.context_tokens(obs_h[live], act_h[live], rew_h[live], t, L, c, gamma)
        tok = norm.normalize(tok)
        tok[pad] = 0.0
        codes = rq.encode(torch.from_numpy(tok), torch.from_numpy(pad))
        obs = torch.from_numpy(obs_h[live, t])
        padt = torch.from_numpy(pad)
        if t in args.pause_at:
            node = model.node(obs, codes, padt)
            P, S, N = len(live), args.candidates, pl.n_outcomes
            g = torch.Generator().manual_seed(args.seed * 7 + t)
            u = torch.rand(P, S, codes.shape[-1], generator=g)
            cand, logit = model.sample(node, S, 1, u, pl.sample_temperature, pl.sample_top)
            stacks = torch.cat([model.greedy(node).unsqueeze(1), cand], 1)  # greedy first
            lp = model.prior.log_prob_from(node["h"], stacks)
            shape = (P, S + 1, N, codes.shape[-1])
            score = lambda uo: mcts.score_candidates(model, node, stacks, uo, pl)[0]
            pred, GL, Gn, _ = mcts.score_candidates(
                model, node, stacks, torch.rand(shape, generator=g), pl
            )
            Gn = Gn.mean(-1)
            # the same with fresh outcome draws, and with draws shared by a state's candidates
            # (common random numbers), twice
            pred2 = score(torch.rand(shape, generator=g))
            crn = [score(torch.rand(P, 1, *shape[2:], generator=g).expand(shape)) for _ in "ab"]
            rec["pred2"].append(pred2.numpy())
            rec["crn"].append(crn[0].numpy())
            rec["crn2"].append(crn[1].numpy())
            # decoded macro-actions of all candidates, one decoder call (P, S+1, L, a)
            f = model._decode(node, stacks.unsqueeze(2))
            acts = f["actions"][:, :, 0].clamp(-1, 1).numpy()
            rec["Gcur"].append(f["G"][:, :, 0].numpy())  # the current token's own decoded G
            Q, GLt = rollout_q(name, batch, live, acts, actor, args, gamma, L, args.seed * 31 + t)
            # the noise ceiling: the same candidates, another draw of the behavior policy's noise
            rec["Q2"].append(rollout_q(name, batch, live, acts, actor, args, gamma, L, -1 - t)[0])
            for k, v in (("pred", pred), ("GL", GL), ("Gn", Gn), ("logit", lp)):
                rec[k].append(v.numpy())
            rec["Q"].append(Q)
            rec["GLtrue"].append(GLt)
            rec["regime"].append(np.array(batch.regimes)[live])
        actions = mcts.plan(model, obs, codes, padt, h0, [gens[i] for i in live]).actions.numpy()
        for j in range(L):
            evaluate.step_logged(batch, live, actions[:, j], t, obs_h, act_h, rew_h)
            t += 1
    batch.close()
    d = {k: np.concatenate(v) for k, v in rec.items()}
    report(d)
    if args.out:
        np.savez(args.out, **d)


def rollout_q(name, batch, live, acts, actor, args, gamma, L, seed):
    """True discounted return of each candidate macro-action then the behavior policy."""
    P, S = acts.shape[:2]
    sims = [envs.clone_env(name, batch.envs[i]) for i in live for _ in range(S)]
    alive = np.ones(P * S, dtype=bool)
    ret = np.zeros(P * S)
    GL = np.zeros(P * S)
    g = torch.Generator().manual_seed(seed % 2**31)
    obs = None
    for k in range(L + args.horizon):
        if k < L:
            a = acts[:, :, k].reshape(P * S, -1)
        else:
            # the same policy noise for all candidates of a state (common random numbers)
            eps = torch.randn(P, 1, acts.shape[-1], generator=g).expand(-1, S, -1)
            a = actor.act(obs, eps=eps.reshape(P * S, -1))
        obs = np.zeros((P * S, batch.envs[0].observation_space.shape[0]))
        for i in np.flatnonzero(alive):
            o, r, term, trunc, _ = sims[i].step(a[i])
            obs[i] = o
            ret[i] += gamma**k * r
            if k < L:
                GL[i] += gamma**k * r
            alive[i] = not (term or trunc)
    for e in sims:
        e.close()
    return ret.reshape(P, S), GL.reshape(P, S)


def report(d):
    pred, Q = d["pred"], d["Q"]
    P = len(Q)
    best = pred[:, 1:].argmax(1) + 1
    rows = np.arange(P)
    print(f"{P} states, {Q.shape[1] - 1} sampled candidates + the greedy stack each")
    print(f"within-state corr(pred score, true Q): {within_corr(pred, Q):+.3f}")
    print(f"within-state corr(pred G^(L), true G^(L)): {within_corr(d['GL'], d['GLtrue']):+.3f}")
    Gn_true = Q - d["GLtrue"]
    print(f"within-state corr(pred G_next, true rest): {within_corr(d['Gn'], Gn_true):+.3f}")
    print(f"within-state corr(current token G, true Q): {within_corr(d['Gcur'], Q):+.3f}")
    print(f"within-state corr(prior log-prob, true Q): {within_corr(d['logit'], Q):+.3f}")
    print(f"across-state corr(pred, Q) of greedy: {np.corrcoef(pred[:, 0], Q[:, 0])[0, 1]:+.3f}")
    print(
        f"true Q  greedy {Q[:, 0].mean():.2f} | sampled mean {Q[:, 1:].mean():.2f} | "
        f"top-scored sample {Q[rows, best].mean():.2f} | best possible {Q.max(1).mean():.2f}"
    )
    diff = Q[rows, best] - Q[:, 0]
    print(f"top-scored minus greedy: {diff.mean():+.2f} +- {diff.std() / np.sqrt(P):.2f}")
    redo = within_corr(pred, d["pred2"])
    print(f"within-state corr(pred, pred with fresh outcomes): {redo:+.3f}")
    print(
        f"  same with common outcome draws: {within_corr(d['crn'], d['crn2']):+.3f}; "
        f"corr(crn score, true Q) {within_corr(d['crn'], Q):+.3f}"
    )
    print(
        f"spread within a state: G^(L) {d['GL'][:, 1:].std(1).mean():.2f}, "
        f"G_next {d['Gn'][:, 1:].std(1).mean():.2f}, "
        f"true G^(L) {d['GLtrue'][:, 1:].std(1).mean():.3f}"
    )
    ceiling = within_corr(Q, d["Q2"])
    print(
        f"noise ceiling: within-state corr(true Q, true Q with other policy noise) {ceiling:+.3f}"
    )
    spread = Q[:, 1:].std(1).mean()
    print(f"true-Q spread within a state {spread:.2f}, predicted {pred[:, 1:].std(1).mean():.2f}")


if __name__ == "__main__":
    main()
