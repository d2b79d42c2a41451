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
    rq_cfg = rqvae.RQVAEConfig(
        obs_dim=obs_dim,
        act_dim=act_dim,
        macro_len=macro_len,
        context_len=context_len,
        **{**rqvae.RQVAE_PRESETS["tiny"], "depth": depth, **overrides},
    )
    pr_over = {k: v for k, v in overrides.items() if k in ("n_layer", "n_head", "dropout")}
    pr_cfg = prior.PriorConfig(
        obs_dim=obs_dim,
        codebook_size=rq_cfg.codebook_size,
        depth=depth,
        context_len=context_len,
        **{**prior.PRIOR_PRESETS["tiny"], **pr_over},
    )
    return prior.LatentModel(rqvae.RQVAE(rq_cfg), prior.Prior(pr_cfg))
