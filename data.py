"""Offline datasets, macro tokens and training chunks.

Paper: Sec. 2 "Temporal Abstraction via Macro-Actions", "Trajectory Representation";
Sec. 3.1 "Tokens and masking".

* One episode-based dataset type and validating loaders: local Minari datasets, D4RL-layout
  HDF5 files and 1R2R pickles.
* ``returns_to_go``: ``G_t = sum_{i>=t} gamma^(i-t) r_i`` to the episode end (no bootstrap at
  truncations); ``macro_returns``: ``G^(L)_t = sum_{i<L} gamma^i r_{t+i}``.
* A macro token at primitive time t is ``x_t = [G_t, G^(L)_t, o_t, m_t]`` with
  ``m_t = (a_t, ..., a_{t+L-1})``, feature size ``F = 2 + obs_dim + L * act_dim``. Tokens may
  start at any primitive offset. Past the episode end a token is ``[0, 0, o_T, 0]`` (final
  observation, zero actions, zero returns); before the episode start it is a left pad.
* With ``absorbing`` (DESIGN.md "Terminations are absorbing"; ``train.py --absorbing``), after
  a termination (a fall) the token past the end is a real training target, the absorbing
  token with ``G = G^(L) = 0``; otherwise, and always after a truncation (a time limit), it is
  padding, excluded from the losses.
* ``ChunkSampler``: chunks of ``T = c + 2`` tokens (c context, current, next) at times
  ``t + (j - c) L``, normalized, with the pad and loss masks.

Shapes: ``B`` batch, ``T = c + 2`` tokens per chunk, ``F`` token features, ``L`` macro length.
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import pickle
import shutil
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

G_IDX, GL_IDX, OBS_START = 0, 1, 2  # token layout: [G, G^(L), o, m] (TokenLayout)


@dataclass(frozen=True)
class TokenLayout:
    """Where the fields of a macro token ``x = [G, G^(L), o, m]`` sit (Sec. 2), the one
    builder and reader of tokens: training chunks (``TokenTable``), the agent's context
    (``evaluate.context_tokens``), the decoder's outputs (``RQVAE.fields``) and the benches.
    ``build`` makes numpy tokens, ``fields`` reads numpy arrays and torch tensors alike;
    leading shapes are free (``...``)."""

    obs_dim: int
    act_dim: int
    L: int

    G = G_IDX
    GL = GL_IDX

    @property
    def obs(self) -> slice:
        return slice(OBS_START, OBS_START + self.obs_dim)

    @property
    def seen(self) -> slice:
        """``[G^(L), o]``: the fields of a token that the agent knows of a past token beside
        its codes (with its L per-step rewards, ``seen_features``: the prior's optional
        inputs, ``prior.PriorConfig.context_returns`` / ``context_obs`` / ``context_rewards``)."""
        return slice(GL_IDX, OBS_START + self.obs_dim)

    @property
    def act(self) -> slice:
        """The macro-action ``m``: L actions, flattened."""
        return slice(OBS_START + self.obs_dim, self.size)

    @property
    def size(self) -> int:
        """F = 2 + obs_dim + L * act_dim."""
        return OBS_START + self.obs_dim + self.L * self.act_dim

    def build(self, G, GL, obs, act) -> np.ndarray:
        """Tokens ``(..., F)`` float32 from G, G^(L) ``(...)`` (or scalars), obs ``(...,
        obs_dim)`` and the L actions ``(..., L, act_dim)`` or flattened ``(..., L *
        act_dim)``, numpy arrays."""
        out = np.empty((*np.shape(obs)[:-1], self.size), np.float32)
        out[..., self.G] = G
        out[..., self.GL] = GL
        out[..., self.obs] = obs
        out[..., self.act] = act.reshape(*act.shape[: len(out.shape) - 1], -1)
        return out

    def fields(self, x) -> dict:
        """Tokens ``(..., F)`` -> G, GL ``(...)``, obs ``(..., obs_dim)``, actions
        ``(..., L, act_dim)`` (views)."""
        return {
            "G": x[..., self.G],
            "GL": x[..., self.GL],
            "obs": x[..., self.obs],
            "actions": x[..., self.act].reshape(*x.shape[:-1], self.L, self.act_dim),
        }


def seen_features(layout: TokenLayout, tokens, rewards, step_obs):
    """What the agent saw of tokens beside their codes, ``seen = [G^(L), o, r_1..r_L,
    o_2..o_L]`` ``(..., 1 + obs_dim + L + (L-1) obs_dim)`` (``seen_width``): tokens ``(...,
    F)``, their per-step rewards ``(..., L)`` and the L - 1 observations after each token's
    first ``(..., L-1, obs_dim)``, all in env units, numpy arrays or torch tensors. The
    prefixes ``[G^(L), o]`` and ``[G^(L), o, r]`` are the layouts of priors and planner
    models that read less (``mcts.seen_of_stack``)."""
    later = step_obs.reshape(*step_obs.shape[:-2], -1)
    parts = [tokens[..., layout.seen], rewards, later]
    if isinstance(tokens, torch.Tensor):
        return torch.cat([x.to(tokens.dtype) for x in parts], -1)
    return np.concatenate(parts, -1).astype(tokens.dtype)


def seen_slices(obs_dim: int, L: int) -> dict:
    """Where ``seen_features`` puts each field on its last axis, the one home of its layout:
    ``GL`` (1), ``obs`` (obs_dim), ``rewards`` (L) and ``later`` ((L - 1) obs_dim, the later
    observations flattened) -> slices."""
    o, r = 1 + obs_dim, 1 + obs_dim + L
    return {"GL": slice(0, 1), "obs": slice(1, o), "rewards": slice(o, r),
            "later": slice(r, r + (L - 1) * obs_dim)}  # fmt: skip


def seen_width(obs_dim: int, L: int) -> int:
    """The features of ``seen_features``: ``1 + obs_dim + L + (L - 1) obs_dim``."""
    return seen_slices(obs_dim, L)["later"].stop


def spread_return(GL, L: int, gamma: float):
    """The L equal per-step rewards whose discounted sum is ``GL``: ``(...)`` -> ``(..., L)``
    (where only a token's G^(L) is known, e.g. a stack the planner appended to a context)."""
    r = GL[..., None] / sum(gamma**i for i in range(L))
    return r.expand(*GL.shape, L) if isinstance(GL, torch.Tensor) else np.repeat(r, L, -1)


def between(start: torch.Tensor, end: torch.Tensor, L: int) -> torch.Tensor:
    """The L - 1 observations linearly between a token's first observation ``start`` and
    the next token's ``end`` (both ``(..., obs_dim)``) -> ``(..., L-1, obs_dim)``: where a
    token's later observations are unknown (a stack the planner appended, a context the
    decoder reconstructed)."""
    w = torch.arange(1, L, dtype=start.dtype, device=start.device).unsqueeze(-1) / L
    return start.unsqueeze(-2) + w * (end - start).unsqueeze(-2)


# --------------------------------------------------------------------------- dataset type


@dataclass
class Episode:
    """One episode. ``observations`` has one row more than the others (the final one)."""

    observations: np.ndarray  # (T+1, obs_dim)
    actions: np.ndarray  # (T, act_dim)
    rewards: np.ndarray  # (T,)
    terminations: np.ndarray  # (T,) bool
    truncations: np.ndarray  # (T,) bool
    regime: float = float("nan")
    """The hidden force regime the episode was collected in (NaN when unknown)."""
    success: float = float("nan")
    """Adroit: 1.0 if the task was solved during the episode (NaN when unknown)."""

    def __len__(self) -> int:
        return len(self.rewards)


def validate(episodes: list[Episode], source: str) -> list[Episode]:
    """Check what a loader read; one clear error naming the source and the problem."""
    if not episodes:
        raise ValueError(f"{source}: the dataset has no episodes")
    obs_dim, act_dim = episodes[0].observations.shape[-1], episodes[0].actions.shape[-1]
    for i, ep in enumerate(episodes):
        T = len(ep.rewards)
        where = f"{source}: episode {i}"
        if T == 0:
            raise ValueError(f"{where} is empty")
        for key, arr, shape in (
            ("observations", ep.observations, (T + 1, obs_dim)),
            ("actions", ep.actions, (T, act_dim)),
            ("terminations", ep.terminations, (T,)),
            ("truncations", ep.truncations, (T,)),
        ):
            if arr.shape != shape:
                raise ValueError(f"{where}: '{key}' has shape {arr.shape}, expected {shape}")
        for key in ("observations", "actions", "rewards"):
            if not np.isfinite(getattr(ep, key)).all():
                raise ValueError(f"{where}: '{key}' contains NaN or inf")
        if T >= 2 and (ep.observations[1:] == ep.observations[:-1]).all(axis=-1).any():
            # An env never returns the same state twice in a row; rows that repeat are
            # what storing views of a reused observation buffer produces.
            raise ValueError(f"{where}: consecutive observations are identical (stale buffer?)")
    return episodes


def dataset_stats(episodes: list[Episode]) -> dict:
    return {
        "episodes": len(episodes),
        "transitions": int(sum(len(ep) for ep in episodes)),
        "obs_dim": int(episodes[0].observations.shape[-1]),
        "act_dim": int(episodes[0].actions.shape[-1]),
    }


def split_episodes(episodes: list[Episode], val_frac: float, seed: int):
    """-> (train, val) by whole episodes, seeded; val keeps at least one episode."""
    order = np.random.default_rng(seed).permutation(len(episodes))
    n_val = max(1, int(round(val_frac * len(episodes)))) if len(episodes) > 1 else 0
    val = [episodes[i] for i in order[:n_val]]
    train = [episodes[i] for i in order[n_val:]]
    return train, val


# --------------------------------------------------------------------------- loaders


def _require(d, keys, source):
    for k in keys:
        if k not in d:
            raise ValueError(f"{source}: missing key '{k}' (found {sorted(d.keys())})")


def split_flat(flat: dict, source: str, dones: np.ndarray) -> list[Episode]:
    """Cut flat D4RL-style arrays into episodes at ``dones`` (episode ends after step i)."""
    n = len(flat["rewards"])
    for k in ("observations", "actions", "next_observations", "terminals"):
        if k in flat and len(flat[k]) != n:
            raise ValueError(f"{source}: '{k}' has {len(flat[k])} rows but 'rewards' has {n}")
    if n == 0:
        raise ValueError(f"{source}: the dataset has no transitions")
    for k in ("observations", "actions", "rewards", "next_observations"):
        if k in flat and not np.isfinite(flat[k]).all():
            raise ValueError(f"{source}: '{k}' contains NaN or inf")
    ends = np.flatnonzero(dones)
    if len(ends) == 0 or ends[-1] != n - 1:
        ends = np.append(ends, n - 1)
    regimes = flat.get("regimes")
    episodes, start = [], 0
    for end in ends:
        sl = slice(start, end + 1)
        obs = flat["observations"][sl]
        if "next_observations" in flat:
            obs = np.concatenate([obs, flat["next_observations"][end : end + 1]])
        elif end - start >= 1:
            # NOTE(deviation): without next_observations the last observation of an episode is
            # unknown, so the last transition is dropped.
            sl = slice(start, end)
        else:
            start = end + 1
            continue
        T = sl.stop - sl.start
        term = flat["terminals"][sl].astype(bool)
        trunc = np.zeros(T, dtype=bool)
        trunc[-1] = not term[-1]
        episodes.append(
            Episode(
                np.asarray(obs[: T + 1], np.float32),
                np.asarray(flat["actions"][sl], np.float32),
                np.asarray(flat["rewards"][sl], np.float32).reshape(-1),
                term,
                trunc,
                float(regimes[start]) if regimes is not None else float("nan"),
            )
        )
        start = end + 1
    return validate(episodes, source)


def load_hdf5(path: str | Path) -> list[Episode]:
    """A D4RL-layout HDF5 file: observations, actions, rewards, terminals, timeouts."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"dataset file {path} does not exist")
    try:
        with h5py.File(path, "r") as f:
            flat = {k: f[k][()] for k in f.keys() if isinstance(f[k], h5py.Dataset)}
            if "infos" in f and "regime" in f["infos"]:
                flat["regimes"] = f["infos/regime"][()]
    except OSError as e:
        raise ValueError(f"{path}: not a readable HDF5 file ({e}); is it truncated?") from None
    _require(flat, ("observations", "actions", "rewards", "terminals", "timeouts"), str(path))
    dones = flat["terminals"].astype(bool) | flat["timeouts"].astype(bool)
    return split_flat(flat, str(path), dones)


def write_hdf5(episodes: list[Episode], path: str | Path) -> Path:
    """Episodes as one D4RL-layout HDF5 file (``observations``, ``next_observations``,
    ``actions``, ``rewards``, ``terminals``, ``timeouts``), written atomically."""
    import h5py

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        f["observations"] = np.concatenate([e.observations[:-1] for e in episodes])
        f["next_observations"] = np.concatenate([e.observations[1:] for e in episodes])
        f["actions"] = np.concatenate([e.actions for e in episodes])
        f["rewards"] = np.concatenate([e.rewards for e in episodes])
        f["terminals"] = np.concatenate([e.terminations for e in episodes])
        f["timeouts"] = np.concatenate([e.truncations for e in episodes])
    os.replace(tmp, path)
    return path


def load_pickle(path: str | Path) -> list[Episode]:
    """A 1R2R pickle: a dict of observations, actions, next_observations, rewards, terminals.

    There are no timeouts: an episode ends where ``next_observations[i] != observations[i+1]``
    or at a terminal (DESIGN.md).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"dataset file {path} does not exist")
    try:
        with open(path, "rb") as f:
            flat = pickle.load(f)
    except (pickle.UnpicklingError, EOFError, ValueError) as e:
        raise ValueError(f"{path}: not a readable pickle ({e}); is it truncated?") from None
    if not isinstance(flat, dict):
        raise ValueError(f"{path}: expected a dict of arrays, got {type(flat).__name__}")
    keys = ("observations", "actions", "next_observations", "rewards", "terminals")
    _require(flat, keys, str(path))
    flat = {k: np.asarray(v) for k, v in flat.items()}
    if len(flat["observations"]) != len(flat["next_observations"]):
        raise ValueError(f"{path}: 'next_observations' and 'observations' lengths differ")
    jump = np.zeros(len(flat["rewards"]), dtype=bool)
    jump[:-1] = np.any(flat["next_observations"][:-1] != flat["observations"][1:], axis=-1)
    return split_flat(flat, str(path), jump | flat["terminals"].astype(bool))


