import numpy as np
import pytest
import torch

import data
import rqvae
from synthetic import linear_episodes


def tiny_cfg(**kw):
    base = dict(obs_dim=4, act_dim=2, macro_len=2, context_len=3, **rqvae.RQVAE_PRESETS["tiny"])
    return rqvae.RQVAEConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def sampler():
    return data.ChunkSampler(linear_episodes(), L=2, c=3, gamma=0.99)


def test_residual_quantization_sums_nearest_and_straight_through():
    g = torch.Generator().manual_seed(0)
    codebook = torch.randn(8, 5, generator=g)
    z = torch.randn(3, 4, 5, generator=g, requires_grad=True)
    codes, partial, residuals = rqvae.residual_quantize(z, codebook, depth=3)
    assert codes.shape == (3, 4, 3) and partial.shape == (3, 3, 4, 5)
    torch.testing.assert_close(partial[-1], codebook[codes].sum(-2))  # partial sums add up
    torch.testing.assert_close(partial[1], codebook[codes[..., :2]].sum(-2))
    for l in range(3):  # each code is the nearest neighbour of its residual
        d = torch.cdist(residuals[l].reshape(-1, 5), codebook)
        assert torch.equal(d.argmin(-1), codes[..., l].reshape(-1))
        expect = z.detach() - (partial[l - 1] if l else 0)
        torch.testing.assert_close(residuals[l], expect)
    out = rqvae.straight_through(z, partial[-1])
    torch.testing.assert_close(out, partial[-1])
    out.sum().backward()
    torch.testing.assert_close(z.grad, torch.ones_like(z))


def test_gradients_reach_the_encoder(sampler):
    torch.manual_seed(0)
    model = rqvae.RQVAE(tiny_cfg())
    ch = sampler.sample(16, np.random.default_rng(0))
    loss, _ = rqvae.training_forward(model, ch.tokens, ch.pad, ch.valid)
    loss.backward()
    assert model.enc_in.weight.grad.abs().sum() > 0
    assert model.dec_in.weight.grad.abs().sum() > 0


def test_masked_returns_do_not_change_codes_and_encoder_is_causal(sampler):
    torch.manual_seed(0)
    model = rqvae.RQVAE(tiny_cfg()).eval()
    ch = sampler.sample(32, np.random.default_rng(1))
    z = model.encode_z(ch.tokens, ch.pad)
    x = ch.tokens.clone()
    x[..., 0] += torch.randn(x.shape[:-1])  # G anywhere
    x[:, -2:, 1] += 5.0  # G^(L) of current and next
    torch.testing.assert_close(model.encode_z(x, ch.pad), z)
    y = ch.tokens.clone()
    y[:, 1:-2, 1] += 5.0  # G^(L) of context tokens is visible
    assert not torch.allclose(model.encode_z(y, ch.pad), z)
    t = 2
    y = ch.tokens.clone()
    y[:, t + 1 :, 2:] += torch.randn(y[:, t + 1 :, 2:].shape)
    zy = model.encode_z(y, ch.pad)
    torch.testing.assert_close(zy[:, : t + 1], z[:, : t + 1])
    assert not torch.allclose(zy[:, t + 1 :], z[:, t + 1 :])


def test_ema_moves_used_codes_to_their_means_and_restarts_dead_codes():
    K = 4
    codebook = torch.tensor([[0.0, 0.0], [10.0, 10.0], [-5.0, 5.0], [50.0, 50.0]])
    cluster = torch.ones(K)
    embed_sum = codebook.clone()
    residuals = torch.tensor([[[1.0, 1.0], [1.2, 0.8], [9.0, 9.0]]])  # (D=1, N=3, d)
    codes = torch.tensor([[0, 0, 1]])
    valid = torch.ones(3, dtype=torch.bool)
    before = codebook.clone()
    for _ in range(200):
        rqvae.ema_update(codebook, cluster, embed_sum, residuals, codes, valid, 0.9, 1e-5)
    torch.testing.assert_close(codebook[0], torch.tensor([1.1, 0.9]), atol=1e-2, rtol=0)
    torch.testing.assert_close(codebook[1], torch.tensor([9.0, 9.0]), atol=1e-2, rtol=0)
    assert cluster[2] < 0.03 and cluster[3] < 0.03
    n = rqvae.restart_dead_codes(
        codebook, cluster, embed_sum, residuals[0], 0.03, torch.Generator().manual_seed(0)
    )
    assert n == 2
    for k in (2, 3):
        assert not torch.equal(codebook[k], before[k])
        assert any(torch.equal(codebook[k], r) for r in residuals[0])


