"""One home for a run on disk: the configs and presets, ``config.json``, checkpoints, ``load_run``.

Paper: App. "Implementation Details" (Table "List of Hyper-parameters": the ``paper`` presets).

A run folder ``runs/{env}__{exp_name}__{seed}__{time}/`` holds

* ``config.json``: the ``TrainConfig`` it was trained with (``save_config`` / ``load_config``;
  a missing or unknown section is one clear error, never a ``KeyError``);
* ``rqvae.pt`` and ``prior.pt``: one self-describing checkpoint per stage (``save_stage`` /
  ``load_stage``: weights, optimizer, RNG streams, step, the normalizer, library versions),
  written atomically;
* ``eval/``: what ``evaluate.py`` wrote.

``train.py``, ``evaluate.py`` and ``bench/`` read runs only through this file. Sizes that come
from the data (``obs_dim``, ``act_dim``) or from one top-level flag (``--macro-len``,
``--context-len``, ``--gamma``, ``--rqvae.depth``, ``--rqvae.codebook-size``) are copied into
the stage configs by ``sync``; passing them to a stage directly is an error (``DERIVED``).
"""

from __future__ import annotations

import ctypes
import dataclasses
import json
import typing
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import tyro

import collect
import data
import envs
import mcts
import prior
import rqvae

# --------------------------------------------------------------------------- configs


@dataclass
class StageConfig:
    steps: int = 6000
    """Optimizer steps."""
    batch_size: int = 256
    lr: float = 3e-4
    """Peak learning rate (linear warm-up, cosine decay to 10 %)."""
    warmup: int = 200
    weight_decay: float = 0.01
    """AdamW decay of the linear layers' weight matrices (nothing else is decayed)."""
    grad_clip: float = 1.0
    ema: float = 0.0
    """Polyak averaging: decay of an exponential moving average of the weights, which
    evaluation uses (0 = the last weights; e.g. 0.999 averages about the last 1000 steps)."""


@dataclass
class EvalSettings:
    regimes: tuple[str, ...] = ()
    """Force regimes to evaluate; empty = the training regimes and the largest held-out one."""
    heldout: bool = False
    """Also evaluate every held-out regime."""
    episodes: int = 5
    """Episodes per regime (per seed)."""
    seed: int = 0
    max_steps: int = 0
    """Cut episodes at this many steps (0 = the env's horizon)."""
    replan_every: int = 0
    """Primitive steps executed per decision (0 = L, the whole macro-action)."""
    masked: bool = False
    """Mask the env's observations (App. "Adroit as a POMDP") for a run trained without the
    mask: what a model that never needed its history keeps when the goal is hidden."""


DERIVED = {
    "rqvae.obs-dim": "the dataset",
    "rqvae.act-dim": "the dataset",
    "rqvae.macro-len": "--macro-len",
    "rqvae.context-len": "--context-len",
    "prior.obs-dim": "the dataset",
    "prior.context-len": "--context-len",
    "prior.codebook-size": "--rqvae.codebook-size",
    "prior.depth": "--rqvae.depth",
    "prior.action-size": "--macro-len and the dataset",
    "planner.macro-len": "--macro-len",
    "planner.gamma": "--gamma",
}
"""Stage-config fields that one source sets for all stages (``sync``): not flags of their
own, so ``--help`` does not list them and passing one is an error that names the source."""


def without_derived(cls, section: str):
    """The stage config ``cls`` as the command line sees it: the same dataclass with its
    ``DERIVED`` fields hidden from tyro (the stage files stay free of tyro)."""
    hints = typing.get_type_hints(cls)
    hidden = [k.split(".")[1].replace("-", "_") for k in DERIVED if k.startswith(section + ".")]
    fields = [
        (f.name, tyro.conf.Suppress[hints[f.name]], dataclasses.field(default=f.default))
        for f in dataclasses.fields(cls)
        if f.name in hidden
    ]
    return dataclasses.make_dataclass(cls.__name__, fields, bases=(cls,))


RQVAEFlags = without_derived(rqvae.RQVAEConfig, "rqvae")
PriorFlags = without_derived(prior.PriorConfig, "prior")
PlannerFlags = without_derived(mcts.PlannerConfig, "planner")


