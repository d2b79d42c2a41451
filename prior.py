"""In-context temporal prior over residual code stacks with a shared depth head.

Paper: Sec. 3.2 "Temporal Prior over Residual Code Stacks" (the factorization
``p(k_{t,1:D} | k_<t, o_t) = prod_l p(k_{t,l} | k_<t, k_{t,<l}, o_t)`` and L_prior), App. A
(Alg. ``SampleStack``, ``TopKTempCat``).

* Temporal trunk, causal over macro positions: position t reads the stack of t-1 embedded as
  the sum of its code embeddings ``sum_j e(k_{t-1,j})`` (a start vector at t = 0, a pad vector
  for left pads), plus positional and observation embeddings, and yields ``h_t``.
* Depth head, one MLP shared over depths: logits of ``k_{t,l}`` from
  ``[h_t, depth embedding l, sum_{j<l} e(k_{t,j})]``. A stack is never expanded into D tokens.
* ``prior_nll``, ``top_k_temp_cat``, batched sampling / log-probabilities for the planner.
* Optional, not in the paper: what the agent saw of each context token beside its codes,
  ``seen = [G^(L), o, r_1..r_L, o_2..o_L]`` in env units (``data.seen_features``), added to the
  embedding of its stack -- ``context_returns`` its real G^(L) on a symlog scale (the
  reward reaches the prior even where the codes dropped it), ``context_obs`` its first
  observation (the codes are observation-conditioned: without it the prior reads the
  context's actions and rewards only relative to an observation it never sees),
  ``context_rewards`` its L per-step rewards on a symlog scale (what a sum over the macro
  step averages away: on pen each reward is one equation in the hidden goal),
  ``context_step_obs`` its L - 1 later observations (the ones its per-step rewards were
  earned in beside the first).
* Optional loss terms, not in the paper: ``action_loss`` (a linear read-out of the current
  state regressing the data's macro-action), ``value_loss`` (an MLP read-out of the current
  state and the macro-action regressing its G^(L) and G: the planner's ``value=context``) and
  ``depth_weights`` (per-depth NLL weights).

Shapes: ``B`` (or ``N``) rows, ``T = c + 2`` macro positions, ``D`` depth, ``K`` codebook size,
``w`` width, ``n`` samples per row, ``S = 1 + obs_dim + L + (L-1) obs_dim`` the features of
``seen`` (``data.seen_width``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

import data
from rqvae import CausalTransformer, load_config


@dataclass
class PriorConfig:
    obs_dim: int = 11
    """Observation size (must match the RQ-VAE)."""
    codebook_size: int = 512
    """K (must match the RQ-VAE)."""
    depth: int = 1
    """D (must match the RQ-VAE)."""
    context_len: int = 6
    """c (must match the RQ-VAE)."""
    width: int = 128
    n_layer: int = 2
    n_head: int = 4
    dropout: float = 0.1
    context_returns: bool = False
    """Also read each context token's real G^(L) (symlog, standardized) beside its codes, so
    the reward reaches the prior even where the codes dropped it (DESIGN.md "The context's
    rewards"; off: the paper's prior, codes only)."""
    context_obs: bool = False
    """Also read each context token's real first observation beside its codes (DESIGN.md
    "The context's rewards"; off: the paper's prior, which sees only the current one)."""
    context_rewards: bool = False
    """Also read each context token's L real per-step rewards (symlog, standardized) beside
    its codes (DESIGN.md "The context's rewards"; off: the paper's prior, codes only)."""
    context_step_obs: bool = False
    """Also read each context token's L - 1 real later observations (normalized) beside its
    first (DESIGN.md "The context's later observations"; off: the paper's prior, codes
    only)."""
    macro_len: int = 3
    """L (set from the run): the per-step rewards and observations of a context token."""
    action_loss: float = 0.0
    """Weight of an auxiliary loss: a linear read-out of the current position's trunk state
    regresses the data's macro-action there (normalized units), so the state must carry what
    a clone of the actions needs from the history (DESIGN.md "Options"; 0: the paper's
    L_prior only)."""
    action_size: int = 0
    """L x act_dim, the read-out's size (set from the data when ``action_loss`` or
    ``value_loss`` > 0)."""
    value_loss: float = 0.0
    """Weight of an auxiliary loss: a value read-out of (the current position's trunk state,
    the data's macro-action there in env units) regresses that token's G^(L) and G (its
    return-to-go), so the returns a planner scores a candidate with come from the context
    and the candidate's actions, not from what the candidate's code (and the outcomes the
    prior continues it with) remember (``--planner.value context``; DESIGN.md "Score and
    backup"; 0: the paper's L_prior only)."""
    depth_weights: tuple[float, ...] = ()
    """Weight of each depth's NLL in the loss, one number or one per depth (empty: all 1,
    the paper's L_prior). Less weight on the finer depths, which on expert data mostly code
    the behaviour's exploration noise (DESIGN.md "Options"); ``nll`` stays the plain sum."""

    @property
    def seq_len(self) -> int:
        return self.context_len + 2

    @property
    def reads_seen(self) -> bool:
        """Whether the prior reads ``seen`` (the context's real G^(L), observations or
        per-step rewards)."""
        return (self.context_returns or self.context_obs or self.context_rewards
                or self.context_step_obs)  # fmt: skip


PRIOR_PRESETS = {
    "paper": dict(width=512, n_layer=4, n_head=4, dropout=0.1),
    "paper-adroit": dict(width=256, n_layer=4, n_head=4, dropout=0.1),
    "cpu": dict(width=128, n_layer=2, n_head=4, dropout=0.0),  # NOTE(deviation): as rqvae.py
    "tiny": dict(width=32, n_layer=1, n_head=2, dropout=0.0),
}


def check_config(cfg: PriorConfig) -> None:
    """One clear error for a setting out of range (``data.check_settings``)."""
    w = cfg.depth_weights
    data.check_settings(cfg, "prior", {
        "n_head": (cfg.n_head >= 1, "at least 1"),
        "width": (cfg.width >= 1 and cfg.width % cfg.n_head == 0,
                  f"a multiple of --prior.n-head ({cfg.n_head})"),
        "n_layer": (cfg.n_layer >= 1, "at least 1"),
        "dropout": (0 <= cfg.dropout < 1, "in [0, 1)"),
        "action_loss": (cfg.action_loss >= 0, ">= 0 (0: off)"),
        "value_loss": (cfg.value_loss >= 0, ">= 0 (0: off)"),
        "depth_weights": (len(w) in (0, 1, cfg.depth) and all(x >= 0 for x in w),
                          f"empty, one weight or one per depth ({cfg.depth}), each >= 0"),
    })  # fmt: skip


def check_compatible(prior_cfg: PriorConfig, rqvae_cfg) -> None:
    """The prior models the RQ-VAE's codes: K, D, c and the observation size must agree."""
    for field in ("codebook_size", "depth", "context_len", "obs_dim"):
        a, b = getattr(prior_cfg, field), getattr(rqvae_cfg, field)
        if a != b:
            raise ValueError(
                f"prior {field}={a} does not match the RQ-VAE's {field}={b}; train the prior "
                "on codes of this RQ-VAE (same --rqvae settings)"
            )


# --------------------------------------------------------------------------- pure functions


def symlog(x):
    """``sign(x) log(1 + |x|)``: a scale that a few large bonuses cannot dominate."""
    if isinstance(x, torch.Tensor):
        return torch.sign(x) * torch.log1p(x.abs())
    return np.sign(x) * np.log1p(np.abs(x))


def return_stats(gl: np.ndarray) -> tuple[float, float]:
    """Mean and std of ``symlog(x)`` over a dataset's G^(L) (or per-step rewards) ``(N,)``:
    the standardization of the context rewards the prior reads (``context_returns``,
    ``context_rewards``)."""
    z = symlog(np.asarray(gl, np.float64))
    return float(z.mean()), float(max(z.std(), 1e-3))


def top_k_temp_cat(
    logits: torch.Tensor,
    temperature: float,
    top: float,
    generator=None,
    num_samples: int = 1,
    u: torch.Tensor | None = None,
) -> torch.Tensor:
    """App. A ``TopKTempCat``: keep the ``top`` best codes (a count >= 1, or a fraction of K
    in (0, 1)), divide by ``temperature``, sample. logits ``(..., K)`` -> ``(..., n)``.

    Draws by inverse CDF from uniforms ``u`` ``(..., n)`` (from ``generator`` when not given),
    so a caller can hand every row its own random stream (the planner does: one generator
    per root, whatever the batch). ``temperature == 0`` is the argmax.
    """
    K = logits.shape[-1]
    k = min(K, int(top) if top >= 1 else max(1, math.ceil(top * K)))
    if temperature <= 0:
        return logits.argmax(-1, keepdim=True).expand(*logits.shape[:-1], num_samples)
    vals, idx = logits.topk(k, dim=-1)  # sorted, best first
    cdf = F.softmax(vals / temperature, dim=-1).cumsum(-1)
    if u is None:
        u = torch.rand(*logits.shape[:-1], num_samples, generator=generator, device=logits.device)
    pick = torch.searchsorted(cdf, (u * cdf[..., -1:]).contiguous()).clamp(max=k - 1)
    return idx.gather(-1, pick)


def prior_nll(logits: torch.Tensor, codes: torch.Tensor, mask: torch.Tensor, weights=None) -> dict:
    """Teacher-forced ``-sum_l log p(k_{t,l} | ...)`` averaged over the real positions.

    logits ``(B, T, D, K)``, codes ``(B, T, D)``, mask ``(B, T)`` -> ``nll`` (nats per
    position, summed over depths; the loss), ``nll_d{l}`` per depth, ``bits_per_code``,
    and ``per_position`` ``(T,)`` (mean NLL at each chunk position, for analysis); with
    ``weights`` (one per depth) also ``weighted``, ``sum_l w_l nll_d{l}``.
    """
    logits = logits.float()  # the loss in fp32, also under bf16 autocast
    nll = F.cross_entropy(logits.flatten(0, -2), codes.flatten(), reduction="none")
    nll = nll.view(codes.shape) * mask.unsqueeze(-1)  # (B, T, D)
    n = mask.sum().clamp(min=1)
    out = {"nll": nll.sum() / n}
    if weights is not None:
        w = torch.as_tensor(weights, dtype=nll.dtype, device=nll.device)
        out["weighted"] = (nll * w).sum() / n
    for l in range(codes.shape[-1]):
        out[f"nll_d{l + 1}"] = nll[..., l].sum().detach() / n
    out["bits_per_code"] = out["nll"].detach() / (codes.shape[-1] * math.log(2))
    out["per_position"] = nll.sum(-1).sum(0).detach() / mask.sum(0).clamp(min=1)
    return out


def shallower_sums(e: torch.Tensor) -> torch.Tensor:
    """Code embeddings ``(..., D, w)`` -> partial sums of the shallower depths ``(..., D, w)``:
    ``sum_{j<l} e_j`` at depth l (zero at depth 1), the depth head's input."""
    return torch.cat([torch.zeros_like(e[..., :1, :]), e[..., :-1, :].cumsum(-2)], -2)


def per_depth(values: float | Sequence[float], depth: int) -> list[float]:
    """A per-depth setting from one number or one per depth."""
    if isinstance(values, (int, float)):
        return [float(values)] * depth
    values = list(values)
    if len(values) == 1:
        return values * depth
    if len(values) != depth:
        raise ValueError(f"need 1 or {depth} per-depth values, got {len(values)}: {values}")
    return values


# --------------------------------------------------------------------------- model


class Prior(nn.Module):
    """Temporal trunk + shared MLP depth head (Sec. 3.2)."""

    def __init__(
        self,
        cfg: PriorConfig,
        obs_mean=None,
        obs_std=None,
        gl_stats=(0.0, 1.0),
        r_stats=(0.0, 1.0),
        value_stats=((0.0, 0.0), (1.0, 1.0)),
    ):
        super().__init__()
        self.cfg = cfg
        w, K, D = cfg.width, cfg.codebook_size, cfg.depth
        self.code_emb = nn.Embedding(K, w)
        self.start = nn.Parameter(torch.randn(w) * 0.02)
        self.pad = nn.Parameter(torch.randn(w) * 0.02)
        self.pos = nn.Parameter(torch.randn(cfg.seq_len, w) * 0.02)
        self.obs_emb = nn.Linear(cfg.obs_dim, w)
        self.trunk = CausalTransformer(w, cfg.n_layer, cfg.n_head, cfg.dropout)
        self.depth_emb = nn.Parameter(torch.randn(D, w) * 0.02)
        self.head = nn.Sequential(nn.Linear(3 * w, 2 * w), nn.GELU(), nn.Linear(2 * w, K))
        mean = torch.zeros(cfg.obs_dim) if obs_mean is None else torch.as_tensor(obs_mean)
        std = torch.ones(cfg.obs_dim) if obs_std is None else torch.as_tensor(obs_std)
        self.register_buffer("obs_mean", mean.float())
        self.register_buffer("obs_std", std.float())
        if cfg.reads_seen:
            # NOTE(deviation): the paper's prior reads the context through its codes only, and
            # only the current observation (both off by default).
            # One small MLP over [z, o], not a linear map per field: a reward mixes levels
            # (bonuses) with the small part that carries the hidden variable, and what that
            # part says can depend on the observation it was earned in (pen: the pen's
            # orientation times the hidden goal's) -- only a joint nonlinear read has both
            L = cfg.macro_len
            n_in = (int(cfg.context_returns) + cfg.obs_dim * int(cfg.context_obs)
                    + L * int(cfg.context_rewards)
                    + (L - 1) * cfg.obs_dim * int(cfg.context_step_obs))  # fmt: skip
            self.seen_emb = nn.Sequential(nn.Linear(n_in, w), nn.GELU(), nn.Linear(w, w))
            self.register_buffer("gl_stats", torch.tensor(gl_stats, dtype=torch.float32))
            if cfg.context_rewards:
                self.register_buffer("r_stats", torch.tensor(r_stats, dtype=torch.float32))
        if cfg.action_loss > 0:
            if cfg.action_size <= 0:
                raise ValueError("action_loss needs action_size = L x act_dim (config.sync)")
            # NOTE(deviation): an auxiliary regression, not in the paper's L_prior (off)
            self.act_head = nn.Linear(w, cfg.action_size)
        if cfg.value_loss > 0:
            if cfg.action_size <= 0:
                raise ValueError("value_loss needs action_size = L x act_dim (config.sync)")
            # NOTE(deviation): the paper scores a candidate by the G^(L) its own code decodes
            # to; this read-out (off by default) predicts it from the context and the
            # candidate's actions instead (planner value=context)
            self.value_head = nn.Sequential(
                nn.Linear(w + cfg.action_size, w), nn.GELU(), nn.Linear(w, 2)
            )
            # means and stds of the data's (G^(L), G), env units: the read-out's scale
            self.register_buffer("value_stats", torch.tensor(value_stats, dtype=torch.float32))

    def seen_features(self, seen, pad, start: int):
        """What the trunk adds for what the agent saw of the context tokens at positions
        ``start ..``: seen ``(B, T', S)`` = [G^(L), o, r_1..r_L, o_2..o_L] in env units ->
        ``(B, T', w)``, ``seen_emb`` of the standardized ``symlog(G^(L))``
        (``context_returns``), the normalized observation (``context_obs``), the
        standardized ``symlog`` of the per-step rewards (``context_rewards``) and the
        normalized later observations (``context_step_obs``); zero on pads
        and from the current token on (position c: its rewards are what the planner
        predicts, masked as in the encoder; its observation is the current one, read at
        every position)."""
        pos = start + torch.arange(pad.shape[1], device=pad.device)
        known = (~pad & (pos < self.cfg.context_len)).unsqueeze(-1)
        x, at = [], data.seen_slices(self.cfg.obs_dim, self.cfg.macro_len)
        if self.cfg.context_returns:
            x.append((symlog(seen[..., at["GL"]]) - self.gl_stats[0]) / self.gl_stats[1])
        if self.cfg.context_obs:
            x.append((seen[..., at["obs"]] - self.obs_mean) / self.obs_std)
        if self.cfg.context_rewards:
            x.append((symlog(seen[..., at["rewards"]]) - self.r_stats[0]) / self.r_stats[1])
        if self.cfg.context_step_obs:
            later = seen[..., at["later"]].unflatten(-1, (-1, self.cfg.obs_dim))
            x.append(((later - self.obs_mean) / self.obs_std).flatten(-2))
        return self.seen_emb(torch.where(known, torch.cat(x, -1), 0.0)) * known

    def trunk_states(
        self,
        codes,
        pad,
        obs,
        past=None,
        start: int = 0,
        first: bool = True,
        seen=None,
        rows: int | None = None,
    ):
        """h for the positions after ``codes``. codes ``(B, T', D)`` (the stacks of positions
        ``start .. start+T'-1``), pad ``(B, T')``, observation in env units ``(B, obs_dim)``,
        ``seen`` ``(B, T', S)`` those tokens' [G^(L), o, r_1..r_L, o_2..o_L] in env units
        (read with ``context_returns`` / ``context_obs`` / ``context_rewards`` /
        ``context_step_obs`` only; required there when a context position is among them).

        Position t reads the stack of t-1, so with ``first`` (a call from position 0) the
        start vector is prepended and h has ``T'+1`` rows: ``h[:, t]`` predicts the stack at
        t. With a cache ``past`` of earlier positions, h has ``T'`` rows predicting positions
        ``start+1 ..``. -> h ``(B, T'(+1), w)``, cache. ``rows``: h of the last ``rows``
        positions suffices (the caller reads no other; the cache keeps every position): the
        trunk computes only those in its last block. A trunk may ignore it and return all.
        """
        B = codes.shape[0]
        e = self.code_emb(codes).sum(-2)  # (B, T', w)
        if self.cfg.reads_seen and start < self.cfg.context_len:
            if seen is None:
                raise ValueError(
                    "this prior reads what the agent saw of its context (context_returns / "
                    "context_obs / context_rewards / context_step_obs): pass seen, the context "
                    "tokens' [G^(L), o, r_1..r_L, o_2..o_L] in env units (data.seen_features)"
                )
            e = e + self.seen_features(seen, pad, start)
        e = torch.where(pad.unsqueeze(-1), self.pad, e)
        if first:
            e = torch.cat([self.start.expand(B, 1, -1), e], 1)
        p0 = 0 if first else start + 1
        obs_n = (obs - self.obs_mean) / self.obs_std
        # NOTE(deviation): Sec. 3.2 writes o_t per position; the planner only ever knows the
        # decision node's observation, so every position of a sequence gets that one
        # observation, in training (the current token's) and in the tree (DESIGN.md).
        x = e + self.pos[p0 : p0 + e.shape[1]] + self.obs_emb(obs_n).unsqueeze(1)
        return self.trunk(x, past, rows)

    def head_parts(self):
        """The depth head's first layer on ``[h, depth embedding, partial sum]``, split into
        its three blocks of columns -> (W_h, W_d, W_p) ``(2w, w)`` each. ``W [h; d; p] =
        W_h h + W_d d + W_p p`` is the same number as the layer on the concatenation, but h's
        part is computed once for all depths and the partial sum, zero at depth 1, is never
        multiplied (at D = 1, a third of the matmul)."""
        return self.head[0].weight.split(self.cfg.width, 1)

    def head_logits(self, h: torch.Tensor, partial: torch.Tensor | None, l: int) -> torch.Tensor:
        """Depth-l logits ``(..., K)`` from h ``(..., w)`` and the partial sum ``(..., w)``
        (zero at l = 0)."""
        W_h, W_d, W_p = self.head_parts()
        pre = F.linear(h, W_h) + F.linear(self.depth_emb[l], W_d, self.head[0].bias)
        if l > 0:
            pre = pre + F.linear(partial, W_p)
        return self.head[2](self.head[1](pre))

    def forward(self, codes, pad, obs, seen=None, read_actions: bool = False, actions=None):
        """Teacher-forced logits ``(B, T, D, K)`` for codes ``(B, T, D)`` of whole chunks
        (``seen`` ``(B, T, S)``: the tokens' [G^(L), o, r_1..r_L, o_2..o_L], env units,
        for a prior that reads it); with ``read_actions`` also the action read-out of the current
        position ``(B, action_size)`` (``action_loss``), with ``actions`` ``(B, action_size)``
        (env units) also the standardized value read-out ``(B, 2)`` of the current position and
        those actions (``value_loss``). The read-outs are in the forward so that a
        DistributedDataParallel wrapper syncs their gradients."""
        h = self.states(codes, pad, obs, seen)
        out = [self.logits(h, codes)]
        now = h[:, self.cfg.context_len]
        if read_actions:
            out.append(self.act_head(now))
        if actions is not None:
            out.append(self.value_z(now, actions))
        return out[0] if len(out) == 1 else tuple(out)

    def value_z(self, h, actions) -> torch.Tensor:
        """The value read-out, standardized: states h ``(..., w)`` and macro-actions
        ``(..., L x act_dim)`` in env units -> (G^(L), G) ``(..., 2)``."""
        return self.value_head(torch.cat([h, actions.to(h.dtype)], -1))

    def context_value(self, h, actions):
        """The G^(L) and G (return-to-go) the value read-out predicts, env units, each
        ``(...)``, for states h ``(..., w)`` and macro-actions ``(..., L x act_dim)`` in env
        units (``value_loss``)."""
        mean, std = self.value_stats
        x = self.value_z(h, actions).float() * std + mean
        return x[..., 0], x[..., 1]

    def states(self, codes, pad, obs, seen=None) -> torch.Tensor:
        """Teacher-forced trunk states ``(B, T, w)``: ``h[:, t]`` predicts the stack at t."""
        seen = None if seen is None else seen[:, :-1]
        return self.trunk_states(codes[:, :-1], pad[:, :-1], obs, seen=seen)[0]

    def logits(self, h, codes) -> torch.Tensor:
        """Depth-head logits ``(B, T, D, K)`` from states h ``(B, T, w)``, the shallower depths
        teacher-forced from codes ``(B, T, D)``."""
        W_h, W_d, W_p = self.head_parts()
        pre = F.linear(h, W_h).unsqueeze(2) + F.linear(self.depth_emb, W_d, self.head[0].bias)
        if self.cfg.depth > 1:  # (B, T, D, 2w); depth 1's partial sum is zero
            deeper = F.linear(shallower_sums(self.code_emb(codes))[:, :, 1:], W_p)
            pre = pre + F.pad(deeper, (0, 0, 1, 0))
        return self.head[2](self.head[1](pre))

    # -- the planner's queries: one trunk call for all rows ---------------------------------

    def context_state(self, obs, ctx, pad, seen=None):
        """Trunk over a context: obs ``(N, obs_dim)`` env units, ctx ``(N, c, D)``, pad
        ``(N, c)``, seen ``(N, c, S)`` the context's [G^(L), o, r_1..r_L, o_2..o_L] (for
        a prior that reads it) -> h ``(N, w)`` predicting the current stack (position c),
        and the cache."""
        h, cache = self.trunk_states(ctx, pad, obs, seen=seen, rows=1)
        return h[:, -1], cache

    def next_state(self, cache, cur, obs):
        """h ``(N', w)`` predicting the next stack (position c+1) given the current stack
        ``cur`` ``(N', D)`` and observation ``obs`` ``(N', obs_dim)``, from the cache of a
        ``context_state`` of N rows: ``N' = N * g`` rows, row i continuing context ``i // g``
        (the g candidates of a node share its cache: ``rqvae.prefix_attention``)."""
        c = self.cfg.context_len
        pad = torch.zeros(cur.shape[0], 1, dtype=torch.bool, device=cur.device)
        h, _ = self.trunk_states(cur.unsqueeze(1), pad, obs, cache, start=c, first=False)
        return h[:, -1]

    def sample_from(self, h, n_coarse: int, n_complete: int, temperature, top, u):
        """Alg. ``SampleStack`` from trunk states h ``(N, w)``, depth by depth, all rows at
        once: ``n_coarse`` depth-1 draws per row, each completed ``n_complete`` times to depth
        D. ``temperature`` / ``top``: one value or one per depth (temperature 0: the argmax).
        ``u`` ``(N, n, D)`` are the uniforms to draw with (the planner gives every root its
        own stream); depth 1 reads ``u[:, ::n_complete, 0]``. -> stacks ``(N, n, D)``,
        untempered log-probabilities ``(N, n)`` of the whole stack, ``n = n_coarse *
        n_complete``.
        """
        temps, tops = per_depth(temperature, self.cfg.depth), per_depth(top, self.cfg.depth)
        logits = self.head_logits(h, None, 0)
        k1 = top_k_temp_cat(logits, temps[0], tops[0], u=u[:, ::n_complete, 0])  # (N, M)
        k1 = k1.repeat_interleave(n_complete, 1)  # (N, n)
        logp = F.log_softmax(logits, -1).gather(-1, k1)
        return self.complete_from(h, k1.unsqueeze(-1), temperature, top, u, logp)

    def complete_from(self, h, prefix, temperature, top, u, logp=None):
        """The rest of ``SampleStack``: prefixes ``(N, n, d)`` (the first d codes of n stacks
        per row) drawn on to depth D from trunk states h ``(N, w)`` with uniforms ``u`` ``(N,
        n, D)`` (depth l reads ``u[..., l]``). -> stacks ``(N, n, D)``, untempered
        log-probabilities ``(N, n)`` of the drawn depths (plus ``logp``, the prefix's)."""
        D, (N, n, d) = self.cfg.depth, prefix.shape
        temps, tops = per_depth(temperature, D), per_depth(top, D)
        logp = torch.zeros(N, n, device=h.device) if logp is None else logp
        h = h.unsqueeze(1).expand(N, n, -1)
        codes, partial = list(prefix.unbind(-1)), self.code_emb(prefix).sum(-2)
        for l in range(d, D):
            logits = self.head_logits(h, partial, l)
            k = top_k_temp_cat(logits, temps[l], tops[l], u=u[..., l : l + 1]).squeeze(-1)
            logp = logp + F.log_softmax(logits, -1).gather(-1, k.unsqueeze(-1)).squeeze(-1)
            codes.append(k)
            partial = partial + self.code_emb(k)
        return torch.stack(codes, -1), logp

    # -- checkpoints ---------------------------------------------------------------------------

    def checkpoint(self) -> dict:
        return {"config": asdict(self.cfg), "model": self.state_dict()}

    @classmethod
    def from_checkpoint(cls, ckpt: dict, expect: PriorConfig | None = None) -> Prior:
        """Rebuild from ``checkpoint()``; with ``expect``, a config mismatch is a clear error."""
        model = cls(load_config(PriorConfig, ckpt["config"], expect, "prior"))
        # checkpoints from before context_obs called the same G^(L)-only MLP gl_emb
        state = {k.replace("gl_emb.", "seen_emb.", 1): v for k, v in ckpt["model"].items()}
        model.load_state_dict(state)
        return model


# --------------------------------------------------------------------------- construction

# The seam to swap the prior: train.py, config.load_run, the tests and the benches build,
# train, load and wrap it only through these four functions. Another prior class swaps in
# here (and in PRIOR_PRESETS) if it offers what ``Prior`` offers them: ``forward(codes, pad,
# obs)`` -> logits ``(B, T, D, K)``, ``context_state``, ``next_state``,
# ``sample_from``, ``checkpoint`` (README "Changing the method").


def build(
    cfg: PriorConfig,
    obs_mean=None,
    obs_std=None,
    gl_stats=(0.0, 1.0),
    r_stats=(0.0, 1.0),
    value_stats=((0.0, 0.0), (1.0, 1.0)),
) -> Prior:
    """The stage-2 model of ``cfg``; ``obs_mean`` / ``obs_std`` normalize its observation,
    ``gl_stats`` / ``r_stats`` (``return_stats`` of the data's G^(L) / per-step rewards) the
    context rewards it reads with ``context_returns`` / ``context_rewards``, ``value_stats``
    (the means and the stds of the data's G^(L) and G, env units) the value read-out's
    targets (``value_loss``)."""
    return Prior(cfg, obs_mean, obs_std, gl_stats, r_stats, value_stats)


def load(ckpt: dict, expect: PriorConfig | None = None) -> Prior:
    """The model of a ``checkpoint()``; with ``expect``, another config is a clear error."""
    return Prior.from_checkpoint(ckpt, expect)


def action_mse(pred, target, mask) -> torch.Tensor:
    """Mean squared error per action feature over the real rows: pred / target ``(B, A)``,
    mask ``(B,)``."""
    err = (pred.float() - target).pow(2).mean(-1) * mask
    return err.sum() / mask.sum().clamp(min=1)


def value_mse(z, returns, stats, mask) -> torch.Tensor:
    """Mean squared error (over rows and both fields) of the standardized value read-out z
    ``(B, 2)`` against ``returns`` = (G^(L), G) ``(B, 2)`` (env units; ``stats`` their means
    and stds ``(2, 2)``) over the real rows ``mask`` ``(B,)``."""
    err = (z.float() - (returns - stats[0]) / stats[1]).pow(2).mean(-1) * mask
    return err.sum() / mask.sum().clamp(min=1)


def loss(model, codes, pad, obs, mask, seen=None, actions=None, current=None) -> dict:
    """L_prior (Sec. 3.2) of a batch: ``prior_nll`` of the teacher-forced logits. codes
    ``(B, T, D)``, pad / mask ``(B, T)``, obs ``(B, obs_dim)`` env units, seen ``(B, T, S)``
    the tokens' [G^(L), o, r_1..r_L, o_2..o_L] in env units (read only by a prior that reads
    them, ``reads_seen``); actions ``(B, L * act_dim)`` the current token's
    macro-action, normalized (read only with ``action_loss``); current = (its macro-action
    ``(B, L * act_dim)``, its (G^(L), G) ``(B, 2)``), env units (read only with
    ``value_loss``).
    -> ``prior_nll``'s dict and ``loss``, what to minimize: the NLL (over depths weighted by
    ``depth_weights``), plus ``action_loss`` times ``action_mse`` and ``value_loss`` times
    ``value_mse``."""
    net = getattr(model, "module", model)  # model may be a DistributedDataParallel wrapper
    cfg = net.cfg
    read_a, read_v = cfg.action_loss > 0, cfg.value_loss > 0
    if not (read_a or read_v):
        return nll_loss(model(codes, pad, obs, seen), codes, mask, cfg)
    if read_a and actions is None:
        raise ValueError("this prior has an action loss: pass the current actions")
    if read_v and current is None:
        raise ValueError("this prior has a value loss: pass the current actions, G^(L) and G")
    logits, *read = model(codes, pad, obs, seen, read_a, current[0] if read_v else None)
    out = nll_loss(logits, codes, mask, cfg)
    now = mask[:, cfg.context_len].float()
    if read_a:
        out["action_mse"] = action_mse(read[0], actions, now)
        out["loss"] = out["loss"] + cfg.action_loss * out["action_mse"]
    if read_v:
        out["value_mse"] = value_mse(read[-1], current[1], net.value_stats, now)
        out["loss"] = out["loss"] + cfg.value_loss * out["value_mse"]
    return out


def nll_loss(logits, codes, mask, cfg: PriorConfig) -> dict:
    """``prior_nll`` and ``loss``: the NLL, its depths weighted by ``cfg.depth_weights``."""
    w = per_depth(cfg.depth_weights, cfg.depth) if cfg.depth_weights else None
    out = prior_nll(logits, codes, mask, w)
    out["loss"] = out["nll"] if w is None else out["weighted"]
    return out


# --------------------------------------------------------------------------- planner adapter


class LatentModel:
    """The frozen RQ-VAE + prior as the planner's ``mcts.PlannerModel``.

    ``node`` runs the prior trunk and the decoder over each node's context once; every
    later query of that node's candidates and outcomes runs only the new positions against
    those cached keys/values. The decoder is causal, so a candidate's G^(L) and macro-action
    come from (context, candidate) alone and the next token's G and observation from
    (context, candidate, outcome): one pass decodes a candidate and its outcomes side by
    side (``decode_candidates``), which leaves the candidates' decoded
    macro-actions in the node's state, where ``macro_action`` reads the chosen stack's (the
    planner's executed one is a root candidate: no second decode). Every query runs in
    ``torch.inference_mode`` (no autograd bookkeeping at all, about a tenth of a decision):
    its tensors are for planning only.
    Shapes: P nodes, S candidates, n outcomes.
    """

    def __init__(self, rqvae_model, prior_model: Prior, gamma: float = 0.99):
        check_compatible(prior_model.cfg, rqvae_model.cfg)
        self.rq, self.prior = rqvae_model.eval(), prior_model.eval()
        self.c, self.gamma = prior_model.cfg.context_len, gamma

    @torch.inference_mode()
    def node(self, obs, ctx, pad, seen=None) -> dict:
        """obs ``(P, obs_dim)`` env units, ctx ``(P, c, D)``, pad ``(P, c)``, seen ``(P, c, S)``
        the context's [G^(L), o, r_1..r_L, o_2..o_L] in env units where known (None: the
        decoder's reconstruction of them from the codes, its G^(L) spread evenly over the L
        steps, its observations joined by straight lines; read only by a prior that reads
        them)."""
        derive = seen is None and self.prior.cfg.reads_seen  # seen from the decoded context
        # the decoder's cache is all the queries read of the context, unless seen is derived
        x, dcache = self.rq.decode(ctx, pad, obs, rows=None if derive else 0)
        if derive:
            lay, gamma = self.rq.cfg.layout, self.gamma
            o = x[..., lay.obs]
            nxt = torch.cat([o[:, 1:], obs.unsqueeze(1)], 1)  # each token's next observation
            r = data.spread_return(x[..., lay.GL], lay.L, gamma)
            seen = data.seen_features(lay, x, r, data.between(o, nxt, lay.L))
        h, pcache = self.prior.context_state(obs, ctx, pad, seen)
        return {"obs": obs, "h": h, "pcache": pcache, "dcache": dcache}

    @torch.inference_mode()
    def sample(self, node, n_coarse, n_complete, u, temperature, top):
        return self.prior.sample_from(node["h"], n_coarse, n_complete, temperature, top, u)

    @torch.inference_mode()
    def complete(self, node, prefix, n, u, temperature, top):
        """n completions ``(P, n, D)`` of prefixes ``(P, d)`` from the prior; u ``(P, n, D)``."""
        pre = prefix.unsqueeze(1).expand(-1, n, -1)
        return self.prior.complete_from(node["h"], pre, temperature, top, u)[0]

    @torch.inference_mode()
    def greedy(self, node):
        """The argmax code at each depth (the H = 0 ablation): -> ``(P, D)``."""
        h = node["h"]
        u = torch.zeros(h.shape[0], 1, self.prior.cfg.depth, device=h.device)  # unused at T 0
        return self.prior.sample_from(h, 1, 1, 0.0, 1, u)[0][:, 0]

    def _decode(self, node, stacks, branches: int = 0):
        """Decode stacks ``(P, S, s, D)`` placed after each node's context (``branches``: the
        first of the s and alternatives for the token after it, ``rqvae.RQVAE.decode_z``)
        -> fields of the s new positions ``(P, S, s, ...)``."""
        P, S, s, D = stacks.shape
        obs = node["obs"].repeat_interleave(S, 0)
        pad = torch.zeros(P * S, s, dtype=torch.bool, device=stacks.device)
        x, _ = self.rq.decode(
            stacks.reshape(P * S, s, D), pad, obs, node["dcache"], self.c, branches=branches
        )
        return self.rq.fields(x.reshape(P, S, s, -1))

    @torch.inference_mode()
    def decode_current(self, node, stacks) -> dict:
        """The current token decoded for candidate stacks ``(P, S, D)``: ``GL`` and ``G``
        ``(P, S)``, ``actions`` ``(P, S, L, act_dim)`` clipped to [-1, 1], ``obs``."""
        f = self._decode(node, stacks.unsqueeze(2))
        out = {k: v[:, :, 0] for k, v in f.items()}
        out["actions"] = out["actions"].clamp(-1.0, 1.0)
        return out

    @torch.inference_mode()
    def decode_candidates(self, node, stacks, outcomes, source: str = "code"):
        """Alg. steps 2 and 4 in one decoder pass: candidate stacks ``(P, S, D)`` as the
        current token, each followed by its n outcome stacks ``(P, S, n, D)`` as alternatives
        for the next one (side by side, each reading the context, its candidate and itself)
        -> (value, G ``(P, S, n)``, observation ``(P, S, n, obs_dim)`` of the next token).

        value ``source="code"``: the G^(L) ``(P, S)`` the decoder reads from the stack (the
        paper's); ``"context"``: the prior's value read-out of the node's state and the
        stack's decoded actions, (G^(L), G) each ``(P, S)`` (``value_loss``; planner
        ``value=context``). The candidates' decoded macro-actions stay in the node, where
        ``macro_action`` reads the executed one (a root candidate): no second decode."""
        if source not in ("code", "context"):
            raise ValueError(f"decode_candidates: source {source!r} is not 'code' or 'context'")
        P, S, n, _ = outcomes.shape
        f = self._decode(node, torch.cat([stacks.unsqueeze(2), outcomes], 2), n)
        node["decoded"] = (stacks, f["actions"][:, :, :1])  # (P, S, 1, L, act_dim), unclipped
        G, obs = f["G"][:, :, 1:], f["obs"][:, :, 1:]
        if source == "code":
            return f["GL"][:, :, 0], G, obs
        if not hasattr(self.prior, "value_head"):
            raise ValueError(
                "--planner.value context reads the prior's value read-out, which this prior "
                "has not: train it with --prior.value-loss 1 (or plan with value=full)"
            )
        acts = f["actions"][:, :, 0].clamp(-1.0, 1.0).flatten(-2)  # (P, S, L * act_dim)
        h = node["h"].unsqueeze(1).expand(P, S, -1)
        return self.prior.context_value(h, acts), G, obs

    @torch.inference_mode()
    def current_values(self, node, stacks):
        """(G^(L), G) ``(P, S)`` the decoder reads from candidate stacks ``(P, S, D)`` as the
        current token, no outcomes (planner ``leaf_value=current``); like
        ``decode_candidates``, the decoded macro-actions stay in the node."""
        f = self._decode(node, stacks.unsqueeze(2))
        node["decoded"] = (stacks, f["actions"][:, :, :1])
        return f["GL"][:, :, 0], f["G"][:, :, 0]

    def current_return(self, node, stacks, source: str = "code"):
        """``decode_candidates``' value of stacks ``(P, S, D)`` alone (no outcomes)."""
        return self.decode_candidates(node, stacks, stacks[:, :, None][:, :, :0], source)[0]

    @torch.inference_mode()
    def sample_outcomes(self, node, stacks, n, u, temperature, top):
        """Outcome stacks ``(P, S, n, D)`` for candidates ``(P, S, D)``; u ``(P, S, n, D)``."""
        P, S, D = stacks.shape
        h = self.prior.next_state(
            node["pcache"], stacks.reshape(P * S, D), node["obs"].repeat_interleave(S, 0)
        )
        out, _ = self.prior.sample_from(h, n, 1, temperature, top, u.reshape(P * S, n, D))
        return out.reshape(P, S, n, D)

    @torch.inference_mode()
    def macro_action(self, node, stack):
        """Decoded macro-action ``(P, L, act_dim)`` of stacks ``(P, d)`` (``(P, S, L,
        act_dim)`` of ``(P, S, d)``), clipped to [-1, 1]."""
        if stack.dim() == 3:
            return self.decode_current(node, stack)["actions"]
        stacks, actions = node.get("decoded", (None, None))
        if stacks is not None and stacks.shape[::2] == stack.shape:
            hit = (stacks == stack[:, None]).all(-1)  # (P, S): decoded by decode_candidates
            if bool(hit.any(1).all()):
                return actions[torch.arange(len(stack)), hit.int().argmax(1), 0].clamp(-1.0, 1.0)
        return self.decode_current(node, stack[:, None])["actions"][:, 0]


def planner_model(rqvae_model, prior_model, gamma: float = 0.99) -> LatentModel:
    """The frozen stage-1 and stage-2 models as the planner's ``mcts.PlannerModel``
    (``gamma``: the run's, for a context's G^(L) spread over its steps)."""
    return LatentModel(rqvae_model, prior_model, gamma)
