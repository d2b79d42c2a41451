"""Where does the agent lose the points its data has? The chain from behavior to I-TAP (not a test).

    python bench/oracle_check.py --checkpoint runs/<run> [--episodes 10] [--seed 1]

Runs, on the same episodes (same start states and force noise; episode set ``--seed``, 1 by
default so that the evaluation's episodes, set 0, stay untouched):

1. ``behavior (noisy)``: the policy that made the data, as it made it (SAC snapshot sampled /
   DAPG mean + its Gaussian noise, D4RL's recipe);
2. ``behavior (mean)``: its mean action, every step;
3. ``codes (oracle)``: every L steps the behavior's own next macro-action -- its mean actions
   computed L steps ahead on an exact copy of the simulator (``envs.clone_env``: the hidden
   force and its noise included, so the copy's future is the real one) -- is encoded with the
   agent's real context, quantized, decoded with that context and executed. This is the
   ceiling of the codes: what is left of the behavior after the RQ-VAE's round trip;
4. ``H = 0``: the prior's greedy stack (``tree_depth=0``);
5. ``I-TAP``: the run's planner.

So ``1 -> 2`` is what the policy's noise is worth, ``2 -> 3`` the codes' reconstruction,
``3 -> 4`` the prior's choice among codes, and ``4 -> 5`` the search. Differences are paired
(per episode) with their standard errors. On ``medium-expert`` data both snapshots are
checked (rows 1-3 once per snapshot).

Also the per-field reconstruction error of the RQ-VAE on held-out chunks (the run's own
validation episodes), in env units and relative to the field's spread in the data: the
macro-action, G^(L), G and the observation, at the current and the next token; and what the
codes carry of the macro-action: decoded from each depth prefix of its stack and from the
unquantized latent, against the data's actions and against the behavior's mean action (on
expert data the finer codes mostly carry the behavior's noise).

Writes ``<run>/eval/oracle/seed<seed>/oracle.{json,md}``.
"""

import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import collect  # noqa: E402
import config  # noqa: E402
import data  # noqa: E402
import envs  # noqa: E402
import evaluate  # noqa: E402
import rqvae  # noqa: E402


@dataclass
class OracleConfig:
    checkpoint: str
    """Run directory written by train.py."""
    episodes: int = 0
    """Episodes per regime (0 = 10 on Stochastic MuJoCo, 50 on Adroit)."""
    regimes: tuple[str, ...] = ()
    """Force regimes (empty = the training regimes)."""
    seed: int = 1
    """Episode set (evaluate.py's --eval.seed): keep it apart from the evaluation's 0."""
    max_steps: int = 0
    """Cut episodes at this many steps (0 = the env's horizon)."""
    chunks: int = 4096
    """Held-out chunks for the reconstruction errors."""
    threads: int = 1


def behaviors(name: str, dataset: str) -> dict:
    """The policies that made the run's data: name -> (mean fn, noisy fn), each mapping
    observations ``(R, obs_dim)`` (and a torch generator) to actions ``(R, act_dim)``."""
    if name in envs.ADROIT:
        pol = collect.DapgPolicy.load(name)
        return {"DAPG": (pol.mean, pol.act)}
    pdir = collect.POLICY_DIR / name
    _, medium, expert = collect.pick_snapshots(
        name, json.loads((pdir / "snapshots.json").read_text())
    )
    names = [medium, expert] if dataset == "medium-expert" else [medium]
    out = {}
    for snap in names:
        actor = collect.load_actor(pdir / f"{snap}.pt")
        out[snap] = (lambda o, a=actor: a.act(o, eps=torch.zeros(len(o), a.mu.out_features)),
                     lambda o, g, a=actor: a.act(o, g))  # fmt: skip
    return out


