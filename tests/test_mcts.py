import dataclasses

import numpy as np
import pytest
import torch

import data
import evaluate
import mcts
from synthetic import tiny_latent_model


class Fake:
    """An analytic PlannerModel with D = 1. A stack's code k has G^(L) = value[k % len] and
    prior log-probability logp[k % len]; outcomes add ``next_scale * value[outcome % len]``.
    Codes are drawn as floor(u * K): with a huge K no two samples ever repeat."""

    def __init__(self, value, logp=None, K=2**30, next_scale=0.0):
        self.value = torch.as_tensor(value, dtype=torch.float64)
        self.logp = torch.zeros_like(self.value) if logp is None else torch.as_tensor(logp).double()
        self.K, self.next_scale = K, next_scale
        self.calls, self.nodes = [], []

    def _v(self, k):
        return self.value[k % len(self.value)].float()

    def node(self, obs, ctx, pad, seen=None):
        self.nodes.append((ctx.clone(), pad.clone(), None if seen is None else seen.clone(), obs))
        return {"obs": obs}

    def sample(self, node, n_coarse, n_complete, u, temperature, top):
        k = (u[..., 0] * self.K).long()
        k = k[:, ::n_complete].repeat_interleave(n_complete, 1).unsqueeze(-1)
        self.calls.append(k.clone())
        return k, self.logp[k[..., 0] % len(self.logp)].float()

    def greedy(self, node):
        return torch.zeros(node["obs"].shape[0], 1, dtype=torch.long)

    def sample_outcomes(self, node, stacks, n, u, temperature, top):
        return (u * self.K).long()

    def decode_candidates(self, node, stacks, outcomes, source="code"):
        v = self._v(stacks[..., 0])  # value=context: G^(L) -v, G -2v (the reverse order)
        G = self.next_scale * self._v(outcomes[..., 0])
        obs = node["obs"][:, None, None] + stacks.float().unsqueeze(2)  # remembers the path
        value = v if source == "code" else (-v, -2 * v)
        return value, G, obs.expand(*outcomes.shape[:3], -1)

    def current_values(self, node, stacks):  # G: its own value, and 10 per code below 5
        v = self._v(stacks[..., 0])
        return v, v + 10.0 * (stacks[..., 0] % 5 == 0).float()

    def macro_action(self, node, stack):
        return stack.float().unsqueeze(-1).expand(-1, 3, 2)


def roots(R, c=2, obs_dim=2):
    return (
        torch.zeros(R, obs_dim),
        torch.zeros(R, c, 1, dtype=torch.long),
        torch.ones(R, c, dtype=bool),
    )


def gens(seeds):
    return [torch.Generator().manual_seed(s) for s in seeds]


def cfg(**kw):
    return mcts.PlannerConfig(**{**mcts.PLANNER_PRESETS["paper"], **kw})


def test_node_counts_and_keeping():
    model = Fake(np.random.default_rng(0).normal(size=997))
    obs, ctx, pad = roots(3)
    tree = mcts.build_tree(model, obs, ctx, pad, cfg(), gens([0, 1, 2]))
    # M*J = 16 distinct -> keep 8; B = 4 -> keep 2 per node
    assert tree.n_slots == [0, 8, 2, 2]
    for h, n in ((1, 8), (2, 16), (3, 32)):
        assert (tree.valid[:, tree.level == h].sum(1) == n).all()
    # every kept root child scores at least as high as every dropped candidate
    cand = model.calls[0].reshape(3, 16)
    scores = model._v(cand)
    kept = torch.from_numpy(tree.stack[:, tree.level == 1, 0])
    for r in range(3):
        kept_scores = model._v(kept[r])
        dropped = [s for k, s in zip(cand[r], scores[r]) if k not in kept[r]]
        assert min(kept_scores) >= max(dropped)
    assert (tree.parent[:, tree.level == 2] >= 1).all()


