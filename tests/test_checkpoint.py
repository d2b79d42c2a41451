"""The trained model shipped in ``checkpoints/hopper-medium`` loads with the current code, is
the default preset's, and plans (README quick start; retrain it when the default changes)."""

from pathlib import Path

import numpy as np
import torch
from test_train import tiny_args

import collect
import config
import data
import envs
import evaluate
import train

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "hopper-medium"


def test_the_shipped_model_is_the_default_and_plans_a_decision(monkeypatch, capsys):
    run = config.load_run(SHIPPED)
    printed = capsys.readouterr().out
    assert "warning" not in printed, (
        f"{SHIPPED}/config.json lacks settings added since it was exported ({printed.strip()}); "
        "write it anew: config.save_config(config.load_config(run), run), run = that folder"
    )
    monkeypatch.setattr(config, "cpu_has_bf16", lambda: False)  # trained in fp32 (AVX2 VM)
    default = train.parse(["--env", "hopper"])
    for k in train.MODEL_FIELDS:
        assert getattr(run.cfg, k) == getattr(default, k), (
            f"{SHIPPED} was trained with another {k} than the default's; retrain and export it "
            "(checkpoints/README.md)"
        )
    assert run.cfg.planner == default.planner, (
        f"{SHIPPED}/config.json plans with other settings than the default's; write the "
        "default planner into it"
    )
    L = run.cfg.macro_len
    batch = envs.EnvBatch("hopper", [2.5])
    hist = evaluate.History.start(batch, [0], 12, L)
    for t in (0, L, 2 * L):  # a few decisions, so that the context fills in
        d = evaluate.decide(run, hist, np.array([0]), t, run.cfg.planner,
                            evaluate.planner_generators([0]))  # fmt: skip
        actions = d.plan.actions.numpy()
        assert actions.shape == (1, L, 3) and np.isfinite(actions).all()
        assert np.abs(actions).max() <= 1.0
        for j in range(L):
            hist.step(batch, np.array([0]), actions[:, j], t + j)
    batch.close()


def test_an_exported_run_evaluates_like_the_run(tmp_path):
    eps_dir = tmp_path / "data"
    torch.manual_seed(0)
    eps = collect.rollout("hopper", [collect.Actor(11, 3, hidden=16)], [0.0], None, 3, 3, seed=0)
    data.write_minari(data.local_id("hopper", "medium"), eps, eps_dir)
    run = train.main(train.parse(tiny_args(eps_dir, tmp_path / "runs", "--eval.regimes", "0")))[0]
    out = config.export_run(run, tmp_path / "shipped")
    assert (out / "prior.pt").stat().st_size < (run / "prior.pt").stat().st_size  # no optimizer
    a = evaluate.evaluate(run, config.load_config(run).eval)["settings"]["default"]["returns"]
    b = evaluate.evaluate(out, config.load_config(out).eval)["settings"]["default"]["returns"]
    assert a == b
