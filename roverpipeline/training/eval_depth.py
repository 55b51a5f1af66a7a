"""Scoring the depth stage against a synthetic drop's true range maps.

Every map of a `depth` artifact (the fusion, stereo, a monocular source aligned to metric,
and the monocular source's raw output fitted to the truth itself: how good it could be
with a perfect alignment) is scored in the 1-10 m band and per band, over all frames
together: AbsRel, RMSE, delta < 1.25 and completeness.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from roverpipeline.schemas import ArtifactRef
from roverpipeline.storage import ArtifactStore
from roverpipeline.tasks.readers import read_map
from rovervision.depth.metrics import BANDS_M, MAIN_BAND_M, depth_scores, scale_shift_invariant

_STEREO, _FUSED = "stereo", "fused"


def truth_range(truth: Path, product_id: str) -> np.ndarray:
    """A frame's true range along each pixel's ray (NaN where the ray meets nothing)."""
    frame = Path(truth) / "frames" / f"{product_id}.npz"
    if not frame.is_file():
        raise FileNotFoundError(f"{frame}: the truth has no frame for {product_id}")
    with np.load(frame, allow_pickle=False) as arrays:
        return arrays["range"]


def _pooled(pairs: list[tuple[np.ndarray, np.ndarray]], band: tuple[float, float]) -> dict:
    """Scores over the pixels of all frames together."""
    predicted = np.concatenate([p.ravel() for p, _ in pairs]) if pairs else np.empty(0)
    truth = np.concatenate([t.ravel() for _, t in pairs]) if pairs else np.empty(0)
    return depth_scores(predicted, truth, band)


def evaluate(
    store: ArtifactStore, depth: ArtifactRef, truth: Path, error_maps: Path | None = None
) -> dict:
    """The depth artifact's scores against the truth folder; error maps as PNG if asked."""
    frames: dict[str, dict[str, list]] = {}
    n_frames = set()
    for row in store.read_table(depth).to_pylist():
        true = truth_range(truth, row["product_id"])
        n_frames.add(row["product_id"])
        maps = {row["map"]: read_map(row)}
        if row["relative"] is not None:  # the monocular source, before any alignment
            relative = read_map(row, "relative")
            maps[f"{row['map']}_raw"] = scale_shift_invariant(relative, true, MAIN_BAND_M)
        for name, predicted in maps.items():
            frames.setdefault(name, []).append((predicted, true))
            if error_maps is not None:
                _write_error_map(error_maps / f"{row['product_id']}-{name}.png", predicted, true)
    per_map = {
        name: {
            "main": _pooled(pairs, MAIN_BAND_M),
            "bands": [{"band_m": list(b), **_pooled(pairs, b)} for b in BANDS_M],
        }
        for name, pairs in frames.items()
    }
    return _summary(per_map, len(n_frames))


def _mono_name(per_map: dict) -> str | None:
    names = [n for n in per_map if n not in (_STEREO, _FUSED) and not n.endswith("_raw")]
    return names[0] if names else None


def _summary(per_map: dict, n_frames: int) -> dict:
    """The figures under the keys the issue names, beside every map's full scores."""
    mono = _mono_name(per_map)
    names = {"stereo": _STEREO, "mono": mono, "mono_raw": f"{mono}_raw" if mono else None}
    names["fused"] = _FUSED

    def figure(name: str | None, what: str, scores: str = "main", band: int | None = None):
        if name is None or name not in per_map:
            return None
        entry = per_map[name][scores] if band is None else per_map[name]["bands"][band]
        value = entry[what]
        return None if math.isnan(value) else value  # NaN: no pixel in the band

    summary = {f"{short}_abs_rel": figure(name, "abs_rel") for short, name in names.items()}
    summary["fused_completeness"] = figure(_FUSED, "completeness")
    summary["mono_source"] = mono
    summary["n_frames"] = n_frames
    summary["bands"] = [
        {
            "band_m": list(band),
            **{f"{short}_abs_rel": figure(n, "abs_rel", band=i) for short, n in names.items()},
            "fused_completeness": figure(_FUSED, "completeness", band=i),
            "stereo_completeness": figure(_STEREO, "completeness", band=i),
        }
        for i, band in enumerate(BANDS_M)
    ]
    summary["maps"] = per_map
    return summary


def _write_error_map(path: Path, predicted: np.ndarray, truth: np.ndarray) -> None:
    """Relative error as colour (0 to 10 %, turbo), black where either map has no range."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        error = np.abs(predicted - truth) / truth
    shown = np.clip(np.nan_to_num(error, nan=0.0) / 0.10 * 255, 0, 255).astype(np.uint8)
    colour = cv2.applyColorMap(shown, cv2.COLORMAP_TURBO)
    colour[~np.isfinite(error)] = 0
    if not cv2.imwrite(str(path), colour):
        raise OSError(f"{path}: could not write the error map")


def plot_error_by_range(summary: dict, out: Path) -> Path:
    """AbsRel against range band, one line per map: where each source holds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(6, 4))
    for name, scores in summary["maps"].items():
        bands = [b for b in scores["bands"] if b["n"]]
        centres = [np.sqrt(b["band_m"][0] * b["band_m"][1]) for b in bands]
        axes.plot(centres, [b["abs_rel"] for b in bands], marker="o", label=name)
    axes.set_xscale("log")
    axes.set_xlabel("true range (m), band centre")
    axes.set_ylabel("AbsRel")
    axes.set_title(f"depth error by range, {summary['n_frames']} frames")
    axes.grid(True, which="both", alpha=0.3)
    axes.legend()
    figure.tight_layout()
    figure.savefig(out, dpi=120)
    plt.close(figure)
    return out