@pytest.mark.parametrize(
    "value, seen", [("full", "steps"), ("blind", "steps"), ("full", "rewards"), ("full", "obs")]
)
def test_the_context_slides_inside_the_tree(value, seen):
    """A child's context is its parent's shifted by one plus the edge's stack (and its pad
    and the context's [G^(L), o, r_1..r_L, o_2..o_L] shifted likewise, the edge's decoded
    G^(L), the parent's observation, L equal rewards with that G^(L) and the L - 1
    observations on the line to the child's appended): (o', ctx[1:] + [k]) (DESIGN.md "The
    context slides inside the tree"); a model may pass the prefixes [G^(L), o, r] and [G^(L),
    o] of that layout."""
    model = Fake(np.random.default_rng(0).normal(size=997))
    R, c, L = 2, 3, 3
    F = {"obs": 3, "rewards": 3 + L, "steps": data.seen_width(2, L)}[seen]  # obs_dim 2
    ctx = torch.randint(0, 50, (R, c, 1))
    pad = torch.tensor([[True, True, False], [False, False, False]])
    context = torch.randn(R, c, F)
    obs = torch.randn(R, 2)
    planner = cfg(value=value, macro_len=L)
    tree = mcts.build_tree(model, obs, ctx, pad, planner, gens([0, 1]), context)
    assert len(model.nodes) == 3  # H = 3 levels: the root, then its children, grandchildren
    assert torch.equal(model.nodes[0][2], context)
    for h in (1, 2):  # the nodes of level h + 1 are the kept children of level h
        parent_ctx, parent_pad, parent_seen, parent_obs = model.nodes[h - 1]
        child_ctx, child_pad, child_seen, child_obs = model.nodes[h]
        W = parent_ctx.shape[0] // R
        K = child_ctx.shape[0] // (R * W)
        p_ctx = parent_ctx.reshape(R, W, 1, c, 1).expand(-1, -1, K, -1, -1).reshape(R, -1, c, 1)
        p_pad = parent_pad.reshape(R, W, 1, c).expand(-1, -1, K, -1).reshape(R, -1, c)
        edges = torch.from_numpy(tree.stack[:, tree.level == h])  # (R, W*K, 1)
        child_ctx, child_pad = child_ctx.reshape(R, -1, c, 1), child_pad.reshape(R, -1, c)
        assert torch.equal(child_ctx[:, :, :-1], p_ctx[:, :, 1:])
        assert torch.equal(child_ctx[:, :, -1], edges)
        assert torch.equal(child_pad[:, :, :-1], p_pad[:, :, 1:]) and not child_pad[..., -1].any()
        per_child = lambda x: x.reshape(R, W, 1, *x.shape[1:]).expand(-1, -1, K, *x.shape[1:])
        p_seen = per_child(parent_seen).reshape(R, -1, c, F)
        child_seen = child_seen.reshape(R, -1, c, F)
        assert torch.equal(child_seen[:, :, :-1], p_seen[:, :, 1:])
        ok = tree.valid[:, tree.level == h]
        edge_gl = model._v(edges[..., 0])  # the edge's own decoded G^(L) (blind: not shuffled)
        assert torch.allclose(child_seen[:, :, -1, 0][ok], edge_gl[ok])
        # the edge was played from its parent node's observation
        assert torch.equal(child_seen[:, :, -1, 1:3], per_child(parent_obs).reshape(R, -1, 2))
        if seen != "obs":  # r (1 + gamma + gamma^2) = G^(L), the same r at each step
            r = child_seen[:, :, -1, 3 : 3 + L]
            assert torch.allclose(r, r[..., :1].expand_as(r))
            assert torch.allclose(r[..., 0][ok] * (1 + 0.99 + 0.99**2), edge_gl[ok])
        if seen == "steps":  # o + k/L (o' - o), k = 1 .. L-1: thirds from the parent to the child
            o0 = per_child(parent_obs).reshape(R, -1, 1, 2)
            o1 = child_obs.reshape(R, -1, 1, 2)
            want = o0 + torch.tensor([[1 / 3], [2 / 3]]) * (o1 - o0)
            got = child_seen[:, :, -1, 3 + L :].reshape(R, -1, L - 1, 2)
            torch.testing.assert_close(got, want)


