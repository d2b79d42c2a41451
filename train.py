"""Train I-TAP end to end: data, stage 1 (RQ-VAE), stage 2 (prior), evaluation.

Paper: App. "Implementation Details" (Table "List of Hyper-parameters"); Sec. 3.1 (stage 1),
Sec. 3.2 (stage 2, on the frozen RQ-VAE's codes), Sec. 4 (evaluation).

    python train.py --env hopper                      # cpu preset, pooled Hopper medium
    python train.py --env hopper --preset paper       # the paper's sizes (GPU)
    python train.py --env hopper --rqvae.depth 2 --planner.tree-depth 2 --seeds 3
    python train.py --resume runs/<run>               # continue a killed run
    python train.py --env door --dataset expert --pomdp
    torchrun --standalone --nproc_per_node 4 train.py --preset paper   # DDP (docs/benchmarks.md)

Under torchrun both stages run in DistributedDataParallel (NCCL on CUDA, gloo on CPU), each
rank draws its own batches, rank 0 alone writes; a plain ``python train.py`` initializes
nothing. Runs go to ``runs/{env}__{exp_name}__{seed}__{time}``: TensorBoard logs, ``config.json``,
``rqvae.pt`` and ``prior.pt`` (atomic, self-describing checkpoints), ``eval/`` results.
Shapes: ``B`` batch, ``T = c + 2`` tokens, ``D`` depth.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import tyro
from tqdm import tqdm

import config
import data
import evaluate
import prior
import rqvae
from config import StageConfig, TrainConfig


def parse(argv=None) -> TrainConfig:
    """Two passes: ``--preset`` and ``--env`` pick the defaults, tyro parses the rest."""
    argv = sys.argv[1:] if argv is None else argv
    if any(a == "--resume" or a.startswith("--resume=") for a in argv):
        return resume_config(argv)
    config.reject_derived(argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default="cpu")
    pre.add_argument("--env", default="hopper")
    pre.add_argument("--dataset", default=None)
    known, _ = pre.parse_known_args(argv)
    default = config.preset_config(known.preset, known.env, known.dataset)
    return config.sync(tyro.cli(TrainConfig, default=default, args=argv))


# --------------------------------------------------------------------------- helpers


def lr_at(step: int, s: StageConfig) -> float:
    """Linear warm-up, then cosine decay to 10 % of the peak."""
    if step < s.warmup:
        return s.lr * (step + 1) / s.warmup
    p = (step - s.warmup) / max(1, s.steps - s.warmup)
    return s.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))


STAGES = ("rqvae", "prior")


def stage_rngs(seed: int, stage: str, rank: int = 0) -> tuple[np.random.Generator, torch.Generator]:
    """Independent numpy (batches) and torch (codebook restarts) streams for each stage and
    each torchrun rank."""
    ss = np.random.SeedSequence([seed, STAGES.index(stage)] + ([rank] if rank else []))
    rng_seq, torch_seq = ss.spawn(2)
    gen = torch.Generator().manual_seed(int(torch_seq.generate_state(1, np.uint64)[0] >> 1))
    return np.random.default_rng(rng_seq), gen


def param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups: weight decay on the weight matrices of linear layers only; biases,
    LayerNorms, embeddings and positions are not decayed (nanoGPT leaves biases and norms
    alone; we also spare the embeddings). The codebook is a buffer, never decayed."""
    matrices = {id(m.weight) for m in model.modules() if isinstance(m, torch.nn.Linear)}
    params = [p for p in model.parameters() if p.requires_grad]
    return [
        {"params": [p for p in params if id(p) in matrices], "weight_decay": weight_decay},
        {"params": [p for p in params if id(p) not in matrices], "weight_decay": 0.0},
    ]


def trained_params(model: torch.nn.Module):
    return [(n, p) for n, p in model.named_parameters() if p.requires_grad]


def polyak_update(avg: dict, model: torch.nn.Module, decay: float, step: int) -> None:
    """One step of an exponential moving average of the trained parameters (Polyak
    averaging), with the decay warmed up as min(decay, (1 + t) / (10 + t)) so that the first
    steps' weights do not linger in it."""
    d = min(decay, (1 + step) / (10 + step))
    with torch.no_grad():
        for n, p in trained_params(model):
            avg[n].lerp_(p, 1 - d)


def averaged_state(model: torch.nn.Module, avg: dict) -> dict:
    """The model's state dict with the averaged parameters (buffers, e.g. the RQ-VAE's EMA
    codebook, are the model's own)."""
    return {k: avg.get(k, v).clone() for k, v in model.state_dict().items()}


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


