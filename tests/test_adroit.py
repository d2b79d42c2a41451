"""Adroit from the committed DAPG policies: expert / cloned / human data, presets, one command."""

import dataclasses
import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import collect
import config
import data
import envs
import evaluate
import train

ROOT = Path(__file__).resolve().parents[1]


def test_dapg_policy_is_the_documented_forward_pass():
    """One observation through the stored pen policy, written out element by element."""
    pi = collect.DapgPolicy.load("pen")
    p = {
        k: np.asarray(v, np.float64)
        for k, v in np.load(collect.POLICY_DIR / "pen/dapg.npz").items()
    }
    obs = np.random.default_rng(0).normal(size=45)
    x = [(obs[i] - p["in_shift"][i]) / (p["in_scale"][i] + 1e-8) for i in range(45)]
    for W, b in (("W0", "b0"), ("W1", "b1")):
        x = [math.tanh(sum(p[W][j, i] * x[i] for i in range(len(x))) + p[b][j])
             for j in range(len(p[b]))]  # fmt: skip
    out = [sum(p["W2"][j, i] * x[i] for i in range(len(x))) + p["b2"][j] for j in range(24)]
    mean = np.array(out) * p["out_scale"] + p["out_shift"]
    np.testing.assert_allclose(pi.mean(obs[None])[0], mean, rtol=1e-10, atol=1e-10)
    g = torch.Generator().manual_seed(3)
    eps = torch.randn((1, 24), generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    noisy = np.clip(mean + np.exp(p["log_std"]) * eps.numpy()[0], -1, 1)
    np.testing.assert_allclose(pi.act(obs[None], g)[0], noisy, rtol=1e-10)


@pytest.fixture(scope="module")
def door_data(tmp_path_factory):
    d = tmp_path_factory.mktemp("door")
    cfg = collect.CollectConfig(env="door", dataset="all", size=400, clone_steps=50,
                                num_envs=2, data_dir=str(d))  # fmt: skip
    return cfg, collect.build_datasets(cfg)


def test_expert_cloned_and_human_datasets_read_back_as_their_statistics(door_data):
    cfg, report = door_data
    assert set(report) == {"expert", "cloned", "human"}
    demos = collect.door_human_demos()
    assert len(demos) == 25 and all(len(e) < 300 for e in demos)
    for name, rep in report.items():
        eps = data.load_dataset(name, "door", cfg.data_dir, cfg.size)
        row = rep["regimes"]["0.0"]
        assert row["episodes"] == len(eps) and row["transitions"] == sum(len(e) for e in eps)
        assert 0.0 <= row["success"] <= 1.0
        score = envs.normalized_score("door", [e.rewards.sum() for e in eps]).mean()
        assert abs(score - row["score_mean"]) < 1e-3
        # scored over the evaluation's 200 steps, what the data's behaviour gets in an episode
        first = envs.normalized_score("door", [e.rewards[:200].sum() for e in eps]).mean()
        assert abs(first - row["score_horizon_mean"]) < 1e-3
    human = report["human"]["regimes"]["0.0"]  # demonstrations run past the horizon, door open
    assert human["score_horizon_mean"] < human["score_mean"] - 1.0
    expert = report["expert"]["regimes"]["0.0"]
    assert expert["score_horizon_mean"] == pytest.approx(expert["score_mean"])
    # a stats.json from before the horizon score is recomputed from the episodes, not trusted
    path = Path(cfg.data_dir) / data.local_id("door", "human", cfg.size) / "stats.json"
    old = json.loads(path.read_text())
    for r in old["regimes"].values():
        del r["score_horizon_mean"]
    path.write_text(json.dumps(old))
    again = collect.dataset_stats("door", "human", cfg.size, cfg.data_dir)["regimes"]["0.0"]
    assert again["score_horizon_mean"] == pytest.approx(human["score_horizon_mean"])
    assert again["success"] == human["success"]  # what the file knew is kept
    assert "score_horizon_mean" in path.read_text()
    assert collect.dataset_stats("door", "human", 123, cfg.data_dir) is None
    expert = data.load_dataset("expert", "door", cfg.data_dir, cfg.size)
    assert len(expert) == 2 and all(len(e) == 200 for e in expert)  # the v1 horizon
    cloned = data.load_dataset("cloned", "door", cfg.data_dir, cfg.size)
    n_demo = sum(len(e) not in (200,) for e in cloned)  # demonstrations keep their own lengths
    assert n_demo == 25 and len(cloned) == 25 + 1  # half demonstrations, half clone rollouts


def test_pomdp_masks_are_zero_in_the_training_data(door_data):
    cfg, _ = door_data
    tc = config.preset_config("tiny", "door", "expert")
    tc.data_dir, tc.data_size, tc.pomdp = cfg.data_dir, cfg.size, True
    eps = config.load_episodes(tc)
    idx = list(envs.get_spec("door").pomdp_mask)
    assert all(np.all(e.observations[:, idx] == 0) for e in eps)
    tc.pomdp = False
    assert any(np.any(e.observations[:, idx] != 0) for e in config.load_episodes(tc))


@pytest.mark.parametrize("preset", ["cpu", "paper"])
@pytest.mark.parametrize("dataset", ["expert", "cloned"])
def test_adroit_presets_plan_over_distinct_completions(preset, dataset):
    cfg = config.preset_config(preset, "door", dataset)
    assert cfg.rqvae.depth == config.ADROIT_DEPTH[dataset] == cfg.prior.depth
    assert cfg.planner.n_completions == 4 and cfg.planner.keep_frac == 0.1
    assert cfg.eval.episodes == config.ADROIT_EPISODES == 50  # one regime: 50, not MuJoCo's 5
    # the paper's Adroit model size on both presets: width 256, 4 layers (MuJoCo cpu: 128, 2)
    assert {cfg.rqvae.width, cfg.prior.width, cfg.rqvae.n_layer, cfg.prior.n_layer} == {256, 4}
    hopper = config.preset_config(preset, "hopper")
    assert (
        hopper.prior.n_layer == 4
        if preset == "paper"
        else (hopper.prior.width, hopper.prior.n_layer) == (128, 2)
    )
    # the paper's score on Adroit and with the paper preset; the prior penalty on MuJoCo cpu
    assert cfg.planner.prior_weight == 0.0
    assert hopper.planner.prior_weight == (1.0 if preset == "cpu" else 0.0)
    # the paper's discount on Adroit, on Walker2d and with the paper preset; a longer one on
    # Hopper cpu, per dataset (and the env's for a file of other data)
    assert cfg.gamma == cfg.planner.gamma == 0.99
    assert hopper.gamma == hopper.planner.gamma == (0.998 if preset == "cpu" else 0.99)
    for dataset, gamma in [("medium-replay", 0.998), ("medium-expert", 0.995), ("x.hdf5", 0.998)]:
        other = config.preset_config(preset, "hopper", dataset)
        assert other.gamma == other.planner.gamma == (gamma if preset == "cpu" else 0.99)
    parsed = train.parse(["--env", "hopper", "--dataset", "medium-expert", "--preset", preset])
    assert parsed.gamma == parsed.planner.gamma == (0.995 if preset == "cpu" else 0.99)
    walker = config.preset_config(preset, "walker2d")
    assert walker.gamma == walker.planner.gamma == 0.99
    # J = 4 completions of distinct depth-1 codes: 64 root candidates, kappa keeps 7 of them
    assert collect_keep(cfg) == 7
    with pytest.raises(ValueError, match="all the same stack"):
        train.parse(["--env", "door", "--dataset", dataset, "--preset", preset,
                     "--rqvae.depth", "1"])  # fmt: skip


def collect_keep(cfg):
    import mcts

    return mcts.keep_count(cfg.planner.n_coarse * cfg.planner.n_completions, cfg.planner.keep_frac)


def test_one_command_builds_pen_expert_trains_and_scores(tmp_path, monkeypatch):
    args = ["--env", "pen", "--preset", "tiny", "--dataset", "expert", "--data-size", "300",
            "--data-dir", str(tmp_path / "data"), "--run-dir", str(tmp_path / "runs")]  # fmt: skip
    run = train.main(train.parse(args))[0]
    res = json.loads((run / "eval/results.json").read_text())
    assert 0.0 <= res["settings"]["default"]["success_rate"] <= 1.0
    assert (tmp_path / "data" / data.local_id("pen", "expert", 300) / "stats.json").is_file()
    # the fully observed run in the masked env: the agent sees zeros where the mask is
    seen = []
    decide = evaluate.decide
    monkeypatch.setattr(evaluate, "decide", lambda run, hist, live, t, *a: (
        seen.append(hist.obs[live, t].copy()), decide(run, hist, live, t, *a))[1])  # fmt: skip
    settings = config.EvalSettings(episodes=2, max_steps=6, masked=True)
    monkeypatch.setattr(evaluate, "BC_STEPS", 50)  # the BC column's clone, quickly
    out = evaluate.evaluate(run, settings, compare=["tree_depth=0", evaluate.BC])
    mask = list(envs.get_spec("pen").pomdp_mask)
    assert seen and all((o[:, mask] == 0).all() for o in seen)
    assert (
        out["episodes_key"]["masked"] and (run / "eval/masked/compare__tree_depth-0__bc").is_dir()
    )
    seen.clear()  # the unmasked evaluation of the same episodes is another one
    plain = evaluate.evaluate(
        run, dataclasses.replace(settings, masked=False), compare=["tree_depth=0"]
    )
    assert "masked" not in plain["episodes_key"] and not all((o[:, mask] == 0).all() for o in seen)
    # does any history help: a clone with the last steps against the memoryless one
    spec = importlib.util.spec_from_file_location("hc", ROOT / "bench/history_clone.py")
    hc = importlib.util.module_from_spec(spec)
    sys.modules["hc"] = hc
    spec.loader.exec_module(hc)
    res = hc.main(hc.HistoryConfig(str(run), history=2, episodes=2, steps=20))
    assert set(res["scores"]) == {"memoryless", "history 2"}
    blind = hc.main(hc.HistoryConfig(str(run), history=2, episodes=2, steps=20, rewards=False))
    assert blind["scores"]["memoryless"] == res["scores"]["memoryless"]  # it never saw rewards
    assert (run / "eval/history_clone_no_rewards/results.md").is_file()
    other = hc.main(hc.HistoryConfig(str(run), history=2, episodes=2, steps=20, clone_draw=1))
    assert other["clone_seed"] == 1 and (run / "eval/history_clone_draw1/results.json").is_file()
    pooled = hc.main(hc.HistoryConfig(str(run), history=2, summary=2))  # draws 0 and 1, saved
    want = [np.mean(np.subtract(r["scores"]["history 2"], r["scores"]["memoryless"]))
            for r in (res, other)]  # fmt: skip
    np.testing.assert_allclose(pooled["per_draw_diff"], want)
    assert pooled["mean_diff"] == pytest.approx(np.mean(want))
    with pytest.raises(FileNotFoundError, match="--clone-draw 2"):
        hc.main(hc.HistoryConfig(str(run), history=2, summary=3))
    # goal_leak: the probe of the goal on the data against the agent's own states, on a
    # POMDP copy of this run's config (it reads the config, the data and the clone only)
    pomdp = tmp_path / "pen-pomdp"
    pomdp.mkdir()
    saved = json.loads((run / "config.json").read_text())
    (pomdp / "config.json").write_text(json.dumps({**saved, "pomdp": True}))
    spec = importlib.util.spec_from_file_location("gl", ROOT / "bench/goal_leak.py")
    gl = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gl)
    leak = gl.main(gl.LeakConfig(str(pomdp), before=4, episodes=2))
    assert len(leak["r2"]) == 4 and all(np.isfinite(v).all() for v in leak["r2"].values())
    assert (pomdp / "eval/goal_leak/results.md").is_file() and (pomdp / "bc.pt").is_file()
    with pytest.raises(ValueError, match="for pen POMDP runs"):
        gl.main(gl.LeakConfig(str(run)))
    again = evaluate.evaluate(run, settings, compare=["tree_depth=0"])  # beside its results
    assert all(v["returns"] == out["settings"][k]["returns"] for k, v in again["settings"].items())
    assert all(len(v) == 2 and np.isfinite(v).all() for v in res["scores"].values())
    eps = data.load_dataset("expert", "pen", str(tmp_path / "data"), 300)
    e = eps[0]
    feats = hc.history_episodes([e], 2)[0].observations  # the training features
    o, a, r = e.observations[None], e.actions[None], e.rewards[None].astype(np.float32)
    for t in (0, 1, 5):  # ... are what the rollout builds from its logs
        np.testing.assert_allclose(feats[t], hc.stack_history(o, a, r, t, 2)[0], rtol=1e-6)
    assert feats.shape[1] == 45 + 2 * (45 + 24 + 1) and (feats[0, 45:] == 0).all()
    # --reward-block: each past reward is its block's sum, blocks counted back from t
    summed = hc.history_episodes([e], 4, block=3)[0].observations
    per_step = hc.history_episodes([e], 4)[0].observations
    t, width = 7, 45 + 24 + 1
    past_r = lambda x: x[t, 45:].reshape(4, width)[:, -1]
    np.testing.assert_allclose(past_r(per_step), r[0, [6, 5, 4, 3]], rtol=1e-6)
    block = [r[0, 4:7].sum()] * 3 + [r[0, 3]]  # steps 6-4, then 3 (the window ends there)
    np.testing.assert_allclose(past_r(summed), block, rtol=1e-5)
    assert np.array_equal(np.delete(summed, np.s_[45 + width - 1 :: width], 1),
                          np.delete(per_step, np.s_[45 + width - 1 :: width], 1))  # fmt: skip
    # --obs-block: the past observations only at the block starts t-3, t-6, ..
    sparse = hc.history_episodes([e], 4, obs_block=3)[0].observations
    past_o = lambda x: x[t, 45:].reshape(4, width)[:, :45]
    np.testing.assert_allclose(past_o(sparse)[2], o[0, t - 3], rtol=1e-6)
    assert (past_o(sparse)[[0, 1, 3]] == 0).all() and (past_o(per_step)[[0, 1, 3]] != 0).any()
    np.testing.assert_array_equal(past_r(sparse), past_r(per_step))


