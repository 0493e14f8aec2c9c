"""The paper's experiment (Table II, Figs. 4-5): every reward in both protocols over 3 seeds, and the table.

    python recipes/reproduce.py                                  # laptop budget, local processes (joblib)
    python recipes/reproduce.py budget=paper name=paper          # the paper's budgets: P1 4000, P2 40 000 episodes
    python recipes/reproduce.py hydra/launcher=submitit_slurm hydra.launcher.partition=cpu \\
        hydra.launcher.timeout_min=2880                          # the same grid on Slurm
    python recipes/reproduce.py run=false                        # only aggregate the runs already made

A driver over two Hydra multiruns of ``recipes/touch.py`` (printed, so they can be run by hand) and an
aggregation:

1. ``reward=<rewards> protocol=<protocols> seed=<seeds>`` (r_cam, r_cart and the r_cam_oracle ablation
   over 3 seeds), then ``reward=r_sparsePen`` over ``sparse_seeds`` (the paper runs it once per protocol).
   Every run of a seed shares ``<out_dir>/seed<k>/stages``: stages 0-2 are trained once per seed (the
   stage cache is locked: a run that needs a stage another run is building waits, then reuses it);
   r_cart, r_sparsePen and r_cam_oracle need none of them. Each stage-3 run has its own folder
   ``<out_dir>/seed<k>/<reward>_<protocol>_<algorithm>``. The launcher is Hydra's: ``hydra/launcher=...``
   and ``hydra.launcher.*`` given here are passed on to both multiruns (default: ``local``, joblib
   processes sized to this machine). Every job's configuration is validated before the first starts.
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
import importlib.util
import json
import logging
import math
import os
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from stagewise_trl.artifacts import atomic_write_text
from stagewise_trl.config import choice, param, require
from stagewise_trl.hydra_config import compose, recipe
from stagewise_trl.stages.touch import ALGORITHMS, REWARDS
from stagewise_trl.tasks import PROTOCOLS

log = logging.getLogger("reproduce")

RECIPES = Path(__file__).resolve().parent
TOUCH = RECIPES / "touch.py"

# summary.json's names of the rewards, and the paper's test success (Table II's setting; §IV-C)
KEYS = {"r_cam": "cam", "r_cart": "cart", "r_sparsePen": "sparse_pen", "r_cam_oracle": "cam_oracle"}
PAPER = {"P1": {"cam": "100 %", "cart": "100 %", "sparse_pen": "≈ 0 (training)", "cam_oracle": "— (ours)"},
         "P2": {"cam": "94.9 %", "cart": "95.4 %", "sparse_pen": "≈ 0 (training)", "cam_oracle": "— (ours)"}}
PAPER_EPISODES = {"P1": (4000, 300), "P2": (40_000, 1000)}  # Table II: training, test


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
    budget: str = param("laptop", "touch.py's budget for every run: laptop | paper | tiny")
    algorithm: str = param("ddpg", "stage-3 algorithm: " + " | ".join(ALGORITHMS) + " (paper: ddpg)")
    overrides: tuple[str, ...] = param((), "more touch.py overrides for every run (single values), e.g. "
                                           "'overrides=[\"touch.batch_size=64\"]'")
    run: bool = param(True, "run the multiruns (false: aggregate the runs already under out_dir)")
    aggregate: bool = param(True, "write the results (summary.json, README.md, curves)")

    def __post_init__(self) -> None:
        for r in self.rewards:
            choice("reward", r, REWARDS)
        for p in self.protocols:
            choice("protocol", p, PROTOCOLS)
        choice("algorithm", self.algorithm, ALGORITHMS)
        require(bool(self.protocols), "protocols must not be empty")
        require(bool(self.rewards or self.sparse_seeds), "nothing to run: rewards and sparse_seeds are both empty")
        require(not self.rewards or bool(self.seeds), "seeds must not be empty")
        for name in ("rewards", "protocols", "seeds", "sparse_seeds"):
            values = list(getattr(self, name))
            require(len(set(values)) == len(values), f"{name} holds a value twice: {values}")
        require(all(isinstance(s, int) and s >= 0 for s in (*self.seeds, *self.sparse_seeds)),
                "seeds must be ints >= 0")
        require(self.name != "" and "/" not in self.name and "," not in self.name,
                f"name {self.name!r} must be a non-empty word (no '/' or ',')")


def _quote(value: str) -> str:
    """A Hydra override value: quoted when it holds characters the override grammar reads."""
    return value if all(c.isalnum() or c in "/._-~" for c in value) else "'" + value.replace("'", "\\'") + "'"


def sweeps(cfg: ReproduceConfig) -> list[list[str]]:
    """The touch.py multiruns of the grid, as override lists (seed last: concurrent jobs differ in seed)."""
    common = [f"out_dir={_quote(cfg.out_dir)}", f"budget={cfg.budget}", f"algorithm={cfg.algorithm}",
              f"wandb_group={cfg.name}", *cfg.overrides]
    out = []
    protocols = f"protocol={','.join(cfg.protocols)}"
    if cfg.rewards:
        out.append([*common, f"reward={','.join(cfg.rewards)}", protocols, f"seed={','.join(map(str, cfg.seeds))}"])
    if cfg.sparse_seeds and "r_sparsePen" not in cfg.rewards:
        out.append([*common, "reward=r_sparsePen", protocols, f"seed={','.join(map(str, cfg.sparse_seeds))}"])
    return out


def jobs(cfg: ReproduceConfig) -> list[list[str]]:
    """Every run of the grid as the single-run overrides of touch.py (what the multiruns expand to)."""
    common = [f"out_dir={_quote(cfg.out_dir)}", f"budget={cfg.budget}", f"algorithm={cfg.algorithm}",
              f"wandb_group={cfg.name}", *cfg.overrides]
    grid = [(r, p, s) for r in cfg.rewards for p in cfg.protocols for s in cfg.seeds]
    if "r_sparsePen" not in cfg.rewards:
        grid += [("r_sparsePen", p, s) for p in cfg.protocols for s in cfg.sparse_seeds]
    return [[*common, f"reward={r}", f"protocol={p}", f"seed={s}"] for r, p, s in grid]


def _load_touch_recipe():
    """recipes/touch.py as a module (it registers the ``touch`` config)."""
    if "touch" in sys.modules and getattr(sys.modules["touch"], "TouchRecipeConfig", None) is not None:
        return sys.modules["touch"]
    spec = importlib.util.spec_from_file_location("touch", TOUCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules["touch"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def validate_jobs(cfg: ReproduceConfig) -> list[Any]:
    """Compose and validate every job's touch.py config now, before any run starts (a bad value fails here)."""
    _load_touch_recipe()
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


