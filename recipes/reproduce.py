"""The paper's experiment (Table II, Figs. 4-5): every reward in both protocols over 3 seeds, and the table.

    python recipes/reproduce.py                                  # laptop budget, local processes (joblib)
    python recipes/reproduce.py budget=paper name=paper          # the paper's budgets: P1 4000, P2 40 000 episodes
    python recipes/reproduce.py hydra/launcher=submitit_slurm hydra.launcher.partition=cpu \\
        hydra.launcher.timeout_min=2880                          # the same grid on Slurm
    python recipes/reproduce.py run=false                        # only aggregate the runs already made

A driver over Hydra multiruns of ``recipes/touch.py`` (printed, so they can be run by hand) and an
aggregation:

1. ``reward=<rewards> protocol=<protocols> seed=<seeds>`` (r_cam, r_cart and the r_cam_oracle ablation
   over 3 seeds), then ``reward=r_sparsePen`` over ``sparse_seeds`` (the paper runs it once per protocol).
   Every run of a seed shares ``<out_dir>/seed<k>/stages``: stages 0-2 are trained once per seed (the
   stage cache is locked: a run that needs a stage another run is building waits, then reuses it);
   r_cart, r_sparsePen and r_cam_oracle need none of them. Each stage-3 run has its own folder
   ``<out_dir>/seed<k>/<reward>_<protocol>_<algorithm>``. The launcher is Hydra's: ``hydra/launcher=...``
   and ``hydra.launcher.*`` given here are passed on to every multirun (default: ``local``, joblib
   processes sized to this machine). Every job's configuration is validated before the first starts.
   Then, for each of ``events`` (default ``push``, ours: a second task with the same rewards),
   ``touch.touch_event=<event> protocol=P1`` over ``seeds`` with every reward and r_sparsePen (the budget
   picks that event's stage-3 setting; its runs get folders of their own).
2. The aggregation reads every run's stage-3 ``results.json`` under ``out_dir`` and writes
   ``<results_dir>/summary.json`` ({protocol: {reward: {test_success: [per seed], ...}}}),
   ``<results_dir>/README.md`` (the table beside the paper's numbers, budgets, wall times, machine, the
   commands) and Fig. 4/5-style curves ``curves_P1.png`` / ``curves_P2.png`` (needs matplotlib), and
   copies one test video per reward and protocol when the runs recorded one.

wandb (offline by default) groups every run of the grid under ``name``; each run is named
``touch_<reward>_<protocol>/seed<k>``; ``wandb sync`` uploads them later (the command is in the README).
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import dataclasses
import logging
import os
import shlex
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from stagewise_trl.config import choice, param, require
from stagewise_trl.hydra_config import compose, recipe
from stagewise_trl.report import PAPER_EVENT, aggregate, success_cell
from stagewise_trl.stages.chain import register_touch_recipe
from stagewise_trl.stages.touch import ALGORITHMS, REWARDS
from stagewise_trl.tasks import PROTOCOLS
from stagewise_trl.tasks.touch import TOUCH_EVENTS

TOUCH = Path(__file__).resolve().parent / "touch.py"  # launched as a subprocess, never imported


@dataclasses.dataclass
class ReproduceConfig:
    """The paper's grid of touch runs (recipes/touch.py multiruns) and its results table."""

    name: str = param("grid", "the grid's name: its wandb group, and its folder runs/<name> by default")
    out_dir: str = param("???", "root of every run of the grid (default runs/<name>)")
    results_dir: str = param("results", "folder of summary.json, README.md, the curves and videos")
    rewards: tuple[str, ...] = param(("r_cam", "r_cart", "r_cam_oracle"),
                                     "rewards run over every seed (paper: r_cam, r_cart; r_cam_oracle: ours)")
    sparse_seeds: tuple[int, ...] = param((0,), "seeds of r_sparsePen (paper: once per protocol; [] for none)")
    protocols: tuple[str, ...] = param(("P1", "P2"), "touch protocols (paper: P1 and P2)")
    seeds: tuple[int, ...] = param((0, 1, 2), "seeds (paper: 3 experiments per setting)")
    events: tuple[str, ...] = param(("push",), "other terminal events (touch.touch_event), each run in P1 over every "
                                               "seed with every reward and r_sparsePen (ours: push, a second task; "
                                               "[] for none)")
    budget: str = param("laptop", "touch.py's budget for every run: laptop | paper | tiny")
    algorithm: str = param("", "stage-3 algorithm of every run: " + " | ".join(ALGORITHMS) + " (paper: ddpg); "
                               "empty: the budget's (laptop: ddpg in P1, td3 in P2; paper: ddpg)")
    overrides: tuple[str, ...] = param((), "more touch.py overrides for every run (single values), e.g. "
                                           "'overrides=[\"touch.batch_size=64\"]'")
    paper_setting_dir: str = param("", "out_dir of a second grid in the paper's setting (budget=paper), shown "
                                       "beside this one: summary.json['paper_setting']; several joined by ':' "
                                       "(e.g. one per protocol; empty: none)")
    run: bool = param(True, "run the multiruns (false: aggregate the runs already under out_dir)")
    aggregate: bool = param(True, "write the results (summary.json, README.md, curves)")

    def __post_init__(self) -> None:
        for r in self.rewards:
            choice("reward", r, REWARDS)
        for p in self.protocols:
            choice("protocol", p, PROTOCOLS)
        for e in self.events:
            choice("event", e, [v for v in TOUCH_EVENTS if v != PAPER_EVENT])
        if self.algorithm:
            choice("algorithm", self.algorithm, ALGORITHMS)
        require(bool(self.protocols), "protocols must not be empty")
        require(bool(self.rewards or self.sparse_seeds), "nothing to run: rewards and sparse_seeds are both empty")
        require(not self.rewards or bool(self.seeds), "seeds must not be empty")
        for name in ("rewards", "protocols", "seeds", "sparse_seeds", "events"):
            values = list(getattr(self, name))
            require(len(set(values)) == len(values), f"{name} holds a value twice: {values}")
        require(all(isinstance(s, int) and s >= 0 for s in (*self.seeds, *self.sparse_seeds)),
                "seeds must be ints >= 0")
        require(self.name != "" and "/" not in self.name and "," not in self.name,
                f"name {self.name!r} must be a non-empty word (no '/' or ',')")


