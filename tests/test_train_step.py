"""The fast training steps compute what the plain formulas compute (tiny preset, no dropout).

Each reference below is the textbook form the fast code replaced: the full squared distance
for the codes, a one-hot matmul for the EMA statistics, the depth head on the concatenation
``[h, depth, partial]``, per-batch encoding of stage 2's targets and the per-tensor AdamW.
"""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import data
import prior
import rqvae
import train
from synthetic import linear_episodes


@pytest.fixture(scope="module")
def sampler():
    return data.ChunkSampler(linear_episodes(n=30, T=40), L=2, c=3, gamma=0.99)


def tiny(depth=2):
    cfg = rqvae.RQVAEConfig(obs_dim=4, act_dim=2, macro_len=2, context_len=3,
                            **{**rqvae.RQVAE_PRESETS["tiny"], "depth": depth})  # fmt: skip
    pcfg = prior.PriorConfig(obs_dim=4, codebook_size=cfg.codebook_size, depth=depth,
                             context_len=3, **prior.PRIOR_PRESETS["tiny"])  # fmt: skip
    return cfg, pcfg


def plain_quantize(z, codebook, depth):
    residual, codes, partial, total = z.detach(), [], [], torch.zeros_like(z)
    for _ in range(depth):
        d2 = (residual[..., None, :] - codebook).pow(2).sum(-1)  # (..., K)
        k = d2.argmin(-1)
        total = total + codebook[k]
        residual = residual - codebook[k]
        codes.append(k)
        partial.append(total)
    return torch.stack(codes, -1), torch.stack(partial)


def plain_ema(codebook, cluster, embed_sum, residuals, codes, valid, decay, eps):
    K = codebook.shape[0]
    r = residuals[:, valid].reshape(-1, codebook.shape[1])
    onehot = F.one_hot(codes[:, valid].reshape(-1), K).float()
    cluster = cluster * decay + onehot.sum(0) * (1 - decay)
    embed_sum = embed_sum * decay + (onehot.t() @ r) * (1 - decay)
    n = cluster.sum()
    return embed_sum / ((cluster + eps) / (n + K * eps) * n).unsqueeze(1)


def plain_head_logits(model, codes, pad, obs):
    h, _ = model.trunk_states(codes[:, :-1], pad[:, :-1], obs)
    partial = prior.shallower_sums(model.code_emb(codes))
    hd = h.unsqueeze(2).expand(-1, -1, model.cfg.depth, -1)
    return model.head(torch.cat([hd, model.depth_emb.expand_as(hd), partial], -1))


@pytest.mark.parametrize("depth", [1, 3])
def test_stage1_step_matches_the_plain_formulas(sampler, depth):
    cfg, _ = tiny(depth)
    torch.manual_seed(0)
    model = rqvae.RQVAE(cfg, sampler.normalizer.mean, sampler.normalizer.std).train()
    ch = sampler.sample(64, np.random.default_rng(0))
    model.init_codebook(ch.tokens, ch.pad, ch.valid, torch.Generator().manual_seed(0))
    before = {k: v.clone() for k, v in model.state_dict().items()}

    # the plain step: full distances, the same encoder / decoder / loss
    z = model.encode_z(ch.tokens, ch.pad)
    codes_ref, partial_ref = plain_quantize(z, model.codebook, depth)
    x_hat = model.decode_z(rqvae.straight_through(z, partial_ref[-1]), ch.pad,
                           model.current_obs(ch.tokens))[0]  # fmt: skip
    loss_ref, _ = rqvae.rqvae_loss(x_hat, ch.tokens, ch.valid, z, partial_ref)
    grads_ref = torch.autograd.grad(loss_ref, list(model.parameters()), allow_unused=True)

    loss, out = model(ch.tokens, ch.pad, ch.valid)
    grads = torch.autograd.grad(loss, list(model.parameters()), allow_unused=True)
    assert torch.equal(out.codes, codes_ref)
    torch.testing.assert_close(loss, loss_ref)
    for g, g_ref in zip(grads, grads_ref):
        if g_ref is None:
            assert g is None
        else:
            torch.testing.assert_close(g, g_ref)
    for k, v in model.state_dict().items():  # the forward leaves the codebook alone
        assert torch.equal(v, before[k]), k

    # the codebook step = the one-hot EMA (no code is dead here: threshold 0)
    model.cfg.dead_threshold = 0.0
    expect = plain_ema(
        model.codebook,
        model.cluster_size,
        model.embed_sum,
        out.residuals,
        out.codes.movedim(-1, 0),
        out.real,
        cfg.ema_decay,
        cfg.laplace_eps,
    )
    assert model.codebook_step(out) == 0
    torch.testing.assert_close(model.codebook, expect)


