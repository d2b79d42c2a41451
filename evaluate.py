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
    python evaluate.py --checkpoint runs/<run> --compare tree_depth=3 tree_depth=0 --video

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

import collect
import config
import data
import envs
import mcts
from config import EvalSettings


@dataclass
class EvalConfig:
    checkpoint: str = ""
    """Run directory written by train.py (holds rqvae.pt, prior.pt, config.json)."""
    eval: EvalSettings = field(default_factory=EvalSettings)
    planner: config.PlannerFlags = field(default_factory=config.PlannerFlags)
    """Planner settings (defaults: those the run was trained with)."""
    compare: tuple[str, ...] = ()
    """Planner settings to run side by side on the same episodes, e.g. tree_depth=0 (or the
    execution, replan_every=1: the first action of each plan only; ``EXECUTION``); ``bc`` is
    the memoryless reference (a behaviour clone of the run's own data, ``BC``), ``bc=N`` the
    mean of N such clones (``clone_draws``)."""
    against: str = ""
    """Another run (e.g. a --context-len 1 model): evaluated on the same episodes with its own
    planner and the same --compare settings, with the paired difference per setting."""
    out: str = ""
    """Where to write results (default: <checkpoint>/eval)."""
    threads: int = 0
    """torch CPU threads (0 = torch's default; 1 when another job shares the cores)."""
    device: str = "auto"
    """auto (cuda if available, else cpu) | cpu | cuda: where the models plan."""
    video: bool = False
    """Also render the first episode of every regime for each setting (GIFs and a strip of
    frames per regime in <checkpoint>/eval/video; MuJoCo renders with EGL when there is no
    display)."""
    video_every: int = 4
    """Keep a frame every this many env steps."""
    video_size: int = 256
    """Frame width and height in pixels."""


def default_regimes(name: str, settings: EvalSettings) -> list[float]:
    spec = envs.get_spec(name)
    if settings.regimes:
        regimes = [envs.parse_regime(name, r) for r in settings.regimes]
    else:
        regimes = list(spec.train_regimes) + list(spec.heldout_regimes[-1:])
    if settings.heldout:
        regimes += [r for r in spec.heldout_regimes if r not in regimes]
    return regimes


@dataclass
class History:
    """The real step logs of R episodes: obs ``(R, T+1, o)``, actions ``(R, T+L, a)``,
    rewards ``(R, T+L)`` (L spare columns, so the last macro-action always fits)."""

    obs: np.ndarray
    act: np.ndarray
    rew: np.ndarray

    @classmethod
    def start(cls, batch: envs.EnvBatch, seeds, T: int, L: int) -> History:
        R, spec = batch.num, envs.get_spec(batch.name)
        h = cls(
            np.zeros((R, T + 1, spec.obs_dim), np.float32),
            np.zeros((R, T + L, spec.act_dim), np.float32),
            np.zeros((R, T + L)),
        )
        h.obs[:, 0] = batch.reset(seeds)
        return h

    def step(self, batch: envs.EnvBatch, live, action, t: int):
        """Step the live slots with ``action`` ``(len(live), act_dim)`` and log step t.
        -> the slots that were running, the slots that terminated ``(R,)`` bool."""
        a = np.zeros((batch.num, self.act.shape[-1]))
        a[live] = action
        running = ~batch.done
        o, r, term, _ = batch.step(a)
        self.act[running, t], self.rew[running, t] = a[running], r[running]
        self.obs[:, t + 1] = o
        return running, term


def context_tokens(hist: History, live, t: int, L: int, c: int, gamma: float, norm):
    """Context tokens at times ``t - cL .. t - L`` of the episodes ``live``, normalized with
    ``norm`` and zero at pads, as ``data.ChunkSampler`` lays out a chunk's context (G = 0: the
    encoder masks it anyway) -> tokens ``(R, c, F)``, pad ``(R, c)`` (before the start), and
    what the agent saw of them, ``seen = [G^(L), o, r_1..r_L, o_2..o_L]`` in env units ``(R, c,
    data.seen_width)`` (zero at pads), from the real rewards and observations."""
    obs, act, rew = hist.obs[live], hist.act[live], hist.rew[live]
    layout = data.TokenLayout(obs.shape[-1], act.shape[-1], L)
    starts = t + (np.arange(c) - c) * L  # (c,)
    steps = np.clip(starts, 0, None)[:, None] + np.arange(L)  # (c, L)
    r = rew[:, steps]  # (R, c, L)
    GL = r @ gamma ** np.arange(L)  # (R, c)
    raw = layout.build(0.0, GL, obs[:, steps[:, 0]], act[:, steps])
    pad = np.broadcast_to(starts < 0, GL.shape).copy()
    later = obs[:, steps[:, 1:]]  # (R, c, L-1, obs_dim)
    raw[pad], r[pad], later[pad] = 0.0, 0.0, 0.0
    tokens = norm.normalize(raw)
    tokens[pad] = 0.0
    tokens[..., layout.G] = 0.0
    return tokens, pad, data.seen_features(layout, raw, r, later)