def test_duplicates_merged_before_keeping():
    model = Fake([0.0, 1.0, 2.0], K=3)  # only 3 distinct stacks exist
    obs, ctx, pad = roots(2)
    tree = mcts.build_tree(model, obs, ctx, pad, cfg(tree_depth=1), gens([0, 1]))
    kids = tree.stack[:, tree.valid[0] | tree.valid[1]]
    assert (tree.valid[:, tree.level == 1].sum(1) == 2).all()  # ceil(0.5 * 3)
    for r in range(2):
        ks = tree.stack[r, tree.valid[r], 0]
        assert len(set(ks.tolist())) == len(ks) and set(ks.tolist()) == {1, 2}
    assert kids.shape[-1] == 1
    np.testing.assert_allclose(tree.prior[:, tree.valid[0]].sum(1), 1.0)


def test_the_model_runs_on_the_live_nodes_only(monkeypatch):
    """A slot its parent did not keep (here: 3 distinct stacks of 16 keep 2 of 8 root slots)
    is not passed to the model, and the tree is the one the model would give on every slot."""
    obs, ctx, pad = roots(2)
    full = Fake(np.random.default_rng(0).normal(size=5), K=5, next_scale=0.3)
    with monkeypatch.context() as m:
        m.setattr(mcts, "live_rows", lambda ok, device: None)  # every slot runs
        ref = mcts.plan(full, obs, ctx, pad, cfg(), gens([0, 1]))
    live = Fake(np.random.default_rng(0).normal(size=5), K=5, next_scale=0.3)
    out = mcts.plan(live, obs, ctx, pad, cfg(), gens([0, 1]))
    n_live = [len(n[0]) for n in live.nodes]
    assert [len(n[0]) for n in full.nodes] == [2, 16, 32] and n_live[0] == 2
    assert n_live[1] == ref.tree.valid[:, ref.tree.level == 1].sum() < 16
    assert n_live[2] == ref.tree.valid[:, ref.tree.level == 2].sum() < 32
    for name in ("valid", "N"):
        np.testing.assert_array_equal(getattr(out.tree, name), getattr(ref.tree, name))
    ok = ref.tree.valid
    for name in ("stack", "score", "Q", "prior"):
        np.testing.assert_allclose(getattr(out.tree, name)[ok], getattr(ref.tree, name)[ok])
    assert torch.equal(out.stack, ref.stack)


def test_keep_count_rounding():
    assert mcts.keep_count(16, 0.5) == 8
    assert mcts.keep_count(4, 0.1) == 1
    assert mcts.keep_count(3, 0.5) == 2
    assert mcts.keep_count(64, 0.1) == 7


def test_visits_sum_and_q_is_the_mean_of_backed_up_values():
    model = Fake(np.random.default_rng(1).normal(size=101), next_scale=0.5)
    obs, ctx, pad = roots(2)
    c = cfg(iterations=60)
    tree = mcts.build_tree(model, obs, ctx, pad, c, gens([3, 4]))
    init_q = tree.Q.copy()
    mcts.search(tree, c)
    d = c.gamma**c.macro_len
    assert (tree.N[:, tree.level == 1].sum(1) == 60).all()
    seen = tree.N > 0
    np.testing.assert_array_equal(tree.Q[~seen], init_q[~seen])  # untouched: Q = score
    leaf = tree.level == tree.num_levels
    np.testing.assert_allclose(tree.Q[:, leaf][seen[:, leaf]], tree.score[:, leaf][seen[:, leaf]])
    for node in np.flatnonzero((tree.level >= 1) & ~leaf):
        kids = tree.first_child[node] + np.arange(tree.n_slots[tree.level[node] + 1])
        # a parent's visits are its children's, and every value through it was G^(L) + d *
        # the value through the child it went on to: N Q = N G^(L) + d sum_children N Q
        np.testing.assert_array_equal(tree.N[:, node], tree.N[:, kids].sum(1))
        below = (tree.N[:, kids] * tree.Q[:, kids]).sum(1)
        np.testing.assert_allclose(
            tree.N[:, node] * tree.Q[:, node], tree.N[:, node] * tree.GL[:, node] + d * below,
            rtol=1e-9, atol=1e-9,
        )  # fmt: skip


