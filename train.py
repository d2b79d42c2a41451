"""Train I-TAP end to end: data, stage 1 (RQ-VAE), stage 2 (prior), evaluation.

Paper: App. "Implementation Details" (Table "List of Hyper-parameters"); Sec. 3.1 (stage 1),
Sec. 3.2 (stage 2, on the frozen RQ-VAE's codes), Sec. 4 (evaluation).

    python train.py --env hopper                      # cpu preset, pooled Hopper medium
    python train.py --env hopper --preset paper       # the paper's sizes (GPU)
    python train.py --env hopper --rqvae.depth 2 --planner.tree-depth 2 --seeds 3
    python train.py --resume runs/<run>               # continue a killed run

Runs go to ``runs/{env}__{exp_name}__{seed}__{time}``: TensorBoard logs, ``config.json``,
``rqvae.pt`` and ``prior.pt`` (atomic, self-describing checkpoints), ``eval/`` results.
Shapes: ``B`` batch, ``T = c + 2`` tokens, ``D`` depth.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import tyro
from tqdm import tqdm

import data
import envs
import evaluate
import mcts
import prior
import rqvae


@dataclass
class StageConfig:
    steps: int = 6000
    """Optimizer steps."""
    batch_size: int = 256
    lr: float = 3e-4
    """Peak learning rate (linear warm-up, cosine decay to 10 %)."""
    warmup: int = 200
    weight_decay: float = 0.01
    grad_clip: float = 1.0


@dataclass
class TrainConfig:
    env: str = "hopper"
    """hopper | walker2d | pen | door | hammer | relocate."""
    dataset: str = "medium"
    """medium | medium-replay | medium-expert (pooled, built by collect.py if missing),
    a Minari id under --data-dir, or a path to a D4RL .hdf5 / 1R2R .pkl file."""
    preset: str = "cpu"
    """paper (the App. table, for a GPU) | cpu (2 cores, about an hour) | tiny (tests)."""
    exp_name: str = "itap"
    seed: int = 0
    seeds: int = 1
    """Train and evaluate this many seeds (seed, seed+1, ...) and aggregate (paper: 3)."""
    pomdp: bool = False
    """Mask the Adroit observations (App. "Adroit as a POMDP") in the data and the env."""
    macro_len: int = 3
    """L (paper: 3)."""
    context_len: int = 6
    """c (paper: 6); changing it trains a new model."""
    gamma: float = 0.99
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
    log_every: int = 50
    val_every: int = 500
    ckpt_every: int = 500
    skip_eval: bool = False
    """Only train; evaluate later with evaluate.py."""
    rqvae: rqvae.RQVAEConfig = field(default_factory=rqvae.RQVAEConfig)
    prior: prior.PriorConfig = field(default_factory=prior.PriorConfig)
    planner: mcts.PlannerConfig = field(default_factory=mcts.PlannerConfig)
    stage1: StageConfig = field(default_factory=StageConfig)
    stage2: StageConfig = field(default_factory=StageConfig)
    eval: evaluate.EvalSettings = field(default_factory=evaluate.EvalSettings)


TRAIN_PRESETS = {
    # App. table: lr 1e-4, batch 512; the paper trains ~6 h on an RTX 5090 (steps not given).
    "paper": dict(stage1=dict(steps=100_000, batch_size=512, lr=1e-4, warmup=2000),
                  stage2=dict(steps=100_000, batch_size=512, lr=1e-4, warmup=2000)),
    # NOTE(deviation): 2 CPU cores allow a few thousand steps per stage, so the cpu preset
    # uses a higher learning rate (3e-4) and batch 256 instead of 1e-4 and 512. 6000 steps,
    # not 3000: at 3000 the search lost to H = 0 on Hopper medium, at 6000 it wins (README).
    "cpu": dict(stage1=dict(steps=6000, batch_size=256, lr=3e-4, warmup=200),
                stage2=dict(steps=6000, batch_size=256, lr=3e-4, warmup=200)),
    "tiny": dict(stage1=dict(steps=30, batch_size=32, lr=1e-3, warmup=5),
                 stage2=dict(steps=30, batch_size=32, lr=1e-3, warmup=5),
                 eval=dict(episodes=1, max_steps=30), log_every=10, val_every=15,
                 ckpt_every=15),
}  # fmt: skip


def preset_config(preset: str, env: str) -> TrainConfig:
    """The defaults a preset stands for (CLI flags then override any field)."""
    if preset not in TRAIN_PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(TRAIN_PRESETS)}")
    envs.get_spec(env)
    stage = preset
    if preset == "paper" and env in envs.ADROIT:
        stage = "paper-adroit"
    p = TRAIN_PRESETS[preset]
    cfg = TrainConfig(
        env=env,
        preset=preset,
        rqvae=rqvae.RQVAEConfig(**rqvae.RQVAE_PRESETS[stage]),
        prior=prior.PriorConfig(**prior.PRIOR_PRESETS[stage]),
        planner=mcts.PlannerConfig(**mcts.PLANNER_PRESETS[stage]),
        stage1=StageConfig(**p["stage1"]),
        stage2=StageConfig(**p["stage2"]),
        eval=evaluate.EvalSettings(**p.get("eval", {})),
        **{k: v for k, v in p.items() if k not in ("stage1", "stage2", "eval")},
    )
    if env in envs.ADROIT and preset != "tiny":
        cfg.planner = dataclasses.replace(cfg.planner, **mcts.PLANNER_PRESETS["paper-adroit"])
    return cfg


def parse(argv=None) -> TrainConfig:
    """Two passes: ``--preset`` and ``--env`` pick the defaults, tyro parses the rest."""
    argv = sys.argv[1:] if argv is None else argv
    if any(a == "--resume" or a.startswith("--resume=") for a in argv):
        return resume_config(argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default="cpu")
    pre.add_argument("--env", default="hopper")
    known, _ = pre.parse_known_args(argv)
    return tyro.cli(TrainConfig, default=preset_config(known.preset, known.env), args=argv)


# --------------------------------------------------------------------------- helpers


def lr_at(step: int, s: StageConfig) -> float:
    """Linear warm-up, then cosine decay to 10 % of the peak."""
    if step < s.warmup:
        return s.lr * (step + 1) / s.warmup
    p = (step - s.warmup) / max(1, s.steps - s.warmup)
    return s.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))


def versions() -> dict:
    import gymnasium

    return {
        "torch": str(torch.__version__),
        "numpy": np.__version__,
        "gymnasium": gymnasium.__version__,
    }


def sync(cfg: TrainConfig, obs_dim: int, act_dim: int) -> None:
    """One source for the shared sizes: the data and the top-level flags."""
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
    )
    cfg.planner = dataclasses.replace(cfg.planner, macro_len=cfg.macro_len, gamma=cfg.gamma)


def load_episodes(cfg: TrainConfig) -> list[data.Episode]:
    """The dataset, built by collect.py first when it is one of ours and not on disk."""
    import collect

    try:
        episodes = data.load_dataset(cfg.dataset, cfg.env, cfg.data_dir)
    except FileNotFoundError:
        if cfg.dataset not in collect.DATASETS:
            raise
        print(f"no {cfg.dataset} dataset for {cfg.env} in {cfg.data_dir}: building it")
        collect.build_datasets(
            collect.CollectConfig(env=cfg.env, dataset=cfg.dataset, data_dir=cfg.data_dir, seed=0)
        )
        episodes = data.load_dataset(cfg.dataset, cfg.env, cfg.data_dir)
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


class Logger:
    def __init__(self, run: Path):
        from torch.utils.tensorboard import SummaryWriter

        self.tb = SummaryWriter(str(run))

    def log(self, prefix: str, logs: dict, step: int) -> None:
        for k, v in logs.items():
            if isinstance(v, torch.Tensor) and v.numel() != 1:
                continue
            self.tb.add_scalar(
                f"{prefix}/{k}", float(v.detach() if torch.is_tensor(v) else v), step
            )


# --------------------------------------------------------------------------- stages


def train_stage(
    name,
    model,
    step_fn,
    val_fn,
    s: StageConfig,
    cfg: TrainConfig,
    run: Path,
    logger: Logger,
    extra: dict,
    device,
) -> None:
    """The loop shared by both stages: AdamW, schedule, clipping, logs, validation,
    periodic atomic checkpoints with RNG state, and resume from ``run/{name}.pt``."""
    path = run / f"{name}.pt"
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=s.lr, weight_decay=s.weight_decay, betas=(0.9, 0.95))
    rng = np.random.default_rng([cfg.seed, len(name)])
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    step = 0
    if path.is_file():
        ck = torch.load(path, map_location=device, weights_only=True)
        model.load_state_dict(ck["model"]["model"])
        if ck.get("done"):
            print(f"{name}: already trained ({ck['step']} steps), skipping")
            return
        opt.load_state_dict(ck["optimizer"])
        rng.bit_generator.state = ck["rng"]["numpy"]
        gen.set_state(ck["rng"]["generator"])
        torch.set_rng_state(ck["rng"]["torch"])
        step = ck["step"]
        print(f"{name}: resuming at step {step}")

    def save(done: bool):
        data.atomic_save(
            {
                "model": model.checkpoint(),
                "optimizer": opt.state_dict(),
                "step": step,
                "done": done,
                "train_config": asdict(cfg),
                "versions": versions(),
                "rng": {
                    "numpy": rng.bit_generator.state,
                    "generator": gen.get_state(),
                    "torch": torch.get_rng_state(),
                },
                **extra,
            },
            path,
        )

    bar = tqdm(total=s.steps, initial=step, desc=name, unit="step")
    t0 = time.time()
    while step < s.steps:
        model.train()
        for g in opt.param_groups:
            g["lr"] = lr_at(step, s)
        loss, logs = step_fn(rng, gen, s.batch_size)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        logs["grad_norm"] = torch.nn.utils.clip_grad_norm_(params, s.grad_clip)
        opt.step()
        step += 1
        bar.update()
        if step % cfg.log_every == 0 or step == s.steps:
            logs["lr"] = opt.param_groups[0]["lr"]
            logger.log(f"{name}/train", logs, step)
            bar.set_postfix(loss=f"{loss.item():.4f}")
        if step % cfg.val_every == 0 or step == s.steps:
            model.eval()
            with torch.no_grad():
                val = val_fn()
            logger.log(f"{name}/val", val, step)
            shown = " ".join(
                f"{k} {float(v):.4f}"
                for k, v in val.items()
                if not isinstance(v, torch.Tensor) or v.numel() == 1
            )
            tqdm.write(
                f"{name} step {step}: train loss {loss.item():.4f} | val {shown} | "
                f"{(time.time() - t0) / 60:.1f} min"
            )
        if step % cfg.ckpt_every == 0 and step < s.steps:
            save(False)
    bar.close()
    save(True)


def train_one(cfg: TrainConfig) -> Path:
    """Train one seed; returns the run directory."""
    device = (
        ("cuda" if torch.cuda.is_available() else "cpu") if cfg.device == "auto" else cfg.device
    )
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    episodes = load_episodes(cfg)
    sync(cfg, episodes[0].observations.shape[-1], episodes[0].actions.shape[-1])
    prior.check_compatible(cfg.prior, cfg.rqvae)
    train_eps, val_eps = data.split_episodes(episodes, cfg.val_frac, cfg.seed)
    sampler = data.ChunkSampler(train_eps, cfg.macro_len, cfg.context_len, cfg.gamma)
    norm = sampler.normalizer
    val_sampler = data.ChunkSampler(
        val_eps or train_eps, cfg.macro_len, cfg.context_len, cfg.gamma, norm
    )
    val_chunk = val_sampler.sample(2048, np.random.default_rng(12345))
    st = data.dataset_stats(episodes)
    print(
        f"{cfg.env} {cfg.dataset}: {st['episodes']} episodes, {st['transitions']} steps "
        f"({len(train_eps)} train / {len(val_eps)} val episodes), device {device}"
    )

    run = (
        Path(cfg.resume)
        if cfg.resume
        else (Path(cfg.run_dir) / f"{cfg.env}__{cfg.exp_name}__{cfg.seed}__{int(time.time())}")
    )
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps(asdict(cfg), indent=1))
    logger = Logger(run)
    extra = {"normalizer": norm.state_dict(), "dataset": cfg.dataset}
    to = lambda ch: (ch.tokens.to(device), ch.pad.to(device), ch.valid.to(device))

    # stage 1: RQ-VAE
    rq = rqvae.RQVAE(cfg.rqvae, norm.mean, norm.std).to(device)

    def rq_step(rng, gen, B):
        tokens, pad, valid = to(sampler.sample(B, rng))
        loss, logs, _, _ = rq(tokens, pad, valid, update_codebook=True, generator=gen)
        return loss, logs

    def rq_val():
        _, logs, _, _ = rq(*to(val_chunk))
        return logs

    train_stage("rqvae", rq, rq_step, rq_val, cfg.stage1, cfg, run, logger, extra, device)
    rq.eval().requires_grad_(False)

    # stage 2: prior on the frozen RQ-VAE's codes
    c, o = cfg.context_len, cfg.rqvae.obs_dim
    pr = prior.Prior(cfg.prior, norm.mean[2 : 2 + o], norm.std[2 : 2 + o]).to(device)
    mean_o = torch.as_tensor(norm.mean[2 : 2 + o], device=device)
    std_o = torch.as_tensor(norm.std[2 : 2 + o], device=device)

    def prior_batch(ch):
        tokens, pad, valid = to(ch)
        codes = rq.encode(tokens, pad)
        obs = tokens[:, c, 2 : 2 + o] * std_o + mean_o  # the current observation, env units
        return prior.prior_nll(pr(codes, pad, obs), codes, valid & ~pad)

    def pr_step(rng, gen, B):
        out = prior_batch(sampler.sample(B, rng))
        return out["nll"], out

    extra["rqvae_file"] = str(run / "rqvae.pt")
    train_stage(
        "prior",
        pr,
        pr_step,
        lambda: prior_batch(val_chunk),
        cfg.stage2,
        cfg,
        run,
        logger,
        extra,
        device,
    )
    logger.tb.close()
    return run


MODEL_FIELDS = (
    "env",
    "dataset",
    "preset",
    "seed",
    "pomdp",
    "macro_len",
    "context_len",
    "gamma",
    "rqvae",
    "prior",
    "stage1",
    "stage2",
)


def resume_config(argv) -> TrainConfig:
    """``--resume RUN``: the run's saved config, with the flags given on top. Flags that
    would change the data or the models are an error (evaluation flags are fine)."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--resume", default="")
    run = pre.parse_known_args(argv)[0].resume
    path = Path(run) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: --resume takes a run directory of train.py")
    saved = from_dict(json.loads(path.read_text()))
    cfg = tyro.cli(TrainConfig, default=saved, args=argv)
    diff = [k for k in MODEL_FIELDS if getattr(cfg, k) != getattr(saved, k)]
    if diff:
        raise ValueError(
            f"--resume {run}: the run was made with other {', '.join(diff)}; "
            "drop those flags or start a new run"
        )
    cfg.resume, cfg.seeds = run, 1
    return cfg


