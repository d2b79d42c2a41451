"""Offline datasets without internet: behavior policies and pooled stochastic datasets.

Paper: Sec. 4 "Experimental Setup" (D4RL-style medium / medium-replay / medium-expert data,
pooled across the perturbation regimes of Stochastic MuJoCo, App. "Domains").

Two steps:

1. ``python collect.py --env hopper --retrain`` trains one Stable-Baselines3 SAC policy on the
   training regimes at once (one env per regime, so each regime gets the same data) and keeps
   actor snapshots along training in ``policies/{env}/``. These small files are committed.
2. ``python collect.py --env hopper --dataset medium`` rolls out the committed snapshots in
   parallel (one batched policy call for all envs) and writes a local Minari dataset under
   ``data/``:
   * ``medium``: the snapshot whose return is closest to one third of the expert return;
   * ``medium-replay``: every snapshot up to the medium one, an equal share of steps each
     (the sequence of policies whose data the medium policy's replay buffer held);
   * ``medium-expert``: half ``medium``, half the best snapshot.

   Every pooled dataset holds ``--size`` transitions (default 1M, D4RL's scale), a third per
   regime; ``--size 100000`` makes a small one (its own dataset id, ``...-100k-v0``).

Shapes: ``R`` parallel envs, ``obs_dim``, ``act_dim``.
"""

from __future__ import annotations

import json
import os
import sys
import time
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
DATASETS = ("medium", "medium-replay", "medium-expert")


@dataclass
class CollectConfig:
    env: str = "hopper"
    """hopper | walker2d (the Stochastic MuJoCo tasks)."""
    dataset: str = "medium"
    """medium | medium-replay | medium-expert | all."""
    retrain: bool = False
    """Train new behavior policies with SAC (slow) instead of using the committed ones."""
    steps_per_regime: int = 120_000
    """SAC environment steps per training regime (--retrain)."""
    snapshot_every: int = 10_000
    """Keep an actor snapshot every this many steps per regime (--retrain)."""
    size: int = 1_000_000
    """Transitions per pooled dataset, split evenly over the regimes (D4RL: about 1M)."""
    num_envs: int = 32
    """Parallel envs during rollout."""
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
            if step % cfg.snapshot_every < 1:
                save_snapshot(self.model.actor, out / f"snapshot_{step:07d}.pt")
            return True

    save_snapshot(model.actor, out / f"snapshot_{0:07d}.pt")
    model.learn(cfg.steps_per_regime * len(regimes), callback=Snapshots(), progress_bar=True)
    score_snapshots(cfg)


def save_snapshot(sb3_actor: nn.Module, path: Path) -> None:
    keys = ("latent_pi.", "mu.", "log_std.")
    state = {
        k: v.detach().cpu().clone() for k, v in sb3_actor.state_dict().items() if k.startswith(keys)
    }
    data.atomic_save(state, path)


def rollout(
    name: str,
    actors: list[Actor],
    regimes,
    steps_per_actor: int | None,
    episodes: int | None,
    num_envs: int,
    seed: int,
    desc: str = "rollout",
) -> list[data.Episode]:
    """Roll out each actor on every regime, ``num_envs`` episodes at a time, one batched call.

    Per (actor, regime) it collects either ``episodes`` whole episodes or episodes until
    ``steps_per_actor`` transitions (the last episode is cut and marked truncated).
    """
    spec = envs.get_spec(name)
    episodes_out = []
    jobs = [(a, r) for a in range(len(actors)) for r in regimes]
    gen = torch.Generator().manual_seed(seed)
    ep_seed = seed * 1_000_003
    bar = tqdm(total=len(jobs), desc=desc, unit="job")
    for a, regime in jobs:
        batch = envs.EnvBatch(name, [regime] * num_envs)
        done_steps, done_eps = 0, 0
        while (episodes is None or done_eps < episodes) and (
            steps_per_actor is None or done_steps < steps_per_actor
        ):
            n = num_envs if episodes is None else min(num_envs, episodes - done_eps)
            seeds = range(ep_seed, ep_seed + num_envs)
            ep_seed += num_envs
            obs0 = batch.reset(seeds)
            T = spec.max_steps
            obs = np.zeros((T + 1, num_envs, spec.obs_dim))
            act = np.zeros((T, num_envs, spec.act_dim))
            rew = np.zeros((T, num_envs))
            term = np.zeros((T, num_envs), dtype=bool)
            length = np.full(num_envs, T)
            obs[0] = obs0
            for t in range(T):
                act[t] = actors[a].act(obs[t], gen)
                # EnvBatch.step returns a fresh array: no view of a reused buffer is stored.
                obs[t + 1], rew[t], term[t], trunc = batch.step(act[t])
                length[(term[t] | trunc) & (length == T)] = t + 1
                if batch.done.all():
                    break
            for i in range(n):
                L = int(length[i])
                if steps_per_actor is not None:
                    L = min(L, steps_per_actor - done_steps)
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
                episodes_out.append(ep)
                done_steps += L
                done_eps += 1
        batch.close()
        bar.update()
    bar.close()
    return episodes_out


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
    tmp = out / "snapshots.json.tmp"
    tmp.write_text(json.dumps(scores, indent=1))
    os.replace(tmp, out / "snapshots.json")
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