@dataclass
class Decision:
    """What one decision saw and chose: the node inputs (device tensors) and the plan."""

    obs: torch.Tensor  # (R, obs_dim) env units
    codes: torch.Tensor  # (R, c, D) context code stacks
    pad: torch.Tensor  # (R, c)
    seen: torch.Tensor  # (R, c, S) the context's [G^(L), o, r, o_2..o_L], env units, real
    plan: mcts.Plan


@torch.no_grad()
def decide(run: config.Run, hist: History, live, t: int, planner, generators) -> Decision:
    """The agent's decision step (Sec. 3.3): encode the last c real macro tokens of the
    episodes ``live`` to context codes, plan from the current observation, and return the
    chosen stack with its decoded macro-action (``plan.actions`` ``(R, L, act_dim)``)."""
    rq, cfg = run.model.rq, run.cfg
    dev = rq.codebook.device
    L, c = cfg.macro_len, cfg.context_len
    tok, pad, seen = context_tokens(hist, live, t, L, c, cfg.gamma, run.norm)
    pad, seen = torch.from_numpy(pad).to(dev), torch.from_numpy(seen).to(dev)
    codes = rq.encode(torch.from_numpy(tok).to(dev), pad)
    obs = torch.from_numpy(hist.obs[live, t]).to(dev)
    plan = mcts.plan(run.model, obs, codes, pad, planner, generators, seen)
    return Decision(obs, codes, pad, seen, plan)


@torch.no_grad()
def run_episodes(
    run: config.Run,
    regimes,
    seeds,
    planner: mcts.PlannerConfig,
    max_steps: int = 0,
    replan_every: int = 0,
    desc: str = "episodes",
    render_every: int = 0,
    render_size: int = 256,
    masked: bool = False,
    on_decision=None,
) -> dict:
    """One episode per (regime, seed) slot, all at once.
    -> returns, lengths, falls (terminated episodes), success (Adroit), decision times, the
    per-step rewards ``(slots, T)``; ``on_decision(live, t, decision)`` (e.g. a bench's
    record of what the planner chose) is called at every decision; with
    ``render_every`` > 0 also ``frames``: per slot a list of ``(t, (size, size, 3) uint8)``,
    the state after step t, every ``render_every`` steps and at the episode's last step.
    ``masked``: the POMDP mask on the env's observations even if the run was trained without."""
    cfg = run.cfg
    L, name = cfg.macro_len, cfg.env
    T = max_steps or envs.get_spec(name).max_steps
    every = replan_every or L
    if not 1 <= every <= L:
        raise ValueError(f"--replan-every must be in 1..{L} (the macro length), got {every}")
    envs.check_obs_dim(name, cfg.rqvae.obs_dim, "the checkpoint")
    batch = envs.EnvBatch(name, regimes, cfg.pomdp or masked, render_size if render_every else 0)
    hist = History.start(batch, seeds, T, L)
    frames = [[] for _ in range(batch.num)]
    if render_every:
        for i, f in enumerate(batch.render(range(batch.num))):
            frames[i].append((0, f))
    gens = planner_generators(seeds)
    length = np.zeros(batch.num, dtype=int)
    fell = np.zeros(batch.num, dtype=bool)
    times, t = [], 0
    bar = tqdm(total=T, desc=desc, unit="step", leave=False)
    while t < T and not batch.done.all():
        live = np.flatnonzero(~batch.done)
        t0 = time.perf_counter()
        decision = decide(run, hist, live, t, planner, [gens[i] for i in live])
        actions = decision.plan.actions.cpu().numpy()  # (R_live, L, act_dim)
        times.append((time.perf_counter() - t0, len(live)))
        if on_decision is not None:
            on_decision(live, t, decision)
        for j in range(min(every, T - t)):
            running, term = hist.step(batch, live, actions[:, j], t)
            length[running] += 1
            fell |= term
            t += 1
            if render_every:
                show = np.flatnonzero(running & ((t % render_every == 0) | batch.done | (t == T)))
                for i, f in zip(show, batch.render(show)):
                    frames[i].append((t, f))
            if batch.done.all():
                break
        bar.update(min(every, T - bar.n))
    bar.close()
    batch.close()
    returns = hist.rew[:, :T].sum(1)
    return {"returns": returns, "lengths": length, "falls": fell, "success": batch.success,
            "decision_seconds": times, "frames": frames,
            "rewards": hist.rew[:, :T].copy()}  # fmt: skip