# -- aggregation -----------------------------------------------------------------------------------------------
def _nan_to_none(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _nan_to_none(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_nan_to_none(v) for v in x]
    return x


def _primary(tests: dict) -> str:
    """The paper's test of a protocol: P1 from the exact pose, P2 from random initial joints."""
    return "exact" if "exact" in tests else next(iter(tests))


def load_runs(out_dir: str | Path) -> list[dict]:
    """Every stage-3 run under ``out_dir``: its results.json, and the touch recipe's summary.json beside it."""
    runs = []
    for path in sorted(Path(out_dir).rglob("results.json")):
        try:
            res = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            log.warning("skipping %s: %s", path, err)
            continue
        if not all(k in res for k in ("reward", "protocol", "seed", "test")):
            continue  # not a stage-3 result
        summary_path = path.with_name("summary.json")
        summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
        runs.append({"dir": str(path.parent), "results": res, "summary": summary})
    return runs


def _key(res: dict) -> str:
    key = KEYS.get(res["reward"], res["reward"])
    return key if res.get("algorithm", "ddpg") == "ddpg" else f"{key}_{res['algorithm']}"


def _mean(xs: Sequence[float | None]) -> float | None:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return sum(xs) / len(xs) if xs else None


def _std(xs: Sequence[float | None]) -> float | None:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    if len(xs) < 2:
        return 0.0 if xs else None
    m = sum(xs) / len(xs)
    return math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1))