def build_datasets(cfg: CollectConfig) -> dict:
    """Roll out the committed snapshots and write the requested pooled datasets."""
    spec = envs.get_spec(cfg.env)
    if not spec.train_regimes or cfg.env in envs.ADROIT:
        raise ValueError(
            f"collect.py makes Stochastic MuJoCo data (hopper, walker2d), not {cfg.env}"
        )
    wanted = DATASETS if cfg.dataset == "all" else (cfg.dataset,)
    for d in wanted:
        if d not in DATASETS:
            raise ValueError(f"unknown dataset {d!r}; choose one of {', '.join(DATASETS)} or all")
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
        raise ValueError(f"--size {cfg.size} is too small: give at least 1000 transitions")
    regimes, n = spec.train_regimes, cfg.num_envs
    per_regime = cfg.size // len(regimes)

    def episodes_of(snapshot: str, steps: int, seed: int) -> list[data.Episode]:
        actor = load_actor(pdir / f"{snapshot}.pt")
        return rollout(cfg.env, [actor], regimes, steps, None, n, seed, snapshot)

    parts = {}
    if "medium" in wanted:
        parts["medium"] = episodes_of(medium, per_regime, cfg.seed)
    if "medium-expert" in wanted:
        half = per_regime // 2
        parts["medium-expert"] = episodes_of(medium, half, cfg.seed) + episodes_of(
            expert, per_regime - half, cfg.seed + 1
        )
    if "medium-replay" in wanted:
        # NOTE(deviation): D4RL's medium-replay is the SAC replay buffer itself. We keep only
        # actor snapshots (small enough to commit), so we roll out every snapshot up to the
        # medium one for an equal share of the steps (stochastic actions, like the online
        # data): the same sequence of policies, not the same transitions.
        upto = names[: names.index(medium) + 1]
        actors = [load_actor(pdir / f"{s}.pt") for s in upto]
        steps = max(1, per_regime // len(upto))
        parts["medium-replay"] = rollout(
            cfg.env, actors, regimes, steps, None, min(n, 8), cfg.seed + 2, "medium-replay"
        )
    command = "python " + " ".join(sys.argv)
    report = {}
    for d in wanted:
        eps = parts[d]
        path = data.write_minari(
            data.local_id(cfg.env, d, cfg.size),
            eps,
            cfg.data_dir,
            algorithm_name="SAC snapshots",
            description=f"I-TAP pooled {cfg.env} {d}, regimes {list(regimes)}: {command}",
        )
        report[d] = dataset_report(cfg.env, eps, command)
        (path / "stats.json").write_text(json.dumps(report[d], indent=1))
        print(f"wrote {path}")
    print(markdown_report(cfg.env, report))
    return report


def dataset_report(name: str, episodes: list[data.Episode], command: str) -> dict:
    """Per regime: episodes, transitions, and the normalized return of the whole episodes
    (an episode cut short by ``--size`` would understate its policy's return)."""
    out = {"command": command, "regimes": {}}
    T = envs.get_spec(name).max_steps
    for r in sorted({ep.regime for ep in episodes}):
        eps = [ep for ep in episodes if ep.regime == r]
        whole = [ep for ep in eps if ep.terminations[-1] or len(ep) == T] or eps
        score = envs.normalized_score(name, [ep.rewards.sum() for ep in whole])
        out["regimes"][str(r)] = {
            "episodes": len(eps),
            "transitions": int(sum(len(ep) for ep in eps)),
            "score_mean": float(score.mean()),
            "score_std": float(score.std()),
        }
    return out


def markdown_report(name: str, report: dict) -> str:
    lines = [
        "| dataset | regime | episodes | transitions | normalized return |",
        "|---|---|---|---|---|",
    ]
    for d, rep in report.items():
        for r, s in rep["regimes"].items():
            lines.append(
                f"| {name}-{d} | {r} | {s['episodes']} | {s['transitions']} | "
                f"{s['score_mean']:.1f} ± {s['score_std']:.1f} |"
            )
    return "\n".join(lines)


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
