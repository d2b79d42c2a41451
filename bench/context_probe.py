"""What the context carries: a linear probe for the hidden variable, and how much the prior's
choice moves with the context's rewards (a diagnostic, not a test).

    python bench/context_probe.py --checkpoint runs/<run> [--chunks 4096] [--threads 1]

On held-out chunks (the run's validation episodes), with the agent's own pipeline: the c
context tokens are encoded to codes by the RQ-VAE, and the prior's state ``h`` at the current
token is ``Prior.context_state(current observation, context codes, seen)`` (``seen``, the
context's real G^(L), observations and per-step rewards, read only by a ``context_returns`` /
``context_obs`` / ``context_rewards`` prior), the state that picks the stack the agent plays.

(a) **Probe.** Ridge regression from ``h`` to the hidden variable -- the episode's force
    regime on Stochastic MuJoCo; on a POMDP run the masked observation channels (pen: the
    goal), read from the unmasked data -- fitted on half the chunks, R^2 on the other half;
    and the same with the context blanked (every context token a pad, as at an episode's
    start), so that the difference is what the history adds beyond the current observation;
    and the same probe on the raw normalized inputs (the context tokens and the current
    observation, and the current observation alone), what a linear read-out of the agent's
    inputs finds. ``--mlp-epochs N`` adds a nonlinear read-out of each (``mlp_r2``).
(b) **Sensitivity.** The KL divergence of the prior's depth-1 distribution, and the share of
    chunks whose greedy depth-1 code changes, when every context token's G^(L) is shifted by
    ``--shift`` of its spread in the data (or ``--gl-shift`` in env units; then re-encoded,
    and read raw by a ``context_returns`` prior; each of its L per-step rewards shifted by the
    equal share, read by a ``context_rewards`` prior), against the same shift of the context
    tokens' observations.

Writes ``<run>/eval/probe[/before<N>]/probe.{json,md}``.
"""

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import config  # noqa: E402
import data  # noqa: E402
import envs  # noqa: E402


@dataclass
class ProbeConfig:
    checkpoint: str
    """Run directory written by train.py."""
    chunks: int = 4096
    """Held-out chunks (half fit the probe, half score it)."""
    shift: float = 1.0
    """The sensitivity's shift, in stds of the field in the data (normalized units)."""
    gl_shift: float = 0.0
    """The G^(L) shift in env units instead (0: ``shift`` stds), e.g. what the hidden variable
    moves a macro-step's reward by (pen: its goal term is within +-1 per step, so about 3)."""
    before: int = 0
    """Only chunks whose current step is below this (0: all), e.g. pen's first steps, before
    the pen is turned to the goal and the observation shows where the goal is."""
    ridge: float = 1e-2
    """Ridge penalty per chunk of the probe (on standardized states)."""
    mlp_epochs: int = 0
    """Also a nonlinear read-out of each state (``mlp_r2``) for this many epochs (0: off; 200
    takes about a minute per row at 8192 chunks on one thread)."""
    threads: int = 1


def held_out_chunks(cfg: config.TrainConfig, norm, n: int, before: int = 0):
    """n chunks of the run's validation episodes (as the run normalizes them; with ``before``
    only those whose current step is below it) and the hidden variable of each, ``(n, k)``:
    the regime, or on a POMDP run the masked channels of the unmasked current observation."""
    plain = config.load_episodes(dataclasses.replace(cfg, pomdp=False))
    _, val = data.split_episodes(plain, cfg.val_frac, cfg.seed)
    mask = list(envs.get_spec(cfg.env).pomdp_mask) if cfg.pomdp else []
    seen = [dataclasses.replace(e, observations=envs.mask_observations(cfg.env, e.observations))
            for e in val] if cfg.pomdp else val  # fmt: skip
    sampler = data.ChunkSampler(seen, cfg.macro_len, cfg.context_len, cfg.gamma, norm,
                                cfg.absorbing)  # fmt: skip
    rng = np.random.default_rng(12345)
    if before:
        early = np.flatnonzero(sampler.t_of_step < before)
        idx = early[rng.integers(0, len(early), n)]
    else:
        idx = sampler.sample_index(n, rng)
    ch = sampler.chunk_of(idx)
    if cfg.pomdp:  # the current observation's hidden channels, from the unmasked episodes
        ep, t = sampler.ep_of_step[idx], sampler.t_of_step[idx]
        obs = np.stack([val[e].observations[k] for e, k in zip(ep, t)])
        target, names = obs[:, mask], [f"obs[{i}] (masked)" for i in mask]
    else:
        target, names = ch.regime.numpy()[:, None], ["force regime"]
    return ch, target.astype(np.float64), names