def _stage_wall(summary: dict) -> float | None:
    """Wall time the run spent building stages 0-2 (None when it reused them or needed none)."""
    stages = summary.get("stages", {})
    built = [v.get("wall_s") for k, v in stages.items() if k in ("0", "1", "2") and not v.get("reused", True)]
    return sum(w for w in built if w is not None) if built else None


def summarise(runs: Sequence[dict]) -> dict:
    """{protocol: {reward key: per-seed lists}}: the shape of results/summary.json."""
    out: dict[str, dict[str, dict]] = {}
    groups: dict[tuple[str, str], list[dict]] = {}
    for run in runs:
        res = run["results"]
        groups.setdefault((res["protocol"], _key(res)), []).append(run)
    for (protocol, key), members in sorted(groups.items()):
        members.sort(key=lambda r: r["results"]["seed"])
        entry: dict[str, Any] = {"reward": members[0]["results"]["reward"],
                                 "algorithm": members[0]["results"].get("algorithm", "ddpg"),
                                 "seeds": [], "test_success": [], "test_success_last": [], "palm_facing_share": [],
                                 "strict_touch_share": [],
                                 "other_link_contact_rate": [], "random_policy_touch_rate": [], "wall_s": [],
                                 "stages_wall_s": [], "run_wall_s": [], "train_episodes": [], "runs": []}
        if protocol == "P1":
            entry["test_success_perturbed"] = []
        for run in members:
            res = run["results"]
            policy = "best" if "best" in res["test"] else "last"
            tests = res["test"][policy]
            main = tests[_primary(tests)]
            entry["seeds"].append(res["seed"])
            entry["test_success"].append(main["success_rate"])
            last = res["test"]["last"]
            entry["test_success_last"].append(last[_primary(last)]["success_rate"])
            entry["palm_facing_share"].append(main.get("palm_facing_share"))
            entry["strict_touch_share"].append(main.get("strict_touch_share"))
            entry["other_link_contact_rate"].append(main.get("other_link_contact_rate"))
            if protocol == "P1":
                entry["test_success_perturbed"].append(tests.get("perturbed", {}).get("success_rate"))
            entry["random_policy_touch_rate"].append(res.get("random_policy_touch_rate"))
            entry["wall_s"].append(res.get("wall_s"))
            entry["stages_wall_s"].append(_stage_wall(run["summary"]))
            entry["run_wall_s"].append(run["summary"].get("wall_s"))
            entry["train_episodes"].append(res.get("train_episodes"))
            entry["runs"].append(run["dir"])
        kept = ["best" in r["results"]["test"] for r in members]
        entry["policy"] = "best" if all(kept) else "last" if not any(kept) else "best (last where no best was kept)"
        entry["test_episodes"] = main["episodes"]
        eps = entry["train_episodes"]
        entry["episodes"] = eps[0] if len(set(eps)) == 1 else eps
        entry["mean"], entry["std"] = _mean(entry["test_success"]), _std(entry["test_success"])
        out.setdefault(protocol, {})[key] = entry
    return out


def _label(key: str, rewards: dict[str, str]) -> str:
    """A table's reward cell: `r_cam`, or `r_cam` (td3) for another algorithm's runs (key cam_td3)."""
    base, _, algorithm = key.rpartition("_")
    if key not in rewards and base in rewards and algorithm in ALGORITHMS:
        return f"`{rewards[base]}` ({algorithm})"
    return f"`{rewards.get(key, key)}`"


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.1f} %"


def _cell(entry: dict | None) -> tuple[str, str]:
    if not entry:
        return "not run", ""
    m, s = entry["mean"], entry["std"]
    mean = "—" if m is None else f"{100 * m:.1f} ± {100 * (s or 0):.1f} %"
    seeds = ", ".join(f"{100 * x:.0f}" if x is not None else "—" for x in entry["test_success"])
    return mean, seeds


def _minutes(xs: Sequence[float | None]) -> str:
    xs = [x for x in xs if x is not None]
    return "—" if not xs else f"{sum(xs) / len(xs) / 60:.1f} min"