def test_backup_values_by_hand():
    Q = np.array([0.0, 5.0, 5.0, 5.0])
    N = np.zeros(4, dtype=np.int64)
    GL = np.array([0.0, 1.0, 2.0, 0.0])
    score = np.array([0.0, 10.0, 20.0, 30.0])
    values = mcts.backup(Q, N, GL, score, np.array([1, 2]), discount=0.5)
    np.testing.assert_allclose(values, [1 + 0.5 * 20, 20])
    np.testing.assert_allclose(Q, [0, 11, 20, 5])
    mcts.backup(Q, N, GL, score, np.array([1]), discount=0.5)  # 1 is now a leaf
    np.testing.assert_allclose(Q[1], (11 + 10) / 2)
    assert N.tolist() == [0, 2, 1, 0]


def test_puct_score_by_hand_and_no_nan():
    q, n, p, Ns = 0.2, 3, 0.7, 4
    c1, c2 = 1.25, 19652.0
    expect = q + (c1 + np.log((Ns + c2 + 1) / c2)) * np.sqrt(Ns) / (1 + n) * p
    np.testing.assert_allclose(mcts.puct_score(q, Ns, n, p, c1, c2), expect)
    assert np.isfinite(mcts.puct_score(0.0, 0.0, 0.0, 1.0, c1, c2))
    qn = mcts.minmax(np.full(5, 3.0), np.ones(5, bool))
    assert np.isfinite(qn).all() and (qn == 0).all()
    # a tree whose nodes each keep one child searches without NaN
    model = Fake([1.0, 1.0])
    obs, ctx, pad = roots(1)
    out = mcts.plan(model, obs, ctx, pad, cfg(n_coarse=1, n_proposals=1, iterations=5), gens([0]))
    assert np.isfinite(out.q).all() and out.visits.sum() == 5


def root_visits(model, c, seed=0):
    obs, ctx, pad = roots(1)
    out = mcts.plan(model, obs, ctx, pad, c, gens([seed]))
    kids = out.tree.children(np.zeros(1, dtype=np.int64))[0]
    return out, out.tree.stack[0, kids, 0], out.visits[0]


def test_uniform_prior_deterministic_returns_picks_the_best_child():
    value = np.random.default_rng(2).normal(size=1009)
    out, stacks, visits = root_visits(Fake(value), cfg(tree_depth=1, iterations=100))
    best = stacks[np.argmax(value[stacks % 1009])]
    assert out.stack[0, 0].item() == best


def test_sharp_prior_equal_returns_follows_the_prior():
    logp = np.zeros(1009)
    logp[::7] = 8.0  # codes divisible by 7 are the prior's favourites
    model = Fake(np.ones(1009), logp=logp, K=1009)
    c = cfg(tree_depth=1, iterations=100, n_coarse=16, keep_frac=1.0, puct_temperature=1.0)
    out, stacks, visits = root_visits(model, c, seed=5)
    favoured = stacks % 7 == 0
    assert favoured.any() and not favoured.all()
    assert out.stack[0, 0].item() % 7 == 0
    assert visits[favoured].sum() > 0.9 * visits.sum()


def test_higher_c1_spreads_visits():
    value = np.random.default_rng(3).normal(size=1009)
    entropy = []
    for c1 in (0.05, 5.0):
        _, _, visits = root_visits(Fake(value), cfg(tree_depth=1, iterations=100, c1=c1))
        p = visits[visits > 0] / visits.sum()
        entropy.append(-(p * np.log(p)).sum())
    assert entropy[1] > entropy[0] + 0.3