def test_loss_weights_hit_exactly_the_intended_tokens():
    B, T, Fd = 2, 5, 3
    x = torch.zeros(B, T, Fd)
    valid = torch.ones(B, T, dtype=torch.bool)
    z = torch.zeros(B, T, 4)
    partial = torch.zeros(1, B, T, 4)
    for pos, alpha in ((T - 1, 1.0), (T - 2, 1.0), (0, 0.1), (2, 0.1)):
        x_hat = torch.zeros(B, T, Fd)
        x_hat[:, pos] = 1.0
        _, parts = rqvae.rqvae_loss(x_hat, x, valid, z, partial, alpha_tail=1.0, alpha_ctx=0.1)
        assert parts["recon"].item() == pytest.approx(alpha * B / (B * T))
    v = valid.clone()
    v[:, 0] = False
    x_hat = torch.zeros(B, T, Fd)
    x_hat[:, 0] = 1.0
    _, parts = rqvae.rqvae_loss(x_hat, x, v, z, partial)
    assert parts["recon"].item() == 0.0  # padding excluded
    w = rqvae.token_weights(valid, 1.0, 0.1)
    assert w[0].tolist() == pytest.approx([0.1, 0.1, 0.1, 1.0, 1.0])


def test_return_weight_scales_only_the_return_fields():
    B, T, Fd = 2, 4, 6  # features: G, G^(L), then four others
    x, valid = torch.zeros(B, T, Fd), torch.ones(B, T, dtype=torch.bool)
    z, partial = torch.zeros(B, T, 4), torch.zeros(1, B, T, 4)
    x_hat = torch.randn(B, T, Fd, generator=torch.Generator().manual_seed(0))
    loss = lambda xh, rw: rqvae.rqvae_loss(xh, x, valid, z, partial, return_weight=rw)[0]
    assert loss(x_hat, 1.0).item() == pytest.approx(
        (rqvae.token_weights(valid, 1.0, 0.1) * x_hat.pow(2).mean(-1)).sum().item() / (B * T)
    )
    grads = {}
    for rw in (1.0, 5.0):
        xh = x_hat.clone().requires_grad_()
        loss(xh, rw).backward()
        grads[rw] = xh.grad
    assert torch.allclose(grads[5.0][..., :2], 5 * grads[1.0][..., :2])
    assert torch.equal(grads[5.0][..., 2:], grads[1.0][..., 2:])  # the other fields as before
    no_returns = x_hat.clone()
    no_returns[..., :2] = 0
    assert loss(no_returns, 5.0).item() == pytest.approx(loss(no_returns, 1.0).item())