@dataclass
class TrainConfig:
    env: str = "hopper"
    """hopper | walker2d | pen | door | hammer | relocate."""
    dataset: str = "medium"
    """medium | medium-replay | medium-expert (pooled MuJoCo), expert | cloned | human (Adroit;
    the default there is expert): built by collect.py if missing. Or a Minari id under
    --data-dir, or a path to a D4RL .hdf5 / 1R2R .pkl file."""
    data_size: int = data.DEFAULT_SIZE
    """Transitions of our dataset (collect.py --size): 1M pooled MuJoCo (D4RL's scale), 200k
    Adroit, or smaller."""
    preset: str = "cpu"
    """paper (the App. table, for a GPU) | cpu (2 cores, under an hour) | tiny (tests)."""
    exp_name: str = "itap"
    seed: int = 0
    seeds: int = 1
    """Train and evaluate this many seeds (seed, seed+1, ...) and aggregate (paper: 3)."""
    pomdp: bool = False
    """Mask the Adroit observations (App. "Adroit as a POMDP") in the data and the env."""
    macro_len: int = 3
    """L (paper: 3), for the RQ-VAE and the planner."""
    context_len: int = 6
    """c (paper: 6), for the RQ-VAE and the prior; changing it trains a new model."""
    gamma: float = 0.99
    """Discount of the returns in the tokens and of the planner's backup (paper: 0.99; the
    ``cpu`` preset on Hopper: ``MUJOCO_CPU_GAMMA``, per dataset)."""
    absorbing: bool = False
    """Terminations are absorbing: the token after a fall is a training target with zero
    return (DESIGN.md "Terminations are absorbing"). Off by default: on Hopper medium it
    scored lower than leaving that token unsupervised padding, like a truncation
    (docs/results.md)."""
    val_frac: float = 0.05
    """Episodes held out for validation losses."""
    data_dir: str = "data"
    run_dir: str = "runs"
    resume: str = ""
    """A run directory to continue from its last checkpoints."""
    device: str = "auto"
    """auto (cuda if available) | cpu | cuda."""
    threads: int = 0
    """torch CPU threads (0 = torch's default)."""
    bf16: bool = True
    """Train both stages under bf16 autocast (matmuls and attention in bf16; fp32 weights,
    optimizer, losses and code assignment); validation, stage 2's codes and planning stay
    fp32. Fast on a CPU with bf16 units (AMX / AVX512-BF16) and on GPUs (docs/benchmarks.md);
    the presets turn it on only there (``native_bf16``): a CPU without them emulates bf16,
    13-26x slower than fp32. Off in the tiny preset (width 32: the casts cost more)."""
    compile: bool = True
    """torch.compile each training step's losses (the same math, fused; seconds of
    compiling per stage; off under torchrun and in the tiny preset; docs/benchmarks.md)."""
    log_every: int = 50
    val_every: int = 500
    ckpt_every: int = 500
    skip_eval: bool = False
    """Only train; evaluate later with evaluate.py."""
    stop_after: int = 0
    """Stop a stage at this step with a resumable checkpoint (time-limited jobs; 0 = never);
    `--resume` then trains to the end."""
    rqvae: RQVAEFlags = field(default_factory=RQVAEFlags)
    prior: PriorFlags = field(default_factory=PriorFlags)
    planner: PlannerFlags = field(default_factory=PlannerFlags)
    stage1: StageConfig = field(default_factory=StageConfig)
    stage2: StageConfig = field(default_factory=StageConfig)
    eval: EvalSettings = field(default_factory=EvalSettings)


