"""Every reader of the pipeline's artifacts, in one place: the enhanced images pair by pair
(one stored chunk in memory at a time), each pair's rig, the detections per image, the range
maps, the poses, the site clouds, the terrain grids, the training sets' rigs and a synthetic
truth's digest. Stages, reports, training, benchmarks and the CLI read through here, so no
stage module imports another."""

from __future__ import annotations

import functools
import hashlib
import json
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa

from roverpipeline.schemas import ArtifactRef
from roverpipeline.storage import ArtifactStore
from rovervision.camera import StereoRig, parse_model
from rovervision.camera.models import CameraModel
from rovervision.depth import RangeMap
from rovervision.detect import Detection
from rovervision.fuse import SiteCloud, cloud_from_ply_bytes
from rovervision.onnx_session import file_sha256
from rovervision.place import FramePose
from rovervision.terrain import Dem, HazardMaps

ENHANCE = "enhance"  # the enhance stage's artifacts
LABELS = "training_labels"  # the training-set stage's per-pair label artifacts
# the layers of a terrain artifact, one row each
DEM_LAYERS = ("height", "height_sigma", "count", "spread", "ortho", "filled")
HAZARD_LAYERS = ("slope_deg", "step_m", "roughness_m", "traversability", "reasons")
BAND_LAYERS = ("slope_band_deg", "step_band_m", "roughness_band_m")
ADDED_LAYERS = ("height_sigma", *BAND_LAYERS)  # terrain stage 2's: version 1 artifacts lack them
# what grouping rows into pairs and decode_image take from an enhanced row
IMAGE_COLUMNS = ("pair_id", "side", "product_id", "width", "height", "bit_depth", "pixels")
_SAMPLES = {8: np.dtype(np.uint8), 16: np.dtype("<u2")}  # the stored samples, by bit depth


def _binary_views(column: pa.ChunkedArray) -> list[np.ndarray | None]:
    """Each value of a binary column as a uint8 view of the column's own buffer (no copy)."""
    views: list[np.ndarray | None] = []
    for chunk in column.chunks:
        _, offsets, data = chunk.buffers()
        bounds = np.frombuffer(offsets, np.int32)[chunk.offset : chunk.offset + len(chunk) + 1]
        flat = np.frombuffer(data, np.uint8) if data is not None else np.zeros(0, np.uint8)
        flat.flags.writeable = False  # the table's memory, which others may be reading
        valid = chunk.is_valid().to_numpy(zero_copy_only=False)
        views += [
            flat[start:end] if ok else None
            for start, end, ok in zip(bounds[:-1].tolist(), bounds[1:].tolist(), valid)
        ]
    return views


def _rows(table: pa.Table) -> list[dict]:
    """The rows of an enhanced chunk as dicts; `pixels` as views, the rest as Python values."""
    names = [name for name in table.column_names if name != "pixels"]
    values = [table.column(name).to_pylist() for name in names]
    rows = [dict(zip(names, row)) for row in zip(*values)] if names else []
    if "pixels" in table.column_names:
        if not rows:
            rows = [{} for _ in range(table.num_rows)]
        for row, pixels in zip(rows, _binary_views(table.column("pixels")), strict=True):
            row["pixels"] = pixels
    return rows


def pairs_of(
    store: ArtifactStore, enhanced: ArtifactRef, columns: Sequence[str] | None = None
) -> Iterator[list[dict]]:
    """The enhanced rows grouped by pair (left first), as soon as both sides are read; a
    pair with one image left (the other was quarantined) comes at the end, alone.

    Each stored chunk is read once, with `columns` (all by default) and those decode_image
    needs; a row's `pixels` is a read-only view of the chunk read, not a copy."""
    wanted = None if columns is None else list(dict.fromkeys([*IMAGE_COLUMNS, *columns]))
    pending: dict[str, list[dict]] = {}
    sides: dict[str, set[str]] = {}
    for pair_id, side in enhanced_sides(store, enhanced):
        sides.setdefault(pair_id, set()).add(side)
    for table in store.iter_tables(enhanced, columns=wanted):
        for row in _rows(table):
            group = pending.setdefault(row["pair_id"], [])
            group.append(row)
            if len(group) == len(sides[row["pair_id"]]):
                yield sorted(pending.pop(row["pair_id"]), key=lambda r: r["side"])


