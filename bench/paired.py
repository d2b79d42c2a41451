"""Paired differences of two evaluated columns, per episode set and pooled over the sets.

Each column is a run and one of its ``evaluate.py --compare`` settings (``bc`` included);
both must have been evaluated on the same episodes (the same ``episodes_key``: env seeds,
regimes, execution) in each set ``--eval.seed N``. The difference is taken per episode, on
the normalized score, so the episode's own luck cancels (the brief's "paired"); the pooled
row is the mean +- SE over all the sets' episodes. Nothing is evaluated here: a missing set
names the ``evaluate.py`` command that makes it.

    python bench/paired.py --a runs/<A>:tree_depth=3 --b runs/<A>:bc --sets 0 2 \
        --compare tree_depth=3 tree_depth=0 bc
    python bench/paired.py --a runs/<A>:tree_depth=3 --b runs/<B>:tree_depth=3 --sets 0 2 3 \
        --compare tree_depth=3 tree_depth=0 bc --out bench/results/paired.json
    python bench/paired.py --a runs/<A>:tree_depth=3 --b runs/<A>:bc=5 --compare-b bc=5 \
        --sets 0 2 3
    python bench/paired.py --runs runs/<seed 0> runs/<seed 1> runs/<seed 2> --a tree_depth=3 \
        --b bc=5 --compare tree_depth=3 tree_depth=0 bc=5 --sets 0 1
    python bench/paired.py --runs runs/<B seed 0> runs/<B seed 1> --runs-b runs/<A seed 0> \
        runs/<A seed 1> --a tree_depth=3 --b tree_depth=3 --sets 0 1

With ``--runs`` (training seeds of one command), ``--a`` and ``--b`` are settings of each
run: one pooled row per run, and ``over runs``, the mean of the runs' paired means +- its
standard error over the runs (the training draw's spread, which the per-episode SE of one
run does not hold). With ``--runs-b`` as well, b is read from the i-th of those runs instead
(two training commands, seed by seed, on the same episodes).

Shapes: ``n`` episodes per set (from the results files).
"""

import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import data  # noqa: E402
import envs  # noqa: E402
import evaluate  # noqa: E402
from config import EvalSettings  # noqa: E402


@dataclass
class PairedConfig:
    a: str = ""
    """The first column, ``RUN:SETTING`` (e.g. ``runs/<run>:tree_depth=3``)."""
    b: str = ""
    """The column subtracted from it, ``RUN:SETTING`` (e.g. ``runs/<run>:bc``)."""
    compare: tuple[str, ...] = ("tree_depth=3", "tree_depth=0", "bc")
    """The ``--compare`` labels the runs were evaluated with (their results folder)."""
    compare_b: tuple[str, ...] = ()
    """The ``--compare`` labels of b's results, where they differ (e.g. ``bc=5``)."""
    sets: tuple[int, ...] = (0,)
    """Episode sets (``--eval.seed``) to pair and pool."""
    masked: bool = False
    """The ``--eval.masked`` results of the runs."""
    out: str = ""
    """Also write the table as JSON here."""
    regimes: tuple[float, ...] = ()
    """Only the episodes of these force regimes (e.g. ``0 2.5 5``, the training regimes of a
    ``--eval.heldout`` evaluation; default: all its episodes)."""
    plot: str = ""
    """With ``--runs``: also plot each run's paired difference ± SE and the mean over runs
    here (.png), beside those of the tables in ``--plot-with``."""
    plot_with: tuple[str, ...] = ()
    """Earlier ``--runs`` tables (JSON written by ``--out``) drawn in the same plot."""
    labels: tuple[str, ...] = ()
    """With ``--plot``: the legend's names of the series, the ``--plot-with`` tables' first and
    this table's last (default: each table's columns, with its runs' experiment name)."""
    runs: tuple[str, ...] = ()
    """Run folders (e.g. training seeds): ``a`` / ``b`` are then settings of each, paired
    within each run, then averaged over the runs (at least two)."""
    runs_b: tuple[str, ...] = ()
    """With ``--runs``: b's runs, one per run of ``--runs`` in the same order (e.g. the same
    seeds of another training command): run i's ``a`` against run_b i's ``b``."""


def split_column(spec: str) -> tuple[str, str]:
    run, sep, label = spec.rpartition(":")
    if not sep or not run or not label:
        raise ValueError(f"a column is RUN:SETTING (e.g. runs/<run>:tree_depth=3), got {spec!r}")
    return run, label