TRAIN_PRESETS = {
    # App. table: lr 1e-4, batch 512; the paper trains ~6 h on an RTX 5090 (steps not given).
    "paper": dict(stage1=dict(steps=100_000, batch_size=512, lr=1e-4, warmup=2000),
                  stage2=dict(steps=100_000, batch_size=512, lr=1e-4, warmup=2000)),
    # NOTE(deviation): 2 CPU cores allow a few thousand steps per stage, so the cpu preset
    # uses a higher learning rate (3e-4) and batch 256 instead of 1e-4 and 512. 6000 steps,
    # not 3000 (docs/results.md).
    "cpu": dict(stage1=dict(steps=6000, batch_size=256, lr=3e-4, warmup=200),
                stage2=dict(steps=6000, batch_size=256, lr=3e-4, warmup=200)),
    "tiny": dict(stage1=dict(steps=30, batch_size=32, lr=1e-3, warmup=5),
                 stage2=dict(steps=30, batch_size=32, lr=1e-3, warmup=5),
                 eval=dict(episodes=1, max_steps=30), log_every=10, val_every=15,
                 ckpt_every=15, compile=False),
}  # fmt: skip


ADROIT_DEPTH = {"expert": 3, "cloned": 2, "human": 2}
"""Residual depth D per Adroit dataset (Sec. 4: D = 2 for cloned, D = 3 for expert data)."""
ADROIT_CPU_WIDTH = 256
"""Transformer width of both stages on Adroit in the ``cpu`` preset: the paper's Adroit width.
On pen expert it adds 14.6 +- 5.6 to I-TAP over width 128 (two seeds x 50 paired episodes;
docs/adroit.md); on Hopper width 256 gained nothing (docs/results.md), so MuJoCo keeps 128."""
ADROIT_CPU_LAYERS = 4
"""Transformer layers of both stages on Adroit in the ``cpu`` preset: the paper's 4 (MuJoCo's
``cpu`` preset keeps 2). On pen expert, three seeds, over 2 layers: +3.8 +- 4.4 on the table's
50 episodes and +9.0 +- 3.9 on a fresh set, +6.4 +- 2.9 over both (docs/adroit.md), at 1.4
times the training time."""
MUJOCO_CPU_GAMMA = {"hopper": 0.998}
"""Discount of the ``cpu`` preset where it is not the paper's 0.99 (per dataset where
``MUJOCO_CPU_GAMMA_BY_DATA`` says so). NOTE(deviation): the paper's table gives 0.99. The
planner scores a candidate by its decoded ``G^(L) + gamma^L G(next)``, and at 0.99 the data's
return-to-go G weighs the next ~100 steps: a fall 200 steps ahead hardly shows in it, and
Hopper medium's agents fall after ~330. At 0.995 (~200 steps) on Hopper medium, two seeds, 60
paired episodes each on the validation set (``--eval.seed 2``): I-TAP +29.6 / +19.1 over 0.99
of the same seeds, H = 0 (which reads no value) level; Hopper medium-expert 89.0 against 62.0.
At 0.998 (~500 steps) over 0.995, the same validation set, two seeds each: Hopper medium +7.6
+- 1.4, medium-replay +18.5 +- 7.4 (docs/results.md, "The discount"). Walker2d keeps 0.99: on
its medium-expert data 0.99 scored +9.1 +- 2.4 over 0.995 (two seeds, the same validation set;
docs/results.md, "Medium-expert at the discount 0.995"), and on medium / medium-replay 0.995
changed nothing (-0.5 +- 0.5 / +0.2 +- 0.5, two seeds; docs/results.md, "Walker2d medium and
medium-replay"). Adroit's episodes are 100-200 steps
long and keep 0.99 too. Other data of the env (``--dataset FILE``) takes the env's value."""
MUJOCO_CPU_GAMMA_BY_DATA = {("hopper", "medium-expert"): 0.995}
"""The ``cpu`` preset's discount for one (env, dataset) where it differs from the env's. Hopper
medium-expert keeps 0.995: on the validation set 0.998 - 0.995 was -4.0 +- 4.6 and -13.3 +-
4.4 (two seeds, 40 paired episodes each), and more of its episodes fell (48 and 55 percent
against 30 and 25)."""
ADROIT_EPISODES = 50
"""Evaluation episodes of an Adroit run (one regime; a pen episode either reaches the goal or
not, so 5 resolve nothing). The same episodes as ``bench/tables.py adroit``, which reuses them."""


def cpu_has_bf16() -> bool:
    """Native bf16 matmuls on this CPU (torch's own probe; True if torch cannot tell)."""
    probe = getattr(torch.cpu, "_is_avx512_bf16_supported", None)
    return probe is None or bool(probe())


