import gymnasium as gym
import numpy as np
import pytest

import envs


def run(env, actions, seed):
    obs = [env.reset(seed=seed)[0]]
    for a in actions:
        obs.append(env.step(a)[0])
    return np.array(obs)


def test_regime_zero_is_the_plain_env():
    actions = np.random.default_rng(0).uniform(-1, 1, (200, 3))
    ours = run(envs.make_env("hopper", "det"), actions, seed=3)
    plain = run(gym.make("Hopper-v5"), actions, seed=3)
    np.testing.assert_array_equal(ours, plain)


def test_force_random_walk_bounded_hidden_and_effective():
    env = envs.make_env("hopper", "high")
    actions = np.random.default_rng(1).uniform(-1, 1, (300, 3))
    env.reset(seed=5)
    assert env.force == 0.0
    forces, obs = [], []
    for a in actions:
        o, *_ = env.step(a)
        forces.append(env.force)
        obs.append(o)
        assert np.all(env.unwrapped.data.xfrc_applied[:, 0] == env.force)
        assert np.all(env.unwrapped.data.xfrc_applied[:, 1:] == 0)
    forces = np.array(forces)
    assert np.abs(forces).max() <= 5.0
    assert np.abs(np.diff(forces)).max() <= 0.5 + 1e-9  # steps of at most 0.1 fmax
    assert np.abs(forces).max() > 0.5  # it does wander
    plain = run(envs.make_env("hopper", 0.0), actions, seed=5)[1:]
    assert np.abs(np.array(obs) - plain).max() > 1e-3  # the force changes the trajectory
    assert np.array(obs).shape[1] == 11  # hidden: the observation is the plain one
    env.reset(seed=5)
    assert env.force == 0.0 and np.all(env.unwrapped.data.xfrc_applied == 0)


def test_force_is_seeded():
    actions = np.zeros((100, 3))
    a = run(envs.make_env("hopper", 2.5), actions, seed=11)
    b = run(envs.make_env("hopper", 2.5), actions, seed=11)
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("name", envs.ADROIT)
def test_pomdp_masks_exactly_the_listed_indices(name):
    spec = envs.get_spec(name)
    full = envs.make_env(name, seed=0).reset(seed=0)[0]
    masked = envs.make_env(name, pomdp=True, seed=0).reset(seed=0)[0]
    idx = np.array(spec.pomdp_mask)
    assert full.shape == masked.shape == (spec.obs_dim,)
    assert np.all(masked[idx] == 0)
    keep = np.setdiff1d(np.arange(spec.obs_dim), idx)
    np.testing.assert_array_equal(masked[keep], full[keep])
    np.testing.assert_array_equal(envs.mask_observations(name, full[None])[0], masked)


@pytest.mark.parametrize("name", envs.ADROIT)
def test_masked_channels_carry_information_only_in_the_full_env(name):
    """The privileged channels hold values (most of them nonzero, some moving across resets and
    steps) in the v1 env, and the POMDP env gives exactly zero there: the mask hides
    information that is really in the observation. (Hammer's nail depth stays 0 until hit.)"""
    idx = list(envs.get_spec(name).pomdp_mask)
    rng = np.random.default_rng(0)
    full, masked = [], []
    for seed in range(3):
        a, b = envs.make_env(name, seed=seed), envs.make_env(name, pomdp=True, seed=seed)
        full.append(a.reset(seed=seed)[0])
        masked.append(b.reset(seed=seed)[0])
        for _ in range(10):
            act = rng.uniform(-1, 1, a.action_space.shape)
            full.append(a.step(act)[0])
            masked.append(b.step(act)[0])
    full, masked = np.array(full)[:, idx], np.array(masked)[:, idx]
    assert (full != 0).any(0).mean() >= 0.5 and (full.std(0) > 1e-6).any()
    assert np.all(masked == 0)


def test_horizons():
    env = envs.make_env("pen", seed=0)
    steps, done = 0, False
    while not done:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        steps += 1
        done = term or trunc
    assert steps == 100
    assert envs.make_env("door").spec.max_episode_steps == 200
    assert envs.make_env("hopper").spec.max_episode_steps == 1000


def test_normalized_score_references():
    for name, spec in envs.ENVS.items():
        s = envs.normalized_score(name, [spec.ref_random, spec.ref_expert])
        np.testing.assert_allclose(s, [0.0, 100.0], atol=1e-9)


def test_clear_errors():
    with pytest.raises(ValueError, match="unknown env 'cheetah'.*hopper"):
        envs.make_env("cheetah")
    with pytest.raises(ValueError, match="unknown regime 'wild'.*det"):
        envs.make_env("hopper", "wild")
    with pytest.raises(ValueError, match="no force regimes"):
        envs.make_env("pen", 2.5)
    with pytest.raises(ValueError, match="size 12.*11"):
        envs.check_obs_dim("hopper", 12)
    assert envs.parse_regime("walker2d", "high") == 12.0
    assert envs.parse_regime("hopper", "3.75") == 3.75


def timelimit(env):
    while not hasattr(env, "_elapsed_steps"):
        env = env.env
    return env


def test_env_batch_stops_finished_slots():
    batch = envs.EnvBatch("hopper", [0.0, 0.0])
    assert batch.reset([1, 2]).shape == (2, 11)
    act = np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]])  # slot 0 falls over within ~25 steps
    steps = 0
    while not batch.done[0]:
        o, r, term, trunc = batch.step(act)
        steps += 1
    assert term[0] and not batch.done[1] and steps < 100
    last, elapsed = o[0].copy(), timelimit(batch.envs[0])._elapsed_steps
    for _ in range(5):
        o2, r, term, trunc = batch.step(act)
        # the finished slot is not stepped: same observation, no reward, no new end signal
        np.testing.assert_array_equal(o2[0], last)
        assert r[0] == 0 and not term[0] and not trunc[0]
    assert timelimit(batch.envs[0])._elapsed_steps == elapsed
    assert timelimit(batch.envs[1])._elapsed_steps == steps + 5  # the other slot went on


def test_clone_env_steps_identically():
    env = envs.make_env("hopper", 5.0, seed=3)
    rng = np.random.default_rng(0)
    for _ in range(20):
        env.step(rng.uniform(-1, 1, 3))
    twin = envs.clone_env("hopper", env)
    for _ in range(30):
        a = rng.uniform(-1, 1, 3)
        o1, r1, t1, _, _ = env.step(a)
        o2, r2, t2, _, _ = twin.step(a)
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2 and t1 == t2


@pytest.mark.parametrize("name", ["pen", "door"])
def test_clone_env_steps_identically_on_adroit(name):
    env = envs.make_env(name, 0.0, pomdp=True, seed=5)  # the copy is not masked
    rng = np.random.default_rng(0)
    act = env.action_space.shape[0]
    for _ in range(10):
        env.step(rng.uniform(-1, 1, act))
    twin = envs.clone_env(name, env)
    other = envs.make_env(name, 0.0, seed=6)  # another goal or door: what a copy is not
    for _ in range(15):
        a = rng.uniform(-1, 1, act)
        o1, r1, _, _, _ = env.step(a)
        o2, r2, _, _, _ = twin.step(a)
        o3, r3, _, _, _ = other.step(a)
        # to the last bit but for the goal's derived channels (a unit of rounding: the goal
        # is re-set from its stored quaternion)
        np.testing.assert_allclose(envs.mask_observations(name, o2[None])[0], o1, rtol=0,
                                   atol=1e-12)  # fmt: skip
        assert abs(r1 - r2) < 1e-9 and abs(r1 - r3) > 1e-6