# --------------------------------------------------------------------------- memoryless reference

BC = "bc"
"""The ``--compare`` label of the memoryless reference: a behaviour clone of the run's own
training data (masked where the run is POMDP) acting on the current observation alone, on
the same episodes. What "the agent used its history / planned past its data" is measured
against."""
BC_STEPS = 20_000
"""Optimizer steps (batch 256, Adam 1e-3) of the clone: a few passes over 1M transitions."""


def clone_label(draws: int) -> str:
    """The ``--compare`` label of the mean of ``draws`` clones (``clone_draws``' inverse)."""
    return BC if draws <= 1 else f"{BC}={draws}"


def clone_draws(label: str) -> int:
    """How many memoryless clones a ``--compare`` label asks for: ``bc`` one (the run's
    seed), ``bc=N`` the mean of N clones fitted with seeds ``seed .. seed + N - 1`` on the
    same data (one clone's score moves by tens of points with its seed on pen POMDP), 0 for
    a planner setting."""
    if label == BC:
        return 1
    if not label.startswith(BC + "="):
        return 0
    n = label.split("=", 1)[1]
    if not n.isdigit() or int(n) < 1:
        raise ValueError(f"--compare {label}: give the number of clones, e.g. {BC}=5")
    return int(n)


def policy_episodes(name, regimes, seeds, act, max_steps: int = 0, pomdp: bool = False) -> dict:
    """Episodes of a memoryless policy acting every step, ``act(obs (R, obs_dim)) ->
    actions (R, act_dim)`` (observations masked with ``pomdp``), one per (regime, seed)
    slot as in ``run_episodes``. -> returns, lengths, falls, success ``(R,)``."""
    batch = envs.EnvBatch(name, regimes, pomdp)
    obs = batch.reset(seeds)
    returns, length = np.zeros(batch.num), np.zeros(batch.num, dtype=int)
    fell = np.zeros(batch.num, dtype=bool)
    for _ in range(max_steps or envs.get_spec(name).max_steps):
        running = ~batch.done
        obs, reward, term, _ = batch.step(np.clip(act(obs), -1.0, 1.0))
        returns += reward  # 0 for slots already done
        length += running
        fell |= term
        if batch.done.all():
            break
    batch.close()
    return {"returns": returns, "lengths": length, "falls": fell, "success": batch.success.copy()}


def memoryless_clone(run_dir, steps: int = 0, draw: int = 0) -> tuple[collect.ClonedPolicy, str]:
    """The run's behaviour clone (``collect.fit_clone``: an MLP fitted by MSE to the
    (observation, action) pairs of the run's training episodes, POMDP-masked as the run is)
    and the SHA-256 of its file. Kept in ``<run>/bc.pt`` (``draw`` d > 0: another clone of
    the same episodes, fitted with seed ``seed + d``, in ``<run>/bc<d>.pt``); refitted when
    the run's data, seed, ``steps`` (0 = ``BC_STEPS``) or ``collect.py`` changed."""
    run, steps = Path(run_dir), steps or BC_STEPS
    cfg = config.load_config(run)
    want = {"dataset": cfg.dataset, "data_size": cfg.data_size, "pomdp": cfg.pomdp,
            "seed": cfg.seed, "val_frac": cfg.val_frac, "steps": steps,
            "code": collect.RECIPE_CODE["collect"]}  # fmt: skip
    if draw:
        want["draw"] = draw
    f = run / (f"bc{draw}.pt" if draw else "bc.pt")
    ck = torch.load(f, weights_only=True) if f.is_file() else {}
    if ck.get("key") != want:
        print(f"fitting the memoryless clone of {run} ({steps} steps) into {f}")
        train_eps, _ = data.split_episodes(config.load_episodes(cfg), cfg.val_frac, cfg.seed)
        pi = collect.fit_clone(train_eps, steps, cfg.seed + draw)
        ck = {"key": want, "sizes": [pi.obs_mean.numel(), pi.std.numel()],
              "model": pi.state_dict()}  # fmt: skip
        data.atomic_save(ck, f)
    pi = collect.ClonedPolicy(*ck["sizes"])
    pi.load_state_dict(ck["model"])
    return pi.eval(), sha256(f.read_bytes())