def native_bf16(device: str = "auto") -> bool:
    """Whether bf16 autocast is native on ``device``: a GPU, or a CPU with bf16 units."""
    return device_of(device) != "cpu" or cpu_has_bf16()


def preset_config(preset: str, env: str, dataset: str | None = None) -> TrainConfig:
    """The defaults a preset stands for (CLI flags then override any field). ``dataset``
    defaults to ``medium`` (MuJoCo) / ``expert`` (Adroit); on Adroit it picks the depth."""
    if preset not in TRAIN_PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(TRAIN_PRESETS)}")
    envs.get_spec(env)
    adroit = env in envs.ADROIT
    dataset = dataset or ("expert" if adroit else "medium")
    stage = "paper-adroit" if preset == "paper" and adroit else preset
    p = TRAIN_PRESETS[preset]
    cfg = TrainConfig(
        env=env,
        dataset=dataset,
        data_size=collect.default_size(env),
        preset=preset,
        rqvae=RQVAEFlags(**rqvae.RQVAE_PRESETS[stage]),
        prior=PriorFlags(**prior.PRIOR_PRESETS[stage]),
        planner=PlannerFlags(**mcts.PLANNER_PRESETS[stage]),
        stage1=StageConfig(**p["stage1"]),
        stage2=StageConfig(**p["stage2"]),
        eval=EvalSettings(**p.get("eval", {})),
        **{k: v for k, v in p.items() if k not in ("stage1", "stage2", "eval")},
    )
    # bf16 where it is native (docs/benchmarks.md: emulated bf16 is far slower), and not at the
    # tiny preset's width 32, where the casts cost more than the matmuls gain (a tiny fit of
    # the tests: 9 s fp32 against 11-14 s under bf16 on an AVX512-BF16 core)
    cfg.bf16 = native_bf16(cfg.device) and preset != "tiny"
    if adroit and preset != "tiny":
        # the paper's Adroit planner (J = 4 completions, kappa 10 %, T = 1) over a D = 2 / 3
        # stack, so that completions differ and kappa keeps several root children
        cfg.planner = dataclasses.replace(cfg.planner, **mcts.PLANNER_PRESETS["paper-adroit"])
        cfg.rqvae = dataclasses.replace(cfg.rqvae, depth=ADROIT_DEPTH.get(dataset, 3))
        cfg.eval = dataclasses.replace(cfg.eval, episodes=ADROIT_EPISODES)
    if preset == "cpu" and adroit:
        size = dict(width=ADROIT_CPU_WIDTH, n_layer=ADROIT_CPU_LAYERS)
        cfg.rqvae = dataclasses.replace(cfg.rqvae, **size)
        cfg.prior = dataclasses.replace(cfg.prior, **size)
    elif preset == "cpu":
        cfg.gamma = MUJOCO_CPU_GAMMA_BY_DATA.get(
            (env, dataset), MUJOCO_CPU_GAMMA.get(env, cfg.gamma)
        )
    return sync(cfg)


# --------------------------------------------------------------------------- derived sizes


def reject_derived(argv, source: dict[str, str] | None = None) -> None:
    """One clear error for a flag in ``DERIVED`` (``source`` may say where it comes from
    instead, e.g. "the checkpoint" for ``evaluate.py``)."""
    source = source or DERIVED
    for arg in argv:
        name = arg.split("=")[0].removeprefix("--").replace("_", "-")
        if arg.startswith("--") and name in source:
            raise ValueError(
                f"--{name} is not a setting of its own: it comes from {source[name]}"
                + (f"; pass {source[name]} instead" if source[name].startswith("--") else "")
            )