def from_dict(d: dict) -> TrainConfig:
    sub = {
        "rqvae": rqvae.RQVAEConfig,
        "prior": prior.PriorConfig,
        "stage1": StageConfig,
        "stage2": StageConfig,
    }
    kw = {k: (sub[k](**v) if k in sub else v) for k, v in d.items()}
    kw.update(planner=evaluate.saved_planner(d), eval=evaluate.saved_eval(d))  # lists -> tuples
    return TrainConfig(**kw)


def main(cfg: TrainConfig) -> list[Path]:
    t0 = time.time()
    runs = []
    for i in range(max(1, cfg.seeds)):
        one = dataclasses.replace(cfg, seed=cfg.seed + i)
        run = train_one(one)
        runs.append(run)
        print(f"trained {run} in {(time.time() - t0) / 60:.1f} min")
        if not cfg.skip_eval:
            evaluate.evaluate(run, one.eval)
    if not cfg.skip_eval and len(runs) > 1:
        aggregate(
            runs,
            Path(cfg.run_dir) / f"{cfg.env}__{cfg.exp_name}__seeds{cfg.seed}-"
            f"{cfg.seed + len(runs) - 1}",
        )
    print(f"done in {(time.time() - t0) / 60:.1f} min")
    return runs


def aggregate(runs, out: Path) -> dict:
    """Pool the episodes of several seeds: mean +- SE over episodes and seeds (Sec. 4)."""
    res = [json.loads((r / "eval" / "results.json").read_text()) for r in runs]
    name = res[0]["env"]
    slots, returns = [], []
    for r in res:
        slots += r["slots"]
        returns += r["settings"]["default"]["returns"]
    summary = evaluate.summarize(name, slots, np.array(returns))
    results = {"env": name, "runs": [str(r) for r in runs], "settings": {"default": summary}}
    evaluate.write_results(results, out)
    return results


if __name__ == "__main__":
    try:
        main(parse())
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