def evaluate_clone(
    run: config.Run, slots, seeds, settings: EvalSettings, key, prov, draws: int = 1
) -> dict:
    """The ``bc`` column: the clone's mean action on the episodes ``slots`` / ``seeds``
    (``draws`` > 1: each of that many clones plays every episode, and an episode's return is
    their mean; ``draw_means`` the clones' own mean scores), reused when the clones, the
    episodes and the code are the same."""
    clones = [memoryless_clone(run.path, draw=d) for d in range(draws)]
    label = clone_label(draws)
    record = {"policy": BC, "clone": clones[0][1]} if draws == 1 else {
        "policy": BC, "clones": [sha for _, sha in clones]}  # fmt: skip
    done, stale = cached_result(run.path, key, record, prov)
    if done is not None:
        print(f"[{label}] reusing the identical evaluation in {done.pop('file')}")
        return done
    if stale:
        print(f"[{label}] {stale}; evaluating again")
    t0 = time.time()
    masked = run.cfg.pomdp or settings.masked
    eps = []
    for pi, _ in clones:
        eps.append(policy_episodes(run.cfg.env, slots, seeds, pi.mean, settings.max_steps, masked))
    ep = {k: np.mean([e[k] for e in eps], 0) for k in eps[0]}
    res = episode_record(run.cfg.env, slots, ep, record, prov, time.time() - t0)
    if draws > 1:
        res["draw_means"] = [summarize(run.cfg.env, slots, e["returns"])["mean"] for e in eps]
    print(f"[{label}] mean normalized score {res['mean']:.1f} (the memoryless clone"
          + (f"s, each {', '.join(f'{m:.1f}' for m in res['draw_means'])})" if draws > 1
             else ")"))  # fmt: skip
    return res


def standard_error(x) -> float:
    """Standard error of the mean of ``x`` (0 for a single value)."""
    x = np.asarray(x, dtype=np.float64).ravel()
    return float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else 0.0


def episode_record(name: str, slots, ep: dict, planner: dict, prov: dict, seconds: float):
    """One setting's entry of ``results.json``: the scores (``summarize``), what produced them
    (``planner``: its settings, or the clone's record; ``provenance``) and the episodes."""
    res = summarize(name, slots, ep["returns"])
    res.update(planner=planner, provenance=prov, wall_seconds=seconds,
               returns=ep["returns"].tolist(), lengths=ep["lengths"].tolist(),
               falls=ep["falls"].tolist(), mean_length=float(ep["lengths"].mean()),
               fall_rate=float(ep["falls"].mean()),
               success_rate=float(ep["success"].mean()))  # fmt: skip
    return res


def summarize(name: str, regimes, returns) -> dict:
    """Normalized score mean +- standard error per regime and over all episodes."""
    scores = envs.normalized_score(name, returns)
    regimes = np.asarray(regimes)
    out = {"per_regime": {}}
    for r in sorted(set(regimes.tolist())):
        s = scores[regimes == r]
        out["per_regime"][str(r)] = {
            "mean": float(s.mean()),
            "se": standard_error(s),
            "n": int(len(s)),
            "scores": s.tolist(),
        }
    out["mean"] = float(np.mean([v["mean"] for v in out["per_regime"].values()]))
    return out


def folder_name(labels) -> str:
    """One results folder's name for ``--compare`` labels: ``a=1`` -> ``a-1``, and a per-depth
    tuple ``t=1/0/0`` -> ``t-1_0_0`` (a ``/`` would nest folders)."""
    return "__".join(labels).replace("=", "-").replace("/", "_")


EXECUTION = ("replan_every",)
"""``--compare`` items that set how a plan is executed, not the planner: ``replan_every=n``
primitive steps of each decision (``--eval.replan-every``), so that whole macro-actions and
the first action only compare on the same episodes."""


