"""Small synthetic datasets shared by the tests (no env, no files)."""

import numpy as np

import data
import prior
import rqvae


def linear_episodes(n=40, T=60, obs_dim=4, act_dim=2, seed=0, regimes=(0.0,)):
    """Episodes of a fixed random nonlinear system; the regime adds a hidden drift."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(obs_dim, obs_dim)) * 0.3
    Bm = rng.normal(size=(act_dim, obs_dim))
    eps = []
    for i in range(n):
        regime = regimes[i % len(regimes)]
        o = np.zeros((T + 1, obs_dim))
        o[0] = rng.normal(size=obs_dim)
        a = np.tanh(rng.normal(size=(T, act_dim)))
        for t in range(T):
            o[t + 1] = np.tanh(o[t] @ A + a[t] @ Bm + 0.1 * regime)
        r = o[1:, 0] + 0.1 * a[:, 0]
        trunc = np.zeros(T, bool)
        trunc[-1] = True
        eps.append(
            data.Episode(
                o.astype(np.float32),
                a.astype(np.float32),
                r.astype(np.float32),
                np.zeros(T, bool),
                trunc,
                float(regime),
            )
        )
    return eps


def tiny_latent_model(obs_dim, act_dim, macro_len, context_len, depth=2, **overrides):
    """Randomly initialized tiny RQ-VAE + prior behind the planner's interface."""
    flags = ("context_returns", "context_obs", "context_rewards", "context_step_obs")
    pr_over = {k: overrides.pop(k, False) for k in flags}  # the prior's
    rq_cfg = rqvae.RQVAEConfig(
        obs_dim=obs_dim,
        act_dim=act_dim,
        macro_len=macro_len,
        context_len=context_len,
        **{**rqvae.RQVAE_PRESETS["tiny"], "depth": depth, **overrides},
    )
    pr_over.update({k: v for k, v in overrides.items() if k in ("n_layer", "n_head", "dropout")})
    pr_cfg = prior.PriorConfig(
        obs_dim=obs_dim,
        codebook_size=rq_cfg.codebook_size,
        depth=depth,
        context_len=context_len,
        macro_len=macro_len,
        **{**prior.PRIOR_PRESETS["tiny"], **pr_over},
    )
    return prior.planner_model(rqvae.RQVAE(rq_cfg), prior.build(pr_cfg))


def falling_episodes(n=150, T=40, p_fall=0.08, seed=0):
    """A tempting fall: each step the "fall" action (about -0.5) is taken with probability
    ``p_fall``; it pays 3 instead of the 1 of the safe action (+0.5) and ends the episode
    (a termination). Episodes that never fall are truncated at T."""
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(n):
        phase = rng.uniform(0, 2 * np.pi)
        steps = phase + 0.3 * np.arange(T + 1)
        o = np.stack([np.sin(steps), np.cos(steps), rng.normal(0, 0.1, T + 1)], -1)
        fall = rng.random(T) < p_fall
        a = np.where(fall, -0.5, 0.5)[:, None] + rng.normal(0, 0.05, (T, 1))
        end = int(np.argmax(fall)) + 1 if fall.any() else T
        term, trunc = np.zeros(end, bool), np.zeros(end, bool)
        (term if fall.any() else trunc)[-1] = True
        eps.append(
            data.Episode(
                o[: end + 1].astype(np.float32),
                a[:end].astype(np.float32),
                np.where(fall, 3.0, 1.0)[:end].astype(np.float32),
                term,
                trunc,
                0.0,
            )
        )
    return eps


def reward_goal_episodes(
    n=400, T=6, switch=4, obs_dim=6, bonus=20.0, p_bonus=0.3, seed=0, sign_in_obs=False,
    bonus_spread=0.0, goal_in_later_obs=False,
):  # fmt: skip
    """A hidden goal ``g = +-1`` per episode that only the rewards reveal before it matters.
    Until step ``switch`` the actions are uniform noise, whatever g; from then on they are
    ``0.7 g``. A reward is ``0.3 g``, or on a random ``p_bonus`` of the steps a bonus of
    ``bonus`` that says nothing about g and dominates the rewards' spread, as pen's bonuses
    do. The observation is the phase flag (0 before the switch, 1 after) and noise. The
    episode's regime is g; ``bonus_steps`` (the boolean ``(T,)`` per episode) is returned
    beside the episodes.

    ``sign_in_obs``: a reward is ``0.3 g s`` with a second hidden sign ``s = +-1`` per
    episode that observation column 1 shows before the switch only (0 from then on), as
    pen's reward is a product of the hidden goal and the pen's visible orientation: the
    rewards tell g only read against the context's observations, not the current one.

    ``bonus_spread``: each bonus drawn uniformly from ``bonus +- bonus_spread``, so that a sum
    of rewards that holds a bonus (a token's G^(L)) says next to nothing about g, while each
    bonus-free step's own reward still says it exactly.

    ``goal_in_later_obs``: the rewards say nothing (0 beside the bonuses); observation column
    1 shows g at the odd steps before the switch only (0 elsewhere), so a context of tokens
    that start at even steps holds g in its tokens' later observations alone."""
    rng = np.random.default_rng(seed)
    eps, bonus_steps = [], []
    for _ in range(n):
        g = rng.choice([-1.0, 1.0])
        o = np.c_[np.arange(T + 1) >= switch, rng.normal(0, 0.3, (T + 1, obs_dim - 1))]
        sign = 1.0
        if sign_in_obs:
            sign = rng.choice([-1.0, 1.0])
            o[:, 1] = np.where(np.arange(T + 1) < switch, sign, 0.0)
        a = rng.uniform(-1, 1, (T, 2))
        a[switch:] = 0.7 * g + rng.normal(0, 0.05, (T - switch, 2))
        b = rng.random(T) < p_bonus
        if goal_in_later_obs:
            o[:, 1] = np.where((np.arange(T + 1) < switch) & (np.arange(T + 1) % 2 == 1), g, 0.0)
            sign = 0.0
        r = np.where(b, bonus + rng.uniform(-bonus_spread, bonus_spread, T), 0.3 * g * sign)
        trunc = np.zeros(T, bool)
        trunc[-1] = True
        eps.append(data.Episode(o.astype(np.float32), a.astype(np.float32), r.astype(np.float32),
                                np.zeros(T, bool), trunc, g))  # fmt: skip
        bonus_steps.append(b)
    return eps, bonus_steps
