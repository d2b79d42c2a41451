"""Training throughput of 1 vs N torchrun processes (DDP, gloo on the CPU; not a test).

    python bench/ddp_throughput.py [--nprocs 1 2] [--steps 200] [--preset cpu]

Writes a small Hopper dataset (random-policy rollouts, D4RL layout) to a temp folder, then
for each process count runs ``torchrun --standalone --nproc_per_node N train.py`` for
``--steps`` stage-1 steps (batch size per process as in the preset, one torch thread per
process) and reads the chunks per second that ``train.py`` prints at the end of the stage.
On a CPU machine this is a stand-in for several GPUs: it checks that the processes work in
parallel, not how a GPU node scales.
"""

import json
import os
import re
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import collect  # noqa: E402
import data  # noqa: E402


@dataclass
class DDPThroughputConfig:
    nprocs: tuple[int, ...] = (1, 2)
    steps: int = 200
    """Stage-1 optimizer steps per measurement."""
    preset: str = "cpu"
    out: str = "bench/results/ddp_throughput.json"


def write_dataset(path: Path) -> None:
    torch.manual_seed(0)
    eps = collect.rollout("hopper", [collect.Actor(11, 3, hidden=16)], [0.0], None, 64, 32, 0)
    data.write_hdf5(eps, path)


def main(args: DDPThroughputConfig) -> dict:
    tmp = Path(tempfile.mkdtemp())
    write_dataset(tmp / "hopper.hdf5")
    results = {}
    for n in args.nprocs:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone",
               "--nproc_per_node", str(n), "train.py", "--preset", args.preset,
               "--dataset", str(tmp / "hopper.hdf5"), "--skip-eval",
               "--run-dir", str(tmp / f"runs{n}"),
               "--stage1.steps", str(args.steps), "--stage2.steps", "1", "--threads", "1",
               "--val-every", str(10**6), "--ckpt-every", str(10**6)]  # fmt: skip
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env, check=True)
        m = re.search(r"rqvae: \d+ steps in [\d.]+ min, (\d+) chunks/s", r.stdout)
        results[n] = float(m.group(1))
        print(f"{n} process(es): {results[n]:.0f} chunks/s")
    base = results[args.nprocs[0]]
    for n, v in results.items():
        print(f"{n} process(es): {v / base:.2f}x the chunks/s of {args.nprocs[0]}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"preset": args.preset, "steps": args.steps,
                                          "chunks_per_second": results}, indent=1))  # fmt: skip
    return results


if __name__ == "__main__":
    main(tyro.cli(DDPThroughputConfig))