def sync(cfg: TrainConfig, obs_dim: int | None = None, act_dim: int | None = None):
    """Copy the shared sizes into the stage configs: observation and action sizes from the
    data (the env's when not given), the rest from the top-level flags. -> cfg."""
    spec = envs.get_spec(cfg.env)
    obs_dim, act_dim = obs_dim or spec.obs_dim, act_dim or spec.act_dim
    cfg.rqvae = dataclasses.replace(
        cfg.rqvae,
        obs_dim=obs_dim,
        act_dim=act_dim,
        macro_len=cfg.macro_len,
        context_len=cfg.context_len,
    )
    cfg.prior = dataclasses.replace(
        cfg.prior,
        obs_dim=obs_dim,
        context_len=cfg.context_len,
        codebook_size=cfg.rqvae.codebook_size,
        depth=cfg.rqvae.depth,
        action_size=cfg.macro_len * act_dim
        if cfg.prior.action_loss > 0 or cfg.prior.value_loss > 0
        else 0,
        macro_len=cfg.macro_len,
    )
    cfg.planner = dataclasses.replace(cfg.planner, macro_len=cfg.macro_len, gamma=cfg.gamma)
    if cfg.planner.n_completions > 1 and cfg.rqvae.depth == 1:
        raise ValueError(
            f"--planner.n-completions {cfg.planner.n_completions} completes depth-1 stacks, "
            "which are all the same stack: use --planner.n-completions 1 or --rqvae.depth >= 2"
        )
    check(cfg)
    return cfg


def check(cfg: TrainConfig) -> None:
    """One clear error for a setting out of range, before any data is built (``sync`` calls
    it, and ``train.py --resume`` on the flags given on top of the run's)."""
    top = "--{dashed} {value}"
    data.check_settings(cfg, "", {
        "data_size": (cfg.data_size >= 1, "at least 1"),
        "seeds": (cfg.seeds >= 1, "at least 1"),
        "macro_len": (cfg.macro_len >= 1, "at least 1"),
        "context_len": (cfg.context_len >= 1, "at least 1"),
        "gamma": (0 < cfg.gamma <= 1, "in (0, 1]"),
        "val_frac": (0 < cfg.val_frac < 1, "a fraction in (0, 1)"),
        "threads": (cfg.threads >= 0, ">= 0 (0: torch's default)"),
        "log_every": (cfg.log_every >= 1, "at least 1"),
        "val_every": (cfg.val_every >= 1, "at least 1"),
        "ckpt_every": (cfg.ckpt_every >= 1, "at least 1"),
        "stop_after": (cfg.stop_after >= 0, ">= 0 (0: never)"),
    }, top)  # fmt: skip
    for section in ("stage1", "stage2"):
        s = getattr(cfg, section)
        data.check_settings(s, section, {
            "steps": (s.steps >= 1, "at least 1"),
            "batch_size": (s.batch_size >= 1, "at least 1"),
            "lr": (s.lr > 0, "> 0"),
            "warmup": (s.warmup >= 0, ">= 0"),
            "weight_decay": (s.weight_decay >= 0, ">= 0"),
            "grad_clip": (s.grad_clip > 0, "> 0"),
            "ema": (0 <= s.ema < 1, "in [0, 1) (0: the last weights)"),
        })  # fmt: skip
    check_eval(cfg.eval, cfg.macro_len)
    rqvae.check_config(cfg.rqvae)
    prior.check_config(cfg.prior)
    check_planner(cfg.planner, cfg.rqvae.depth)


def check_planner(p: mcts.PlannerConfig, depth: int) -> None:
    """``mcts.check_config`` and what needs the stacks' depth D (train.py's and evaluate.py's
    ``--planner.*``)."""
    mcts.check_config(p)
    if p.act_depth > depth:
        raise ValueError(
            f"--planner.act-depth {p.act_depth}: the stacks have only {depth} codes "
            f"(--rqvae.depth); use 0 (the whole stack) to {depth}"
        )
    for name in ("sample_temperature", "sample_top"):
        if len(getattr(p, name)) not in (1, depth):
            raise ValueError(
                f"--planner.{name.replace('_', '-')} {' '.join(map(str, getattr(p, name)))}: "
                f"give one value or one per depth (D = {depth})"
            )


def check_eval(e: EvalSettings, macro_len: int) -> None:
    """``check`` for the evaluation settings (train.py's and evaluate.py's)."""
    data.check_settings(e, "eval", {
        "episodes": (e.episodes >= 1, "at least 1"),
        "max_steps": (e.max_steps >= 0, ">= 0 (0: the env's horizon)"),
        "replan_every": (0 <= e.replan_every <= macro_len,
                         f"0 (the whole macro-action) to L = {macro_len}"),
    })  # fmt: skip


