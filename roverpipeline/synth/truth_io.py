"""Writing the truth of a synthetic drop: per-image maps and Parquet tables, byte-stable.

This is ground tooling beside the flight core: it writes the yardstick that tests and
benchmarks read, so it may use pyarrow; nothing on the flight path imports it.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from roverpipeline.synth.render import SiteScene, ViewTruth
from roverpipeline.synth.traverse import Stop
from roverpipeline.synth.truth import VisibleObject
from rovervision.camera import CameraModel, format_model

_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # fixed, so the same maps give the same bytes


def save_arrays(path: Path, compressed: tuple[str, ...] = (), **arrays: np.ndarray) -> None:
    """An .npz (readable by numpy.load, no pickles) whose bytes depend on the arrays only.

    Arrays named in `compressed` are deflated; float maps barely shrink, so they are stored.
    """
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for name in sorted(arrays):
            data = io.BytesIO()
            np.lib.format.write_array(data, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED if name in compressed else zipfile.ZIP_STORED
            archive.writestr(info, data.getvalue(), compresslevel=1)
    _write_bytes(path, buffer.getvalue())


def _write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.tmp")
    temporary.write_bytes(data)
    os.replace(temporary, path)


def _write_table(path: Path, rows: list[dict], schema: pa.Schema) -> None:
    buffer = pa.BufferOutputStream()
    pq.write_table(pa.Table.from_pylist(rows, schema=schema), buffer, compression="zstd")
    _write_bytes(path, buffer.getvalue().to_pybytes())


_XYZ = [("x", pa.float64()), ("y", pa.float64()), ("z", pa.float64())]


def _side_fields(side: str) -> list[tuple[str, pa.DataType]]:
    return [
        (f"{side}_x0", pa.int32()),
        (f"{side}_y0", pa.int32()),
        (f"{side}_x1", pa.int32()),
        (f"{side}_y1", pa.int32()),
        (f"{side}_visible_px", pa.int64()),
        (f"{side}_occlusion", pa.float64()),
        (f"{side}_truncation", pa.float64()),
        (f"{side}_shadowed", pa.float64()),
        (f"{side}_median_range_m", pa.float64()),
    ]


OBJECTS_SCHEMA = pa.schema(
    [
        ("site", pa.int32()),
        ("frame", pa.int32()),
        ("left_product", pa.string()),
        ("right_product", pa.string()),
        ("instance_id", pa.int64()),
        ("class", pa.string()),
        ("size_m", pa.float64()),
        *[(f"centroid_site_{a}", t) for a, t in _XYZ],
        *[(f"centroid_rig_{a}", t) for a, t in _XYZ],
        *_side_fields("left"),
        *_side_fields("right"),
    ]
)
POSES_SCHEMA = pa.schema(
    [
        ("site", pa.int32()),
        ("frame", pa.int32()),
        ("left_product", pa.string()),
        ("right_product", pa.string()),
        ("left_time", pa.timestamp("us", tz="UTC")),
        ("right_time", pa.timestamp("us", tz="UTC")),
        *[(a, t) for a, t in _XYZ],
        ("yaw_deg", pa.float64()),
        ("pitch_deg", pa.float64()),
        ("roll_deg", pa.float64()),
        ("site_from_rover", pa.list_(pa.float64(), 9)),
        *[(f"left_center_{a}", t) for a, t in _XYZ],
        *[(f"right_center_{a}", t) for a, t in _XYZ],
    ]
)
SITES_SCHEMA = pa.schema(
    [
        ("site", pa.int32()),
        ("split", pa.string()),
        ("sun_elevation_deg", pa.float64()),
        ("sun_azimuth_deg", pa.float64()),
        *[(f"sun_{a}", t) for a, t in _XYZ],
        ("lander", pa.bool_()),
        ("track", pa.bool_()),
        ("craters", pa.int32()),
        ("rocks", pa.int32()),
    ]
)
SITE_OBJECTS_SCHEMA = pa.schema(
    [
        ("site", pa.int32()),
        ("instance_id", pa.int64()),
        ("class", pa.string()),
        ("size_m", pa.float64()),
        *[(f"centroid_{a}", t) for a, t in _XYZ],
    ]
)


class TruthWriter:
    """Collects the truth of a drop as it is rendered and writes it under `root`."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self._objects: list[dict] = []
        self._poses: list[dict] = []
        self._sites: list[dict] = []
        self._site_objects: list[dict] = []
        self._classes: dict[tuple[int, int], tuple[str, float, tuple[float, float, float]]] = {}
        self.files: list[Path] = []

    def _relative(self, path: Path) -> Path:
        return Path(self.root.name) / path.relative_to(self.root)

    def add_site(
        self,
        site: int,
        elevation: float,
        azimuth: float,
        sun: np.ndarray,
        scene: SiteScene,
        *,
        lander: bool,
        track: bool,
        split: str,
    ) -> None:
        classes = [o.cls for o in scene.site_objects]
        self._sites.append(
            {
                "site": site,
                "split": split,
                "sun_elevation_deg": elevation,
                "sun_azimuth_deg": azimuth,
                "sun_x": float(sun[0]),
                "sun_y": float(sun[1]),
                "sun_z": float(sun[2]),
                "lander": lander,
                "track": track,
                "craters": classes.count("crater"),
                "rocks": classes.count("rock"),
            }
        )
        for obj in scene.site_objects:
            self._classes[(site, obj.instance_id)] = (obj.cls, obj.size_m, obj.centroid)
            x, y, z = obj.centroid
            self._site_objects.append(
                {
                    "site": site,
                    "instance_id": obj.instance_id,
                    "class": obj.cls,
                    "size_m": obj.size_m,
                    "centroid_x": x,
                    "centroid_y": y,
                    "centroid_z": z,
                }
            )

    def class_of(self, site: int, instance: int) -> str:
        return self._classes[(site, instance)][0]

    def add_view(self, product: str, view: ViewTruth) -> None:
        path = self.root / "frames" / f"{product}.npz"
        save_arrays(
            path,
            ("instance", "shadow"),
            range=view.range,
            instance=view.instance,
            normal=view.normal.astype(np.float16),
            shadow=view.shadow,
        )
        self.files.append(self._relative(path))

    def add_pair(
        self,
        site: int,
        stop: Stop,
        products: dict[str, str],
        cameras: dict,
        visible: dict[str, dict[int, VisibleObject]],
    ) -> None:
        rotation, position = stop.rotation(), np.array(stop.position)
        self._poses.append(
            {
                "site": site,
                "frame": stop.frame,
                "left_product": products["left"],
                "right_product": products["right"],
                "left_time": stop.left_time,
                "right_time": stop.right_time,
                "x": position[0],
                "y": position[1],
                "z": position[2],
                "yaw_deg": stop.yaw_deg,
                "pitch_deg": stop.pitch_deg,
                "roll_deg": stop.roll_deg,
                "site_from_rover": rotation.ravel().tolist(),
                **{
                    f"{side}_center_{a}": float(v)
                    for side in ("left", "right")
                    for a, v in zip("xyz", cameras[side].center)
                },
            }
        )
        for instance in sorted(set(visible["left"]) | set(visible["right"])):
            cls, size, centroid = self._classes[(site, instance)]
            in_rig = rotation.T @ (np.array(centroid) - position)
            row = {
                "site": site,
                "frame": stop.frame,
                "left_product": products["left"],
                "right_product": products["right"],
                "instance_id": instance,
                "class": cls,
                "size_m": size,
                **{f"centroid_site_{a}": float(v) for a, v in zip("xyz", centroid)},
                **{f"centroid_rig_{a}": float(v) for a, v in zip("xyz", in_rig)},
            }
            for side in ("left", "right"):
                seen = visible[side].get(instance)
                x0, y0, x1, y1 = seen.box if seen else (None,) * 4
                row |= {
                    f"{side}_x0": x0,
                    f"{side}_y0": y0,
                    f"{side}_x1": x1,
                    f"{side}_y1": y1,
                    f"{side}_visible_px": seen.visible_px if seen else 0,
                    f"{side}_occlusion": seen.occlusion if seen else None,
                    f"{side}_truncation": seen.truncation if seen else None,
                    f"{side}_shadowed": seen.shadowed if seen else None,
                    f"{side}_median_range_m": seen.median_range_m if seen else None,
                }
            self._objects.append(row)

    def write_rig(self, models: dict[str, CameraModel]) -> None:
        """The rig's models at full precision, in metres, in the rover frame."""
        for side, model in models.items():
            extension = type(model).__name__.lower()
            path = self.root / "rig" / f"{side}.{extension}"
            _write_bytes(path, format_model(model, units="m").encode("ascii"))
            self.files.append(self._relative(path))

    def write_options(self, options: dict) -> None:
        path = self.root / "options.json"
        _write_bytes(path, (json.dumps(options, indent=2, sort_keys=True) + "\n").encode())
        self.files.append(self._relative(path))

    def finish(self) -> list[Path]:
        """Write the tables; returns every truth file, relative to the drop's root."""
        for name, rows, schema in (
            ("objects", self._objects, OBJECTS_SCHEMA),
            ("poses", self._poses, POSES_SCHEMA),
            ("sites", self._sites, SITES_SCHEMA),
            ("site_objects", self._site_objects, SITE_OBJECTS_SCHEMA),
        ):
            path = self.root / f"{name}.parquet"
            _write_table(path, rows, schema)
            self.files.append(self._relative(path))
        return self.files
