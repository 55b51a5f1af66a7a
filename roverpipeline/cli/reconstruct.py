"""`rover-vision reconstruct`: a drop's landing sites to clouds, meshes, terrain and hazard
maps, written under one folder per site, with the checks that say how far to trust them."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from roverpipeline.cli.checks import (
    check_drop,
    check_input_folder,
    check_output_folder,
    check_store,
)
from roverpipeline.cli.common import (
    STDOUT,
    Column,
    DropArgument,
    JsonFlag,
    MonoOption,
    MonoWeightsOption,
    Output,
    StoreOption,
    console,
    fail,
    json_file_option,
    prefect_defaults,
    print_json,
    require_extra,
    rows_table,
    run_failed,
)

SITE_MODULES = ("pycolmap", "rasterio", "scipy")
PosesOption = Annotated[
    str,
    typer.Option(
        help="odometry (each frame from the one before, through its range map), sfm (pycolmap's"
        " incremental mapping) or truth (a synthetic drop's poses, --truth)."
    ),
]
SiteOption = Annotated[
    str | None,
    typer.Option(
        help='One site: its id (see the summary) or "START/END" ISO times; default every site.'
    ),
]
TruthOption = Annotated[
    Path | None,
    typer.Option(help="A synthetic drop's truth folder (for --poses truth)."),
]


def run_reconstruct(drop: str, store: str, **parameters) -> dict:
    """Run the reconstruct flow with a progress bar per stage; returns its result."""
    prefect_defaults()
    from roverpipeline.cli.run import with_progress
    from roverpipeline.flows.reconstruct import reconstruct as reconstruct_flow

    return with_progress("reconstruct", reconstruct_flow, drop=drop, store=store, **parameters)


def check_reconstruct_options(poses: str, truth: Path | None, mono, mono_weights) -> None:
    """The option errors found before anything starts."""
    require_extra("reconstruct", "site", *SITE_MODULES)
    if poses not in ("odometry", "sfm", "truth"):
        fail(f"--poses {poses!r}: give odometry, sfm or truth")
    if poses == "truth" and truth is None:
        fail("--poses truth needs the synthetic drop's truth folder (--truth)")
    if truth is not None:
        check_input_folder(truth, "--truth")
        if not (truth / "poses.parquet").is_file():
            fail(f"{truth}: no poses.parquet (a `rover-vision synth` truth folder?) (--truth)")
    from roverpipeline.tasks.depth import DepthConfig

    try:
        DepthConfig(mono=mono, mono_weights=str(mono_weights) if mono_weights else None)
    except ValueError as err:
        fail(str(err))


def reconstruct(
    drop: DropArgument,
    store: StoreOption,
    out: Annotated[Path, typer.Option("--out", help="Folder for the files of each site.")],
    site: SiteOption = None,
    poses: PosesOption = "odometry",
    truth: TruthOption = None,
    mono: MonoOption = None,
    mono_weights: MonoWeightsOption = None,
    as_json: JsonFlag = False,
) -> None:
    """Reconstruct a drop's sites: the nightly stages and depth (found in the store when they
    ran), placement, fusion into one cloud and mesh per site, terrain and hazard maps, the
    cross-checks, and the export of PLY, GeoTIFF and PNG files under OUT/<site>/ (a file
    already there with the same bytes is left as it is)."""
    check_drop(drop)
    check_store(store)
    check_output_folder(out, "--out")
    check_reconstruct_options(poses, truth, mono, mono_weights)
    try:
        result = run_reconstruct(
            drop,
            store,
            out=str(out),
            site=site,
            poses=poses,
            truth=str(truth) if truth else None,
            mono=mono,
            mono_weights=str(mono_weights) if mono_weights else None,
        )
    except LookupError as err:  # a --site the drop does not hold
        fail(str(err).strip("'\""))
    except Exception as err:  # noqa: BLE001 - whatever failed the run, say what and exit non-zero
        run_failed("reconstruction", err)
    out = Output(as_json)
    print_reconstruction(out, result, store)
    out.done()


SITE_COLUMNS = (
    Column("site", lambda row: row["site_id"]),
    Column("frames placed", lambda row: f"{row['frames_placed']}/{row['frames']}", "right"),
    Column("placement", lambda row: "ok" if row["site_ok"] else f"flagged: {row['site_reason']}"),
    Column("cloud points", lambda row: str(row["cloud_points"]), "right"),
    Column("checks failed", lambda row: f"{row['checks_failed']}/{row['checks']}", "right"),
)
CHECK_KEYS = ("check", "site_id", "pair_id", "value", "tolerance", "unit", "detail")


def print_reconstruction(out: Output, result: dict, store: str) -> None:
    """Per site: frames placed, points, checks failed, and where the export put its files."""
    from roverpipeline.schemas import ArtifactRef
    from roverpipeline.storage import open_store

    opened = open_store(store)
    poses = opened.read_table(ArtifactRef.from_dict(result["poses"])).to_pylist()
    checks = opened.read_table(ArtifactRef.from_dict(result["checks"])).to_pylist()
    models = opened.read_table(
        ArtifactRef.from_dict(result["site_models"]), columns=["site_id", "kind", "count"]
    ).to_pylist()
    exported: dict[str, list[dict]] = {}
    for row in opened.read_table(
        ArtifactRef.from_dict(result["exports"]), columns=["site_id", "name", "path"]
    ).to_pylist():
        exported.setdefault(row["site_id"], []).append(row)
    points = {r["site_id"]: r["count"] for r in models if r["kind"] == "cloud"}
    sites: dict[str, list[dict]] = {}
    for row in poses:
        sites.setdefault(row["site_id"], []).append(row)
    rows = [
        {
            "site_id": site,
            "frames_placed": sum(r["registered"] for r in frames),
            "frames": len(frames),
            "site_ok": frames[0]["site_ok"],
            "site_reason": frames[0]["site_reason"],
            "cloud_points": points.get(site, 0),
            "checks_failed": sum(c["site_id"] == site and not c["passed"] for c in checks),
            "checks": sum(c["site_id"] == site for c in checks),
        }
        for site, frames in sites.items()
    ]
    out.put("store", store)
    out.table("sites", rows, SITE_COLUMNS, f"sites reconstructed, store {store}")
    failed = [{k: c[k] for k in CHECK_KEYS} for c in checks if not c["passed"]]
    out.put("failed_checks", failed)
    for check in failed:
        where = check["pair_id"] or "site"
        value = "-" if check["value"] is None else f"{check['value']:.4g}"
        why = f": {check['detail']}" if check["detail"] else ""
        out.show(
            f"  failed {check['check']} ({check['site_id']}, {where}): "
            f"{value} > {check['tolerance']:g} {check['unit']}{why}"
        )
    out.put("exports", [row for files in exported.values() for row in files])
    for site, files in exported.items():
        folder = files[0]["path"].rsplit("/", 1)[0]
        out.show(f"{site}: {folder}  ({', '.join(f['name'] for f in files)})")
    counts = result["counts"]
    if exported:
        out.put("files_written", counts["files_written"])
        out.put("files_unchanged", counts["files_unchanged"])
        out.show(
            f"files: {counts['files_written']} written, {counts['files_unchanged']} already there"
        )
    if "report" in result:
        out.fact("report", result["report"], f"report: {result['report']}")
    if "report_error" in result:
        out.put("report_error", result["report_error"])
        console.print(
            f"[bold yellow]warning:[/bold yellow] the report was not written "
            f"({result['report_error']}); the run's artifacts are committed",
            soft_wrap=True,
        )
    if not sites:
        console.print("[bold yellow]warning:[/bold yellow] the drop held no site to reconstruct")


WORST = {  # how per-site figures combine into the drop's: the worst site decides
    "pose_center_error_mm": max,
    "pose_center_error_median_mm": max,
    "pose_center_error_path_percent": max,
    "pose_rotation_error_deg": max,
    "pose_scale": lambda values: max(values, key=lambda v: abs(v - 1.0)),
    "cloud_to_truth_median_cm": max,
    "cloud_to_truth_p95_cm": max,
    "completeness": min,
    "dem_rmse_cm": max,
    "dem_median_abs_cm": max,
    "dem_cells_scored": sum,
    "dem_edge_cells": sum,
    "n_frames": sum,
    "n_points_scored": sum,
    "path_m": sum,
}


def combined(per_site: dict[str, dict]) -> dict:
    """The drop's figures from its sites' (None where no site measured one)."""
    out = {}
    for name, pick in WORST.items():
        values = [f[name] for f in per_site.values() if f.get(name) is not None]
        out[name] = pick(values) if values else None
    return out


def _figure_cell(value: float | None) -> str:
    return "-" if value is None else f"{value:.4g}"


def eval_site(
    drop: Annotated[str, typer.Option(help="A synthetic drop (folder holding nav/).")],
    truth: Annotated[Path, typer.Option(help="Its truth folder (DROP/truth).")],
    store: Annotated[str, typer.Option(help="The artifact store to run the flow into.")],
    json_out: Annotated[Path, json_file_option("the figures")],
    site: SiteOption = None,
    poses: PosesOption = "odometry",
) -> None:
    """Score the reconstruction of a synthetic drop's sites against its truth: camera
    centres and rotations, the cloud's distance to the true surface, completeness, the
    DEM's RMSE in the 1-5 m ring, and the cross-checks."""
    from roverpipeline.cli.checks import check_output_file

    check_drop(drop, "--drop")
    if not (truth / "options.json").is_file():
        fail(f"{truth}: not a synthetic drop's truth folder (no options.json)")
    check_store(store)
    if json_out != STDOUT:
        check_output_file(json_out, "--json")
    check_reconstruct_options(poses, truth, None, None)
    try:
        result = run_reconstruct(drop, store, site=site, poses=poses, truth=str(truth))
    except LookupError as err:
        fail(str(err).strip("'\""))
    except Exception as err:  # noqa: BLE001 - as in reconstruct
        run_failed("reconstruction", err)
    from roverpipeline.schemas import ArtifactRef
    from roverpipeline.storage import open_store
    from roverpipeline.tasks.readers import read_poses, read_site_clouds, read_terrain, site_frames
    from roverpipeline.training.eval_detector import json_safe
    from roverpipeline.training.eval_site import evaluate_site

    opened = open_store(store)
    placed = read_poses(opened, ArtifactRef.from_dict(result["poses"]))
    clouds = read_site_clouds(opened, ArtifactRef.from_dict(result["site_models"]))
    terrain = read_terrain(opened, ArtifactRef.from_dict(result["terrain"]))
    checks = opened.read_table(ArtifactRef.from_dict(result["checks"])).to_pylist()
    per_site = {}
    with console.status("scoring against the truth"):
        for name, order in site_frames(placed).items():
            if name in clouds:
                per_site[name] = evaluate_site(
                    clouds[name], terrain.get(name), placed, order, truth
                )
    summary = {
        **combined(per_site),
        "sites": per_site,
        "flagged_sites": sorted(set(site_frames(placed)) - set(clouds)),
        "checks": checks,
        "poses": poses,
    }
    if json_out == STDOUT:
        print_json(summary)
        return
    json_out.parent.mkdir(parents=True, exist_ok=True)
    json_out.write_text(json.dumps(json_safe(summary), indent=2, allow_nan=False) + "\n")
    columns = [
        Column("figure", lambda figure: figure),
        *(
            Column(name, lambda figure, name=name: _figure_cell(per_site[name][figure]), "right")
            for name in per_site
        ),
    ]
    title = f"reconstruction of {drop} against its truth ({poses} poses)"
    console.print(rows_table(title, columns, list(WORST)))
    failed = sum(not c["passed"] for c in checks)
    console.print(f"checks: {len(checks) - failed} passed, {failed} failed; figures: {json_out}")