class Stopped(Exception):
    """Raised by ``--stop-after``: the stage saved a resumable checkpoint and stopped."""


@dataclass
class Job:
    """What both stages of one training run share."""

    cfg: TrainConfig
    run: Path
    logger: Logger | None  # rank 0 only
    device: str
    ranks: Ranks


def train_stage(job: Job, name: str, model, step_fn, val_fn, s: StageConfig, saved: dict) -> None:
    """The loop shared by both stages: AdamW, schedule, clipping, logs, validation,
    periodic atomic checkpoints with every rank's RNG state, the stage's wall time so far
    (``seconds``, summed over resumes) and ``saved`` (e.g. the normalizer), resume from
    ``run/{name}.pt``. With ``s.ema`` the checkpoint also holds the Polyak average of the
    weights (``average``), which evaluation uses (``config.evaluated_weights``).

    Under torchrun the model is wrapped in DistributedDataParallel (gradients averaged over
    ranks; ``step_fn(net, ...)`` gets the wrapper), each rank draws its own batches, and only
    rank 0 logs, validates and writes. At the end every rank's parameters and buffers must
    hash the same (the fingerprints go into the checkpoint)."""
    cfg, run, logger, device, ranks = job.cfg, job.run, job.logger, job.device, job.ranks
    path = run / f"{name}.pt"
    params = [p for p in model.parameters() if p.requires_grad]
    # fused: one kernel for the whole update (the same arithmetic, 5x faster than the
    # per-tensor loop on CPU at the cpu preset)
    opt = torch.optim.AdamW(
        param_groups(model, s.weight_decay), lr=s.lr, betas=(0.9, 0.95), fused=True
    )
    rng, gen = stage_rngs(cfg.seed, name, ranks.rank)
    step = 0
    say = print if ranks.main else (lambda *a, **k: None)
    avg, seconds = None, 0.0  # seconds: training time of earlier sessions (resume)
    if path.is_file():
        ck = config.load_stage(path, device)
        if ck.get("done"):
            model.load_state_dict(config.evaluated_weights(ck)["model"])
            say(f"{name}: already trained ({ck['step']} steps), skipping")
            return
        model.load_state_dict(ck["model"]["model"])
        if s.ema:
            avg = {n: ck["average"]["model"][n] for n, _ in trained_params(model)}
        opt.load_state_dict(ck["optimizer"])
        states = ck["rng"]
        if len(states) != ranks.world:
            raise ValueError(
                f"{path} was written by {len(states)} process(es); resume it with as many "
                f"(got {ranks.world})"
            )
        rng.bit_generator.state = states[ranks.rank]["numpy"]
        gen.set_state(states[ranks.rank]["generator"])
        torch.set_rng_state(states[ranks.rank]["torch"])
        step, seconds = ck["step"], ck.get("seconds", 0.0)
        say(f"{name}: resuming at step {step}")
    net = model
    if ranks.world > 1:  # params and buffers start as rank 0's; codebook sync: rqvae.py
        ids = [device] if str(device).startswith("cuda") else None
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=ids, forward_sync_buffers=False
        )

    if s.ema and avg is None:
        avg = {n: p.detach().clone() for n, p in trained_params(model)}

    def save(done: bool, **more):
        states = ranks.gather(config.rng_state(rng, gen))  # a collective: every rank calls it
        if avg is not None:  # the averaged weights beside the last ones (resume needs both)
            more["average"] = {**model.checkpoint(), "model": averaged_state(model, avg)}
        more["seconds"] = seconds + time.time() - t0  # wall time of the stage so far
        if ranks.main:
            config.save_stage(path, model, opt, step, done, cfg, states, **saved, **more)

    bar = tqdm(total=s.steps, initial=step, desc=name, unit="step", disable=not ranks.main)
    t0, step0 = time.time(), step
    while step < s.steps:
        model.train()
        for g in opt.param_groups:
            g["lr"] = lr_at(step, s)
        with torch.autocast(torch.device(device).type, torch.bfloat16, enabled=cfg.bf16):
            loss, logs = step_fn(net, rng, gen, s.batch_size)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        logs["grad_norm"] = torch.nn.utils.clip_grad_norm_(params, s.grad_clip)
        opt.step()
        if avg is not None:
            polyak_update(avg, model, s.ema, step)
        step += 1
        bar.update()
        if ranks.main and (step % cfg.log_every == 0 or step == s.steps):
            logs["lr"] = opt.param_groups[0]["lr"]
            logger.log(f"{name}/train", logs, step)
            bar.set_postfix(loss=f"{loss.item():.4f}")
        if ranks.main and (step % cfg.val_every == 0 or step == s.steps):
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
        if step == cfg.stop_after and step < s.steps:
            save(False)
            raise Stopped(
                f"{name} stopped at step {step} (--stop-after); continue with "
                f"`python train.py --resume {run}`"
            )
    bar.close()
    dt = max(time.time() - t0, 1e-9)
    say(
        f"{name}: {step - step0} steps in {dt / 60:.1f} min, "
        f"{(step - step0) * s.batch_size * ranks.world / dt:.0f} chunks/s "
        f"({ranks.world} process{'es' if ranks.world > 1 else ''})"
    )
    prints = ranks.gather(fingerprint(model))
    if len(set(prints)) > 1:
        raise RuntimeError(f"{name}: the ranks' parameters or codebooks diverged: {prints}")
    save(True, fingerprints=prints)
    if avg is not None:  # what evaluation (and stage 2, after stage 1) uses
        model.load_state_dict(averaged_state(model, avg))