def minari_path(dataset_id: str, data_dir: str | Path) -> Path:
    return Path(data_dir) / dataset_id


def load_minari(dataset_id: str, data_dir: str | Path) -> list[Episode]:
    """A local Minari dataset ``data_dir/<dataset_id>/data`` (no download ever)."""
    import minari

    root = minari_path(dataset_id, data_dir) / "data"
    if not (root / "main_data.hdf5").is_file():
        raise FileNotFoundError(
            f"no local Minari dataset {dataset_id!r} under {data_dir} (looked for {root}); "
            "build ours with `python collect.py --env ENV --dataset NAME`, or copy a Minari "
            "dataset folder there"
        )
    try:
        ds = minari.MinariDataset(root)
        episodes = []
        for ep in ds.iterate_episodes():
            regime = ep.infos.get("regime") if isinstance(ep.infos, dict) else None
            episodes.append(
                Episode(
                    np.asarray(ep.observations, np.float32),
                    np.asarray(ep.actions, np.float32),
                    np.asarray(ep.rewards, np.float32).reshape(-1),
                    np.asarray(ep.terminations, bool),
                    np.asarray(ep.truncations, bool),
                    float(regime[0]) if regime is not None else float("nan"),
                )
            )
    except (OSError, KeyError) as e:
        raise ValueError(
            f"{root}: cannot read the Minari dataset ({e}); is it truncated?"
        ) from None
    return validate(episodes, str(root))