def test_batch_of_roots_equals_separate_calls_and_seeds_repeat():
    value = np.random.default_rng(4).normal(size=503)
    c = cfg(iterations=30)
    obs, ctx, pad = roots(3)
    batch = mcts.plan(Fake(value, next_scale=0.3), obs, ctx, pad, c, gens([7, 8, 9]))
    for r, seed in enumerate([7, 8, 9]):
        one = mcts.plan(Fake(value, next_scale=0.3), obs[:1], ctx[:1], pad[:1], c, gens([seed]))
        np.testing.assert_array_equal(one.tree.stack[0], batch.tree.stack[r])
        np.testing.assert_array_equal(one.tree.N[0], batch.tree.N[r])
        np.testing.assert_allclose(one.tree.Q[0], batch.tree.Q[r])
        assert torch.equal(one.stack[0], batch.stack[r])
    again = mcts.plan(Fake(value, next_scale=0.3), obs, ctx, pad, c, gens([7, 8, 9]))
    np.testing.assert_array_equal(again.tree.stack, batch.tree.stack)
    assert torch.equal(again.stack, batch.stack)


def test_tree_depth_zero_is_greedy():
    obs, ctx, pad = roots(2)
    out = mcts.plan(Fake([1.0]), obs, ctx, pad, cfg(tree_depth=0), gens([0, 1]))
    assert out.tree is None and (out.stack == 0).all() and out.actions.shape == (2, 3, 2)


def test_real_models_plan_without_shape_errors():
    torch.manual_seed(0)
    model = tiny_latent_model(obs_dim=5, act_dim=2, macro_len=3, context_len=4, depth=2)
    R = 3
    obs = torch.randn(R, 5)
    ctx = torch.randint(model.rq.cfg.codebook_size, (R, 4, 2))
    pad = torch.tensor([[True, True, False, False], [False] * 4, [True] * 4])
    c = mcts.PlannerConfig(**{**mcts.PLANNER_PRESETS["tiny"], "n_completions": 2, "macro_len": 3})
    out = mcts.plan(model, obs, ctx, pad, c, gens(range(R)))
    assert out.stack.shape == (R, 2) and out.actions.shape == (R, 3, 2)
    assert out.actions.abs().max() <= 1.0
    assert out.visits.sum(1).tolist() == [c.iterations] * R
    greedy = mcts.plan(model, obs, ctx, pad, mcts.PlannerConfig(tree_depth=0), gens(range(R)))
    assert greedy.stack.shape == (R, 2)
    fresh = model.node(obs, ctx, pad)  # the plan's root pass, as the diagnostics reuse it
    for p in (out, greedy):
        assert torch.equal(p.root["h"], fresh["h"]) and torch.equal(p.root["obs"], obs)
    for h in (1, 2):  # the decoder's G of the leaves' own tokens (at h = 1 the root's too)
        leaf = mcts.plan(model, obs, ctx, pad, dataclasses.replace(
            c, leaf_value="current", tree_depth=h), gens(range(R)))  # fmt: skip
        assert leaf.actions.shape == (R, 3, 2) and leaf.visits.sum(1).tolist() == [c.iterations] * R
    node, stacks = model.node(obs, ctx, pad), ctx[:, :3]  # any stacks as candidates
    GL, G = model.current_values(node, stacks)
    current = model.decode_current(node, stacks)
    assert torch.allclose(GL, current["GL"]) and torch.allclose(G, current["G"])


def test_minmax_spans_the_valid_edges():
    q = np.array([1.0, 1.5, 2.0, 100.0])
    ok = np.array([True, True, True, False])
    np.testing.assert_allclose(mcts.minmax(q, ok)[:3], [0.0, 0.5, 1.0])


