"""Environments of the I-TAP experiments.

Paper: App. "Domains" -- "Stochastic MuJoCo" (Rigter et al. 2023, 1R2R) and "Adroit as a POMDP".

* Stochastic MuJoCo: a hidden horizontal force follows a clipped uniform random walk,
  ``f <- clip(f + U(-0.1 fmax, 0.1 fmax), -fmax, fmax)``, ``f = 0`` at reset, applied along
  world x to every body. ``fmax`` is the *regime* (the latent task parameter).
* Adroit POMDP: a fixed set of observation indices (goal / progress channels) is zeroed.
* D4RL reference returns and ``normalized_score``.

Shapes: ``R`` parallel envs, ``obs_dim`` / ``act_dim`` from the env.
"""

from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np


@dataclass(frozen=True)
class EnvSpec:
    gym_id: str
    """Gymnasium id of the underlying env."""
    obs_dim: int
    act_dim: int
    max_steps: int
    """Episode length in primitive steps."""
    ref_random: float
    """D4RL reference return of a random policy."""
    ref_expert: float
    """D4RL reference return of an expert policy."""
    regimes: dict
    """Named force regimes ``fmax``; MuJoCo only."""
    train_regimes: tuple = ()
    heldout_regimes: tuple = ()
    pomdp_mask: tuple = ()
    """Observation indices zeroed by ``--pomdp`` (App. "Adroit as a POMDP")."""


ENVS = {
    "hopper": EnvSpec(
        "Hopper-v5", 11, 3, 1000, -20.272305, 3234.3,
        {"det": 0.0, "mod": 2.5, "high": 5.0}, (0.0, 2.5, 5.0), (1.25, 3.75, 7.5),
    ),
    "walker2d": EnvSpec(
        "Walker2d-v5", 17, 6, 1000, 1.629008, 4592.3,
        {"det": 0.0, "mod": 7.0, "high": 12.0}, (0.0, 7.0, 12.0), (3.5, 9.5, 15.0),
    ),
    "pen": EnvSpec(
        "AdroitHandPen-v1", 45, 24, 100, 96.262799, 3076.8331017826877,
        {"det": 0.0}, (0.0,), (), (36, 37, 39, 40, 42, 43),
    ),
    "door": EnvSpec(
        "AdroitHandDoor-v1", 39, 28, 200, -56.512833, 2880.5693087298737,
        {"det": 0.0}, (0.0,), (), (27, 28, *range(32, 39)),
    ),
    "hammer": EnvSpec(
        "AdroitHandHammer-v1", 46, 26, 200, -274.856578, 12794.134825156867,
        {"det": 0.0}, (0.0,), (), (43, 44, 45),
    ),
    "relocate": EnvSpec(
        "AdroitHandRelocate-v1", 39, 30, 200, -6.425911, 4233.877797728884,
        {"det": 0.0}, (0.0,), (), tuple(range(30, 39)),
    ),
}  # fmt: skip
ADROIT = ("pen", "door", "hammer", "relocate")


def get_spec(name: str) -> EnvSpec:
    if name not in ENVS:
        raise ValueError(f"unknown env {name!r}; choose one of {', '.join(ENVS)}")
    return ENVS[name]


def parse_regime(name: str, regime: float | str) -> float:
    """A regime by name (``det``/``mod``/``high``) or by value (any float >= 0) -> ``fmax``."""
    spec = get_spec(name)
    if isinstance(regime, str):
        if regime in spec.regimes:
            return spec.regimes[regime]
        try:
            regime = float(regime)
        except ValueError:
            raise ValueError(
                f"unknown regime {regime!r} for {name}; use one of {list(spec.regimes)} "
                f"or a force value such as {spec.train_regimes + spec.heldout_regimes}"
            ) from None
    regime = float(regime)
    if not math.isfinite(regime) or regime < 0:
        raise ValueError(f"regime must be a finite force >= 0, got {regime}")
    if name in ADROIT and regime != 0:
        raise ValueError(f"{name} has no force regimes; use regime 0 (got {regime})")
    return regime


