"""The results of a grid of touch runs: read every run's ``results.json``, summarise, write the table.

``aggregate(out_dir, results_dir)`` reads every stage-3 run under ``out_dir`` and writes ``summary.json``
({protocol: {reward: {test_success: [per seed], ...}}}; runs of another terminal event than the paper's palm
touch apart, under {event: {protocol: {reward: ...}}}, e.g. ``summary["push"]["P1"]["cam"]``; a second grid
in the paper's own setting under ``summary["paper_setting"][protocol][reward]``), ``README.md``
(the table beside the paper's Table II, budgets, wall times, machine, the commands), Fig. 4/5-style curves (``plots.plot_grid_curves``) and one test
video per reward and protocol. ``recipes/reproduce.py`` drives it; it also works on runs made by hand.
"""

from __future__ import annotations

import json
import logging
import math
import os
import platform
import shlex
import shutil
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from stagewise_trl.artifacts import atomic_write_text
from stagewise_trl.plots import plot_grid_curves
from stagewise_trl.stages.touch import ALGORITHMS
from stagewise_trl.tasks.touch import TOUCH_EVENTS

log = logging.getLogger("stagewise_trl.report")

__all__ = ["KEYS", "PAPER", "PAPER_EPISODES", "PAPER_SETTING", "machine_info", "git_commit", "load_runs", "summarise", "write_readme",
           "success_cell", "aggregate"]

# summary.json's names of the rewards, and the paper's test success (Table II's setting; §IV-C)
KEYS = {"r_cam": "cam", "r_cart": "cart", "r_sparsePen": "sparse_pen", "r_cam_oracle": "cam_oracle"}
PAPER = {"P1": {"cam": "100 %", "cart": "100 %", "sparse_pen": "≈ 0 (training)", "cam_oracle": "— (ours)"},
         "P2": {"cam": "94.9 %", "cart": "95.4 %", "sparse_pen": "≈ 0 (training)", "cam_oracle": "— (ours)"}}
PAPER_EPISODES = {"P1": (4000, 300), "P2": (40_000, 1000)}  # Table II: training, test
PAPER_EVENT = "palm"  # the paper's terminal event; runs of another (push, strict) are summarised apart
EVENT_KEYS = {**KEYS, "r_sparsePen": "sparse"}  # the other events' summary names (the push experiment's schema)
PAPER_SETTING = "paper_setting"  # summary.json's key of a second grid's runs: DDPG at the paper's budgets

def machine_info() -> dict:
    """The machine a run ran on (for the results table): CPU, cores, GPU, versions."""
    cpu = platform.processor() or ""
    try:
        cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                    if line.startswith("model name")), cpu)
    except OSError:
        pass
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    return {"platform": platform.platform(), "cpu": cpu, "cores": os.cpu_count(), "gpu": gpu,
            "python": platform.python_version(), "torch": torch.__version__}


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


def _event(res: dict) -> str:
    return res.get("touch_event", PAPER_EVENT)


def _of_event(runs: Sequence[dict], event: str = PAPER_EVENT) -> list[dict]:
    return [r for r in runs if _event(r["results"]) == event]


def _reward_key(res: dict) -> str:
    return (KEYS if _event(res) == PAPER_EVENT else EVENT_KEYS).get(res["reward"], res["reward"])


def _algorithm(res: dict) -> str:
    return res.get("algorithm", "ddpg")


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
    if not built:
        return None
    # stage 2 may have trained beside stage 1: the chain's own clock counts the overlap once
    return summary.get("stages_wall_s") or sum(w for w in built if w is not None)


def summarise(runs: Sequence[dict]) -> dict:
    """{protocol: {reward key: per-seed lists}}: the shape of results/summary.json; the runs of another
    terminal event under {event: {protocol: {reward key: ...}}}."""
    out: dict[str, Any] = _summarise_event(_of_event(runs))
    for event in sorted({_event(r["results"]) for r in runs} - {PAPER_EVENT}):
        out[event] = _summarise_event(_of_event(runs, event))
    return out


