"""Learning-curve pictures (PNG). Needs matplotlib (``bash scripts/setup.sh plots``); without it, a note."""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

log = logging.getLogger("stagewise_trl.plots")

__all__ = ["plot_fixation_curve", "plot_touch_curve", "plot_grid_curves"]


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    os.replace(tmp, path)  # atomic, like every artifact
    return path


def plot_fixation_curve(history: Sequence[dict], path: str | Path, title: str) -> Path | None:
    """Noise-free eval fixation error (median px per camera) against frames."""
    plt = _pyplot()
    if plt is None or not history:
        log.info("no learning-curve PNG (%s)", "matplotlib not installed" if plt is None else "no evaluation")
        return None
    frames = [h["frames"] for h in history]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for cam in ("left", "right"):
        ax.plot(frames, [h[f"final_median_px_{cam}"] for h in history], marker="o", label=f"median, {cam}")
        ax.plot(frames, [h[f"final_p90_px_{cam}"] for h in history], ls="--", label=f"p90, {cam}")
    ax.set_xlabel("frames")
    ax.set_ylabel("final fixation error (px)")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    out = _save(fig, path)
    plt.close(fig)
    return out


def plot_touch_curve(results: dict, path: str | Path) -> Path | None:
    """The paper's Fig. 4/5 curve: training touching frequency over episodes, eval success, random rate."""
    plt = _pyplot()
    curve = results.get("train_curve") or []
    if plt is None or not curve:
        log.info("no touch-curve PNG (%s)", "matplotlib not installed" if plt is None else "no episode")
        return None
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(range(1, len(curve) + 1), curve, label="training touching frequency (sliding window)")
    history = results.get("eval_history") or []
    if history:
        per_episode = results["train_episodes"] / max(results["frames"], 1)  # histories without an episode count
        ax.plot([h.get("episodes", h["frames"] * per_episode) for h in history], [h["success_rate"] for h in history], "o",
                ms=3, label="noise-free evaluation")
    ax.axhline(results["random_policy_touch_rate"], color="grey", ls=":", label="random policy")
    ax.set_xlabel("episodes")
    ax.set_ylabel("touching frequency")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"{results['reward']} / {results['protocol']} / seed {results['seed']}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    out = _save(fig, path)
    plt.close(fig)
    return out


def plot_grid_curves(summary_runs: dict[str, dict[str, list[dict]]], results_dir: str | Path, *, prefix: str = "",
                     title: str = "", event: str | None = None) -> list[str]:
    """<prefix>curves_<protocol>.png: per reward the mean and min-max over seeds of the training touching
    frequency; ``title`` opens each figure's title (a second grid's name); ``event``: another terminal event's
    runs (the frequency of that event, no paper figure beside it)."""
    plt = _pyplot()
    if plt is None:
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
        randoms = [r for r in randoms if r is not None]
        if randoms:
            rnd = sum(randoms) / len(randoms)
            ax.axhline(rnd, color="grey", ls=":", label=f"random policy ({100 * rnd:.1f} %)")
        ax.set_xlabel("training episodes")
        measure = "touching frequency" if event is None else f"{event} event frequency"
        ax.set_ylabel(f"{measure} (sliding window)")
        ax.set_ylim(-0.02, 1.02)
        paper = f" (paper Fig. {4 if protocol == 'P1' else 5})" if event is None else ""
        ax.set_title(f"{title}{protocol}: {measure} during training{paper}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
        written.append(str(_save(fig, Path(results_dir) / f"{prefix}curves_{protocol}.png")))
        plt.close(fig)
    return written
