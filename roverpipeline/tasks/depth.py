"""Stage depth: a dense range map of every pair's left frame, from stereo and, where a
monocular model is given, its map aligned to metric and fused with the stereo one.

Reads the pairs (for each pair's own camera models), the enhanced images pair by pair and
the matched keypoints (CAHV-triangulated: metric anchors for the monocular alignment beside
the confident stereo pixels), and writes one `depth` artifact, chunk by chunk of pairs: per
frame the fused map and the map of each source. The monocular model enters the key by its
sha256, not its path.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import pyarrow as pa

from roverpipeline.schemas import DEPTH, ArtifactRef, artifact_key
from roverpipeline.storage import IMAGE_PARTITIONS, ArtifactStore
from roverpipeline.tasks._stage import Inputs, Progress, Stage, StageResult
from roverpipeline.tasks.in_flight import InFlight
from roverpipeline.tasks.readers import decode_image, model_sha256, pair_rigs, pairs_of
from rovervision.camera import StereoRig
from rovervision.camera.triangulate import triangulate
from rovervision.depth import RangeMap
from rovervision.depth.align import (
    AlignConfig,
    Alignment,
    align,
    anchors_from_points,
    anchors_from_ranges,
)
from rovervision.depth.fuse import RangeFusionConfig, fuse, sure_stereo
from rovervision.depth.maps import DEPTH_ANYTHING, MONO, SOURCE_NAMES
from rovervision.depth.stereo import StereoConfig, StereoDepth

STAGE = "depth"
# 2: the monocular map corrected by the stereo pixels around it; 3: aligned views that cover
# any subframe, sub-pixel disparity by least squares with its own error; 4: the full-size
# matching on the bands of rows of far ground alone, the stereo map's specks dropped
STAGE_VERSION = 4
INPUTS = ("pairs", "enhanced", "matches")
METHODS = ("fused", "stereo", "mono")
MONO_SOURCES = ("depth-anything", "mono")
SOURCE_CODES = {"depth-anything": DEPTH_ANYTHING, "mono": MONO}  # each source's `source` code
MAP_LAYERS = ("range_m", "error_m", "source", "relative")  # a depth row's binary layers


@dataclass(frozen=True)
class DepthConfig:
    """What makes the maps (all in the key but the weights' path and the threads)."""

    method: str = "fused"  # fused, stereo, or mono (the monocular map alone, aligned)
    mono: str | None = None  # the monocular source: None, "depth-anything" or "mono"
    # its weights: depth-anything an ONNX file of training/export_depth_anything.py (needed;
    # a weights folder is refused); mono an ONNX file of training/train_mono.py (None: the
    # shipped models/depth-mono.onnx)
    mono_weights: str | None = None
    stereo: StereoConfig = field(default_factory=StereoConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    fuse: RangeFusionConfig = field(default_factory=RangeFusionConfig)
    threads: int = 2
    # rows are written once they hold this many bytes of maps: one real frame's maps are a
    # few tens of MB, so a count of pairs would let a chunk's memory grow with the frames' size
    chunk_mb: int = 48

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown depth method {self.method!r} (known: {', '.join(METHODS)})")
        if self.mono is not None and self.mono not in MONO_SOURCES:
            known = ", ".join(MONO_SOURCES)
            raise ValueError(f"unknown monocular source {self.mono!r} (known: {known})")
        if self.method == "mono" and self.mono is None:
            raise ValueError("the mono method needs a monocular source (--mono)")
        if self.mono == "depth-anything":
            from rovervision.depth.depth_anything import EXPORT_COMMAND, onnx_file

            if not self.mono_weights:
                raise ValueError(
                    f"the {self.mono} source needs its ONNX file (--mono-weights), made from a "
                    f"weights folder by {EXPORT_COMMAND}"
                )
            onnx_file(self.mono_weights)  # a folder: how to convert it, before anything runs

    def key_params(self, mono_sha256: str | None) -> dict:
        params = asdict(self)
        del params["mono_weights"], params["threads"]
        return {**params, "mono_sha256": mono_sha256}


def _mono_model(conf: DepthConfig):
    """The monocular model named by `conf` (None when there is none), loaded."""
    if conf.mono is None:
        return None
    if conf.mono == "mono":
        from rovervision.depth.mono_net import MonoNet

        return MonoNet(conf.mono_weights, threads=conf.threads)
    from rovervision.depth.depth_anything import DepthAnything

    return DepthAnything(conf.mono_weights, threads=conf.threads)


def _mono_sha256(conf: DepthConfig) -> str | None:
    """The monocular model's identity: its ONNX file's sha256, hashed without opening the
    model, since the cache key is asked for before every task run."""
    if conf.mono is None:
        return None
    if conf.mono_weights:
        return model_sha256(conf.mono_weights)
    from rovervision.depth.mono_net import shipped_path

    return model_sha256(shipped_path())


def key(conf: DepthConfig, inputs: Inputs, store: ArtifactStore) -> str:
    """The depth artifact key: the config, the monocular model's bytes and the inputs."""
    params = conf.key_params(_mono_sha256(conf))
    return artifact_key(STAGE, STAGE_VERSION, params, [inputs[name].key for name in INPUTS])


def _result(depth: ArtifactRef, *, reused: bool, crashed: int = 0) -> StageResult:
    counts = {"depth_maps": depth.rows}
    if crashed:
        counts["pairs_native_crash"] = crashed
    return StageResult({"depth": depth}, counts, reused)


_KEYPOINT_COLUMNS = ("x_left", "y_left", "x_right", "y_right")
_NO_MATCHES = np.empty((0, 4))


def _matched_pixels(store: ArtifactStore, matches: ArtifactRef) -> dict[str, np.ndarray]:
    """pair_id -> its matched keypoints' (x_left, y_left, x_right, y_right) rows (N, 4): the
    columns the anchors need, as arrays (a drop's rows as dicts would grow with its pairs)."""
    table = store.read_table(matches, columns=["pair_id", *_KEYPOINT_COLUMNS])
    if not table.num_rows:
        return {}
    pixels = np.column_stack([table[name].to_numpy() for name in _KEYPOINT_COLUMNS]).astype(float)
    ids = table["pair_id"].to_numpy(zero_copy_only=False)
    order = np.argsort(ids, kind="stable")
    names, starts = np.unique(ids[order], return_index=True)
    return dict(zip(names.tolist(), np.split(pixels[order], starts[1:]), strict=True))


def _keypoint_anchors(pixels: np.ndarray, rig: StereoRig) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) of the left image and CAHV ranges (N,) of a pair's matched keypoints
    (`pixels`: (N, 4) left x, y and right x, y)."""
    if not len(pixels):
        return np.empty((0, 2)), np.empty(0)
    left, right = pixels[:, :2], pixels[:, 2:]
    points, _ = triangulate(rig.left, rig.right, left, right)
    ranges = np.linalg.norm(points - rig.left.center, axis=1)
    keep = np.isfinite(ranges)
    return left[keep], ranges[keep]


def _row(
    carried: dict, name: str, depth: RangeMap, relative=None, fit: Alignment | None = None
) -> dict:
    height, width = depth.range_m.shape
    row = {
        **carried,
        "map": name,
        "width": width,
        "height": height,
        "range_m": depth.range_m.astype("<f4").tobytes(),
        "error_m": depth.error_m.astype("<f4").tobytes(),
        "source": depth.source.astype(np.uint8).tobytes(),
        "relative": None if relative is None else relative.astype("<f4").tobytes(),
        "valid_share": float(depth.valid.mean()),
    }
    if fit is not None:
        row.update(
            align_ok=fit.ok,
            align_scale=None if np.isnan(fit.scale) else fit.scale,
            align_shift=None if np.isnan(fit.shift) else fit.shift,
            align_points=fit.n_points,
            align_inliers=fit.n_inliers,
            align_residual=None if np.isnan(fit.median_residual) else fit.median_residual,
            align_reason=fit.reason,
        )
    return row


def _frame_rows(conf, pair, rig, stereo, model, keypoints) -> list[dict]:
    left, right = (decode_image(image) for image in pair)
    carried = {
        "pair_id": pair[0]["pair_id"],
        "product_id": pair[0]["product_id"],
        "version": pair[0]["version"],
        "model_sha256": model.sha256 if model else None,
        **{name: pair[0][name] for name in IMAGE_PARTITIONS},
    }
    matched = stereo.matched_map(left, right)
    stereo_map = stereo.without_specks(matched)
    rows = [_row(carried, "stereo", stereo_map)]
    mono_map = None
    if model is not None:
        relative = model.predict(left)
        if model.metric:  # metres of axial depth: aligned all the same, in inverse depth
            with np.errstate(divide="ignore"):
                relative = np.where(relative > 0, 1.0 / relative, np.nan).astype(np.float32)
        # the monocular map is aligned and corrected on every stereo range, specks included:
        # where stereo is sparse its small regions are most of the anchors (`matched_map`)
        sure = sure_stereo(matched, conf.fuse.max_stereo_error)
        stereo_flat, stereo_inverse = anchors_from_ranges(rig.left, matched.range_m, sure)
        key_flat, key_inverse = anchors_from_points(rig.left, *keypoints)
        anchors = (
            np.concatenate([key_flat, stereo_flat]),
            np.concatenate([key_inverse, stereo_inverse]),
        )
        code = SOURCE_CODES[conf.mono]
        mono_map, fit = align(relative, rig.left, anchors, code, left, conf.align)
        rows.append(_row(carried, SOURCE_NAMES[code], mono_map, relative, fit))
    if conf.method == "stereo":
        fused = stereo_map
    elif conf.method == "mono":
        fused = mono_map
    else:
        fused = fuse(stereo_map, mono_map, conf.fuse, anchors=matched)
    rows.insert(0, _row(carried, "fused", fused))
    return rows


def run(
    conf: DepthConfig,
    inputs: Inputs,
    store: ArtifactStore,
    output_key: str,
    progress: Progress | None = None,
) -> StageResult:
    """The range maps of the pairs' left frames; returns at once if made before."""
    pairs, enhanced, matches = (inputs[name] for name in INPUTS)
    if store.exists(STAGE, output_key):
        return _result(store.ref(STAGE, output_key), reused=True)
    params = conf.key_params(_mono_sha256(conf))
    model = _mono_model(conf)
    rigs = pair_rigs(store, pairs)
    matched = _matched_pixels(store, matches)
    # the last rig's grids only: pairs of one rig come together, and a drop of real frames,
    # each with its own models, would otherwise hold every frame's grids to the end
    stereo: StereoDepth | None = None
    total = store.manifest(enhanced).rows // 2
    flight = InFlight(STAGE, output_key, store, "OpenCV or onnxruntime")
    with store.writer(
        STAGE,
        DEPTH,
        stage_version=STAGE_VERSION,
        params=params,
        inputs=[pairs, enhanced, matches],
        partition_by=IMAGE_PARTITIONS,
    ) as out:
        rows: list[dict] = []
        held = done = 0
        for pair in pairs_of(store, enhanced):
            pair_id = pair[0]["pair_id"]
            rig = rigs.get(pair_id)
            if len(pair) == 2 and rig is not None and not flight.crashed(pair_id):
                if stereo is None or stereo.rig != rig:
                    stereo = StereoDepth(rig, conf.stereo)
                keypoints = _keypoint_anchors(matched.get(pair_id, _NO_MATCHES), rig)
                with flight.on(pair_id):
                    made = _frame_rows(conf, pair, rig, stereo, model, keypoints)
                rows += made
                held += sum(len(r[layer] or b"") for r in made for layer in MAP_LAYERS)
            done += 1
            if held >= conf.chunk_mb * 1_000_000:
                out.write(pa.Table.from_pylist(rows, schema=DEPTH.schema))
                rows, held = [], 0
                if progress:
                    progress(done, total)
        out.write(pa.Table.from_pylist(rows, schema=DEPTH.schema))
        flight.write_skipped()
        if progress:
            progress(done, total)
    flight.clear()
    return _result(out.ref, reused=False, crashed=len(flight.skipped))


stage = Stage(STAGE, DepthConfig, INPUTS, run, key)