def _quote(value: str) -> str:
    """A Hydra override value: quoted when it holds characters the override grammar reads."""
    return value if all(c.isalnum() or c in "/._-~" for c in value) else "'" + value.replace("'", "\\'") + "'"


def _common(cfg: ReproduceConfig) -> list[str]:
    """The overrides every run of the grid shares (no algorithm: the budget's, by protocol)."""
    algorithm = [f"algorithm={cfg.algorithm}"] if cfg.algorithm else []
    return [f"out_dir={_quote(cfg.out_dir)}", f"budget={cfg.budget}", *algorithm, f"wandb_group={cfg.name}",
            *cfg.overrides]


def sweeps(cfg: ReproduceConfig) -> list[list[str]]:
    """The touch.py multiruns of the grid, as override lists (seed last: concurrent jobs differ in seed)."""
    common = _common(cfg)
    out = []
    protocols = f"protocol={','.join(cfg.protocols)}"
    if cfg.rewards:
        out.append([*common, f"reward={','.join(cfg.rewards)}", protocols, f"seed={','.join(map(str, cfg.seeds))}"])
    if cfg.sparse_seeds and "r_sparsePen" not in cfg.rewards:
        out.append([*common, "reward=r_sparsePen", protocols, f"seed={','.join(map(str, cfg.sparse_seeds))}"])
    for event in cfg.events:
        out.append([*common, f"touch.touch_event={event}", f"reward={','.join(_event_rewards(cfg))}", "protocol=P1",
                    f"seed={','.join(map(str, cfg.seeds))}"])
    return out


def _event_rewards(cfg: ReproduceConfig) -> list[str]:
    """Another event's rewards: the grid's, and the sparse event alone on every seed (its lower bound)."""
    return [*cfg.rewards, *(["r_sparsePen"] if "r_sparsePen" not in cfg.rewards else [])]


