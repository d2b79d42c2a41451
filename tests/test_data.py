import json
import pickle
import threading

import h5py
import numpy as np
import pytest
import torch

import data


def make_episodes(n=4, obs_dim=3, act_dim=2, seed=0, lengths=None):
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        T = lengths[i] if lengths else int(rng.integers(5, 12))
        term = np.zeros(T, bool)
        term[-1] = i % 2 == 0
        eps.append(
            data.Episode(
                rng.normal(size=(T + 1, obs_dim)).astype(np.float32),
                rng.uniform(-1, 1, (T, act_dim)).astype(np.float32),
                rng.normal(size=T).astype(np.float32),
                term,
                ~term & (np.arange(T) == T - 1),
                regime=float(i % 2) * 2.5,
            )
        )
    return eps


def flat_of(eps):
    return {
        "observations": np.concatenate([e.observations[:-1] for e in eps]),
        "next_observations": np.concatenate([e.observations[1:] for e in eps]),
        "actions": np.concatenate([e.actions for e in eps]),
        "rewards": np.concatenate([e.rewards for e in eps]),
        "terminals": np.concatenate([e.terminations for e in eps]),
        "timeouts": np.concatenate([e.truncations for e in eps]),
    }


def assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        for k in ("observations", "actions", "rewards", "terminations", "truncations"):
            np.testing.assert_array_equal(getattr(x, k), getattr(y, k))


def write_hdf5(path, flat):
    with h5py.File(path, "w") as f:
        for k, v in flat.items():
            f[k] = v


def test_minari_round_trip(tmp_path):
    eps = make_episodes()
    data.write_minari(data.local_id("toy", "medium"), eps, tmp_path)
    back = data.load_dataset("medium", "toy", tmp_path)
    assert_same(eps, back)
    assert [e.regime for e in back] == [e.regime for e in eps]


def test_minari_missing_names_the_fix(tmp_path):
    with pytest.raises(FileNotFoundError, match="collect.py"):
        data.load_dataset("medium", "hopper", tmp_path)


def test_load_dataset_reads_on_a_thread_of_its_own(tmp_path, monkeypatch):
    """The reader runs off the main thread (so its freed blocks stay out of the main thread's
    malloc arena), and its episodes and errors come back unchanged."""
    eps, threads, data_read = make_episodes(), [], data.read_dataset

    def read(*args):
        threads.append(threading.current_thread())
        return data_read(*args)

    data.write_minari(data.local_id("toy", "medium"), eps, tmp_path)
    monkeypatch.setattr(data, "read_dataset", read)
    assert_same(eps, data.load_dataset("medium", "toy", tmp_path))
    assert len(threads) == 1 and threads[0] is not threading.main_thread()
    with pytest.raises(FileNotFoundError, match="collect.py"):
        data.load_dataset("medium", "hopper", tmp_path / "none")