@pytest.mark.parametrize("depth", [1, 3])
def test_depth_head_matches_the_concatenation(sampler, depth):
    _, pcfg = tiny(depth)
    torch.manual_seed(0)
    model = prior.build(pcfg)
    codes = torch.randint(pcfg.codebook_size, (16, 5, depth))
    pad = torch.zeros(16, 5, dtype=torch.bool)
    pad[:3, :2] = True
    obs = torch.randn(16, 4)
    logits = model(codes, pad, obs)
    ref = plain_head_logits(model, codes, pad, obs)
    torch.testing.assert_close(logits, ref)
    g = torch.autograd.grad(logits.square().sum(), list(model.parameters()))
    g_ref = torch.autograd.grad(ref.square().sum(), list(model.parameters()))
    for a, b in zip(g, g_ref):
        torch.testing.assert_close(a, b)
    # the planner's per-depth head reads the same numbers
    h = torch.randn(16, pcfg.width)
    part = torch.randn(16, pcfg.width)
    for l in range(depth):
        p = torch.zeros_like(part) if l == 0 else part
        expect = model.head(torch.cat([h, model.depth_emb[l].expand_as(h), p], -1))
        torch.testing.assert_close(model.head_logits(h, None if l == 0 else part, l), expect)


def test_stage2_code_table_is_per_batch_encoding(sampler):
    cfg, _ = tiny(2)
    torch.manual_seed(0)
    rq = rqvae.RQVAE(cfg, sampler.normalizer.mean, sampler.normalizer.std).eval()
    table = train.CodeTable(len(sampler), cfg)
    rng, calls = np.random.default_rng(3), []
    real_encode = rq.encode
    rq.encode = lambda t, p: calls.append(len(t)) or real_encode(t, p)
    seen = set()
    for _ in range(5):  # batches that repeat earlier chunks (and chunks within a batch)
        idx = sampler.sample_index(64, rng)
        idx[:4] = idx[4]
        ch = sampler.chunk_of(idx)
        got = table.codes(rq, idx, ch.tokens, ch.pad)
        assert got.dtype == torch.long and torch.equal(got, real_encode(ch.tokens, ch.pad))
        assert calls[-1] == sum(i not in seen for i in idx)  # only the chunks not drawn before
        seen.update(idx.tolist())
    assert table.table.dtype == torch.int16 and table.table.shape == (len(sampler), 5, 2)


def test_fused_adamw_takes_the_plain_step():
    torch.manual_seed(0)
    a = torch.nn.Linear(8, 8)
    b = torch.nn.Linear(8, 8)
    b.load_state_dict(a.state_dict())
    opts = [torch.optim.AdamW(train.param_groups(m, 0.01), lr=1e-2, fused=f)
            for m, f in ((a, False), (b, True))]  # fmt: skip
    for _ in range(3):
        x = torch.randn(4, 8)
        for m, opt in zip((a, b), opts):
            opt.zero_grad()
            m(x).square().sum().backward()
            opt.step()
    for pa, pb in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(pa, pb)


def attention_inputs(prefix: int, T: int = 5):
    """q ``(8, 2, T, 16)``, k / v ``(8, 2, prefix + T, 16)`` (fp32, seed 0) and the mask of T
    new positions after a prefix (None without one: causal)."""
    torch.manual_seed(0)
    q = torch.randn(8, 2, T, 16)
    k, v = (torch.randn(8, 2, prefix + T, 16) for _ in range(2))
    mask = None
    if prefix:
        mask = torch.arange(prefix + T) <= prefix + torch.arange(T)[:, None]
    return q, k, v, mask


@pytest.mark.parametrize("prefix", [0, 3])
def test_bf16_attention_is_the_fused_kernel(prefix):
    """The three-op formula used for bf16 on the CPU = torch's kernel on the same numbers."""
    q, k, v, mask = attention_inputs(prefix)
    q, k, v = q.bfloat16(), k.bfloat16(), v.bfloat16()
    got = rqvae.attention(q, k, v, mask)
    assert got.dtype == torch.bfloat16
    ref = F.scaled_dot_product_attention(q.float(), k.float(), v.float(), mask,
                                         is_causal=mask is None)  # fmt: skip
    torch.testing.assert_close(got.float(), ref, atol=2e-2, rtol=2e-2)


@pytest.mark.parametrize("prefix", [0, 3])
def test_training_attention_is_the_fused_kernel(prefix):
    """Training on the CPU (gradients recorded) uses the three-op formula: the fused kernel's
    values and gradients, to fp32 rounding; without gradients the fused kernel itself runs."""
    q, k, v, mask = attention_inputs(prefix)
    q, k, v = q.requires_grad_(), k.requires_grad_(), v.requires_grad_()
    w = torch.randn_like(q)
    got = rqvae.attention(q, k, v, mask)
    assert got.grad_fn is not None and "Flash" not in type(got.grad_fn).__name__
    grads = torch.autograd.grad((got * w).sum(), (q, k, v))
    ref = F.scaled_dot_product_attention(q, k, v, mask, is_causal=mask is None)
    refs = torch.autograd.grad((ref * w).sum(), (q, k, v))
    torch.testing.assert_close(got, ref)
    for g, r in zip(grads, refs):
        torch.testing.assert_close(g, r)
    with torch.no_grad():
        torch.testing.assert_close(rqvae.attention(q, k, v, mask), ref)