def test_value_blind_shuffles_scores_among_a_nodes_own_candidates():
    x = torch.arange(12.0).reshape(2, 6)
    ok = torch.tensor([[True, True, False, True, False, True], [True] * 6])
    keys = torch.rand(2, 6, generator=torch.Generator().manual_seed(0))
    y = mcts.shuffle_within(x, ok, keys)
    assert torch.equal(y[~ok], x[~ok])  # not-kept slots keep their values
    for r in range(2):  # a permutation of the row's own ok values
        assert sorted(y[r][ok[r]].tolist()) == sorted(x[r][ok[r]].tolist())
    assert not torch.equal(y, x)
    model = Fake(np.random.default_rng(0).normal(size=997))
    obs, ctx, pad = roots(2)
    full = mcts.build_tree(model, obs, ctx, pad, cfg(tree_depth=1), gens([0, 1]))
    blind = mcts.build_tree(model, obs, ctx, pad, cfg(tree_depth=1, value="blind"), gens([0, 1]))
    # the same level-1 candidates are drawn; blind keeps a value-blind subset of them
    assert np.array_equal(model.calls[0], model.calls[1])
    kept = lambda t: sorted(t.stack[0, t.valid[0], 0].tolist())
    assert kept(full) != kept(blind)  # full keeps the top scores; blind keeps others too


def test_root_greedy_puts_the_greedy_stack_among_the_root_candidates():
    value = np.random.default_rng(3).normal(size=997)
    value[0] = 10.0  # the greedy code (0 for Fake) scores best: it must be kept, ranked first
    obs, ctx, pad = roots(3)
    plain_model, model = Fake(value), Fake(value)
    plain = mcts.build_tree(plain_model, obs, ctx, pad, cfg(), gens([0, 1, 2]))
    tree = mcts.build_tree(model, obs, ctx, pad, cfg(root_greedy=True), gens([0, 1, 2]))
    first = lambda t: t.stack[:, t.level == 1, 0]
    assert (first(tree)[:, 0] == 0).all() and not (first(plain) == 0).any()
    # the sampled candidates are the same draws as without it
    assert torch.equal(model.calls[0], plain_model.calls[0])


def test_prior_weight_discounts_what_the_prior_finds_unlikely():
    # codes that remember a high G^(L) are the prior's unlikely ones (value = -logp)
    rng = np.random.default_rng(4)
    logp = -rng.exponential(3.0, size=997)
    model = Fake(-logp, logp)
    obs, ctx, pad = roots(2)
    c = cfg(tree_depth=1)
    plain = mcts.build_tree(model, obs, ctx, pad, c, gens([0, 1]))
    weighted = mcts.build_tree(
        model, obs, ctx, pad, cfg(tree_depth=1, prior_weight=2.0), gens([0, 1])
    )
    assert torch.equal(model.calls[0], model.calls[1])  # the same candidates
    cand = model.calls[0][..., 0]  # (2, 16)
    l = model.logp[cand % 997].float()
    for r in range(2):
        on = weighted.valid[r] & (weighted.level == 1)
        # each kept child's G^(L) and score: remembered G^(L) + 2 (l - max l), exactly
        k = torch.from_numpy(weighted.stack[r, on, 0])
        want = model._v(k) + 2.0 * (model.logp[k % 997].float() - l[r].max())
        assert torch.allclose(torch.from_numpy(weighted.GL[r, on]), want)
        assert torch.allclose(torch.from_numpy(weighted.score[r, on]), want)
        # plain keeps the unlikely stacks (high G^(L)); weighted keeps the likely ones
        lp = lambda t: model.logp[t.stack[r, t.valid[r] & (t.level == 1), 0] % 997].mean()
        assert lp(weighted) > lp(plain)
    assert (mcts.prior_penalty(l) <= 0).all() and (mcts.prior_penalty(l).amax(1) == 0).all()


