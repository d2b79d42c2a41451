"""The context hears the reward (DESIGN.md "The context's rewards"): on data where a hidden
goal shows only in the rewards, and only in small rewards beside large uninformative bonuses
(pen's case), a prior that reads the context's G^(L) (``context_returns``) picks the
macro-action of the goal the rewards reveal; the paper's prior, which sees the context only
through its codes, plays a coin flip. Where every token's G^(L) holds a bonus of random size
and only single steps are bonus-free, only a prior that reads the per-step rewards
(``context_rewards``) hears the goal; where only the observations inside a token show it,
only a prior that reads them (``context_step_obs``) sees it."""

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import torch

import config
import data
import train
from synthetic import reward_goal_episodes

SWITCH = 4  # the step from which the actions follow the goal


def greedy_sign(run: config.Run, episodes) -> np.ndarray:
    """Sign of the first action of the prior's greedy stack (what H = 0 plays) at the switch,
    from the agent's inputs: the context's codes and real G^(L), the current observation."""
    model, c = run.model, run.cfg.context_len
    s = data.ChunkSampler(episodes, run.cfg.macro_len, c, run.cfg.gamma, run.norm)
    ch = s.chunk_at(np.arange(len(episodes)), np.full(len(episodes), SWITCH))
    lay = run.cfg.rqvae.layout
    raw = run.norm.unnormalize(ch.tokens[:, :c])
    seen = data.seen_features(lay, raw, ch.rewards[:, :c], ch.step_obs[:, :c])
    codes = model.rq.encode(ch.tokens[:, :c], ch.pad[:, :c])
    obs = torch.as_tensor(np.stack([e.observations[SWITCH] for e in episodes]))
    node = model.node(obs, codes, ch.pad[:, :c], seen)
    return np.sign(model.macro_action(node, model.greedy(node))[:, 0, 0].numpy())


def follows_the_rewards(run_dir, sign_in_obs: bool = False, **kw) -> tuple[float, float]:
    """Share of held-out episodes whose greedy action has the sign of the goal the context's
    rewards say: as recorded, and with the goal-bearing rewards negated (the same actions,
    observations and bonuses) -- or with ``sign_in_obs`` (or ``goal_in_later_obs`` in ``kw``)
    the context's observed sign negated (the same rewards) -- over the contexts where some
    token has no bonus at all (with ``bonus_spread`` in ``kw``: where every token holds a
    bonus but some step has none)."""
    run = config.load_run(run_dir)
    eps, bonus = reward_goal_episodes(n=300, seed=1, obs_dim=3, sign_in_obs=sign_in_obs, **kw)
    L = run.cfg.macro_len
    per_token = [b[:SWITCH].reshape(-1, L).any(1) for b in bonus]
    if kw.get("bonus_spread"):
        clean = np.array([t.all() and not b[:SWITCH].all() for t, b in zip(per_token, bonus)])
    else:
        clean = np.array([not t.all() for t in per_token])
    flip_obs = lambda e: e.observations * np.array([1.0, -1.0, 1.0], np.float32)
    flipped = [
        dataclasses.replace(e, observations=flip_obs(e))
        if sign_in_obs or kw.get("goal_in_later_obs")
        else dataclasses.replace(e, rewards=np.where(b, e.rewards, -e.rewards))
        for e, b in zip(eps, bonus)
    ]
    g = np.array([e.regime for e in eps])
    a, a_flipped = greedy_sign(run, eps), greedy_sign(run, flipped)
    return float(np.mean((a == g)[clean])), float(np.mean((a_flipped == -g)[clean]))


def tiny_config(tmp_path) -> config.TrainConfig:
    base = config.preset_config("tiny", "hopper")
    return dataclasses.replace(
        base,
        macro_len=2,
        context_len=2,
        run_dir=str(tmp_path),
        stage1=config.StageConfig(steps=300, batch_size=64, lr=1e-3, warmup=20),
        stage2=config.StageConfig(steps=700, batch_size=64, lr=5e-3, warmup=20),
        val_every=10**6,
        ckpt_every=10**6,
    )