def jobs(cfg: ReproduceConfig) -> list[list[str]]:
    """Every run of the grid as the single-run overrides of touch.py (what the multiruns expand to)."""
    common = _common(cfg)
    grid = [(r, p, s) for r in cfg.rewards for p in cfg.protocols for s in cfg.seeds]
    if "r_sparsePen" not in cfg.rewards:
        grid += [("r_sparsePen", p, s) for p in cfg.protocols for s in cfg.sparse_seeds]
    out = [[*common, f"reward={r}", f"protocol={p}", f"seed={s}"] for r, p, s in grid]
    return out + [[*common, f"touch.touch_event={e}", f"reward={r}", "protocol=P1", f"seed={s}"]
                  for e in cfg.events for r in _event_rewards(cfg) for s in cfg.seeds]


def validate_jobs(cfg: ReproduceConfig) -> list[Any]:
    """Compose and validate every job's touch.py config now, before any run starts (a bad value fails here)."""
    register_touch_recipe()
    return [compose("touch", job) for job in jobs(cfg)]


def launcher_overrides() -> list[str]:
    """The ``hydra/launcher=...`` and ``hydra.launcher.*`` overrides given to this app (passed on to the multiruns)."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return []
    given = HydraConfig.get().overrides.hydra
    return [o for o in given if o.split("=", 1)[0].lstrip("+~") in ("hydra/launcher",)
            or o.lstrip("+~").startswith("hydra.launcher.")]


def multirun_commands(cfg: ReproduceConfig, launcher: Sequence[str] = ()) -> list[list[str]]:
    return [[sys.executable, str(TOUCH), "-m", *sweep, *launcher] for sweep in sweeps(cfg)]


def _display(cmd: Sequence[str]) -> str:
    """A command as a person types it (python and the recipe path relative to the repository)."""
    shown = ["python" if c == sys.executable else (os.path.relpath(c) if c == str(TOUCH) else c) for c in cmd]
    return shlex.join(shown)


def main(cfg: ReproduceConfig, launcher: Sequence[str] | None = None, command: str | None = None) -> dict | None:
    """Run the grid (two touch.py multiruns) and aggregate it; ``launcher``: Hydra launcher overrides."""
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    launcher = list(launcher_overrides() if launcher is None else launcher)
    commands = multirun_commands(cfg, launcher)
    shown = [_display(c) for c in commands]
    if command is None:
        command = shlex.join(["python", os.path.relpath(Path(sys.argv[0]).resolve()), *sys.argv[1:]])
    failed = []
    if cfg.run:
        validate_jobs(cfg)
        print(f"[reproduce] {len(jobs(cfg))} runs validated; grid {cfg.name!r} under {cfg.out_dir}")
        for cmd, text in zip(commands, shown):
            print(f"[reproduce] {text}", flush=True)
            rc = subprocess.run(cmd).returncode
            if rc:
                failed.append((text, rc))
                print(f"[reproduce] that multirun exited {rc}: aggregating the runs that finished", flush=True)
    summary = None
    if cfg.aggregate:
        summary = aggregate(cfg.out_dir, cfg.results_dir, name=cfg.name, command=command, multiruns=shown,
                            paper_setting_dir=cfg.paper_setting_dir.split(os.pathsep) if cfg.paper_setting_dir else None)
        for protocol, by_key in summary.items():
            if protocol not in PROTOCOLS:  # the paper setting's and other events' summaries nest deeper
                continue
            for e in by_key.values():
                print(f"[reproduce] {protocol} {e['reward']:>12}: test success {success_cell(e)[0]} over seeds "
                      f"{e['seeds']} ({e['episodes']} training episodes)")
        print(f"[reproduce] wrote {Path(cfg.results_dir) / 'summary.json'} and README.md")
    if failed:
        raise SystemExit("reproduce: " + "; ".join(f"{t} exited {rc}" for t, rc in failed))
    return summary


cli = recipe("reproduce", ReproduceConfig, values={"out_dir": "runs/${name}"}, run_dir="${out_dir}",
             description=__doc__)(main)

if __name__ == "__main__":
    cli()