def run_policy(name, slots, seeds, act, T: int, noisy: bool) -> np.ndarray:
    """Episodes of a policy acting every step on full observations -> returns ``(R,)``
    (``evaluate.policy_episodes``; a noisy policy draws from each episode's own stream)."""
    if noisy:
        gens = evaluate.planner_generators(seeds, stream=23)  # the behavior's noise
        step = lambda obs: np.concatenate([act(obs[i : i + 1], g) for i, g in enumerate(gens)])
    else:
        step = act
    return evaluate.policy_episodes(name, slots, seeds, step, T)["returns"]


def lookahead(name, batch, live, act, L: int) -> np.ndarray:
    """The mean policy's next L actions from the exact state of each live slot, on copies
    of the simulator -> ``(len(live), L, act_dim)`` (zeros after a copy's episode ends)."""
    out = np.zeros((len(live), L, batch.envs[0].action_space.shape[0]))
    for j, i in enumerate(live):
        sim = envs.clone_env(name, batch.envs[i])
        o = sim.unwrapped._get_obs() if name in envs.ADROIT else batch.obs[i]
        for k in range(L):
            out[j, k] = act(np.asarray(o)[None])[0]
            o, _, term, trunc, _ = sim.step(out[j, k])
            if term or trunc:
                break
        sim.close()
    return out


@torch.no_grad()
def run_oracle_codes(run, slots, seeds, act, T: int) -> dict:
    """Episodes whose every macro-action is the behavior's own, through the codes."""
    cfg, model, norm = run.cfg, run.model, run.norm
    name, L, c, lay = cfg.env, cfg.macro_len, cfg.context_len, cfg.rqvae.layout
    batch = envs.EnvBatch(name, slots, cfg.pomdp)
    hist = evaluate.History.start(batch, seeds, T, L)
    err, t = [], 0
    bar = tqdm(total=T, desc="codes (oracle)", unit="step", leave=False)
    while t < T and not batch.done.all():
        live = np.flatnonzero(~batch.done)
        want = lookahead(name, batch, live, act, L)  # (R, L, a) env units
        ctx, pad, seen = evaluate.context_tokens(hist, live, t, L, c, cfg.gamma, norm)
        cur = norm.normalize(lay.build(0.0, 0.0, hist.obs[live, t], want))[:, None]
        cur[..., lay.G] = cur[..., lay.GL] = 0.0  # both masked in the encoder
        tokens = torch.from_numpy(np.concatenate([ctx, cur], 1))
        pad_t = torch.from_numpy(np.concatenate([pad, np.zeros((len(live), 1), bool)], 1))
        codes = model.rq.encode(tokens, pad_t)  # causal: the context's codes are decide's
        obs = torch.from_numpy(hist.obs[live, t])
        node = model.node(obs, codes[:, :c], pad_t[:, :c], torch.from_numpy(seen))
        got = model.macro_action(node, codes[:, c]).numpy()
        err.append(np.abs(got - np.clip(want, -1, 1)).mean(-1).mean(-1))
        for j in range(min(L, T - t)):
            hist.step(batch, live, got[:, j], t)
            t += 1
            if batch.done.all():
                break
        bar.update(min(L, T - bar.n))
    bar.close()
    batch.close()
    return {"returns": hist.rew[:, :T].sum(1), "action_mae": float(np.concatenate(err).mean())}


def held_out_chunks(run, episodes, n: int) -> data.Chunk:
    """n chunks of the run's validation episodes, normalized as the run normalizes (the same
    chunks on every call)."""
    cfg = run.cfg
    _, val = data.split_episodes(episodes, cfg.val_frac, cfg.seed)
    sampler = data.ChunkSampler(val, cfg.macro_len, cfg.context_len, cfg.gamma, run.norm,
                                cfg.absorbing)  # fmt: skip
    return sampler.sample(n, np.random.default_rng(12345))