# --------------------------------------------------------------------------- config.json


REMOVED = {"PlannerConfig": {"value_scale": 0.0}}
"""Settings the code no longer has, per config class, with the one value that meant what the
code now does (value_scale 0: plain min-max). Older config.json files that hold that value
still load; any other value is the "unknown setting" error, since the run relied on it."""

ADDED = {"TrainConfig": {"bf16": False}}
"""Settings added since runs were written, per config class, with the value those runs were
made with where it is not today's default (they trained in fp32)."""


def from_dict(cls, d, where: str, warn: bool = True):
    """A dataclass from its ``asdict`` (JSON lists back to tuples, sections recursively).
    A missing section or an unknown field is one clear error naming ``where``; a missing
    plain setting (one added to the code since the file was written) takes its default,
    with a warning (``warn``)."""
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a section of settings, found {type(d).__name__}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    gone = REMOVED.get(cls.__name__, {})  # settings removed since, at the value now built in
    d = {k: v for k, v in d.items() if not (k in gone and v == gone[k])}
    d = {**ADDED.get(cls.__name__, {}), **d}
    missing, unknown = [n for n in names if n not in d], [k for k in d if k not in names]
    sections = [n for n in missing if dataclasses.is_dataclass(hints[n])]
    if sections or unknown:
        what = "; ".join(
            f"{label} {', '.join(repr(k) for k in keys)}"
            for label, keys in (("no", sections), ("unknown", unknown))
            if keys
        )
        raise ValueError(
            f"{where}: {what}. It was written by another version of train.py; "
            "retrain with this one (or add the settings by hand)"
        )
    if missing and warn:
        defaults = {f.name: f.default for f in dataclasses.fields(cls) if f.name in missing}
        print(f"warning: {where} has no {', '.join(missing)}; using the defaults {defaults}")
    kw = {}
    for k, v in d.items():
        t = hints[k]
        if dataclasses.is_dataclass(t):
            kw[k] = from_dict(t, v, f"{where} [{k}]", warn)
        elif typing.get_origin(t) is tuple:
            kw[k] = tuple(v)
        else:
            kw[k] = v
    return cls(**kw)


def save_config(cfg: TrainConfig, run: Path) -> None:
    data.atomic_write_text(Path(run) / "config.json", json.dumps(asdict(cfg), indent=1))


def load_config(run: str | Path, warn: bool = True) -> TrainConfig:
    """A run's ``config.json`` (``warn``: print the settings it lacks, which take their
    defaults; off where many runs are only scanned for a match)."""
    path = Path(run) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: is {run} a run directory of train.py?")
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e}); is it truncated?") from None
    return from_dict(TrainConfig, d, str(path), warn)


# --------------------------------------------------------------------------- checkpoints


def versions() -> dict:
    import gymnasium

    return {
        "torch": str(torch.__version__),
        "numpy": np.__version__,
        "gymnasium": gymnasium.__version__,
    }


def rng_state(rng: np.random.Generator, gen: torch.Generator) -> dict:
    """This process's random streams: batches (numpy), restarts (torch), dropout (global)."""
    return {
        "numpy": rng.bit_generator.state,
        "generator": gen.get_state(),
        "torch": torch.get_rng_state(),
    }


def save_stage(path: Path, model, opt, step: int, done: bool, cfg: TrainConfig, rngs, **extra):
    """A stage checkpoint, atomically: weights and config, optimizer, step, the run's config,
    library versions, and ``rngs`` (one ``rng_state`` per torchrun rank) so that a resumed
    run is bit-identical."""
    state = {
        "model": model.checkpoint(),
        "optimizer": opt.state_dict(),
        "step": step,
        "done": done,
        "train_config": asdict(cfg),
        "versions": versions(),
        "rng": list(rngs),
        **extra,
    }
    data.atomic_save(state, path)