def write_minari(
    dataset_id: str, episodes: list[Episode], data_dir: str | Path, files=None, **meta
) -> Path:
    """Write episodes as a local Minari dataset, atomically (temp folder, then rename);
    ``files``: name -> text of extra files (``stats.json``) that enter the folder with it."""
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    validate(episodes, dataset_id)
    obs_dim, act_dim = episodes[0].observations.shape[-1], episodes[0].actions.shape[-1]
    final = minari_path(dataset_id, data_dir)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=final.parent)).resolve()
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(tmp)
    try:
        buffers = [
            EpisodeBuffer(
                id=i,
                observations=ep.observations,
                actions=ep.actions,
                rewards=ep.rewards,
                terminations=ep.terminations,
                truncations=ep.truncations,
                infos={"regime": np.full(len(ep) + 1, ep.regime)},
            )
            for i, ep in enumerate(episodes)
        ]
        with warnings.catch_warnings():  # Minari nags about author / permalink metadata
            warnings.simplefilter("ignore", UserWarning)
            minari.create_dataset_from_buffers(
                dataset_id,
                buffers,
                observation_space=gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
                action_space=gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32),
                **meta,
            )
        for name, text in (files or {}).items():
            (tmp / dataset_id / name).write_text(text)
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp / dataset_id, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old
    return final