class RandomWalkForce(gym.Wrapper):
    """Hidden horizontal force on every body, a clipped uniform random walk (1R2R).

    The force has its own generator, seeded from the seed given to ``reset``, so it never
    touches the env's ``np_random`` and ``fmax = 0`` reproduces the plain env exactly.
    """

    # NOTE(deviation): 1R2R used gym v3 envs and numpy's global RNG; we use gymnasium v5 envs
    # and a per-env generator so that parallel envs and seeded runs are reproducible.

    def __init__(self, env: gym.Env, fmax: float):
        super().__init__(env)
        self.fmax = float(fmax)
        self.force = 0.0
        self._rng = np.random.default_rng()

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self._rng = np.random.default_rng([seed, 0x5EED])
        self.force = 0.0
        self.env.unwrapped.data.xfrc_applied[:] = 0.0
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        if self.fmax > 0:
            delta = self._rng.uniform(-0.1 * self.fmax, 0.1 * self.fmax)
            self.force = float(np.clip(self.force + delta, -self.fmax, self.fmax))
            self.env.unwrapped.data.xfrc_applied[:, 0] = self.force
        return self.env.step(action)


class MaskObservation(gym.ObservationWrapper):
    """Zero a fixed set of observation indices (App. "Adroit as a POMDP")."""

    def __init__(self, env: gym.Env, indices):
        super().__init__(env)
        self.mask = np.ones(env.observation_space.shape, dtype=np.float64)
        self.mask[list(indices)] = 0.0

    def observation(self, observation):
        return (observation * self.mask).astype(observation.dtype)


def mask_observations(name: str, obs: np.ndarray) -> np.ndarray:
    """The POMDP mask applied to stored observations ``(..., obs_dim)`` (datasets)."""
    spec = get_spec(name)
    if not spec.pomdp_mask:
        raise ValueError(f"--pomdp is defined for {', '.join(ADROIT)} only, not {name}")
    obs = np.array(obs, copy=True)
    obs[..., list(spec.pomdp_mask)] = 0.0
    return obs


def make_env(
    name: str,
    regime: float | str = 0.0,
    pomdp: bool = False,
    seed: int | None = None,
    render_size: int = 0,
):
    """One env: ``name`` in ENVS, ``regime`` a force name or value, ``pomdp`` for Adroit masks;
    ``render_size`` > 0 makes ``env.render()`` return ``(size, size, 3)`` uint8 frames (with
    ``MUJOCO_GL=egl`` when there is no display and MUJOCO_GL is unset)."""
    spec = get_spec(name)
    fmax = parse_regime(name, regime)
    if name in ADROIT:
        import gymnasium_robotics  # registers the Adroit envs

        gym.register_envs(gymnasium_robotics)
    if render_size and "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"  # headless; gymnasium reads it at the first render
    view = dict(render_mode="rgb_array", width=render_size, height=render_size)
    if name not in ADROIT:
        view["camera_name"] = "track"  # the model's camera that follows the torso
    env = gym.make(spec.gym_id, max_episode_steps=spec.max_steps, **(view if render_size else {}))
    if pomdp:
        if not spec.pomdp_mask:
            raise ValueError(f"--pomdp is defined for {', '.join(ADROIT)} only, not {name}")
        env = MaskObservation(env, spec.pomdp_mask)
    if name not in ADROIT:
        env = RandomWalkForce(env, fmax)
    env.reset(seed=seed)
    return env


