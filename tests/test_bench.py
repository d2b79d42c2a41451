"""The diagnostics in bench/ run on a tiny run through public APIs (tyro configs)."""

import dataclasses
import importlib.util
import json
import math
import subprocess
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
import mcts
import prior
import train

ROOT = Path(__file__).resolve().parents[1]


def bench(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "bench" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up while it runs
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


def test_oracle_lookahead_is_the_policys_real_future():
    """The copy of the simulator sees the real future (force noise included): the L actions
    looked ahead are what the mean policy then does in the real env."""
    oc = bench("oracle_check")
    (mean, _), *_ = oc.behaviors("hopper", "medium").values()
    batch = envs.EnvBatch("hopper", [5.0, 2.5])
    batch.reset([3, 4])
    for _ in range(7):
        batch.step(mean(batch.obs))
    ahead = oc.lookahead("hopper", batch, np.arange(2), mean, 3)
    for k in range(3):
        np.testing.assert_allclose(mean(batch.obs), ahead[:, k], atol=1e-5)  # float32 rows
        batch.step(ahead[:, k])


def test_oracle_check_runs_the_chain(tiny_run):
    oc = bench("oracle_check")
    res = oc.main(oc.OracleConfig(str(tiny_run), episodes=1, regimes=("0", "5"), max_steps=12,
                                  chunks=64))  # fmt: skip
    chain = ["behavior (noisy)", "behavior (mean)", "codes (oracle)", "H = 0", "I-TAP"]
    assert list(res["scores"]) == chain
    for a, b in zip(chain[:-1], chain[1:]):  # the links are paired differences
        d = res["links"][f"{a} -> {b}"]["mean"]
        assert d == pytest.approx(res["scores"][b]["mean"] - res["scores"][a]["mean"])
    assert set(res["reconstruction"]) >= {"action (current)", "G (next)", "obs (next)"}
    assert all(np.isfinite(v["rmse"]) and v["rel"] > 0 for v in res["reconstruction"].values())
    assert (tiny_run / "eval/oracle/seed1/oracle.md").is_file()
    src = res["action_sources"]  # D = 1 here: its decode is the forward pass's reconstruction
    assert list(src) == ["the data", "D = 1", "unquantized z"] and src["the data"]["data"] == 0
    assert src["D = 1"]["data"] == pytest.approx(res["reconstruction"]["action (current)"]["rmse"])
    assert src["the data"]["mean"] > 0 and src["unquantized z"]["mean"] > 0  # the noise


def test_optimism_sets_the_executed_stacks_decoded_return_against_the_paid_one(tiny_run):
    """``bench/optimism.py``: the paid G^(L) is the discounted sum of the L rewards after the
    decision (none where the episode ended first); the predicted one is the tree's G^(L) of
    the root child the agent executed; optimism is their difference, episode by episode."""
    op = bench("optimism")
    r = np.tile(np.arange(10.0), (2, 1))
    paid = op.paid_returns(r, np.array([10, 5]), [0, 1], 3, 0.5, 3)
    assert paid[0] == 3 + 0.5 * 4 + 0.25 * 5 and np.isnan(paid[1])
    run = config.load_run(tiny_run)
    pcfg = dataclasses.replace(run.cfg.planner, tree_depth=2)
    seen = []

    def check(live, t, d):
        tree, stack = d.plan.tree, d.plan.stack.numpy()
        kids = tree.children(np.zeros(len(live), dtype=np.int64))
        for i, k in enumerate(kids):
            hit = [j for j in k if tree.valid[i, j] and (tree.stack[i, j] == stack[i]).all()]
            seen.append((op.chosen_returns(run, d)[source][i], tree.GL[i, hit[0]]))

    source = "code"
    evaluate.run_episodes(run, [0.0, 5.0], [0, 1], pcfg, 9, on_decision=check)
    assert len(seen) == 2 * 3
    np.testing.assert_allclose(*np.array(seen).T, rtol=1e-5, atol=1e-5)
    # with a value read-out (random weights here) and value=context, what the tree scored the
    # executed child with is the read-out's G^(L), and the bench reports both
    plain = run.model.prior
    cfg = dataclasses.replace(plain.cfg, value_loss=1.0, action_size=run.cfg.macro_len * 3)
    run.model.prior = prior.build(cfg).eval()
    run.model.prior.load_state_dict(plain.state_dict(), strict=False)
    source, seen[:] = "context", []
    pcfg = dataclasses.replace(pcfg, value="context")
    evaluate.run_episodes(run, [0.0, 5.0], [0, 1], pcfg, 9, on_decision=check)
    np.testing.assert_allclose(*np.array(seen).T, rtol=1e-5, atol=1e-5)
    two = op.optimism(run, [0.0], [0], "value=context", 9)
    assert np.isfinite(two["context_optimism"]) and np.isfinite(two["optimism"])
    assert two["context_predicted"] != two["predicted"]
    run.model.prior = plain
    res = op.main(op.OptimismConfig(str(tiny_run), episodes=1))
    assert list(res) == ["tree_depth=3", "tree_depth=0"]
    for v in res.values():
        assert v["decisions"] > 0 and np.isfinite(v["predicted"]) and np.isfinite(v["paid"])
        assert v["optimism"] == pytest.approx(np.mean(v["optimism_per_episode"]))
    assert (tiny_run / "eval/optimism/tree_depth-3__tree_depth-0/seed0/optimism.md").is_file()
    with pytest.raises(ValueError, match="clone"):
        op.main(op.OptimismConfig(str(tiny_run), compare=("bc",)))


def test_root_check_sets_the_executed_root_child_against_the_greedy_stack(tiny_run):
    """``bench/root_check.py``: the greedy stack is what H = 0 plays from the same context; an
    executed child equal to it was kept and sits 0 nats below it; ``distinct`` counts the
    kept root children."""
    rc = bench("root_check")
    run = config.load_run(tiny_run)
    pcfg = dataclasses.replace(run.cfg.planner, tree_depth=2, root_greedy=True)
    rows = []

    def check(live, t, d):
        gens = evaluate.planner_generators(live, stream=23)
        st = rc.root_stats(run, d, pcfg, gens)
        h0 = mcts.plan(run.model, d.obs, d.codes, d.pad, dataclasses.replace(pcfg, tree_depth=0),
                       gens, d.seen).stack.numpy()  # fmt: skip
        kids = d.plan.tree.children(np.zeros(len(live), dtype=np.int64))
        ok = d.plan.tree.valid[np.arange(len(live))[:, None], kids]
        same = (d.plan.stack.numpy() == h0).all(1)
        rows.append((st, ok.sum(1), same))

    evaluate.run_episodes(run, [0.0, 5.0], [0, 1], pcfg, 9, on_decision=check)
    st, n, same = (np.concatenate(x) for x in zip(*rows))
    j = {f: i for i, f in enumerate(rc.FIELDS)}
    np.testing.assert_array_equal(st[:, j["distinct"]], n)
    np.testing.assert_array_equal(st[:, j["chosen_greedy"]], same)
    assert (st[:, j["greedy_kept"]] >= st[:, j["chosen_greedy"]]).all()
    np.testing.assert_allclose(st[same, j["nats_below"]], 0.0, atol=1e-5)
    assert np.isfinite(st).all()
    res = rc.main(rc.RootCheckConfig(str(tiny_run), episodes=1, heldout=False))
    assert res["default"]["decisions"] > 0 and 0 <= res["default"]["chosen_greedy"] <= 1
    assert (tiny_run / "eval/root_check/default/seed2/root_check.md").is_file()
    with pytest.raises(ValueError, match="H = 0"):
        rc.main(rc.RootCheckConfig(str(tiny_run), compare=("tree_depth=0",)))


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


def test_tables_reuse_runs_and_evaluations(tiny_run, capsys, monkeypatch):
    t = bench("tables")
    monkeypatch.setattr(t.evaluate, "BC_STEPS", 50)  # the BC column's clone, quickly
    runs, data_dir = tiny_run.parent, tiny_run.parent.parent / "data"
    cfg = dict(env="hopper", datasets=("medium",), preset="tiny", episodes=2, max_steps=6,
               run_dir=str(runs), data_dir=str(data_dir))  # fmt: skip
    with pytest.raises(ValueError, match="python train.py --env hopper --dataset medium-replay"):
        t.main(t.TablesConfig("noise", **{**cfg, "datasets": ("medium-replay",)}, train=False))
    part = t.main(t.TablesConfig("noise", **{**cfg, "datasets": ("medium", "medium-replay")},
                                 train=False))  # fmt: skip
    assert {r["data"] for r in part["rows"]} == {"medium"} and len(part["missing"]) == 1
    assert "not run yet" in (runs / "tables/noise-hopper-medium-medium-replay.md").read_text()
    noise = t.main(t.TablesConfig("noise", **cfg))
    assert f"reusing {tiny_run}" in capsys.readouterr().out  # same model config, other exp name
    assert sorted(runs.glob("*/prior.pt")) == [tiny_run / "prior.pt"]  # nothing retrained
    assert [r["regime"] for r in noise["rows"]] == [0.0, 2.5, 5.0, "mean"]
    extra = t.main(t.TablesConfig("extrapolation", **cfg))
    assert "reusing the identical evaluation" in capsys.readouterr().out  # shared evaluation
    assert [r["regime"] for r in extra["rows"]] == [1.25, 3.75, 7.5, "mean"]
    res = json.loads((tiny_run / "eval/tables/results.json").read_text())
    a, b = (np.array(res["settings"][k]["returns"]) for k in ("tree_depth=2", "tree_depth=0"))
    slots = np.array(res["slots"])
    paper = t.PAPER[("hopper", "medium")]
    for table in (noise, extra):
        regimes = [r["regime"] for r in table["rows"][:-1]]
        for row in table["rows"]:
            m = np.isin(slots, regimes) if row["regime"] == "mean" else slots == row["regime"]
            d = envs.normalized_score("hopper", a[m]) - envs.normalized_score("hopper", b[m])
            assert row["I-TAP - H = 0"][0] == pytest.approx(d.mean())
            bc = envs.normalized_score("hopper", np.array(res["settings"]["bc"]["returns"])[m])
            assert row["BC"][0] == pytest.approx(bc.mean())
            assert row["episodes"] == m.sum()
        want = np.mean([float(paper[r].split()[0]) for r in regimes])
        assert [r["paper"] for r in table["rows"]] == [*(paper[r] for r in regimes), f"{want:.2f}"]
    md = (runs / "tables/noise-hopper-medium.md").read_text()
    assert md.count("\n| medium |") == 4 and "81.94 ± 2.14" in md
    assert (runs / "tables/noise-hopper-medium.png").is_file()
    assert (runs / "tables/extrapolation-hopper-medium.md").is_file()  # its own file
    two = t.main(t.TablesConfig("noise", **cfg, bc_draws=2))  # BC: the mean of two clones
    res = json.loads((tiny_run / "eval/tables/results.json").read_text())
    bc2 = envs.normalized_score("hopper", np.array(res["settings"]["bc=2"]["returns"]))
    assert two["rows"][0]["BC"][0] == pytest.approx(bc2[slots == 0.0].mean())
    assert "mean of 2 clone seeds" in (runs / "tables/noise-hopper-medium-bc2.md").read_text()
    names = [
        t.table_name(t.TablesConfig(table, **kw))
        for table, kw in [
            ("noise", {}),
            ("noise", {"datasets": ("medium",), "seeds": 3}),
            ("noise", {"seed": 1}),
            ("noise", {"bc_draws": 5}),
            ("adroit", {}),
            ("adroit", {"tasks": ("pen",), "settings": ("cloned",)}),
        ]
    ]
    assert names == ["noise-hopper", "noise-hopper-medium-3seeds", "noise-hopper-seed1",
                     "noise-hopper-bc5", "adroit", "adroit-pen-cloned"]  # fmt: skip


def test_tables_finish_an_interrupted_run_instead_of_starting_anew(
    tiny_run, tmp_path, capsys, monkeypatch
):
    t = bench("tables")
    monkeypatch.setattr(t.evaluate, "BC_STEPS", 50)
    kw = dict(env="hopper", datasets=("medium",), preset="tiny", episodes=1, max_steps=4,
              run_dir=str(tmp_path), data_dir=str(tiny_run.parent.parent / "data"))  # fmt: skip
    cfg = t.TablesConfig("noise", **kw)
    args = t.cells(cfg)[0].train_args(cfg, 0)
    train.main(train.parse([*args, "--stop-after", "10", "--skip-eval"]))  # killed in stage 1
    (run,) = tmp_path.glob("hopper__medium__0__*")
    broken = tmp_path / "hopper__broken"  # newer, unreadable config: never resumed
    broken.mkdir()
    (broken / "config.json").write_text("{not json")
    (broken / "rqvae.pt").write_bytes(b"")
    old = tmp_path / "hopper__old"  # a run of an older version, lacking a setting added since
    old.mkdir()
    saved = json.loads((run / "config.json").read_text())
    del saved["planner"]["prior_weight"]
    (old / "config.json").write_text(json.dumps(saved))
    capsys.readouterr()
    with pytest.raises(ValueError, match=f"python train.py --resume {run}"):
        t.main(t.TablesConfig("noise", **kw, train=False))
    assert "warning" not in capsys.readouterr().out  # runs are scanned quietly
    t.main(cfg)
    assert f"resuming: python train.py --resume {run}" in capsys.readouterr().out
    assert sorted(tmp_path.glob("hopper__*")) == sorted([run, broken, old])  # the same run, done
    config.load_stage(run / "prior.pt", finished=True)


def test_tables_with_several_seeds_report_the_spread_across_seeds(tmp_path):
    t = bench("tables")
    cfg = t.TablesConfig("noise", seeds=3)
    cell = t.Cell("medium", "hopper", [], [0.0])
    rng = np.random.default_rng(0)
    h0 = rng.normal(30, 5, (3, 8))
    itap = h0 + np.array([[8.0], [0.0], [1.0]]) + rng.normal(0, 1, (3, 8))  # one lucky seed
    ev = {"scores": {"I-TAP": itap, "H = 0": h0}, "success": {}}
    row = t.summary_row(cfg, cell, ev, np.ones(8, bool), 0.0, 31.5, "81.94 ± 2.14")
    per = (itap - h0).mean(1)
    assert row["I-TAP - H = 0 seed means"] == pytest.approx(per)
    mean, se = row["I-TAP - H = 0 across seeds"]
    assert mean == pytest.approx(row["I-TAP - H = 0"][0])  # same episodes per seed
    assert se == pytest.approx(per.std(ddof=1) / np.sqrt(3))
    assert se > 2 * row["I-TAP - H = 0"][1]  # the pooled SE misses the seed spread
    md = t.markdown([row], adroit=False)
    assert "mean ± SE over 3 seeds" in md
    assert " / ".join(f"{x:+.1f}" for x in per) + f" ({mean:+.1f} ± {se:.1f})" in md
    t.plot([row, row], tmp_path / "p.png", "3 seeds")  # draws the seed means on the bars
    assert (tmp_path / "p.png").is_file()


def test_compute_curve_pairs_each_run_and_names_its_changes(tiny_run, tmp_path):
    cc = bench("compute_curve")
    d = tiny_run.parents[1]
    native = config.load_config(tiny_run).bf16  # the preset's precision on this CPU
    args = ["--env", "hopper", "--preset", "tiny", "--data-dir", str(d / "data"),
            "--run-dir", str(d / "runs"), "--skip-eval", "--stage1.steps", "20",
            "--no-bf16" if native else "--bf16"]  # fmt: skip
    other = train.main(train.parse(args))[0]
    points = cc.main(cc.CurveConfig((str(tiny_run), str(other)), episodes=1, max_steps=9,
                                    out=str(tmp_path), data_dir=str(d / "data")))  # fmt: skip
    precision = "fp32" if native else "bf16"
    assert [p["changes"] for p in points] == ["tiny preset", f"stage1.steps 20, {precision}"]
    for p in points:
        assert p["episodes"] == 6 and min(p["minutes"].values()) > 0  # six regimes, one each
        assert math.isclose(p["I-TAP - H = 0"][0], p["I-TAP"][0] - p["H = 0"][0], abs_tol=1e-9)
    for ext in ("json", "md", "png"):
        assert (tmp_path / f"compute-hopper-medium.{ext}").is_file()
    assert "stage1.steps 20" in (tmp_path / "compute-hopper-medium.md").read_text()


def test_context_probe_measures_what_the_context_adds(tiny_run):
    cp = bench("context_probe")
    res = cp.main(cp.ProbeConfig(str(tiny_run), chunks=64, threads=1))
    assert res["hidden"] == ["force regime"] and set(res["r2"]) >= {
        "full context",
        "context blanked",
    }
    assert all(np.isfinite(v) for v in res["r2"].values())
    assert all(v["kl"] >= 0 and 0 <= v["greedy_changed"] <= 1 for v in res["sensitivity"].values())
    run = config.load_run(tiny_run)
    ch, target, _ = cp.held_out_chunks(run.cfg, run.norm, 32)
    none = cp.sensitivity(run, ch, slice(0, 1), 0.0)  # no shift, no change
    assert none["kl"] == pytest.approx(0.0, abs=1e-6) and none["greedy_changed"] == 0
    np.testing.assert_array_equal(target[:, 0], ch.regime.numpy())
    x = np.random.default_rng(0).normal(size=(400, 3))  # the probe: exact on a linear target
    assert cp.ridge_r2(x, x @ [[1.0], [2.0], [0.0]], 1e-6) == pytest.approx(1.0, abs=1e-4)
    assert cp.ridge_r2(x, np.random.default_rng(1).normal(size=(400, 1)), 1e-6) < 0.1
    # the nonlinear read-out finds what no linear one can (a square), and not noise
    sq = x[:, :1] ** 2
    assert cp.ridge_r2(x, sq, 1e-6) < 0.1 and cp.mlp_r2(x, sq, epochs=60) > 0.8
    assert cp.mlp_r2(x, np.random.default_rng(1).normal(size=(400, 1)), epochs=60) < 0.1
    res = cp.main(cp.ProbeConfig(str(tiny_run), chunks=64, threads=1, mlp_epochs=2))
    assert "full context (MLP read-out)" in res["r2"]
    assert (tiny_run / "eval/probe/probe.md").is_file()
    L, c = run.cfg.macro_len, run.cfg.context_len
    early, _, _ = cp.held_out_chunks(run.cfg, run.norm, 32, before=L)  # no real context yet
    assert early.pad[:, :c].all() and not early.pad[:, c].any() and not ch.pad[:, :c].all()
    res = cp.main(cp.ProbeConfig(str(tiny_run), chunks=32, gl_shift=2.0, threads=1))
    gl_std = float(run.norm.std[run.cfg.rqvae.layout.GL])
    assert f"context G^(L) + {2.0 / gl_std:.3g} std (2 env units)" in res["sensitivity"]


def test_latency_breakdown_times_every_planner_call():
    lat = bench("latency")
    cfg = mcts.PlannerConfig(**mcts.PLANNER_PRESETS["tiny"])
    parts = lat.breakdown(lat.models(2), cfg, 2, repeats=1)
    calls = {"node", "sample", "sample_outcomes", "decode_candidates"}
    assert calls | {"macro_action", "other"} == set(parts)
    assert all(parts[k] > 0 for k in calls)
    ops = lat.op_profile(lat.models(2), cfg, 2, decisions=1, top=5)
    assert len(ops) == 5 and all(r["ms"] > 0 and r["calls"] >= 1 for r in ops)
    assert sum(r["share"] for r in ops) <= 1.0 + 1e-9


def test_latency_cell_at_a_small_width_keeps_every_other_size(tmp_path):
    """``bench/latency.py --cell-only --width 8 --profile``: both models 8 wide, the rest as the
    cpu preset (the same operators on small matrices); the cell's median, breakdown and top
    operators saved."""
    lat = bench("latency")
    m = lat.models(6, width=8)
    assert m.rq.cfg.width == m.rq.cfg.code_dim == m.prior.cfg.width == 8
    assert m.rq.cfg.n_layer == lat.models(6).rq.cfg.n_layer and m.rq.cfg.codebook_size == 512
    res = lat.main(lat.LatencyConfig(repeats=2, out=str(tmp_path), width=8, cell_only=True,
                                     profile=True))  # fmt: skip
    saved = json.loads((tmp_path / "latency_w8_cell.json").read_text())
    assert saved["width"] == 8 and saved["median_ms"] == res["median_ms"] >= saved["min_ms"] > 0
    assert len(saved["times_ms"]) == 2
    assert set(saved["breakdown_ms"]) >= {"node", "decode_candidates", "other"}
    assert "aten::addmm" in {r["op"] for r in saved["profile"]}  # --profile: the cell's too


def test_latency_cell_times_a_planner_setting_in_turns(tmp_path):
    """``bench/latency.py --cell-only --setting leaf_value=current``: the cell's planner and the
    setting's, in turns at the same nodes, saved under the setting's name."""
    lat = bench("latency")
    res = lat.main(lat.LatencyConfig(repeats=2, out=str(tmp_path), width=8, cell_only=True,
                                     setting="leaf_value=current"))  # fmt: skip
    saved = json.loads((tmp_path / "latency_w8_leaf_valuecurrent_cell.json").read_text())
    assert saved["setting"] == "leaf_value=current" and len(saved["setting_times_ms"]) == 2
    assert saved["setting_minus_ms"] == pytest.approx(
        np.mean(np.array(saved["setting_times_ms"]) - np.array(saved["times_ms"]))
    )
    assert res["setting_median_ms"] > 0
    with pytest.raises(SystemExit, match="leaf_value=foo"):
        lat.main(lat.LatencyConfig(cell_only=True, width=8, setting="leaf_value=foo"))
    with pytest.raises(SystemExit, match="--setting"):
        lat.main(lat.LatencyConfig(setting="leaf_value=current"))


def test_latency_compiled_planner_decides_as_the_eager_one():
    """``bench/latency.py --compile``: the planner's queries as ``torch.compile`` graphs
    (traced here with ``aot_eager``, no C++ compile) take the planner's inference tensors and
    choose the eager planner's stacks; the flags it needs are checked first."""
    lat = bench("latency")
    m = lat.models(2, width=8)
    cfg = mcts.PlannerConfig(**mcts.PLANNER_PRESETS["tiny"])
    assert lat.same_decisions(m, lat.Compiled(m, backend="aot_eager"), cfg, 2, 4) == 1.0
    with pytest.raises(SystemExit, match="--cell-only"):
        lat.main(lat.LatencyConfig(compile=True))
    with pytest.raises(SystemExit, match="--compile"):
        lat.main(lat.LatencyConfig(cell_only=True, bf16=True))


def test_latency_cell_of_a_trained_run_decides_at_its_validation_nodes(tiny_run, tmp_path):
    """``bench/latency.py --cell-only --checkpoint RUN``: the run's own models and planner,
    one decision per validation node, saved under the run's name."""
    lat = bench("latency")
    run = config.load_run(tiny_run)
    nodes = lat.run_roots(run, 3)
    c, obs_dim = run.cfg.context_len, run.cfg.rqvae.obs_dim
    assert len(nodes) == 3 and len({float(n[0].sum()) for n in nodes}) == 3  # other nodes
    for obs, ctx, pad, gens, seen in nodes:
        assert obs.shape == (1, obs_dim) and ctx.shape == (1, c, run.cfg.rqvae.depth)
        assert pad.shape == (1, c) and len(gens) == 1 and seen is None
    res = lat.main(lat.LatencyConfig(repeats=3, out=str(tmp_path), cell_only=True,
                                     checkpoint=str(tiny_run)))  # fmt: skip
    saved = json.loads((tmp_path / f"latency_{tiny_run.name}_cell.json").read_text())
    assert saved["checkpoint"] == str(tiny_run) and len(saved["times_ms"]) == 3
    assert saved["median_ms"] == res["median_ms"] > 0
    with pytest.raises(SystemExit, match="--cell-only"):
        lat.main(lat.LatencyConfig(checkpoint=str(tiny_run)))
    # --against: another run in turns with it (here the same one), each at its own nodes
    res = lat.main(lat.LatencyConfig(repeats=3, out=str(tmp_path), cell_only=True,
                                     checkpoint=str(tiny_run), against=str(tiny_run)))  # fmt: skip
    saved = json.loads((tmp_path / f"latency_{tiny_run.name}_vs_{tiny_run.name}_cell.json")
                       .read_text())  # fmt: skip
    assert len(saved["against_times_ms"]) == 3 and saved["against_median_ms"] > 0
    assert saved["against_minus_ms"] == pytest.approx(
        np.mean(np.array(saved["against_times_ms"]) - np.array(saved["times_ms"]))
    )
    with pytest.raises(SystemExit, match="--against"):
        lat.main(lat.LatencyConfig(cell_only=True, against=str(tiny_run)))


def need_git():
    """Skip a test of ``bench/latency_ab.py`` outside a git checkout (it exports a revision)."""
    if subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"],
                      capture_output=True).returncode:  # fmt: skip
        pytest.skip("not a git checkout")