# --------------------------------------------------------------------------- torchrun
# Everything multi-process lives here (and in train_stage's DDP wrap, the rank-0-only
# logging and the RNG gather; rqvae.py keeps the codebook equal across ranks): a plain
# ``python train.py`` is rank 0 of 1 and none of it runs.


def fingerprint(model: torch.nn.Module) -> str:
    """SHA-256 of every parameter and buffer (bit-exact: ranks in sync hash the same)."""
    return fingerprint_state(model.state_dict())


def fingerprint_state(state: dict) -> str:
    h = hashlib.sha256()
    for k, v in state.items():
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


@dataclass
class Ranks:
    """Where this process stands in a torchrun job; rank 0 of 1 in a plain run."""

    rank: int = 0
    world: int = 1
    local: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    def gather(self, obj) -> list:
        """``obj`` of every rank, in rank order (a collective under torchrun)."""
        if self.world == 1:
            return [obj]
        out = [None] * self.world
        dist.all_gather_object(out, obj)
        return out

    def share(self, obj):
        """Rank 0's ``obj`` on every rank."""
        if self.world == 1:
            return obj
        box = [obj]
        dist.broadcast_object_list(box, 0)
        return box[0]


def init_ranks(device: str) -> tuple[Ranks, str]:
    """Join the torchrun job if there is one (``WORLD_SIZE`` > 1): NCCL on CUDA, one GPU per
    process (``LOCAL_RANK``), gloo on CPU. A plain ``python train.py`` initializes nothing."""
    device = config.device_of(device)
    if int(os.environ.get("WORLD_SIZE", "1")) == 1:
        return Ranks(), device
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device.startswith("cuda"):
        device = f"cuda:{local}"
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return Ranks(dist.get_rank(), dist.get_world_size(), local), device


def train_one(cfg: TrainConfig, ranks: Ranks | None = None, device=None) -> Path:
    """Train one seed on its dataset; returns the run directory."""
    config.setup_process(cfg.threads)
    return fit(cfg, config.load_episodes(cfg), ranks, device)


def compiled(fn, what: str):
    """``torch.compile(fn)`` for the training steps; with gradients off (validation, encoding)
    ``fn`` itself runs. If the first compiled call fails (e.g. no C++ compiler), a warning
    and ``fn`` from then on: the same math, only slower."""
    fast, works = torch.compile(fn, dynamic=False), None

    def call(*args, **kw):
        nonlocal works
        if works is False or not torch.is_grad_enabled():
            return fn(*args, **kw)
        if works:
            return fast(*args, **kw)
        try:
            out, works = fast(*args, **kw), True
        except Exception as e:  # any compiler failure; fn re-raises real errors
            why = (str(e).splitlines() or [""])[0]
            print(f"warning: torch.compile of {what} failed ({type(e).__name__}: {why}); "
                  "training eagerly (--no-compile)")  # fmt: skip
            out, works = fn(*args, **kw), False
        return out

    return call


