"""torchrun: two gloo processes on the CPU train one run whose ranks stay bit-identical."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.distributed as dist

import collect
import data
import train

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def d4rl_file(tmp_path_factory):
    torch.manual_seed(0)
    eps = collect.rollout("hopper", [collect.Actor(11, 3, hidden=16)], [0.0, 5.0], None, 4, 4, 0)
    path = tmp_path_factory.mktemp("ddp") / "hopper.hdf5"
    data.write_hdf5(eps, path)
    return path


def torchrun(*args):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node",
           "2", "train.py", *args]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=env, start_new_session=True)  # fmt: skip
    try:
        out, err = p.communicate(timeout=300)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)  # the launcher and both ranks, no orphans left
        out, err = p.communicate()
        pytest.fail("torchrun did not finish in 300 s (deadlock?):\n" + err[-4000:])
    assert p.returncode == 0, out[-2000:] + err[-4000:]
    return subprocess.CompletedProcess(cmd, p.returncode, out, err)


def tiny(d4rl_file, runs, *extra):
    return ["--preset", "tiny", "--dataset", str(d4rl_file), "--skip-eval",
            "--run-dir", str(runs), *extra]  # fmt: skip


@pytest.fixture(scope="module")
def full_run(d4rl_file, tmp_path_factory):
    runs = tmp_path_factory.mktemp("full")
    torchrun(*tiny(d4rl_file, runs))
    return runs


def test_two_ranks_write_one_run_with_identical_parameters_and_codebooks(full_run):
    (run,) = list(full_run.iterdir())  # exactly one run folder
    for stage in ("rqvae", "prior"):
        ck = torch.load(run / f"{stage}.pt", weights_only=True)
        assert ck["done"] and len(ck["rng"]) == 2  # one random state per rank
        a, b = ck["fingerprints"]  # every parameter and buffer (the codebook too), hashed
        assert a == b == train.fingerprint_state(ck["model"]["model"])


def test_the_priors_read_outs_are_synced_across_ranks(d4rl_file, tmp_path):
    """The action and value read-outs run inside the prior's forward, so DDP averages their
    gradients too: the ranks (which draw different batches) end with the same parameters."""
    torchrun(*tiny(d4rl_file, tmp_path, "--prior.action-loss", "1", "--prior.value-loss", "1"))
    (run,) = list(tmp_path.iterdir())
    ck = torch.load(run / "prior.pt", weights_only=True)
    assert "act_head.weight" in ck["model"]["model"]
    assert "value_head.0.weight" in ck["model"]["model"]
    a, b = ck["fingerprints"]
    assert a == b == train.fingerprint_state(ck["model"]["model"])


def test_a_resumed_two_process_run_continues_bit_identically(d4rl_file, full_run, tmp_path):
    r = torchrun(*tiny(d4rl_file, tmp_path, "--stop-after", "15"))
    (cut,) = list(tmp_path.iterdir())
    assert "stopped at step 15" in r.stdout
    ck = torch.load(cut / "rqvae.pt", weights_only=True)
    assert not ck["done"] and ck["step"] == 15 and not (cut / "prior.pt").exists()
    torchrun("--resume", str(cut))
    (full,) = list(full_run.iterdir())
    for stage in ("rqvae", "prior"):
        got = torch.load(cut / f"{stage}.pt", weights_only=True)
        ref = torch.load(full / f"{stage}.pt", weights_only=True)
        assert got["done"] and got["fingerprints"] == ref["fingerprints"]


def test_a_plain_run_initializes_nothing(d4rl_file, tmp_path):
    run = train.main(train.parse(tiny(d4rl_file, tmp_path)))[0]
    assert not dist.is_initialized()
    ck = torch.load(run / "prior.pt", weights_only=True)
    assert len(ck["rng"]) == 1 and len(ck["fingerprints"]) == 1