def _grouped(runs: Sequence[dict]) -> dict[tuple[str, str], list[dict]]:
    """The runs by (protocol, reward key). A reward's runs in one protocol share its key ("cam") whatever
    their algorithm (a budget may pick TD3 for P2); only where the same reward and protocol come under two
    algorithms do the others than DDPG get keys of their own ("cam_td3"): different learners never average."""
    algorithms: dict[tuple[str, str], set[str]] = {}
    for run in runs:
        res = run["results"]
        algorithms.setdefault((res["protocol"], _reward_key(res)), set()).add(_algorithm(res))
    groups: dict[tuple[str, str], list[dict]] = {}
    for run in runs:
        res = run["results"]
        protocol, key, algorithm = res["protocol"], _reward_key(res), _algorithm(res)
        if len(algorithms[protocol, key]) > 1 and algorithm != "ddpg":
            key = f"{key}_{algorithm}"
        groups.setdefault((protocol, key), []).append(run)
    return groups


def _summarise_event(runs: Sequence[dict]) -> dict:
    out: dict[str, dict[str, dict]] = {}
    groups = _grouped(runs)
    for (protocol, key), members in sorted(groups.items()):
        members.sort(key=lambda r: r["results"]["seed"])
        entry: dict[str, Any] = {"reward": members[0]["results"]["reward"],
                                 "algorithm": _algorithm(members[0]["results"]),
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
    """A table's reward cell: `r_cam`, or `r_cam` (td3) for the runs kept apart under their algorithm (key cam_td3)."""
    base, _, algorithm = key.rpartition("_")
    if key not in rewards and base in rewards and algorithm in ALGORITHMS:
        return f"`{rewards[base]}` ({algorithm})"
    return f"`{rewards.get(key, key)}`"


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.1f} %"


def success_cell(entry: dict | None, field: str = "test_success") -> tuple[str, str]:
    """A summary entry's per-seed ``field`` (the best policy's test success, or ``test_success_last``) as
    table cells: "mean ± sd %" and the per-seed percentages."""
    if not entry:
        return "not run", ""
    xs = entry[field]
    m, s = _mean(xs), _std(xs)
    mean = "—" if m is None else f"{100 * m:.1f} ± {100 * (s or 0):.1f} %"
    seeds = ", ".join(f"{100 * x:.0f}" if x is not None else "—" for x in xs)
    return mean, seeds


def _episodes_cell(entry: dict) -> str:
    """An entry's training episodes: one count, or the range over its seeds."""
    eps = entry["episodes"]
    return f"{min(eps)}–{max(eps)}" if isinstance(eps, list) else str(eps)


def _per_1000_episodes(entry: dict) -> float | None:
    """Mean stage-3 wall seconds per 1000 training episodes over an entry's seeds."""
    return _mean([w / n * 1000 for w, n in zip(entry["wall_s"], entry["train_episodes"]) if w and n])


def _minutes(xs: Sequence[float | None]) -> str:
    xs = [x for x in xs if x is not None]
    return "—" if not xs else f"{sum(xs) / len(xs) / 60:.1f} min"


