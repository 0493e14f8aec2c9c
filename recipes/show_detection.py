"""Pictures of what the detectors see: image, error map, KDE, detected vs true point.

One PNG per case under ``out_dir``:

* ``object.png``: stage-1 scenes; error = |I - AE(I)|, ``AnomalyDetector``;
* ``hand.png``: stage-2 scenes; error = |I_before - I_after|, ``DifferenceDetector``;
* ``object_free.png``: scenes without object: what the detector reports when nothing is there.

Each row is one camera view: the image with the detected point (red +) and the simulator's true
projection (green o, when visible), the error map as the KDE sees it, and the KDE with both
points; the row title gives the pixel error and the detector's confidence. The first rows are
the first visible views drawn, then the worst visible ones, then hidden/out-of-view ones.

    .venv/bin/python recipes/show_detection.py autoencoder=artifacts/autoencoder_64.pt scenes=40
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

import stagewise_trl  # noqa: E402,F401  (MUJOCO_GL default before mujoco loads)
from stagewise_trl.config import param, require  # noqa: E402
from stagewise_trl.hydra_config import recipe  # noqa: E402
from stagewise_trl.models import load_autoencoder  # noqa: E402
from stagewise_trl.tasks import make_env  # noqa: E402
from stagewise_trl.transforms import AnomalyDetector, DifferenceDetector, kde_density  # noqa: E402

CAMERAS = ("left", "right")


@dataclasses.dataclass
class ShowDetectionConfig:
    """Pictures of the detectors at work on fresh scenes (stage 1, stage 2, object-free)."""

    autoencoder: str = param("artifacts/autoencoder_64.pt", "stage-0 artifact of the object detector")
    image_size: int = param(64, "camera image size; must be the autoencoder's (our choice: 64)")
    rows: int = param(6, "camera views per picture")
    hidden_rows: int = param(2, "extra rows with the target hidden/out of view")
    worst_rows: int = param(2, "extra rows: the visible views with the largest error")
    scenes: int = param(16, "scenes drawn per case (the worst rows come from these)")
    seed: int = param(7, "seed of the scenes")
    out_dir: str = param("outputs/detection", "folder of the PNGs")

    def __post_init__(self) -> None:
        require(self.image_size > 0 and self.rows >= 1 and self.scenes >= 1,
                "image_size, rows and scenes must be >= 1")
        require(self.hidden_rows >= 0 and self.worst_rows >= 0, "hidden_rows and worst_rows must be >= 0")


def visible_views(td, target, want, include_hidden):
    """(scene, camera) pairs to show: visible ones first, then hidden ones if asked."""
    views = []
    for s in range(td.shape[0]):
        for c, cam in enumerate(CAMERAS):
            if target is None or bool(td["privileged", f"{target}_visible_{cam}"][s]) != include_hidden:
                views.append((s, c))
    return views[:want]


def worst_views(td, out, detector, target, want):
    """The ``want`` visible views with the largest pixel error (what goes wrong, and why)."""
    if target is None or want <= 0:
        return []
    scored = []
    for c, cam in enumerate(CAMERAS):
        err = (out[detector.position_keys[c]] - td["privileged", f"{target}_px_{cam}"]).norm(dim=-1)
        vis = td["privileged", f"{target}_visible_{cam}"].squeeze(-1)
        scored += [(float(err[s]), s, c) for s in range(td.shape[0]) if vis[s]]
    return [(s, c) for _, s, c in sorted(scored, reverse=True)[:want]]


def figure(td, out, detector, target, views, title, path):
    maps = detector.filtered_error_maps(td)                        # (N, cams, H, W), as the KDE sees it
    dens = kde_density(maps, detector.bandwidth)
    fig, axes = plt.subplots(len(views), 3, figsize=(9, 3 * len(views)), squeeze=False)
    for row, (s, c) in enumerate(views):
        cam = CAMERAS[c]
        img = td[detector.camera_inputs[c][0]][s].numpy()
        det = out[detector.position_keys[c]][s]
        conf = float(out[detector.confidence_keys[c]][s])
        true, vis = None, False
        if target is not None:
            true = td["privileged", f"{target}_px_{cam}"][s]
            vis = bool(td["privileged", f"{target}_visible_{cam}"][s])
        label = f"{cam}: conf {conf:.2f}"
        if vis:
            label += f", error {float((det - true).norm()):.2f} px"
        elif target is not None:
            label += ", target hidden/out of view"
        panels = [(img, "image"), (maps[s, c].numpy(), "error map"), (dens[s, c].numpy(), "KDE")]
        for col, (data, name) in enumerate(panels):
            ax = axes[row, col]
            ax.imshow(data, cmap=None if col == 0 else "magma", interpolation="nearest")
            ax.plot(det[0], det[1], "+", color="red", ms=12, mew=2, label="detected")
            if vis:
                ax.plot(true[0], true[1], "o", mfc="none", mec="lime", ms=10, mew=1.5, label="true")
            # each panel has its own colour scale: say how large its values are
            ax.set_title(f"{name} | {label}" if col == 0 else f"{name} (max {data.max():.2f})", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
        if row == 0:
            axes[0, 0].legend(loc="lower left", fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    print(f"wrote {path}")


def main(args: ShowDetectionConfig) -> None:
    torch.set_num_threads(1)
    out = Path(args.out_dir)
    ae = load_autoencoder(args.autoencoder, image_size=args.image_size)
    n = max(args.scenes, args.rows)

    cases = [("object_fixation", {}, "object", AnomalyDetector(ae), "object.png",
              "stage 1: object as the autoencoder's anomaly"),
             ("hand_fixation", {}, "hand", DifferenceDetector(), "hand.png",
              "stage 2: hand from the finger-move difference"),
             ("object_fixation", {"with_object": False}, None, AnomalyDetector(ae), "object_free.png",
              "no object in the scene: the detector should be unsure")]
    for stage, opts, target, det, name, title in cases:
        env = make_env(stage, num_envs=n, image_size=args.image_size, seed=args.seed, **opts)
        td = env.reset()
        env.close()
        detected = det(td.clone())
        views = visible_views(td, target, args.rows, include_hidden=False)
        views += [v for v in worst_views(td, detected, det, target, args.worst_rows) if v not in views]
        if target is not None and args.hidden_rows:
            views += visible_views(td, target, args.hidden_rows, include_hidden=True)
        figure(td, detected, det, target, views, title, out / name)


cli = recipe("show_detection", ShowDetectionConfig, run_dir="${out_dir}", description=__doc__)(main)

if __name__ == "__main__":
    cli()
