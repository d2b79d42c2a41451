"""Score against training compute: trained runs of one task, each a point (minutes, score).

    python bench/compute_curve.py runs/hopper__a__0__1 runs/hopper__b__0__2 ... [--threads 1]

For every run: its training minutes per stage (the ``seconds`` its checkpoints record, else
the files' times), what it changes from its preset (``rqvae.dropout 0.0, stage1.steps 12000``)
and a paired evaluation on the same episodes -- I-TAP (the run's own search depth) and H = 0
(the prior's greedy stack) -- 10 episodes per regime over the training *and* held-out regimes
on MuJoCo (the headline's episodes), 50 on Adroit; cached like every ``evaluate`` result, so
rerunning after one more run costs only that run. Writes ``<out>/compute-<env>.{md,json,png}``:
the table (minutes, I-TAP, H = 0, paired I-TAP - H = 0, each +- SE over episodes) and the
plot of both scores against minutes, with the dataset's own score (its ``stats.json``) as a
line. One training seed per point unless several runs share a label.

The minutes are what each run took where it ran (one thread, often beside another job):
compare them within one machine and session, as with every timing here.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import collect  # noqa: E402
import config  # noqa: E402
import data  # noqa: E402
import envs  # noqa: E402
import evaluate  # noqa: E402

TRAINED = ("rqvae", "prior", "stage1", "stage2")
"""The config sections whose changes make a different model (the planner is evaluated as the
run's own)."""


@dataclass
class CurveConfig:
    runs: tyro.conf.Positional[tuple[str, ...]]
    """Finished train.py runs of one env and dataset."""
    episodes: int = 0
    """Paired episodes per regime (0 = 10 on MuJoCo, over all six regimes; 50 on Adroit)."""
    eval_seed: int = 0
    """Episode set of the evaluation."""
    max_steps: int = 0
    """Cut episodes at this many steps (0 = the env's horizon)."""
    threads: int = 0
    """torch CPU threads (1 when another job shares the cores)."""
    out: str = "bench/results"
    data_dir: str = "data"


def train_minutes(run: Path) -> dict[str, float]:
    """Wall minutes per stage: the ``seconds`` a checkpoint records (summed over resumes),
    else the file times (``config.json`` is written at the start, each stage's final
    checkpoint at its end)."""
    out, start = {}, (run / "config.json").stat().st_mtime
    for stage in ("rqvae", "prior"):
        f = run / f"{stage}.pt"
        ck = config.load_stage(f, finished=True)
        out[stage] = ck["seconds"] / 60 if "seconds" in ck else (f.stat().st_mtime - start) / 60
        start = f.stat().st_mtime
    return out


def changes(cfg: config.TrainConfig) -> str:
    """What the run's model and training differ in from its preset's defaults."""
    base = config.preset_config(cfg.preset, cfg.env, cfg.dataset)
    diff = []
    for section in TRAINED:
        new = dataclasses.asdict(getattr(cfg, section))
        old = dataclasses.asdict(getattr(base, section))
        diff += [f"{section}.{k} {v}" for k, v in new.items() if old.get(k) != v]
    if cfg.bf16 != base.bf16:  # the precision is a model field too (the default: native_bf16)
        diff.append("bf16" if cfg.bf16 else "fp32")
    return ", ".join(diff) or f"{cfg.preset} preset"


def dataset_score(cfg: config.TrainConfig, data_dir: str) -> float:
    """The dataset's mean normalized score over its regimes, over the evaluation's horizon
    (``collect.dataset_report``; nan when the dataset is not on disk)."""
    stats = collect.dataset_stats(cfg.env, cfg.dataset, cfg.data_size, data_dir)
    if stats is None:
        return float("nan")
    return float(np.mean([r["score_horizon_mean"] for r in stats["regimes"].values()]))


def point(run: Path, cc: CurveConfig) -> dict:
    cfg = config.load_config(run)
    adroit = cfg.env in envs.ADROIT
    n = cc.episodes or (config.ADROIT_EPISODES if adroit else 10)
    spec = envs.get_spec(cfg.env)  # the episodes of bench/tables.py, so that they are shared
    regimes = sorted(spec.train_regimes + spec.heldout_regimes)
    settings = config.EvalSettings(regimes=tuple(str(r) for r in regimes), episodes=n,
                                   seed=cc.eval_seed, max_steps=cc.max_steps)  # fmt: skip
    labels = [f"tree_depth={cfg.planner.tree_depth}", "tree_depth=0"]
    res = evaluate.evaluate(run, settings, None, labels)
    itap, h0 = (envs.normalized_score(cfg.env, res["settings"][k]["returns"]) for k in labels)
    ms = lambda x: [float(np.mean(x)), evaluate.standard_error(x)]
    minutes = train_minutes(run)
    return {
        "run": str(run), "env": cfg.env, "dataset": cfg.dataset, "seed": cfg.seed,
        "changes": changes(cfg), "minutes": minutes, "total_minutes": sum(minutes.values()),
        "I-TAP": ms(itap), "H = 0": ms(h0), "I-TAP - H = 0": ms(itap - h0),
        "episodes": len(itap), "dataset_score": dataset_score(cfg, cc.data_dir),
    }  # fmt: skip


def markdown(points: list[dict]) -> str:
    p0 = points[0]
    lines = [
        f"{p0['env']} {p0['dataset']}: I-TAP and H = 0 on the same {p0['episodes']} episodes "
        f"per run (dataset {p0['dataset_score']:.1f})",
        "",
        "| run (changes from the preset) | seed | stage 1 min | stage 2 min | I-TAP | H = 0 "
        "| I-TAP - H = 0 |",
        "|---|---|---|---|---|---|---|",
    ]
    f = lambda m: f"{m[0]:.1f} ± {m[1]:.1f}"
    mins = lambda m: f"{m:.0f}" if m > 0.05 else "copied"  # a stage 1 taken from another run
    for p in sorted(points, key=lambda p: p["total_minutes"]):
        lines.append(
            f"| {p['changes']} | {p['seed']} | {mins(p['minutes']['rqvae'])} | "
            f"{mins(p['minutes']['prior'])} | {f(p['I-TAP'])} | {f(p['H = 0'])} | "
            f"{f(p['I-TAP - H = 0'])} |"
        )
    return "\n".join(lines) + "\n"


def plot(points: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    x = np.array([p["total_minutes"] for p in points])
    for label, marker in (("I-TAP", "o"), ("H = 0", "s")):
        y = np.array([p[label] for p in points])
        ax.errorbar(x, y[:, 0], y[:, 1], fmt=marker, capsize=3, label=label)
    for p in points:
        ax.annotate(f"{p['changes']} (seed {p['seed']})".replace(", ", "\n"),
                    (p["total_minutes"], p["I-TAP"][0]),
                    fontsize=6, xytext=(4, 4), textcoords="offset points")  # fmt: skip
    if np.isfinite(points[0]["dataset_score"]):
        ax.axhline(points[0]["dataset_score"], c="k", lw=0.8, ls="--", label="dataset")
    ax.set_xlabel("training minutes (both stages, as each run ran)")
    ax.set_ylabel("D4RL normalized score")
    ax.set_title(f"{points[0]['env']} {points[0]['dataset']}: score against training time",
                 fontsize=9)  # fmt: skip
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(cc: CurveConfig) -> list[dict]:
    if not cc.runs:
        raise ValueError("name the runs: python bench/compute_curve.py runs/<a> runs/<b>")
    config.setup_process(cc.threads)
    cfgs = [config.load_config(r) for r in cc.runs]
    tasks = {(c.env, c.dataset, c.pomdp) for c in cfgs}
    if len(tasks) > 1:
        raise ValueError(f"the runs are of different tasks {sorted(tasks)}; one curve per task")
    points = [point(Path(r), cc) for r in cc.runs]
    out = Path(cc.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"compute-{cfgs[0].env}-{cfgs[0].dataset}"
    data.write_report(stem, points, markdown(points), quiet=True)
    plot(points, stem.with_suffix(".png"))
    print(markdown(points))
    print(f"wrote {stem}.json, .md, .png")
    return points


if __name__ == "__main__":
    main(tyro.cli(CurveConfig))
