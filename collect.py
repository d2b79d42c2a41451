"""Offline datasets without internet: behavior policies and pooled stochastic datasets.

Paper: Sec. 4 "Experimental Setup" (D4RL-style medium / medium-replay / medium-expert data,
pooled across the perturbation regimes of Stochastic MuJoCo, App. "Domains").

Two steps:

1. ``python collect.py --env hopper --retrain`` trains one Stable-Baselines3 SAC policy on the
   training regimes at once (one env per regime, so each regime gets the same data) and keeps
   actor snapshots along training in ``policies/{env}/``. These small files are committed.
2. ``python collect.py --env hopper --dataset medium`` rolls out the committed snapshots in
   parallel (one batched policy call for all envs; each (snapshot, regime) as two parts with
   random streams of their own, spread over one process per CPU core, ``--workers``, which
   does not change the transitions) and writes a local Minari dataset under ``data/``:
   * ``medium``: the snapshot whose return is closest to one third of the expert return;
   * ``medium-replay``: every snapshot up to the medium one, an equal share of steps each
     (the sequence of policies whose data the medium policy's replay buffer held);
   * ``medium-expert``: half ``medium``, half the best snapshot.

   Every pooled dataset holds ``--size`` transitions (default 1M, D4RL's scale), a third per
   regime; ``--size 100000`` makes a small one (its own dataset id, ``...-100k-v0``).

Each dataset's ``stats.json`` records its recipe (``recipe``: the SHA-256 of this file's and
``envs.py``'s source, of the policy files, the library versions and the settings); a run
that finds one of ours on disk made by other code, policies or libraries builds it again with
its recorded settings (``stale``), so no dataset outlives the code that made it.

Shapes: ``R`` parallel envs, ``obs_dim``, ``act_dim``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
import json
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro
from torch import nn
from tqdm import tqdm

import data
import envs

POLICY_DIR = Path(__file__).resolve().parent / "policies"
SAC_BUDGET = {"hopper": (120_000, 10_000), "walker2d": (300_000, 20_000)}
"""SAC steps per regime and snapshot spacing of the committed policies (Walker2d needs more:
at 120k steps its best snapshot scored 24.7 normalized, at 300k 61.4)."""
DATASETS = ("medium", "medium-replay", "medium-expert")
ADROIT_DATASETS = ("expert", "cloned", "human")
RECIPE_MODULES = ("collect", "envs")
"""The modules whose source decides the transitions a dataset holds (``data.py`` only stores
them, and checks what it stores and reads)."""
RECIPE_PACKAGES = ("torch", "numpy", "mujoco", "gymnasium", "gymnasium-robotics")
"""Libraries whose version changes the rollouts (the policies' forward, the simulator)."""


def sha256(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


RECIPE_CODE = {m: sha256(Path(__file__).with_name(f"{m}.py").read_bytes()) for m in RECIPE_MODULES}
"""Their source as this process imported it (an edit during a long build is not credited)."""


@dataclass
class CollectConfig:
    env: str = "hopper"
    """hopper | walker2d (Stochastic MuJoCo) | pen | door | hammer | relocate (Adroit)."""
    dataset: str = "medium"
    """medium | medium-replay | medium-expert | all (MuJoCo); expert | cloned | human (door
    only) | all (Adroit)."""
    retrain: bool = False
    """Train new behavior policies with SAC (slow) instead of using the committed ones."""
    steps_per_regime: int = 0
    """SAC environment steps per training regime (--retrain; 0 = the committed policies'
    budget: 120k Hopper, 300k Walker2d)."""
    snapshot_every: int = 0
    """Keep an actor snapshot every this many steps per regime (--retrain; 0 = 10k Hopper,
    20k Walker2d)."""
    size: int = 0
    """Transitions per dataset (0 = the default: 1M pooled Stochastic MuJoCo, a third per
    regime; 200k for Adroit)."""
    clone_steps: int = 5000
    """Adroit cloned: behaviour-cloning steps (batch 256)."""
    num_envs: int = 32
    """Parallel envs during rollout."""
    workers: int = 0
    """Processes rolling out at once (0: one per CPU core for a dataset of 50k transitions or
    more, else this process alone); the transitions do not depend on it."""
    eval_episodes: int = 5
    """Episodes per regime when scoring snapshots."""
    seed: int = 0
    data_dir: str = "data"
    """Where datasets are written (Minari format, one folder per dataset id)."""
    policy_dir: str = str(POLICY_DIR)


# --------------------------------------------------------------------------- behavior policy


class Actor(nn.Module):
    """The SAC actor of Stable-Baselines3 (same parameter names), batched and self-contained."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256):
        super().__init__()
        self.latent_pi = nn.Sequential(
            nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()
        )
        self.mu = nn.Linear(hidden, act_dim)
        self.log_std = nn.Linear(hidden, act_dim)

    @torch.no_grad()
    def act(self, obs: np.ndarray, generator: torch.Generator | None = None, eps=None):
        """Sample squashed-Gaussian actions ``(R, act_dim)`` for observations ``(R, obs_dim)``;
        ``eps`` ``(R, act_dim)`` gives the standard-normal noise instead of ``generator``."""
        h = self.latent_pi(torch.as_tensor(obs, dtype=torch.float32))
        mu, log_std = self.mu(h), self.log_std(h).clamp(-20, 2)
        if eps is None:
            eps = torch.randn(mu.shape, generator=generator)
        return torch.tanh(mu + log_std.exp() * eps).numpy().astype(np.float64)


def load_actor(path: Path) -> Actor:
    state = torch.load(path, map_location="cpu", weights_only=True)
    obs_dim, hidden = state["latent_pi.0.weight"].shape[::-1]
    actor = Actor(obs_dim, state["mu.weight"].shape[0], hidden)
    actor.load_state_dict(state)
    return actor


def train_policies(cfg: CollectConfig) -> None:
    """SAC on all training regimes at once; saves actor snapshots and their scores."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv

    spec = envs.get_spec(cfg.env)
    if cfg.env not in SAC_BUDGET:
        raise ValueError(f"--retrain trains SAC for {', '.join(SAC_BUDGET)}, not {cfg.env}")
    steps, every = SAC_BUDGET[cfg.env]
    steps, every = cfg.steps_per_regime or steps, cfg.snapshot_every or every
    out = Path(cfg.policy_dir) / cfg.env
    out.mkdir(parents=True, exist_ok=True)
    regimes = spec.train_regimes
    # NOTE(deviation): 1R2R trained one SAC policy per regime; one policy trained on all
    # regimes at once costs a third of the compute on 2 CPU cores (the data is still pooled
    # per regime, and every regime gets the same number of steps).
    venv = DummyVecEnv(
        [
            lambda r=r, i=i: envs.make_env(cfg.env, r, seed=cfg.seed + i)
            for i, r in enumerate(regimes)
        ]
    )
    model = SAC("MlpPolicy", venv, learning_starts=5000, seed=cfg.seed, device="cpu", verbose=0)

    class Snapshots(BaseCallback):
        def _on_step(self) -> bool:
            step = self.num_timesteps // len(regimes)
            if step % every < 1:
                save_snapshot(self.model.actor, out / f"snapshot_{step:07d}.pt")
            return True

    save_snapshot(model.actor, out / f"snapshot_{0:07d}.pt")
    model.learn(steps * len(regimes), callback=Snapshots(), progress_bar=True)
    score_snapshots(cfg)


def save_snapshot(sb3_actor: nn.Module, path: Path) -> None:
    keys = ("latent_pi.", "mu.", "log_std.")
    state = {
        k: v.detach().cpu().clone() for k, v in sb3_actor.state_dict().items() if k.startswith(keys)
    }
    data.atomic_save(state, path)


ROLLOUT_PARTS = 2
"""Each (actor, regime) of a rollout is collected as this many independent parts, each with
its own random streams, so that several processes can share a dataset (``--workers``); the
episodes do not depend on how many processes there are."""
DATA_SEED_BASE = 2**40
"""The env-reset and policy-noise seeds of the data start here, apart from the evaluation's
episode seeds (``evaluate.episode_seeds``: small integers)."""


def part_seeds(seed: int, part: int) -> tuple[int, int]:
    """-> (policy-noise seed, first env-reset seed) of part ``part`` of a rollout drawn with
    ``seed``: disjoint ranges of 2**24 episodes each, one per (seed, part)."""
    if not 0 <= part < 1000:
        raise ValueError(f"a rollout has at most 1000 parts, not {part + 1}")
    key = seed * 1000 + part
    return DATA_SEED_BASE + key, DATA_SEED_BASE + key * 2**24


def share(total: int | None, k: int, parts: int = ROLLOUT_PARTS) -> int | None:
    """Part ``k``'s share of ``total`` steps or episodes (None stays None)."""
    return None if total is None else total // parts + (k < total % parts)


def rollout_part(name, actor, regime, steps, episodes, num_envs, seed, part, progress=None):
    """One part of ``rollout``: ``actor`` on ``regime``, ``num_envs`` episodes at a time,
    until ``episodes`` whole episodes or ``steps`` transitions (the last episode cut and
    marked truncated); ``progress(n)`` is told of each n new steps or episodes. One torch
    thread (the policy's rounding does not depend on the caller's threads)."""
    spec = envs.get_spec(name)
    noise_seed, ep_seed = part_seeds(seed, part)
    gen = torch.Generator().manual_seed(noise_seed)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    batch = envs.EnvBatch(name, [regime] * num_envs)
    out, done_steps, done_eps = [], 0, 0
    try:
        while (episodes is None or done_eps < episodes) and (steps is None or done_steps < steps):
            n = num_envs if episodes is None else min(num_envs, episodes - done_eps)
            obs0 = batch.reset(range(ep_seed, ep_seed + num_envs))
            ep_seed += num_envs
            T = spec.max_steps
            obs = np.zeros((T + 1, num_envs, spec.obs_dim))
            act = np.zeros((T, num_envs, spec.act_dim))
            rew = np.zeros((T, num_envs))
            term = np.zeros((T, num_envs), dtype=bool)
            length = np.full(num_envs, T)
            obs[0] = obs0
            for t in range(T):
                act[t] = actor.act(obs[t], gen)
                # EnvBatch.step returns a fresh array: no view of a reused buffer is stored.
                obs[t + 1], rew[t], term[t], trunc = batch.step(act[t])
                length[(term[t] | trunc) & (length == T)] = t + 1
                if batch.done.all():
                    break
            for i in range(n):
                L = int(length[i]) if steps is None else min(int(length[i]), steps - done_steps)
                if L <= 0:
                    break
                ep = data.Episode(
                    observations=obs[: L + 1, i].astype(np.float32),
                    actions=act[:L, i].astype(np.float32),
                    rewards=rew[:L, i].astype(np.float32),
                    terminations=term[:L, i].copy(),
                    truncations=np.zeros(L, dtype=bool),
                    regime=float(regime),
                )
                ep.truncations[-1] = not ep.terminations[-1]
                if name in envs.ADROIT:
                    ep.success = float(batch.success[i])
                out.append(ep)
                done_steps += L
                done_eps += 1
                if progress is not None:
                    progress(1 if episodes is not None else L)
    finally:
        batch.close()
        torch.set_num_threads(threads)
    return out


_COUNTER = None  # a worker process's share of the progress bar (``_worker_init``)


def _worker_init(counter) -> None:
    global _COUNTER
    _COUNTER = counter


def _count(n: int) -> None:
    with _COUNTER.get_lock():
        _COUNTER.value += n


def _rollout_part_in_worker(*args):
    return rollout_part(*args, progress=_count)


def rollout(
    name: str,
    actors: list,
    regimes,
    steps_per_actor: int | None,
    episodes: int | None,
    num_envs: int,
    seed: int,
    desc: str = "rollout",
    workers: int = 1,
) -> list[data.Episode]:
    """Roll out each actor on every regime, ``num_envs`` episodes at a time, one batched call.

    Per (actor, regime) it collects either ``episodes`` whole episodes or episodes until
    ``steps_per_actor`` transitions, as ``ROLLOUT_PARTS`` parts (``rollout_part``: the last
    episode of each is cut and marked truncated), on ``workers`` processes (spawned; 1: this
    one), in the same order and with the same transitions whatever ``workers`` is. An actor is
    anything picklable with ``act(obs (R, obs_dim), torch.Generator) -> (R, act_dim)``.
    """
    jobs = [(a, r) for a in range(len(actors)) for r in regimes]
    parts = [(name, actors[a], r, share(steps_per_actor, k), share(episodes, k), num_envs,
              seed, j * ROLLOUT_PARTS + k)
             for j, (a, r) in enumerate(jobs) for k in range(ROLLOUT_PARTS)]  # fmt: skip
    per_job = episodes if episodes is not None else steps_per_actor
    bar = tqdm(total=len(jobs) * per_job, desc=desc, unit="episode" if episodes else "step")
    if workers <= 1:
        results = [rollout_part(*p, progress=bar.update) for p in parts]
    else:
        ctx = multiprocessing.get_context("spawn")  # no fork of a process holding torch threads
        counter = ctx.Value("q", 0)
        with ProcessPoolExecutor(min(workers, len(parts)), ctx, _worker_init, (counter,)) as pool:
            futures = [pool.submit(_rollout_part_in_worker, *p) for p in parts]
            while wait(futures, timeout=0.5).not_done:
                bar.update(counter.value - bar.n)
            results = [f.result() for f in futures]
        bar.update(counter.value - bar.n)
    bar.close()
    return [ep for part in results for ep in part]


def score_snapshots(cfg: CollectConfig) -> dict:
    """Normalized return of every snapshot per regime -> ``policies/{env}/snapshots.json``."""
    spec = envs.get_spec(cfg.env)
    out = Path(cfg.policy_dir) / cfg.env
    paths = sorted(out.glob("snapshot_*.pt"))
    scores = {}
    for p in tqdm(paths, desc="scoring snapshots"):
        eps = rollout(
            cfg.env,
            [load_actor(p)],
            spec.train_regimes,
            None,
            cfg.eval_episodes,
            cfg.eval_episodes,
            cfg.seed + 7,
            desc=p.stem,
        )
        per = {r: [] for r in spec.train_regimes}
        for ep in eps:
            per[ep.regime].append(float(envs.normalized_score(cfg.env, ep.rewards.sum())))
        scores[p.stem] = {
            "step": int(p.stem.split("_")[1]),
            "mean": float(np.mean([s for v in per.values() for s in v])),
            "per_regime": {str(r): float(np.mean(v)) for r, v in per.items()},
        }
        print(f"{p.stem}: normalized {scores[p.stem]['mean']:.1f} {scores[p.stem]['per_regime']}")
    data.atomic_write_text(out / "snapshots.json", json.dumps(scores, indent=1))
    return scores


def pick_snapshots(name: str, scores: dict) -> tuple[list[str], str, str]:
    """-> (all snapshot names in training order, medium, expert).

    ``medium`` is the snapshot whose mean normalized return is closest to one third of the
    expert return (D4RL's "medium" level); ``expert`` is the best snapshot.
    """
    spec = envs.get_spec(name)
    target = float(envs.normalized_score(name, spec.ref_expert / 3))
    names = sorted(scores, key=lambda k: scores[k]["step"])
    medium = min(names, key=lambda k: abs(scores[k]["mean"] - target))
    expert = max(names, key=lambda k: scores[k]["mean"])
    return names, medium, expert


# --------------------------------------------------------------------------- Adroit


class DapgPolicy:
    """The DAPG expert policy of an Adroit task (``policies/{task}/dapg.npz``, from the public
    repository aravindr93/hand_dapg, Apache-2.0; the policies D4RL rolled out for its Adroit
    ``expert`` data), in numpy: a tanh MLP on normalized observations, then a Gaussian."""

    def __init__(self, p: dict):
        self.p = {k: np.asarray(v, np.float64) for k, v in p.items()}

    @classmethod
    def load(cls, task: str, policy_dir=POLICY_DIR) -> DapgPolicy:
        path = Path(policy_dir) / task / "dapg.npz"
        if not path.is_file():
            raise FileNotFoundError(f"no DAPG policy {path}; restore the committed policies/")
        with np.load(path) as f:
            return cls(dict(f))

    def mean(self, obs: np.ndarray) -> np.ndarray:
        """The mean action ``(R, act_dim)`` for observations ``(R, obs_dim)``."""
        p = self.p
        x = (np.asarray(obs, np.float64) - p["in_shift"]) / (p["in_scale"] + 1e-8)
        x = np.tanh(x @ p["W0"].T + p["b0"])
        x = np.tanh(x @ p["W1"].T + p["b1"])
        return (x @ p["W2"].T + p["b2"]) * p["out_scale"] + p["out_shift"]

    def act(self, obs: np.ndarray, generator: torch.Generator | None = None) -> np.ndarray:
        """D4RL's recipe: ``clip(mean + exp(log_std) * N(0, 1), -1, 1)``."""
        mean = self.mean(obs)
        eps = torch.randn(mean.shape, generator=generator, dtype=torch.float64).numpy()
        return np.clip(mean + np.exp(self.p["log_std"]) * eps, -1.0, 1.0)


class ClonedPolicy(nn.Module):
    """Behaviour cloning (D4RL ``cloned``): an MLP mean fitted to demonstrations by MSE, and
    a state-independent Gaussian whose std is the per-dimension residual of the fit."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, act_dim),
        )  # fmt: skip
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        self.register_buffer("std", torch.ones(act_dim))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net((obs - self.obs_mean) / self.obs_std)

    @torch.no_grad()
    def mean(self, obs: np.ndarray) -> np.ndarray:
        """The mean action ``(R, act_dim)`` (float32, unclipped): what the memoryless clone
        of the evaluations plays."""
        return self(torch.as_tensor(obs, dtype=torch.float32)).numpy()

    @torch.no_grad()
    def act(self, obs: np.ndarray, generator: torch.Generator | None = None) -> np.ndarray:
        mean = torch.from_numpy(self.mean(obs))
        eps = torch.randn(mean.shape, generator=generator)
        return (mean + self.std * eps).clamp(-1, 1).numpy().astype(np.float64)


def fit_clone(demos: list[data.Episode], steps: int, seed: int) -> ClonedPolicy:
    """``ClonedPolicy`` fitted to the (observation, action) pairs of ``demos``."""
    obs = torch.as_tensor(np.concatenate([e.observations[:-1] for e in demos]), dtype=torch.float32)
    act = torch.as_tensor(np.concatenate([e.actions for e in demos]), dtype=torch.float32)
    torch.manual_seed(seed)
    pi = ClonedPolicy(obs.shape[1], act.shape[1])
    pi.obs_mean.copy_(obs.mean(0))
    pi.obs_std.copy_(obs.std(0).clamp(min=1e-3))
    opt = torch.optim.Adam(pi.net.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(seed)
    for _ in tqdm(range(steps), desc="behaviour cloning", unit="step"):
        i = torch.randint(len(obs), (256,), generator=gen)
        loss = (pi(obs[i]) - act[i]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pi.std.copy_((pi(obs) - act).pow(2).mean(0).sqrt())
    return pi


def door_human_demos(policy_dir=POLICY_DIR) -> list[data.Episode]:
    """The 25 human door demonstrations (``policies/door/human-demos.npz``, hand_dapg), with
    rewards re-scored in this project's ``v1`` door env.

    The recorded rewards come from the original ``door-v0`` env; the demos' initial states
    are not stored, so the actions cannot be replayed. The v1 reward is a function of the
    state after the step, which the next observation holds: palm-to-handle distance
    (indices 35:38), hinge angle (28) and its bonuses; only the ``1e-5 |qvel|^2`` velocity
    cost is left out (qvel is not observed). Each demo loses its last step, whose next
    observation is unknown."""
    with np.load(Path(policy_dir) / "door" / "human-demos.npz") as f:
        obs, act, lengths = f["observations"], f["actions"], f["episode_lengths"]
    episodes, start = [], 0
    for n in lengths:
        o, a = obs[start : start + n], act[start : start + n - 1]
        start += n
        hinge = o[1:, 28].astype(np.float64)
        r = 0.1 * np.linalg.norm(o[1:, 35:38], axis=-1) - 0.1 * (hinge - 1.57) ** 2
        r += 2.0 * (hinge > 0.2) + 8.0 * (hinge > 1.0) + 10.0 * (hinge > 1.35)
        T = n - 1
        trunc = np.zeros(T, bool)
        trunc[-1] = True
        episodes.append(
            data.Episode(o, a, r.astype(np.float32), np.zeros(T, bool), trunc, 0.0,
                         float((hinge >= 1.35).any()))
        )  # fmt: skip
    return episodes


def adroit_datasets(cfg: CollectConfig, wanted) -> dict[str, list[data.Episode]]:
    """``expert``: the DAPG policy with its Gaussian noise (D4RL's recipe). ``cloned``: half
    demonstrations, half rollouts of a behaviour-cloning policy fitted to them. ``human``
    (door only): the human demonstrations."""
    spec = envs.get_spec(cfg.env)
    episodes = max(1, cfg.size // spec.max_steps)
    w = cfg.workers  # as build_datasets resolved it (worker_count)
    expert = DapgPolicy.load(cfg.env, cfg.policy_dir)
    parts = {}
    if "expert" in wanted:
        parts["expert"] = rollout(
            cfg.env, [expert], [0.0], None, episodes, cfg.num_envs, cfg.seed, "expert", w
        )
    if {"cloned", "human"} & set(wanted):
        if cfg.env == "door":
            demos = door_human_demos(cfg.policy_dir)
        else:
            if "human" in wanted:
                raise ValueError("--dataset human: only door has human demonstrations here")
            # NOTE(deviation): D4RL clones 25 human demonstrations per task; only door's are
            # public here, so pen, hammer and relocate clone 25 episodes of the expert policy.
            demos = rollout(cfg.env, [expert], [0.0], None, 25, 25, cfg.seed + 5, "demos", w)
        if "human" in wanted:
            parts["human"] = demos
    if "cloned" in wanted:
        clone = fit_clone(demos, cfg.clone_steps, cfg.seed)
        half = max(1, episodes // 2)
        n_demo = sum(len(e) for e in demos)
        # the demonstrations are repeated until they fill half of the transitions
        reps = max(1, round(half * spec.max_steps / n_demo))
        parts["cloned"] = demos * reps + rollout(
            cfg.env, [clone], [0.0], None, half, cfg.num_envs, cfg.seed + 3, "cloned", w
        )
    return parts


def worker_count(cfg: CollectConfig) -> int:
    """``cfg.workers``, or for 0 one process per CPU core when the dataset is large enough
    (50k transitions) to repay starting them (a few seconds each), else 1."""
    if cfg.workers < 0:
        raise ValueError(f"--workers {cfg.workers}: give 1 or more (0: one per CPU core)")
    if cfg.workers:
        return cfg.workers
    return len(os.sched_getaffinity(0)) if (cfg.size or default_size(cfg.env)) >= 50_000 else 1


def default_size(name: str) -> int:
    """Transitions per dataset: 1M pooled for Stochastic MuJoCo (D4RL's scale); 200k for an
    Adroit expert / cloned dataset (D4RL: 5000 episodes, 0.5-1M; 200k roll out in about two
    minutes per task on one core)."""
    return 200_000 if name in envs.ADROIT else data.DEFAULT_SIZE


def build_datasets(cfg: CollectConfig) -> dict:
    """Roll out the committed policies and write the requested datasets."""
    spec = envs.get_spec(cfg.env)
    cfg = dataclasses.replace(cfg, size=cfg.size or default_size(cfg.env))
    cfg = dataclasses.replace(cfg, workers=worker_count(cfg))  # a bad --workers fails first
    names = DATASETS
    if cfg.env in envs.ADROIT:
        names = ADROIT_DATASETS if cfg.env == "door" else ADROIT_DATASETS[:2]
    wanted = names if cfg.dataset == "all" else (cfg.dataset,)
    for d in wanted:
        if d not in names:
            raise ValueError(
                f"unknown dataset {d!r} for {cfg.env}; choose one of {', '.join(names)} or all"
            )
    if cfg.env in envs.ADROIT:
        return write_datasets(cfg, adroit_datasets(cfg, wanted), "DAPG expert / BC policies")
    pdir = Path(cfg.policy_dir) / cfg.env
    if not (pdir / "snapshots.json").is_file():
        raise FileNotFoundError(
            f"no behavior policies in {pdir}; train them with `python collect.py --env "
            f"{cfg.env} --retrain` (slow) or restore the committed policies/ folder"
        )
    scores = json.loads((pdir / "snapshots.json").read_text())
    names, medium, expert = pick_snapshots(cfg.env, scores)
    print(
        f"{cfg.env}: medium = {medium} ({scores[medium]['mean']:.1f}), "
        f"expert = {expert} ({scores[expert]['mean']:.1f})"
    )
    if cfg.size < 2 * len(spec.train_regimes):
        raise ValueError(
            f"--size {cfg.size} is too small: give at least {2 * len(spec.train_regimes)} "
            "transitions (two per regime)"
        )
    regimes, n = spec.train_regimes, cfg.num_envs
    per_regime = cfg.size // len(regimes)

    def episodes_of(snapshot: str, steps: int, seed: int) -> list[data.Episode]:
        actor = load_actor(pdir / f"{snapshot}.pt")
        return rollout(cfg.env, [actor], regimes, steps, None, n, seed, snapshot, cfg.workers)

    def medium_replay() -> list[data.Episode]:
        # NOTE(deviation): D4RL's medium-replay is the SAC replay buffer itself. We keep only
        # actor snapshots (small enough to commit), so we roll out every snapshot up to the
        # medium one for an equal share of the steps (stochastic actions, like the online
        # data): the same sequence of policies, not the same transitions.
        upto = names[: names.index(medium) + 1]
        actors = [load_actor(pdir / f"{s}.pt") for s in upto]
        steps = max(1, per_regime // len(upto))
        return rollout(cfg.env, actors, regimes, steps, None, min(n, 8), cfg.seed + 2,
                       "medium-replay", cfg.workers)  # fmt: skip

    half = per_regime // 2
    makers = {
        "medium": lambda: episodes_of(medium, per_regime, cfg.seed),
        "medium-expert": lambda: (
            episodes_of(medium, half, cfg.seed)
            + episodes_of(expert, per_regime - half, cfg.seed + 1)
        ),
        "medium-replay": medium_replay,
    }
    return write_datasets(cfg, {d: makers[d] for d in makers if d in wanted}, "SAC snapshots")


def recipe(cfg: CollectConfig, dataset: str) -> dict:
    """What the transitions of ``dataset`` built with ``cfg`` depend on: the source of
    ``RECIPE_MODULES``, every file of the env's policy folder (its SAC snapshots, or its DAPG
    policy and demonstrations), ``RECIPE_PACKAGES``' versions and the settings that draw the
    episodes. Equal recipes build equal datasets (``tests/test_collect.py``)."""
    pdir = Path(cfg.policy_dir) / cfg.env
    h = hashlib.sha256()
    files = sorted(p for p in pdir.rglob("*") if p.is_file()) if pdir.is_dir() else []
    for f in files:
        h.update(f"{f.relative_to(pdir).as_posix()} {sha256(f.read_bytes())}\n".encode())
    settings = {"size": cfg.size or default_size(cfg.env), "seed": cfg.seed,
                "num_envs": cfg.num_envs}  # fmt: skip
    if dataset == "cloned":
        settings["clone_steps"] = cfg.clone_steps
    return {
        "code": dict(RECIPE_CODE),
        "policies": h.hexdigest(),
        "packages": {p: importlib.metadata.version(p) for p in RECIPE_PACKAGES},
        "settings": settings,
    }


def recipe_change(old: dict | None, new: dict) -> str:
    """What of the code, the policy files and the libraries differs between two ``recipe``
    records, in words ("" when nothing does; the settings are the dataset's own)."""
    if not old:
        return "it predates recipe records"
    changed = [f"{m}.py" for m, h in new["code"].items() if old.get("code", {}).get(m) != h]
    if old.get("policies") != new["policies"]:
        changed.append("the policy files")
    was = old.get("packages", {})
    changed += [f"{k} {was.get(k)} -> {v}" for k, v in new["packages"].items() if was.get(k) != v]
    return ", ".join(changed)


def stale(cfg: CollectConfig) -> tuple[str, CollectConfig]:
    """Why the dataset ``cfg`` names must be built again ("" when it need not), and the
    settings to build it with: those it was built with (its recipe's seed, ``num_envs``,
    ``clone_steps``), so that the rebuild is the same recipe under the current code. "" when
    the dataset is not on disk (building it is the caller's first step anyway), when
    ``collect.py`` did not write it (no ``stats.json``: a dataset of the user's own under our
    id is used as it is), or when its recipe is this code's."""
    size = cfg.size or default_size(cfg.env)
    stats = Path(cfg.data_dir) / data.local_id(cfg.env, cfg.dataset, size) / "stats.json"
    if not stats.is_file():
        return "", cfg
    old = json.loads(stats.read_text()).get("recipe")
    kept = {k: v for k, v in (old or {}).get("settings", {}).items() if k != "size"}
    cfg = dataclasses.replace(cfg, **kept)
    return recipe_change(old, recipe(cfg, cfg.dataset)), cfg


def write_datasets(cfg: CollectConfig, parts: dict, algorithm: str) -> dict:
    """Each dataset as a local Minari dataset plus its ``stats.json``; prints the table.
    ``parts`` maps a dataset name to its episodes, or to a function making them: each dataset
    is then written as soon as it is rolled out (a later one failing keeps the earlier)."""
    command = "python " + " ".join(sys.argv)
    report = {}
    for d, eps in parts.items():
        eps = eps() if callable(eps) else eps
        report[d] = {**dataset_report(cfg.env, eps, command), "recipe": recipe(cfg, d)}
        path = data.write_minari(  # the data and its stats.json appear together, or neither
            data.local_id(cfg.env, d, cfg.size),
            eps,
            cfg.data_dir,
            files={"stats.json": json.dumps(report[d], indent=1)},
            algorithm_name=algorithm,
            description=f"I-TAP {cfg.env} {d}: {command}",
        )
        print(f"wrote {path}")
    print(markdown_report(cfg.env, report))
    return report


def dataset_report(name: str, episodes: list[data.Episode], command: str) -> dict:
    """Per regime: episodes, transitions, and the normalized return of the whole episodes
    (an episode cut short by ``--size`` would understate its policy's return); and
    ``score_horizon_*``, the return of their first ``max_steps`` steps only: what the data's
    behaviour scores in an evaluation episode, the number an agent is compared with. The two
    differ only where the data holds episodes longer than the env's horizon (door's human
    demonstrations run 222-299 steps, its evaluation 200)."""
    out = {"command": command, "regimes": {}}
    T = envs.get_spec(name).max_steps
    for r in sorted({ep.regime for ep in episodes}):
        eps = [ep for ep in episodes if ep.regime == r]
        whole = [ep for ep in eps if ep.terminations[-1] or len(ep) == T] or eps
        if name in envs.ADROIT:  # whole episodes, of the env's horizon or a demo's own length
            whole = eps
        score = envs.normalized_score(name, [ep.rewards.sum() for ep in whole])
        horizon = envs.normalized_score(name, [ep.rewards[:T].sum() for ep in whole])
        out["regimes"][str(r)] = {
            "episodes": len(eps),
            "transitions": int(sum(len(ep) for ep in eps)),
            "score_mean": float(score.mean()),
            "score_std": float(score.std()),
            "score_horizon_mean": float(horizon.mean()),
            "score_horizon_std": float(horizon.std()),
            "success": float(np.mean([ep.success for ep in eps])),  # NaN: not recorded
        }
    return out


def markdown_report(name: str, report: dict) -> str:
    T = envs.get_spec(name).max_steps
    lines = [
        "| dataset | regime | episodes | transitions | normalized return | its first "
        f"{T} steps (the evaluation's horizon) | success |",
        "|---|---|---|---|---|---|---|",
    ]
    for d, rep in report.items():
        for r, s in rep["regimes"].items():
            success = "—" if np.isnan(s["success"]) else f"{s['success']:.2f}"
            lines.append(
                f"| {name}-{d} | {r} | {s['episodes']} | {s['transitions']} | "
                f"{s['score_mean']:.1f} ± {s['score_std']:.1f} | "
                f"{s['score_horizon_mean']:.1f} ± {s['score_horizon_std']:.1f} | {success} |"
            )
    return "\n".join(lines)


def dataset_stats(env: str, dataset: str, size: int, data_dir: str) -> dict | None:
    """A dataset's ``stats.json`` (``dataset_report``), None when the dataset is not on disk.
    One written before a field of the report existed is recomputed from the episodes and
    rewritten, so a reader never sees a report older than this code."""
    path = Path(data_dir) / data.local_id(env, dataset, size) / "stats.json"
    if not path.is_file():
        return None
    report = json.loads(path.read_text())
    if any("score_horizon_mean" not in r for r in report["regimes"].values()):
        episodes = data.load_dataset(dataset, env, data_dir, size)
        new = dataset_report(env, episodes, report.get("command", ""))
        for r, row in report["regimes"].items():  # what the file knew stays (success flags)
            report["regimes"][r] = {**new["regimes"][r], **row}
        data.atomic_write_text(path, json.dumps(report, indent=1))
    return report


def main(cfg: CollectConfig) -> None:
    torch.set_num_threads(1)
    t0 = time.time()
    if cfg.retrain:
        train_policies(cfg)
        print(f"trained {cfg.env} behavior policies in {(time.time() - t0) / 60:.1f} min")
    build_datasets(cfg)
    print(f"done in {(time.time() - t0) / 60:.1f} min")


if __name__ == "__main__":
    try:
        main(tyro.cli(CollectConfig))
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
