import dataclasses
import itertools
import math

import numpy as np
import pytest
import torch

import data
import prior
import rqvae
from synthetic import tiny_latent_model


def tiny(**kw):
    base = dict(obs_dim=2, codebook_size=8, depth=2, context_len=3, **prior.PRIOR_PRESETS["tiny"])
    return prior.PriorConfig(**{**base, **kw})


def markov_codes(n, T, K, seed):
    """Stacks from a known chain: k1 ~ P1[k1_prev], k2 ~ P2[k1]. -> codes, entropy rate."""
    rng = np.random.default_rng(seed)
    P1 = rng.dirichlet(np.full(K, 0.3), K)
    P2 = rng.dirichlet(np.full(K, 0.3), K)
    draw = lambda P, rows: (rng.random((len(rows), 1)) > P[rows].cumsum(-1)).sum(-1).clip(0, K - 1)
    w, v = np.linalg.eig(P1.T)
    pi = np.real(v[:, np.argmax(np.real(w))])
    pi /= pi.sum()
    codes = np.zeros((n, T, 2), dtype=np.int64)
    k = rng.choice(K, size=n, p=pi)
    for t in range(T):
        k = draw(P1, k)
        codes[:, t] = np.stack([k, draw(P2, k)], -1)
    H = lambda P: -(P * np.log(P + 1e-30)).sum(-1)
    return torch.from_numpy(codes), float(pi @ H(P1) + pi @ H(P2))


def fit(cfg, codes, steps, obs=None, seed=0, lr=3e-3):
    torch.manual_seed(seed)
    model = prior.build(cfg)
    opt = torch.optim.Adam(model.parameters(), lr)
    n, T, _ = codes.shape
    g = torch.Generator().manual_seed(seed)
    pad = torch.zeros(n, T, dtype=torch.bool)
    obs = torch.zeros(n, cfg.obs_dim) if obs is None else obs
    for _ in range(steps):
        i = torch.randint(n, (128,), generator=g)
        out = prior.prior_nll(model(codes[i], pad[i], obs[i]), codes[i], ~pad[i])
        opt.zero_grad()
        out["nll"].backward()
        opt.step()
    return model.eval()


def test_learns_a_markov_chain_well_below_uniform():
    K = 8
    codes, entropy = markov_codes(6000, 5, K, seed=0)
    cfg = tiny(codebook_size=K, context_len=3)
    model = fit(cfg, codes[:5000], 300)
    test = codes[5000:]
    pad = torch.zeros(test.shape[:2], dtype=torch.bool)
    with torch.no_grad():
        out = prior.prior_nll(model(test, pad, torch.zeros(len(test), 2)), test, ~pad)
    nll_later = out["per_position"][1:].mean().item()  # position 0 has no history
    assert entropy < 0.7 * 2 * math.log(K)  # the chain is far from uniform
    assert nll_later < 0.8 * 2 * math.log(K)
    assert nll_later < entropy + 0.25
    assert out["bits_per_code"] > 0


def stack_log_prob(model, h, stacks):
    """The plain definition: sum over depths of the head's log-softmax at each stack's code,
    h ``(N, w)``, stacks ``(N, m, D)`` -> ``(N, m)``."""
    h = h.unsqueeze(1).expand(-1, stacks.shape[1], -1)
    partial = prior.shallower_sums(model.code_emb(stacks))
    lp = 0
    for l in range(stacks.shape[-1]):
        logp = torch.log_softmax(model.head_logits(h, partial[:, :, l], l), -1)
        lp = lp + logp.gather(-1, stacks[..., l : l + 1]).squeeze(-1)
    return lp