@torch.no_grad()
def prior_state(
    run: config.Run, tokens, pad, rewards, later, blank: bool = False, own_seen: bool = False
):
    """h ``(B, w)`` at the current token (position c) of chunks ``tokens`` ``(B, T, F)`` with
    per-step rewards ``(B, T, L)`` and later observations ``(B, T, L-1, obs_dim)`` (env
    units); ``own_seen``: a prior that reads the context's real
    [G^(L), o, r_1..r_L, o_2..o_L] (``reads_seen``) reads what its codes reconstruct instead
    (what the raw inputs add beyond the codes)."""
    model, c = run.model, run.cfg.context_len
    lay = run.cfg.rqvae.layout
    ctx_pad = torch.ones_like(pad[:, :c]) if blank else pad[:, :c]
    codes = model.rq.encode(tokens[:, :c], ctx_pad)
    mean, std = (torch.as_tensor(x[lay.obs]) for x in (run.norm.mean, run.norm.std))
    obs = tokens[:, c, lay.obs] * std + mean
    if own_seen:  # the planner's node without seen estimates it from the decoded codes
        return model.node(obs, codes, ctx_pad)["h"]
    seen = data.seen_features(lay, run.norm.unnormalize(tokens[:, :c]), rewards[:, :c],
                              later[:, :c])  # fmt: skip
    return model.prior.context_state(obs, codes, ctx_pad, seen)[0]


def ridge_r2(x: np.ndarray, y: np.ndarray, lam: float, per_target: bool = False):
    """R^2 of a ridge fit on the first half of the rows, on the second: the mean over the
    targets (columns of y), or with ``per_target`` each target's ``(k,)``."""
    n = len(x) // 2
    mu, sd = x[:n].mean(0), x[:n].std(0) + 1e-8
    X = np.c_[(x - mu) / sd, np.ones(len(x))]
    A = X[:n].T @ X[:n] + lam * n * np.eye(X.shape[1])
    w = np.linalg.solve(A, X[:n].T @ y[:n])
    resid = ((X[n:] @ w - y[n:]) ** 2).sum(0)
    total = ((y[n:] - y[:n].mean(0)) ** 2).sum(0)
    r2 = 1 - resid / np.maximum(total, 1e-12)
    return r2 if per_target else float(np.mean(r2))


