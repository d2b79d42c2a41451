"""The diagnostics in bench/ run on a tiny run through public APIs (tyro configs)."""

import importlib.util
import math
from pathlib import Path

import pytest
import torch

import collect
import data
import train

ROOT = Path(__file__).resolve().parents[1]


def bench(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "bench" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("bench")
    torch.manual_seed(0)
    eps = collect.rollout("hopper", [collect.Actor(11, 3, hidden=16)], [0.0], None, 4, 4, seed=0)
    data.write_minari(data.local_id("hopper", "medium"), eps, d / "data")
    args = ["--env", "hopper", "--preset", "tiny", "--data-dir", str(d / "data"),
            "--run-dir", str(d / "runs"), "--skip-eval"]  # fmt: skip
    return train.main(train.parse(args))[0]


def test_q_check_scores_the_executed_choice(tiny_run, tmp_path):
    q = bench("q_check")
    out = q.main(q.QCheckConfig(str(tiny_run), episodes=3, pause_at=(3, 6), horizon=4,
                                out=str(tmp_path / "q.npz")))  # fmt: skip
    assert out["states"] > 0 and out["root_children"] >= 1
    lo, hi = out["Q_best_child"], out["Q_executed"]
    assert hi <= lo + 1e-9  # the executed choice is one of the root children
    assert math.isfinite(out["Q_greedy"]) and (tmp_path / "q.npz").is_file()


def test_value_check_runs(tiny_run, capsys):
    v = bench("value_check")
    v.main(v.ValueCheckConfig(str(tiny_run), chunks=64, candidates=4))
    assert "corr(predicted score of the real stack" in capsys.readouterr().out