def test_stack_probabilities_sum_to_one():
    torch.manual_seed(0)
    cfg = tiny(codebook_size=4, depth=2)
    model = prior.build(cfg).eval()
    stacks = torch.tensor(list(itertools.product(range(4), repeat=2)))  # (16, 2)
    N = 3
    obs = torch.randn(N, 2)
    ctx = torch.randint(4, (N, 3, 2))
    pad = torch.tensor([[True, False, False], [False] * 3, [True, True, False]])
    h, cache = model.context_state(obs, ctx, pad)
    lp = stack_log_prob(model, h, stacks.expand(N, -1, -1))
    torch.testing.assert_close(lp.exp().sum(-1), torch.ones(N))
    h_next = model.next_state(cache, ctx[:, 0], obs)
    lp_next = stack_log_prob(model, h_next, stacks.expand(N, -1, -1))
    torch.testing.assert_close(lp_next.exp().sum(-1), torch.ones(N))
    # teacher forcing (the training loss) agrees with the planner's query
    full = torch.cat([ctx, stacks[5].expand(N, 1, 2)], 1)
    logits = model(
        torch.cat([full, full[:, :1]], 1), torch.cat([pad, torch.zeros(N, 2, dtype=bool)], 1), obs
    )
    tf = torch.log_softmax(logits[:, 3], -1)
    expect = tf[:, 0].gather(-1, stacks[5, :1].expand(N, 1)) + tf[:, 1].gather(
        -1, stacks[5, 1:].expand(N, 1)
    )
    torch.testing.assert_close(lp[:, 5], expect.squeeze(-1))


def test_causal_over_positions():
    torch.manual_seed(0)
    model = prior.build(tiny()).eval()
    codes = torch.randint(8, (4, 5, 2))
    pad = torch.zeros(4, 5, dtype=torch.bool)
    obs = torch.randn(4, 2)
    a = model(codes, pad, obs)
    b_codes = codes.clone()
    b_codes[:, 3:] = torch.randint(8, (4, 2, 2))
    b = model(b_codes, pad, obs)
    torch.testing.assert_close(a[:, :3], b[:, :3])
    assert not torch.allclose(a[:, 4], b[:, 4])
    # within a position, depth 1 does not see the stack's own codes
    c_codes = codes.clone()
    c_codes[:, 2, 0] = (codes[:, 2, 0] + 1) % 8
    c = model(c_codes, pad, obs)
    torch.testing.assert_close(a[:, 2, 0], c[:, 2, 0])
    assert not torch.allclose(a[:, 2, 1], c[:, 2, 1])


def test_context_helps_with_hidden_regimes():
    """Two regimes step the code by +1 or +3; one past code cannot tell them apart."""
    K, n, T = 8, 800, 8
    g = np.random.default_rng(0)
    step = np.where(np.arange(n) % 2 == 0, 1, 3)
    start = g.integers(K, size=n)
    k = (start[:, None] + step[:, None] * np.arange(T)[None]) % K
    noise = g.random((n, T)) < 0.1
    k = np.where(noise, g.integers(K, size=(n, T)), k)
    codes = torch.from_numpy(np.stack([k, np.zeros_like(k)], -1))

    def current_nll(c):
        cfg = tiny(codebook_size=K, context_len=c)
        chunks = codes[:, T - (c + 2) :]
        model = fit(cfg, chunks[:700], 250)
        test = chunks[700:]
        pad = torch.zeros(test.shape[:2], dtype=torch.bool)
        with torch.no_grad():
            out = prior.prior_nll(model(test, pad, torch.zeros(len(test), 2)), test, ~pad)
        return out["per_position"][c].item()  # the current macro step, the planner's query

    assert current_nll(6) < current_nll(1) - 0.3