def git_commit(where: str | Path | None = None) -> str:
    """The short commit of the checkout holding ``where`` (default: this package), ``-dirty`` when its tracked
    files differ from that commit (the run is then not that commit's)."""
    here = Path(where) if where is not None else Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10)
        commit = out.stdout.strip()
        if not commit:
            return "unknown"
        changed = subprocess.run(["git", "diff", "--quiet", "HEAD", "--"], cwd=here, capture_output=True, timeout=10)
        return commit + ("-dirty" if changed.returncode == 1 else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _event_lines(summary: dict) -> list[str]:
    """The other terminal events' tables: per reward and protocol, the best and last policy per seed."""
    lines: list[str] = []
    rewards = {v: k for k, v in EVENT_KEYS.items()}
    for event in (e for e in summary if e in TOUCH_EVENTS and e != PAPER_EVENT):
        lines += ["", f"## Another terminal event: `touch_event={event}`", "",
                  "The same rewards with another event ending the episode and earning r_sparse (the shaping "
                  "unchanged); each run's settings and stages are in its summary.json.", "",
                  "| reward | protocol | algorithm | best policy (mean) | per seed (%) | last policy per seed (%) | "
                  "perturbed, best (mean) | training episodes |", "|---|---|---|---|---|---|---|---|"]
        for protocol, entries in summary[event].items():
            for key, e in entries.items():
                mean, seeds = success_cell(e)
                last = success_cell(e, "test_success_last")[1]
                perturbed = _pct(_mean(e.get("test_success_perturbed", []))) if protocol == "P1" else "—"
                lines.append(f"| {_label(key, rewards)} | {protocol} | {e['algorithm']} | {mean} | {seeds} | {last} | {perturbed} | "
                             f"{_episodes_cell(e)} |")
    return lines


def _q_fix_line(runs) -> list[str]:
    """Each seed's q_fix error (r_cam's runs at the fixed ball), and the policy's own where a servo polished it."""
    by_seed: dict[int, dict] = {}
    for r in runs:
        config, fix = r["summary"].get("config", {}), r["summary"].get("stages", {}).get("q_fix", {})
        if config.get("reward") == "r_cam" and "error_deg" in fix:
            by_seed.setdefault(config["seed"], {"fix": fix, "servo": config.get("q_fix_servo", 0)})
    if not by_seed:
        return []
    seeds = sorted(by_seed)
    errors = ", ".join(f"{by_seed[k]['fix']['error_deg']:.2f}" for k in seeds)
    line = f"q_fix (stage 1's gaze at the ball), seeds {', '.join(map(str, seeds))}: {errors}° off the analytic fixation"
    servos = {by_seed[k]["servo"] for k in seeds}
    if all("policy" in by_seed[k]["fix"] for k in seeds) and len(servos) == 1:
        policy = ", ".join(f"{by_seed[k]['fix']['policy']['error_deg']:.2f}" for k in seeds)
        line += f", after {servos.pop()} detector-servo iterations (`q_fix_servo`; the policy's own gaze: {policy}°)"
    return ["", line + "."]


def _paper_setting_lines(summary: dict) -> list[str]:
    """The second grid's rows (the paper's own setting) beside this grid's, per protocol and reward."""
    if PAPER_SETTING not in summary:
        return []
    rewards = {v: k for k, v in KEYS.items()}
    lines = ["", "## The paper's setting beside ours", "",
             "The same rewards trained with the paper's own setting (`summary.json[\"paper_setting\"]`), beside "
             "this grid's rows above.", "",
             "| reward | protocol | setting | training episodes | best policy (mean ± sd) | per seed (%) | "
             "last policy per seed (%) | palm facing | strict touch | stage 3 per 1000 episodes | paper |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for grid, label in ((summary[PAPER_SETTING], "paper setting"), (summary, "ours")):
        for protocol in ("P1", "P2"):
            for key, e in grid.get(protocol, {}).items():
                if key not in summary[PAPER_SETTING].get(protocol, {}):
                    continue
                mean, seeds = success_cell(e)
                last = success_cell(e, "test_success_last")[1]
                per_1000 = _per_1000_episodes(e)
                lines.append(f"| {_label(key, rewards)} | {protocol} | {label} ({e['algorithm']}) | {_episodes_cell(e)} | "
                             f"{mean} | {seeds} | {last} | {_pct(_mean(e['palm_facing_share']))} | "
                             f"{_pct(_mean(e['strict_touch_share']))} | {_minutes([per_1000])} | "
                             f"{PAPER.get(protocol, {}).get(key, '—')} |")
    return lines


def write_readme(path: Path, summary: dict, runs: Sequence[dict], *, name: str, command: str,
                 multiruns: Sequence[str], out_dir: str, curves: Sequence[str], videos: Sequence[str]) -> None:
    tables = [p for p in summary if p not in (*TOUCH_EVENTS, PAPER_SETTING)]  # the paper's event, by protocol
    protocols = [p for p in ("P1", "P2") if p in tables] + [p for p in tables if p not in ("P1", "P2")]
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
            mean, seeds = success_cell(summary[p].get(key))
            row += [mean, seeds, PAPER.get(p, {}).get(key, "—")]
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "The last policy's test (the policy at the end of training), per seed:", "",
              "| reward | " + " | ".join(f"{p} last policy (mean ± sd) | {p} per seed (%)" for p in protocols) + " |",
              "|---|" + "---|---|" * len(protocols)]
    for key in keys:
        row = [_label(key, rewards)]
        for p in protocols:
            e = summary[p].get(key)
            row += list(success_cell(e, "test_success_last"))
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
    lines += _paper_setting_lines(summary)
    lines += _event_lines(summary)
    lines += ["", "## Budgets", "",
              "| protocol | algorithm (ours) | paper | training episodes (ours) | paper | test episodes (ours) | paper |",
              "|---|---|---|---|---|---|---|"]
    for p in protocols:
        eps = sorted({e for entry in summary[p].values() for e in (entry["train_episodes"] or []) if e is not None})
        tests = sorted({entry["test_episodes"] for entry in summary[p].values()})
        algorithms = sorted({entry["algorithm"] for entry in summary[p].values()})
        paper = PAPER_EPISODES.get(p, ("—", "—"))
        lines.append(f"| {p} | {', '.join(algorithms)} | ddpg | {', '.join(map(str, eps))} | {paper[0]} | "
                     f"{', '.join(map(str, tests))} | {paper[1]} |")
    # the table's runs (another event's runs beside them may have read other stages), its r_cam first
    table_runs = _of_event(runs) or runs
    cfg = next((r["summary"].get("config") for r in table_runs if r["summary"].get("config", {}).get("reward") == "r_cam"),
               None) or next((r["summary"].get("config") for r in table_runs if r["summary"].get("config")), None)
    if cfg and "stage0" in cfg:
        lines += ["", f"Stages 0-2 (r_cam only, trained once per seed): stage 0 {cfg['stage0']['num_images']} "
                      f"renders, {cfg['stage0']['epochs']} epoch(s), {cfg['image_size']}×{cfg['image_size']} images; "
                      f"stages 1 and 2 {cfg['stage1']['total_frames']} and {cfg['stage2']['total_frames']} env steps "
                      "(the paper: 200 000 iterations on a GPU)."]
        lines += _q_fix_line(table_runs)
    lines += ["", "## Wall times, and the paper's budget projected from them", "",
              "| protocol | reward, algorithm | stage 3 (mean over seeds) | per 1000 training episodes | at the paper's "
              "episodes (linear) | stages 0-2 (per seed, in the run that built them) | seeds |",
              "|---|---|---|---|---|---|---|"]
    grid_s = 0.0
    for p in protocols:
        paper_episodes = PAPER_EPISODES.get(p, (None,))[0]
        for key, e in summary[p].items():
            per_1000 = _per_1000_episodes(e)
            projected = per_1000 * paper_episodes / 1000 if per_1000 is not None and paper_episodes else None
            if projected is not None and key in KEYS.values():  # the paper's rewards: 3 seeds
                grid_s += projected * (1 if key == "sparse_pen" else 3)  # per reward, r_sparsePen once per protocol
            lines.append(f"| {p} | `{e['reward']}` {e['algorithm']} | {_minutes(e['wall_s'])} | {_minutes([per_1000])} | "
                         f"{_minutes([projected])} | {_minutes(e['stages_wall_s'])} | {', '.join(map(str, e['seeds']))} |")
    stages_s = _mean([w for p in protocols for e in summary[p].values() for w in e["stages_wall_s"]])
    if grid_s:
        grid_s += 3 * (stages_s or 0.0)  # stages 0-2 once per seed
        lines += ["", f"Projected wall time of the paper's grid (the rewards above, each with its algorithm, × "
                      f"{'/'.join(protocols)} × 3 seeds, r_sparsePen once per protocol, stages 0-2 once per seed) on this machine, one run at a time: "
                      f"{grid_s / 3600:.1f} h; on N machines of this kind under the launcher ≈ {grid_s / 3600:.1f} h / N "
                      "(runs are independent once a seed's stages exist). Linear in episodes: a learned policy "
                      "touches within a few steps, so its later episodes are cheaper than the early ones measured "
                      "here, and one that never touches runs every episode to its 100-step limit."]
    machines = []
    for r in runs:
        m = r["summary"].get("machine")
        if m and m not in machines:
            machines.append(m)
    here = machine_info()
    lines += ["", "## Machine", ""]
    for m in machines or [here]:
        lines.append(f"- {m.get('cpu') or 'unknown CPU'}, {m.get('cores')} cores, GPU: {m.get('gpu')}; "
                     f"{m.get('platform')}; Python {m.get('python')}, torch {m.get('torch')}"
                     + ("" if machines else " (the aggregating machine: the runs recorded none)"))
    lines += ["", "## How this was made", "", "```bash", command, "```", "",
              "which ran (each a Hydra multirun; every run of a seed shares the stage cache "
              f"`{out_dir}/seed<k>/stages`):", "", "```bash", *multiruns, "```", "",
              f"Commit {git_commit()}; aggregated {time.strftime('%Y-%m-%d %H:%M %Z')} from {len(runs)} runs under "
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


def _curves_and_videos(runs: Sequence[dict], results_dir: Path, *, prefix: str = "", title: str = "",
                       event: str | None = None) -> tuple[list[str], list[str]]:
    """Per protocol the curves' PNG (``<prefix>curves_<protocol>.png``) and per reward the first seed's test
    video (``videos/<prefix><protocol>_<key>_seed<k>.mp4``) of one grid's runs of one terminal event."""
    by: dict[str, dict[str, list[dict]]] = {}
    for (protocol, key), members in _grouped(runs).items():
        by.setdefault(protocol, {})[key] = members
    curves = plot_grid_curves(by, results_dir, prefix=prefix, title=title, event=event)
    videos = []
    for protocol, by_key in sorted(by.items()):
        for key, members in by_key.items():
            recorded = [r for r in members if (Path(r["dir"]) / "test_video.mp4").is_file()]
            if recorded:  # the first seed's video, of the runs that recorded one
                first = min(recorded, key=lambda r: r["results"]["seed"])
                video = Path(first["dir"]) / "test_video.mp4"
                dst = results_dir / "videos" / f"{prefix}{protocol}_{key}_seed{first['results']['seed']}.mp4"
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(video, dst)
                videos.append(str(dst))
    return curves, videos


def aggregate(out_dir: str | Path, results_dir: str | Path, *, name: str = "grid", command: str = "",
              multiruns: Sequence[str] = (),
              paper_setting_dir: str | Path | Sequence[str | Path] | None = None) -> dict:
    """Read every stage-3 run under ``out_dir``; write summary.json, README.md, curves and videos to ``results_dir``.

    ``paper_setting_dir``: a second grid's ``out_dir`` (the paper's setting, ``budget=paper``), or several (e.g.
    one per protocol), summarised together under ``summary["paper_setting"]`` and shown beside this grid's rows.
    """
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    runs = load_runs(out_dir)
    if not runs:
        raise FileNotFoundError(f"no stage-3 results.json under {out_dir}: run the grid first (run=true)")
    summary = summarise(runs)
    if paper_setting_dir:
        folders = [paper_setting_dir] if isinstance(paper_setting_dir, (str, Path)) else list(paper_setting_dir)
        paper_runs = []
        for folder in folders:
            found = _of_event(load_runs(folder))
            if not found:
                raise FileNotFoundError(f"paper_setting_dir {folder}: no finished touch run (results.json) "
                                        "under it; give the out_dir of a budget=paper grid, or none")
            paper_runs += found
        summary[PAPER_SETTING] = _summarise_event(paper_runs)
    curves, videos = _curves_and_videos(_of_event(runs), results_dir)
    for event in sorted({_event(r["results"]) for r in runs} - {PAPER_EVENT}):  # another task's own figure, videos
        more = _curves_and_videos(_of_event(runs, event), results_dir, prefix=f"{event}_", event=event)
        curves, videos = curves + more[0], videos + more[1]
    if paper_setting_dir:
        more = _curves_and_videos(paper_runs, results_dir, prefix=f"{PAPER_SETTING}_", title="the paper's setting, ")
        curves, videos = curves + more[0], videos + more[1]
    atomic_write_text(results_dir / "summary.json", json.dumps(_nan_to_none(summary), indent=1, allow_nan=False))
    write_readme(results_dir / "README.md", summary, runs, name=name, command=command or "(aggregation only)",
                 multiruns=multiruns, out_dir=str(out_dir), curves=curves, videos=videos)
    return summary
