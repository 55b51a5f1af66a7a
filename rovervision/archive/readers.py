"""Which reader reads which label: one per mission's label kind, chosen from the label."""

from __future__ import annotations

import posixpath
from collections.abc import Iterable

from rovervision.archive import m2020, pds3, pds4_ch3, sidecar
from rovervision.archive.accounting import is_data
from rovervision.archive.records import DropFiles, NotAProduct, ProductError, ProductRecord
from rovervision.camera import CameraModel

# .json: Mars 2020 records, flattened (-metadata.json) or the raw-image feed's own
LABEL_SUFFIXES = (".xml", ".lbl", ".json", ".cahv", ".cahvor", ".cahvore")
UNKNOWN_LABEL = "unknown_label"
IMAGE_SUFFIXES = (".png", ".img")
_OTHER_READERS = (
    (m2020.accepts, m2020.read_m2020),
    (pds3.accepts, pds3.read_pds3),
    (sidecar.accepts, sidecar.read_sidecar),
)


def label_paths(listing: Iterable[str]) -> list[str]:
    """The labels of a drop's data: PDS4 .xml, PDS3 .LBL (and .IMG with an attached label and no
    .LBL beside it), Mars 2020 JSON, camera-model sidecars."""
    paths = sorted(p for p in listing if is_data(p))
    detached = {posixpath.splitext(p)[0].lower() for p in paths if p.lower().endswith(".lbl")}

    def is_label(path: str) -> bool:
        lower = path.lower()
        attached = lower.endswith(".img") and posixpath.splitext(lower)[0] not in detached
        return lower.endswith(LABEL_SUFFIXES) or attached

    return [p for p in paths if is_label(p)]


def is_image(path: str) -> bool:
    """Whether a data file is an image, which some label must describe."""
    return is_data(path) and path.lower().endswith(IMAGE_SUFFIXES)


def read_product(
    path: str, files: DropFiles, rig: dict[str, CameraModel], rig_problems: dict[str, ProductError]
) -> ProductRecord:
    """The checked record of the product a label describes; `rig` is the drop's
    Chandrayaan-3 rig (from nav/calibration/) and why a camera has no model. NotAProduct
    when the file is a label or JSON of something else."""
    if path.lower().endswith(".xml"):
        return pds4_ch3.read_ch3(path, files, rig, rig_problems)
    head = files.read(path)[:4096]
    for accepts, read in _OTHER_READERS:
        if accepts(path, head):
            return read(path, files)
    if path.lower().endswith(".json"):  # JSON of another kind, not a label
        raise NotAProduct("not_a_product", f"{path}: no reader knows this JSON")
    raise ProductError(UNKNOWN_LABEL, f"{path}: no reader knows this label")
