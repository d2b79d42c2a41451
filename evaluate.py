"""Evaluate a trained I-TAP agent: plan, act, score.

Paper: Sec. 3.3 (the planning agent), Sec. 4 (D4RL-normalized scores per regime, held-out
regimes, the H = 0 and context ablations), Sec. 4.3 (decision latency).

The agent keeps the real history of each episode. At a decision it encodes the last c macro
tokens (``[0, G^(L), o, m]`` at times ``t - cL, ..., t - L``; earlier ones are left pads) to
context codes, plans with ``mcts.plan`` for all running episodes in one batched call, decodes
the chosen stack to L actions and executes them (``--replan-every 1`` executes only the first),
then replans. Episodes of every regime run at once in one ``envs.EnvBatch``.

    python evaluate.py --checkpoint runs/<run>
    python evaluate.py --checkpoint runs/<run> --compare tree_depth=3 tree_depth=0

Shapes: ``R`` parallel episodes, ``c`` context, ``D`` depth, ``L`` macro length.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import tyro
from tqdm import tqdm

import data
import envs
import mcts
import prior
import rqvae


@dataclass
class EvalSettings:
    regimes: tuple[str, ...] = ()
    """Force regimes to evaluate; empty = the training regimes and the largest held-out one."""
    heldout: bool = False
    """Also evaluate every held-out regime."""
    episodes: int = 5
    """Episodes per regime (per seed)."""
    seed: int = 0
    max_steps: int = 0
    """Cut episodes at this many steps (0 = the env's horizon)."""
    replan_every: int = 0
    """Primitive steps executed per decision (0 = L, the whole macro-action)."""


@dataclass
class EvalConfig:
    checkpoint: str = ""
    """Run directory written by train.py (holds rqvae.pt, prior.pt, config.json)."""
    eval: EvalSettings = field(default_factory=EvalSettings)
    planner: mcts.PlannerConfig = field(default_factory=mcts.PlannerConfig)
    """Planner settings (defaults: those the run was trained with)."""
    compare: tuple[str, ...] = ()
    """Planner settings to run side by side on the same episodes, e.g. tree_depth=0."""
    against: str = ""
    """Another run (e.g. a --context-len 1 model): evaluated on the same episodes, with the
    paired difference to this one."""
    out: str = ""
    """Where to write results (default: <checkpoint>/eval)."""
    threads: int = 0
    """torch CPU threads (0 = torch's default; 1 when another job shares the cores)."""


def default_regimes(name: str, settings: EvalSettings) -> list[float]:
    spec = envs.get_spec(name)
    if settings.regimes:
        regimes = [envs.parse_regime(name, r) for r in settings.regimes]
    else:
        regimes = list(spec.train_regimes) + list(spec.heldout_regimes[-1:])
    if settings.heldout:
        regimes += [r for r in spec.heldout_regimes if r not in regimes]
    return regimes


def load_run(run_dir: str | Path, device: str = "cpu"):
    """-> (LatentModel, Normalizer, saved train config dict) from a train.py run directory."""
    run = Path(run_dir)
    for f in ("config.json", "rqvae.pt", "prior.pt"):
        if not (run / f).is_file():
            raise FileNotFoundError(f"{run / f} is missing; is {run} a finished train.py run?")
    cfg = json.loads((run / "config.json").read_text())
    rq_ck = torch.load(run / "rqvae.pt", map_location=device, weights_only=True)
    pr_ck = torch.load(run / "prior.pt", map_location=device, weights_only=True)
    for name, ck in (("rqvae.pt", rq_ck), ("prior.pt", pr_ck)):
        if not ck.get("done"):
            raise ValueError(
                f"{run / name} is a partial checkpoint; finish it with "
                f"`python train.py --resume {run}`"
            )
    rq = rqvae.RQVAE.from_checkpoint(rq_ck["model"]).to(device)
    pr = prior.Prior.from_checkpoint(pr_ck["model"]).to(device)
    norm = data.Normalizer.from_state_dict(rq_ck["normalizer"])
    return prior.LatentModel(rq, pr), norm, cfg


def context_tokens(obs_hist, act_hist, rew_hist, t: int, L: int, c: int, gamma: float):
    """Context tokens at times ``t - cL .. t - L`` from step logs of R episodes.

    obs_hist ``(R, T+1, o)``, act_hist ``(R, T, a)``, rew_hist ``(R, T)`` -> tokens in env
    units ``(R, c, F)`` (G = 0: it is masked anyway) and pad ``(R, c)``."""
    R, _, o = obs_hist.shape
    a = act_hist.shape[-1]
    tokens = np.zeros((R, c, 2 + o + L * a), np.float32)
    pad = np.ones((R, c), dtype=bool)
    disc = gamma ** np.arange(L)
    for j in range(c):
        s = t - (c - j) * L
        if s < 0:
            continue
        pad[:, j] = False
        tokens[:, j, 1] = rew_hist[:, s : s + L] @ disc
        tokens[:, j, 2 : 2 + o] = obs_hist[:, s]
        tokens[:, j, 2 + o :] = act_hist[:, s : s + L].reshape(R, -1)
    return tokens, pad


def step_logged(batch: envs.EnvBatch, live, action, t: int, obs_hist, act_hist, rew_hist):
    """Step the live slots with ``action`` ``(len(live), act_dim)`` and log step t in place.
    -> the slots that were running."""
    a = np.zeros((batch.num, act_hist.shape[-1]))
    a[live] = action
    running = ~batch.done
    o, r, _, _ = batch.step(a)
    act_hist[running, t], rew_hist[running, t] = a[running], r[running]
    obs_hist[:, t + 1] = o
    return running


@torch.no_grad()
def run_episodes(
    model: prior.LatentModel,
    norm: data.Normalizer,
    name: str,
    regimes,
    seeds,
    planner: mcts.PlannerConfig,
    pomdp: bool = False,
    max_steps: int = 0,
    replan_every: int = 0,
    gamma: float = 0.99,
    desc: str = "episodes",
) -> dict:
    """One episode per (regime, seed) slot, all at once. -> returns, lengths, decision times."""
    rq = model.rq
    L, c, dev = rq.cfg.macro_len, rq.cfg.context_len, rq.codebook.device
    spec = envs.get_spec(name)
    T = max_steps or spec.max_steps
    every = replan_every or L
    if not 1 <= every <= L:
        raise ValueError(f"--replan-every must be in 1..{L} (the macro length), got {every}")
    batch = envs.EnvBatch(name, regimes, pomdp)
    envs.check_obs_dim(name, rq.cfg.obs_dim, "the checkpoint")
    R = batch.num
    obs_hist = np.zeros((R, T + 1, spec.obs_dim), np.float32)
    act_hist = np.zeros((R, T + L, spec.act_dim), np.float32)
    rew_hist = np.zeros((R, T + L))
    obs_hist[:, 0] = batch.reset(seeds)
    gens = [torch.Generator().manual_seed(int(s) * 7919 + 17) for s in seeds]
    length = np.zeros(R, dtype=int)
    times, t = [], 0
    bar = tqdm(total=T, desc=desc, unit="step", leave=False)
    while t < T and not batch.done.all():
        live = np.flatnonzero(~batch.done)
        tok, pad = context_tokens(obs_hist[live], act_hist[live], rew_hist[live], t, L, c, gamma)
        tok = norm.normalize(tok)
        tok[pad] = 0.0
        t0 = time.perf_counter()
        codes = rq.encode(torch.from_numpy(tok).to(dev), torch.from_numpy(pad).to(dev))
        obs = torch.from_numpy(obs_hist[live, t]).to(dev)
        out = mcts.plan(
            model, obs, codes, torch.from_numpy(pad).to(dev), planner, [gens[i] for i in live]
        )
        actions = out.actions.cpu().numpy()  # (R_live, L, act_dim)
        times.append((time.perf_counter() - t0, len(live)))
        for j in range(min(every, T - t)):
            running = step_logged(batch, live, actions[:, j], t, obs_hist, act_hist, rew_hist)
            length[running] += 1
            t += 1
            if batch.done.all():
                break
        bar.update(min(every, T - bar.n))
    bar.close()
    batch.close()
    returns = rew_hist[:, :T].sum(1)
    return {"returns": returns, "lengths": length, "decision_seconds": times}


def summarize(name: str, regimes, returns) -> dict:
    """Normalized score mean +- standard error per regime and over all episodes."""
    scores = envs.normalized_score(name, returns)
    regimes = np.asarray(regimes)
    out = {"per_regime": {}}
    for r in sorted(set(regimes.tolist())):
        s = scores[regimes == r]
        out["per_regime"][str(r)] = {
            "mean": float(s.mean()),
            "se": float(s.std(ddof=1) / np.sqrt(len(s))) if len(s) > 1 else 0.0,
            "n": int(len(s)),
            "scores": s.tolist(),
        }
    out["mean"] = float(np.mean([v["mean"] for v in out["per_regime"].values()]))
    return out


def apply_overrides(cfg: mcts.PlannerConfig, text: str) -> mcts.PlannerConfig:
    """``"tree_depth=0,iterations=50"`` -> a copy of cfg with those fields changed."""
    changes = {}
    for item in filter(None, text.split(",")):
        key, _, value = item.partition("=")
        key = key.strip().replace("-", "_").removeprefix("planner.")
        if key not in {f.name for f in dataclasses.fields(cfg)}:
            names = ", ".join(f.name for f in dataclasses.fields(cfg))
            raise ValueError(f"unknown planner setting {key!r} in --compare; choose from {names}")
        kind = type(getattr(cfg, key))
        changes[key] = tuple(float(v) for v in value.split("/")) if kind is tuple else kind(value)
    return dataclasses.replace(cfg, **changes)


def evaluate(
    run_dir,
    settings: EvalSettings,
    planner: mcts.PlannerConfig | None = None,
    compare=(),
    out_dir=None,
    device: str = "cpu",
) -> dict:
    """Evaluate a run on ``settings``; with ``compare``, several planner settings on the same
    episodes (same env seeds and planner seeds) and their paired differences."""
    model, norm, cfg = load_run(run_dir, device)
    name, pomdp = cfg["env"], cfg["pomdp"]
    base = planner or saved_planner(cfg)
    regimes = default_regimes(name, settings)
    slots = [r for r in regimes for _ in range(settings.episodes)]
    seeds = [settings.seed * 100_003 + i for i in range(len(slots))]
    labels = list(compare) or ["default"]
    key = {"slots": slots, "seeds": seeds, "max_steps": settings.max_steps,
           "replan_every": settings.replan_every}  # fmt: skip
    results = {"env": name, "run": str(run_dir), "regimes": regimes, "slots": slots,
               "episodes_key": key, "settings": {}}  # fmt: skip
    for label in labels:
        pcfg = base if label == "default" else apply_overrides(base, label)
        done = cached_result(run_dir, key, pcfg)
        if done is not None:
            print(f"[{label}] reusing the identical evaluation in {done.pop('file')}")
            results["settings"][label] = done
            continue
        t0 = time.time()
        ep = run_episodes(
            model,
            norm,
            name,
            slots,
            seeds,
            pcfg,
            pomdp,
            settings.max_steps,
            settings.replan_every,
            cfg["gamma"],
            desc=label,
        )
        res = summarize(name, slots, ep["returns"])
        dt = np.array(ep["decision_seconds"])
        res.update(
            planner=dataclasses.asdict(pcfg),
            wall_seconds=time.time() - t0,
            returns=ep["returns"].tolist(),
            lengths=ep["lengths"].tolist(),
            seconds_per_decision_call=float(dt[:, 0].mean()) if len(dt) else 0.0,
            mean_batch=float(dt[:, 1].mean()) if len(dt) else 0.0,
        )
        results["settings"][label] = res
        print(
            f"[{label}] mean normalized score {res['mean']:.1f} "
            f"({res['wall_seconds'] / 60:.1f} min, {res['seconds_per_decision_call']:.3f} s "
            f"per batched decision of ~{res['mean_batch']:.0f} episodes)"
        )
    if len(labels) > 1:
        results["paired"] = paired_differences(name, slots, results, labels)
    sub = "compare__" + "__".join(labels).replace("=", "-") if compare else ""
    write_results(results, Path(out_dir or results_dir(run_dir, settings, sub)))
    return results


def results_dir(run_dir, settings: EvalSettings, sub: str = "") -> Path:
    """``<run>/eval[/sub]``, in ``seed<N>/`` for another episode set (``--eval.seed N``), so
    that it never overwrites the results of seed 0."""
    out = Path(run_dir) / "eval" / sub
    return out / f"seed{settings.seed}" if settings.seed else out


def cached_result(run_dir, key: dict, planner: mcts.PlannerConfig) -> dict | None:
    """An earlier evaluation of this run with the same episodes and planner, if any: the
    agent is deterministic given its seeds, so a rerun would give the same numbers."""
    want = json.loads(json.dumps(dataclasses.asdict(planner)))
    for f in sorted((Path(run_dir) / "eval").rglob("results.json")):
        old = json.loads(f.read_text())
        if old.get("episodes_key") != json.loads(json.dumps(key)):
            continue
        for res in old["settings"].values():
            if res.get("planner") == want:
                return {**res, "file": str(f)}
    return None


def paired_differences(name, slots, results, labels) -> dict:
    """Per-episode score differences of every setting against the first, mean +- SE."""
    base = envs.normalized_score(name, results["settings"][labels[0]]["returns"])
    slots = np.asarray(slots)
    out = {}
    for label in labels[1:]:
        d = envs.normalized_score(name, results["settings"][label]["returns"]) - base
        per = {
            str(r): {
                "mean": float(d[slots == r].mean()),
                "se": float(d[slots == r].std(ddof=1) / np.sqrt((slots == r).sum()))
                if (slots == r).sum() > 1
                else 0.0,
            }
            for r in sorted(set(slots.tolist()))
        }
        se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else 0.0
        out[f"{label} - {labels[0]}"] = {"mean": float(d.mean()), "se": se, "per_regime": per}
    return out


def markdown(results: dict) -> str:
    labels = list(results["settings"])
    head = "| regime | " + " | ".join(labels) + " |"
    lines = [head, "|---" * (len(labels) + 1) + "|"]
    for r in results["settings"][labels[0]]["per_regime"]:
        cells = [
            f"{results['settings'][k]['per_regime'][r]['mean']:.1f} ± "
            f"{results['settings'][k]['per_regime'][r]['se']:.1f}"
            for k in labels
        ]
        lines.append(f"| {r} | " + " | ".join(cells) + " |")
    lines.append(
        "| mean | " + " | ".join(f"{results['settings'][k]['mean']:.1f}" for k in labels) + " |"
    )
    for k, v in results.get("paired", {}).items():
        lines.append(f"\npaired difference {k}: {v['mean']:.1f} ± {v['se']:.1f} (SE)")
    return "\n".join(lines)


def write_results(results: dict, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "results.json.tmp"
    tmp.write_text(json.dumps(results, indent=1))
    tmp.replace(out / "results.json")
    (out / "results.md").write_text(markdown(results) + "\n")
    plot(results, out / "results.png")
    print(markdown(results))
    print(f"wrote {out}/results.json, results.md, results.png")


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(results["settings"])
    regimes = list(results["settings"][labels[0]]["per_regime"])
    x = np.arange(len(regimes))
    w = 0.8 / len(labels)
    fig, ax = plt.subplots(figsize=(1.6 + 1.2 * len(regimes), 3.2))
    for i, k in enumerate(labels):
        pr = results["settings"][k]["per_regime"]
        ax.bar(
            x + i * w,
            [pr[r]["mean"] for r in regimes],
            w,
            yerr=[pr[r]["se"] for r in regimes],
            capsize=3,
            label=k,
        )
    ax.set_xticks(x + w * (len(labels) - 1) / 2, [f"force {r}" for r in regimes])
    ax.set_ylabel("D4RL normalized score")
    ax.set_title(f"I-TAP on {results['env']}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def saved_eval(cfg: dict) -> EvalSettings:
    return EvalSettings(**{**cfg["eval"], "regimes": tuple(cfg["eval"]["regimes"])})


def saved_planner(cfg: dict) -> mcts.PlannerConfig:
    p = dict(cfg["planner"])
    p["sample_temperature"], p["sample_top"] = (
        tuple(p["sample_temperature"]),
        tuple(p["sample_top"]),
    )
    return mcts.PlannerConfig(**p)


def cli(argv=None) -> EvalConfig:
    """Two passes: ``--checkpoint`` first, so that the run's own planner is the default."""
    import argparse

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--checkpoint", default="")
    known, _ = pre.parse_known_args(argv)
    default = EvalConfig(checkpoint=known.checkpoint)
    if known.checkpoint and (Path(known.checkpoint) / "config.json").is_file():
        saved = json.loads((Path(known.checkpoint) / "config.json").read_text())
        default.planner = saved_planner(saved)
        default.eval = saved_eval(saved)
    return tyro.cli(EvalConfig, default=default, args=argv)


def main(cfg: EvalConfig) -> dict:
    if not cfg.checkpoint:
        raise ValueError("pass --checkpoint runs/<run> (a directory written by train.py)")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    res = evaluate(cfg.checkpoint, cfg.eval, cfg.planner, cfg.compare, cfg.out or None)
    if cfg.against:
        other = evaluate(cfg.against, cfg.eval)  # its own planner, the same episodes
        a, b = Path(cfg.checkpoint).name, Path(cfg.against).name
        both = {**res, "settings": {a: res["settings"][next(iter(res["settings"]))],
                                    b: other["settings"]["default"]}}  # fmt: skip
        both["paired"] = paired_differences(res["env"], res["slots"], both, [a, b])
        write_results(both, results_dir(cfg.checkpoint, cfg.eval, f"against__{b}"))
        res = both
    return res


if __name__ == "__main__":
    try:
        main(cli())
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
