"""Falls cost their future: with absorbing terminations a trained model scores the macro-action
that ends the episode below the safe ones, although it pays more right away."""

import dataclasses

import numpy as np
import pytest
import torch

import config
import data
import mcts
import train
from synthetic import falling_episodes


def current_scores(run, episodes, absorbing):
    """The planner's score (``mcts.score_candidates``) of the real current stack of every
    chunk with two real context tokens -> (scores of falls, scores of two safe steps)."""
    run = config.load_run(run)
    model, cfg = run.model, run.cfg
    L, c = cfg.macro_len, cfg.context_len
    s = data.ChunkSampler(episodes, L, c, cfg.gamma, run.norm, absorbing=absorbing)
    at = [(e, t) for e, ep in enumerate(episodes) for t in range(c * L, len(ep))]
    ep, t = np.array(at).T
    ch = s.chunk_at(ep, t)
    codes = model.rq.encode(ch.tokens[:, : c + 1], ch.pad[:, : c + 1])
    obs = torch.as_tensor(np.stack([episodes[e].observations[i] for e, i in at]))
    node = model.node(obs, codes[:, :c], ch.pad[:, :c])
    planner = dataclasses.replace(cfg.planner, n_outcomes=8)
    u = torch.rand(len(at), 1, 8, codes.shape[-1], generator=torch.Generator().manual_seed(0))
    score = mcts.score_candidates(model, node, codes[:, c : c + 1], u, planner)[0][:, 0]
    first = np.array([episodes[e].actions[i, 0] for e, i in at])
    second = np.array(
        [episodes[e].actions[i + 1, 0] if i + 1 < len(episodes[e]) else 0 for e, i in at]
    )
    score = score.numpy()
    return score[first < 0], score[(first > 0) & (second > 0)]


@pytest.mark.parametrize("absorbing", [True, False])
def test_a_trained_model_scores_falls_by_their_future(tmp_path, absorbing):
    episodes = falling_episodes()
    stage = config.StageConfig(steps=250, batch_size=64, lr=1e-3, warmup=20)
    cfg = dataclasses.replace(
        config.preset_config("tiny", "hopper"),
        macro_len=2,
        context_len=2,
        absorbing=absorbing,
        run_dir=str(tmp_path),
        stage1=stage,
        stage2=stage,
        val_every=10**6,
        ckpt_every=10**6,
    )
    falls, safe = current_scores(train.fit(cfg, episodes), episodes, absorbing)
    assert len(falls) > 50 and len(safe) > 500
    if absorbing:  # the fall pays 3 now and nothing after: far below 2 now plus a future
        assert falls.mean() < safe.mean() - 4.0
    else:  # unsupervised, the fall's future looks like any other: it out-scores safe steps
        assert falls.mean() > safe.mean()
