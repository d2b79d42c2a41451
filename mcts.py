"""Pre-constructed latent search tree and P-UCT planning over it.

Paper: Sec. 3.3 "Latent Search Tree", "Policy-guided selection" (the P-UCT formula),
"Parallel expansion and backpropagation"; App. A, Alg. "Pre-constructing the Latent Search
Space" (``build_tree`` follows it step by step) and ``SampleStack``.

A decision node is ``(o, ctx)``: an observation and the last c code stacks. An edge out of it
is a code stack k. Its score is ``mean_n [G^(L)(k) + gamma^L G(y_next^n)]`` over N outcome
stacks sampled from the prior and decoded; the successor node is ``(mean_n o_next^n,
ctx[1:] + [k])`` (for a model that reads the context's rewards, they slide with it: the
real ones, then the decoded G^(L) of the path's stacks, spread evenly over their L steps).
The tree is built level by level, every stage of a level one batched model call over all
nodes of all R roots, then searched with P-UCT for a fixed number of iterations: plain loops
over each tree's flat arrays, compiled by numba (``search_tree``; no model calls).

This file imports no model: the planner talks to the RQ-VAE + prior through
``PlannerModel`` (the real adapter is ``prior.LatentModel``; the tests use a fake).

Shapes: ``R`` roots (parallel episodes), ``W`` nodes of a level per root, ``S`` candidates per
node, ``N`` outcomes, ``D`` depth, ``c`` context length, ``Nn`` nodes per tree (flat).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numba
import numpy as np
import torch

import data


@dataclass
class PlannerConfig:
    n_coarse: int = 16
    """M: depth-1 samples at the root."""
    n_completions: int = 1
    """J: residual completions per coarse sample (paper: 1 for D = 1, 4 for Adroit)."""
    n_outcomes: int = 4
    """N: outcome stacks sampled per candidate to score it."""
    n_proposals: int = 4
    """B: stacks proposed per node below the root."""
    tree_depth: int = 3
    """H: tree levels = primitive planning horizon / L (paper: 9 / 3). 0 = no search."""
    keep_frac: float = 0.5
    """kappa_keep: fraction of a node's (distinct) candidates kept (paper: 50 % / 10 %)."""
    iterations: int = 100
    """MCTS iterations over the cached tree."""
    c1: float = 1.25
    c2: float = 19652.0
    puct_temperature: float = 2.0
    """T of the P-UCT prior softmax(l / T) (paper: 2 MuJoCo, 1 Adroit)."""
    gamma: float = 0.99
    macro_len: int = 3
    """L, for the gamma^L discount between macro steps."""
    sample_temperature: tuple[float, ...] = (1.0,)
    """xi per depth for TopKTempCat (one value = all depths)."""
    sample_top: tuple[float, ...] = (0.25,)
    """rho per depth: codes kept by TopKTempCat, a fraction of K (< 1) or a count."""
    value: str = "full"
    """How a candidate is scored: full (``G^(L) + gamma^L G(next)``) | gl-only (``G^(L)``,
    no next-token value) | blind (the full scores shuffled among each node's candidates
    before keep and backup: an ablation that leaves the tree's shape, prior and visit
    machinery intact but removes what the value says) | context (the score is the return-to-go
    G and the edge's reward the G^(L) that the prior's value read-out predicts from the
    node's context and the candidate's decoded actions, instead of what the candidate's code
    and its sampled outcomes remember; a prior trained with ``--prior.value-loss``)."""
    act_depth: int = 0
    """Decode the executed macro-action from the first ``act_depth`` codes of the chosen
    stack (0 = all D). The finer residual codes of expert data mostly carry the behaviour's
    exploration noise (docs/results.md), which a coarser decode leaves out."""
    act_mean: int = 0
    """Execute the mean of the macro-actions decoded from this many completions, drawn from
    the prior, of the chosen stack's first ``act_depth`` codes (1 when ``act_depth`` is 0);
    0 = decode the chosen stack itself. What the finer codes add of the data's exploration
    noise averages out; what the prior predicts of them stays."""
    root_greedy: bool = False
    """Put the prior's greedy stack (what H = 0 plays) among the root's candidates, in place
    of the first sample, so that the search always weighs it (it is kept if it scores)."""
    leaf_value: str = "outcomes"
    """How the last level's candidates (the leaves) are scored: ``outcomes`` (the paper's,
    as every level: ``G^(L) + gamma^L G(next)`` over N sampled outcomes) | ``current`` (the
    return-to-go G the decoder reads from the candidate's own token, ``G = G^(L) + gamma^L
    G(next)`` in expectation under the data's behaviour; no outcomes are sampled or decoded
    there: 489 instead of 775 MFLOP a decision at C = 6, M = 16, H = 3). Only with ``value``
    full or blind."""
    prior_weight: float = 0.0
    """beta: add ``beta * (l - max l)`` to each candidate's G^(L) and score, l the prior's
    log-probability of the stack and the max over the node's candidates (0 = the paper's
    score; the MuJoCo ``cpu`` preset uses 1). A sampled candidate's value is a noisy estimate,
    and the best of many noisy estimates is an optimistic one: beta > 0 makes a stack the
    prior finds unlikely under this node's context prove more return for each nat it lies
    below the node's likeliest candidate (DESIGN.md "Score and backup")."""
    outcome_risk: float = 0.0
    """lambda: score a candidate by ``mean_n(v) - lambda * std_n(v)`` over its N outcome values
    ``v = G^(L) + gamma^L G(next)`` instead of their mean (0 = the paper's): a candidate whose
    sampled futures disagree (some of them a fall) counts less. Levels scored with outcomes
    only (not ``value`` gl-only / context, nor the leaves of ``leaf_value`` current)."""