def with_returns(tmp_path, prior_steps: int) -> config.TrainConfig:
    """The tiny config with ``context_returns`` on and ``prior_steps`` stage-2 steps."""
    base = tiny_config(tmp_path)
    return dataclasses.replace(
        base,
        prior=dataclasses.replace(base.prior, context_returns=True),
        stage2=dataclasses.replace(base.stage2, steps=prior_steps),
    )


def assert_follows_only_with(with_it, without):
    """The shares of ``follows_the_rewards``: the goal with the option, a coin flip without."""
    assert min(with_it) > 0.85, with_it
    assert max(abs(x - 0.5) for x in without) < 0.1, without


def retrain_prior(cfg, run, name, episodes, **flags):
    """Stage 2 again on the same stage 1 (copied), with ``flags`` set in the prior's config."""
    out = Path(cfg.run_dir) / name
    out.mkdir()
    shutil.copy(run / "rqvae.pt", out / "rqvae.pt")
    prior_cfg = dataclasses.replace(cfg.prior, **flags)
    return train.fit(dataclasses.replace(cfg, prior=prior_cfg, resume=str(out)), episodes)


def test_the_prior_hears_the_reward_only_with_context_returns(tmp_path):
    episodes, _ = reward_goal_episodes(obs_dim=3)
    cfg = tiny_config(tmp_path)
    plain = train.fit(cfg, episodes)
    hears = retrain_prior(cfg, plain, "hears", episodes, context_returns=True)
    assert_follows_only_with(follows_the_rewards(hears), follows_the_rewards(plain))


def test_the_prior_reads_the_reward_against_the_contexts_observations(tmp_path):
    """Where a reward tells the goal only together with the observation it was earned in
    (pen's case), the rewards alone leave a coin flip; ``context_obs`` beside them resolves
    it, and follows the observed sign when that is negated. (The rule is a product of two
    inputs: below ~2000 prior steps or ~2000 episodes the tiny prior memorizes the training
    episodes instead; at 3000 / 3000 it found the rule on each of 3 seeds tried, 1.0 vs
    0.47-0.53.)"""
    episodes, _ = reward_goal_episodes(n=3000, obs_dim=3, sign_in_obs=True)
    cfg = with_returns(tmp_path, 3000)
    rewards_only = train.fit(cfg, episodes)
    both = retrain_prior(cfg, rewards_only, "both", episodes, context_obs=True)
    with_it = follows_the_rewards(both, sign_in_obs=True)
    assert_follows_only_with(with_it, follows_the_rewards(rewards_only, sign_in_obs=True))


def test_the_prior_hears_per_step_rewards_only_with_context_rewards(tmp_path):
    """(Reading one bonus-free step among bonuses is a rule, not a lookup: at 400 episodes /
    700 prior steps the tiny prior reached 0.58, at 400 / 2000 0.81-0.83, at 2000 / 1500
    0.98-1.0; the G^(L) prior 0.47-0.54 at each.)"""
    kw = dict(bonus_spread=10.0, p_bonus=0.5)
    episodes, _ = reward_goal_episodes(n=2000, obs_dim=3, **kw)
    cfg = with_returns(tmp_path, 1500)
    sums = train.fit(cfg, episodes)
    steps = retrain_prior(cfg, sums, "steps", episodes, context_rewards=True)
    assert_follows_only_with(follows_the_rewards(steps, **kw), follows_the_rewards(sums, **kw))


def test_the_prior_sees_a_tokens_later_observations_only_with_context_step_obs(tmp_path):
    """The goal shows only in the observations at odd steps, the context's tokens start at
    even ones: a prior that reads each context token's first observation (``context_obs``)
    plays a coin flip, one that reads its later observations too follows the goal, and
    follows the negated goal when those observations are negated."""
    kw = dict(goal_in_later_obs=True, p_bonus=0.0)
    episodes, _ = reward_goal_episodes(obs_dim=3, **kw)
    base = tiny_config(tmp_path)
    cfg = dataclasses.replace(base, prior=dataclasses.replace(base.prior, context_obs=True))
    first = train.fit(cfg, episodes)
    later = retrain_prior(cfg, first, "later", episodes, context_step_obs=True)
    assert_follows_only_with(follows_the_rewards(later, **kw), follows_the_rewards(first, **kw))
