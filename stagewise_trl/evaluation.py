"""Scoring against simulator truths — for evaluation and baselines only.

Everything here reads the envs' ``privileged`` data; nothing of the weakly supervised pipeline
does.
"""

from __future__ import annotations

import time

import torch
from tensordict import TensorDictBase

from stagewise_trl.tasks.scene import CAMERAS
from stagewise_trl.transforms import DifferenceDetector


def score_detector(detector, data: TensorDictBase, target: str, min_confidence: float = 0.5) -> dict:
    """Pixel error of ``detector`` on a flat batch of observations against ``privileged/<target>_px_*``.

    Error statistics are over the camera views where the target is visible (low-confidence ones
    included); hidden or out-of-view views are counted apart, with how often they were called sure.
    """
    t0 = time.perf_counter()
    out = detector(data.clone())
    dt = time.perf_counter() - t0
    errs, vis_all, conf_all = [], [], []
    for i, c in enumerate(CAMERAS):
        errs.append((out[detector.position_keys[i]] - data["privileged", f"{target}_px_{c}"]).norm(dim=-1))
        vis_all.append(data["privileged", f"{target}_visible_{c}"].squeeze(-1))
        conf_all.append(out[detector.confidence_keys[i]].squeeze(-1))
    err, vis, conf = torch.cat(errs), torch.cat(vis_all), torch.cat(conf_all)
    e = err[vis]
    sure = conf >= min_confidence
    return {
        "scenes": data.shape[0], "views": err.numel(), "visible_views": int(vis.sum()),
        "hidden_views": int((~vis).sum()),
        "median": float(e.median()) if e.numel() else float("nan"),
        "p90": float(e.quantile(0.9)) if e.numel() else float("nan"),
        "within_2px": float((e <= 2).float().mean()) if e.numel() else float("nan"),
        "visible_unsure": float((~sure[vis]).float().mean()) if vis.any() else float("nan"),
        "visible_sure_median": float(err[vis & sure].median()) if (vis & sure).any() else float("nan"),
        "hidden_sure": float(sure[~vis].float().mean()) if (~vis).any() else float("nan"),
        "images": 2 * data.shape[0] * (2 if isinstance(detector, DifferenceDetector) else 1), "seconds": dt,
    }