def column(
    run: str, label: str, compare, seed: int, masked: bool, regimes=()
) -> tuple[np.ndarray, dict]:
    """Normalized scores ``(n,)`` of setting ``label`` of ``run`` on episode set ``seed``
    (those of the force ``regimes`` only, when given) and the key of those episodes."""
    settings = EvalSettings(seed=seed, masked=masked)
    path = evaluate.compare_dir(run, settings, compare) / "results.json"
    if not path.exists():
        flags = f" --eval.seed {seed}" * bool(seed) + " --eval.masked" * masked
        raise FileNotFoundError(
            f"{path} is missing: evaluate it first, python evaluate.py --checkpoint {run}"
            f"{flags} --compare {' '.join(compare)}"
        )
    res = json.loads(path.read_text())
    if label not in res["settings"]:
        raise ValueError(f"{path} has no setting {label!r} (it has {list(res['settings'])})")
    rec = res["settings"][label]
    scores = envs.normalized_score(res["env"], np.asarray(rec["returns"], dtype=np.float64))
    if regimes:
        slots = np.asarray(res["slots"], dtype=np.float64)
        if missing := sorted(set(regimes) - set(slots.tolist())):
            raise ValueError(f"{path} has no episodes of regimes {missing} (it has "
                             f"{sorted(set(slots.tolist()))})")  # fmt: skip
        scores = scores[np.isin(slots, regimes)]
    return scores, rec.get("episodes_key", res["episodes_key"])


def paired_table(cfg: PairedConfig) -> dict:
    """Per set and pooled: mean +- SE of each column and of their per-episode difference."""
    (run_a, lab_a), (run_b, lab_b) = split_column(cfg.a), split_column(cfg.b)
    rows, cols = {}, ([], [])
    for s in cfg.sets:
        x, key_x = column(run_a, lab_a, cfg.compare, s, cfg.masked, cfg.regimes)
        y, key_y = column(run_b, lab_b, cfg.compare_b or cfg.compare, s, cfg.masked, cfg.regimes)
        if key_x != key_y:
            raise ValueError(
                f"set {s}: {cfg.a} and {cfg.b} were evaluated on different episodes "
                "(episodes_key differs): evaluate both with the same --eval settings"
            )
        rows[f"set {s}"] = summary(x, y)
        cols[0].append(x), cols[1].append(y)
    rows["pooled"] = summary(np.concatenate(cols[0]), np.concatenate(cols[1]))
    return {"a": cfg.a, "b": cfg.b, "compare": list(cfg.compare), "sets": list(cfg.sets),
            "regimes": list(cfg.regimes), "rows": rows}  # fmt: skip


def over_runs(cfg: PairedConfig) -> dict:
    """``--runs``: each run's pooled paired row, and the mean over the runs +- SE over them."""
    if len(cfg.runs) < 2 or ":" in cfg.a or ":" in cfg.b:
        raise ValueError(
            "--runs needs two or more run folders, and --a / --b as settings of each "
            f"(e.g. --a tree_depth=3 --b bc=5), got --a {cfg.a!r} --b {cfg.b!r}"
        )
    if cfg.runs_b and len(cfg.runs_b) != len(cfg.runs):
        raise ValueError(f"--runs-b needs one run per --runs run ({len(cfg.runs)}), got "
                         f"{len(cfg.runs_b)}")  # fmt: skip
    rows = {}
    for run, run_b in zip(cfg.runs, cfg.runs_b or cfg.runs):
        one = dataclasses.replace(cfg, a=f"{run}:{cfg.a}", b=f"{run_b}:{cfg.b}", runs=(),
                                  runs_b=())  # fmt: skip
        name = Path(run).name + (f" - {Path(run_b).name}" if cfg.runs_b else "")
        rows[name] = paired_table(one)["rows"]["pooled"]
    # the runs' means as the samples (a run's mean difference is its a mean - its b mean)
    rows["over runs"] = summary(*(np.array([r[k] for r in rows.values()]) for k in ("a", "b")))
    return {"a": cfg.a, "b": cfg.b, "compare": list(cfg.compare), "sets": list(cfg.sets),
            "regimes": list(cfg.regimes), "runs": list(cfg.runs), "runs_b": list(cfg.runs_b),
            "rows": rows}  # fmt: skip


def summary(x: np.ndarray, y: np.ndarray) -> dict:
    d = x - y
    se = evaluate.standard_error
    return {"n": len(d), "a": float(x.mean()), "a_se": se(x), "b": float(y.mean()),
            "b_se": se(y), "diff": float(d.mean()), "diff_se": se(d)}  # fmt: skip


