"""`rover-vision nightly`, `demo` and `perceive`: the pipeline on a drop, or onboard on a pair."""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from cli.checks import check_drop, check_input_file, check_output_folder, check_store
from cli.common import (
    DropArgument,
    MonoOption,
    MonoWeightsOption,
    StoreOption,
    console,
    fail,
    prefect_defaults,
    progress_bars,
    require_extra,
    run_failed,
)
from rovervision.archive.pairing import DEFAULT_WINDOW_S
from rovervision.detect import DetectorConfig

NOTHING_INGESTED = 3  # the exit status of a run whose drop held no product


def run_nightly(
    drop: str,
    store: str,
    pair_window_s: float,
    detector: str | None = None,
    dask: str | None = None,
    part_pairs: int | None = None,
) -> dict:
    """Run the nightly flow with a progress bar; returns its result (raises if it failed)."""
    prefect_defaults()
    from flows.nightly import nightly

    return with_progress(
        "nightly",
        nightly,
        drop=drop,
        store=store,
        pair_window_s=pair_window_s,
        detector=detector,
        dask=dask,
        part_pairs=part_pairs,
    )


def with_progress(name: str, flow, **parameters) -> dict:
    """Run `flow` with a bar per stage; returns its result (raises if the run failed)."""
    from tasks.progress import add_listener, remove_listener

    with progress_bars() as progress:
        bars: dict[str, int] = {"flow": progress.add_task(f"starting the {name} flow", total=None)}

        def listen(stage: str, done: int, total: int) -> None:
            if stage not in bars:
                bars[stage] = progress.add_task(progress_label(stage), total=total)
            progress.update(bars[stage], completed=done, total=total)

        add_listener(listen)
        try:
            return flow(**parameters)
        finally:
            remove_listener(listen)


def progress_label(stage: str) -> str:
    """A stage's bar names what it counts: ingest reads labels, every later stage pairs."""
    return f"{stage}: {'labels' if stage == 'ingest' else 'pairs'}"


def print_summary(result: dict, store: str) -> None:
    from reports.sections import outcome_rows

    counts = result["counts"]
    title = "nightly run"
    if result["reused"]:
        title = "drop already ingested: nothing written; outcomes of the run that ingested it"
    table = Table(title=title)
    table.add_column("outcome")
    table.add_column("count", justify="right")
    for label, count in outcome_rows(counts):
        table.add_row(label, str(count))
    console.print(table)
    console.print(
        f"store: {store}  (products {result['products']['key']}, pairs {result['pairs']['key']})"
    )
    if "report" in result:
        console.print(f"report: {result['report']}", soft_wrap=True)
    if "report_error" in result:
        console.print(
            f"[bold yellow]warning:[/bold yellow] the report was not written "
            f"({result['report_error']}); the run's artifacts are committed",
            soft_wrap=True,
        )


def nothing_usable(counts: dict) -> bool:
    """Whether a drop held no product at all: none new, re-delivered or known from before."""
    return not any(counts.get(f"products_{s}", 0) for s in ("new", "redelivered", "known"))


def warn_nothing_usable(counts: dict, drop: str, store: str) -> None:
    """Say, impossible to miss, that nothing in the drop was a product, and exit 3."""
    console.print(
        f"[bold yellow]warning:[/bold yellow] nothing in {drop} was ingested: "
        f"{counts.get('files_quarantined', 0)} files quarantined, "
        f"{counts.get('files_ignored', 0)} ignored (rover-vision store quarantine {store})"
    )
    raise typer.Exit(NOTHING_INGESTED)


def print_detections(result: dict, store: str, limit: int = 15) -> None:
    """The detections table of the run: counts by class, then the highest-scoring boxes."""
    from schemas import ArtifactRef
    from storage import open_store

    table = open_store(store).read_table(ArtifactRef.from_dict(result["detections"])).to_pylist()
    if not table:
        console.print("detections: none")
        return
    by_class: dict[str, int] = {}
    for row in table:
        by_class[row["class"]] = by_class.get(row["class"], 0) + 1
    shown = sorted(table, key=lambda row: -row["score"])[:limit]
    view = Table(
        title=f"detections: {len(table)} ("
        + ", ".join(f"{n} {c}" for c, n in sorted(by_class.items()))
        + f"); the {len(shown)} highest scores"
    )
    for column in ("pair", "side", "class", "score", "box x0 y0 x1 y1 (px)"):
        view.add_column(column, justify="right" if column == "score" else "left")
    for row in shown:
        box = " ".join(f"{row[k]:.0f}" for k in ("x0", "y0", "x1", "y1"))
        view.add_row(row["pair_id"], row["side"], row["class"], f"{row['score']:.2f}", box)
    console.print(view)
    console.print(f"model sha256 {table[0]['model_sha256'][:16]}...")