def test_latency_ab_pairs_a_git_revision_with_the_working_tree(tmp_path):
    """``bench/latency_ab.py --base HEAD``: the committed planner and the working tree's, each
    from its own modules, decide in turns; the caller's modules are left as they were."""
    need_git()
    ab = bench("latency_ab")
    res = ab.main(ab.ABConfig(base="HEAD", repeats=4, out=str(tmp_path)))
    saved = json.loads((tmp_path / "latency_ab.json").read_text())
    assert saved["repeats"] == 4 and len(saved["base_ms"]) == len(saved["new_ms"]) == 4
    assert saved["base_median_ms"] > 0 and saved["new_median_ms"] > 0
    planner = ["mcts.py", "prior.py", "rqvae.py", "data.py"]
    edited = subprocess.run(["git", "-C", str(ROOT), "diff", "--quiet", "HEAD", "--", *planner])
    if not edited.returncode:  # HEAD's planner is this tree's: the same stacks
        assert res["same_decisions"] == 1.0
    assert sys.modules["mcts"] is mcts and sys.modules["prior"] is prior
    with pytest.raises(SystemExit, match="no-such-rev"):
        ab.main(ab.ABConfig(base="no-such-rev", repeats=1, out=str(tmp_path)))


def test_latency_ab_times_a_trained_run_as_a_script(tiny_run, tmp_path):
    """``python bench/latency_ab.py --base HEAD --checkpoint RUN --roots 2`` (a script: its
    modules are its own): both planners decide at the run's validation nodes, two a call."""
    need_git()
    r = subprocess.run([sys.executable, "bench/latency_ab.py", "--base", "HEAD", "--checkpoint",
                        str(tiny_run), "--repeats", "2", "--roots", "2", "--out", str(tmp_path)],
                       cwd=ROOT, capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0, r.stderr
    saved = json.loads((tmp_path / f"latency_ab_{tiny_run.name}_R2.json").read_text())
    assert saved["checkpoint"] == str(tiny_run) and len(saved["new_ms"]) == 2
    assert saved["roots"] == 2 and "R = 2" in r.stdout


ISSUE_20_PLANNER = "2c0e9c6"
"""The planner when the decision-latency target (25 ms, "today about 50") was set."""


def test_latency_ab_times_the_planner_the_target_was_set_against(tmp_path):
    """``python bench/latency_ab.py --base 2c0e9c6``: the old planner (no ``seen`` argument,
    its numba loops cached under the name ``mcts``) decides beside today's, the same random
    models in both, and both choose the same stacks: the speed-up README reports is one of the
    same decisions."""
    need_git()
    rev = f"{ISSUE_20_PLANNER}^{{commit}}"
    if subprocess.run(["git", "-C", str(ROOT), "cat-file", "-e", rev]).returncode:
        pytest.skip(f"{ISSUE_20_PLANNER} is not in this clone's history")
    r = subprocess.run([sys.executable, "bench/latency_ab.py", "--base", ISSUE_20_PLANNER,
                        "--repeats", "2", "--out", str(tmp_path)],
                       cwd=ROOT, capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0, r.stderr
    saved = json.loads((tmp_path / "latency_ab.json").read_text())
    assert saved["base"] == ISSUE_20_PLANNER
    assert saved["same_decisions"] == 1.0, (
        f"today's planner no longer decides as {ISSUE_20_PLANNER}'s on the random cpu models: "
        "README's latency comparison with it is out of date (re-measure it, or drop it)"
    )


def test_paired_pools_per_episode_differences_over_sets(tmp_path, capsys):
    """``bench/paired.py``: the per-episode differences of two columns on the same episodes,
    per set and pooled; columns on other episodes, or a set not evaluated, are refused."""
    import evaluate

    paired = bench("paired")
    compare = ("tree_depth=3", "bc")
    rng = np.random.default_rng(0)
    scores = {}
    for run in ("a", "b"):
        for s in (0, 2):
            ret = {k: rng.normal(1000, 300, 5).tolist() for k in compare}
            key = {"seeds": evaluate.episode_seeds(s, 5)}
            res = {"env": "hopper", "episodes_key": key, "slots": [0.0, 0.0, 0.0, 5.0, 5.0],
                   "settings": {k: {"returns": v} for k, v in ret.items()}}  # fmt: skip
            out = evaluate.compare_dir(tmp_path / run, config.EvalSettings(seed=s), compare)
            out.mkdir(parents=True)
            (out / "results.json").write_text(json.dumps(res))
            norm = lambda v: envs.normalized_score("hopper", np.array(v))
            scores[run, s] = {k: norm(v) for k, v in ret.items()}
    cfg = paired.PairedConfig(a=f"{tmp_path / 'a'}:tree_depth=3", b=f"{tmp_path / 'b'}:bc",
                              compare=compare, sets=(0, 2))  # fmt: skip
    rows = paired.main(cfg)["rows"]
    d = np.concatenate([scores["a", s]["tree_depth=3"] - scores["b", s]["bc"] for s in (0, 2)])
    assert rows["pooled"]["n"] == 10
    np.testing.assert_allclose(rows["pooled"]["diff"], d.mean())
    np.testing.assert_allclose(rows["pooled"]["diff_se"], d.std(ddof=1) / np.sqrt(10))
    np.testing.assert_allclose(rows["set 2"]["diff"], d[5:].mean())
    assert "pooled (10)" in capsys.readouterr().out
    five = paired.main(dataclasses.replace(cfg, regimes=(5.0,)))["rows"]  # the regime-5 episodes
    assert five["pooled"]["n"] == 4
    np.testing.assert_allclose(five["set 2"]["diff"], d[8:].mean())
    with pytest.raises(ValueError, match=r"no episodes of regimes \[7.5\]"):
        paired.main(dataclasses.replace(cfg, regimes=(7.5,)))
    with pytest.raises(ValueError, match=r"--out .*lead: the file is written as \.json"):
        paired.main(dataclasses.replace(cfg, out=str(tmp_path / "lead")))  # nothing written
    assert not (tmp_path / "lead").exists()
    for s in (0, 2):  # b's column from another results folder (--compare-b)
        src = evaluate.compare_dir(tmp_path / "b", config.EvalSettings(seed=s), compare)
        dst = evaluate.compare_dir(tmp_path / "b", config.EvalSettings(seed=s), ("bc=3",))
        res = json.loads((src / "results.json").read_text())
        res["settings"] = {"bc=3": res["settings"]["bc"]}
        dst.mkdir(parents=True)
        (dst / "results.json").write_text(json.dumps(res))
    cfg3 = paired.PairedConfig(a=cfg.a, b=f"{tmp_path / 'b'}:bc=3", compare=compare,
                               compare_b=("bc=3",), sets=(0, 2))  # fmt: skip
    assert paired.main(cfg3)["rows"] == rows
    with pytest.raises(FileNotFoundError, match="--eval.seed 3 --compare tree_depth=3 bc"):
        paired.main(paired.PairedConfig(a=cfg.a, b=cfg.b, compare=compare, sets=(3,)))
    other = evaluate.compare_dir(tmp_path / "b", config.EvalSettings(seed=2), compare)
    res = json.loads((other / "results.json").read_text())
    res["episodes_key"] = {"seeds": [9, 9, 9, 9, 9]}
    (other / "results.json").write_text(json.dumps(res))
    with pytest.raises(ValueError, match="set 2.*different episodes"):
        paired.main(cfg)
    # --runs: each run paired within itself (so b's set 2, on other episodes than a's, still
    # pairs with itself), then the mean over the runs +- SE over them
    both = (str(tmp_path / "a"), str(tmp_path / "b"))
    many = paired.main(paired.PairedConfig(a="tree_depth=3", b="bc", compare=compare,
                                           sets=(0, 2), runs=both))["rows"]  # fmt: skip
    per = [np.concatenate([scores[r, s]["tree_depth=3"] - scores[r, s]["bc"] for s in (0, 2)])
           for r in ("a", "b")]  # fmt: skip
    np.testing.assert_allclose(many["a"]["diff"], per[0].mean())
    means = np.array([d.mean() for d in per])
    assert many["over runs"]["n"] == 2
    np.testing.assert_allclose(many["over runs"]["diff"], means.mean())
    np.testing.assert_allclose(many["over runs"]["diff_se"], means.std(ddof=1) / np.sqrt(2))
    assert "over runs (2)" in capsys.readouterr().out
    # --runs-b: run i's a against run_b i's b (two commands seed by seed), here a against b
    # and b against a, on the set (0) where both were evaluated on the same episodes
    cross = paired.main(paired.PairedConfig(a="tree_depth=3", b="bc", compare=compare,
                                            sets=(0,), runs=both, runs_b=both[::-1]))  # fmt: skip
    per = [scores["a", 0]["tree_depth=3"] - scores["b", 0]["bc"],
           scores["b", 0]["tree_depth=3"] - scores["a", 0]["bc"]]  # fmt: skip
    np.testing.assert_allclose(cross["rows"]["a - b"]["diff"], per[0].mean())
    np.testing.assert_allclose(cross["rows"]["over runs"]["diff"], np.mean([d.mean() for d in per]))
    with pytest.raises(ValueError, match="set 2.*different episodes"):  # b's set 2 is another
        paired.main(paired.PairedConfig(a="tree_depth=3", b="bc", compare=compare, sets=(2,),
                                        runs=both, runs_b=both[::-1]))  # fmt: skip
    with pytest.raises(ValueError, match="--runs-b needs one run per --runs run"):
        paired.main(paired.PairedConfig(a="tree_depth=3", b="bc", compare=compare, runs=both,
                                        runs_b=both[:1]))  # fmt: skip
    saved, png = tmp_path / "first.json", tmp_path / "plot" / "runs.png"
    paired.main(paired.PairedConfig(a="tree_depth=3", b="bc", compare=compare, sets=(0, 2),
                                    runs=both, out=str(saved)))  # fmt: skip
    paired.main(paired.PairedConfig(a="bc", b="tree_depth=3", compare=compare, sets=(0, 2),
                                    runs=both, plot=str(png), plot_with=(str(saved),)))  # fmt: skip
    assert png.is_file() and png.stat().st_size > 0
    # two training commands' runs line up by their training seed, whatever else their names say
    assert paired.seed_of("runs/hopper__g995__3__1797897739") == "3" and paired.seed_of("a") == "a"
    row = {"diff": 1.0, "diff_se": 0.5}
    first = {"a": "x", "b": "y", "rows": {"runs/hopper__new__1__9": row, "over runs": row}}
    other = {
        "a": "x",
        "b": "y",
        "rows": {"runs/hopper__old__0__8": row, "runs/hopper__old__1__8": row, "over runs": row},
    }
    legend = paired.plot_runs([first, other], tmp_path / "by-seed.png")  # seed 0 in one only
    assert (tmp_path / "by-seed.png").stat().st_size > 0
    assert legend == ["new: x − y", "old: x − y"]
    assert paired.plot_runs([first, other], tmp_path / "l.png", ("0.998", "0.995")) == [
        "0.998",
        "0.995",
    ]
    with pytest.raises(ValueError, match="--labels names 1 series, the plot has 2"):
        paired.main(paired.PairedConfig(a="tree_depth=3", b="bc", compare=compare, runs=both,
                                        plot=str(png), plot_with=(str(saved),),
                                        labels=("x",)))  # fmt: skip
    with pytest.raises(ValueError, match="--plot draws a --runs table"):
        paired.main(dataclasses.replace(cfg, plot=str(png)))
    with pytest.raises(ValueError, match="settings of each"):
        paired.main(paired.PairedConfig(a=cfg.a, b="bc", runs=(str(tmp_path / "a"),) * 2))


def test_goal_leak_probe_reads_the_goal_only_where_the_observation_carries_it():
    """``bench/goal_leak.py``: its features are the masked observation (the goal columns
    zero); a probe fitted where a visible feature follows the goal reads it there and not on
    observations where that feature does not."""
    gl = bench("goal_leak")
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(200, 5, 45))
    obs[..., 0] = obs[..., gl.GOAL[0]]  # goal x shows in a visible channel, as in the data
    x, y = gl.probe_rows(obs, 5)
    assert x.shape == (800, 45) and y.shape == (800, 2) and (x[:, gl.GOAL] == 0).all()
    probe, mean = gl.fit_ridge(x, y, 1e-3), y.mean(0)
    seen = gl.r2(probe(x), y, mean)
    assert seen[0] > 0.95 and abs(seen[1]) < 0.1
    own = obs.copy()
    own[..., 0] = rng.normal(size=own.shape[:2])  # an agent's states: the channel says nothing
    xo, yo = gl.probe_rows(own, 5)
    assert gl.r2(probe(xo), yo, mean)[0] < 0.1


def test_blind_start_hides_the_goal_from_the_expert_for_its_first_steps(tmp_path):
    """``bench/blind_start.py``: the expert acts on the masked observation for the first
    ``blind`` steps of every episode, on the full one after; the data and a config-only run
    folder (POMDP, that file as its dataset) are written."""
    bs = bench("blind_start")
    seen = []

    class Spy:
        def act(self, obs, generator=None):
            seen.append(obs.copy())
            return np.zeros((len(obs), 24))

    actor = bs.BlindStart(Spy(), blind=3, T=5)
    obs = np.ones((2, 45))
    for _ in range(10):  # two episodes of 5 steps
        actor.act(obs)
    goal = list(envs.get_spec("pen").pomdp_mask)
    hidden = [bool((o[:, goal] == 0).all()) for o in seen]
    assert hidden == [True] * 3 + [False] * 2 + [True] * 3 + [False] * 2
    run = bs.main(bs.BlindConfig(blind=2, size=200, num_envs=2, data_dir=str(tmp_path / "d"),
                                 run_dir=str(tmp_path / "r")))  # fmt: skip
    cfg = config.load_config(run)
    assert cfg.pomdp and cfg.env == "pen" and Path(cfg.dataset).is_file()
    eps = config.load_episodes(cfg)
    assert len(eps) == 2 and all(len(e) == 100 for e in eps)
    assert all((e.observations[:, goal] == 0).all() for e in eps)  # masked as the run is