def compare_items(text: str):
    """The items of a ``--compare`` label: ``"a=1,b-c=2"`` -> (``a``, ``1``, ``a=1``), (``b_c``,
    ``2``, ``b-c=2``)."""
    for item in filter(None, text.split(",")):
        key, _, value = item.partition("=")
        yield key.strip().replace("-", "_"), value, item


def split_execution(label: str, replan_every: int) -> tuple[str, int]:
    """A ``--compare`` label -> (its planner part, the replan_every it executes with):
    ``"tree_depth=0,replan_every=1"`` -> ``("tree_depth=0", 1)``; without an execution item,
    ``replan_every`` (the evaluation's)."""
    planner = []
    for key, value, item in compare_items(label):
        if key in EXECUTION:
            if not value.strip().isdigit():
                raise ValueError(f"--compare {item}: replan_every takes a step count, e.g. 1")
            replan_every = int(value)
        else:
            planner.append(item)
    return ",".join(planner) or "default", replan_every


def label_settings(base: mcts.PlannerConfig, label: str, replan_every: int):
    """A ``--compare`` label (or ``default``) -> (its planner settings, its replan_every)."""
    text, every = split_execution(label, replan_every)
    return (base if text == "default" else apply_overrides(base, text)), every


def apply_overrides(cfg: mcts.PlannerConfig, text: str) -> mcts.PlannerConfig:
    """``"tree_depth=0,iterations=50"`` -> a copy of cfg with those fields changed."""
    changes = {}
    for key, value, _ in compare_items(text):
        key = key.removeprefix("planner.")
        if key not in {f.name for f in dataclasses.fields(cfg)}:
            names = ", ".join(f.name for f in dataclasses.fields(cfg))
            raise ValueError(f"unknown planner setting {key!r} in --compare; choose from {names}")
        if key in ("macro_len", "gamma"):
            raise ValueError(f"--compare {key}=...: {key} comes from the checkpoint")
        kind = type(getattr(cfg, key))
        if kind is bool:
            if value.lower() not in ("true", "false", "1", "0"):
                raise ValueError(f"--compare {key}={value}: write {key}=true or {key}=false")
            changes[key] = value.lower() in ("true", "1")
        else:
            try:
                changes[key] = (tuple(float(v) for v in value.split("/")) if kind is tuple
                                else kind(value))  # fmt: skip
            except ValueError:
                what = {tuple: "numbers a/b/...", int: "an integer", float: "a number"}[kind]
                raise ValueError(f"--compare {key}={value}: {key} takes {what}") from None
    out = dataclasses.replace(cfg, **changes)
    mcts.check_config(out, "--compare {name}={value}")
    return out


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
    run = config.load_run(run_dir, device)
    name = run.cfg.env
    base = planner or run.cfg.planner
    if (base.macro_len, base.gamma) != (run.cfg.macro_len, run.cfg.gamma):
        raise ValueError(
            f"planner macro_len={base.macro_len}, gamma={base.gamma} contradict the checkpoint "
            f"(L={run.cfg.macro_len}, gamma={run.cfg.gamma}); they come from the run"
        )
    regimes, slots, seeds = episode_slots(name, settings)
    labels = list(compare) or ["default"]
    key = {"slots": slots, "seeds": seeds, "max_steps": settings.max_steps,
           "replan_every": settings.replan_every}  # fmt: skip
    if settings.masked and not run.cfg.pomdp:  # (the env refuses a mask it does not have)
        key["masked"] = True
    results = {"env": name, "run": str(run_dir), "regimes": regimes, "slots": slots,
               "episodes_key": key, "settings": {}}  # fmt: skip
    prov = provenance(run_dir)
    for label in labels:
        if draws := clone_draws(label):
            clone = evaluate_clone(run, slots, seeds, settings, key, prov, draws)
            results["settings"][label] = clone
            continue
        pcfg, every = label_settings(base, label, settings.replan_every)
        own = {**key, "replan_every": every}  # this setting's episodes and execution
        done, stale = cached_result(run_dir, own, dataclasses.asdict(pcfg), prov)
        if done is not None:
            print(
                f"[{label}] reusing the identical evaluation in {done.pop('file')} (same "
                "episodes, execution, planner settings, checkpoints and agent code)"
            )
            results["settings"][label] = with_key(done, own, key)
            continue
        if stale:
            print(f"[{label}] {stale}; evaluating again")
        t0 = time.time()
        ep = run_episodes(run, slots, seeds, pcfg, settings.max_steps, every, desc=label,
                          masked=settings.masked)  # fmt: skip
        res = episode_record(name, slots, ep, dataclasses.asdict(pcfg), prov, time.time() - t0)
        res = with_key(res, own, key)
        dt = np.array(ep["decision_seconds"])
        res.update(
            seconds_per_decision_call=float(dt[:, 0].mean()) if len(dt) else 0.0,
            mean_batch=float(dt[:, 1].mean()) if len(dt) else 0.0,
        )
        results["settings"][label] = res
        print(
            f"[{label}] mean normalized score {res['mean']:.1f}, "
            f"{100 * res['fall_rate']:.0f} % fell, {res['mean_length']:.0f} steps on average "
            f"({res['wall_seconds'] / 60:.1f} min, {res['seconds_per_decision_call']:.3f} s "
            f"per batched decision of ~{res['mean_batch']:.0f} episodes)"
        )
    if len(labels) > 1:
        results["paired"] = paired_differences(name, slots, results, labels)
    write_results(results, Path(out_dir or compare_dir(run_dir, settings, compare)))
    return results