def load_stage(path: Path, device="cpu", finished: bool = False) -> dict:
    """A checkpoint of ``save_stage``; with ``finished``, a partial one is a clear error."""
    try:
        ck = torch.load(path, map_location=device, weights_only=True)
    except (RuntimeError, EOFError, OSError) as e:
        raise ValueError(f"{path}: not a readable checkpoint ({e}); is it truncated?") from None
    if finished and not ck.get("done"):
        run = Path(path).parent
        raise ValueError(
            f"{path} is a partial checkpoint; finish it with `python train.py --resume {run}`"
        )
    return ck


def keep_freed_memory() -> bool:
    """Let glibc's malloc keep freed blocks for reuse instead of handing them back to the OS.

    glibc serves blocks above a threshold (128 KB at first, rising with use) by ``mmap`` and
    trims the heap's free top, so the next batch's activations come back as fresh pages: one
    page fault per 4 KB, about 3 us each on a VM. The planner takes about 400 of them a
    decision at R = 1 and 4600 a batched call at R = 9, training about 1800 a step; with the
    thresholds raised (``mallopt``: mmap above 32 MB only, the most glibc allows; trim above
    1 GB) about a tenth of that (docs/benchmarks.md). Only the allocator changes, never a
    number; the cost is that a process keeps its peak memory mapped. -> whether it applied
    (False off glibc, e.g. macOS or musl, which keep their own policy)."""
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's malloc.h
    return bool(mallopt(M_MMAP_THRESHOLD, 32 << 20)) and bool(mallopt(M_TRIM_THRESHOLD, 1 << 30))


def setup_process(threads: int) -> None:
    """A compute process's setup: ``threads`` torch CPU threads (0 = torch's default) and
    ``keep_freed_memory``."""
    if threads:
        torch.set_num_threads(threads)
    keep_freed_memory()


def device_of(name: str) -> str:
    """``auto`` -> ``cuda`` where a GPU exists, else ``cpu``; other names pass through."""
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return name


@dataclass
class Run:
    """A finished run, loaded: the planner's model, the token normalizer, the config."""

    path: Path
    model: prior.LatentModel
    norm: data.Normalizer
    cfg: TrainConfig


def stage_of(ck: dict) -> str:
    """Which stage a checkpoint holds, from its model config's fields: the config class that
    has all of them and lacks the fewest (a checkpoint older than a field lacks that one;
    loading fills it with its default)."""
    fields = set(ck.get("model", {}).get("config", {}))
    best, missing = "an unknown", None
    for what, cls in (("an RQ-VAE (stage 1)", rqvae.RQVAEConfig),
                      ("a prior (stage 2)", prior.PriorConfig)):  # fmt: skip
        names = {f.name for f in dataclasses.fields(cls)}
        if fields and fields <= names and (missing is None or len(names - fields) < missing):
            best, missing = what, len(names - fields)
    return best


def evaluated_weights(ck: dict) -> dict:
    """The weights a stage checkpoint is evaluated with: the Polyak average when the stage
    kept one (``StageConfig.ema``), else the last."""
    return ck.get("average") or ck["model"]


def load_run(run_dir: str | Path, device: str = "cpu") -> Run:
    run = Path(run_dir)
    for f in ("config.json", "rqvae.pt", "prior.pt"):
        if not (run / f).is_file():
            raise FileNotFoundError(f"{run / f} is missing; is {run} a finished train.py run?")
    cfg = load_config(run)
    rq_ck = load_stage(run / "rqvae.pt", device, finished=True)
    pr_ck = load_stage(run / "prior.pt", device, finished=True)
    for f, ck, want in (("rqvae.pt", rq_ck, "an RQ-VAE (stage 1)"),
                        ("prior.pt", pr_ck, "a prior (stage 2)")):  # fmt: skip
        holds = stage_of(ck)
        if holds != want:
            raise ValueError(
                f"{run / f} holds {holds} checkpoint, not {want} one; copy the run's own file "
                "back or retrain"
            )
        made_for = ck.get("train_config", {}).get("env", cfg.env)
        if made_for != cfg.env:
            raise ValueError(
                f"{run / f} was trained on {made_for}, but {run / 'config.json'} says "
                f"{cfg.env}: the folder mixes the files of two runs"
            )
    rq = rqvae.RQVAE.from_checkpoint(evaluated_weights(rq_ck), cfg.rqvae).to(device)
    pr = prior.load(evaluated_weights(pr_ck), cfg.prior).to(device)
    norm = data.Normalizer.from_state_dict(rq_ck["normalizer"])
    return Run(run, prior.planner_model(rq, pr, cfg.gamma), norm, cfg)