def decode_image(row: dict) -> np.ndarray:
    """The pixels of an enhanced row: a (height, width) uint8 or uint16 array of its own."""
    samples = _SAMPLES.get(row["bit_depth"])
    if samples is None:
        raise ValueError(
            f"enhanced image of {row['product_id']}: bit depth {row['bit_depth']} is not 8 or 16"
        )
    pixels = np.frombuffer(row["pixels"], samples) if row["pixels"] is not None else None
    if pixels is None or pixels.size != row["width"] * row["height"]:
        raise ValueError(
            f"enhanced image of {row['product_id']} does not hold "
            f"{row['width']}x{row['height']} samples"
        )
    return pixels.reshape(row["height"], row["width"]).astype(samples.newbyteorder("="))


def pair_rigs(store: ArtifactStore, pairs: ArtifactRef) -> dict[str, StereoRig | None]:
    """pair_id -> its rig from the models ingest recorded (None where it had none); pairs
    whose models read the same share one rig, parsed once."""
    rigs: dict[str, StereoRig | None] = {}
    parsed: dict[tuple[str, str], StereoRig] = {}
    columns = ["pair_id", "left_model", "right_model"]
    for row in store.read_table(pairs, columns=columns).to_pylist():
        texts = (row["left_model"], row["right_model"])
        if not all(texts):
            rigs[row["pair_id"]] = None
            continue
        if texts not in parsed:
            left = parse_model(texts[0], units="m", source=f"{row['pair_id']} left")
            right = parse_model(texts[1], units="m", source=f"{row['pair_id']} right")
            parsed[texts] = StereoRig(left, right)
        rigs[row["pair_id"]] = parsed[texts]
    return rigs


def rig_ids(store: ArtifactStore, pairs: ArtifactRef) -> dict[str, str | None]:
    """pair_id -> the id of its rig (None where its products carried no models)."""
    columns = ["pair_id", "rig_id"]
    return {r["pair_id"]: r["rig_id"] for r in store.read_table(pairs, columns=columns).to_pylist()}


def detections_by_image(rows: list[dict]) -> dict[tuple[str, str], list[Detection]]:
    """(pair_id, side) -> its detections in `detection` order, from a detections table."""
    grouped: dict[tuple[str, str], list[dict]] = {}
    for row in rows:
        grouped.setdefault((row["pair_id"], row["side"]), []).append(row)
    return {
        key: [
            Detection(r["class"], r["score"], r["x0"], r["y0"], r["x1"], r["y1"])
            for r in sorted(rows, key=lambda r: r["detection"])
        ]
        for key, rows in grouped.items()
    }


def left_images(store: ArtifactStore, enhanced: ArtifactRef, pair_ids: set[str]) -> dict:
    """pair_id -> its enhanced left image, for the pairs asked; the stored chunks after the
    one holding the last of them are not read."""
    images: dict[str, np.ndarray] = {}
    if not pair_ids:
        return images
    for table in store.iter_tables(enhanced, columns=list(IMAGE_COLUMNS)):
        for row in _rows(table):  # pixels as views: only the images asked for are copied
            if row["side"] == "left" and row["pair_id"] in pair_ids:
                images[row["pair_id"]] = decode_image(row)
        if len(images) == len(pair_ids):
            break
    return images


def enhanced_sides(store: ArtifactStore, enhanced: ArtifactRef) -> list[tuple[str, str]]:
    """(pair_id, side) of each enhanced image, from its two small columns alone: the files
    are checked (sha256) where their pixels are read, not to list them."""
    listed = store.read_table(enhanced, columns=["pair_id", "side"], verify=False)
    return list(zip(listed.column("pair_id").to_pylist(), listed.column("side").to_pylist()))


def read_map(row: dict, layer: str = "range_m") -> np.ndarray:
    """One layer of a depth row as an (H, W) array."""
    dtype = np.uint8 if layer == "source" else np.dtype("<f4")
    return np.frombuffer(row[layer], dtype).reshape(row["height"], row["width"])


def fused_maps(store: ArtifactStore, depth: ArtifactRef, pair_ids: set[str]) -> dict[str, RangeMap]:
    """pair_id -> its fused range map, for the pairs asked (one stored chunk at a time)."""
    maps = {}
    for table in store.iter_tables(depth):
        for row in table.to_pylist():
            if row["map"] == "fused" and row["pair_id"] in pair_ids:
                maps[row["pair_id"]] = RangeMap(
                    read_map(row, "range_m"), read_map(row, "error_m"), read_map(row, "source")
                )
    return maps