VALUE_MODES = ("full", "gl-only", "blind", "context")
OUTCOME_VALUES = ("full", "blind")
"""The value modes that score candidates over their sampled outcomes."""
LEAF_VALUES = ("outcomes", "current")

PLANNER_PRESETS = {
    "paper": dict(n_coarse=16, n_completions=1, n_outcomes=4, n_proposals=4, tree_depth=3,
                  keep_frac=0.5, iterations=100, puct_temperature=2.0),
    "paper-adroit": dict(n_coarse=16, n_completions=4, n_outcomes=4, n_proposals=4,
                         tree_depth=3, keep_frac=0.1, iterations=100, puct_temperature=1.0,
                         prior_weight=0.0),
    # NOTE(deviation): the MuJoCo cpu planner adds the prior penalty (beta = 1 per nat) to the
    # paper's score: chosen on a validation episode set over five training seeds, it narrows
    # the search's spread across them (docs/results.md "The prior penalty ...")
    "cpu": dict(n_coarse=16, n_completions=1, n_outcomes=4, n_proposals=4, tree_depth=3,
                keep_frac=0.5, iterations=100, puct_temperature=2.0, prior_weight=1.0),
    "tiny": dict(n_coarse=4, n_completions=1, n_outcomes=2, n_proposals=2, tree_depth=2,
                 keep_frac=0.5, iterations=10),
}  # fmt: skip


def check_config(cfg: PlannerConfig, form: str = data.FLAG) -> None:
    """One clear error for a planner setting out of range (``data.check_settings``)."""
    t, top = cfg.sample_temperature, cfg.sample_top
    data.check_settings(cfg, "planner", {
        "n_coarse": (cfg.n_coarse >= 1, "at least 1"),
        "n_completions": (cfg.n_completions >= 1, "at least 1"),
        "n_outcomes": (cfg.n_outcomes >= 1, "at least 1"),
        "n_proposals": (cfg.n_proposals >= 1, "at least 1"),
        "tree_depth": (cfg.tree_depth >= 0, ">= 0 (0: no search, the prior's greedy stack)"),
        "keep_frac": (0 < cfg.keep_frac <= 1, "a fraction in (0, 1]"),
        "iterations": (cfg.iterations >= 1, "at least 1"),
        "c1": (cfg.c1 >= 0, ">= 0"),
        "c2": (cfg.c2 > 0, "> 0"),
        "puct_temperature": (cfg.puct_temperature > 0, "> 0"),
        "sample_temperature": (len(t) >= 1 and min(t) >= 0, "one value >= 0 (0: the argmax) "
                               "or one per depth"),
        "sample_top": (len(top) >= 1 and min(top) > 0, "> 0: a fraction of the codes (< 1) or "
                       "a count, one value or one per depth"),
        "value": (cfg.value in VALUE_MODES, f"one of {', '.join(VALUE_MODES)}"),
        "act_depth": (cfg.act_depth >= 0, ">= 0 (0: the whole stack)"),
        "act_mean": (cfg.act_mean >= 0, ">= 0 (0: off)"),
        "prior_weight": (cfg.prior_weight >= 0, ">= 0 (0: the paper's score)"),
        "outcome_risk": (cfg.outcome_risk >= 0 and (cfg.outcome_risk == 0
                                                     or cfg.value in OUTCOME_VALUES),
                         ">= 0 (0: the paper's mean over the outcomes), and only with value full "
                         "or blind (the others score without outcomes)"),
        "leaf_value": (cfg.leaf_value in LEAF_VALUES and (cfg.leaf_value == "outcomes"
                                                          or cfg.value in OUTCOME_VALUES),
                       f"one of {', '.join(LEAF_VALUES)} (leaf_value current scores by the "
                       "decoded G: only with value full or blind)"),
    }, form)  # fmt: skip