def print_objects(result: dict, store: str, limit: int = 15) -> None:
    """The objects table of the run (nearest first) and its rejection counts."""
    from schemas import ArtifactRef
    from storage import open_store

    opened = open_store(store)
    objects = opened.read_table(ArtifactRef.from_dict(result["objects"])).to_pylist()
    refused: dict[str, int] = {}
    for row in opened.read_table(ArtifactRef.from_dict(result["match_rejections"])).to_pylist():
        refused[row["reason"]] = refused.get(row["reason"], 0) + row["objects"]
    shown = sorted(objects, key=lambda row: row["range_m"])[:limit]
    view = Table(title=f"objects: {len(objects)} with a distance; the {len(shown)} nearest")
    for column in ("pair", "class", "score", "range m", "IQR m", "X Y Z (rig, m)", "kp", "method"):
        view.add_column(column, justify="left" if column in ("pair", "class") else "right")
    for row in shown:
        xyz = " ".join(f"{row[k]:.2f}" for k in ("x_m", "y_m", "z_m"))
        view.add_row(
            row["pair_id"].split("+")[0],
            row["class"],
            f"{row['score']:.2f}",
            f"{row['range_m']:.3f}",
            f"{row['range_q25_m']:.2f}-{row['range_q75_m']:.2f}",
            xyz,
            str(row["n_keypoints"]),
            row["method"],
        )
    console.print(view)
    dropped = ", ".join(f"{n} {reason.replace('_', ' ')}" for reason, n in sorted(refused.items()))
    console.print(f"objects dropped before triangulation: {dropped or 'none'}")


def nightly(
    drop: DropArgument,
    store: StoreOption,
    pair_window_s: Annotated[
        float, typer.Option(help="Longest left-to-right delay of a stereo pair, seconds.")
    ] = DEFAULT_WINDOW_S,
    detector: Annotated[
        Path | None, typer.Option(help="A detector ONNX model (default: the shipped one).")
    ] = None,
    dask: Annotated[
        str | None,
        typer.Option(
            metavar="ADDRESS",
            help="Run the stages after ingest in parts on a Dask cluster: a scheduler's "
            "address (tcp://HOST:PORT), or local:N for N worker processes here.",
        ),
    ] = None,
    part_pairs: Annotated[
        int | None,
        typer.Option(
            min=1, show_default=False, help="Pairs in each part, with --dask [default: 16]."
        ),
    ] = None,
) -> None:
    """Run the nightly flow on a drop: ingest (products, pairs, quarantine), enhance, detect,
    match and triangulate (each object's distance)."""
    check_drop(drop)
    check_store(store)
    if detector is not None:
        check_input_file(detector, "--detector")
    if dask is not None:
        require_extra("nightly --dask", "dask", "prefect_dask", "distributed")
        from flows.cluster import check_dask_address

        try:
            check_dask_address(dask)
        except ValueError as err:
            fail(str(err))
    try:
        result = run_nightly(
            drop, store, pair_window_s, str(detector) if detector else None, dask, part_pairs
        )
    except Exception as err:  # noqa: BLE001 - whatever failed the run, say what and exit non-zero
        run_failed("nightly run", err)
    print_summary(result, store)
    if nothing_usable(result["counts"]):
        warn_nothing_usable(result["counts"], drop, store)