def test_adroit_table_trains_the_missing_cell_and_reports_success(door_data, tmp_path, monkeypatch):
    monkeypatch.setattr(evaluate, "BC_STEPS", 50)  # the BC column's clone, quickly
    spec = importlib.util.spec_from_file_location("tables", ROOT / "bench/tables.py")
    t = importlib.util.module_from_spec(spec)
    sys.modules["tables"] = t
    spec.loader.exec_module(t)
    cfg, report = door_data
    kw = dict(tasks=("door",), settings=("expert-pomdp",), preset="tiny", data_size=400,
              episodes=2, max_steps=8, data_dir=cfg.data_dir, run_dir=str(tmp_path))  # fmt: skip
    (row,) = t.main(t.TablesConfig("adroit", **kw))["rows"]
    (run,) = tmp_path.glob("door__expert-pomdp__0__*")
    assert config.load_config(run).pomdp
    assert set(row) >= {"I-TAP", "H = 0", "BC", "I-TAP - BC", "one sample", "expert", "success"}
    pi, _ = evaluate.memoryless_clone(run)  # the clone learned from the masked data
    mask = list(envs.get_spec("door").pomdp_mask)
    assert (pi.obs_mean[mask] == 0).all() and (pi.obs_mean != 0).any()
    assert all(0.0 <= v <= 1.0 for v in row["success"].values())
    # the expert column: the DAPG mean action, full observations, on the evaluation's episodes
    res = json.loads((run / "eval/tables/results.json").read_text())
    pi, returns = collect.DapgPolicy.load("door"), []
    for seed in res["episodes_key"]["seeds"]:
        env = envs.make_env("door", 0.0)
        obs, total = env.reset(seed=seed)[0], 0.0
        for _ in range(8):
            obs, r, *_ = env.step(np.clip(pi.mean(obs[None])[0], -1, 1))
            total += r
        returns.append(total)
    assert row["expert"][0] == pytest.approx(envs.normalized_score("door", returns).mean())
    gap = row["I-TAP"][0] - row["expert"][0]
    assert row["I-TAP - expert"][0] == pytest.approx(gap)
    # a POMDP cell also has the expert given the masked observations: other actions
    assert row["expert, masked"][0] != pytest.approx(row["expert"][0])
    assert row["dataset"] == pytest.approx(report["expert"]["regimes"]["0.0"]["score_horizon_mean"])
    assert row["paper"] == "95.05 ± 3.12"
    # the dataset column is the data's score over the evaluation's horizon, not whole episodes
    (cloned,) = t.cells(t.TablesConfig("adroit", **{**kw, "settings": ("cloned",)}))
    want = report["cloned"]["regimes"]["0.0"]
    assert t.dataset_scores(cloned, t.TablesConfig("adroit", **kw)) == {
        0.0: pytest.approx(want["score_horizon_mean"])
    }
    assert want["score_horizon_mean"] != pytest.approx(want["score_mean"])
    again = t.main(t.TablesConfig("adroit", **kw, train=False))["rows"]  # reused, not retrained
    assert again == [row] and len(list(tmp_path.glob("door__*"))) == 1
    # the context probe's hidden variable on a POMDP run: the masked channels, unmasked
    spec = importlib.util.spec_from_file_location("context_probe", ROOT / "bench/context_probe.py")
    cp = importlib.util.module_from_spec(spec)
    sys.modules["context_probe"] = cp
    spec.loader.exec_module(cp)
    loaded = config.load_run(run)
    ch, target, names = cp.held_out_chunks(loaded.cfg, loaded.norm, 16)
    mask = list(envs.get_spec("door").pomdp_mask)
    assert names == [f"obs[{i}] (masked)" for i in mask] and target.shape == (16, len(mask))
    lay = loaded.cfg.rqvae.layout
    assert (
        ch.tokens[:, loaded.cfg.context_len, lay.obs][:, mask] * loaded.norm.std[lay.obs][mask]
        + loaded.norm.mean[lay.obs][mask]
    ).abs().max() < 1e-4  # the agent does not see them
    assert np.abs(target).max() > 0