@torch.no_grad()
def reconstruction(run, episodes, n: int) -> dict:
    """Per-field RMSE of the RQ-VAE on held-out chunks, in env units and over the field's
    std in the data, at the current (c) and next (c + 1) token."""
    cfg, norm = run.cfg, run.norm
    ch = held_out_chunks(run, episodes, n)
    x_hat = run.model.rq(ch.tokens, ch.pad, ch.valid)[1].x_hat
    diff = (x_hat - ch.tokens).numpy() * norm.std  # env units
    lay = cfg.rqvae.layout
    fields = {
        "action": lay.act,
        "G^(L)": slice(lay.GL, lay.GL + 1),
        "G": slice(lay.G, lay.G + 1),
        "obs": lay.obs,
    }
    out = {}
    for pos, j in (("current", cfg.context_len), ("next", cfg.context_len + 1)):
        m = ch.valid[:, j].numpy()
        for f, sl in fields.items():
            rmse = np.sqrt((diff[m, j, sl] ** 2).mean(0))  # per feature
            rel = rmse / norm.std[sl]
            out[f"{f} ({pos})"] = {
                "rmse": float(np.sqrt((rmse**2).mean())),
                "rel": float(np.sqrt((rel**2).mean())),
            }
    return out


@torch.no_grad()
def action_sources(run, episodes, n: int, mean=None) -> dict:
    """What the codes carry of the current token's macro-action, on held-out chunks: RMSE
    (env units, per action dimension) of the macro-action decoded from each depth prefix
    d = 1..D of its code stack and from the unquantized latent z, against the data's actions
    and (``mean``: the behavior's mean-action function) the first action against the
    behavior's mean action at that observation. The data's own row is its noise."""
    cfg, norm, rq = run.cfg, run.norm, run.model.rq
    ch = held_out_chunks(run, episodes, n)
    lay, c, A = cfg.rqvae.layout, cfg.context_len, cfg.rqvae.act_dim
    z = rq.encode_z(ch.tokens, ch.pad)
    _, partial, _ = rqvae.residual_quantize(z, rq.codebook, cfg.rqvae.depth)
    m = ch.valid[:, c].numpy()
    to_env = lambda x: x[:, c, lay.act].numpy()[m] * norm.std[lay.act] + norm.mean[lay.act]
    act = to_env(ch.tokens)
    mu = None
    if mean is not None:
        obs = ch.tokens[:, c, lay.obs].numpy()[m] * norm.std[lay.obs] + norm.mean[lay.obs]
        mu = np.clip(mean(obs.astype(np.float64)), -1.0, 1.0)
    rms = lambda e: float(np.sqrt((e**2).mean()))
    out = {"the data": {"data": 0.0, "mean": rms(act[:, :A] - mu) if mu is not None else None}}
    sources = {f"D = {d + 1}": partial[d] for d in range(len(partial))} | {"unquantized z": z}
    for name, zq in sources.items():
        a = to_env(rq.decode_z(zq, ch.pad, rq.current_obs(ch.tokens))[0])
        out[name] = {"data": rms(a - act), "mean": rms(a[:, :A] - mu) if mu is not None else None}
    return out