DEFAULT_SIZE = 1_000_000  # transitions per pooled dataset of ours (D4RL's scale)


def size_tag(size: int) -> str:
    """1_000_000 -> ``1M``, 100_000 -> ``100k``, 12345 -> ``12345``."""
    for unit, tag in ((1_000_000, "M"), (1000, "k")):
        if size % unit == 0:
            return f"{size // unit}{tag}"
    return str(size)


def local_id(env: str, dataset: str, size: int = DEFAULT_SIZE) -> str:
    """Id of the datasets ``collect.py`` writes, e.g. ``itap/hopper/medium-1M-v0``."""
    return f"itap/{env}/{dataset}-{size_tag(size)}-v0"


def load_dataset(
    dataset: str, env: str, data_dir: str | Path = "data", size: int = DEFAULT_SIZE
) -> list[Episode]:
    """``medium`` etc. (ours, of ``size`` transitions), a Minari id under ``data_dir``, or a
    ``.hdf5``/``.pkl`` path.

    Read on a thread of its own: glibc's malloc gives a new thread an arena of its own, so the
    tens of thousands of freed blocks a reader leaves between the episodes' arrays stay out of
    the main thread's heap. There they made every later allocation search long free lists:
    after a load on the main thread the planner decided 15-45 % slower (docs/benchmarks.md,
    "A dataset load slowed every later allocation")."""
    with concurrent.futures.ThreadPoolExecutor(1) as reader:
        return reader.submit(read_dataset, dataset, env, data_dir, size).result()