def compare_dir(run_dir, settings: EvalSettings, compare=()) -> Path:
    """Where ``evaluate`` writes the results of ``--compare`` labels ``compare`` (none: the
    run's own planner)."""
    return results_dir(run_dir, settings, "compare__" + folder_name(compare) if compare else "")


def episode_seeds(seed: int, n: int) -> list[int]:
    """The env-reset seeds of the n episodes of episode set ``seed`` (the one home of the
    formula: two evaluations of a set start their episodes alike, so they pair)."""
    return [seed * 100_003 + i for i in range(n)]


def planner_generators(seeds, stream: int = 17) -> list[torch.Generator]:
    """One random stream per episode, from its seed: the planner's (``stream`` 17) or another
    consumer's (e.g. a behavior policy's noise), so that paired episodes draw alike."""
    return [torch.Generator().manual_seed(int(s) * 7919 + stream) for s in seeds]


def episode_slots(name: str, settings: EvalSettings):
    """-> regimes, the regime of every episode slot, its seed (env reset and planner)."""
    regimes = default_regimes(name, settings)
    slots = [r for r in regimes for _ in range(settings.episodes)]
    seeds = episode_seeds(settings.seed, len(slots))
    return regimes, slots, seeds


def record_videos(
    run_dir, settings: EvalSettings, planner=None, compare=(), every=4, size=256, device="cpu",
    out_dir=None,
) -> Path:  # fmt: skip
    """Render the first episode slot of every regime under each planner setting.

    The slots keep the evaluation's env and planner seeds, so the settings' episodes are twins
    (same start, same force noise). Writes ``{label}__force{r}.gif`` and one
    ``strip__force{r}.png`` per regime (a row of frames per setting) into ``out_dir``
    (default ``<run>/eval/video``) -> that folder.
    """
    run = config.load_run(run_dir, device)
    name = run.cfg.env
    base = planner or run.cfg.planner
    _, slots, seeds = episode_slots(name, settings)
    first = [slots.index(r) for r in dict.fromkeys(slots)]  # each regime's first slot
    out = Path(out_dir or results_dir(run_dir, settings, "video"))
    out.mkdir(parents=True, exist_ok=True)
    probe = envs.make_env(name)
    dt = probe.unwrapped.dt  # seconds per env step, for the GIFs' frame rate
    probe.close()
    rows = {}
    for label in list(compare) or ["default"]:
        pcfg, replan = label_settings(base, label, settings.replan_every)
        ep = run_episodes(
            run, [slots[i] for i in first], [seeds[i] for i in first], pcfg,
            settings.max_steps, replan, f"video {label}", every, size,
        )  # fmt: skip
        score = envs.normalized_score(name, ep["returns"])
        for k, i in enumerate(first):
            frames = ep["frames"][k]
            write_gif(out / f"{label}__force{slots[i]}.gif", [f for _, f in frames], dt * every)
            fell = f", fell at step {ep['lengths'][k]}" if ep["falls"][k] else ""
            rows.setdefault((slots[i], seeds[i]), []).append(
                (f"{label}: {score[k]:.1f}{fell}", frames)
            )
    for (r, seed), row in rows.items():
        frame_strip(row, out / f"strip__force{r}.png", f"{name}, force {r}, episode seed {seed}")
    print(f"wrote {len(rows)} strips and {sum(map(len, rows.values()))} GIFs to {out}")
    return out