def demo(
    out: Annotated[
        Path, typer.Option("--out", help="Where to put the demo drop and store.")
    ] = Path("rover-vision-demo"),
    seed: Annotated[int, typer.Option(help="Seed of the generated drop.")] = 0,
) -> None:
    """Generate a small synthetic drop and run the nightly flow on it."""
    drop, store = out / "drop", out / "store"
    check_output_folder(out, "--out")
    check_output_folder(drop, "--out")
    check_store(str(store))
    from synth.generate import SynthOptions, generate

    if not (drop / "nav" / "bundle.xml").exists():
        with console.status("rendering a synthetic drop (1 site, 3 stereo pairs)"):
            # four rays a pixel, as a camera's optics blur: one aliases the regolith texture
            # differently in every view, and placing the frames by SfM (reconstruct) fails
            options = SynthOptions(sites=1, frames=3, seed=seed, preview=True, supersample=True)
            generate(drop, options)
    console.print(
        f"drop:  {drop / 'nav'}  (truth in {drop / 'truth'}, preview {drop / 'preview.png'})"
    )
    try:
        result = run_nightly(str(drop), str(store), DEFAULT_WINDOW_S)
    except Exception as err:  # noqa: BLE001 - as in nightly
        run_failed("nightly run", err)
    print_summary(result, str(store))
    print_detections(result, str(store))
    print_objects(result, str(store))
    console.print(f"inspect: rover-vision store catalog {store}")


def depth(
    drop: DropArgument,
    store: StoreOption,
    method: Annotated[
        str,
        typer.Option(
            help="fused (stereo, and the monocular map where stereo is unsure), stereo or mono."
        ),
    ] = "fused",
    mono: MonoOption = None,
    mono_weights: MonoWeightsOption = None,
    previews: Annotated[
        Path | None,
        typer.Option(
            help="Folder for preview PNGs (default: STORE/../depth-previews for a local store; none on S3)."
        ),
    ] = None,
) -> None:
    """Dense range maps of a drop's left frames: ingest, enhance, detect, match (found in the
    store when the nightly flow ran) and depth, with a preview PNG per frame."""
    check_drop(drop)
    check_store(store)
    if previews is not None:
        check_output_folder(previews, "--previews")
    from tasks.depth import DepthConfig

    try:
        DepthConfig(
            method=method, mono=mono, mono_weights=str(mono_weights) if mono_weights else None
        )
    except ValueError as err:
        fail(str(err))
    if mono_weights is not None and not mono_weights.exists():
        fail(f"{mono_weights}: no such file or folder (--mono-weights)")
    prefect_defaults()
    from flows.depth import depth_maps

    try:
        result = with_progress(
            "depth",
            depth_maps,
            drop=drop,
            store=store,
            method=method,
            mono=mono,
            mono_weights=str(mono_weights) if mono_weights else None,
        )
    except Exception as err:  # noqa: BLE001 - whatever failed the run, say what and exit non-zero
        run_failed("depth run", err)
    folder = previews
    if folder is None and "://" not in store:
        folder = Path(store).parent / "depth-previews"
    print_depth(result, store, folder)


def print_depth(result: dict, store: str, previews: Path | None) -> None:
    """The maps made, a row per frame and map, and the previews written."""
    import cv2

    from rovervision.depth import RangeMap
    from rovervision.depth.preview import preview
    from rovervision.depth.stereo import NEARLY_EMPTY_SHARE
    from schemas import ArtifactRef
    from storage import open_store
    from tasks.readers import decode_image, read_map

    opened = open_store(store)
    rows = opened.read_table(ArtifactRef.from_dict(result["depth"])).to_pylist()
    table = Table(title=f"depth maps ({len(rows)}), store {store}")
    for column in ("frame", "map", "with range", "alignment"):
        table.add_column(column, justify="right" if column == "with range" else "left")
    for row in rows:
        fit = ""
        if row["align_ok"] is not None:
            fit = "ok" if row["align_ok"] else f"flagged: {row['align_reason']}"
            if row["align_residual"] is not None:
                fit += f" ({row['align_inliers']}/{row['align_points']} points, residual {row['align_residual']:.3f})"
        table.add_row(row["product_id"], row["map"], f"{row['valid_share']:.1%}", fit)
    console.print(table)
    for row in rows:
        if row["map"] == "stereo" and row["valid_share"] < NEARLY_EMPTY_SHARE:
            console.print(
                f"[bold yellow]warning:[/bold yellow] {row['product_id']}: stereo measured "
                f"{row['valid_share']:.1%} of the frame (the pair's images or rig do not match)",
                soft_wrap=True,
            )
    if previews is None:
        return
    previews.mkdir(parents=True, exist_ok=True)
    images = {
        r["product_id"]: r
        for r in opened.read_table(ArtifactRef.from_dict(result["enhanced"])).to_pylist()
        if r["side"] == "left"
    }
    for row in rows:
        if row["map"] != "fused" or row["product_id"] not in images:
            continue
        depth_map = RangeMap(read_map(row), read_map(row, "error_m"), read_map(row, "source"))
        path = previews / f"{row['product_id']}.png"
        if not cv2.imwrite(str(path), preview(decode_image(images[row["product_id"]]), depth_map)):
            fail(f"{path}: could not write the preview", 1)
    console.print(f"previews: {previews}")