class PlannerModel(Protocol):
    """What the planner calls. ``node`` takes decision nodes -- obs ``(P, obs_dim)`` (env
    units), ctx ``(P, c, D)`` long, pad ``(P, c)`` bool (left pads before the episode start)
    -- and returns an opaque per-node state (the real model caches the context's keys and
    values there); every other call is about candidates of those P nodes."""

    def node(self, obs, ctx, pad, seen=None):
        """Per-node state for the calls below; ``seen`` ``(P, c, S)``: the context tokens'
        [G^(L), o, r_1..r_L, o_2..o_L] in env units (``data.seen_features``; at the root the
        real rewards and observations; for the stacks a node's path appended, each stack's
        decoded G^(L), the observation of the node it left and ``seen_of_stack``'s per-step
        rewards and later observations), or None (a model that reads them uses its own
        estimate)."""

    def sample(self, node, n_coarse: int, n_complete: int, u, temperature, top):
        """Candidate stacks ``(P, S, D)`` and untempered log-probs ``(P, S)``, drawn with
        uniforms ``u`` ``(P, S, D)``; ``S = n_coarse * n_complete`` (Alg. SampleStack)."""

    def greedy(self, node):
        """Argmax stack per depth ``(P, D)``."""

    def complete(self, node, prefix, n: int, u, temperature, top):
        """n completions ``(P, n, D)`` of prefixes ``(P, d)`` drawn from the prior with
        uniforms ``u`` ``(P, n, D)`` (``act_mean``)."""

    def sample_outcomes(self, node, stacks, n: int, u, temperature, top):
        """n next-step stacks per candidate ``(P, S, n, D)``; u ``(P, S, n, D)``."""

    def decode_candidates(self, node, stacks, outcomes, source: str = "code"):
        """(value, G ``(P, S, n)``, observation ``(P, S, n, obs_dim)``) for candidate stacks
        ``(P, S, D)`` and their outcome stacks ``(P, S, n, D)``: value is the decoded G^(L)
        of the current token ``(P, S)``, and G and the observation are the next token's
        after each candidate for each outcome (the real model decodes both in one pass
        over the node's cached context). ``source="context"`` (``value=context`` only):
        (G^(L), G) ``(P, S)`` each as the value, predicted from the node's context and the
        candidate's actions, not what its code remembers."""

    def current_values(self, node, stacks):
        """(G^(L), G) ``(P, S)`` each of candidate stacks ``(P, S, D)`` as the current token,
        without outcomes (``leaf_value=current``)."""

    def macro_action(self, node, stack):
        """Decoded macro-action ``(P, L, act_dim)`` of stacks ``(P, d)``, d <= D (``(P, S,
        L, act_dim)`` of ``(P, S, d)``)."""


# --------------------------------------------------------------------------- the cached tree


@dataclass
class Tree:
    """R trees in flat numpy storage. Node 0 is the root; node i > 0 is also the edge from
    ``parent[i]``. Children of a level-(h-1) node are one contiguous slot range of level h,
    ``first_child[i] : first_child[i] + n_slots[level[i] + 1]``; invalid slots (not kept,
    duplicates) have ``valid = False``. Arrays are ``(R, Nn)`` unless noted."""

    parent: np.ndarray
    first_child: np.ndarray  # (Nn,) the same layout in every tree
    level: np.ndarray  # (Nn,)
    n_slots: list  # child slots per node, per level (index 0 unused)
    valid: np.ndarray
    stack: np.ndarray  # (R, Nn, D)
    logit: np.ndarray  # prior log-probability of the edge's stack
    GL: np.ndarray  # decoded G^(L) of the edge
    score: np.ndarray  # mean_n (G^(L) + gamma^L G(next)): leaf value and initial Q
    prior: np.ndarray  # softmax(logit / T) over the valid siblings
    Q: np.ndarray
    N: np.ndarray

    @property
    def num_levels(self) -> int:
        return len(self.n_slots) - 1

    def children(self, node: np.ndarray) -> np.ndarray:
        """Child slot indices ``(R, S)`` of one node per tree ``node`` ``(R,)``."""
        S = self.n_slots[self.level[node[0]] + 1]
        return self.first_child[node][:, None] + np.arange(S)


def keep_count(n_candidates, keep_frac: float):
    """``max(1, ceil(keep_frac * n))`` (DESIGN.md "Keeping and duplicates"), for an int or
    a tensor of per-node counts (kept on its device)."""
    x = keep_frac * n_candidates - 1e-9
    if isinstance(x, torch.Tensor):
        return x.ceil().clamp(min=1).long()
    return max(1, math.ceil(x))


