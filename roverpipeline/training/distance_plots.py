"""The distance evaluation's figures: true against predicted distance (the paper's figure 8)
and the error against distance per method, as PNG files."""

from __future__ import annotations

from itertools import pairwise
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt
import numpy as np

NAMES = {"paper": "paper network", "physics": "physics-informed network"}
EDGES_M = np.array([0.5, 1, 1.5, 2, 3, 5, 7.5, 10, 15, 20])  # bins of the error plot


def _ranges(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    return np.linalg.norm(points - origin, axis=1)


def plot_true_vs_predicted(arrays: dict, out: Path) -> Path | None:
    """Distance by CAHV (the labels) against each network's, with the identity line; None,
    and no file, where no keypoint has both distances finite."""
    reference = _ranges(arrays["cahv"], arrays["origin"])
    predicted = {
        name: _ranges(arrays[name], arrays["origin"])
        for name in ("paper", "physics")
        if name in arrays
    }
    finite = np.isfinite(reference)
    if not any((finite & np.isfinite(ranges)).any() for ranges in predicted.values()):
        return None
    figure, axes = plt.subplots(figsize=(6, 6), dpi=120)
    for name, ranges in predicted.items():
        axes.scatter(reference, ranges, s=2, alpha=0.4, label=NAMES[name])
    top = float(reference[finite].max())
    axes.plot([0, top], [0, top], color="black", linewidth=0.8, label="identity")
    axes.set_xlabel("distance by CAHV triangulation (m)")
    axes.set_ylabel("distance by the network (m)")
    axes.set_title("held-out keypoints: true against predicted distance")
    axes.legend(markerscale=4)
    figure.tight_layout()
    path = out / "true_vs_predicted.png"
    figure.savefig(path)
    plt.close(figure)
    return path


def _binned_medians(found: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Median absolute error (cm) in each bin of EDGES_M; NaN in a bin of under 5 points."""
    medians = []
    for lo, hi in pairwise(EDGES_M):
        inside = np.isfinite(reference) & (reference >= lo) & (reference < hi)
        errors = np.abs(found - reference)[inside] * 100
        medians.append(np.median(errors) if errors.size >= 5 else np.nan)
    return np.array(medians)


def plot_error_by_distance(arrays: dict, out: Path) -> Path | None:
    """Median absolute distance error in distance bins, per method and reference; None, and
    no file, where no bin holds enough finite errors for a median."""
    origin = arrays["origin"]
    cahv, truth = _ranges(arrays["cahv"], origin), _ranges(arrays["truth"], origin)
    curves = {"CAHV vs truth": (cahv, truth)}
    for name in ("paper", "physics"):
        if name in arrays:
            predicted = _ranges(arrays[name], origin)
            curves[f"{NAMES[name]} vs CAHV"] = (predicted, cahv)
            curves[f"{NAMES[name]} vs truth"] = (predicted, truth)
    medians = {label: _binned_medians(*pair) for label, pair in curves.items()}
    if not any(np.isfinite(values).any() for values in medians.values()):
        return None
    centres = np.sqrt(EDGES_M[:-1] * EDGES_M[1:])
    figure, axes = plt.subplots(figsize=(7, 5), dpi=120)
    for label, values in medians.items():
        axes.plot(centres, np.maximum(values, 1e-6), marker="o", label=label)
    axes.set_xscale("log")
    axes.set_yscale("log")
    axes.set_xlabel("distance (m)")
    axes.set_ylabel("median absolute distance error (cm)")
    axes.set_title("error against distance, held-out keypoints")
    axes.grid(True, which="both", alpha=0.3)
    axes.legend(fontsize=8)
    figure.tight_layout()
    path = out / "error_by_distance.png"
    figure.savefig(path)
    plt.close(figure)
    return path