def read_poses(store: ArtifactStore, poses: ArtifactRef) -> dict[str, dict]:
    """pair_id -> its poses row with `pose` (a FramePose, None where unplaced) added."""
    out = {}
    for row in store.read_table(poses).to_pylist():
        pose = None
        if row["registered"]:
            rotation = np.array(row["site_from_rover"], float).reshape(3, 3)
            pose = FramePose(row["pair_id"], rotation, np.array([row["x"], row["y"], row["z"]]))
        out[row["pair_id"]] = {**row, "pose": pose}
    return out


def read_site_clouds(store: ArtifactStore, models: ArtifactRef) -> dict[str, SiteCloud]:
    """site_id -> its fused cloud."""
    table = store.read_table(models)
    return {
        row["site_id"]: cloud_from_ply_bytes(row["ply"])
        for row in table.to_pylist()
        if row["kind"] == "cloud"
    }


def site_frames(poses: dict[str, dict]) -> dict[str, list[str]]:
    """site_id -> its pair ids in the order the place stage wrote them."""
    sites: dict[str, list[str]] = {}
    for pair_id, row in poses.items():
        sites.setdefault(row["site_id"], []).append(pair_id)
    return sites


def rover_camera(order: list[str], poses: dict[str, dict], rigs: dict) -> CameraModel | None:
    """The left camera of a site's first placed frame, in the site frame: the view from the
    rover that the export and the report show; None where that frame has no rig."""
    first = next((p for p in order if poses[p]["pose"] is not None), None)
    if first is None or rigs.get(first) is None:
        return None
    return poses[first]["pose"].camera(rigs[first].left)


def read_terrain(store: ArtifactStore, terrain: ArtifactRef) -> dict[str, tuple[Dem, HazardMaps]]:
    """site_id -> its DEM and hazard maps, as the stage made them; the layers an artifact of
    stage version 1 lacks (the height sigma and the bands) read as NaN: not known."""
    grids: dict[str, dict] = {}
    for row in store.read_table(terrain).to_pylist():
        grid = grids.setdefault(
            row["site_id"], {"x0": row["x0"], "y0": row["y0"], "cell_m": row["cell_m"]}
        )
        array = np.frombuffer(row["data"], np.dtype(row["dtype"]))
        grid[row["layer"]] = array.reshape(row["rows"], row["cols"])
    for grid in grids.values():
        for name in ADDED_LAYERS:
            grid.setdefault(name, np.full(grid["height"].shape, np.nan, np.float32))
    return {
        site: (
            Dem(**{n: grid[n] for n in (*DEM_LAYERS, "x0", "y0", "cell_m")}),
            HazardMaps(**{n: grid[n] for n in (*HAZARD_LAYERS, *BAND_LAYERS)}),
        )
        for site, grid in grids.items()
    }


def truth_digest(truth: str | Path | None) -> str | None:
    """What identifies a synthetic drop's truth: the sha256 of its options file."""
    if truth is None:
        return None
    options = Path(truth) / "options.json"
    if not options.is_file():
        raise FileNotFoundError(f"{truth}: no options.json (a `rover-vision synth` truth folder?)")
    return hashlib.sha256(options.read_bytes()).hexdigest()


def set_rig(store: ArtifactStore, ref: ArtifactRef, rig_id: str) -> StereoRig:
    """The camera models of `rig_id` as the pairs of training set `ref` carry them: through
    its label artifacts, or (sets of stage version 1) its pairs artifact."""
    for key in store.manifest(ref).inputs:
        if store.exists(LABELS, key):
            label = store.manifest(LABELS, key)
            pair_id = json.loads(label.params)["pair_id"]
            pairs = store.ref("pairs", label.inputs[0])
            if rig_ids(store, pairs).get(pair_id) == rig_id:
                rig = pair_rigs(store, pairs).get(pair_id)
                if rig is not None:
                    return rig
        elif store.exists("pairs", key):
            pairs = store.ref("pairs", key)
            rigs = pair_rigs(store, pairs)
            for pair_id, rig in rig_ids(store, pairs).items():
                if rig == rig_id and rigs.get(pair_id) is not None:
                    return rigs[pair_id]
    raise LookupError(f"training set {ref.key}: no pair of rig {rig_id} with camera models")


@functools.lru_cache(maxsize=32)
def _file_version_sha256(path: str, inode: int, size: int, mtime_ns: int) -> str:
    return file_sha256(Path(path))


def model_sha256(path: str | Path) -> str:
    """A model file's sha256, hashed once for each version of the file (its inode, size and
    time): a stage's key and the rows it writes both name its model."""
    info = Path(path).stat()
    return _file_version_sha256(
        str(Path(path).resolve()), info.st_ino, info.st_size, info.st_mtime_ns
    )