def main(args: OracleConfig) -> dict:
    config.setup_process(args.threads)
    run = config.load_run(args.checkpoint)
    cfg = run.cfg
    name = cfg.env
    spec = envs.get_spec(name)
    per = args.episodes or (config.ADROIT_EPISODES if name in envs.ADROIT else 10)
    settings = dataclasses.replace(cfg.eval, regimes=args.regimes or tuple(
        str(r) for r in spec.train_regimes), heldout=False, episodes=per, seed=args.seed,
        max_steps=args.max_steps)  # fmt: skip
    _, slots, seeds = evaluate.episode_slots(name, settings)
    T = args.max_steps or spec.max_steps
    returns, links, mae = {}, [], {}
    pols = behaviors(name, cfg.dataset)
    for pol, (mean, noisy) in pols.items():
        tag = f" {pol}" if len(pols) > 1 else ""
        chain = [f"behavior{tag} (noisy)", f"behavior{tag} (mean)", f"codes{tag} (oracle)"]
        print(f"behavior{tag}: noisy, mean, through the codes ...")
        returns[chain[0]] = run_policy(name, slots, seeds, noisy, T, True)
        returns[chain[1]] = run_policy(name, slots, seeds, mean, T, False)
        oc = run_oracle_codes(run, slots, seeds, mean, T)
        returns[chain[2]], mae[chain[2]] = oc["returns"], oc["action_mae"]
        links += [(chain[0], chain[1]), (chain[1], chain[2]), (chain[2], "H = 0")]
    links.append(("H = 0", "I-TAP"))
    for label, over in (("H = 0", "tree_depth=0"), ("I-TAP", "")):
        pcfg = evaluate.apply_overrides(cfg.planner, over)
        ep = evaluate.run_episodes(run, slots, seeds, pcfg, args.max_steps, desc=label)
        returns[label] = ep["returns"]
    scores = {k: envs.normalized_score(name, v) for k, v in returns.items()}
    se = evaluate.standard_error
    rows = {k: {"mean": float(v.mean()), "se": se(v)} for k, v in scores.items()}
    steps = {f"{a} -> {b}": {"mean": float((scores[b] - scores[a]).mean()),
                             "se": se(scores[b] - scores[a])} for a, b in links}  # fmt: skip
    episodes = config.load_episodes(cfg)
    recon = reconstruction(run, episodes, args.chunks)
    (mean, _), *_ = pols.values()
    sources = action_sources(run, episodes, args.chunks, mean if len(pols) == 1 else None)
    md = [f"# Oracle check: {args.checkpoint}", "",
          f"{len(slots)} episodes ({per} per regime {', '.join(settings.regimes)}), "
          f"episode set {args.seed}; D4RL-normalized score, mean ± SE.", "",
          "| agent | score |", "|---|---|"]  # fmt: skip
    md += [f"| {k} | {v['mean']:.1f} ± {v['se']:.1f} |" for k, v in rows.items()]
    md += ["", "| link | paired difference |", "|---|---|"]
    md += [f"| {k} | {v['mean']:+.1f} ± {v['se']:.1f} |" for k, v in steps.items()]
    md += ["", "Mean absolute error of the decoded macro-action against the behavior's, per "
           "action dimension, along the oracle episodes: "
           + ", ".join(f"{k} {v:.3f}" for k, v in mae.items()), ""]  # fmt: skip
    md += ["", "Reconstruction on held-out chunks (RMSE in env units; relative = over the "
           "field's std in the data):", "", "| field | RMSE | relative |",
           "|---|---|---|"]  # fmt: skip
    md += [f"| {k} | {v['rmse']:.4g} | {v['rel']:.3f} |" for k, v in recon.items()]
    md += ["", "The current token's macro-action decoded from each depth prefix of its codes "
           "and from the unquantized latent (RMSE per action dimension, env units, held-out "
           "chunks): against the data's actions, and its first action against the behavior's "
           "mean action (the data's row: its noise):", "",
           "| decoded from | vs the data | first action vs the behavior's mean |",
           "|---|---|---|"]  # fmt: skip
    f = lambda v: "—" if v is None else f"{v:.3f}"
    md += [f"| {k} | {f(v['data'])} | {f(v['mean'])} |" for k, v in sources.items()]
    text = "\n".join(md) + "\n"
    print(text)
    out = Path(args.checkpoint) / "eval" / "oracle" / f"seed{args.seed}"
    res = {"scores": rows, "links": steps, "action_mae": mae, "reconstruction": recon,
           "action_sources": sources,
           "slots": slots,
           "returns": {k: v.tolist() for k, v in returns.items()}}  # fmt: skip
    data.write_report(out / "oracle", res, text)
    return res


if __name__ == "__main__":
    try:
        main(tyro.cli(OracleConfig))
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