def test_top_k_temp_cat():
    g = torch.Generator().manual_seed(0)
    logits = torch.tensor([[2.0, 1.0, 0.5, 0.0, -1.0, -3.0, 0.2, 1.5]])
    s = prior.top_k_temp_cat(logits, 1.0, 3, g, num_samples=4000)
    assert set(s.unique().tolist()) <= {0, 7, 1}
    s = prior.top_k_temp_cat(logits, 1.0, 0.25, g, num_samples=10)  # fraction: top 2
    assert set(s.unique().tolist()) <= {0, 7}
    cold = prior.top_k_temp_cat(logits, 1e-4, 8, g, num_samples=200)
    assert (cold == 0).all()
    assert (prior.top_k_temp_cat(logits, 0.0, 8, g, 3) == 0).all()
    T = 2.0
    s = prior.top_k_temp_cat(logits, T, 3, g, num_samples=40000)
    freq = torch.bincount(s.flatten(), minlength=8).float() / s.numel()
    expect = torch.softmax(logits[0, [0, 1, 7]] / T, -1)
    torch.testing.assert_close(freq[[0, 1, 7]], expect, atol=0.01, rtol=0)
    a = prior.top_k_temp_cat(logits, 1.0, 4, torch.Generator().manual_seed(5), 20)
    b = prior.top_k_temp_cat(logits, 1.0, 4, torch.Generator().manual_seed(5), 20)
    assert torch.equal(a, b)


def test_batched_sampling_shapes_greedy_and_seeding():
    torch.manual_seed(0)
    model = prior.build(tiny(depth=3)).eval()
    N = 5
    obs, ctx = torch.randn(N, 2), torch.randint(8, (N, 3, 3))
    pad = torch.zeros(N, 3, dtype=torch.bool)
    h, _ = model.context_state(obs, ctx, pad)
    u = torch.rand(N, 8, 3, generator=torch.Generator().manual_seed(1))
    temps, tops = (1.0, 0.5, 0.5), (4, 4, 2)
    s1, lp1 = model.sample_from(h, 4, 2, temps, tops, u)
    s2, lp2 = model.sample_from(h, 4, 2, temps, tops, u.clone())
    assert s1.shape == (N, 8, 3) and lp1.shape == (N, 8)
    assert torch.equal(s1, s2) and torch.equal(lp1, lp2)  # the uniforms decide the draw
    assert torch.equal(s1[:, 0::2, 0], s1[:, 1::2, 0])  # J completions share the coarse code
    torch.testing.assert_close(lp1, stack_log_prob(model, h, s1))  # untempered
    greedy, lp_g = model.sample_from(h, 1, 1, 0.0, 1, torch.zeros(N, 1, 3))
    assert torch.equal(greedy[:, 0, 0], model.head_logits(h, None, 0).argmax(-1))
    torch.testing.assert_close(lp_g, stack_log_prob(model, h, greedy))
    with pytest.raises(ValueError, match="per-depth"):
        model.sample_from(h, 2, 1, (1.0, 1.0), 0.25, u[:, :2])


def test_checkpoint_round_trip_and_mismatch_with_rqvae():
    torch.manual_seed(0)
    cfg = tiny()
    model = prior.build(cfg).eval()
    back = prior.load(model.checkpoint(), expect=cfg).eval()
    codes = torch.randint(8, (2, 5, 2))
    pad = torch.zeros(2, 5, dtype=torch.bool)
    obs = torch.randn(2, 2)
    torch.testing.assert_close(back(codes, pad, obs), model(codes, pad, obs))
    rq = rqvae.RQVAEConfig(obs_dim=2, context_len=3, codebook_size=8, depth=2)
    prior.check_compatible(cfg, rq)
    with pytest.raises(
        ValueError, match="codebook_size=16 does not match the RQ-VAE's codebook_size=8"
    ):
        prior.check_compatible(tiny(codebook_size=16), rq)
    with pytest.raises(ValueError, match="depth"):
        prior.check_compatible(tiny(depth=1), rq)
    with pytest.raises(ValueError, match="another config"):
        prior.load(model.checkpoint(), expect=tiny(width=64))


FIELDS = {"context_returns": [0], "context_obs": [1, 2], "context_rewards": [3, 4, 5],
          "context_step_obs": [6, 7, 8, 9]}  # fmt: skip
