"""Learning-curve pictures (PNG). Needs matplotlib (``bash scripts/setup.sh plots``); without it, a note."""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

log = logging.getLogger("stagewise_trl.plots")

__all__ = ["plot_fixation_curve"]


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
