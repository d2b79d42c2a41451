"""The whole pipeline on a tiny setting, resume, and bad input (clear error, non-zero exit)."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import collect
import config
import data
import evaluate
import mcts
import train

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    torch.manual_seed(0)
    actor = collect.Actor(11, 3, hidden=16)
    eps = collect.rollout("hopper", [actor], [0.0, 5.0], None, 3, 3, seed=0)
    data.write_minari(data.local_id("hopper", "medium"), eps, d)
    return d


def tiny_args(tiny_data, runs, *extra):
    return ["--env", "hopper", "--preset", "tiny", "--data-dir", str(tiny_data),
            "--run-dir", str(runs), *extra]  # fmt: skip


def test_pipeline_trains_plans_and_reports(tiny_data, tmp_path):
    runs = train.main(train.parse(tiny_args(tiny_data, tmp_path, "--eval.regimes", "0", "7.5")))
    run = runs[0]
    for f in ("config.json", "rqvae.pt", "prior.pt", "eval/results.json", "eval/results.md",
              "eval/results.png"):  # fmt: skip
        assert (run / f).is_file(), f
    res = json.loads((run / "eval/results.json").read_text())
    assert set(res["settings"]["default"]["per_regime"]) == {"0.0", "7.5"}
    ck = torch.load(run / "prior.pt", weights_only=True)
    assert ck["done"] and ck["rqvae_file"].endswith("rqvae.pt") and "versions" in ck
    assert ck["seconds"] > 0  # the stage's training time, for bench/compute_curve.py
    assert list(run.glob("events.out.tfevents*"))  # TensorBoard logs


@pytest.mark.parametrize("units", [False, True])
def test_the_default_precision_is_bf16_only_where_it_is_native(tiny_data, tmp_path, monkeypatch,
                                                              capsys, units):  # fmt: skip
    """Emulated bf16 is 13-26x slower than fp32 (docs/benchmarks.md): on a CPU without bf16
    units the default is fp32 (config.json records it); --bf16 there trains in bf16 and
    warns. The tiny preset is fp32 on either (at width 32 the casts cost more)."""
    monkeypatch.setattr(config, "cpu_has_bf16", lambda: units)
    for preset in ("cpu", "paper"):
        assert train.parse(["--env", "hopper", "--preset", preset]).bf16 is units
    cpu_args = [a if a != "tiny" else "cpu" for a in tiny_args(tiny_data, tmp_path / "a")]
    tiny = ["--stage1.steps", "4", "--stage2.steps", "4", "--rqvae.width", "32", "--rqvae.code-dim",
            "16", "--prior.width", "32", "--no-compile", "--skip-eval"]  # fmt: skip
    run = train.main(train.parse(cpu_args + tiny))[0]  # the cpu preset's default, shrunk
    assert json.loads((run / "config.json").read_text())["bf16"] is units
    assert "emulated" not in capsys.readouterr().out
    assert not train.parse(tiny_args(tiny_data, tmp_path / "t")).bf16
    assert train.parse(tiny_args(tiny_data, tmp_path / "b", "--bf16")).bf16
    if not units:
        train.main(train.parse(tiny_args(tiny_data, tmp_path / "b", "--skip-eval", "--bf16")))
        assert "emulated" in capsys.readouterr().out


@pytest.mark.parametrize("precision", ["--no-bf16", "--bf16"])
def test_seeded_runs_are_reproducible(tiny_data, tmp_path, precision):
    a = train.main(train.parse(tiny_args(tiny_data, tmp_path / "a", "--skip-eval", precision)))
    b = train.main(train.parse(tiny_args(tiny_data, tmp_path / "b", "--skip-eval", precision)))
    for f in ("rqvae.pt", "prior.pt"):
        sa = torch.load(a[0] / f, weights_only=True)["model"]["model"]
        sb = torch.load(b[0] / f, weights_only=True)["model"]["model"]
        for k in sa:
            assert torch.equal(sa[k], sb[k]), (f, k)
            assert not sa[k].is_floating_point() or sa[k].dtype == torch.float32, k


def test_resume_continues_a_killed_run(tiny_data, tmp_path, monkeypatch):
    ema = ("--stage2.ema", "0.8")  # the Polyak average must resume too
    full = train.main(train.parse(tiny_args(tiny_data, tmp_path / "full", "--skip-eval", *ema)))[0]
    calls = {"n": 0}
    real_nll = train.prior.prior_nll

    def dies_at_step_20(*a, **k):  # the prior stage is killed after its step-15 checkpoint
        calls["n"] += 1
        if calls["n"] > 21:  # 20 training steps + 1 validation
            raise KeyboardInterrupt
        return real_nll(*a, **k)

    monkeypatch.setattr(train.prior, "prior_nll", dies_at_step_20)
    with pytest.raises(KeyboardInterrupt):
        train.main(train.parse(tiny_args(tiny_data, tmp_path / "cut", "--skip-eval", *ema)))
    monkeypatch.setattr(train.prior, "prior_nll", real_nll)
    cut = next((tmp_path / "cut").iterdir())
    ck = torch.load(cut / "prior.pt", weights_only=True)
    assert not ck["done"] and ck["step"] == 15
    train.main(train.parse(["--resume", str(cut), "--skip-eval"]))
    ck = torch.load(cut / "prior.pt", weights_only=True)
    assert ck["done"] and ck["step"] == 30
    ref = torch.load(full / "prior.pt", weights_only=True)
    for w in ("model", "average"):  # the same weights as the uninterrupted run
        for k, v in ck[w]["model"].items():
            torch.testing.assert_close(v, ref[w]["model"][k])
    with pytest.raises(ValueError, match="other rqvae"):
        train.parse(["--resume", str(cut), "--rqvae.depth", "2"])
    with pytest.raises(ValueError, match="^--eval.episodes 0: must be at least 1"):
        train.parse(["--resume", str(cut), "--eval.episodes", "0"])  # checked like a new run


def test_polyak_average_is_the_warmed_up_moving_average():
    model = torch.nn.Linear(2, 1)
    avg = {n: p.detach().clone() for n, p in model.named_parameters()}
    want = model.weight.detach().clone()
    for t in range(30):
        with torch.no_grad():
            model.weight.add_(1.0)
        train.polyak_update(avg, model, 0.9, t)
        d = min(0.9, (1 + t) / (10 + t))
        want = d * want + (1 - d) * model.weight.detach()
    torch.testing.assert_close(avg["weight"], want)
    state = train.averaged_state(model, avg)
    assert torch.equal(state["weight"], avg["weight"]) and set(state) == {"weight", "bias"}


def test_an_averaged_prior_is_what_evaluation_plans_with(tiny_data, tmp_path):
    args = tiny_args(tiny_data, tmp_path, "--skip-eval", "--stage2.ema", "0.8")
    run = train.main(train.parse(args))[0]
    ck = torch.load(run / "prior.pt", weights_only=True)
    loaded = config.load_run(run).model.prior.state_dict()
    last = config.load_run(config.export_run(run, tmp_path / "last", "last")).model.prior
    differs = False
    for k, v in loaded.items():
        torch.testing.assert_close(v, ck["average"]["model"][k])
        torch.testing.assert_close(last.state_dict()[k], ck["model"]["model"][k])
        differs |= not torch.equal(v, ck["model"]["model"][k])
    assert differs  # the average is not the last weights
    with pytest.raises(ValueError, match="choose average or last"):
        config.export_run(run, tmp_path / "x", "mean")


def test_a_prior_with_the_action_and_value_read_outs_trains_logs_and_plans(
    tiny_data, tmp_path, capsys
):
    flags = ("--prior.action-loss", "1", "--prior.value-loss", "1", "--eval.regimes", "0")
    flags += ("--planner.value", "context")  # the evaluation plans with the read-out
    run = train.main(train.parse(tiny_args(tiny_data, tmp_path, *flags)))[0]
    cfg = config.load_run(run).cfg
    assert cfg.prior.action_loss == 1.0 and cfg.prior.action_size == cfg.macro_len * 3
    ck = torch.load(run / "prior.pt", weights_only=True)
    assert "act_head.weight" in ck["model"]["model"]
    assert "value_head.0.weight" in ck["model"]["model"]
    (m_GL, m_G), (s_GL, s_G) = ck["model"]["model"]["value_stats"].tolist()
    assert m_G > m_GL > 0 and s_G > s_GL > 0  # the data's (G^(L), G), not the defaults 0 / 1
    out = capsys.readouterr().out
    assert "action_mse" in out and "value_mse" in out  # the validation line reports both
    assert (run / "eval/results.json").is_file()


def test_the_memoryless_clone_column(tiny_data, tmp_path, monkeypatch):
    run = train.main(train.parse(tiny_args(tiny_data, tmp_path, "--skip-eval")))[0]
    settings = config.EvalSettings(regimes=("0", "5"), episodes=2, max_steps=20)
    monkeypatch.setattr(evaluate, "BC_STEPS", 50)
    res = evaluate.evaluate(run, settings, None, ("tree_depth=0", "bc"))
    bc = res["settings"]["bc"]
    assert (run / "bc.pt").is_file() and len(bc["returns"]) == 4
    assert "bc - tree_depth=0" in res["paired"]
    # the column is the clone's mean action, every step, on the same episodes
    pi, _ = evaluate.memoryless_clone(run)
    _, slots, seeds = evaluate.episode_slots("hopper", settings)
    act = lambda o: pi(torch.as_tensor(o, dtype=torch.float32)).detach().numpy()
    np.testing.assert_allclose(
        bc["returns"], evaluate.policy_episodes("hopper", slots, seeds, act, 20)["returns"]
    )
    # bc=2: each episode's return is the mean of two clones' (seeds s and s + 1), the first
    # of them the bc column's
    two = evaluate.evaluate(run, settings, None, ("bc=2",))["settings"]["bc=2"]
    other, _ = evaluate.memoryless_clone(run, draw=1)
    act = lambda o: other(torch.as_tensor(o, dtype=torch.float32)).detach().numpy()
    r1 = evaluate.policy_episodes("hopper", slots, seeds, act, 20)["returns"]
    assert (run / "bc1.pt").is_file() and not np.allclose(r1, bc["returns"])
    np.testing.assert_allclose(two["returns"], (np.array(bc["returns"]) + r1) / 2)
    assert len(two["draw_means"]) == 2
    with pytest.raises(ValueError, match="number of clones"):
        evaluate.evaluate(run, settings, None, ("bc=0",))

    def boom(*a, **k):
        raise AssertionError("refitted or re-run")

    monkeypatch.setattr(evaluate.collect, "fit_clone", boom)
    monkeypatch.setattr(evaluate, "policy_episodes", boom)
    again = evaluate.evaluate(run, settings, None, ("tree_depth=0", "bc"))
    assert again["settings"]["bc"]["returns"] == bc["returns"]  # reused
    monkeypatch.setattr(evaluate, "BC_STEPS", 60)  # another clone: fitted again
    with pytest.raises(AssertionError, match="refitted"):
        evaluate.evaluate(run, settings, None, ("bc",))


def cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, *args], cwd=cwd, capture_output=True, text=True)


def train_error(*args) -> str:
    """The message of the error ``train.main`` stops with for the command-line ``args``, in
    this process (``__main__`` prints it as one line ``error: ...`` with a non-zero exit; the
    subprocess cases below check that once per script)."""
    with pytest.raises((ValueError, FileNotFoundError)) as e:
        train.main(train.parse(list(args)))
    return str(e.value)


def test_bad_input_is_one_clear_error(tiny_data, tmp_path, capsys):
    r = cli("train.py", "--env", "cheetah")
    assert r.returncode != 0 and "unknown env 'cheetah'" in r.stderr
    assert "Traceback" not in r.stderr
    r = cli("evaluate.py", "--checkpoint", str(tmp_path / "missing"))
    assert r.returncode != 0 and "missing" in r.stderr and "Traceback" not in r.stderr
    assert "does not exist" in train_error("--dataset", str(tmp_path / "nope.hdf5"))
    bad = tmp_path / "bad.hdf5"
    bad.write_bytes(b"not an hdf5 file at all")
    msg = train_error("--dataset", str(bad), "--run-dir", str(tmp_path))
    assert "not a readable HDF5 file" in msg
    assert not list(tmp_path.glob("hopper__*"))  # no run directory was started
    hopper_data = data.local_id("hopper", "medium")
    msg = train_error("--env", "walker2d", "--preset", "tiny", "--data-dir", str(tiny_data),
                   "--dataset", hopper_data, "--run-dir", str(tmp_path))  # fmt: skip
    assert "size 11" in msg and "walker2d" in msg
    assert "unknown preset 'huge'" in train_error("--preset", "huge")
    # sizes with one source are not flags of their own
    assert "comes from --context-len" in train_error("--rqvae.context-len", "3")
    assert "comes from --rqvae.depth" in train_error("--prior.depth=2")
    for parse in (train.parse, evaluate.cli):
        with pytest.raises(SystemExit):
            parse(["--help"])
    shown = capsys.readouterr().out
    assert "--rqvae.codebook-size" in shown and "--macro-len" in shown
    for flag in config.DERIVED:  # ... and --help does not list them
        assert f"--{flag} " not in shown, flag


@pytest.mark.parametrize("flag, value, says", [
    ("--planner.tree-depth", "-1", "must be >= 0"),
    ("--planner.keep-frac", "1.5", "a fraction in (0, 1]"),
    ("--planner.sample-top", "0", "> 0"),
    ("--planner.value", "best", "one of full, gl-only"),
    ("--planner.act-depth", "2", "only 1 codes"),
    ("--planner.sample-top", "0.2 0.1", "one value or one per depth (D = 1)"),
    ("--rqvae.width", "130", "a multiple of --rqvae.n-head (4)"),
    ("--prior.depth-weights", "1 2", "one per depth (1)"),
    ("--prior.depth-weights", "1 -2", "--prior.depth-weights 1.0 -2.0: must be"),  # CLI notation
    ("--stage2.steps", "0", "at least 1"),
    ("--gamma", "0", "in (0, 1]"),
    ("--eval.replan-every", "4", "0 (the whole macro-action) to L = 3"),
])  # fmt: skip
def test_a_setting_out_of_range_is_one_clear_error_before_any_data(flag, value, says):
    with pytest.raises(ValueError) as e:
        train.parse(["--env", "hopper", flag, *value.split()])  # no data is built to get here
    assert str(e.value).startswith(f"{flag} ") and says in str(e.value), str(e.value)


def test_evaluate_checks_its_planner_settings():
    shipped = str(ROOT / "checkpoints" / "hopper-medium")
    with pytest.raises(ValueError, match=r"^--planner.n-outcomes 0: must be at least 1"):
        evaluate.cli(["--checkpoint", shipped, "--planner.n-outcomes", "0"])
    with pytest.raises(ValueError, match=r"^--planner.sample-temperature 1.0 0.5: give one value"):
        evaluate.cli(["--checkpoint", shipped, "--planner.sample-temperature", "1", "0.5"])
    base = mcts.PlannerConfig()
    with pytest.raises(ValueError, match=r"^--compare keep_frac=0.0: must be a fraction"):
        evaluate.apply_overrides(base, "keep_frac=0")
    with pytest.raises(ValueError, match=r"^--compare sample_top=0.0/0.1: must be > 0"):
        evaluate.apply_overrides(base, "sample_top=0/0.1")  # its a/b notation
    with pytest.raises(ValueError, match=r"^--compare tree_depth=x: tree_depth takes an integer"):
        evaluate.apply_overrides(base, "tree_depth=x")
    assert evaluate.apply_overrides(base, "tree_depth=0").tree_depth == 0


def test_a_run_folder_with_a_broken_config_is_one_clear_error(tiny_data, tmp_path):
    run = train.main(train.parse(tiny_args(tiny_data, tmp_path, "--skip-eval")))[0]
    r = cli("evaluate.py", "--checkpoint", str(run), "--planner.macro-len", "2")
    assert r.returncode != 0 and "comes from the checkpoint" in r.stderr
    saved = json.loads((run / "config.json").read_text())
    saved["planner"]["value_scale"] = 0.0  # a removed setting at the value now built in: loads
    (run / "config.json").write_text(json.dumps(saved))
    assert config.load_config(run).planner == config.preset_config("tiny", "hopper").planner
    saved["planner"]["value_scale"] = 0.5  # ... at another value the run relied on: refused
    (run / "config.json").write_text(json.dumps(saved))
    with pytest.raises(ValueError, match="unknown 'value_scale'"):
        config.load_config(run)
    saved["planner"]["value_scale"] = 0.0
    for written, read in ((True, True), (False, False), (None, False)):  # None: an older run
        saved.pop("bf16", None)
        if written is not None:
            saved["bf16"] = written
        (run / "config.json").write_text(json.dumps(saved))
        assert config.load_config(run).bf16 is read  # runs from before --bf16 trained in fp32
    del saved["planner"]
    (run / "config.json").write_text(json.dumps(saved))
    r = cli("evaluate.py", "--checkpoint", str(run))
    assert r.returncode != 0 and "no 'planner'" in r.stderr and "Traceback" not in r.stderr


def test_evaluate_rejects_unknown_compare_settings(tiny_data, tmp_path, capsys):
    run = train.main(train.parse(tiny_args(tiny_data, tmp_path, "--skip-eval")))[0]
    with pytest.raises(ValueError, match="unknown planner setting 'depth'"):
        evaluate.evaluate(run, config.EvalSettings(episodes=1, max_steps=6),
                          compare=("depth=0",))  # fmt: skip
    res = evaluate.evaluate(run, config.EvalSettings(episodes=2, max_steps=6, regimes=("2.5",)),
                            compare=("tree_depth=2", "tree_depth=0"))  # fmt: skip
    assert "tree_depth=0 - tree_depth=2" in res["paired"]
    out = run / "eval/compare__tree_depth-2__tree_depth-0"
    first = (out / "results.json").read_text()
    evaluate.evaluate(run, config.EvalSettings(episodes=2, max_steps=6, regimes=("2.5",), seed=1),
                      compare=("tree_depth=2", "tree_depth=0"))  # fmt: skip
    assert (out / "results.json").read_text() == first  # another episode set: its own folder
    assert (out / "seed1/results.json").is_file()
    # an execution setting compares on the same episodes and equals --eval.replan-every
    every = config.EvalSettings(episodes=2, max_steps=6, regimes=("2.5",), replan_every=1)
    alone = evaluate.evaluate(run, every, compare=("tree_depth=0",))
    assert (out.parent / "compare__tree_depth-0/replan1/results.json").is_file()
    (out.parent / "compare__tree_depth-0/replan1/results.json").unlink()  # no reuse from it
    plain = config.EvalSettings(episodes=2, max_steps=6, regimes=("2.5",))
    both = evaluate.evaluate(run, plain, compare=("tree_depth=0", "tree_depth=0,replan_every=1"))
    once, again = (both["settings"][k]["returns"] for k in both["settings"])
    assert again == alone["settings"]["tree_depth=0"]["returns"] and once != again
    assert "tree_depth=0,replan_every=1 - tree_depth=0" in both["paired"]
    capsys.readouterr()
    evaluate.evaluate(run, every, compare=("tree_depth=0",))  # reused from the compare file
    assert "reusing the identical evaluation" in capsys.readouterr().out
    with pytest.raises(ValueError, match="replan_every takes a step count"):
        evaluate.split_execution("replan_every=x", 0)
    # a per-depth setting's "/" does not nest folders
    name = evaluate.folder_name(["sample_temperature=1/0/0", "bc"])
    assert name == "sample_temperature-1_0_0__bc"


def test_evaluations_are_reused_and_runs_pair(tiny_data, tmp_path, capsys):
    a = train.main(train.parse(tiny_args(tiny_data, tmp_path / "a", "--eval.regimes", "5")))[0]
    b = train.main(train.parse(tiny_args(tiny_data, tmp_path / "b", "--skip-eval",
                                         "--context-len", "1")))[0]  # fmt: skip
    capsys.readouterr()
    cfg = evaluate.cli(["--checkpoint", str(a), "--compare", "tree_depth=2", "tree_depth=0",
                        "--against", str(b)])  # fmt: skip
    assert cfg.eval.regimes == ("5",)  # the run's own evaluation settings are the defaults
    res = evaluate.main(cfg)
    assert "reusing the identical evaluation" in capsys.readouterr().out  # tree_depth=2
    assert (a / "eval/compare__tree_depth-2__tree_depth-0/results.json").is_file()
    for label in ("tree_depth=2", "tree_depth=0"):  # each setting paired across the runs
        assert f"{b.name}: {label} - {a.name}: {label}" in res["paired"]
    assert (a / f"eval/against__{b.name}__tree_depth-2__tree_depth-0/results.md").is_file()


def test_an_evaluation_is_redone_when_a_checkpoint_or_the_agent_code_changes(
    tiny_data, tmp_path, capsys, monkeypatch
):
    run = train.main(train.parse(tiny_args(tiny_data, tmp_path, "--eval.regimes", "0")))[0]
    settings = config.load_config(run).eval
    capsys.readouterr()
    evaluate.evaluate(run, settings)  # train.main evaluated it already
    assert "reusing the identical evaluation" in capsys.readouterr().out
    r = cli("evaluate.py", "--checkpoint", str(run))  # also as a script (evaluate is __main__)
    assert r.returncode == 0 and "reusing the identical evaluation" in r.stdout, r.stderr

    real = evaluate.provenance  # a planner module edited: same checkpoints, other source

    def edited(run_dir):
        p = real(run_dir)
        p["code"]["mcts"] = "0" * 64
        return p

    monkeypatch.setattr(evaluate, "provenance", edited)
    evaluate.evaluate(run, settings)
    out = capsys.readouterr().out
    assert "is not reused: mcts.py changed since" in out and "reusing" not in out
    monkeypatch.setattr(evaluate, "provenance", real)

    ck = torch.load(run / "prior.pt", weights_only=True)  # retrained into the same folder
    name = next(k for k in ck["model"]["model"] if k.endswith("weight"))
    ck["model"]["model"][name] += 1e-3
    data.atomic_save(ck, run / "prior.pt")
    evaluate.evaluate(run, settings)
    out = capsys.readouterr().out
    assert "is not reused: prior.pt" in out and "reusing" not in out
    evaluate.evaluate(run, settings)  # and the new evaluation is then the one reused
    assert "reusing the identical evaluation" in capsys.readouterr().out


def test_a_checkpoint_of_the_wrong_stage_or_env_is_one_clear_error(tiny_data, tmp_path):
    run = train.main(train.parse(tiny_args(tiny_data, tmp_path, "--skip-eval")))[0]
    shutil.copy(run / "prior.pt", tmp_path / "prior.bak")
    shutil.copy(run / "rqvae.pt", run / "prior.pt")  # stage 1 where stage 2 should be
    with pytest.raises(
        ValueError, match=r"prior.pt holds an RQ-VAE \(stage 1\) checkpoint, not a prior"
    ):
        config.load_run(run)
    ck = torch.load(tmp_path / "prior.bak", weights_only=True)
    ck["train_config"]["env"] = "walker2d"
    data.atomic_save(ck, run / "prior.pt")
    with pytest.raises(ValueError, match="trained on walker2d"):
        config.load_run(run)


def test_adroit_pomdp_from_a_d4rl_file(tmp_path):
    """Adroit: a user-supplied D4RL-layout file (here a small synthetic one), --pomdp."""
    torch.manual_seed(0)
    eps = collect.rollout("pen", [collect.Actor(45, 24, hidden=8)], [0.0], None, 2, 2, seed=0)
    path = data.write_hdf5(eps, tmp_path / "pen-expert.hdf5")
    cfg = train.parse(["--env", "pen", "--preset", "tiny", "--pomdp", "--dataset", str(path),
                       "--run-dir", str(tmp_path / "runs"), "--eval.max-steps", "9"])  # fmt: skip
    run = train.main(cfg)[0]
    res = json.loads((run / "eval/results.json").read_text())
    assert list(res["settings"]["default"]["per_regime"]) == ["0.0"]
    saved = json.loads((run / "config.json").read_text())
    assert saved["pomdp"] and saved["rqvae"]["obs_dim"] == 45 and saved["rqvae"]["act_dim"] == 24


def test_seeds_are_aggregated(tiny_data, tmp_path):
    runs = train.main(train.parse(tiny_args(tiny_data, tmp_path, "--seeds", "2",
                                            "--eval.regimes", "0")))  # fmt: skip
    assert len(runs) == 2 and runs[0] != runs[1]
    agg = json.loads((tmp_path / "hopper__itap__seeds0-1/results.json").read_text())
    assert agg["settings"]["default"]["per_regime"]["0.0"]["n"] == 2


def test_the_agent_builds_its_context_as_training_chunks_do():
    """The seam between training and acting: the context tokens ``evaluate.decide`` encodes
    at step t of an episode equal the context of ``ChunkSampler.chunk_at`` at t (left pads and
    the encoder's return masking included), at offsets that are and are not multiples of L."""
    torch.manual_seed(0)
    ep = collect.rollout("hopper", [collect.Actor(11, 3, hidden=16)], [2.5], None, 1, 1, seed=3)
    L, c, g = 3, 4, 0.99
    sampler = data.ChunkSampler(ep, L, c, g)
    T = len(ep[0])
    pad_to = lambda x, n: np.concatenate([x, np.zeros((n, *x.shape[1:]), x.dtype)])
    hist = evaluate.History(ep[0].observations[None], pad_to(ep[0].actions, L)[None],
                            pad_to(ep[0].rewards.astype(np.float64), L)[None])  # fmt: skip
    for t in (0, 2, 7, 12, 13, T - 1):
        tok, pad, seen = evaluate.context_tokens(hist, [0], t, L, c, g, sampler.normalizer)
        ch = sampler.chunk_at(np.array([0]), np.array([t]))
        np.testing.assert_array_equal(pad, ch.pad[:, :c].numpy())
        torch.testing.assert_close(
            data.mask_returns(torch.from_numpy(tok), c),
            data.mask_returns(ch.tokens[:, :c], c),
            atol=1e-5,
            rtol=1e-5,
        )
        raw = sampler.normalizer.unnormalize(ch.tokens[:, :c].numpy())
        steps = ch.rewards[:, :c].numpy(), ch.step_obs[:, :c].numpy()
        want = data.seen_features(data.TokenLayout(11, 3, L), raw, *steps)
        np.testing.assert_allclose(seen, np.where(pad[..., None], 0.0, want), atol=1e-4)
        assert seen.shape[-1] == data.seen_width(11, L)
        r = seen[..., 12 : 12 + L]  # the per-step rewards: the episode's own, and their G^(L)
        np.testing.assert_allclose(r @ g ** np.arange(L), seen[..., 0], atol=1e-4)
        for i in np.flatnonzero(~pad[0]):  # the later observations: the episode's own
            start = t + (i - c) * L
            later = seen[0, i, 12 + L :].reshape(L - 1, 11)
            np.testing.assert_allclose(later, ep[0].observations[start + 1 : start + L], atol=1e-6)
        assert pad.sum() == c - min(c, t // L)  # a context token needs a whole macro step


def renders() -> bool:
    """Whether MuJoCo can render offscreen here (EGL without a display), probed in a fresh
    process: a failed GL backend cannot be swapped for another inside one process."""
    probe = ("import envs; b = envs.EnvBatch('hopper', [0.0], render_size=16); b.reset([0]); "
             "b.render([0])")  # fmt: skip
    return (
        subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True).returncode == 0
    )


@pytest.mark.skipif(not renders(), reason="MuJoCo has no offscreen OpenGL backend here")
def test_video_renders_twin_episodes(tiny_data, tmp_path):
    from PIL import Image

    run = train.main(train.parse(tiny_args(tiny_data, tmp_path, "--skip-eval")))[0]
    rcfg = config.load_run(run, "cpu")
    slots, seeds = [0.0, 5.0], [3, 4]
    plain = evaluate.run_episodes(rcfg, slots, seeds, rcfg.cfg.planner, max_steps=7)
    shown = evaluate.run_episodes(rcfg, slots, seeds, rcfg.cfg.planner, max_steps=7,
                                  render_every=3, render_size=32)  # fmt: skip
    np.testing.assert_array_equal(plain["returns"], shown["returns"])  # rendering changes nothing
    for frames, n in zip(shown["frames"], shown["lengths"]):
        assert [t for t, _ in frames] == sorted({0, *range(3, n + 1, 3), n})
        assert all(f.shape == (32, 32, 3) and f.dtype == np.uint8 for _, f in frames)
        assert frames[0][1].std() > 0 and not np.array_equal(frames[0][1], frames[-1][1])
    settings = config.EvalSettings(episodes=2, max_steps=7, regimes=("0", "5"))
    out = evaluate.record_videos(run, settings, None, ("tree_depth=2", "tree_depth=0"), every=3,
                                 size=32)  # fmt: skip
    assert out == run / "eval/video"
    for label in ("tree_depth=2", "tree_depth=0"):
        for r in (0.0, 5.0):
            gif = Image.open(out / f"{label}__force{r}.gif")
            assert gif.size == (32, 32) and gif.n_frames >= 3
    assert sorted(p.name for p in out.glob("strip__*.png")) == [
        "strip__force0.0.png",
        "strip__force5.0.png",
    ]


FAULTS = """
import ctypes, resource, sys, torch
sys.path.insert(0, {root!r})
import config
try:  # first the opposite policy, fixed: every block above 128 KB mapped anew, unmapped freed
    applied = bool(ctypes.CDLL("libc.so.6").mallopt(-3, 128 << 10))  # M_MMAP_THRESHOLD
except (OSError, AttributeError):
    applied = False
if {keep}:
    applied = applied and config.keep_freed_memory()
faults = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for i in range(4):  # a batch's activations: ten 4 MB blocks alive at once, freed, again
    before = faults()
    xs = [torch.ones(1 << 20) for _ in range(10)]
    del xs
    print(applied, faults() - before)
"""


def test_kept_freed_memory_comes_back_without_page_faults():
    """``config.keep_freed_memory``: freed activations are reused as they are, without the
    page faults of memory handed back to the OS (40 MB: 10240 pages a round). glibc's own
    policy adapts to the process's history, so both processes start from the opposite policy
    fixed (every block mapped anew), which faults every round unless the function replaces
    it (a fresh process each: the policy is process-wide)."""
    root = str(Path(__file__).resolve().parents[1])
    rounds = {}
    for keep in (False, True):
        out = subprocess.run([sys.executable, "-c", FAULTS.format(root=root, keep=keep)],
                             capture_output=True, text=True, check=True).stdout.split()  # fmt: skip
        if out[0] == "False":
            pytest.skip("not glibc: its allocator keeps its own policy")
        rounds[keep] = [int(n) for n in out[1::2]]
    assert min(rounds[False][1:]) > 9000, rounds  # the count sees memory handed back
    # kept: rounds 3-4 reuse round 1's memory, at most a tenth of their 20480 pages faulted
    assert sum(rounds[True][2:]) <= 2048, rounds
