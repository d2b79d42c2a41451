"""The paper's result tables, one command each (Sec. 4: Tables 1, 2 and 3).

    python bench/tables.py noise --env hopper           # Table 1: training regimes x datasets
    python bench/tables.py extrapolation --env hopper   # Table 2: held-out regimes x datasets
    python bench/tables.py adroit --tasks pen door      # Table 3: expert, expert POMDP, cloned
    python bench/tables.py noise --env hopper --datasets medium --seeds 3

A cell is one ``train.py`` run per training seed (``--preset``, cpu by default) and one
paired evaluation of it (``evaluate.evaluate`` with ``compare``): I-TAP with the run's own
planner, its H = 0 ablation, the memoryless behaviour clone of the run's own data (the
``bc`` column, ``evaluate.BC``) and, on Adroit, one prior sample without search, all on the same
episodes (same env seeds, same planner seeds); on Adroit also the DAPG expert that made the
data (its mean action, full observations) on those episodes, the reference an imitation
should reach. MuJoCo runs are evaluated once on the training *and* held-out regimes, so
``noise`` and ``extrapolation`` share their evaluations.

Resumable: a finished run on disk with the same model config (``train.MODEL_FIELDS``: env,
dataset, size, preset, seed, POMDP, all stage settings) is reused whatever its ``--exp-name``,
a missing one is trained (``--no-train``: the table of the runs on disk, with the commands of
the missing ones), and ``evaluate`` reuses any identical evaluation of the run, so an
interrupted table restarts where it stopped.

Writes ``<out>/{table}-{env}.md``, ``.json`` and ``.png`` (``table_name``: another selection
of datasets, tasks, seeds or episodes gets its own name): per row the mean normalized score
+- its standard error over all episodes (pooled over seeds), the paired difference I-TAP - H = 0
+- SE (with several seeds also its per-seed means and their mean +- SE over the training seeds,
the spread the pooled SE does not see), the dataset's own score
(its ``stats.json``) and the paper's I-TAP number, for reference only.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import collect  # noqa: E402
import config  # noqa: E402
import data  # noqa: E402
import envs  # noqa: E402
import evaluate  # noqa: E402
import train  # noqa: E402

# The paper's I-TAP column (Tables 1-3), quoted for reference: "mean ± spread" as printed.
PAPER = {
    ("hopper", "medium-expert"): {0.0: "111.71 ± 0.08", 2.5: "104.45 ± 2.66", 5.0: "82.87 ± 3.55",
                                  1.25: "106.91 ± 2.17", 3.75: "85.07 ± 3.57", 7.5: "70.43 ± 3.17"},
    ("hopper", "medium"): {0.0: "81.94 ± 2.14", 2.5: "72.47 ± 2.71", 5.0: "67.80 ± 2.60",
                           1.25: "74.60 ± 2.46", 3.75: "71.43 ± 2.75", 7.5: "60.88 ± 2.49"},
    ("hopper", "medium-replay"): {0.0: "86.57 ± 2.03", 2.5: "81.33 ± 2.19", 5.0: "70.67 ± 2.59",
                                  1.25: "84.43 ± 2.09", 3.75: "75.22 ± 2.72", 7.5: "56.96 ± 3.07"},
    ("walker2d", "medium-expert"): {0.0: "101.20 ± 1.91", 7.0: "97.29 ± 1.68",
                                    12.0: "93.50 ± 3.15", 3.5: "98.80 ± 1.00",
                                    9.5: "94.29 ± 1.97", 15.0: "88.26 ± 3.67"},
    ("walker2d", "medium"): {0.0: "79.57 ± 1.22", 7.0: "65.85 ± 2.44", 12.0: "60.35 ± 2.73",
                             3.5: "76.56 ± 1.58", 9.5: "60.22 ± 2.49", 15.0: "54.60 ± 2.52"},
    ("walker2d", "medium-replay"): {0.0: "75.49 ± 2.52", 7.0: "74.04 ± 1.94",
                                    12.0: "70.60 ± 3.07", 3.5: "75.11 ± 1.86",
                                    9.5: "71.90 ± 2.22", 15.0: "60.70 ± 3.11"},
}  # fmt: skip
ADROIT_SETTINGS = ("expert", "expert-pomdp", "cloned")
PAPER_ADROIT = {
    "pen": ("133.81 ± 5.23", "81.68 ± 9.83", "85.44 ± 8.19"),
    "door": ("105.98 ± 0.08", "95.05 ± 3.12", "14.17 ± 1.34"),
    "hammer": ("128.37 ± 0.21", "72.36 ± 8.48", "4.38 ± 1.28"),
    "relocate": ("109.85 ± 0.88", "52.16 ± 4.46", "0.08 ± 0.02"),
}
PAPER |= {(task, s): {0.0: n} for task, nums in PAPER_ADROIT.items()
          for s, n in zip(ADROIT_SETTINGS, nums)}  # fmt: skip
TABLES = ("noise", "extrapolation", "adroit")
ONE_SAMPLE = "n_coarse=1,n_completions=1,tree_depth=1"


@dataclass
class TablesConfig:
    table: tyro.conf.Positional[Literal["noise", "extrapolation", "adroit"]]
    """noise (training regimes) | extrapolation (held-out regimes) | adroit."""
    env: str = "hopper"
    """hopper | walker2d (noise, extrapolation)."""
    datasets: tuple[str, ...] = collect.DATASETS
    """MuJoCo datasets, one row group each."""
    tasks: tuple[str, ...] = ("pen", "door")
    """Adroit tasks (adroit): each with expert, expert POMDP and cloned data."""
    settings: tuple[str, ...] = ADROIT_SETTINGS
    """Adroit data settings (adroit)."""
    preset: str = "cpu"
    data_size: int = 0
    """Transitions per dataset (0 = train.py's default: 1M MuJoCo, 200k Adroit)."""
    seed: int = 0
    """First training seed."""
    seeds: int = 1
    """Training seeds per cell (seed, seed+1, ...; the paper uses 3)."""
    episodes: int = 0
    """Paired evaluation episodes per regime and seed (0 = 10 on MuJoCo, 50 on Adroit)."""
    eval_seed: int = 0
    """Episode set (env and planner seeds) of the evaluation."""
    max_steps: int = 0
    """Cut evaluation episodes at this many steps (0 = the env's horizon)."""
    bc_draws: int = 1
    """Memoryless clones averaged in the BC column (``evaluate.py --compare bc=N``; one
    clone's pen POMDP score moved from 5 to 51 with its seed, so several are the fairer
    reference where a cell's clone is that unstable)."""
    train: bool = True
    """Train the runs that are missing (--no-train: report the runs on disk and list the
    commands of the others)."""
    threads: int = 0
    """torch CPU threads (1 when another job shares the cores)."""
    run_dir: str = "runs"
    data_dir: str = "data"
    out: str = ""
    """Where the tables go (default <run-dir>/tables)."""


@dataclass
class Cell:
    """A row group: one model config (one run per seed), evaluated on ``regimes``."""

    name: str  # dataset, or Adroit data setting
    env: str
    args: list[str]  # train.py arguments without --seed
    regimes: list[float]

    def train_args(self, cfg: TablesConfig, seed: int) -> list[str]:
        size = ["--data-size", str(cfg.data_size)] if cfg.data_size else []
        return [*self.args, *size, "--preset", cfg.preset, "--seed", str(seed), "--run-dir",
                cfg.run_dir, "--data-dir", cfg.data_dir]  # fmt: skip


def cells(cfg: TablesConfig) -> list[Cell]:
    if cfg.table not in TABLES:
        raise ValueError(f"unknown table {cfg.table!r}; choose one of {', '.join(TABLES)}")
    if cfg.table == "adroit":
        out = []
        for task in cfg.tasks:
            if task not in envs.ADROIT:
                raise ValueError(
                    f"--tasks takes Adroit tasks ({', '.join(envs.ADROIT)}), not {task}"
                )
            for s in cfg.settings:
                if s not in ADROIT_SETTINGS:
                    raise ValueError(f"--settings takes {', '.join(ADROIT_SETTINGS)}, not {s}")
                ds = s.removesuffix("-pomdp")
                args = ["--env", task, "--dataset", ds, "--exp-name", s]
                args += ["--pomdp"] if s.endswith("-pomdp") else []
                out.append(Cell(s, task, args, [0.0]))
        return out
    if cfg.env in envs.ADROIT:
        raise ValueError(f"{cfg.table} is a Stochastic MuJoCo table; for {cfg.env} use `adroit`")
    spec = envs.get_spec(cfg.env)
    for ds in cfg.datasets:
        if ds not in collect.DATASETS:
            raise ValueError(f"--datasets takes {', '.join(collect.DATASETS)}, not {ds}")
    regimes = sorted(spec.train_regimes + spec.heldout_regimes)
    return [Cell(ds, cfg.env, ["--env", cfg.env, "--dataset", ds, "--exp-name", ds], regimes)
            for ds in cfg.datasets]  # fmt: skip


def model_key(tc: config.TrainConfig) -> dict:
    d = dataclasses.asdict(tc)
    return json.loads(json.dumps({k: d[k] for k in train.MODEL_FIELDS}))


def find_runs(want: config.TrainConfig, run_dir: str) -> tuple[Path | None, Path | None]:
    """-> the newest finished run in ``run_dir`` with ``want``'s model config, and the newest
    one stopped before the end (a stage-1 checkpoint, no finished prior), either ``None``."""
    key, partial = model_key(want), None
    found = sorted(Path(run_dir).glob("*/config.json"), key=lambda p: p.stat().st_mtime)
    for run in reversed([p.parent for p in found]):
        try:  # the config first: only a matching run's checkpoint is opened
            if model_key(config.load_config(run, warn=False)) != key:
                continue
        except (ValueError, FileNotFoundError):
            continue
        try:
            config.load_stage(run / "prior.pt", finished=True)
            return run, partial
        except (ValueError, FileNotFoundError):
            if partial is None and (run / "rqvae.pt").is_file():
                partial = run
    return None, partial


def get_runs(cfg: TablesConfig, cell: Cell) -> list[Path] | list[str]:
    """-> one finished run per seed (training the missing ones), or the commands still to run
    when ``--no-train``."""
    runs, todo = [], []
    for seed in range(cfg.seed, cfg.seed + cfg.seeds):
        args = cell.train_args(cfg, seed)
        want = train.parse(args)
        run, partial = find_runs(want, cfg.run_dir)
        argv = ["--resume", str(partial)] if partial else args
        if run is None and not cfg.train:
            todo.append("python train.py " + " ".join(argv))
            continue
        if run is None:  # an interrupted run is finished, not started anew
            doing = "resuming" if partial else "training"
            print(f"{doing}: python train.py {' '.join(argv)}", flush=True)
            run = train.main(train.parse([*argv, "--skip-eval"]))[0]
        else:
            print(f"reusing {run} for {cell.env} {cell.name} seed {seed}")
        runs.append(run)
    return todo or runs


def evaluate_cell(cfg: TablesConfig, cell: Cell, runs: list[Path]) -> dict:
    """Paired evaluation of every seed's run -> per label: scores, success ``(seeds, slots)``."""
    n = cfg.episodes or (config.ADROIT_EPISODES if cell.env in envs.ADROIT else 10)
    settings = config.EvalSettings(regimes=tuple(str(r) for r in cell.regimes), episodes=n,
                                   seed=cfg.eval_seed, max_steps=cfg.max_steps)  # fmt: skip
    scores, success, slots, seeds = {}, {}, None, None
    for run in runs:
        # I-TAP (the run's own search depth), H = 0, and on Adroit one sample without search
        labels = [f"tree_depth={config.load_config(run).planner.tree_depth}", "tree_depth=0",
                  evaluate.clone_label(cfg.bc_draws)]  # fmt: skip
        labels += [ONE_SAMPLE] if cell.env in envs.ADROIT else []
        sub = "tables" + (f"/seed{cfg.eval_seed}" if cfg.eval_seed else "")
        res = evaluate.evaluate(run, settings, None, labels, Path(run) / "eval" / sub)
        slots, seeds = np.array(res["slots"]), res["episodes_key"]["seeds"]
        for label, column in zip(labels, ["I-TAP", "H = 0", "BC", "one sample"]):
            r = res["settings"][label]
            scores.setdefault(column, []).append(envs.normalized_score(cell.env, r["returns"]))
            success.setdefault(column, []).append(r.get("success_rate", float("nan")))
    # the same episodes for every seed's run: one rollout; for a POMDP cell also the expert
    # given the masked observations (what the mask costs a policy without memory)
    refs = [("expert", False)] if cell.env in envs.ADROIT else []
    if cell.name.endswith("-pomdp"):
        refs.append(("expert, masked", True))
    for column, masked in refs:
        returns, solved = expert_reference(cell.env, seeds, cfg.max_steps, masked)
        scores[column] = np.tile(envs.normalized_score(cell.env, returns), (len(runs), 1))
        success[column] = [float(solved.mean())] * len(runs)
    return {"slots": slots, "scores": {k: np.array(v) for k, v in scores.items()},
            "success": success}  # fmt: skip


def expert_reference(task: str, seeds, max_steps: int = 0, masked: bool = False):
    """-> returns, success ``(N,)`` of the DAPG expert's mean action on the episodes ``seeds``
    (env reset seeds, as in ``evaluate``); it sees full observations unless ``masked`` (the
    POMDP mask)."""
    policy = collect.DapgPolicy.load(task)
    ep = evaluate.policy_episodes(task, [0.0] * len(seeds), seeds, policy.mean, max_steps, masked)
    return ep["returns"], ep["success"]


def mean_se(x: np.ndarray) -> tuple[float, float]:
    return float(np.mean(x)), evaluate.standard_error(x)


def dataset_scores(cell: Cell, cfg: TablesConfig) -> dict:
    """The dataset's own mean normalized score per regime over the evaluation's horizon
    (``collect.dataset_report``; ``{}`` when the dataset is not on disk)."""
    size = train.parse(cell.train_args(cfg, cfg.seed)).data_size
    stats = collect.dataset_stats(cell.env, cell.name.removesuffix("-pomdp"), size, cfg.data_dir)
    if stats is None:
        return {}
    return {float(r): v["score_horizon_mean"] for r, v in stats["regimes"].items()}


def rows_of(cfg: TablesConfig, cell: Cell, ev: dict) -> list[dict]:
    """One row per regime of the table, then (several regimes) their mean over all episodes."""
    spec = envs.get_spec(cell.env)
    keep = {"noise": spec.train_regimes, "extrapolation": spec.heldout_regimes}.get(
        cfg.table, (0.0,)
    )
    regimes = [r for r in cell.regimes if r in keep]
    paper, own = PAPER.get((cell.env, cell.name), {}), dataset_scores(cell, cfg)
    rows = [
        summary_row(cfg, cell, ev, ev["slots"] == r, r, own.get(r, float("nan")), paper.get(r, ""))
        for r in regimes
    ]
    if len(regimes) > 1:
        m = np.isin(ev["slots"], regimes)
        ds = [row["dataset"] for row in rows]
        nums = [float(paper[r].split(" ")[0]) for r in regimes if r in paper]
        mean_paper = f"{np.mean(nums):.2f}" if len(nums) == len(regimes) else ""
        ds_mean = float(np.mean(ds)) if not np.isnan(ds).any() else float("nan")
        rows.append(summary_row(cfg, cell, ev, m, "mean", ds_mean, mean_paper))
    return rows


def summary_row(cfg, cell: Cell, ev: dict, m, regime, dataset: float, paper: str) -> dict:
    """Scores of the episodes ``m`` (slots): mean +- SE pooled over seeds, seed means, paired."""
    row = {"env": cell.env, "data": cell.name, "regime": regime, "seeds": cfg.seeds,
           "episodes": int(m.sum()) * cfg.seeds}  # fmt: skip
    for label, s in ev["scores"].items():
        row[label] = mean_se(s[:, m])
        row[f"{label} seed means"] = s[:, m].mean(1).tolist()
    for ref in ("H = 0", "BC", "expert"):  # paired differences; expert on Adroit only
        if ref in ev["scores"]:
            diff = ev["scores"]["I-TAP"][:, m] - ev["scores"][ref][:, m]
            row[f"I-TAP - {ref}"] = mean_se(diff)
            # the pooled SE only covers the episodes; over seeds the training seed's spread shows
            row[f"I-TAP - {ref} seed means"] = diff.mean(1).tolist()
            row[f"I-TAP - {ref} across seeds"] = mean_se(diff.mean(1))
    if cell.env in envs.ADROIT:
        row["success"] = {k: float(np.mean(v)) for k, v in ev["success"].items()}
    row["dataset"], row["paper"] = dataset, paper
    return row


def markdown(rows: list[dict], adroit: bool, bc_draws: int = 1) -> str:
    pm = lambda v: f"{v[0]:.1f} ± {v[1]:.1f}"
    cols = ["I-TAP", "H = 0", "BC"] + (["one sample", "expert", "expert, masked"] if adroit else [])
    diffs = ["I-TAP - H = 0", "I-TAP - BC"] + (["I-TAP - expert"] if adroit else [])
    seeds = rows[0]["seeds"] if rows else 1
    head = [
        "task" if adroit else "dataset",
        "data" if adroit else "regime",
        *cols,
        *[f"{d.replace(' - ', ' − ')} (paired)" for d in diffs],
    ] + (["success (I-TAP / H = 0 / expert)"] if adroit else [])
    if seeds > 1:
        head.append(f"I-TAP − H = 0, seed means (mean ± SE over {seeds} seeds)")
    head += ["dataset", "paper I-TAP"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for r in rows:
        cells_ = [r["env"] if adroit else r["data"], r["data"] if adroit else str(r["regime"])]
        cells_ += [pm(r[c]) if c in r else "—" for c in cols]
        cells_ += ["+" * (r[d][0] >= 0) + pm(r[d]) if d in r else "—" for d in diffs]
        if adroit:
            solved = (r["success"][c] for c in ("I-TAP", "H = 0", "expert"))
            cells_.append(" / ".join(f"{v:.2f}" for v in solved))
        if seeds > 1:
            per = " / ".join(f"{x:+.1f}" for x in r["I-TAP - H = 0 seed means"])
            across = r["I-TAP - H = 0 across seeds"]
            cells_.append(f"{per} ({across[0]:+.1f} ± {across[1]:.1f})")
        cells_ += ["—" if np.isnan(r["dataset"]) else f"{r['dataset']:.1f}", r["paper"] or "—"]
        lines.append("| " + " | ".join(cells_) + " |")
    if seeds > 1:
        lines.append("\nseed means (I-TAP): " + "; ".join(
            f"{r['data']} {r['regime']}: " + " / ".join(f"{x:.1f}" for x in r["I-TAP seed means"])
            for r in rows))  # fmt: skip
    n = {r["episodes"] for r in rows}
    note = (f"\nmean ± SE over {'/'.join(map(str, sorted(n)))} paired episodes per row "
            f"({seeds} training seed(s)); the paper's numbers are "
            "its own, for reference (a mean row averages its rows above); dataset: the "
            "data's episodes scored over their steps up to the evaluation's horizon")  # fmt: skip
    note += ("; BC: the memoryless behaviour clone of the run's own (masked) data, on the "
             "same episodes (evaluate.BC" + (f", the mean of {bc_draws} clone seeds" if
                                             bc_draws > 1 else "") + ")")  # fmt: skip
    if adroit:
        note += ("; expert: the DAPG policy's mean action on the same episodes, full "
                 "observations (masked: given the POMDP's observations)")  # fmt: skip
    lines.append(note)
    return "\n".join(lines)


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(2 + 0.9 * len(rows), 3.4))
    for i, label in enumerate(["I-TAP", "H = 0"]):
        ax.bar(x + (i - 0.5) * 0.38, [r[label][0] for r in rows], 0.38,
               yerr=[r[label][1] for r in rows], capsize=3, label=label)  # fmt: skip
        if rows and rows[0]["seeds"] > 1:  # each training seed's mean on its bar
            per = np.array([r[f"{label} seed means"] for r in rows])
            ax.scatter(np.repeat(x + (i - 0.5) * 0.38, per.shape[1]), per.ravel(), s=8, c="k",
                       alpha=0.6, zorder=3, label="seed means" if i else None)  # fmt: skip
    ax.scatter(x, [r["dataset"] for r in rows], marker="_", s=400, c="k", label="dataset", zorder=3)
    if rows and "BC" in rows[0]:
        ax.scatter(x, [r["BC"][0] for r in rows], marker="d", c="m", label="BC (memoryless)",
                   zorder=3)  # fmt: skip
    paper = [float(r["paper"].split(" ")[0]) if r["paper"] else np.nan for r in rows]
    ax.scatter(x, paper, marker="x", c="r", label="paper I-TAP", zorder=3)
    if rows and "expert" in rows[0]:
        ax.scatter(x, [r["expert"][0] for r in rows], marker="*", c="g", label="expert", zorder=3)
    adroit = rows and rows[0]["env"] in envs.ADROIT
    names = [f"{r['env']}\n{r['data']}" if adroit else f"{r['data']}\n{r['regime']}" for r in rows]
    ax.set_xticks(x, names, fontsize=7)
    ax.set_ylabel("D4RL normalized score")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def table_name(cfg: TablesConfig) -> str:
    """``noise-hopper``, ``adroit``, ...; a selection other than the default is named too
    (``noise-hopper-medium-3seeds``), so that it never overwrites the full table."""
    default = TablesConfig(cfg.table)
    parts = [] if cfg.table == "adroit" else [cfg.env]
    for field in ("tasks", "settings") if cfg.table == "adroit" else ("datasets",):
        if tuple(getattr(cfg, field)) != getattr(default, field):
            parts += getattr(cfg, field)
    if cfg.seed != default.seed:
        parts.append(f"seed{cfg.seed}")
    if cfg.seeds > 1:
        parts.append(f"{cfg.seeds}seeds")
    if cfg.eval_seed != default.eval_seed:
        parts.append(f"evalseed{cfg.eval_seed}")
    if cfg.bc_draws > 1:
        parts.append(f"bc{cfg.bc_draws}")
    return "-".join([cfg.table, *parts])


def main(cfg: TablesConfig) -> dict:
    config.setup_process(cfg.threads)
    todo, rows = [], []
    plan = cells(cfg)
    for k, cell in enumerate(plan):
        print(f"[{k + 1}/{len(plan)}] {cell.env} {cell.name}", flush=True)
        runs = get_runs(cfg, cell)
        if runs and isinstance(runs[0], str):
            todo += runs
            continue
        rows += rows_of(cfg, cell, evaluate_cell(cfg, cell, runs))
    if todo and not rows:
        raise ValueError("no cell of this table has all its runs on disk; train them (drop "
                         "--no-train) or run:\n  " + "\n  ".join(todo))  # fmt: skip
    name = table_name(cfg)
    out = Path(cfg.out or Path(cfg.run_dir) / "tables")
    out.mkdir(parents=True, exist_ok=True)
    md = markdown(rows, cfg.table == "adroit", cfg.bc_draws)
    if todo:  # --no-train: the cells on disk, and the commands of the others
        md += "\n\nnot run yet:\n\n```bash\n" + "\n".join(todo) + "\n```"
    data.write_report(out / name, {"rows": rows, "missing": todo}, md, quiet=True)
    plot(rows, out / f"{name}.png", f"{name} ({cfg.preset} preset)")
    print(md)
    print(f"wrote {out}/{name}.md, .json, .png")
    return {"rows": rows, "missing": todo, "out": out}


if __name__ == "__main__":
    try:
        main(tyro.cli(TablesConfig))
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