"""The features of ``seen`` each option reads: ``[G^(L), o, r_1..r_3, o_2, o_3]`` for a
2-dim observation and L = 3 (``data.seen_features``)."""


@pytest.mark.parametrize(
    "flags, feature",
    [
        (dict(context_returns=True), 0),
        (dict(context_obs=True), 1),
        (dict(context_returns=True, context_obs=True), 2),
        (dict(context_returns=True, context_obs=True), 0),
        (dict(context_rewards=True), 4),
        (dict(context_obs=True, context_step_obs=True), 8),
    ],
)
def test_the_prior_reads_only_what_it_saw_of_the_context(flags, feature):
    """Each option reads its own features of ``seen`` (``FIELDS``), and position t+1 reads
    token t's for context tokens only: not at pads, not the current token's (masked as in
    the encoder), never earlier positions; a feature the prior does not read moves
    nothing."""
    torch.manual_seed(0)
    cfg = tiny(macro_len=3, **flags)  # c = 3: tokens 0-2 context, 3 current, 4 next
    stats = dict(gl_stats=(1.0, 2.0), r_stats=(0.5, 2.0))
    model = prior.build(cfg, torch.zeros(2), torch.full((2,), 2.0), **stats).eval()
    codes, obs = torch.randint(8, (2, 5, 2)), torch.randn(2, 2)
    pad = torch.tensor([[True, False, False, False, False], [False] * 5])
    width = data.seen_width(2, 3)
    seen = torch.randn(2, 5, width) * 10
    one = torch.zeros(width)
    one[feature] = 5.0
    read = {f for k, fs in FIELDS.items() if flags.get(k) for f in fs}
    with torch.no_grad():
        base = model(codes, pad, obs, seen)
        moved = lambda t, row=1: model(codes, pad, obs, seen + one * ((torch.arange(5) == t) * (
            torch.arange(2) == row)[:, None])[..., None])  # fmt: skip
        for f in range(width):
            other = torch.zeros(width)
            other[f] = 5.0
            changed = not torch.allclose(model(codes, pad, obs, seen + other), base)
            assert changed == (f in read), f
        for t in (3, 4):  # the current and the next token's are never read
            torch.testing.assert_close(moved(t), base)
        torch.testing.assert_close(moved(0, row=0), base)  # a pad's
        for t in range(3):  # a context token's moves exactly the positions after it
            diff = (moved(t) - base).abs().amax((-1, -2))
            assert (diff[1, t + 1 :] > 0).all() and (diff[1, : t + 1] == 0).all()
            assert (diff[0] == 0).all()
        back = prior.load(model.checkpoint(), expect=cfg).eval()
        torch.testing.assert_close(back(codes, pad, obs, seen), base)
    with pytest.raises(ValueError, match="pass seen"):
        model(codes, pad, obs)
    np.testing.assert_allclose(prior.return_stats(np.array([-np.e + 1, np.e - 1])), (0.0, 1.0))


