"""Does the planner's score rank macro-actions? A diagnostic on held-out chunks (not a test).

    python bench/value_check.py --checkpoint runs/<run> [--chunks 512]

For validation chunks of the run's dataset it encodes the real context, then scores the real
current stack and sampled candidate stacks exactly as ``mcts.build_tree`` does
(``G^(L) + gamma^L G(next)`` over N sampled outcomes), and compares with the realized
return-to-go ``G_t`` of the chunk's current token.
"""

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import config  # noqa: E402
import data  # noqa: E402
import mcts  # noqa: E402


@dataclass
class ValueCheckConfig:
    checkpoint: str
    """Run directory written by train.py."""
    chunks: int = 512
    """Validation chunks to score."""
    candidates: int = 16
    """Sampled candidate stacks per chunk, besides the real one."""


@torch.no_grad()
def main(args: ValueCheckConfig):
    run = config.load_run(args.checkpoint)
    cfg, model = run.cfg, run.model
    _, val = data.split_episodes(config.load_episodes(cfg), cfg.val_frac, cfg.seed)
    sampler = data.ChunkSampler(
        val, cfg.macro_len, cfg.context_len, cfg.gamma, run.norm, cfg.absorbing
    )
    ch = sampler.sample(args.chunks, np.random.default_rng(0))
    keep = ch.valid[:, -1]  # the next token is real, so G_t is fully known
    c, lay = cfg.context_len, cfg.rqvae.layout
    tokens, pad = ch.tokens[keep], ch.pad[keep]
    env = run.norm.unnormalize(tokens.numpy())
    codes = model.rq.encode(tokens, pad)
    obs = torch.from_numpy(env[:, c, lay.obs])
    node = model.node(obs, codes[:, :c], pad[:, :c])
    P, D, N = len(obs), codes.shape[-1], cfg.planner.n_outcomes
    g = torch.Generator().manual_seed(0)
    u = torch.rand(P, args.candidates, D, generator=g)
    pl = cfg.planner
    cand, _ = model.sample(node, args.candidates, 1, u, pl.sample_temperature, pl.sample_top)
    stacks = torch.cat([codes[:, c : c + 1], cand], 1)  # (P, 1 + S, D): the real one first
    uo = torch.rand(P, stacks.shape[1], N, D, generator=g)
    score = mcts.score_candidates(model, node, stacks, uo, pl)[0]  # (P, 1 + S)
    real_G = torch.from_numpy(env[:, c, lay.G])
    r = np.corrcoef(score[:, 0].numpy(), real_G.numpy())[0, 1]
    rank = (score[:, 1:] > score[:, :1]).float().mean().item()
    print(f"{P} chunks: corr(predicted score of the real stack, realized G_t) = {r:.3f}")
    print(f"predicted {score[:, 0].mean():.1f} vs realized {real_G.mean():.1f} (mean G_t)")
    print(
        f"spread of candidate scores within a node: {score[:, 1:].std(1).mean():.2f} "
        f"(std of realized G_t across chunks {real_G.std():.2f})"
    )
    print(f"fraction of sampled candidates scored above the real stack: {rank:.2f}")


if __name__ == "__main__":
    main(tyro.cli(ValueCheckConfig))