def markdown(table: dict) -> str:
    lines = [f"| episodes | a = {table['a']} | b = {table['b']} | a - b (paired) |",
             "|---|---|---|---|"]  # fmt: skip
    for name, r in table["rows"].items():
        a, b = f"{r['a']:.1f} ± {r['a_se']:.1f}", f"{r['b']:.1f} ± {r['b_se']:.1f}"
        lines.append(f"| {name} ({r['n']}) | {a} | {b} | {r['diff']:+.1f} ± {r['diff_se']:.1f} |")
    return "\n".join(lines)


def name_parts(name: str) -> tuple[str, str]:
    """A run folder's (exp_name, training seed) (``runs/<env>__<exp>__<seed>__<time>``), else
    ("", its name)."""
    parts = name.split("__")
    return (parts[1], parts[-2]) if len(parts) >= 4 else ("", name)


def seed_of(name: str) -> str:
    """A run folder's training seed, else its name."""
    return name_parts(name)[1]


def plot_runs(tables: list[dict], out, labels: tuple[str, ...] = ()) -> list[str]:
    """Each ``--runs`` table's per-run paired difference (± SE over its episodes) and its mean
    over runs (± SE over runs), one series per table named by ``labels`` (or by its columns),
    the runs side by side by training seed (so that two training commands' runs of the same
    seeds line up). -> the legend's names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_seed = [{seed_of(k): r for k, r in t["rows"].items()} for t in tables]
    seeds = list(dict.fromkeys(k for rows in by_seed for k in rows if k != "over runs"))
    seeds.sort(key=lambda k: (not k.isdigit(), int(k) if k.isdigit() else 0))
    names = seeds + ["over runs"]
    fig, ax = plt.subplots(figsize=(1.2 * len(names) + 2, 3.6))
    width = 0.8 / len(tables)
    legend = list(labels) or [series_label(t, len(tables)) for t in tables]
    for i, (rows, label) in enumerate(zip(by_seed, legend)):
        at = [j for j, n in enumerate(names) if n in rows]
        x = np.array(at) + (i - (len(tables) - 1) / 2) * width
        ax.errorbar(x, [rows[names[j]]["diff"] for j in at],
                    [rows[names[j]]["diff_se"] for j in at], fmt="o", capsize=3,
                    label=label)  # fmt: skip
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xticks(np.arange(len(names)), names)
    ax.set_xlabel("run (training seed)")
    ax.set_ylabel("paired difference (normalized score)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(out).with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(out)
    return legend


def series_label(table: dict, n_tables: int) -> str:
    """A plotted table's default name: its columns, after its runs' experiment name when they
    share one and the plot has other tables."""
    exps = {name_parts(k)[0] for k in table["rows"]} - {""}
    what = f"{exps.pop()}: " if len(exps) == 1 and n_tables > 1 else ""
    return f"{what}{table['a']} − {table['b']}"


def main(cfg: PairedConfig) -> dict:
    if cfg.runs_b and not cfg.runs:
        raise ValueError("--runs-b pairs with --runs: give a's run folders with --runs")
    if cfg.plot and not cfg.runs:
        raise ValueError("--plot draws a --runs table: give the run folders with --runs")
    for flag, path, suffix in (("--out", cfg.out, ".json"), ("--plot", cfg.plot, ".png")):
        if path and Path(path).suffix != suffix:
            raise ValueError(f"{flag} {path}: the file is written as {suffix}; name it so "
                             f"(e.g. {Path(path).with_suffix(suffix)})")  # fmt: skip
    if cfg.labels and len(cfg.labels) != len(cfg.plot_with) + 1:
        raise ValueError(f"--labels names {len(cfg.labels)} series, the plot has "
                         f"{len(cfg.plot_with) + 1} (the --plot-with tables, then this one): "
                         "give one label each")  # fmt: skip
    table = over_runs(cfg) if cfg.runs else paired_table(cfg)
    print(markdown(table))
    if cfg.out:
        Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
        data.atomic_write_text(cfg.out, json.dumps(table, indent=1))
    if cfg.plot:
        others = [json.loads(Path(f).read_text()) for f in cfg.plot_with]
        plot_runs([*others, table], cfg.plot, cfg.labels)
        print(f"wrote {cfg.plot}")
    return table


if __name__ == "__main__":
    try:
        main(tyro.cli(PairedConfig))
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