def test_hdf5_round_trip_and_errors(tmp_path):
    eps = make_episodes()
    write_hdf5(tmp_path / "d.hdf5", flat_of(eps))
    assert_same(eps, data.load_dataset(str(tmp_path / "d.hdf5"), "toy"))
    assert_same(eps, data.load_hdf5(data.write_hdf5(eps, tmp_path / "ours.hdf5")))

    flat = flat_of(eps)
    del flat["timeouts"]
    write_hdf5(tmp_path / "nokey.hdf5", flat)
    with pytest.raises(ValueError, match="nokey.hdf5: missing key 'timeouts'"):
        data.load_hdf5(tmp_path / "nokey.hdf5")

    flat = flat_of(eps)
    flat["rewards"][3] = np.nan
    write_hdf5(tmp_path / "nan.hdf5", flat)
    with pytest.raises(ValueError, match="nan.hdf5: 'rewards' contains NaN"):
        data.load_hdf5(tmp_path / "nan.hdf5")

    flat = flat_of(eps)
    flat["actions"] = flat["actions"][:-2]
    write_hdf5(tmp_path / "short.hdf5", flat)
    with pytest.raises(ValueError, match="'actions' has .* rows but 'rewards'"):
        data.load_hdf5(tmp_path / "short.hdf5")

    raw = (tmp_path / "d.hdf5").read_bytes()
    (tmp_path / "cut.hdf5").write_bytes(raw[: len(raw) // 3])
    with pytest.raises(ValueError, match="cut.hdf5: not a readable HDF5 file"):
        data.load_hdf5(tmp_path / "cut.hdf5")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        data.load_hdf5(tmp_path / "missing.hdf5")


def test_pickle_boundaries_without_timeouts(tmp_path):
    eps = make_episodes(n=5)
    flat = flat_of(eps)
    del flat["timeouts"]
    with open(tmp_path / "d.pkl", "wb") as f:
        pickle.dump(flat, f)
    back = data.load_dataset(str(tmp_path / "d.pkl"), "toy")
    assert [len(e) for e in back] == [len(e) for e in eps]  # split at obs jumps and terminals
    for x, y in zip(eps, back):
        np.testing.assert_array_equal(x.observations, y.observations)
    with open(tmp_path / "bad.pkl", "wb") as f:
        pickle.dump({k: v for k, v in flat.items() if k != "next_observations"}, f)
    with pytest.raises(ValueError, match="missing key 'next_observations'"):
        data.load_pickle(tmp_path / "bad.pkl")
    (tmp_path / "cut.pkl").write_bytes((tmp_path / "d.pkl").read_bytes()[:50])
    with pytest.raises(ValueError, match="cut.pkl: not a readable pickle"):
        data.load_pickle(tmp_path / "cut.pkl")


def test_validate_rejects_stale_buffers_and_empty():
    ep = make_episodes(n=1)[0]
    ep.observations[:] = ep.observations[0]
    with pytest.raises(ValueError, match="identical"):
        data.validate([ep], "x")
    with pytest.raises(ValueError, match="no episodes"):
        data.validate([], "x")


def test_returns_match_brute_force():
    r = np.random.default_rng(0).normal(size=17)
    g, L = 0.9, 3
    G = data.returns_to_go(r, g)
    GL = data.macro_returns(r, g, L)
    for t in range(18):
        assert G[t] == pytest.approx(sum(g ** (i - t) * r[i] for i in range(t, 17)))
        assert GL[t] == pytest.approx(sum(g**i * r[t + i] for i in range(L) if t + i < 17))


def test_tokens_layout_any_offset_and_padding():
    eps = make_episodes(n=2, lengths=[7, 9])
    L, g = 3, 0.99
    table = data.TokenTable(eps, L, g)
    ep = eps[1]
    tok, real = table.tokens(np.array([1, 1, 1, 1]), np.array([-3, 4, 8, 9]))
    assert tok.shape == (4, 2 + 3 + L * 2)
    assert list(real) == [False, True, True, False]
    assert np.all(tok[0] == 0)  # left pad
    G = data.returns_to_go(ep.rewards, g)
    np.testing.assert_allclose(tok[1, 0], G[4], rtol=1e-6)
    np.testing.assert_allclose(tok[1, 1], data.macro_returns(ep.rewards, g, L)[4], rtol=1e-6)
    np.testing.assert_array_equal(tok[1, 2:5], ep.observations[4])
    np.testing.assert_array_equal(tok[1, 5:], ep.actions[4:7].reshape(-1))  # offset 4, not 3k
    np.testing.assert_array_equal(tok[2, 5:7], ep.actions[8])  # last step, rest zero
    assert np.all(tok[2, 7:] == 0)
    np.testing.assert_array_equal(tok[3, 2:5], ep.observations[9])  # end pad: final obs
    assert tok[3, 0] == 0 and tok[3, 1] == 0 and np.all(tok[3, 5:] == 0)


def test_terminations_are_absorbing_truncations_are_padding():
    eps = make_episodes(n=2, lengths=[7, 9])  # episode 0 terminates, episode 1 is truncated
    L, g = 3, 0.99
    ep, t = np.array([0, 0, 1]), np.array([7, 10, 9])
    tok, real = data.TokenTable(eps, L, g, absorbing=True).tokens(ep, t)
    assert list(real) == [True, True, False]  # after a fall: a real token; after a time limit: not
    for i in (0, 1):  # the absorbing token: zero returns, the final observation, no action
        assert tok[i, 0] == 0 and tok[i, 1] == 0 and np.all(tok[i, 5:] == 0)
        np.testing.assert_array_equal(tok[i, 2:5], eps[0].observations[7])
    _, real = data.TokenTable(eps, L, g, absorbing=False).tokens(ep, t)
    assert not real.any()
    # the sampler also draws the absorbing step as a current token, of terminated episodes only
    s = data.ChunkSampler(eps, L, 2, g, absorbing=True)
    assert len(s) == 7 + 1 + 9
    assert set(s.t_of_step[s.ep_of_step == 0]) == set(range(8))
    assert set(s.t_of_step[s.ep_of_step == 1]) == set(range(9))
    ch = s.chunk_at(np.array([0, 0, 1]), np.array([5, 7, 8]))  # next token past the end
    assert ch.valid[:, -1].tolist() == [True, True, False]
    assert len(data.ChunkSampler(eps, L, 2, g, absorbing=False)) == 7 + 9


def test_chunks_shapes_masks_and_normalizer_round_trip():
    eps = make_episodes(n=6)
    c, L = 3, 2
    sampler = data.ChunkSampler(eps, L=L, c=c, gamma=0.99)
    chunk = sampler.sample(64, np.random.default_rng(0))
    F = 2 + 3 + L * 2
    assert chunk.tokens.shape == (64, c + 2, F) and chunk.tokens.dtype == torch.float32
    assert chunk.pad.shape == chunk.valid.shape == (64, c + 2)
    assert chunk.valid[:, c].all()  # the current token is always real
    assert not chunk.pad[:, c:].any()
    assert (chunk.tokens[chunk.pad] == 0).all()
    assert chunk.pad.any() and (~chunk.valid[:, -1]).any()  # starts and ends both occur
    # left pads are contiguous at the front
    assert (chunk.pad[:, 1:] <= chunk.pad[:, :-1]).all()

    one = sampler.chunk_at(np.array([2]), np.array([0]))
    assert one.pad[0, :c].all() and one.valid[0, c]

    masked = data.mask_returns(chunk.tokens, c)
    assert (masked[..., 0] == 0).all()
    assert (masked[:, -2:, 1] == 0).all()
    torch.testing.assert_close(masked[:, :-2, 1], chunk.tokens[:, :-2, 1])
    torch.testing.assert_close(masked[..., 2:], chunk.tokens[..., 2:])
    prefix = data.mask_returns(chunk.tokens[:, :c], c)  # the context alone: G^(L) kept
    torch.testing.assert_close(prefix[..., 1], chunk.tokens[:, :c, 1])

    norm = data.Normalizer.from_state_dict(sampler.normalizer.state_dict())
    x = np.random.default_rng(1).normal(size=(5, F)).astype(np.float32)
    np.testing.assert_allclose(norm.unnormalize(sampler.normalizer.normalize(x)), x, atol=1e-5)
    t = torch.from_numpy(x)
    torch.testing.assert_close(norm.unnormalize(norm.normalize(t)), t)
    np.testing.assert_allclose(norm.unnormalize(x[:, 2:5], 2, 5), norm.unnormalize(x)[:, 2:5])


def test_token_layout_builds_and_reads_back_every_field():
    lay = data.TokenLayout(obs_dim=3, act_dim=2, L=2)
    assert lay.size == 2 + 3 + 2 * 2
    G, GL = np.array([1.0, 2.0]), np.array([0.5, -0.5])
    obs, act = np.arange(6.0).reshape(2, 3), np.arange(8.0).reshape(2, 2, 2)
    x = lay.build(G, GL, obs, act)
    np.testing.assert_array_equal(x, np.concatenate([G[:, None], GL[:, None], obs,
                                                     act.reshape(2, 4)], -1))  # fmt: skip
    np.testing.assert_array_equal(lay.build(G, GL, obs, act.reshape(2, 4)), x)  # flattened m
    f = lay.fields(torch.from_numpy(x))
    np.testing.assert_array_equal(f["actions"].numpy(), act)
    np.testing.assert_array_equal(f["obs"].numpy(), obs)
    assert f["G"].tolist() == [1.0, 2.0] and f["GL"].tolist() == [0.5, -0.5]


def test_split_is_by_episode_and_seeded():
    eps = make_episodes(n=20)
    tr, va = data.split_episodes(eps, 0.1, seed=0)
    assert len(tr) == 18 and len(va) == 2
    tr2, va2 = data.split_episodes(eps, 0.1, seed=0)
    assert [id(e) for e in va] == [id(e) for e in va2]


def test_minari_write_under_a_relative_data_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    eps = make_episodes(n=2)
    data.write_minari(data.local_id("toy", "medium", 100_000), eps, "data")
    assert_same(eps, data.load_dataset("medium", "toy", "data", 100_000))
    assert [p.name for p in (tmp_path / "data/itap/toy").iterdir()] == ["medium-100k-v0"]


def test_write_report_writes_both_files_whole_and_replaces(tmp_path, monkeypatch):
    stem = tmp_path / "deep" / "medium-expert"  # a dot-free stem whose name has a dash
    data.write_report(stem, {"a": [1, 2]}, "| a |\n\n", quiet=True)
    assert json.loads((tmp_path / "deep" / "medium-expert.json").read_text()) == {"a": [1, 2]}
    assert (tmp_path / "deep" / "medium-expert.md").read_text() == "| a |\n"
    # a failed write leaves the old report, never a half-written one
    monkeypatch.setattr(data.os, "replace", lambda *a: (_ for _ in ()).throw(OSError("disk")))
    with pytest.raises(OSError):
        data.write_report(stem, {"a": [3]}, "new", quiet=True)
    assert json.loads((tmp_path / "deep" / "medium-expert.json").read_text()) == {"a": [1, 2]}
    assert sorted(p.name for p in (tmp_path / "deep").iterdir() if not p.name.endswith(".tmp")) == [
        "medium-expert.json",
        "medium-expert.md",
    ]