def test_outcome_risk_scores_the_mean_less_the_outcomes_spread():
    v = torch.tensor([[1.0, 2.0], [3.0, 0.0]])
    G = torch.tensor([[[0.0, 2.0, 4.0, 6.0], [3.0, 3.0, 3.0, 3.0]], [[1.0, -1.0, 1.0, -1.0]] * 2])
    assert torch.allclose(mcts.outcome_score(v, G, 0.5), v + 0.5 * G.mean(-1))
    # std over the four values v + 0.5 G: sqrt(5) / 2, 0 | 0.5, 0.5
    want = v + 0.5 * G.mean(-1) - 2.0 * torch.tensor([[5**0.5 / 2, 0.0], [0.5, 0.5]])
    assert torch.allclose(mcts.outcome_score(v, G, 0.5, risk=2.0), want)
    # in the tree: the same candidates, each kept child scored mean - risk * std of its outcomes
    model = Fake(np.random.default_rng(6).normal(size=997), next_scale=1.0)
    obs, ctx, pad = roots(2)
    c = cfg(tree_depth=1, outcome_risk=1.5)
    mcts.build_tree(model, obs, ctx, pad, cfg(tree_depth=1), gens([0, 1]))
    tree = mcts.build_tree(model, obs, ctx, pad, c, gens([0, 1]))
    assert torch.equal(model.calls[0], model.calls[1])
    gen = gens([0, 1])  # each root's stream: the candidates' uniforms, then the outcomes'
    mcts.uniforms(gen, (1, 16, 1))
    out = (mcts.uniforms(gen, (1, 16, c.n_outcomes, 1)) * model.K).long().reshape(2, 16, -1)
    cand = model.calls[1][..., 0]
    want = mcts.outcome_score(model._v(cand), model._v(out), c.gamma**c.macro_len, 1.5)
    for r in range(2):
        on = tree.valid[r] & (tree.level == 1)
        k = torch.from_numpy(tree.stack[r, on, 0])
        got = {int(a): float(b) for a, b in zip(k, torch.from_numpy(tree.score[r, on]))}
        mine = {int(cand[r, j]): float(want[r, j]) for j in range(16)}
        assert len(got) == 8 and all(got[k] == pytest.approx(mine[k], abs=1e-5) for k in got)
        # the kept 8 are the best 8 by the risk-averse score
        assert min(got.values()) >= sorted(mine.values())[-8] - 1e-5
    with pytest.raises(ValueError, match="outcome-risk"):
        mcts.check_config(cfg(outcome_risk=1.0, value="gl-only"))
    with pytest.raises(ValueError, match="outcome-risk"):
        mcts.check_config(cfg(outcome_risk=-1.0))


def test_value_context_scores_with_the_models_context_return():
    model = Fake(np.random.default_rng(5).normal(size=997))
    obs, ctx, pad = roots(2)
    code = mcts.build_tree(model, obs, ctx, pad, cfg(tree_depth=1), gens([0, 1]))
    read = mcts.build_tree(model, obs, ctx, pad, cfg(tree_depth=1, value="context"), gens([0, 1]))
    on = lambda t: t.valid & (t.level == 1)
    # the same candidates; each kept child's G^(L) is the context read-out's (Fake: -value)
    assert torch.equal(model.calls[0], model.calls[1])
    for r in range(2):
        k = torch.from_numpy(read.stack[r, on(read)[r], 0])
        np.testing.assert_allclose(read.GL[r, on(read)[r]], -model._v(k).numpy(), rtol=1e-6)
        np.testing.assert_allclose(read.score[r, on(read)[r]], -2 * model._v(k).numpy(), 1e-6)
        worst_kept = read.GL[r, on(read)[r]].min()
        assert (-model._v(model.calls[0][r, :, 0]).numpy() >= worst_kept - 1e-6).sum() == len(k)
    assert not np.array_equal(code.stack[:, 1:], read.stack[:, 1:])


def test_leaf_value_current_scores_only_the_last_level_by_its_decoded_return():
    model = Fake(np.random.default_rng(6).normal(size=997), next_scale=1.0)
    counted, outcomes = [], model.sample_outcomes
    model.sample_outcomes = lambda node, s, *a: counted.append(s.shape) or outcomes(node, s, *a)
    obs, ctx, pad = roots(2)
    paper = mcts.build_tree(model, obs, ctx, pad, cfg(), gens([0, 1]))
    n_paper = len(counted)
    leaf = mcts.build_tree(model, obs, ctx, pad, cfg(leaf_value="current"), gens([0, 1]))
    assert n_paper == 3 and len(counted) == n_paper + 2  # no outcomes at the last level
    assert torch.equal(model.calls[0], model.calls[3])  # the same root candidates
    above = paper.level < 3
    for key in ("stack", "score", "GL", "valid"):  # the levels above the leaves: the paper's
        np.testing.assert_array_equal(getattr(paper, key)[:, above], getattr(leaf, key)[:, above])
    on = leaf.valid & (leaf.level == 3)
    k = torch.from_numpy(leaf.stack[on][:, 0])
    _, G = model.current_values(None, k[:, None])
    np.testing.assert_allclose(leaf.score[on], G.numpy(), rtol=1e-6)
    np.testing.assert_allclose(leaf.GL[on], model._v(k).numpy(), rtol=1e-6)
    assert (leaf.score[on] != leaf.GL[on]).any()  # G, not G^(L): the leaves keep by it
    with pytest.raises(ValueError, match="leaf_value current"):
        mcts.check_config(cfg(leaf_value="current", value="gl-only"))


