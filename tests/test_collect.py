import json

import numpy as np
import pytest

import collect
import data


def test_collect_end_to_end_tiny(tmp_path):
    cfg = collect.CollectConfig(
        env="hopper",
        dataset="all",
        retrain=True,
        steps_per_regime=200,
        snapshot_every=100,
        episodes_per_regime=2,
        eval_episodes=2,
        num_envs=2,
        replay_steps_per_snapshot=50,
        policy_dir=str(tmp_path / "pol"),
        data_dir=str(tmp_path / "data"),
    )
    collect.main(cfg)
    scores = json.loads((tmp_path / "pol/hopper/snapshots.json").read_text())
    assert set(scores) == {"snapshot_0000000", "snapshot_0000100", "snapshot_0000200"}
    med = data.load_dataset("medium", "hopper", cfg.data_dir)
    assert len(med) == 6 and sorted({e.regime for e in med}) == [0.0, 2.5, 5.0]
    me = data.load_dataset("medium-expert", "hopper", cfg.data_dir)
    assert len(me) == 12
    rep = data.load_dataset("medium-replay", "hopper", cfg.data_dir)
    _, medium, _ = collect.pick_snapshots("hopper", scores)
    n_snap = sorted(scores).index(medium) + 1
    assert sum(len(e) for e in rep) == 3 * 50 * n_snap  # exact step budget per snapshot
    stats = json.loads((tmp_path / "data/itap/hopper/medium-v0/stats.json").read_text())
    assert stats["regimes"]["2.5"]["episodes"] == 2
    assert "collect" in stats["command"] or "pytest" in stats["command"]


def test_rollout_is_seeded_and_consistent(tmp_path):
    actor = collect.Actor(11, 3, hidden=16)
    a = collect.rollout("hopper", [actor], [2.5], None, 3, 2, seed=4)
    b = collect.rollout("hopper", [actor], [2.5], None, 3, 2, seed=4)
    assert len(a) == 3
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.observations, y.observations)
    data.validate(a, "rollout")


def test_missing_policies_is_a_clear_error(tmp_path):
    cfg = collect.CollectConfig(policy_dir=str(tmp_path), data_dir=str(tmp_path))
    with pytest.raises(FileNotFoundError, match="--retrain"):
        collect.build_datasets(cfg)
    cfg.dataset = "expert"
    with pytest.raises(ValueError, match="unknown dataset 'expert'"):
        collect.build_datasets(cfg)
