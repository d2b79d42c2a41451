"""Swapping the prior touches prior.py alone: a minimal alternative trains and plans through
the same entry points (``prior.build`` / ``prior.load``; README "Changing the method").

The alternative keeps ``Prior``'s depth head and sampling and replaces its Transformer trunk
by an MLP over the flattened window of the last c stack embeddings (plus the observation):
what a user writing another temporal model would do.
"""

import json

import torch
from test_train import tiny_args, tiny_data  # noqa: F401  (the fixture)
from torch import nn

import config
import evaluate
import prior
import train


class MLPPrior(prior.Prior):
    """h_t = MLP([e_{t-c}, ..., e_{t-1}, obs]): no attention, a fixed window of c stacks."""

    def __init__(self, cfg: prior.PriorConfig, *stats):  # the normalizations, as Prior's
        super().__init__(cfg, *stats)
        del self.trunk
        w, c = cfg.width, cfg.context_len
        self.mlp = nn.Sequential(nn.Linear((c + 1) * w, 2 * w), nn.GELU(), nn.Linear(2 * w, w))

    def trunk_states(
        self, codes, pad, obs, past=None, start=0, first=True, seen=None, rows=None
    ):  # rows: a hint (the last rows suffice), ignored here
        B, c = codes.shape[0], self.cfg.context_len
        e = torch.where(pad.unsqueeze(-1), self.pad, self.code_emb(codes).sum(-2))
        if first:
            e = torch.cat([self.start.expand(B, 1, -1), e], 1)
        if past is not None:  # the "cache": embeddings; B / len(past) candidates per context
            past = past.repeat_interleave(B // past.shape[0], 0)
        so_far = e if past is None else torch.cat([past, e], 1)
        window = torch.cat([self.pad.expand(B, c, -1), so_far], 1)  # left pads before the start
        obs_n = (obs - self.obs_mean) / self.obs_std
        n_new = e.shape[1]
        h = torch.stack(
            [
                self.mlp(torch.cat([window[:, t : t + c].flatten(1), self.obs_emb(obs_n)], -1))
                for t in range(so_far.shape[1] - n_new + 1, so_far.shape[1] + 1)
            ],
            1,
        )  # (B, n_new, w): position t reads the c embeddings before it
        return h, so_far


def test_an_mlp_prior_trains_and_plans_through_the_same_entry_points(
    tiny_data,  # noqa: F811
    tmp_path,
    monkeypatch,
):
    monkeypatch.setattr(prior, "build", lambda cfg, *stats: MLPPrior(cfg, *stats))
    monkeypatch.setattr(prior, "load", lambda ck, expect=None: MLPPrior.from_checkpoint(ck, expect))
    run = train.main(train.parse(tiny_args(tiny_data, tmp_path, "--eval.regimes", "0")))[0]
    loaded = config.load_run(run)
    assert isinstance(loaded.model.prior, MLPPrior)
    assert not hasattr(loaded.model.prior, "trunk")
    res = json.loads((run / "eval/results.json").read_text())["settings"]["default"]
    assert len(res["returns"]) >= 1
    # the MLP's cached queries agree with its teacher-forced forward: the planner reads what
    # training fitted
    pr = loaded.model.prior
    c, D = pr.cfg.context_len, pr.cfg.depth
    codes = torch.randint(pr.cfg.codebook_size, (4, c + 2, D))
    pad = torch.zeros(4, c + 2, dtype=torch.bool)
    obs = torch.randn(4, pr.cfg.obs_dim)
    with torch.no_grad():
        tf = pr(codes, pad, obs)  # (4, c + 2, D, K)
        h, cache = pr.context_state(obs, codes[:, :c], pad[:, :c])
        h_next = pr.next_state(cache, codes[:, c], obs)
        torch.testing.assert_close(pr.head_logits(h, None, 0), tf[:, c, 0])
        torch.testing.assert_close(pr.head_logits(h_next, None, 0), tf[:, c + 1, 0])
    out = evaluate.evaluate(run, loaded.cfg.eval)  # reused: same checkpoints and code
    assert out["settings"]["default"]["returns"] == res["returns"]