def _git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=RECIPES.parent, capture_output=True,
                             text=True, timeout=10)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def write_readme(path: Path, summary: dict, runs: Sequence[dict], *, name: str, command: str,
                 multiruns: Sequence[str], out_dir: str, curves: Sequence[str], videos: Sequence[str]) -> None:
    protocols = [p for p in ("P1", "P2") if p in summary] + [p for p in summary if p not in ("P1", "P2")]
    keys = [k for k in KEYS.values() if any(k in summary[p] for p in protocols)]
    keys += sorted({k for p in protocols for k in summary[p]} - set(keys))
    rewards = {v: k for k, v in KEYS.items()}
    lines = [f"# Results: the paper's experiment, grid `{name}`", "",
             "Touching the ball with the palm after stage-wise learning (de La Bourdonnaye et al., 2018): "
             "the test success of each reward in each protocol, per seed, beside the paper's (§IV-C, Table II).",
             "", "## Test success", "",
             "| reward | " + " | ".join(f"{p} ours (mean ± sd) | {p} per seed (%) | {p} paper" for p in protocols) + " |",
             "|---|" + "---|---|---|" * len(protocols)]
    for key in keys:
        row = [_label(key, rewards)]
        for p in protocols:
            mean, seeds = _cell(summary[p].get(key))
            row += [mean, seeds, PAPER.get(p, {}).get(key, "—")]
        lines.append("| " + " | ".join(row) + " |")
    any_entry = next(iter(summary[protocols[0]].values())) if protocols else None
    lines += ["", f"Policy tested: {any_entry['policy'] if any_entry else 'best'} (best: the policy of the best "
              "noise-free evaluation during training; the last policy's success is `test_success_last` in summary.json), "
              "noise-free, without the contact trick. P1: from the exact P1 pose (P1 is deterministic: "
              "`test_success_perturbed` holds the test from U(±3°) perturbed initial joints); P2: uniform "
              "initial joints. The paper gives no test number for r_sparsePen: its training touching "
              "frequency stays ≈ 0 (Figs. 4-5). r_cam_oracle is our ablation (r_cam with analytic stages 1-2).", ""]
    lines += ["### Palm facing the ball, strict touches, other-link contacts (share of test touches / episodes)", "",
              "| reward | " + " | ".join(f"{p} palm facing | {p} strict touch | {p} other-link contact"
                                       for p in protocols) + " |",
              "|---|" + "---|---|---|" * len(protocols)]
    for key in keys:
        row = [_label(key, rewards)]
        for p in protocols:
            e = summary[p].get(key)
            row += [_pct(_mean(e["palm_facing_share"])) if e else "—",
                    _pct(_mean(e.get("strict_touch_share", []))) if e else "—",
                    _pct(_mean(e["other_link_contact_rate"])) if e else "—"]
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Palm facing: the palm's normal within 45° of the direction to the ball at the touch step; "
              "strict touch: the pad's contact normal within 45° of the pad's normal (`touch_event=strict`'s "
              "event); other-link contact: the share of test episodes in which another link touched the ball."]
    lines += ["", "## Budgets", "",
              "| protocol | training episodes (ours) | paper | test episodes (ours) | paper |", "|---|---|---|---|---|"]
    for p in protocols:
        eps = sorted({e for entry in summary[p].values() for e in (entry["train_episodes"] or []) if e is not None})
        tests = sorted({entry["test_episodes"] for entry in summary[p].values()})
        paper = PAPER_EPISODES.get(p, ("—", "—"))
        lines.append(f"| {p} | {', '.join(map(str, eps))} | {paper[0]} | {', '.join(map(str, tests))} | {paper[1]} |")
    cfg = next((r["summary"].get("config") for r in runs if r["summary"].get("config", {}).get("reward") == "r_cam"),
               None) or next((r["summary"].get("config") for r in runs if r["summary"].get("config")), None)
    if cfg and "stage0" in cfg:
        lines += ["", f"Stages 0-2 (r_cam only, trained once per seed): stage 0 {cfg['stage0']['num_images']} "
                      f"renders, {cfg['stage0']['epochs']} epoch(s), {cfg['image_size']}×{cfg['image_size']} images; "
                      f"stages 1 and 2 {cfg['stage1']['total_frames']} and {cfg['stage2']['total_frames']} env steps "
                      "(the paper: 200 000 iterations on a GPU)."]
    lines += ["", "## Wall times, and the paper's budget projected from them", "",
              "| protocol | reward, algorithm | stage 3 (mean over seeds) | per 1000 training episodes | at the paper's "
              "episodes (linear) | stages 0-2 (per seed, the run that built them) | seeds |",
              "|---|---|---|---|---|---|---|"]
    grid_s = 0.0
    for p in protocols:
        paper_episodes = PAPER_EPISODES.get(p, (None,))[0]
        for key, e in summary[p].items():
            per_1000 = _mean([w / n * 1000 for w, n in zip(e["wall_s"], e["train_episodes"]) if w and n])
            projected = per_1000 * paper_episodes / 1000 if per_1000 is not None and paper_episodes else None
            if projected is not None and key in KEYS.values():  # the paper's grid (its algorithm, DDPG): 3 seeds
                grid_s += projected * (1 if key == "sparse_pen" else 3)  # per reward, r_sparsePen once per protocol
            lines.append(f"| {p} | `{e['reward']}` {e['algorithm']} | {_minutes(e['wall_s'])} | {_minutes([per_1000])} | "
                         f"{_minutes([projected])} | {_minutes(e['stages_wall_s'])} | {', '.join(map(str, e['seeds']))} |")
    stages_s = _mean([w for p in protocols for e in summary[p].values() for w in e["stages_wall_s"]])
    if grid_s:
        grid_s += 3 * (stages_s or 0.0)  # stages 0-2 once per seed
        lines += ["", f"Projected wall time of the paper's grid (the DDPG rewards above × P1/P2 × 3 seeds, r_sparsePen "
                      f"once per protocol, stages 0-2 once per seed) on this machine, one run at a time: "
                      f"{grid_s / 3600:.1f} h; on N machines of this kind under the launcher ≈ {grid_s / 3600:.1f} h / N "
                      "(runs are independent once a seed's stages exist). Linear in episodes: a learned policy "
                      "touches within a few steps, so its later episodes are cheaper than the early ones measured "
                      "here, and one that never touches runs every episode to its 100-step limit."]
    machines = []
    for r in runs:
        m = r["summary"].get("machine")
        if m and m not in machines:
            machines.append(m)
    here = _load_touch_recipe().machine_info()
    lines += ["", "## Machine", ""]
    for m in machines or [here]:
        lines.append(f"- {m.get('cpu') or 'unknown CPU'}, {m.get('cores')} cores, GPU: {m.get('gpu')}; "
                     f"{m.get('platform')}; Python {m.get('python')}, torch {m.get('torch')}"
                     + ("" if machines else " (the aggregating machine: the runs recorded none)"))
    lines += ["", "## How this was made", "", "```bash", command, "```", "",
              "which ran (each a Hydra multirun; every run of a seed shares the stage cache "
              f"`{out_dir}/seed<k>/stages`):", "", "```bash", *multiruns, "```", "",
              f"Commit {_git_commit()}; aggregated {time.strftime('%Y-%m-%d %H:%M %Z')} from {len(runs)} runs under "
              f"`{out_dir}`. Offline wandb runs (group `{name}`) upload with:", "", "```bash",
              f"find {shlex.quote(out_dir)} -type d -name 'offline-run-*' -exec wandb sync {{}} +", "```"]
    if curves:
        lines += ["", "## Touching frequency during training (Figs. 4-5)", ""]
        lines += [f"![{Path(c).stem}]({Path(c).name})" for c in curves]
        lines += ["", "Mean over seeds (line) and min-max over seeds (band) of the training touching frequency "
                      "over a sliding window of episodes; dotted: the random policy's touch rate."]
    if videos:
        lines += ["", "## Test videos (best policy, first seed)", ""] + [f"- [{Path(v).name}](videos/{Path(v).name})"
                                                                          for v in videos]
    atomic_write_text(path, "\n".join(lines) + "\n")