def seen_of_stack(GL, obs, next_obs, width: int, cfg: PlannerConfig) -> torch.Tensor:
    """What a child's context holds of the stack its parent played, in the layout of ``seen``
    ``(..., width)`` (``data.seen_features``, or its prefix ``[G^(L), o]`` or ``[G^(L), o,
    r]`` for a model that passes less): its decoded G^(L) ``(...)``, the parent's
    observation ``(..., obs_dim)``, L equal per-step rewards with that G^(L)
    (``data.spread_return``; the decoder predicts no per-step rewards) and the L - 1
    observations on the line from the parent's to the child's decoded ``next_obs``."""
    L = cfg.macro_len
    # NOTE(deviation): inside the tree the prior reads a path's own stacks' per-step rewards
    # as equal shares of their G^(L) and their later observations as a straight line (the
    # real ones only for the context before the root)
    later = data.between(obs, next_obs, L).flatten(-2)
    full = torch.cat([GL.unsqueeze(-1), obs, data.spread_return(GL, L, cfg.gamma), later], -1)
    at = data.seen_slices(obs.shape[-1], L)
    if width not in (at["obs"].stop, at["rewards"].stop, at["later"].stop):
        raise ValueError(f"seen has {width} features, not 1 + obs_dim (+ L (+ (L-1) obs_dim)) "
                         f"with obs_dim = {obs.shape[-1]}, L = {L}")  # fmt: skip
    return full[..., :width]