def train(sampler, depth, steps=150, seed=0):
    torch.manual_seed(seed)
    model = rqvae.RQVAE(tiny_cfg(depth=depth, codebook_size=16))
    opt = torch.optim.Adam(model.parameters(), 2e-3)
    rng, g = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
    for _ in range(steps):
        ch = sampler.sample(64, rng)
        loss, _ = rqvae.training_forward(model, ch.tokens, ch.pad, ch.valid, g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    ch = sampler.sample(1024, np.random.default_rng(99))
    with torch.no_grad():
        x_hat = model(ch.tokens, ch.pad, ch.valid)[1].x_hat
    m = ch.valid.unsqueeze(-1)
    mse = ((x_hat - ch.tokens) ** 2 * m)[..., 2:].sum() / (m.sum() * (x_hat.shape[-1] - 2))
    return mse.item(), model


def test_reconstruction_falls_below_variance_and_with_depth(sampler):
    # normalized tokens have unit variance per field, so 1.0 is "predict the mean"
    mse1, _ = train(sampler, depth=1)
    mse3, _ = train(sampler, depth=3)
    assert mse1 < 0.6
    assert mse3 < 0.85 * mse1


def test_planner_api_and_checkpoint_round_trip(sampler):
    torch.manual_seed(0)
    cfg = tiny_cfg(depth=2)
    norm = sampler.normalizer
    model = rqvae.RQVAE(cfg, norm.mean, norm.std).eval()
    ch = sampler.sample(6, np.random.default_rng(2))
    codes = model.encode(ch.tokens, ch.pad)
    assert codes.shape == (6, 5, 2) and codes.dtype == torch.long
    ctx = model.encode(ch.tokens[:, :3], ch.pad[:, :3])
    assert torch.equal(ctx, codes[:, :3])  # causal: the context encodes on its own
    obs_env = torch.from_numpy(norm.unnormalize(ch.tokens[:, 3].numpy())[:, 2:6])
    x, _ = model.decode(codes, ch.pad, obs_env)
    f = model.fields(x)
    assert f["actions"].shape == (6, 5, 2, 2) and f["obs"].shape == (6, 5, 4)
    prefix, _ = model.decode(codes[:, :4], ch.pad[:, :4], obs_env)
    torch.testing.assert_close(prefix, x[:, :4])  # current token from a causal prefix
    _, cache = model.decode(codes[:, :3], ch.pad[:, :3], obs_env)  # the context, once
    tail, _ = model.decode(codes[:, 3:], ch.pad[:, 3:], obs_env, cache, start=3)
    torch.testing.assert_close(tail, x[:, 3:], atol=1e-5, rtol=1e-5)  # cached == full
    # rows: only the last positions' outputs (the planner's node passes), the same cache
    last, cache2 = model.decode(codes[:, :3], ch.pad[:, :3], obs_env, rows=1)
    torch.testing.assert_close(last, x[:, 2:3], atol=1e-5, rtol=1e-5)
    none, cache0 = model.decode(codes[:, :3], ch.pad[:, :3], obs_env, rows=0)
    assert none.shape == (6, 0, x.shape[-1])
    for kv, kv2, kv0 in zip(cache, cache2, cache0):
        for a, b, z in zip(kv[0], kv2[0], kv0[0]):
            assert torch.equal(a, b) and torch.equal(a, z)
    tail0, _ = model.decode(codes[:, 3:], ch.pad[:, 3:], obs_env, cache0, start=3)
    torch.testing.assert_close(tail0, tail)
    # branches: the current token and three alternatives for the next side by side, each
    # the same as decoding (context, current, that alternative) as a sequence
    alt = torch.randint(cfg.codebook_size, (6, 3, 2))
    nopad = torch.zeros(6, 4, dtype=torch.bool)
    side, _ = model.decode(torch.cat([codes[:, 3:4], alt], 1), nopad, obs_env, cache0, start=3,
                           branches=3)  # fmt: skip
    assert side.shape == (6, 4, x.shape[-1])
    with pytest.raises(ValueError, match="3 branches need 1 \\+ 3 new tokens"):
        model.decode(codes[:, 3:4], nopad[:, :1], obs_env, cache0, start=3, branches=3)
    for j in range(3):
        seq = torch.cat([codes[:, :4], alt[:, j : j + 1]], 1)
        one, _ = model.decode(seq, ch.pad, obs_env)
        torch.testing.assert_close(side[:, [0, 1 + j]], one[:, 3:], atol=1e-5, rtol=1e-5)
    assert model.embed(codes).shape == (6, 5, cfg.code_dim)

    ckpt = model.checkpoint()
    back = rqvae.RQVAE.from_checkpoint(ckpt, expect=cfg).eval()
    torch.testing.assert_close(back.decode(codes, ch.pad, obs_env)[0], x)
    with pytest.raises(ValueError, match="another config.*depth"):
        rqvae.RQVAE.from_checkpoint(ckpt, expect=tiny_cfg(depth=3))


def test_prefix_attention_shares_a_cache_among_groups_of_rows():
    """The planner's candidates read their node's cache: row b attends to row b // g of each
    cached segment and to its own new keys (causally, or as ``own`` says) -- the softmax
    written out row by row, head by head."""
    torch.manual_seed(0)
    B, nh, T, hs = 12, 2, 3, 8
    q_, k_, v_ = (torch.randn(B, nh, T, hs) for _ in range(3))
    prefix = [(torch.randn(3, nh, 4, hs), torch.randn(3, nh, 4, hs)),  # 4 rows per cache row
              (torch.randn(6, nh, 1, hs), torch.randn(6, nh, 1, hs))]  # fmt: skip
    branches = torch.eye(T, dtype=torch.bool)
    branches[:, 0] = True  # a candidate and two continuations, each reading it and itself
    for T, own in ((1, None), (3, None), (3, branches)):  # (1: one new position, fused)
        q, k, v = q_[:, :, :T], k_[:, :, :T], v_[:, :, :T]
        allowed = torch.ones(T, T, dtype=torch.bool).tril() if own is None else own
        ref = torch.zeros(B, nh, T, hs)
        for b in range(B):
            K = torch.cat([pk[b // (B // len(pk))] for pk, _ in prefix] + [k[b]], 1)
            V = torch.cat([pv[b // (B // len(pv))] for _, pv in prefix] + [v[b]], 1)
            for n in range(nh):
                for t in range(T):
                    keep = torch.cat([torch.ones(5, dtype=torch.bool), allowed[t]])
                    w = torch.softmax((K[n][keep] @ q[b, n, t]) / hs**0.5, 0)
                    ref[b, n, t] = w @ V[n][keep]
        torch.testing.assert_close(rqvae.prefix_attention(q, k, v, prefix, own), ref)
    with pytest.raises(ValueError, match="cannot serve"):
        rqvae.prefix_attention(q, k, v, [(torch.randn(5, nh, 4, hs),) * 2])
