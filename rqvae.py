"""Observation-conditioned residual-quantized VAE over macro-step tokens.

Paper: Sec. 2 "Residual-Quantized Variational Autoencoder", Sec. 3.1 "Tokens and masking",
"Discretization with RQ-VAE" (the loss, the unnumbered equation of Sec. 3.1).

* A causal Transformer encoder maps a masked chunk (G zeroed everywhere, G^(L) zeroed on the
  last two tokens) to per-token features ``z``.
* ``residual_quantize``: ``k_l = argmin_k ||r^(l-1) - e_k||``, ``r^(l) = r^(l-1) - e_{k_l}``,
  one codebook shared across depths, straight-through gradient; the codebook is learned by
  EMA with Laplace smoothing, dead codes restart from current residuals. Under ``torchrun``
  the EMA statistics are summed over ranks and restarts come from rank 0, so every rank
  holds the same codebook.
* A causal Transformer decoder reads ``z_hat^(D)`` of every token plus the current observation
  ``o_{t_b}`` (a linear adapter) and reconstructs every field of every token.
* ``rqvae_loss`` = sum_tau alpha_tau ||x_hat_tau - x_tau||^2
  + beta_ps / D sum_l ||Z - sg[Z^(l)]||^2.

Shapes: ``B`` batch (any leading size for the planner API), ``T = c + 2`` tokens,
``F = 2 + obs_dim + L * act_dim`` token features, ``D`` depth, ``K`` codebook size,
``d`` = ``code_dim`` latent size, ``w`` = ``width`` Transformer width.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn

from data import TokenLayout, check_settings, mask_returns

# NOTE: the token layout (and its return masking) has one home, data.py; that module
# imports only numpy/torch at the top, so this model stage stays free of env libraries.


@dataclass
class RQVAEConfig:
    obs_dim: int = 11
    """Observation size (set from the dataset)."""
    act_dim: int = 3
    """Action size (set from the dataset)."""
    macro_len: int = 3
    """L: primitive actions per macro-action (paper: 3)."""
    context_len: int = 6
    """c: context tokens before (current, next) (paper: 6)."""
    width: int = 128
    """Transformer feature size (paper: 512 MuJoCo, 256 Adroit)."""
    code_dim: int = 128
    """Latent code / codebook vector size (paper: 512)."""
    n_layer: int = 2
    """Transformer layers in the encoder and in the decoder (paper: 4)."""
    n_head: int = 4
    dropout: float = 0.1
    codebook_size: int = 512
    """K."""
    depth: int = 1
    """D: residual depth (paper: 1 MuJoCo, 2-3 Adroit)."""
    ema_decay: float = 0.99
    laplace_eps: float = 1e-5
    dead_threshold: float = 1.0
    """A code whose EMA assignment count falls below this is restarted."""
    beta_ps: float = 1.0
    alpha_tail: float = 1.0
    alpha_ctx: float = 0.1
    return_weight: float = 1.0
    """Weight of each return field (G, G^(L)) in a token's squared error, against 1 for each
    observation and action feature (1 = the paper's plain mean over the features). The
    planner scores candidates by these two decoded fields alone (Sec. 3.3)."""

    @property
    def layout(self) -> TokenLayout:
        return TokenLayout(self.obs_dim, self.act_dim, self.macro_len)

    @property
    def feat_dim(self) -> int:
        return self.layout.size

    @property
    def seq_len(self) -> int:
        return self.context_len + 2


RQVAE_PRESETS = {
    "paper": dict(width=512, code_dim=512, n_layer=4, n_head=4, dropout=0.1, codebook_size=512),
    "paper-adroit": dict(
        width=256, code_dim=512, n_layer=4, n_head=4, dropout=0.1, codebook_size=512, depth=3
    ),
    # NOTE(deviation): no dropout at the cpu preset's size and length (the paper's 0.1 cost
    # the search about 10 points on Hopper medium; docs/results.md)
    "cpu": dict(width=128, code_dim=128, n_layer=2, n_head=4, dropout=0.0, codebook_size=512),
    "tiny": dict(width=32, code_dim=16, n_layer=1, n_head=2, dropout=0.0, codebook_size=32),
}


def check_config(cfg: RQVAEConfig) -> None:
    """One clear error for a setting out of range (``data.check_settings``)."""
    check_settings(cfg, "rqvae", {
        "n_head": (cfg.n_head >= 1, "at least 1"),
        "width": (cfg.width >= 1 and cfg.width % cfg.n_head == 0,
                  f"a multiple of --rqvae.n-head ({cfg.n_head})"),
        "code_dim": (cfg.code_dim >= 1, "at least 1"),
        "n_layer": (cfg.n_layer >= 1, "at least 1"),
        "dropout": (0 <= cfg.dropout < 1, "in [0, 1)"),
        "codebook_size": (cfg.codebook_size >= 2, "at least 2"),
        "depth": (cfg.depth >= 1, "at least 1"),
        "ema_decay": (0 < cfg.ema_decay < 1, "in (0, 1)"),
        "laplace_eps": (cfg.laplace_eps > 0, "> 0"),
        "dead_threshold": (cfg.dead_threshold >= 0, ">= 0"),
        "beta_ps": (cfg.beta_ps >= 0, ">= 0"),
        "alpha_tail": (cfg.alpha_tail >= 0, ">= 0"),
        "alpha_ctx": (cfg.alpha_ctx >= 0, ">= 0"),
        "return_weight": (cfg.return_weight >= 0, ">= 0 (1: the paper's plain mean)"),
    })  # fmt: skip


# --------------------------------------------------------------------------- pure functions


def residual_quantize(z: torch.Tensor, codebook: torch.Tensor, depth: int):
    """Residual quantization with one shared codebook (Sec. 2).

    z ``(..., d)``, codebook ``(K, d)`` -> codes ``(..., D)`` long, partial sums
    ``(D, ..., d)`` (``z_hat^(1..D)``), residuals ``(D, ..., d)`` (``r^(0..D-1)``, the inputs
    each depth quantized). Gradients are not passed here; see ``straight_through``.
    """
    residual = z.detach().float()  # codes from fp32 distances, also under bf16 autocast
    codes, partial, residuals = [], [], []
    total = torch.zeros_like(residual)
    flat = residual.reshape(-1, residual.shape[-1])
    sq = codebook.pow(2).sum(-1)  # (K,)
    for _ in range(depth):
        # argmin_k ||r - e_k||^2 = argmin_k (||e_k||^2 - 2 r.e_k): ||r||^2 is the same for
        # every k, so one fused matmul-add gives the codes
        with torch.autocast(flat.device.type, enabled=False):
            d2 = torch.addmm(sq, flat, codebook.t(), alpha=-2)
        k = d2.argmin(-1).view(residual.shape[:-1])
        e = codebook[k]
        residuals.append(residual)
        total = total + e
        residual = residual - e
        flat = residual.reshape(-1, residual.shape[-1])
        codes.append(k)
        partial.append(total)
    return torch.stack(codes, -1), torch.stack(partial), torch.stack(residuals)


def straight_through(z: torch.Tensor, z_hat: torch.Tensor) -> torch.Tensor:
    """Forward value ``z_hat``, gradient of the identity into ``z``."""
    return z + (z_hat - z).detach()


def token_weights(valid: torch.Tensor, alpha_tail: float, alpha_ctx: float) -> torch.Tensor:
    """alpha_tau per token ``(B, T)``: alpha_tail on the last two, alpha_ctx before, 0 on pads."""
    w = torch.full(valid.shape, alpha_ctx, device=valid.device)
    w[..., -2:] = alpha_tail
    return w * valid


def rqvae_loss(
    x_hat, x, valid, z, partial, alpha_tail=1.0, alpha_ctx=0.1, beta_ps=1.0, return_weight=1.0
):
    """The Sec. 3.1 loss. x_hat, x ``(B, T, F)``; valid ``(B, T)``; z ``(B, T, d)``;
    partial ``(D, B, T, d)``. Squared errors are averaged over features and over the real
    tokens of the batch, so the numbers do not depend on the batch size; ``return_weight``
    counts each of the two return fields (G, G^(L), the token's first two features) that
    many times in the sum over features (still divided by F, so the other fields' gradients
    are the plain mean's).

    -> (total, dict of parts): ``recon`` (weighted) and ``commit`` (``field_errors`` has
    the per-field MSE).
    """
    n = valid.sum().clamp(min=1)
    x_hat, z = x_hat.float(), z.float()  # the loss in fp32, also under bf16 autocast
    err = (x_hat - x).pow(2)  # (B, T, F)
    w = token_weights(valid, alpha_tail, alpha_ctx)
    per_token = err.mean(-1)
    if return_weight != 1.0:  # NOTE(deviation): off (1) by default; DESIGN.md "Options"
        returns = err[..., TokenLayout.G] + err[..., TokenLayout.GL]
        per_token = per_token + (return_weight - 1.0) * returns / err.shape[-1]
    recon = (w * per_token).sum() / n
    commit = ((z.unsqueeze(0) - partial.detach()).pow(2).mean(-1) * valid).sum(-1).sum(-1)
    commit = commit.sum() / (n * partial.shape[0])
    total = recon + beta_ps * commit
    return total, {"recon": recon.detach(), "commit": commit.detach()}


def field_errors(x_hat, x, valid, layout: TokenLayout) -> dict:
    """Per-field MSE over real tokens (normalized units), for logging."""
    m = valid.unsqueeze(-1).float()
    n = valid.sum().clamp(min=1)
    err = layout.fields((x_hat - x).pow(2) * m)
    return {
        "G": (err["G"].sum() / n).item(),
        "GL": (err["GL"].sum() / n).item(),
        "obs": (err["obs"].mean(-1).sum() / n).item(),
        "act": (err["actions"].flatten(-2).mean(-1).sum() / n).item(),
    }


def ema_update(codebook, cluster_size, embed_sum, residuals, codes, valid, decay, eps):
    """EMA codebook step with Laplace smoothing (van den Oord et al. 2017), in place.

    residuals ``(D, N, d)`` and codes ``(D, N)`` of the N real tokens at every depth; all
    depths update the one shared codebook ``(K, d)``.
    """
    K = codebook.shape[0]
    flat_r = residuals[:, valid].reshape(-1, codebook.shape[1])
    flat_k = codes[:, valid].reshape(-1)
    counts = torch.bincount(flat_k, minlength=K).to(flat_r.dtype)  # (K,)
    sums = torch.zeros_like(codebook).index_add_(0, flat_k, flat_r)  # (K, d)
    if distributed():  # one EMA step over the tokens of all ranks: the codebooks stay equal
        dist.all_reduce(counts)
        dist.all_reduce(sums)
    cluster_size.mul_(decay).add_(counts, alpha=1 - decay)
    embed_sum.mul_(decay).add_(sums, alpha=1 - decay)
    n = cluster_size.sum()
    smoothed = (cluster_size + eps) / (n + K * eps) * n
    codebook.copy_(embed_sum / smoothed.unsqueeze(1))


def distributed() -> bool:
    """True inside a multi-process ``torchrun`` job (``torch.distributed`` initialized)."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def sync_from_rank0(*buffers: torch.Tensor) -> None:
    """Under torchrun, rank 0's values of ``buffers`` everywhere (no-op otherwise): the
    initial codebook and the dead-code restarts are decided once, on rank 0."""
    if distributed():
        for b in buffers:
            dist.broadcast(b, 0)


def restart_dead_codes(codebook, cluster_size, embed_sum, residuals, threshold, generator=None):
    """Codes used less than ``threshold`` (EMA count) jump to random current residuals
    ``(N, d)``. Returns how many were restarted."""
    # NOTE(deviation): the paper (and the L-MAP code) never restart dead codes; with one
    # codebook shared across depths, the deeper (smaller) residuals otherwise collapse onto
    # a handful of codes (vector-quantize-pytorch's threshold_ema_dead_code does the same).
    dead = torch.nonzero(cluster_size < threshold).squeeze(-1)
    if len(dead) == 0 or len(residuals) == 0:
        return 0
    pick = torch.randint(len(residuals), (len(dead),), generator=generator, device="cpu")
    new = residuals[pick.to(residuals.device)]
    codebook[dead] = new
    cluster_size[dead] = 1.0
    embed_sum[dead] = new
    return len(dead)


def code_usage(codes: torch.Tensor, valid: torch.Tensor, K: int) -> dict:
    """Per-depth fraction of codes used and perplexity; codes ``(B, T, D)``."""
    out = {}
    for l in range(codes.shape[-1]):
        counts = torch.bincount(codes[..., l][valid], minlength=K).float()
        p = counts / counts.sum().clamp(min=1)
        out[f"usage_d{l + 1}"] = (counts > 0).float().mean().item()
        out[f"perplexity_d{l + 1}"] = math.exp(-(p * (p + 1e-12).log()).sum().item())
    return out


# --------------------------------------------------------------------------- model


@dataclass
class Pass:
    """What a training forward leaves for the codebook step and the logs."""

    codes: torch.Tensor  # (B, T, D) long
    residuals: torch.Tensor  # (D, B, T, d): the inputs each depth quantized
    real: torch.Tensor  # (B, T) bool: real tokens (valid and not a left pad)
    x_hat: torch.Tensor  # (B, T, F) reconstruction, normalized, detached
    logs: dict


def attention(q, k, v, mask=None, dropout_p: float = 0.0) -> torch.Tensor:
    """softmax(q k^T / sqrt(hs) + causal mask) v. q ``(B, nh, T, hs)``, k / v ``(B, nh, P + T,
    hs)``; ``mask`` ``(T, P + T)`` bool (True = attend), None = causal with no prefix.

    torch's fused kernel, except where the CPU trains (gradients recorded, or bf16 under
    ``--bf16``): over our 8 tokens the three-op formula is faster there (the flash kernel's
    blocks are sized for long sequences, and its backward most of all: fp32 forward +
    backward of 256 chunks x 4 heads 3.5-3.8 against 6.1-6.3 ms; a training step 6-7 % less
    on one thread; bf16 2x; docs/benchmarks.md "Training throughput").
    Planning and validation (no gradients, fp32) keep the fused kernel."""
    if q.device.type != "cpu" or not (q.requires_grad or q.dtype == torch.bfloat16):
        causal = mask is None
        return F.scaled_dot_product_attention(q, k, v, mask, dropout_p, is_causal=causal)
    T, S = q.shape[-2], k.shape[-2]
    if mask is None:
        mask = torch.ones(T, S, dtype=torch.bool, device=q.device).tril()
    return three_op_attention(q, k, v, mask, dropout_p)


def three_op_attention(q, k, v, mask, dropout_p: float = 0.0) -> torch.Tensor:
    """``attention`` written out: scores, masked softmax, weighted sum (mask as there)."""
    att = (q @ k.transpose(-2, -1)) * q.shape[-1] ** -0.5
    att = att.masked_fill(~mask, float("-inf")).softmax(-1)
    return F.dropout(att, dropout_p) @ v


class Block(nn.Module):
    """A nanoGPT Transformer block. With ``past`` (the cache of a prefix from earlier calls:
    a list of key/value segments, ``prefix_attention``) the new positions attend causally to
    prefix + themselves: the planner runs the shared context of a node once and only the new
    positions of each candidate. Returns the block's output and the cache extended by this
    call's keys/values as one more segment."""

    def __init__(self, width: int, n_head: int, dropout: float):
        super().__init__()
        self.n_head, self.dropout = n_head, dropout
        self.ln1, self.ln2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.mlp = nn.Sequential(
            nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width)
        )
        self.drop = nn.Dropout(dropout)

    def forward(self, x, past=None, rows: int | None = None, own=None):
        """``rows``: the output of the last ``rows`` positions only (0: none; the cache still
        holds every position's keys / values): what a planner's pass reads of its last block.
        ``own`` ``(T, T)`` bool: which of this call's positions each attends to (None:
        causal), e.g. several continuations of one position side by side."""
        B, T, C = x.shape
        qkv = self.qkv(self.ln1(x)).view(B, T, 3, self.n_head, C // self.n_head)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each (B, nh, T, hs)
        present = [*(past or []), (k, v)]
        if rows is not None and rows < T:
            if own is not None:
                raise ValueError("Block: rows < T needs the causal mask (own=None)")
            if rows == 0:
                return x[:, :0], present
            # the last rows' queries against every key: prefix_attention with the earlier
            # positions of this call as one more cached segment
            x, q = x[:, T - rows :], q[:, :, T - rows :]
            past = [*(past or []), (k[:, :, : T - rows], v[:, :, : T - rows])]
            k, v, T = k[:, :, T - rows :], v[:, :, T - rows :], rows
        if past is None:
            y = attention(q, k, v, own, self.dropout if self.training else 0.0)
        else:
            y = prefix_attention(q, k, v, past, own)  # (B, nh, T, hs)
        drop = self.drop if self.training and self.dropout else (lambda t: t)  # eval: no op
        x = x + drop(self.proj(y.transpose(1, 2).reshape(B, T, C)))
        x = x + drop(self.mlp(self.ln2(x)))
        return x, present


def prefix_attention(q, k, v, prefix, own=None) -> torch.Tensor:
    """T new positions attending causally to themselves (or as the ``(T, T)`` bool mask
    ``own`` says) and to all of a cached prefix.

    q / k / v ``(B, nh, T, hs)`` the new positions; ``prefix`` the cache of the positions
    before them, a list of segments ``(k_s, v_s)`` ``(B_s, nh, T_s, hs)`` in position order,
    where ``B_s`` divides B and row b reads row ``b // (B / B_s)`` of the segment: the
    candidates of one tree node are consecutive rows, so the cache holds the node's context
    once. -> ``(B, nh, T, hs)``.

    The segments are copied out to all B rows beside the new keys and attended in one call:
    at the planner's sizes (a few keys a row, up to some thousand rows) the copy is small and
    one call beats the per-segment products a shared cache would need (``bench/latency_ab.py``:
    about 2 ms a decision). One new position a row runs torch's fused kernel; several (a
    candidate and its outcomes, masked) the three-op formula, faster there at these short
    rows (docs/benchmarks.md "Decision latency").
    """
    B, T = q.shape[0], q.shape[2]
    keys, values = [], []
    for pk, pv in prefix:
        if B % pk.shape[0]:
            raise ValueError(f"a cache of {pk.shape[0]} rows cannot serve {B} rows")
        g = B // pk.shape[0]
        keys.append(pk.repeat_interleave(g, 0) if g > 1 else pk)
        values.append(pv.repeat_interleave(g, 0) if g > 1 else pv)
    k, v = torch.cat([*keys, k], 2), torch.cat([*values, v], 2)
    if own is None and T == 1:  # one new position a row: it attends to every key
        return F.scaled_dot_product_attention(q, k, v)
    if own is None:
        own = torch.ones(T, T, dtype=torch.bool, device=q.device).tril()
    seen = torch.ones(T, k.shape[2] - T, dtype=torch.bool, device=q.device)
    return three_op_attention(q, k, v, torch.cat([seen, own], 1))


class CausalTransformer(nn.Module):
    """Blocks + final LayerNorm. ``forward(x, past) -> (h, present)``; ``present`` is the
    per-layer cache (key/value segments) of everything seen, to pass as ``past`` for later
    positions, whose rows may be groups of the cache's rows (``prefix_attention``)."""

    def __init__(self, width: int, n_layer: int, n_head: int, dropout: float):
        super().__init__()
        self.blocks = nn.ModuleList(Block(width, n_head, dropout) for _ in range(n_layer))
        self.ln_f = nn.LayerNorm(width)

    def forward(self, x, past=None, rows: int | None = None, own=None):
        """``rows``: the output at the last ``rows`` positions only (``Block``); None = all.
        ``own``: the new positions' mask among themselves (``Block``); None = causal."""
        present, last = [], len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            kv_in = None if past is None else past[i]
            x, kv = block(x, kv_in, rows if i == last else None, own)
            present.append(kv)
        return self.ln_f(x), present


class RQVAE(nn.Module):
    """Encoder, shared EMA codebook and observation-conditioned decoder (Sec. 3.1)."""

    def __init__(self, cfg: RQVAEConfig, norm_mean=None, norm_std=None):
        super().__init__()
        self.cfg = cfg
        w, Fd = cfg.width, cfg.feat_dim
        self.enc_in = nn.Linear(Fd, w)
        self.enc_pos = nn.Parameter(torch.zeros(cfg.seq_len, w))
        self.encoder = CausalTransformer(w, cfg.n_layer, cfg.n_head, cfg.dropout)
        self.enc_out = nn.Linear(w, cfg.code_dim)
        self.pad = nn.Parameter(torch.zeros(w))  # left pads (before the episode start)
        self.dec_in = nn.Linear(cfg.code_dim, w)
        self.obs_adapter = nn.Linear(cfg.obs_dim, w)
        self.dec_pos = nn.Parameter(torch.zeros(cfg.seq_len, w))
        self.decoder = CausalTransformer(w, cfg.n_layer, cfg.n_head, cfg.dropout)
        self.dec_out = nn.Linear(w, Fd)
        nn.init.normal_(self.enc_pos, std=0.02)
        nn.init.normal_(self.dec_pos, std=0.02)
        nn.init.normal_(self.pad, std=0.02)
        K = cfg.codebook_size
        self.register_buffer("codebook", torch.randn(K, cfg.code_dim) * 0.1)
        self.register_buffer("cluster_size", torch.ones(K))
        self.register_buffer("embed_sum", self.codebook.clone())
        self.register_buffer("initialized", torch.tensor(False))
        mean = torch.zeros(Fd) if norm_mean is None else torch.as_tensor(norm_mean).float()
        std = torch.ones(Fd) if norm_std is None else torch.as_tensor(norm_std).float()
        self.register_buffer("norm_mean", mean)
        self.register_buffer("norm_std", std)

    # -- stage 1 ---------------------------------------------------------------------------

    def encode_z(self, tokens: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
        """Normalized tokens ``(B, T, F)`` (unmasked), pad ``(B, T)`` -> z ``(B, T, d)``."""
        h = self.enc_in(mask_returns(tokens, self.cfg.context_len))
        h = torch.where(pad.unsqueeze(-1), self.pad, h) + self.enc_pos[: h.shape[1]]
        return self.enc_out(self.encoder(h)[0])

    def decode_z(
        self, z_hat, pad, obs, past=None, start: int = 0, rows: int | None = None, branches: int = 0
    ):
        """Quantized ``(B, T', d)`` at chunk positions ``start .. start+T'-1``, pad ``(B, T')``,
        normalized current observation ``(B, obs_dim)``, and the cache ``past`` of positions
        ``0 .. start-1`` -> reconstructed normalized tokens ``(B, T', F)`` (with ``rows``:
        of the last ``rows`` positions only, ``(B, rows, F)``), cache. ``branches`` n > 0:
        the T' = 1 + n new tokens are one token at ``start`` and n alternatives for the
        token after it, each reading the prefix, the first token and itself only (``n``
        continuations decoded side by side; their keys / values are not a usable cache)."""
        h = self.dec_in(z_hat)
        h = torch.where(pad.unsqueeze(-1), self.pad, h)
        pos, own = self.dec_pos[start : start + h.shape[1]], None
        if branches:
            if h.shape[1] != 1 + branches:
                raise ValueError(f"{branches} branches need 1 + {branches} new tokens, not "
                                 f"{h.shape[1]}")  # fmt: skip
            pos = self.dec_pos[[start] + [start + 1] * branches]
            own = torch.eye(1 + branches, dtype=torch.bool, device=h.device)
            own[:, 0] = True
        h = h + pos + self.obs_adapter(obs).unsqueeze(1)
        h, present = self.decoder(h, past, rows, own)
        return self.dec_out(h), present

    def current_obs(self, tokens: torch.Tensor) -> torch.Tensor:
        """o_{t_b}: the current token's (position c) observation, normalized ``(B, obs_dim)``."""
        return tokens[:, self.cfg.context_len, self.cfg.layout.obs]

    def forward(self, tokens, pad, valid):
        """Sec. 3.1 on a batch of chunks: encode, quantize, decode, loss. Tokens ``(B, T, F)``
        normalized, pad / valid ``(B, T)`` -> (loss, ``Pass``). The codebook is not touched:
        the training step calls ``codebook_step`` with the pass afterwards."""
        cfg = self.cfg
        real = valid & ~pad
        loss, logs, codes, residuals, x_hat = self.losses(tokens, pad, valid)
        logs.update(field_errors(x_hat, tokens, valid, cfg.layout))
        logs.update(code_usage(codes, real, cfg.codebook_size))
        return loss, Pass(codes, residuals, real, x_hat, logs)

    def losses(self, tokens, pad, valid):
        """The tensor part of ``forward`` (no host syncs, so ``train.py`` can hand it to
        ``torch.compile``) -> (loss, loss parts, codes, residuals, x_hat detached)."""
        cfg = self.cfg
        z = self.encode_z(tokens, pad)
        codes, partial, residuals = residual_quantize(z, self.codebook, cfg.depth)
        z_q = straight_through(z, partial[-1])
        x_hat, _ = self.decode_z(z_q, pad, self.current_obs(tokens))
        loss, logs = rqvae_loss(x_hat, tokens, valid, z, partial, cfg.alpha_tail, cfg.alpha_ctx,
                                cfg.beta_ps, cfg.return_weight)  # fmt: skip
        return loss, logs, codes, residuals, x_hat.detach()

    @torch.no_grad()
    def codebook_step(self, out: Pass, generator=None) -> int:
        """The codebook's learning step after a training forward ``out``: the EMA update
        with that batch's residuals and codes, then dead-code restarts (Sec. 2; restarts
        are our NOTE(deviation) in ``restart_dead_codes``). Under torchrun the EMA sums over
        ranks and restarts come from rank 0, so every rank keeps the same codebook.
        -> how many codes were restarted."""
        cfg = self.cfg
        ema_update(
            self.codebook,
            self.cluster_size,
            self.embed_sum,
            out.residuals,
            out.codes.movedim(-1, 0),
            out.real,
            cfg.ema_decay,
            cfg.laplace_eps,
        )
        # the EMA counts are equal on every rank, so all ranks agree on the dead set
        any_dead = bool((self.cluster_size < cfg.dead_threshold).any())
        restarted = restart_dead_codes(
            self.codebook,
            self.cluster_size,
            self.embed_sum,
            out.residuals[:, out.real].reshape(-1, cfg.code_dim),
            cfg.dead_threshold,
            generator,
        )
        if any_dead:  # rank 0's residuals replace them everywhere
            sync_from_rank0(self.codebook, self.cluster_size, self.embed_sum)
        return restarted

    @torch.no_grad()
    def init_codebook(self, tokens, pad, valid, generator=None) -> None:
        """Start the codebook on random encoder outputs of the real tokens of a first batch
        (k-means++ style seeding is overkill); a no-op once initialized."""
        if bool(self.initialized):
            return
        z = self.encode_z(tokens, pad)[valid & ~pad]
        pick = torch.randint(len(z), (self.cfg.codebook_size,), generator=generator)
        self.codebook.copy_(z[pick.to(z.device)] + 0.01 * torch.randn_like(self.codebook))
        self.embed_sum.copy_(self.codebook)
        self.cluster_size.fill_(1.0)
        self.initialized.fill_(True)
        sync_from_rank0(self.codebook, self.embed_sum)

    # -- the planner's API (normalized inputs in, env units out where stated) ---------------

    @torch.no_grad()
    def encode(self, tokens: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
        """Normalized tokens ``(..., T', F)`` -> codes ``(..., T', D)``. Causal, so a context
        of c tokens can be encoded on its own."""
        lead = tokens.shape[:-2]
        z = self.encode_z(tokens.flatten(0, -3), pad.flatten(0, -2))
        codes, _, _ = residual_quantize(z, self.codebook, self.cfg.depth)
        return codes.reshape(*lead, *codes.shape[1:])

    def embed(self, codes: torch.Tensor) -> torch.Tensor:
        """Codes ``(..., D)`` -> z_hat^(D) ``(..., d)``: the sum of the stack's code vectors."""
        return self.codebook[codes].sum(-2)

    @torch.no_grad()
    def decode(
        self, codes, pad, obs, past=None, start: int = 0, rows: int | None = None, branches: int = 0
    ):
        """Code stacks ``(N, T', D)`` at positions ``start ..``, pad ``(N, T')``, current
        observation in env units ``(N, obs_dim)``, optional cache of the positions before (of
        N rows, or of fewer rows that consecutive groups of the N share: ``prefix_attention``)
        -> tokens in env units ``(N, T', F)`` (``rows``: the last ``rows`` only; 0 = the cache
        alone; ``branches``: one token and alternatives for the next, ``decode_z``), cache."""
        o = self.cfg.layout.obs
        obs_n = (obs - self.norm_mean[o]) / self.norm_std[o]
        x, present = self.decode_z(self.embed(codes), pad, obs_n, past, start, rows, branches)
        return x * self.norm_std + self.norm_mean, present

    def fields(self, x: torch.Tensor) -> dict:
        """Split decoded tokens ``(..., F)`` (env units) into G, GL, obs, macro-action."""
        return self.cfg.layout.fields(x)

    # -- checkpoints ---------------------------------------------------------------------------

    def checkpoint(self) -> dict:
        return {"config": asdict(self.cfg), "model": self.state_dict()}

    @classmethod
    def from_checkpoint(cls, ckpt: dict, expect: RQVAEConfig | None = None) -> RQVAE:
        """Rebuild from ``checkpoint()``; with ``expect``, a config mismatch is a clear error."""
        model = cls(load_config(RQVAEConfig, ckpt["config"], expect, "RQ-VAE"))
        model.load_state_dict(ckpt["model"])
        return model


def training_forward(model: RQVAE, tokens, pad, valid, generator=None, net=None):
    """A stage-1 step before its backward: the codebook's start (first batch only), the
    Sec. 3.1 forward (through ``net``, the DistributedDataParallel wrapper, when given), then
    the codebook step on that pass. -> (loss, logs)."""
    model.init_codebook(tokens, pad, valid, generator)
    loss, out = (net or model)(tokens, pad, valid)
    out.logs["restarted"] = model.codebook_step(out, generator)
    return loss, out.logs


def load_config(cfg_cls, saved: dict, expect, what: str):
    """A stage's config from a checkpoint; differing from ``expect`` is one clear error."""
    cfg = cfg_cls(**saved)
    if expect is not None and asdict(expect) != asdict(cfg):
        diff = {
            k: (v, getattr(expect, k)) for k, v in asdict(cfg).items() if getattr(expect, k) != v
        }
        raise ValueError(
            f"{what} checkpoint was made with another config (checkpoint vs asked: {diff}); "
            "pass the same settings or train a new model"
        )
    return cfg