def test_compare_reads_booleans():
    base = mcts.PlannerConfig()
    assert evaluate.apply_overrides(base, "root_greedy=true").root_greedy
    assert not evaluate.apply_overrides(base, "root_greedy=False").root_greedy
    with pytest.raises(ValueError, match="root_greedy=true or root_greedy=false"):
        evaluate.apply_overrides(base, "root_greedy=yes")


def test_act_depth_executes_the_decoded_prefix_of_the_chosen_stack():
    torch.manual_seed(0)
    model = tiny_latent_model(obs_dim=5, act_dim=2, macro_len=3, context_len=4, depth=3)
    obs, ctx = torch.randn(2, 5), torch.randint(model.rq.cfg.codebook_size, (2, 4, 3))
    pad = torch.zeros(2, 4, dtype=torch.bool)
    for depth in (0, 2):
        full = mcts.plan(model, obs, ctx, pad, cfg(tree_depth=depth), gens([0, 1]))
        coarse = mcts.plan(model, obs, ctx, pad, cfg(tree_depth=depth, act_depth=1), gens([0, 1]))
        assert torch.equal(coarse.stack, full.stack)  # the same choice, another decode
        want = model.macro_action(model.node(obs, ctx, pad), full.stack[:, :1])
        torch.testing.assert_close(coarse.actions, want)
        assert not torch.allclose(coarse.actions, full.actions)


def test_act_mean_executes_the_mean_over_prior_completions_of_the_first_code():
    torch.manual_seed(0)
    model = tiny_latent_model(obs_dim=5, act_dim=2, macro_len=3, context_len=4, depth=3)
    obs, ctx = torch.randn(2, 5), torch.randint(model.rq.cfg.codebook_size, (2, 4, 3))
    pad = torch.zeros(2, 4, dtype=torch.bool)
    node = model.node(obs, ctx, pad)
    for depth in (0, 2):
        full = mcts.plan(model, obs, ctx, pad, cfg(tree_depth=depth), gens([0, 1]))
        mean = mcts.plan(model, obs, ctx, pad, cfg(tree_depth=depth, act_mean=8), gens([0, 1]))
        assert torch.equal(mean.stack, full.stack)  # the same choice, another decode
        assert not torch.allclose(mean.actions, full.actions)
    # H = 0 draws nothing before: the completions are those of the roots' first uniforms
    greedy = mcts.plan(model, obs, ctx, pad, cfg(tree_depth=0), gens([0, 1])).stack
    u = mcts.uniforms(gens([0, 1]), (8, 3))
    done = model.complete(node, greedy[:, :1], 8, u, (1.0,), (0.25,))
    assert (done[..., 0] == greedy[:, :1]).all() and len(done[0, :, 1:].unique()) > 1
    mean = mcts.plan(model, obs, ctx, pad, cfg(tree_depth=0, act_mean=8), gens([0, 1]))
    torch.testing.assert_close(mean.actions, model.macro_action(node, done).mean(1))
    # completions at temperature 0 are the greedy stack's: their mean is its decode
    cold = cfg(tree_depth=0, act_mean=4, sample_temperature=(0.0,))
    out = mcts.plan(model, obs, ctx, pad, cold, gens([0, 1]))
    torch.testing.assert_close(out.actions, model.macro_action(node, greedy))