def read_dataset(dataset: str, env: str, data_dir: str | Path, size: int) -> list[Episode]:
    """``load_dataset`` on the calling thread."""
    suffix = Path(dataset).suffix.lower()
    if suffix in (".hdf5", ".h5"):
        return load_hdf5(dataset)
    if suffix in (".pkl", ".pickle"):
        return load_pickle(dataset)
    if "/" not in dataset:
        dataset = local_id(env, dataset, size)
    return load_minari(dataset, data_dir)


# --------------------------------------------------------------------------- returns, tokens


def returns_to_go(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """``G_t = sum_{i=t}^{T-1} gamma^(i-t) r_i``: (T,) -> (T+1,), with ``G_T = 0``."""
    G = np.zeros(len(rewards) + 1, dtype=np.float64)
    for t in range(len(rewards) - 1, -1, -1):
        G[t] = rewards[t] + gamma * G[t + 1]
    return G


def macro_returns(rewards: np.ndarray, gamma: float, L: int) -> np.ndarray:
    """``G^(L)_t = sum_{i<L} gamma^i r_{t+i}`` (zero past the end): (T,) -> (T+1,)."""
    r = np.concatenate([rewards.astype(np.float64), np.zeros(L)])
    GL = np.zeros(len(rewards) + 1, dtype=np.float64)
    for i in range(L):
        GL += gamma**i * r[i : i + len(GL)]
    return GL


class TokenTable:
    """All episodes flattened so that any token of any episode is one numpy gather.

    Per episode e of length T_e it stores T_e + 1 rows of (G, G^(L), o) and T_e + L rows of
    actions and of rewards (the last L zero), so a token at time t >= T_e is ``[0, 0, o_T, 0]``
    with zero rewards: the absorbing token when the episode terminated (and ``absorbing``),
    end padding when it was truncated.
    """

    def __init__(self, episodes: list[Episode], L: int, gamma: float, absorbing: bool = False):
        self.L = L
        self.obs_dim = episodes[0].observations.shape[-1]
        self.act_dim = episodes[0].actions.shape[-1]
        self.lengths = np.array([len(ep) for ep in episodes])
        self.row0 = np.concatenate([[0], np.cumsum(self.lengths + 1)[:-1]])
        self.act0 = np.concatenate([[0], np.cumsum(self.lengths + L)[:-1]])
        self.G = np.concatenate([returns_to_go(ep.rewards, gamma) for ep in episodes])
        self.GL = np.concatenate([macro_returns(ep.rewards, gamma, L) for ep in episodes])
        self.obs = np.concatenate([ep.observations for ep in episodes]).astype(np.float32)
        zeros = np.zeros((L, self.act_dim), np.float32)
        self.act = np.concatenate([np.concatenate([ep.actions, zeros]) for ep in episodes])
        self.rew = np.concatenate([np.r_[ep.rewards, np.zeros(L)] for ep in episodes])
        self.regime = np.array([ep.regime for ep in episodes])
        self.absorbing = np.array([absorbing and bool(ep.terminations[-1]) for ep in episodes])
        self.layout = TokenLayout(self.obs_dim, self.act_dim, L)

    def token_rows(self) -> np.ndarray:
        """``(rows,)`` bool: the rows of (G, G^(L), o) that start a real token (every row but
        each episode's final observation)."""
        ok = np.ones(len(self.G), bool)
        ok[self.row0 + self.lengths] = False
        return ok

    def step_rows(self) -> np.ndarray:
        """``(steps,)`` the rows of the action and reward tables that hold a real step (not
        the L zero rows after each episode)."""
        return np.concatenate([a0 + np.arange(n) for a0, n in zip(self.act0, self.lengths)])

    def tokens(self, ep: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tokens at episode ``ep`` and primitive time ``t`` (same shape S, t may be < 0 or
        past the end) -> (tokens ``(*S, F)`` in env units, real ``(*S,)`` bool).

        ``real`` is False for left pads (t < 0, all-zero token) and for end padding (t >= T_e
        of a truncated episode); the absorbing tokens after a termination are real.
        """
        T_e = self.lengths[ep]
        tc = np.clip(t, 0, T_e)
        row = self.row0[ep] + tc
        a_idx = self.act0[ep][..., None] + tc[..., None] + np.arange(self.L)
        out = self.layout.build(self.G[row], self.GL[row], self.obs[row], self.act[a_idx])
        out[t < 0] = 0.0
        return out, (t >= 0) & ((t < T_e) | self.absorbing[ep])

    def rewards(self, ep: np.ndarray, t: np.ndarray) -> np.ndarray:
        """The L per-step rewards ``(*S, L)`` float32 of the tokens ``tokens(ep, t)`` (env
        units; zero past the end and at left pads)."""
        tc = np.clip(t, 0, self.lengths[ep])
        r = self.rew[self.act0[ep][..., None] + tc[..., None] + np.arange(self.L)]
        return np.where((t < 0)[..., None], 0.0, r).astype(np.float32)

    def step_obs(self, ep: np.ndarray, t: np.ndarray) -> np.ndarray:
        """The L - 1 observations after the first of the tokens ``tokens(ep, t)``, at t + 1
        .. t + L - 1 ``(*S, L-1, obs_dim)`` float32 (env units; the final observation
        repeated past the end, zero at left pads)."""
        T_e = self.lengths[ep][..., None]
        tc = np.clip(t[..., None] + np.arange(1, self.L), 0, T_e)
        o = self.obs[self.row0[ep][..., None] + tc]
        return np.where((t < 0)[..., None, None], 0.0, o).astype(np.float32)


# --------------------------------------------------------------------------- normalizer


class Normalizer:
    """Per-feature mean/std of tokens; saved into and restored from checkpoints.

    Every field of a token (G, G^(L), each observation dim, each action dim tiled over the L
    steps) is standardized; decoding un-normalizes with the same statistics, so the planner
    adds ``G^(L)`` and ``G`` in env units (DESIGN.md "Units").
    """

    def __init__(self, mean: np.ndarray, std: np.ndarray):
        self.mean = np.asarray(mean, np.float32)
        self.std = np.asarray(std, np.float32)

    @classmethod
    def fit(cls, table: TokenTable) -> Normalizer:
        row_ok = table.token_rows()
        act_rows = table.act[table.step_rows()]
        mean = np.concatenate(
            [
                [table.G[row_ok].mean(), table.GL[row_ok].mean()],
                table.obs[row_ok].mean(0),
                np.tile(act_rows.mean(0), table.L),
            ]
        )
        std = np.concatenate(
            [
                [table.G[row_ok].std(), table.GL[row_ok].std()],
                table.obs[row_ok].std(0),
                np.tile(act_rows.std(0), table.L),
            ]
        )
        return cls(mean, np.maximum(std, 1e-3))

    def normalize(self, x):
        if isinstance(x, torch.Tensor):
            return (x - x.new_tensor(self.mean)) / x.new_tensor(self.std)
        return (x - self.mean) / self.std

    def unnormalize(self, x, start: int = 0, stop: int | None = None):
        """Un-normalize fields ``start:stop`` of the token layout (all by default)."""
        sl = slice(start, stop)
        if isinstance(x, torch.Tensor):
            return x * x.new_tensor(self.std[sl]) + x.new_tensor(self.mean[sl])
        return x * self.std[sl] + self.mean[sl]

    def state_dict(self) -> dict:
        return {"mean": torch.from_numpy(self.mean), "std": torch.from_numpy(self.std)}

    @classmethod
    def from_state_dict(cls, state: dict) -> Normalizer:
        return cls(state["mean"].numpy(), state["std"].numpy())


def mask_returns(tokens: torch.Tensor, context_len: int) -> torch.Tensor:
    """Sec. 3.1 masking of encoder inputs ``(B, T', F)``: G zeroed at every position, G^(L)
    zeroed from position ``context_len`` on (the current and next tokens of a full chunk).
    Indexing by position, not "the last two", keeps a causal prefix (the context alone, at
    test time) masked exactly as inside a full chunk. Applied to normalized tokens."""
    x = tokens.clone()
    x[..., G_IDX] = 0.0
    x[..., context_len:, GL_IDX] = 0.0
    return x


# --------------------------------------------------------------------------- chunks


@dataclass
class Chunk:
    tokens: torch.Tensor  # (B, T, F) normalized, unmasked (the reconstruction target)
    pad: torch.Tensor  # (B, T) bool: left pad before the episode start
    valid: torch.Tensor  # (B, T) bool: a real token (loss mask)
    regime: torch.Tensor  # (B,) the episode's regime (for analysis only)
    rewards: torch.Tensor  # (B, T, L) each token's per-step rewards, env units, zero at pads
    step_obs: torch.Tensor  # (B, T, L-1, obs_dim) each token's later observations, env units


class ChunkSampler:
    """Random chunks ``(x_{t-cL}, ..., x_{t-L}, x_t, x_{t+L})`` of ``T = c + 2`` tokens.

    The current token's time ``t`` is uniform over all primitive steps of all episodes (so
    tokens start at any offset, not only multiples of L) and, for terminated episodes, the
    absorbing step ``t = T_e`` too, so the models also learn that the end is followed by the
    end; context before the episode start is left-padded, and a next token past the end is
    the absorbing token (termination) or end padding (truncation).
    """

    def __init__(
        self,
        episodes: list[Episode],
        L: int,
        c: int,
        gamma: float,
        normalizer: Normalizer | None = None,
        absorbing: bool = False,
    ):
        self.table = TokenTable(episodes, L, gamma, absorbing)
        self.c, self.L = c, L
        self.normalizer = normalizer or Normalizer.fit(self.table)
        steps = self.table.lengths + self.table.absorbing  # + the absorbing step t = T_e
        self.ep_of_step = np.repeat(np.arange(len(steps)), steps)
        self.t_of_step = np.concatenate([np.arange(n) for n in steps])

    def __len__(self) -> int:
        return len(self.ep_of_step)

    def chunk_at(self, ep: np.ndarray, t: np.ndarray) -> Chunk:
        """Chunks whose current token is at (episode ``ep``, time ``t``), both ``(B,)``."""
        offsets = (np.arange(self.c + 2) - self.c) * self.L
        times = t[:, None] + offsets  # (B, T)
        eps = np.broadcast_to(ep[:, None], times.shape)
        tokens, real = self.table.tokens(eps, times)
        tokens = self.normalizer.normalize(tokens)
        pad = times < 0
        tokens[pad] = 0.0
        return Chunk(
            torch.from_numpy(tokens.astype(np.float32)),
            torch.from_numpy(pad),
            torch.from_numpy(real),
            torch.from_numpy(self.table.regime[ep].astype(np.float32)),
            torch.from_numpy(self.table.rewards(eps, times)),
            torch.from_numpy(self.table.step_obs(eps, times)),
        )

    def sample_index(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """Random chunk indices ``(B,)`` in ``[0, len(self))``, one per current step."""
        return rng.integers(0, len(self), batch_size)

    def chunk_of(self, idx: np.ndarray) -> Chunk:
        """The chunks of indices ``idx`` ``(B,)``."""
        return self.chunk_at(self.ep_of_step[idx], self.t_of_step[idx])

    def sample(self, batch_size: int, rng: np.random.Generator) -> Chunk:
        return self.chunk_of(self.sample_index(batch_size, rng))


# --------------------------------------------------------------------------- checkpoints


def atomic_save(obj, path: str | Path) -> None:
    """``torch.save`` to a temp file in the same folder, then rename: never half-written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to a temp file in the same folder, then rename: never half-written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_report(stem: str | Path, result: dict | list, text: str, quiet: bool = False) -> None:
    """A result (JSON-able) as ``<stem>.json`` and its table as ``<stem>.md``, both atomic."""
    stem = Path(stem)
    atomic_write_text(stem.with_name(stem.name + ".json"), json.dumps(result, indent=1))
    atomic_write_text(stem.with_name(stem.name + ".md"), text.rstrip("\n") + "\n")
    if not quiet:
        print(f"wrote {stem}.json, {stem.name}.md")


# --------------------------------------------------------------------------- settings

FLAG = "--{section}.{dashed} {value}"
"""How a stage setting reads on the command line (``check_settings``' default ``form``)."""


def check_settings(cfg, section: str, rules: dict, form: str = FLAG) -> None:
    """One clear error for the first setting of the config dataclass ``cfg`` whose rule
    fails, before any data is built or any model trained. ``rules``: field name -> (holds,
    what it must be). ``form`` names the setting as the user wrote it: ``FLAG``
    (``--planner.tree-depth -1``; a tuple as separate values, ``--prior.depth-weights 1.0
    2.0``) or e.g. ``"--compare {name}={value}"`` (a tuple as ``a/b``, its notation there)."""
    sep = "/" if "{name}=" in form else " "
    for name, (holds, need) in rules.items():
        if not holds:
            value = getattr(cfg, name)
            value = sep.join(map(str, value)) if isinstance(value, tuple) else value
            shown = form.format(section=section, name=name, dashed=name.replace("_", "-"),
                                value=value)  # fmt: skip
            raise ValueError(f"{shown}: must be {need}")