def plot_curves(summary_runs: dict[str, dict[str, list[dict]]], results_dir: Path) -> list[str]:
    """curves_<protocol>.png: per reward the mean and min-max over seeds of the training touching frequency."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log.info("no curve PNGs: matplotlib is not installed (bash scripts/setup.sh plots)")
        return []
    written = []
    for protocol, by_key in sorted(summary_runs.items()):
        fig, ax = plt.subplots(figsize=(7, 4))
        randoms = []
        for members in by_key.values():
            curves = [r["results"].get("train_curve") or [] for r in members]
            curves = [c for c in curves if c]
            randoms += [r["results"].get("random_policy_touch_rate") for r in members]
            if not curves:
                continue
            n = min(len(c) for c in curves)
            cols = list(zip(*[c[:n] for c in curves]))
            mean = [sum(col) / len(col) for col in cols]
            x = range(1, n + 1)
            (line,) = ax.plot(x, mean, label=f"{members[0]['results']['reward']} ({len(curves)} seed{'s' * (len(curves) > 1)})")
            if len(curves) > 1:
                ax.fill_between(x, [min(col) for col in cols], [max(col) for col in cols], alpha=0.2,
                                color=line.get_color())
        rnd = _mean([r for r in randoms if r is not None])
        if rnd is not None:
            ax.axhline(rnd, color="grey", ls=":", label=f"random policy ({100 * rnd:.1f} %)")
        ax.set_xlabel("training episodes")
        ax.set_ylabel("touching frequency (sliding window)")
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(f"{protocol}: touching frequency during training (paper Fig. {4 if protocol == 'P1' else 5})")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
        path = results_dir / f"curves_{protocol}.png"
        tmp = path.with_name(f".{path.name}.tmp.png")
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
        os.replace(tmp, path)
        plt.close(fig)
        written.append(str(path))
    return written


def aggregate(out_dir: str | Path, results_dir: str | Path, *, name: str = "grid", command: str = "",
              multiruns: Sequence[str] = ()) -> dict:
    """Read every stage-3 run under ``out_dir``; write summary.json, README.md, curves and videos to ``results_dir``."""
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    runs = load_runs(out_dir)
    if not runs:
        raise FileNotFoundError(f"no stage-3 results.json under {out_dir}: run the grid first (run=true)")
    summary = summarise(runs)
    by: dict[str, dict[str, list[dict]]] = {}
    for run in runs:
        res = run["results"]
        by.setdefault(res["protocol"], {}).setdefault(_key(res), []).append(run)
    curves = plot_curves(by, results_dir)
    videos = []
    for protocol, by_key in sorted(by.items()):
        for key, members in by_key.items():
            first = min(members, key=lambda r: r["results"]["seed"])
            video = Path(first["dir"]) / "test_video.mp4"
            if video.is_file():
                dst = results_dir / "videos" / f"{protocol}_{key}_seed{first['results']['seed']}.mp4"
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(video, dst)
                videos.append(str(dst))
    atomic_write_text(results_dir / "summary.json", json.dumps(_nan_to_none(summary), indent=1, allow_nan=False))
    write_readme(results_dir / "README.md", summary, runs, name=name, command=command or "(aggregation only)",
                 multiruns=multiruns, out_dir=str(out_dir), curves=curves, videos=videos)
    return summary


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
        summary = aggregate(cfg.out_dir, cfg.results_dir, name=cfg.name, command=command, multiruns=shown)
        for protocol, by_key in summary.items():
            for e in by_key.values():
                print(f"[reproduce] {protocol} {e['reward']:>12}: test success {_cell(e)[0]} over seeds "
                      f"{e['seeds']} ({e['episodes']} training episodes)")
        print(f"[reproduce] wrote {Path(cfg.results_dir) / 'summary.json'} and README.md")
    if failed:
        raise SystemExit("reproduce: " + "; ".join(f"{t} exited {rc}" for t, rc in failed))
    return summary


cli = recipe("reproduce", ReproduceConfig, values={"out_dir": "runs/${name}"}, run_dir="${out_dir}",
             description=__doc__)(main)

if __name__ == "__main__":
    cli()