def fit(cfg: TrainConfig, episodes: list[data.Episode], ranks=None, device=None) -> Path:
    """Both stages on ``episodes`` into a new run directory (or ``cfg.resume``)."""
    ranks = ranks or Ranks()
    device = device or config.device_of(cfg.device)
    torch.manual_seed(cfg.seed + ranks.rank)  # dropout; the weights start as rank 0's
    config.sync(cfg, episodes[0].observations.shape[-1], episodes[0].actions.shape[-1])
    prior.check_compatible(cfg.prior, cfg.rqvae)
    train_eps, val_eps = data.split_episodes(episodes, cfg.val_frac, cfg.seed)
    L, c, g = cfg.macro_len, cfg.context_len, cfg.gamma
    sampler = data.ChunkSampler(train_eps, L, c, g, absorbing=cfg.absorbing)
    norm = sampler.normalizer
    val_sampler = data.ChunkSampler(val_eps or train_eps, L, c, g, norm, cfg.absorbing)
    val_chunk = val_sampler.sample(2048, np.random.default_rng(12345))
    st = data.dataset_stats(episodes)
    if ranks.main and cfg.bf16 and device == "cpu" and not config.cpu_has_bf16():
        print("warning: bf16 on a CPU without bf16 units (AMX / AVX512-BF16) is emulated, "
              "13-26x slower than fp32 (the default on this CPU: --no-bf16)")  # fmt: skip
    if ranks.main:
        print(
            f"{cfg.env} {cfg.dataset}: {st['episodes']} episodes, {st['transitions']} steps "
            f"({len(train_eps)} train / {len(val_eps)} val episodes), device {device}, "
            + ("bf16 autocast" if cfg.bf16 else "fp32")
            + (f", {ranks.world} processes (batch size per process)" if ranks.world > 1 else "")
        )
    name = f"{cfg.env}__{cfg.exp_name}__{cfg.seed}__{int(time.time())}"
    run = Path(cfg.resume) if cfg.resume else Path(cfg.run_dir) / ranks.share(name)
    logger = None
    if ranks.main:  # rank 0 alone writes the run folder
        run.mkdir(parents=True, exist_ok=True)
        config.save_config(cfg, run)
        logger = Logger(run)
    job = Job(cfg, run, logger, device, ranks)
    saved = {"normalizer": norm.state_dict(), "dataset": cfg.dataset}
    to = lambda ch: (ch.tokens.to(device), ch.pad.to(device), ch.valid.to(device))

    # stage 1: RQ-VAE. torch.compile only in one process: DDP syncs gradients in its forward
    fast = cfg.compile and ranks.world == 1
    rq = rqvae.RQVAE(cfg.rqvae, norm.mean, norm.std).to(device)
    if fast:  # the model's forward calls its losses; logs and the codebook step stay eager
        rq.losses = compiled(rq.losses, "the RQ-VAE's losses")

    def rq_step(net, rng, gen, B):
        return rqvae.training_forward(rq, *to(sampler.sample(B, rng)), gen, net)

    def rq_val():
        return rq(*to(val_chunk))[1].logs

    train_stage(job, "rqvae", rq, rq_step, rq_val, cfg.stage1, saved)
    rq.eval().requires_grad_(False)

    # stage 2: prior on the frozen RQ-VAE's codes (per batch; in long runs a table of them)
    lay = cfg.rqvae.layout
    c, o, act = cfg.context_len, lay.obs, lay.act
    tab = sampler.table
    rows = tab.token_rows()
    gl_stats = prior.return_stats(tab.GL[rows])
    r_stats = prior.return_stats(tab.rew[tab.step_rows()])
    both = np.stack([tab.GL[rows], tab.G[rows]], -1)  # env units
    value_stats = (both.mean(0).tolist(), np.maximum(both.std(0), 1e-3).tolist())
    pr = prior.build(cfg.prior, norm.mean[o], norm.std[o], gl_stats, r_stats, value_stats)
    pr = pr.to(device)
    mean_o = torch.as_tensor(norm.mean[o], device=device)
    std_o = torch.as_tensor(norm.std[o], device=device)
    val_tokens, val_pad, val_valid = to(val_chunk)
    val_codes = rq.encode(val_tokens, val_pad)
    # each chunk's codes are encoded the first time a batch draws it, then looked up
    table = CodeTable(len(sampler), cfg.rqvae)

    pr_loss = compiled(prior.loss, "the prior's loss") if fast else prior.loss

    def prior_batch(tokens, pad, valid, codes, rewards, later, net=pr):
        obs = tokens[:, c, o] * std_o + mean_o  # the current observation, env units
        raw = None  # the tokens in env units, for what the prior reads beside its codes
        if cfg.prior.reads_seen or cfg.prior.value_loss > 0:
            raw = norm.unnormalize(tokens)
        known = None  # [G^(L), o, r_1..r_L, o_2..o_L] in env units, for a prior that reads them
        if cfg.prior.reads_seen:
            known = data.seen_features(lay, raw, rewards, later)
        acts = tokens[:, c, act] if cfg.prior.action_loss > 0 else None  # normalized
        current = None  # the current token's macro-action, G^(L) and G, env units (value_loss)
        if cfg.prior.value_loss > 0:
            now = raw[:, c]
            current = (now[:, act], torch.stack([now[:, lay.GL], now[:, lay.G]], -1))
        return pr_loss(net, codes, pad, obs, valid & ~pad, known, acts, current)

    def pr_step(net, rng, gen, B):
        idx = sampler.sample_index(B, rng)
        chunk = sampler.chunk_of(idx)
        tokens, pad, valid = to(chunk)
        with torch.autocast(torch.device(device).type, enabled=False):
            codes = table.codes(rq, idx, tokens, pad)  # fp32: the codes the planner will see
        steps = chunk.rewards.to(device), chunk.step_obs.to(device)
        out = prior_batch(tokens, pad, valid, codes, *steps, net)
        return out["loss"], out

    val_steps = val_chunk.rewards.to(device), val_chunk.step_obs.to(device)
    pr_val = lambda: prior_batch(val_tokens, val_pad, val_valid, val_codes, *val_steps)
    saved_pr = {**saved, "rqvae_file": str(run / "rqvae.pt")}  # the stage-1 file it used
    train_stage(job, "prior", pr, pr_step, pr_val, cfg.stage2, saved_pr)
    if logger:
        logger.tb.close()
    return run


