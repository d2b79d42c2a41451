"""Pen expert data whose first steps do not give the goal away (a diagnostic of the goal leak,
``bench/goal_leak.py``; not a dataset of the paper's).

    python bench/blind_start.py [--blind 10] [--size 200000]
    python bench/history_clone.py --checkpoint runs/pen__blind10-data__0 [--clone-draw d]

The DAPG expert (with D4RL's noise, as ``collect.py``'s ``expert``) acts on the *masked*
observation for the first ``--blind`` steps of each episode, goal-blind, and on the full one
after. Until step ``--blind`` the states then say nothing of the goal, while the rewards
already do (pen's reward is a linear equation in the hidden goal orientation), so a model
fitted to this data can only act on the goal at that step by reading the rewards in its
history. Writes ``data/pen-expert-blind<k>-<size>.hdf5`` (train on it with ``train.py --env
pen --dataset <file> --pomdp``) and ``runs/pen__blind<k>-data__0/config.json``, a run folder
holding only the config (and the data's statistics, ``dataset_stats.json``), that
``bench/history_clone.py`` and ``bench/goal_leak.py`` read.

Shapes: ``R`` parallel envs, ``o`` / ``a`` observation / action sizes.
"""

import dataclasses
import json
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


@dataclass
class BlindConfig:
    blind: int = 10
    """Goal-blind steps at the start of each episode (the expert sees the masked obs)."""
    size: int = 200_000
    """Transitions (pen episodes are 100 steps)."""
    seed: int = 0
    num_envs: int = 32
    data_dir: str = "data"
    run_dir: str = "runs"


class BlindStart:
    """``collect.rollout``'s actor: the expert on the masked observation for the first
    ``blind`` calls of each episode, on the full one after. ``rollout`` steps every group of
    pen episodes exactly ``T`` times (pen never terminates), so call n is step ``n % T``."""

    def __init__(self, expert: collect.DapgPolicy, blind: int, T: int):
        self.expert, self.blind, self.T, self.calls = expert, blind, T, 0

    def act(self, obs: np.ndarray, generator=None) -> np.ndarray:
        t, self.calls = self.calls % self.T, self.calls + 1
        seen = envs.mask_observations("pen", obs) if t < self.blind else obs
        return self.expert.act(seen, generator)


def main(args: BlindConfig) -> Path:
    config.setup_process(1)
    T = envs.get_spec("pen").max_steps
    if not 0 <= args.blind < T:
        raise ValueError(f"--blind {args.blind}: give 0 .. {T - 1} steps")
    actor = BlindStart(collect.DapgPolicy.load("pen"), args.blind, T)
    n = max(1, args.size // T)
    eps = collect.rollout("pen", [actor], [0.0], None, n, args.num_envs, args.seed, "expert")
    assert all(len(e) == T for e in eps), "a pen episode ended early: the step count is off"
    tag = f"blind{args.blind}"
    name = f"pen-expert-{tag}-{data.size_tag(args.size)}.hdf5"
    Path(args.data_dir).mkdir(parents=True, exist_ok=True)
    path = data.write_hdf5(eps, Path(args.data_dir) / name)
    report = collect.dataset_report("pen", eps, "python " + " ".join(sys.argv))
    print(collect.markdown_report("pen", {f"expert-{tag}": report}))
    cfg = config.preset_config("cpu", "pen", "expert")
    cfg = dataclasses.replace(cfg, dataset=str(path), data_size=args.size, pomdp=True,
                              exp_name=f"{tag}-data")  # fmt: skip
    run = Path(args.run_dir) / f"pen__{tag}-data__0"
    run.mkdir(parents=True, exist_ok=True)
    config.save_config(cfg, run)
    data.atomic_write_text(run / "dataset_stats.json", json.dumps(report, indent=1))
    print(f"wrote {path} and {run}/config.json")
    return run


if __name__ == "__main__":
    try:
        main(tyro.cli(BlindConfig))
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