def slide(x: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
    """The contexts of each node's kept children, ``x[1:] + [new]``: x ``(P, c, ...)`` per
    node, new ``(P, K, ...)`` per kept child -> ``(P, K, c, ...)``."""
    old = x[:, None, 1:].expand(-1, new.shape[1], *[-1] * (x.dim() - 1))
    return torch.cat([old, new.unsqueeze(2)], 2)


def first_occurrence(stacks: torch.Tensor) -> torch.Tensor:
    """stacks ``(P, S, D)`` -> ``(P, S)`` True where a stack did not occur earlier in its row."""
    same = (stacks.unsqueeze(2) == stacks.unsqueeze(1)).all(-1)  # (P, S, S)
    earlier = torch.tril(torch.ones_like(same[0]), diagonal=-1)
    return ~(same & earlier).any(-1)


def uniforms(generators, shape) -> torch.Tensor:
    """One draw of ``shape`` per root from its own generator -> ``(R, *shape)``: the tree of
    a root does not depend on which other roots share its batch."""
    return torch.stack([torch.rand(shape, generator=g) for g in generators])


def score_candidates(model, node, stacks, u, cfg: PlannerConfig):
    """Alg. steps 2-4 for candidates ``(P, S, D)`` of P nodes, with outcome uniforms
    ``(P, S, N, D)``: G^(L) from the decoder's current-step head, N outcome stacks from the
    prior, decoded. -> score ``mean_n(G^(L) + gamma^L G(next))`` ``(P, S)``, G^(L) ``(P, S)``,
    G(next) ``(P, S, N)``, next observations ``(P, S, N, obs_dim)``."""
    outcomes = model.sample_outcomes(
        node, stacks, u.shape[2], u, cfg.sample_temperature, cfg.sample_top
    )
    if cfg.value == "context":  # NOTE(deviation): not the paper's (off by default)
        (GL, Q), G_next, obs_next = model.decode_candidates(node, stacks, outcomes, "context")
        return Q, GL, G_next, obs_next  # the outcomes give the children's observations only
    GL, G_next, obs_next = model.decode_candidates(node, stacks, outcomes)
    if cfg.value == "gl-only":
        return GL, GL, G_next, obs_next
    score = outcome_score(GL, G_next, cfg.gamma**cfg.macro_len, cfg.outcome_risk)
    return score, GL, G_next, obs_next


def outcome_score(GL, G_next, discount: float, risk: float = 0.0) -> torch.Tensor:
    """Alg. step 4: ``mean_n(G^(L) + discount * G(next)_n)`` for G^(L) ``(P, S)`` and G(next)
    ``(P, S, N)`` -> ``(P, S)``; with ``risk`` > 0 less ``risk`` times the N values' std."""
    # NOTE(deviation): the appendix adds G^(L) + G(next) undiscounted; we discount the next
    # token's return by gamma^L, as the backup does (DESIGN.md "Score and backup").
    v = GL.unsqueeze(-1) + discount * G_next
    if not risk:
        return v.mean(-1)
    # NOTE(deviation): not in the paper (off by default): a risk-averse score
    return v.mean(-1) - risk * v.std(-1, correction=0)


def greedy_candidate(model, node, P: int, D: int, device):
    """The prior's greedy stack (what H = 0 plays, ``model.greedy``) as one candidate per node:
    ``(P, 1, D)`` and its untempered log-prob ``(P, 1)`` (``sample`` at temperature 0)."""
    return model.sample(node, 1, 1, torch.zeros(P, 1, D, device=device), 0.0, 1)


def prior_penalty(logit: torch.Tensor) -> torch.Tensor:
    """``l - max l`` over each node's candidates ``(P, S)`` -> ``(P, S)``, <= 0: how many nats
    less likely than the node's likeliest candidate each stack is under the prior."""
    return logit - logit.amax(1, keepdim=True)


def live_rows(ok: torch.Tensor, device) -> torch.Tensor | None:
    """Indices of the True entries of a host mask ``(P,)`` on ``device``; None when all are."""
    return None if bool(ok.all()) else ok.nonzero().squeeze(1).to(device)


def rows_of(x, rows):
    """``x[rows]`` (x None or rows None: x)."""
    return x if x is None or rows is None else x.index_select(0, rows)


def all_rows(x: torch.Tensor, rows, P: int) -> torch.Tensor:
    """The rows of x ``(P', ...)`` put back at ``rows`` of a ``(P, ...)`` zero tensor (rows
    None: x is all P)."""
    if rows is None:
        return x
    return x.new_zeros(P, *x.shape[1:]).index_copy_(0, rows, x)


def shuffle_within(x: torch.Tensor, ok: torch.Tensor, keys: torch.Tensor) -> torch.Tensor:
    """Permute the entries of each row of x ``(P, S)`` among that row's ``ok`` positions, by
    the random ``keys`` ``(P, S)``; entries at other positions stay. (``value=blind``.)"""
    slots = torch.sort((~ok).float(), dim=1, stable=True).indices  # ok positions first
    drawn = torch.sort(torch.where(ok, keys, torch.full_like(keys, 2.0)), dim=1).indices
    return x.scatter(1, slots, x.gather(1, drawn))


def expand_level(
    model,
    cfg: PlannerConfig,
    obs,
    ctx,
    pad,
    parent_ok,
    n_coarse,
    n_complete,
    generators,
    shuffle_generators=None,
    greedy_first: bool = False,
    seen=None,
    node=None,
    leaf: bool = False,
):
    """Propose, score and keep children for every node of one level of all R trees.

    obs ``(R, W, obs_dim)``, ctx ``(R, W, c, D)``, pad ``(R, W, c)``, parent_ok ``(R, W)``,
    seen ``(R, W, c, S)`` the contexts' [G^(L), o, r_1..r_L, o_2..o_L] or None.
    Each stage is one model call over all ``P = R * W`` nodes (``shuffle_generators``: one
    per root, for ``value=blind`` only; ``greedy_first``: the greedy stack replaces each
    node's first sample, ``root_greedy``; ``leaf``: the tree's last level, scored as
    ``cfg.leaf_value`` says). Returns per kept child slot
    ``(R, W * K)``: stack, logit, GL, score, valid (one host copy), and on the device the
    children's obs, ctx, pad, seen.
    """
    R, W, c, D = ctx.shape
    P, S, No = R * W, n_coarse * n_complete, cfg.n_outcomes
    dev = obs.device
    seen = None if seen is None else seen.reshape(P, c, -1)
    # the model runs on the live nodes only: a slot its parent did not keep has no children
    # (the uniforms are drawn for every slot, so the live ones' streams do not change)
    live = live_rows(parent_ok.reshape(P), dev)
    obs_, ctx_, pad_ = obs.reshape(P, -1), ctx.reshape(P, c, D), pad.reshape(P, c)
    if node is None:  # (the root level's is the caller's: plan decodes its action from it)
        node = model.node(*(rows_of(x, live) for x in (obs_, ctx_, pad_, seen)))
    xi, rho = cfg.sample_temperature, cfg.sample_top
    # 1. S candidate stacks per node (Alg. step 1: M x J at the root, B below)
    u = rows_of(uniforms(generators, (W, S, D)).reshape(P, S, D).to(dev), live)
    stacks, logit = model.sample(node, n_coarse, n_complete, u, xi, rho)  # (P', S, D), (P', S)
    if greedy_first:
        # NOTE(deviation): root_greedy is not in the paper (off by default)
        g, g_logit = greedy_candidate(model, node, len(u), D, dev)
        stacks, logit = torch.cat([g, stacks[:, 1:]], 1), torch.cat([g_logit, logit[:, 1:]], 1)
    # 2.-4. G^(L), N outcomes per candidate from the prior, decoded, and the score
    u = rows_of(uniforms(generators, (W, S, No, D)).reshape(P, S, No, D).to(dev), live)
    if leaf and cfg.leaf_value == "current":
        # NOTE(deviation): the paper scores every level with sampled outcomes; a leaf's
        # decoded return-to-go is the same quantity in expectation (the uniforms are still
        # drawn, so the next decision's streams are the paper's planner's)
        GL, score = model.current_values(node, stacks)
        obs_next = rows_of(obs_, live)[:, None, None].expand(-1, S, 1, -1)  # leaves: unused
    else:
        score, GL, _, obs_next = score_candidates(model, node, stacks, u, cfg)
    stacks, logit, score, GL, obs_next = (
        all_rows(x, live, P) for x in (stacks, logit, score, GL, obs_next)
    )  # (P, ...): zeros at the dead nodes, whose slots are all invalid
    ok = first_occurrence(stacks) & parent_ok.reshape(P, 1).to(dev)  # duplicates merged
    own_GL = GL  # a child's context holds its own stack's G^(L), whatever value=blind does
    if cfg.prior_weight:
        # NOTE(deviation): not in the paper (on in the MuJoCo cpu preset): a KL-style penalty on
        # stacks the prior finds unlikely under this node's context, in env units per nat
        bonus = cfg.prior_weight * prior_penalty(logit)
        score, GL = score + bonus, GL + bonus
    if cfg.value == "blind":  # a candidate's (G^(L), score) pair goes to a random sibling
        keys = uniforms(shuffle_generators, (W, S)).reshape(P, S).to(dev)
        score, GL = shuffle_within(score, ok, keys), shuffle_within(GL, ok, keys)
    child_obs = obs_next.mean(2)  # (P, S, obs_dim)
    # keep the top max(1, ceil(kappa * distinct)) of each node, best first
    K = keep_count(S, cfg.keep_frac)
    ranked = torch.where(ok, score, torch.full_like(score, -torch.inf))
    order = torch.sort(ranked, stable=True, dim=1, descending=True).indices[:, :K]  # (P, K)
    n_keep = keep_count(ok.sum(1), cfg.keep_frac)  # (P,), on the device
    keep_ok = (torch.arange(K, device=dev) < n_keep.unsqueeze(1)) & ok.gather(1, order)
    pick = lambda x: x.gather(
        1, order.view(P, K, *([1] * (x.dim() - 2))).expand(-1, -1, *x.shape[2:])
    )
    kept, kept_obs = pick(stacks), pick(child_obs)  # (P, K, D), (P, K, obs_dim)
    host = (
        torch.cat(
            [
                pick(logit).unsqueeze(-1),
                pick(GL).unsqueeze(-1),
                pick(score).unsqueeze(-1),
                keep_ok.unsqueeze(-1).float(),
                kept.float(),
            ],
            -1,
        )
        .reshape(R, W * K, 4 + D)
        .cpu()
        .numpy()
    )  # one device->host copy per level
    # successor nodes (o', ctx[1:] + [k]) (DESIGN.md "The context slides inside the tree");
    # the kept stack is a real token (no pad) and enters with its decoded G^(L), the
    # observation it was played from and the line to the one it leads to
    child_ctx = slide(ctx.reshape(P, c, D), kept)
    child_pad = slide(pad.reshape(P, c), torch.zeros(P, K, dtype=torch.bool, device=dev))
    child_seen = None
    if seen is not None:
        parent_obs = obs.reshape(P, 1, -1).expand(-1, K, -1)
        new = seen_of_stack(pick(own_GL), parent_obs, kept_obs, seen.shape[-1], cfg)
        child_seen = slide(seen, new).reshape(R, W * K, c, -1)
    return dict(
        logit=host[..., 0],
        GL=host[..., 1],
        score=host[..., 2],
        valid=host[..., 3] > 0.5,
        stack=host[..., 4:].astype(np.int64),
        K=K,
        obs=kept_obs.reshape(R, W * K, -1),
        ctx=child_ctx.reshape(R, W * K, c, D),
        pad=child_pad.reshape(R, W * K, c),
        seen=child_seen,
    )


@torch.inference_mode()
def build_tree(
    model: PlannerModel, obs, ctx, pad, cfg: PlannerConfig, generators, seen=None, root=None
) -> Tree:
    """App. A "Pre-constructing the Latent Search Space" for R roots at once.

    obs ``(R, obs_dim)`` env units, ctx ``(R, c, D)``, pad ``(R, c)``, seen ``(R, c, S)``
    what the agent saw of the context (``PlannerModel.node``) or None; ``generators`` one
    ``torch.Generator`` per root; ``root``: ``model.node`` of the roots, when the caller has
    it. Level 1 proposes M x J stacks per root, levels 2..H
    propose B per node; every candidate is scored over N outcomes and the top kappa kept.
    """
    if cfg.value not in VALUE_MODES:
        raise ValueError(f"unknown planner value {cfg.value!r}; choose one of {VALUE_MODES}")
    R, c, D = ctx.shape
    levels = []
    o, cx, pd = obs.unsqueeze(1), ctx.unsqueeze(1), pad.unsqueeze(1)
    sn = None if seen is None else seen.unsqueeze(1)
    ok = torch.ones(R, 1, dtype=torch.bool)
    # value=blind draws its permutations from streams of their own, so the candidates it
    # proposes are those of the full planner wherever the kept sets agree
    shuffle = None
    if cfg.value == "blind":  # only this ablation pays for the extra generators
        shuffle = [torch.Generator().manual_seed(g.initial_seed() + 1) for g in generators]
    for h in range(1, cfg.tree_depth + 1):
        M, J = (cfg.n_coarse, cfg.n_completions) if h == 1 else (cfg.n_proposals, 1)
        greedy = h == 1 and cfg.root_greedy
        at = root if h == 1 else None
        lv = expand_level(model, cfg, o, cx, pd, ok, M, J, generators, shuffle, greedy, sn, at,
                          leaf=h == cfg.tree_depth)  # fmt: skip
        levels.append(lv)
        o, cx, pd, sn = lv["obs"], lv["ctx"], lv["pad"], lv["seen"]
        ok = torch.from_numpy(lv["valid"])
    # flatten the levels: root, level 1, level 2, ...
    widths = [1] + [lv["valid"].shape[1] for lv in levels]
    offsets = np.cumsum([0] + widths)
    Nn = offsets[-1]
    level = np.concatenate([np.full(w, h) for h, w in enumerate(widths)])
    n_slots = [0] + [lv["K"] for lv in levels]
    first_child = np.full(Nn, -1)
    parent = np.full(Nn, -1)
    for h in range(1, len(widths)):
        slots = np.arange(widths[h - 1])
        first_child[offsets[h - 1] + slots] = offsets[h] + slots * n_slots[h]
        parent[offsets[h] : offsets[h + 1]] = offsets[h - 1] + np.arange(widths[h]) // n_slots[h]
    cat = lambda key, fill: np.concatenate(
        [np.full((R, 1) + levels[0][key].shape[2:], fill, levels[0][key].dtype)]
        + [lv[key] for lv in levels],
        1,
    )
    valid = cat("valid", False)
    logit = cat("logit", 0.0)
    tree = Tree(
        parent=np.broadcast_to(parent, (R, Nn)).copy(),
        first_child=first_child,
        level=level,
        n_slots=n_slots,
        valid=valid,
        stack=cat("stack", 0),
        logit=logit,
        GL=cat("GL", 0.0),
        score=cat("score", 0.0),
        prior=sibling_softmax(logit, valid, widths, n_slots, cfg.puct_temperature),
        Q=cat("score", 0.0).astype(np.float64),
        N=np.zeros((R, Nn), np.int64),
    )
    return tree


def sibling_softmax(logit, valid, widths, n_slots, temperature):
    """``softmax(l / T)`` over each node's valid children -> ``(R, Nn)``, 0 where invalid.

    Siblings are contiguous, so level h reshapes to ``(R, widths[h-1], n_slots[h])``."""
    R = logit.shape[0]
    x = np.where(valid, logit.astype(np.float64) / temperature, -np.inf)
    out = np.zeros(x.shape, dtype=np.float64)
    start = 1
    for h in range(1, len(widths)):
        xs = x[:, start : start + widths[h]].reshape(R, widths[h - 1], n_slots[h])
        m = xs.max(-1, keepdims=True)
        e = np.exp(xs - np.where(np.isfinite(m), m, 0.0))  # exp(-inf) = 0 for invalid
        p = e / np.maximum(e.sum(-1, keepdims=True), 1e-300)
        out[:, start : start + widths[h]] = p.reshape(R, -1)
        start += widths[h]
    return out


@numba.njit(cache=True)
def puct_score(q: float, n_parent: float, n_child: float, prior: float, c1: float, c2: float):
    """Sec. 3.3 P-UCT: ``Q + (c1 + log((N(s) + c2 + 1) / c2)) * sqrt(N(s)) / (1 + N(s,a)) * pi``."""
    explore = (c1 + math.log((n_parent + c2 + 1.0) / c2)) * math.sqrt(n_parent) / (1.0 + n_child)
    return q + explore * prior


@numba.njit(cache=True)
def minmax(q, valid):
    """Min-max normalization of one tree's Q ``(Nn,)`` over its valid edges: ``(q - min) /
    (max - min)``; 0 everywhere if all values are equal."""
    lo, hi = np.inf, -np.inf
    for i in range(q.shape[0]):
        if valid[i]:
            lo, hi = min(lo, q[i]), max(hi, q[i])
    span = hi - lo
    if not span > 1e-12:
        return np.zeros_like(q)
    return (q - lo) / span


@numba.njit(cache=True)
def backup(Q, N, GL, score, path, discount: float):
    """Back one iteration's value up one tree's path, in place, with incremental averages.

    Q / N / GL / score ``(Nn,)``; path ``(h,)`` the visited node indices root-down, the last
    one the leaf. The leaf edge's value is its score; an edge above it gets ``G^(L) +
    discount * (value of the edge below)``. -> the value backed up through each edge ``(h,)``.
    """
    values = np.zeros(path.shape[0])
    for h in range(path.shape[0] - 1, -1, -1):
        i = path[h]
        values[h] = score[i] if h == path.shape[0] - 1 else GL[i] + discount * values[h + 1]
        N[i] += 1
        Q[i] += (values[h] - Q[i]) / N[i]
    return values


@numba.njit(cache=True)
def search_tree(Q, N, valid, prior, GL, score, first_child, n_slots, iterations, c1, c2, discount):
    """P-UCT on one cached tree (its rows of the ``Tree`` arrays, updated in place): from the
    root, step to the valid child of the highest score until a node has no valid children,
    then back the leaf's value up."""
    H = n_slots.shape[0] - 1
    path = np.empty(H, np.int64)
    for _ in range(iterations):
        # NOTE(deviation): the paper does not say how Q enters P-UCT; c1 = 1.25, c2 = 19652
        # assume values in [0, 1], so Q is min-max normalized per tree (MuZero practice).
        qn = minmax(Q, valid)
        node, depth = 0, 0
        while depth < H:
            kids = range(first_child[node], first_child[node] + n_slots[depth + 1])
            n_parent = 0.0
            for k in kids:
                n_parent += N[k]
            best, best_u = -1, -np.inf
            for k in kids:  # the first of equal scores, as argmax
                if valid[k]:
                    u = puct_score(qn[k], n_parent, N[k], prior[k], c1, c2)
                    if best < 0 or u > best_u:
                        best, best_u = k, u
            if best < 0:  # a node without kept children is a leaf
                break
            path[depth] = node = best
            depth += 1
        if depth > 0:
            backup(Q, N, GL, score, path[:depth], discount)


def search(tree: Tree, cfg: PlannerConfig, iterations: int | None = None) -> Tree:
    """P-UCT over the cached tree, tree by tree (compiled loops, no model calls)."""
    iterations = cfg.iterations if iterations is None else iterations
    n_slots = np.asarray(tree.n_slots, np.int64)
    discount = cfg.gamma**cfg.macro_len
    for r in range(tree.Q.shape[0]):
        search_tree(tree.Q[r], tree.N[r], tree.valid[r], tree.prior[r], tree.GL[r],
                    tree.score[r], tree.first_child, n_slots, iterations, cfg.c1, cfg.c2,
                    discount)  # fmt: skip
    return tree


# --------------------------------------------------------------------------- acting


@dataclass
class Plan:
    stack: torch.Tensor  # (R, D) the chosen root stack
    actions: torch.Tensor  # (R, L, act_dim) its decoded macro-action
    visits: np.ndarray | None  # (R, S) root visit counts (None without search)
    q: np.ndarray | None  # (R, S) root Q values
    root_stacks: np.ndarray | None  # (R, S, D)
    tree: Tree | None = None
    root: dict | None = None  # model.node of the roots (a diagnostic's queries reuse it)


def executed(model: PlannerModel, node, stack, cfg: PlannerConfig, generators) -> torch.Tensor:
    """The macro-action ``(R, L, act_dim)`` played for the chosen stacks ``(R, D)``: decoded
    from the whole stack, or (``act_depth`` / ``act_mean``) from its first codes."""
    # NOTE(deviation): act_depth and act_mean (off by default) are not in the paper
    d = cfg.act_depth or (1 if cfg.act_mean else None)
    if not cfg.act_mean:
        return model.macro_action(node, stack[:, :d])
    u = uniforms(generators, (cfg.act_mean, stack.shape[1])).to(stack.device)
    stacks = model.complete(node, stack[:, :d], cfg.act_mean, u, cfg.sample_temperature,
                            cfg.sample_top)  # fmt: skip
    return model.macro_action(node, stacks).mean(1)


def plan(model: PlannerModel, obs, ctx, pad, cfg: PlannerConfig, generators, seen=None) -> Plan:
    """Build the tree, search it, pick the root child with the most visits (ties: higher Q).

    ``tree_depth == 0`` is the paper's H = 0 ablation: the prior's greedy stack, no search.
    """
    if len(generators) != obs.shape[0]:
        raise ValueError(f"need one generator per root: {len(generators)} for {obs.shape[0]}")
    root = model.node(obs, ctx, pad, seen)  # the tree's first level and the action's decode
    if cfg.tree_depth == 0:
        stack = model.greedy(root)
        actions = executed(model, root, stack, cfg, generators)
        return Plan(stack, actions, None, None, None, root=root)
    tree = search(build_tree(model, obs, ctx, pad, cfg, generators, seen, root), cfg)
    kids = tree.children(np.zeros(obs.shape[0], dtype=np.int64))
    rows = np.arange(obs.shape[0])[:, None]
    ok = tree.valid[rows, kids]
    visits = np.where(ok, tree.N[rows, kids], -1)
    q = tree.Q[rows, kids]
    # most visits, ties broken by the higher Q
    best = kids[rows[:, 0], np.lexsort((np.where(ok, q, -np.inf), visits), axis=1)[:, -1]]
    stack = torch.from_numpy(tree.stack[rows[:, 0], best]).to(ctx.device)
    actions = executed(model, root, stack, cfg, generators)
    return Plan(stack, actions, np.where(ok, visits, 0), q, tree.stack[rows, kids], tree, root)