class CodeTable:
    """The frozen RQ-VAE's codes of the chunks stage 2 has drawn, indexed like
    ``sampler.chunk_of``: a batch encodes only its chunks not drawn before. A chunk's codes
    depend only on the chunk, so this is per-batch encoding without the repeats (the ``cpu``
    preset's 6000 x 256 draws from Hopper's 1M chunks encode 0.78M, not 1.5M). Int16 on the
    CPU (int32 for K > 2^15): 16 MB for Hopper's 1M chunks at D = 1."""

    def __init__(self, n: int, cfg: rqvae.RQVAEConfig):
        dtype = torch.int16 if cfg.codebook_size <= 2**15 else torch.int32
        self.table = torch.zeros((n, cfg.seq_len, cfg.depth), dtype=dtype)
        self.have = torch.zeros(n, dtype=torch.bool)

    @torch.no_grad()
    def codes(self, rq: rqvae.RQVAE, idx, tokens, pad) -> torch.Tensor:
        """Chunk indices ``idx`` ``(B,)`` and their tokens ``(B, T, F)`` / pad ``(B, T)`` on the
        model's device -> codes ``(B, T, D)`` long, on that device."""
        idx = torch.as_tensor(idx)
        new = ~self.have[idx]
        if bool(new.any()):
            fresh = new.to(tokens.device)
            self.table[idx[new]] = rq.encode(tokens[fresh], pad[fresh]).to("cpu", self.table.dtype)
            self.have[idx[new]] = True
        return self.table[idx].to(tokens.device).long()


MODEL_FIELDS = (
    "env",
    "dataset",
    "data_size",
    "preset",
    "seed",
    "pomdp",
    "macro_len",
    "context_len",
    "gamma",
    "absorbing",
    "bf16",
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
    config.reject_derived(argv)
    saved = config.load_config(run)
    cfg = tyro.cli(TrainConfig, default=saved, args=argv)
    diff = [k for k in MODEL_FIELDS if getattr(cfg, k) != getattr(saved, k)]
    if diff:
        raise ValueError(
            f"--resume {run}: the run was made with other {', '.join(diff)}; "
            "drop those flags or start a new run"
        )
    cfg.resume, cfg.seeds = run, 1
    if not any(a.startswith("--stop-after") for a in argv):
        cfg.stop_after = 0  # a resumed run trains to the end unless told otherwise
    config.check(cfg)
    return cfg


def main(cfg: TrainConfig) -> list[Path]:
    t0 = time.time()
    ranks, device = init_ranks(cfg.device)
    runs = []
    try:
        for i in range(max(1, cfg.seeds)):
            one = dataclasses.replace(cfg, seed=cfg.seed + i)
            run = train_one(one, ranks, device)
            runs.append(run)
            if ranks.main:
                print(f"trained {run} in {(time.time() - t0) / 60:.1f} min")
            if not cfg.skip_eval and ranks.main:
                evaluate.evaluate(run, one.eval, device=device)
    except Stopped as e:
        if ranks.main:
            print(e)
        return runs
    finally:
        if ranks.world > 1:
            dist.barrier()
            dist.destroy_process_group()
    if not cfg.skip_eval and len(runs) > 1 and ranks.main:
        aggregate(
            runs,
            Path(cfg.run_dir) / f"{cfg.env}__{cfg.exp_name}__seeds{cfg.seed}-"
            f"{cfg.seed + len(runs) - 1}",
        )
    if ranks.main:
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