def close_grads(grads, grads_ref, cos_min=0.99):
    """bf16 gradients point where the fp32 ones do (cosine per tensor) with the same norm."""
    for g, g_ref in zip(grads, grads_ref):
        if g_ref is None or g_ref.norm() < 1e-6:
            continue
        cos = F.cosine_similarity(g.flatten().float(), g_ref.flatten(), 0)
        assert cos > cos_min, cos
        assert abs(g.norm() / g_ref.norm() - 1) < 0.05


def test_bf16_steps_match_fp32(sampler):
    """--bf16 computes both stages' losses and gradients within bf16's rounding of fp32."""
    cfg, pcfg = tiny(2)
    torch.manual_seed(0)
    rq = rqvae.RQVAE(cfg, sampler.normalizer.mean, sampler.normalizer.std).train()
    ch = sampler.sample(64, np.random.default_rng(0))
    rq.init_codebook(ch.tokens, ch.pad, ch.valid, torch.Generator().manual_seed(0))
    params = list(rq.parameters())
    loss_ref, out_ref = rq(ch.tokens, ch.pad, ch.valid)
    grads_ref = torch.autograd.grad(loss_ref, params, allow_unused=True)
    with torch.autocast("cpu", torch.bfloat16):
        loss, out = rq(ch.tokens, ch.pad, ch.valid)
    assert loss.dtype == torch.float32 and out.residuals.dtype == torch.float32
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    assert (out.codes == out_ref.codes).float().mean() > 0.95  # bf16 moves a few boundaries
    torch.testing.assert_close(loss, loss_ref, rtol=2e-2, atol=0)
    close_grads(grads, grads_ref)

    pr = prior.build(pcfg).train()
    codes = rq.encode(ch.tokens, ch.pad)
    obs = ch.tokens[:, 3, cfg.layout.obs]
    mask = ch.valid & ~ch.pad
    ref = prior.loss(pr, codes, ch.pad, obs, mask)["nll"]
    g_ref = torch.autograd.grad(ref, list(pr.parameters()))
    with torch.autocast("cpu", torch.bfloat16):
        nll = prior.loss(pr, codes, ch.pad, obs, mask)["nll"]
    assert nll.dtype == torch.float32
    torch.testing.assert_close(nll, ref, rtol=1e-2, atol=0)
    close_grads(torch.autograd.grad(nll, list(pr.parameters())), g_ref)


def test_compiled_losses_are_the_eager_ones(sampler):
    """train.py --compile: torch.compile of both stages' losses, the same numbers and
    gradients; validation (no gradients) runs eagerly."""
    cfg, pcfg = tiny(2)
    torch.manual_seed(0)
    rq = rqvae.RQVAE(cfg, sampler.normalizer.mean, sampler.normalizer.std).train()
    ch = sampler.sample(64, np.random.default_rng(0))
    rq.init_codebook(ch.tokens, ch.pad, ch.valid, torch.Generator().manual_seed(0))
    fast = train.compiled(rq.losses, "test")
    params = list(rq.parameters())
    for _ in range(2):  # the compiling call and a cached one
        ref, got = rq.losses(ch.tokens, ch.pad, ch.valid), fast(ch.tokens, ch.pad, ch.valid)
        torch.testing.assert_close(got[0], ref[0])
        assert torch.equal(got[2], ref[2])  # codes
        for g, g_ref in zip(torch.autograd.grad(got[0], params, allow_unused=True),
                            torch.autograd.grad(ref[0], params, allow_unused=True)):  # fmt: skip
            assert (g is None) == (g_ref is None)
            if g is not None:
                torch.testing.assert_close(g, g_ref)
    pr = prior.build(pcfg).train()
    codes = rq.encode(ch.tokens, ch.pad)
    obs, mask = ch.tokens[:, 3, cfg.layout.obs], ch.valid & ~ch.pad
    fast_pr = train.compiled(prior.loss, "test")
    got, ref = (
        fast_pr(pr, codes, ch.pad, obs, mask)["nll"],
        prior.loss(pr, codes, ch.pad, obs, mask)["nll"],
    )
    torch.testing.assert_close(got, ref)
    for g, g_ref in zip(torch.autograd.grad(got, list(pr.parameters())),
                        torch.autograd.grad(ref, list(pr.parameters()))):  # fmt: skip
        torch.testing.assert_close(g, g_ref)


def test_a_failed_compile_warns_and_trains_eagerly(monkeypatch, capsys):
    def broken(fn, **kw):
        def fail(*a, **k):
            raise RuntimeError("no C++ compiler found\nmore detail")

        return fail

    monkeypatch.setattr(torch, "compile", broken)
    f = train.compiled(lambda x: x * 2, "the test's loss")
    x = torch.ones(3, requires_grad=True)
    assert torch.equal(f(x), x * 2) and torch.equal(f(x), x * 2)
    out = capsys.readouterr().out
    assert out.count("warning: torch.compile of the test's loss failed") == 1
    assert "no C++ compiler found" in out and "more detail" not in out