def write_gif(path: Path, frames, seconds_per_frame: float) -> None:
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    ms = max(20, round(1000 * seconds_per_frame))  # browsers play faster GIFs at 10 fps
    tmp = path.with_suffix(".tmp.gif")
    images[0].save(tmp, save_all=True, append_images=images[1:], duration=ms, loop=0)
    tmp.replace(path)


def frame_strip(rows, path: Path, title: str, columns: int = 8) -> None:
    """One row of ``columns`` frames per ``(label, [(t, frame), ...])``, at the same times in
    every row (a row whose episode ended shows its last frame)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_max = max(fr[-1][0] for _, fr in rows)
    times = np.linspace(0, t_max, columns).round().astype(int)
    fig, axes = plt.subplots(len(rows), columns, figsize=(1.6 * columns, 1.8 * len(rows)),
                             squeeze=False)  # fmt: skip
    for ax_row, (label, frames) in zip(axes, rows):
        ts = np.array([t for t, _ in frames])
        for ax, want in zip(ax_row, times):
            k = min(np.searchsorted(ts, want), len(ts) - 1)
            ax.imshow(frames[k][1])
            ax.set_xticks([]), ax.set_yticks([])
            ax.set_xlabel(f"t = {ts[k]}", fontsize=7)
        ax_row[0].set_title(label, fontsize=8, loc="left")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def results_dir(run_dir, settings: EvalSettings, sub: str = "") -> Path:
    """``<run>/eval[/masked][/sub]``, in ``seed<N>/`` for another episode set (``--eval.seed
    N``) and ``replan<n>/`` for another execution (``--eval.replan-every n``; both:
    ``seed<N>__replan<n>/``), so that it never overwrites the results of the defaults."""
    out = Path(run_dir) / "eval" / ("masked" if settings.masked else "") / sub
    leaf = [f"seed{settings.seed}"] * bool(settings.seed)
    leaf += [f"replan{settings.replan_every}"] * bool(settings.replan_every)
    return out / "__".join(leaf) if leaf else out


AGENT_MODULES = ("envs", "data", "rqvae", "prior", "mcts", "evaluate", "config")
"""The modules whose source decides what the agent does in an episode."""


sha256 = collect.sha256  # one home of the hex digest (collect.py hashes its recipes with it)

CODE = {m: sha256(Path(__file__).with_name(f"{m}.py").read_bytes()) for m in AGENT_MODULES}
"""The source of the agent's modules as this process imported them (hashed at import, so an
edit during a long evaluation is not credited with numbers the old code computed)."""


def provenance(run_dir) -> dict:
    """What an evaluation's numbers depend on besides its episodes and planner settings: the
    SHA-256 of the run's checkpoints and of the source of every module in ``AGENT_MODULES``."""
    ckpts = {f: sha256((Path(run_dir) / f).read_bytes()) for f in ("rqvae.pt", "prior.pt")}
    return {"checkpoints": ckpts, "code": dict(CODE)}


def provenance_change(old: dict | None, new: dict) -> str:
    """What differs between two ``provenance`` records, in words ("" when nothing does)."""
    if not old:
        return "it predates provenance records"
    changed = [f for f, h in new["checkpoints"].items() if old["checkpoints"].get(f) != h]
    changed += [f"{m}.py" for m, h in new["code"].items() if old["code"].get(m) != h]
    return ", ".join(changed) + " changed since" if changed else ""


def cached_result(run_dir, key: dict, planner: dict, prov: dict):
    """An earlier evaluation of this run with the same episodes, planner (its settings as a
    dict, or the memoryless clone's record), checkpoints and code, if any: the agent is
    deterministic given its seeds, so a rerun would give the same numbers. -> (its setting's
    result with its ``file``, or None; why a match on episodes and planner was not reused,
    or "")."""
    want, want_key = json.loads(json.dumps(planner)), json.loads(json.dumps(key))
    stale = ""
    for f in sorted((Path(run_dir) / "eval").rglob("results.json")):
        old = json.loads(f.read_text())
        if "settings" not in old:  # another tool's results (bench/history_clone.py)
            continue
        for res in old["settings"].values():
            # a setting with an execution of its own (--compare replan_every=n) says so
            if res.get("episodes_key", old.get("episodes_key")) != want_key:
                continue
            if res.get("planner") == want:
                why = provenance_change(res.get("provenance"), prov)
                if not why:
                    return {**res, "file": str(f)}, ""
                stale = f"{f} is not reused: {why}"
    return None, stale