def export_run(run_dir: str | Path, out: str | Path, weights: str = "average") -> Path:
    """A finished run as a small folder to ship (e.g. ``checkpoints/hopper-medium``): its
    ``config.json`` (machine-specific settings reset to the defaults) and both checkpoints
    without the optimizer and RNG states, which only resuming needs. ``load_run`` and
    ``evaluate.py --checkpoint`` read it like any run. ``weights="last"`` drops the prior's
    Polyak average (``stage2.ema``), so that the copy plans with the prior's last weights:
    evaluated with ``--against`` it pairs the two on the same episodes. (Stage 1 stays as
    trained: the prior learned the codes of its evaluated weights.)"""
    if weights not in ("average", "last"):
        raise ValueError(f"weights={weights!r}: choose average or last")
    run, out = Path(run_dir), Path(out)
    cfg = load_config(run)
    base = TrainConfig()
    cfg = dataclasses.replace(cfg, exp_name=out.name, resume="", threads=0, skip_eval=False,
                              data_dir=base.data_dir, run_dir=base.run_dir)  # fmt: skip
    for f in ("rqvae.pt", "prior.pt"):
        ck = load_stage(run / f, finished=True)
        last = weights == "last" and f == "prior.pt"
        drop = ("optimizer", "rng") + (("average",) if last else ())
        keep = {k: v for k, v in ck.items() if k not in drop}
        if "rqvae_file" in keep:  # the stage-1 file stage 2 was trained on: the copy beside it
            keep["rqvae_file"] = str(out / "rqvae.pt")
        data.atomic_save({**keep, "train_config": asdict(cfg)}, out / f)
    save_config(cfg, out)
    return out


# --------------------------------------------------------------------------- data


def load_episodes(cfg: TrainConfig) -> list[data.Episode]:
    """The run's dataset, built by collect.py first when it is one of ours and not on disk,
    or on disk from another recipe (``collect.stale``: other code, policy files or libraries;
    rebuilt with the settings it was built with); checked against the env, POMDP-masked with
    ``cfg.pomdp``."""
    ours = cfg.dataset in collect.DATASETS + collect.ADROIT_DATASETS
    build = collect.CollectConfig(
        env=cfg.env, dataset=cfg.dataset, data_dir=cfg.data_dir, size=cfg.data_size, seed=0,
        workers=cfg.threads,  # --threads 1 beside another job: one process, as training
    )  # fmt: skip
    why, build = collect.stale(build) if ours else ("", build)
    if why:
        print(f"the {cfg.dataset} dataset for {cfg.env} in {cfg.data_dir} was built by another "
              f"recipe ({why}): building it again")  # fmt: skip
        collect.build_datasets(build)
    try:
        episodes = data.load_dataset(cfg.dataset, cfg.env, cfg.data_dir, cfg.data_size)
    except FileNotFoundError:
        if not ours:
            raise
        print(f"no {cfg.dataset} dataset for {cfg.env} in {cfg.data_dir}: building it")
        collect.build_datasets(build)
        episodes = data.load_dataset(cfg.dataset, cfg.env, cfg.data_dir, cfg.data_size)
    envs.check_obs_dim(cfg.env, episodes[0].observations.shape[-1])
    spec = envs.get_spec(cfg.env)
    if episodes[0].actions.shape[-1] != spec.act_dim:
        raise ValueError(
            f"dataset actions have size {episodes[0].actions.shape[-1]}, but "
            f"{cfg.env} has {spec.act_dim}; pass the --env it was made for"
        )
    if cfg.pomdp:
        # NOTE(deviation): the paper masks "at evaluation time"; we mask the training data
        # the same way, so the model never sees channels the agent will not have.
        for ep in episodes:
            ep.observations = envs.mask_observations(cfg.env, ep.observations)
    return episodes
