import json

import numpy as np
import pytest

import collect
import data
import envs
import evaluate


def test_collect_end_to_end_tiny(tmp_path):
    cfg = collect.CollectConfig(
        env="hopper",
        dataset="all",
        retrain=True,
        steps_per_regime=200,
        snapshot_every=100,
        size=3 * 60,
        eval_episodes=2,
        num_envs=2,
        policy_dir=str(tmp_path / "pol"),
        data_dir=str(tmp_path / "data"),
    )
    collect.main(cfg)
    scores = json.loads((tmp_path / "pol/hopper/snapshots.json").read_text())
    assert set(scores) == {"snapshot_0000000", "snapshot_0000100", "snapshot_0000200"}
    for name in collect.DATASETS:  # --size transitions, a third per regime
        eps = data.load_dataset(name, "hopper", cfg.data_dir, cfg.size)
        assert sorted({e.regime for e in eps}) == [0.0, 2.5, 5.0]
        for r in (0.0, 2.5, 5.0):
            assert sum(len(e) for e in eps if e.regime == r) == 60, (name, r)
        # the statistics table describes the data as it reads back
        path = tmp_path / "data" / data.local_id("hopper", name, cfg.size) / "stats.json"
        stats = json.loads(path.read_text())
        for r, row in stats["regimes"].items():
            mine = [e for e in eps if e.regime == float(r)]
            assert row["episodes"] == len(mine) and row["transitions"] == 60
    # medium-expert: half from the medium snapshot, half from the expert one
    me = data.load_dataset("medium-expert", "hopper", cfg.data_dir, cfg.size)
    med = data.load_dataset("medium", "hopper", cfg.data_dir, cfg.size)
    np.testing.assert_array_equal(me[0].observations[:5], med[0].observations[:5])


def test_rollout_is_seeded_and_consistent(tmp_path):
    actor = collect.Actor(11, 3, hidden=16)
    a = collect.rollout("hopper", [actor], [2.5], None, 3, 2, seed=4)
    b = collect.rollout("hopper", [actor], [2.5], None, 3, 2, seed=4)
    assert len(a) == 3
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.observations, y.observations)
    data.validate(a, "rollout")


def test_rollout_does_not_depend_on_the_number_of_processes():
    """Two worker processes roll out the same transitions, in the same order, as one; each
    (actor, regime) is ``ROLLOUT_PARTS`` parts with seeds of their own, apart from the
    evaluation's episode seeds."""
    actor = collect.Actor(11, 3, hidden=16)
    one = collect.rollout("hopper", [actor], [0.0, 5.0], 300, None, 4, seed=3, workers=1)
    two = collect.rollout("hopper", [actor], [0.0, 5.0], 300, None, 4, seed=3, workers=2)
    assert len(one) == len(two)
    for x, y in zip(one, two, strict=True):
        assert x.regime == y.regime
        np.testing.assert_array_equal(x.observations, y.observations)
        np.testing.assert_array_equal(x.actions, y.actions)
        np.testing.assert_array_equal(x.truncations, y.truncations)
    assert all(sum(len(e) for e in one if e.regime == r) == 300 for r in (0.0, 5.0))
    assert [collect.share(301, k) for k in range(2)] == [151, 150]  # each part's steps
    seeds = [collect.part_seeds(s, p) for s in range(3) for p in range(4)]
    assert len({n for n, _ in seeds}) == len({r for _, r in seeds}) == 12
    assert min(r for _, r in seeds) >= 2**40 > max(evaluate.episode_seeds(9, 600))


def test_missing_policies_is_a_clear_error(tmp_path):
    cfg = collect.CollectConfig(policy_dir=str(tmp_path), data_dir=str(tmp_path))
    with pytest.raises(FileNotFoundError, match="--retrain"):
        collect.build_datasets(cfg)
    cfg.dataset = "expert"
    with pytest.raises(ValueError, match="unknown dataset 'expert'"):
        collect.build_datasets(cfg)


@pytest.mark.parametrize(
    "env, medium, expert",
    [("hopper", "snapshot_0090000", "snapshot_0110000"),
     ("walker2d", "snapshot_0140000", "snapshot_0300000")],
)  # fmt: skip
def test_the_committed_policies_build_every_dataset(env, medium, expert, tmp_path, capsys):
    """A fresh clone makes its data from policies/{env}/ alone (no --retrain, no download)."""
    cfg = collect.CollectConfig(env=env, dataset="all", size=3 * 40, num_envs=2,
                                data_dir=str(tmp_path))  # fmt: skip
    report = collect.build_datasets(cfg)
    out = capsys.readouterr().out
    assert f"medium = {medium}" in out and f"expert = {expert}" in out
    regimes = envs.get_spec(env).train_regimes
    for name in collect.DATASETS:
        eps = data.load_dataset(name, env, cfg.data_dir, cfg.size)
        assert sorted({e.regime for e in eps}) == sorted(regimes)
        assert set(report[name]["regimes"]) == {str(float(r)) for r in regimes}


def test_a_dataset_is_built_again_when_its_recipe_changes(tmp_path, monkeypatch, capsys):
    """stats.json records the recipe; a run that finds our dataset made by other code or
    policies builds it again with the settings it was built with (the same episodes, where
    the change does not touch them), and leaves a dataset collect.py did not write as it is."""
    import dataclasses

    import config

    cfg = collect.CollectConfig(env="hopper", dataset="medium", size=3 * 20, num_envs=2,
                                data_dir=str(tmp_path / "data"))  # fmt: skip
    collect.build_datasets(cfg)
    folder = tmp_path / "data" / data.local_id("hopper", "medium", cfg.size)
    saved = json.loads((folder / "stats.json").read_text())["recipe"]
    assert saved == collect.recipe(cfg, "medium") and saved["settings"]["num_envs"] == 2
    # the settings are the dataset's own: asking with others neither stales nor changes them
    why, kept = collect.stale(dataclasses.replace(cfg, num_envs=32))
    assert why == "" and kept.num_envs == 2
    pol = tmp_path / "pol"
    (pol / "hopper").mkdir(parents=True)
    for f in (collect.POLICY_DIR / "hopper").iterdir():
        (pol / "hopper" / f.name).write_bytes(f.read_bytes())
    moved = dataclasses.replace(cfg, policy_dir=str(pol))
    assert collect.stale(moved)[0] == ""  # the files' content counts, not where they are
    (pol / "hopper" / "snapshots.json").write_text("{}")
    assert collect.stale(moved)[0] == "the policy files"
    before = data.load_dataset("medium", "hopper", cfg.data_dir, cfg.size)
    run = config.TrainConfig(env="hopper", dataset="medium", data_size=cfg.size,
                             data_dir=cfg.data_dir)  # fmt: skip
    monkeypatch.setitem(collect.RECIPE_CODE, "collect", "0" * 64)  # as if collect.py changed
    assert collect.stale(cfg)[0] == "collect.py"
    capsys.readouterr()
    again = config.load_episodes(run)
    assert "another recipe (collect.py): building it again" in capsys.readouterr().out
    assert collect.stale(cfg)[0] == ""  # rebuilt under the current recipe, with num_envs 2 ...
    for x, y in zip(before, again, strict=True):  # ... so the same episodes
        np.testing.assert_array_equal(x.observations, y.observations)
    config.load_episodes(run)
    assert "building" not in capsys.readouterr().out  # current: read, not rebuilt
    (folder / "stats.json").unlink()  # a dataset of the user's own under our id
    assert collect.stale(cfg)[0] == "" and len(config.load_episodes(run)) == len(before)
    assert collect.recipe_change(None, saved) == "it predates recipe records"