def with_key(res: dict, own: dict, key: dict) -> dict:
    """A setting's record for a results file of episodes ``key``: it carries its own
    ``episodes_key`` when its execution differs from the file's (``cached_result``)."""
    res = {k: v for k, v in res.items() if k != "episodes_key"}
    return {**res, "episodes_key": own} if own != key else res


def paired_differences(name, slots, results, labels) -> dict:
    """Per-episode score differences of every setting against the first, mean +- SE."""
    base = envs.normalized_score(name, results["settings"][labels[0]]["returns"])
    slots = np.asarray(slots)
    out = {}
    for label in labels[1:]:
        d = envs.normalized_score(name, results["settings"][label]["returns"]) - base
        per = {
            str(r): {"mean": float(d[slots == r].mean()), "se": standard_error(d[slots == r])}
            for r in sorted(set(slots.tolist()))
        }
        out[f"{label} - {labels[0]}"] = {"mean": float(d.mean()), "se": standard_error(d),
                                          "per_regime": per}  # fmt: skip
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
    sets = [results["settings"][k] for k in labels]
    if results["env"] in envs.ADROIT and all("success_rate" in r for r in sets):
        lines.append(
            "| success rate | " + " | ".join(f"{r['success_rate']:.2f}" for r in sets) + " |"
        )
    elif all("mean_length" in r for r in sets):
        cells = [f"{r['mean_length']:.0f} ({100 * r['fall_rate']:.0f} % fall)" for r in sets]
        lines.append("| steps per episode | " + " | ".join(cells) + " |")
    for k, v in results.get("paired", {}).items():
        lines.append(f"\npaired difference {k}: {v['mean']:.1f} ± {v['se']:.1f} (SE)")
    return "\n".join(lines)


def write_results(results: dict, out: Path) -> None:
    data.write_report(out / "results", results, markdown(results), quiet=True)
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


def cli(argv=None) -> EvalConfig:
    """Two passes: ``--checkpoint`` first, so that the run's own planner is the default."""
    import argparse

    argv = sys.argv[1:] if argv is None else argv
    config.reject_derived(argv, {f"planner.{k}": "the checkpoint" for k in ("macro-len", "gamma")})
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--checkpoint", default="")
    known, _ = pre.parse_known_args(argv)
    default, depth = EvalConfig(checkpoint=known.checkpoint), None
    if known.checkpoint:
        saved = config.load_config(known.checkpoint)
        default.planner, default.eval, depth = saved.planner, saved.eval, saved.rqvae.depth
    cfg = tyro.cli(EvalConfig, default=default, args=argv)
    if depth is not None:  # (without --checkpoint main says to pass one)
        config.check_planner(cfg.planner, depth)
        config.check_eval(cfg.eval, cfg.planner.macro_len)
    return cfg


def main(cfg: EvalConfig) -> dict:
    if not cfg.checkpoint:
        raise ValueError("pass --checkpoint runs/<run> (a directory written by train.py)")
    config.setup_process(cfg.threads)
    dev = config.device_of(cfg.device)
    res = evaluate(cfg.checkpoint, cfg.eval, cfg.planner, cfg.compare, cfg.out or None, dev)
    if cfg.against:  # the other run with its own planner, the same --compare settings
        other = evaluate(cfg.against, cfg.eval, None, cfg.compare, device=dev)
        a, b = Path(cfg.checkpoint).name, Path(cfg.against).name
        both = {**res, "settings": {}, "paired": {}}
        for label in res["settings"]:
            x, y = f"{a}: {label}", f"{b}: {label}"
            pair = {x: res["settings"][label], y: other["settings"][label]}
            both["settings"].update(pair)
            both["paired"].update(
                paired_differences(res["env"], res["slots"], {"settings": pair}, [x, y])
            )
        sub = folder_name([f"against__{b}", *cfg.compare])
        write_results(both, results_dir(cfg.checkpoint, cfg.eval, sub))
        res = both
    if cfg.video:
        out = Path(cfg.out) / "video" if cfg.out else None
        record_videos(cfg.checkpoint, cfg.eval, cfg.planner, cfg.compare, cfg.video_every,
                      cfg.video_size, dev, out)  # fmt: skip
    return res


if __name__ == "__main__":
    try:
        main(cli())
    except (ValueError, FileNotFoundError, envs.RenderError) as e:
        sys.exit(f"error: {e}")