def mlp_r2(x: np.ndarray, y: np.ndarray, epochs: int, per_target: bool = False, seed: int = 0):
    """R^2 of a nonlinear read-out: a 2-layer GELU MLP (width 256, AdamW) fit to the
    standardized targets on the first half of the rows, the epoch picked on that half's last
    quarter, scored on the second half (as ``ridge_r2``)."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    n = len(x) // 2
    fit = n * 3 // 4
    x = torch.as_tensor(x, dtype=torch.float32)
    y = torch.as_tensor(y, dtype=torch.float32)
    x = (x - x[:fit].mean(0)) / (x[:fit].std(0) + 1e-6)
    y = (y - y[:fit].mean(0)) / (y[:fit].std(0) + 1e-6)
    net = nn.Sequential(nn.Linear(x.shape[1], 256), nn.GELU(), nn.Linear(256, 256), nn.GELU(),
                        nn.Linear(256, y.shape[1]))  # fmt: skip
    opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-2)

    def r2(lo, hi):
        with torch.no_grad():
            resid = ((net(x[lo:hi]) - y[lo:hi]) ** 2).sum(0)
        return 1 - resid / ((y[lo:hi] - y[:fit].mean(0)) ** 2).sum(0).clamp_min(1e-12)

    best, state = -np.inf, None
    for _ in range(epochs):
        for b in torch.randperm(fit, generator=gen).split(256):
            loss = ((net(x[b]) - y[b]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        score = float(r2(fit, n).mean())
        if score > best:
            best, state = score, {k: v.clone() for k, v in net.state_dict().items()}
    net.load_state_dict(state)
    out = r2(n, len(x)).numpy().astype(np.float64)
    return out if per_target else float(out.mean())


@torch.no_grad()
def sensitivity(run: config.Run, ch, field: slice, shift: float) -> dict:
    """KL(base || shifted) of the depth-1 distribution and the share of changed greedy
    depth-1 codes when the context tokens' ``field`` moves by ``shift`` (normalized; a shift
    of G^(L) moves each of the token's per-step rewards by its equal share too, one of the
    observations its later observations by as much)."""
    c, pr, lay = run.cfg.context_len, run.model.prior, run.cfg.rqvae.layout
    moved, rewards, later = ch.tokens.clone(), ch.rewards.clone(), ch.step_obs.clone()
    real = ~ch.pad[:, :c]
    moved[:, :c, field] += shift * real.unsqueeze(-1)
    if field.start == lay.GL:
        by = torch.tensor(shift * run.norm.std[lay.GL]) * real
        rewards[:, :c] += data.spread_return(by, lay.L, run.cfg.gamma)
    if field == lay.obs:
        by = torch.as_tensor(shift * run.norm.std[lay.obs], dtype=later.dtype)
        later[:, :c] += by * real[..., None, None]
    state = lambda tok, rew, lat: prior_state(run, tok, ch.pad, rew, lat)
    base = state(ch.tokens, ch.rewards, ch.step_obs)
    base = torch.log_softmax(pr.head_logits(base, None, 0), -1)
    new = torch.log_softmax(pr.head_logits(state(moved, rewards, later), None, 0), -1)
    kl = (base.exp() * (base - new)).sum(-1)
    changed = base.argmax(-1) != new.argmax(-1)
    return {"kl": float(kl.mean()), "greedy_changed": float(changed.float().mean())}


def main(args: ProbeConfig) -> dict:
    config.setup_process(args.threads)
    run = config.load_run(args.checkpoint)
    cfg = run.cfg
    ch, target, names = held_out_chunks(cfg, run.norm, args.chunks, args.before)
    c = cfg.context_len
    lay = cfg.rqvae.layout
    # what the agent's inputs hold: the context tokens and the current observation (not the
    # current token's action or G^(L): the data's own answer)
    raw = np.c_[ch.tokens[:, :c].flatten(1).numpy(), ch.tokens[:, c, lay.obs].numpy()]
    inputs = (ch.tokens, ch.pad, ch.rewards, ch.step_obs)
    states = {
        "full context": prior_state(run, *inputs).numpy(),
        "context blanked": prior_state(run, *inputs, blank=True).numpy(),
        "the raw inputs (context tokens + current observation), no model": raw,
        "the current observation alone, no model": ch.tokens[:, c, lay.obs].numpy(),
    }
    if run.model.prior.cfg.reads_seen:
        own = prior_state(run, *inputs, own_seen=True).numpy()
        states = {"full context, G^(L), o and r as its codes reconstruct them": own, **states}
    per = {k: ridge_r2(x, target, args.ridge, per_target=True) for k, x in states.items()}
    if args.mlp_epochs:
        per.update({f"{k} (MLP read-out)": mlp_r2(x, target, args.mlp_epochs, per_target=True)
                    for k, x in states.items()})  # fmt: skip
    r2 = {k: float(v.mean()) for k, v in per.items()}
    gl_std = float(run.norm.std[lay.GL])
    gl_shift = args.gl_shift / gl_std if args.gl_shift else args.shift
    sens = {
        f"context G^(L) + {gl_shift:.3g} std ({gl_shift * gl_std:.3g} env units)": sensitivity(
            run, ch, slice(lay.GL, lay.GL + 1), gl_shift
        ),
        f"context observations + {args.shift:g} std": sensitivity(run, ch, lay.obs, args.shift),
    }
    md = [f"# Context probe: {args.checkpoint}", "",
          f"{args.chunks} held-out chunks"
          + (f" (current step < {args.before})" if args.before else "")
          + f"; hidden variable: {', '.join(names)}.", "",
          "Probe R^2 on the held-out half, per hidden variable and their mean:", "",
          "| prior state from | " + " | ".join(names) + " | mean |",
          "|---|" + "---|" * (len(names) + 1)]  # fmt: skip
    md += [f"| {k} | " + " | ".join(f"{x:.3f}" for x in per[k]) + f" | {r2[k]:.3f} |" for k in r2]
    md += ["", "| context change | KL of the depth-1 distribution (nats) | greedy code changed |",
           "|---|---|---|"]  # fmt: skip
    md += [f"| {k} | {v['kl']:.4f} | {100 * v['greedy_changed']:.1f} % |" for k, v in sens.items()]
    text = "\n".join(md) + "\n"
    print(text)
    out = Path(args.checkpoint) / "eval" / "probe"
    out = out / f"before{args.before}" if args.before else out
    per_target = {k: dict(zip(names, map(float, v))) for k, v in per.items()}
    res = {"hidden": names, "before": args.before, "r2": r2, "r2_per_target": per_target,
           "sensitivity": sens, "chunks": args.chunks}  # fmt: skip
    data.write_report(out / "probe", res, text)
    return res


if __name__ == "__main__":
    try:
        main(tyro.cli(ProbeConfig))
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
