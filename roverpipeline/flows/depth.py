"""The depth flow: a drop's pairs to a dense range map of each left frame (`depth`), through
the nightly stages whose matched keypoints anchor the monocular alignment; what the nightly
flow already committed is found, not recomputed."""

from __future__ import annotations

from prefect import flow
from prefect.artifacts import create_table_artifact

from roverpipeline.flows.stages import MATCHED, shared_stages
from roverpipeline.tasks import depth
from roverpipeline.tasks._stage import run_stages
from rovervision.archive.pairing import DEFAULT_WINDOW_S


@flow(name="depth", log_prints=False)
def depth_maps(
    drop: str,
    store: str,
    method: str = "fused",
    mono: str | None = None,
    mono_weights: str | None = None,
    pair_window_s: float = DEFAULT_WINDOW_S,
) -> dict:
    """Range maps of `drop`'s left frames into `store` by `method` (fused, stereo, mono), with
    the monocular source `mono` ("mono": the shipped network or the ONNX file `mono_weights`;
    "depth-anything": the ONNX file `mono_weights` that training/export_depth_anything.py
    makes of a weights folder)."""
    stages = [
        *shared_stages(MATCHED, pair_window_s),
        (depth.stage, depth.DepthConfig(method=method, mono=mono, mono_weights=mono_weights)),
    ]
    made, counts, results = run_stages(stages, {"drop": drop}, store)
    rows = [{"outcome": name, "count": count} for name, count in sorted(counts.items())]
    create_table_artifact(key="depth-outcomes", table=rows, description=f"depth maps of {drop}")
    refs = {name: ref.to_dict() for name, ref in made.items() if name != "drop"}
    return {**refs, "counts": counts, "reused": results[-1].reused}