@pytest.mark.parametrize("reads", [False, True])
def test_latent_model_cached_queries_match_full_passes(reads):
    torch.manual_seed(0)
    model = tiny_latent_model(
        context_returns=reads,
        context_obs=reads,
        obs_dim=2,
        act_dim=2,
        macro_len=2,
        context_len=3,
        depth=2,
        codebook_size=8,
        n_layer=2,
        dropout=0.0,
    )
    rq, pr = model.rq, model.prior
    P, S, n = 3, 4, 2
    obs, ctx = torch.randn(P, 2), torch.randint(8, (P, 3, 2))
    pad = torch.tensor([[True, False, False], [False] * 3, [True] * 3])
    seen = torch.randn(P, 3, 3)
    node = model.node(obs, ctx, pad, seen)
    stacks = torch.randint(8, (P, S, 2))
    outcomes = torch.randint(8, (P, S, n, 2))
    GL, G, o = model.decode_candidates(node, stacks, outcomes)
    torch.testing.assert_close(model.current_return(node, stacks), GL, atol=1e-5, rtol=1e-5)
    acts = model.macro_action(node, stacks[:, 0])
    nopad = torch.zeros(P, 2, dtype=torch.bool)
    for s in range(S):
        for j in range(n):
            codes = torch.cat([ctx, stacks[:, s : s + 1], outcomes[:, s, j : j + 1]], 1)
            x, _ = rq.decode(codes, torch.cat([pad, nopad], 1), obs)
            f = rq.fields(x)
            torch.testing.assert_close(GL[:, s], f["GL"][:, 3], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(G[:, s, j], f["G"][:, 4], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(o[:, s, j], f["obs"][:, 4], atol=1e-5, rtol=1e-5)
            if s == 0:
                torch.testing.assert_close(
                    acts, f["actions"][:, 3].clamp(-1, 1), atol=1e-5, rtol=1e-5
                )
    # a candidate's macro-action is read from its decode_candidates pass; any other stack (here
    # in row 0 only) is decoded afresh, and the answer is the same either way
    fresh = {k: v for k, v in node.items() if k != "decoded"}
    other = stacks[:, 1].clone()
    other[0] = next(x for x in torch.cartesian_prod(torch.arange(8), torch.arange(8))
                    if not (stacks[0] == x).all(-1).any())  # fmt: skip
    for q in (stacks[:, 1], other):
        torch.testing.assert_close(model.macro_action(node, q), model.macro_action(fresh, q),
                                   atol=1e-5, rtol=1e-5)  # fmt: skip
    u = torch.rand(P, S, n, 2, generator=torch.Generator().manual_seed(0))
    out = model.sample_outcomes(node, stacks, n, u, 1.0, 1.0)
    _, cache = pr.context_state(obs, ctx, pad, seen)
    for s in range(S):
        h = pr.next_state(cache, stacks[:, s], obs)
        ref, _ = pr.sample_from(h, n, 1, 1.0, 1.0, u[:, s])
        assert torch.equal(out[:, s], ref)


def test_latent_model_without_what_it_saw_reads_its_own_reconstruction():
    """A node of a prior that reads ``seen`` but is given none (the benches' calls) uses the
    decoder's G^(L) and observations of the context codes, its G^(L) in L equal per-step
    shares and its later observations on the line to the next token's (the last context
    token's: to the current observation)."""
    torch.manual_seed(0)
    kw = dict(obs_dim=2, act_dim=2, macro_len=3, context_len=3, depth=2, codebook_size=8)
    flags = dict(context_returns=True, context_obs=True, context_rewards=True,
                 context_step_obs=True)  # fmt: skip
    model = tiny_latent_model(**flags, **kw)
    obs, ctx = torch.randn(3, 2), torch.randint(8, (3, 3, 2))
    pad = torch.tensor([[True, False, False], [False] * 3, [True] * 3])
    f = model.rq.fields(model.rq.decode(ctx, pad, obs)[0])
    r = f["GL"].unsqueeze(-1).expand(-1, -1, 3) / (1 + 0.99 + 0.99**2)
    nxt = torch.cat([f["obs"][:, 1:], obs[:, None]], 1)
    later = [f["obs"] + k / 3 * (nxt - f["obs"]) for k in (1, 2)]
    own = torch.cat([f["GL"].unsqueeze(-1), f["obs"], r, *later], -1)
    h = lambda seen=None: model.node(obs, ctx, pad, seen)["h"]
    torch.testing.assert_close(h(), h(own))
    assert not torch.allclose(h(), h(own + 3))


def test_action_loss_is_a_read_out_of_the_current_state_that_hears_the_context():
    """``action_loss``: ``loss = nll + w * action_mse`` of a linear read-out of the current
    position's state; trained on actions that only a context code tells (its parity), the
    read-out learns them; the paper's prior (off) has no read-out and its loss is the NLL."""
    plain = prior.build(tiny())
    assert not hasattr(plain, "act_head")
    codes, pad = torch.randint(8, (4, 5, 2)), torch.zeros(4, 5, dtype=torch.bool)
    out = prior.loss(plain, codes, pad, torch.zeros(4, 2), ~pad)
    assert "action_mse" not in out and out["loss"] is out["nll"]
    with pytest.raises(ValueError, match="action_size"):
        prior.build(tiny(action_loss=1.0))
    torch.manual_seed(0)
    cfg = tiny(action_loss=2.0, action_size=3)
    model = prior.build(cfg)
    c = cfg.context_len
    codes = torch.randint(8, (512, c + 2, 2))
    target = (codes[:, 1, 0] % 2).float().mul(2).sub(1).unsqueeze(-1).expand(-1, 3)  # +-1
    pad, obs = torch.zeros(512, c + 2, dtype=torch.bool), torch.zeros(512, 2)
    mask = ~pad
    mask[0, c] = False  # a padded current token counts for nothing
    out = prior.loss(model, codes, pad, obs, mask, actions=target)
    h = model.states(codes, pad, obs)
    want = prior.action_mse(model.act_head(h[:, c]), target, mask[:, c].float())
    torch.testing.assert_close(out["action_mse"], want)
    torch.testing.assert_close(out["loss"], out["nll"] + 2.0 * want)
    opt = torch.optim.Adam(model.parameters(), 3e-3)
    for _ in range(300):
        out = prior.loss(model, codes, pad, obs, mask, actions=target)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
    assert out["action_mse"].item() < 0.1  # from ~1: the state carries the context's code


def test_value_loss_reads_the_return_from_the_context_and_the_actions():
    """``value_loss``: ``loss = nll + w * value_mse`` of an MLP read-out of (the current
    state, the current macro-action); trained on a G^(L) that is the first action (+-1) times
    a sign only the context's codes tell, it learns it (so it hears the context, not only
    the actions), in env units."""
    with pytest.raises(ValueError, match="action_size"):
        prior.build(tiny(value_loss=1.0))
    torch.manual_seed(0)
    cfg = tiny(value_loss=2.0, action_size=3)
    stats = ((5.0, 20.0), (2.0, 4.0))  # means, stds of (G^(L), G)
    model = prior.build(cfg, value_stats=stats)
    assert not hasattr(prior.build(tiny()), "value_head")
    c = cfg.context_len
    pad, obs = torch.zeros(128, c + 2, dtype=torch.bool), torch.zeros(128, 2)

    def batch():  # G^(L) = 5 + 2 s a_1, G = 20 - 4 s a_2; s = +-1 told by the context's codes
        codes, acts = torch.randint(8, (128, c + 2, 2)), torch.randint(2, (128, 3)) * 2.0 - 1
        bit = torch.randint(2, (128, 1))
        codes[:, :c, 0] = codes[:, :c, 0] // 2 * 2 + bit
        s = bit[:, 0] * 2.0 - 1
        return codes, acts, torch.stack([5.0 + 2.0 * s * acts[:, 0], 20 - 4 * s * acts[:, 1]], -1)

    codes, acts, GL = batch()
    mask = ~pad
    mask[0, c] = False  # a padded current token counts for nothing
    with pytest.raises(ValueError, match="value loss"):
        prior.loss(model, codes, pad, obs, mask)
    out = prior.loss(model, codes, pad, obs, mask, current=(acts, GL))
    h = model.states(codes, pad, obs)[:, c]
    z = model.value_z(h, acts)
    want = ((z - (GL - torch.tensor(stats[0])) / torch.tensor(stats[1])) ** 2).mean(-1)[1:].mean()
    torch.testing.assert_close(out["value_mse"], want)
    torch.testing.assert_close(out["loss"], out["nll"] + 2.0 * want)
    v = model.context_value(h, acts)
    torch.testing.assert_close(v[0], z[:, 0] * 2 + 5)
    torch.testing.assert_close(v[1], z[:, 1] * 4 + 20)
    opt = torch.optim.Adam(model.parameters(), 3e-3)
    for _ in range(500):
        codes, acts, GL = batch()
        out = prior.loss(model, codes, pad, obs, ~pad, current=(acts, GL))
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
    assert out["value_mse"].item() < 0.2  # from ~1: neither input alone tells the sign
    # the same actions after the other context sign are predicted the other way
    flipped = codes.clone()
    flipped[:, :c, 0] = flipped[:, :c, 0] ^ 1
    with torch.no_grad():
        v = model.context_value(model.states(codes, pad, obs)[:, c], acts)
        w = model.context_value(model.states(flipped, pad, obs)[:, c], acts)
    assert ((v[0] - 5) * (w[0] - 5) < 0).float().mean() > 0.9
    assert ((v[1] - 20) * (w[1] - 20) < 0).float().mean() > 0.9


def test_the_planner_reads_the_value_read_out_of_the_candidates_decoded_actions():
    """``decode_candidates(source="context")``: the read-out of the node's state and each
    candidate's decoded, clipped macro-action; the outcomes decode the same either way; a
    prior without the read-out is a clear error."""
    torch.manual_seed(0)
    model = tiny_latent_model(obs_dim=3, act_dim=2, macro_len=2, context_len=2, codebook_size=8)
    obs, ctx, pad = torch.randn(4, 3), torch.randint(8, (4, 2, 2)), torch.zeros(4, 2).bool()
    stacks, outcomes = torch.randint(8, (4, 5, 2)), torch.randint(8, (4, 5, 3, 2))
    with pytest.raises(ValueError, match="--prior.value-loss"):
        model.decode_candidates(model.node(obs, ctx, pad), stacks, outcomes, source="context")
    cfg = dataclasses.replace(model.prior.cfg, value_loss=1.0, action_size=4)
    model.prior = prior.build(cfg, value_stats=((3.0, 30.0), (2.0, 9.0))).eval()
    node = model.node(obs, ctx, pad)
    code, *nxt = model.decode_candidates(node, stacks, outcomes)
    (GL, G), *nxt2 = model.decode_candidates(node, stacks, outcomes, source="context")
    acts = model.decode_current(node, stacks)["actions"].flatten(-2)  # clipped
    want = model.prior.context_value(node["h"].unsqueeze(1).expand(-1, 5, -1), acts)
    torch.testing.assert_close(GL, want[0])
    torch.testing.assert_close(G, want[1])
    assert not torch.allclose(GL, code)
    with pytest.raises(ValueError, match="'code' or 'context'"):
        model.decode_candidates(node, stacks, outcomes, source="full")
    for a, b in zip(nxt, nxt2):
        torch.testing.assert_close(a, b)


def test_depth_weights_weigh_each_depths_nll_in_the_loss():
    torch.manual_seed(0)
    codes, pad = torch.randint(8, (6, 5, 2)), torch.zeros(6, 5, dtype=torch.bool)
    pad[0, :2] = True
    obs = torch.randn(6, 2)
    model = prior.build(tiny(depth_weights=(1.0, 0.25)))
    out = prior.loss(model, codes, pad, obs, ~pad)
    torch.testing.assert_close(out["loss"], out["nll_d1"] + 0.25 * out["nll_d2"])
    torch.testing.assert_close(out["nll"], out["nll_d1"] + out["nll_d2"])
    out["loss"].backward()  # the weighted sum is what trains
    assert model.head[2].weight.grad.abs().sum() > 0
    one = prior.build(tiny(depth_weights=(0.5,)))  # one number for every depth
    out = prior.loss(one, codes, pad, obs, ~pad)
    torch.testing.assert_close(out["loss"], 0.5 * out["nll"])
