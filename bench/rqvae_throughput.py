"""RQ-VAE encode + decode throughput and peak memory at batch 512 (a benchmark, not a test).

    python bench/rqvae_throughput.py [--presets cpu paper] [--batch 512] [--repeats 5]

Hopper-sized tokens (obs 11, act 3, L 3, c 6), random weights, eval mode, no grad. Peak
memory is the process's resident-set high-water mark (CPU) or torch's allocator peak (CUDA).
Each preset runs in its own process so that one's peak does not hide the other's.
"""

import json
import resource
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import rqvae  # noqa: E402


def run_one(preset: str, batch: int, repeats: int, device: str) -> dict:
    cfg = rqvae.RQVAEConfig(obs_dim=11, act_dim=3, **rqvae.RQVAE_PRESETS[preset])
    model = rqvae.RQVAE(cfg).to(device).eval()
    tokens = torch.randn(batch, cfg.seq_len, cfg.feat_dim, device=device)
    pad = torch.zeros(batch, cfg.seq_len, dtype=torch.bool, device=device)
    obs = torch.randn(batch, cfg.obs_dim, device=device)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with torch.no_grad():
        model.decode(model.encode(tokens, pad), pad, obs)  # warm-up
        if device == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        t0 = time.perf_counter()
        for _ in range(repeats):
            model.decode(model.encode(tokens, pad), pad, obs)
        if device == "cuda":
            torch.cuda.synchronize()
        dt = (time.perf_counter() - t0) / repeats
    peak = (
        torch.cuda.max_memory_allocated() / 2**20
        if device == "cuda"
        else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    )
    return {
        "preset": preset, "device": device, "batch": batch, "threads": torch.get_num_threads(),
        "seconds_per_batch": dt, "chunks_per_second": batch / dt, "peak_mib": peak,
        "rss_growth_mib": (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024,
        "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
    }  # fmt: skip


@dataclass
class ThroughputConfig:
    presets: tuple[str, ...] = ("cpu", "paper")
    """RQ-VAE presets to measure, each in a fresh process (clean peak memory)."""
    batch: int = 512
    repeats: int = 5
    one: bool = False
    """(internal) measure the first preset in this process and print JSON."""


def main(args: ThroughputConfig):
    device = "cuda" if torch.cuda.is_available() else "cpu"
    if args.one:
        print(json.dumps(run_one(args.presets[0], args.batch, args.repeats, device)))
        return
    for preset in args.presets:
        cmd = [sys.executable, __file__, "--one", "--presets", preset,
               "--batch", str(args.batch), "--repeats", str(args.repeats)]  # fmt: skip
        out = subprocess.run(cmd, capture_output=True, text=True, check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(
            f"{r['preset']:>6} ({r['params_m']:.2f}M params, {r['device']}, "
            f"{r['threads']} threads): {r['chunks_per_second']:.0f} chunks/s "
            f"({1000 * r['seconds_per_batch']:.0f} ms per batch of {r['batch']}), "
            f"peak {r['peak_mib']:.0f} MiB"
        )


if __name__ == "__main__":
    main(tyro.cli(ThroughputConfig))