def clone_env(name: str, env: gym.Env) -> gym.Env:
    """A new env in the exact state of ``env``: MuJoCo's integration state (solver warm start
    included) and, on Stochastic MuJoCo, the hidden force and its noise generator; on Adroit
    the task's own state (``get_env_state``: the pen's goal orientation, the door's or the
    target's position). Both then step identically under the same actions (simulator ground
    truth, e.g. ``bench/q_check.py``, ``bench/oracle_check.py``). The copy is never
    POMDP-masked, and its step counter starts at 0."""
    if name in ADROIT:
        new = make_env(name, 0.0, seed=0)
        new.unwrapped.set_env_state(env.unwrapped.get_env_state())
    else:

        def force(e):  # the RandomWalkForce layer of a wrapper chain
            return e if isinstance(e, RandomWalkForce) else force(e.env)

        src, new = force(env), make_env(name, force(env).fmax, seed=0)
        dst = force(new)
        dst.force, dst._rng = src.force, copy.deepcopy(src._rng)
    src, dst = env.unwrapped, new.unwrapped
    sig = mujoco.mjtState.mjSTATE_INTEGRATION  # incl. warm start
    state = np.empty(mujoco.mj_stateSize(src.model, sig))
    mujoco.mj_getState(src.model, src.data, state, sig)
    mujoco.mj_setState(dst.model, dst.data, state, sig)
    mujoco.mj_forward(dst.model, dst.data)
    return new


class RenderError(RuntimeError):
    """MuJoCo has no OpenGL backend to render with."""


class EnvBatch:
    """R independent envs stepped together, without autoreset (one episode per slot).

    ``reset`` starts an episode in every slot; ``step`` takes actions ``(R, act_dim)`` and
    steps only the slots still running, so finished episodes keep their last observation.
    Every slot may have its own regime: this is how many episodes run at once in
    ``collect.py`` and ``evaluate.py``.
    """

    def __init__(self, name: str, regimes, pomdp: bool = False, render_size: int = 0):
        self.name = name
        self.regimes = [parse_regime(name, r) for r in regimes]
        self.envs = [make_env(name, r, pomdp, render_size=render_size) for r in self.regimes]
        self.num = len(self.envs)
        self.done = np.ones(self.num, dtype=bool)
        self.success = np.zeros(self.num, dtype=bool)
        """Adroit: ``info["success"]`` was True at some step of the slot's episode."""
        self.obs = None

    def reset(self, seeds) -> np.ndarray:
        """-> observations ``(R, obs_dim)``; ``seeds`` one int per slot."""
        self.obs = np.stack([env.reset(seed=int(s))[0] for env, s in zip(self.envs, seeds)])
        self.done[:] = False
        self.success[:] = False
        return self.obs.copy()

    def step(self, actions: np.ndarray):
        """-> obs ``(R, obs_dim)``, reward, terminated, truncated ``(R,)``; done slots get 0."""
        reward = np.zeros(self.num)
        term = np.zeros(self.num, dtype=bool)
        trunc = np.zeros(self.num, dtype=bool)
        for i in np.flatnonzero(~self.done):
            obs, reward[i], term[i], trunc[i], info = self.envs[i].step(actions[i])
            self.obs[i] = obs
            self.success[i] |= bool(info.get("success", False))
        self.done |= term | trunc
        return self.obs.copy(), reward, term, trunc

    def render(self, slots) -> list[np.ndarray]:
        """-> one ``(size, size, 3)`` uint8 frame per slot in ``slots`` (needs ``render_size``)."""
        try:
            return [self.envs[i].render() for i in slots]
        except Exception as e:  # the GL backend is chosen when mujoco is imported
            raise RenderError(
                f"MuJoCo could not render ({type(e).__name__}: {e}); on a machine without a "
                "display run with MUJOCO_GL=egl (or MUJOCO_GL=osmesa)"
            ) from e

    def close(self):
        for env in self.envs:
            env.close()


def normalized_score(name: str, returns) -> np.ndarray:
    """D4RL normalized score ``100 * (R - R_random) / (R_expert - R_random)``."""
    spec = get_spec(name)
    returns = np.asarray(returns, dtype=np.float64)
    return 100.0 * (returns - spec.ref_random) / (spec.ref_expert - spec.ref_random)


def check_obs_dim(name: str, obs_dim: int, what: str = "dataset") -> None:
    spec = get_spec(name)
    if obs_dim != spec.obs_dim:
        raise ValueError(
            f"{what} has observations of size {obs_dim}, but {name} ({spec.gym_id}) has "
            f"{spec.obs_dim}; pass the --env the {what} was made for"
        )