def _grey_image(path: Path):
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        fail(f"{path}: not a readable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


def perceive(
    left: Annotated[Path, typer.Argument(help="Left NavCam image (PNG).")],
    right: Annotated[Path, typer.Argument(help="Right NavCam image (PNG).")],
    rig: Annotated[
        tuple[Path, Path], typer.Option(help="Left and right camera model files (CAHV family).")
    ],
    units: Annotated[str, typer.Option(help="Length unit of the model files: m or mm.")] = "m",
    detector: Annotated[
        Path | None,
        typer.Option(help="Detector ONNX model (default: the shipped int8 flight build)."),
    ] = None,
    threads: Annotated[int, typer.Option(help="onnxruntime threads.")] = DetectorConfig().threads,
    method: Annotated[
        str,
        typer.Option(help="auto (the shipped network for this rig, else CAHV), cahv or ann."),
    ] = "auto",
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """Detect the objects of one pair and measure their distances (no Prefect, no store)."""
    from rovervision.camera import CameraModelError, StereoRig, image_size_mismatch, read_model
    from rovervision.detect import Detector, DetectorConfig
    from rovervision.distance_net import shipped_network
    from rovervision.perceive import perceive_pair
    from rovervision.shipped import DETECTOR_FLIGHT, shipped_model

    try:
        models = [read_model(path, units=units) for path in rig]  # type: ignore[arg-type]
        stereo = StereoRig(*models)
        model = Detector(
            detector or shipped_model(DETECTOR_FLIGHT), DetectorConfig(threads=threads)
        )
    except (CameraModelError, ValueError, FileNotFoundError) as err:
        fail(str(err))
    images = [_grey_image(left), _grey_image(right)]
    for path, image, camera in zip((left, right), images, models, strict=True):
        problem = image_size_mismatch(camera, (image.shape[1], image.shape[0]))
        if problem:
            fail(f"{path}: {problem}")
    network = shipped_network(stereo.rig_id) if method != "cahv" else None
    if method not in ("auto", "cahv", "ann") or (method == "ann" and network is None):
        fail(f"method {method!r}: no network for this rig, or unknown")
    result = perceive_pair(images[0], images[1], stereo, model, network)
    if as_json:
        rows = [
            {
                k: (None if isinstance(v, float) and math.isnan(v) else v)
                for k, v in asdict(o).items()
            }
            for o in result.objects
        ]
        out = {"objects": rows, "rejected": result.rejected, "milliseconds": result.milliseconds}
        typer.echo(json.dumps(out, indent=2))
        return
    table = Table(title=f"{left.name}: {len(result.objects)} objects (rig frame, metres)")
    for column in (
        "#",
        "class",
        "score",
        "range m",
        "IQR m",
        "X",
        "Y",
        "Z",
        "kp",
        "miss mm",
        "method",
    ):
        table.add_column(column, justify="left" if column == "class" else "right")
    for k, o in enumerate(sorted(result.objects, key=lambda o: o.range_m), 1):
        table.add_row(
            str(k),
            o.cls,
            f"{o.score:.2f}",
            f"{o.range_m:.3f}",
            f"{o.range_q25_m:.2f}-{o.range_q75_m:.2f}",
            f"{o.x_m:.2f}",
            f"{o.y_m:.2f}",
            f"{o.z_m:.2f}",
            str(o.n_keypoints),
            "-" if math.isnan(o.miss_m) else f"{o.miss_m * 1e3:.1f}",
            o.method + (" (beyond training)" if o.beyond_training else ""),
        )
    console.print(table)
    dropped = ", ".join(f"{n} {r.replace('_', ' ')}" for r, n in result.rejected.items() if n)
    detections = sum(map(len, result.detections))
    console.print(f"detections {detections} (left + right); dropped: {dropped or 'none'}")
    console.print(
        "ms: " + ", ".join(f"{stage} {ms:.0f}" for stage, ms in result.milliseconds.items())
    )
