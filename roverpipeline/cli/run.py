"""`rover-vision nightly`, `demo` and `perceive`: the pipeline on a drop, or onboard on a pair."""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from roverpipeline.cli.checks import check_drop, check_input_file, check_output_folder, check_store
from roverpipeline.cli.common import (
    Column,
    DropArgument,
    JsonFlag,
    MonoOption,
    MonoWeightsOption,
    Output,
    StoreOption,
    console,
    fail,
    prefect_defaults,
    progress_bars,
    require_extra,
    rows_table,
    run_failed,
)
from rovervision.archive.pairing import DEFAULT_WINDOW_S
from rovervision.detect import DetectorConfig

if TYPE_CHECKING:
    from rovervision.distances import ObjectDistance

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
    from roverpipeline.flows.nightly import nightly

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
    from roverpipeline.tasks.progress import add_listener, remove_listener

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


# the outcomes table shows reports.sections.outcome_rows: (label, count)
OUTCOME_COLUMNS = (
    Column("outcome", lambda row: row[0]),
    Column("count", lambda row: str(row[1]), "right"),
)


def print_summary(out: Output, result: dict, store: str) -> None:
    """The run's outcome counts (in the JSON by name, every main one there even at 0), its
    store and report."""
    from roverpipeline.reports.sections import MAIN_COUNTS, outcome_rows

    counts = {**dict.fromkeys(MAIN_COUNTS, 0), **result["counts"]}
    title = "nightly run"
    if result["reused"]:
        title = "drop already ingested: nothing written; outcomes of the run that ingested it"
    out.put("reused", result["reused"])
    out.put("counts", counts)
    out.show(rows_table(title, OUTCOME_COLUMNS, outcome_rows(counts)))
    out.put("store", store)
    out.put("products_key", result["products"]["key"])
    out.put("pairs_key", result["pairs"]["key"])
    out.show(
        f"store: {store}  (products {result['products']['key']}, pairs {result['pairs']['key']})"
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


DETECTION_COLUMNS = (
    Column("pair", lambda row: row["pair_id"]),
    Column("side", lambda row: row["side"]),
    Column("class", lambda row: row["class"]),
    Column("score", lambda row: f"{row['score']:.2f}", "right"),
    Column("box x0 y0 x1 y1 (px)", lambda row: " ".join(f"{v:.0f}" for v in row["box_px"])),
)
OBJECT_COLUMNS = (
    Column("pair", lambda row: row["pair_id"].split("+")[0]),
    Column("class", lambda row: row["class"]),
    Column("score", lambda row: f"{row['score']:.2f}", "right"),
    Column("range m", lambda row: f"{row['range_m']:.3f}", "right"),
    Column("IQR m", lambda row: f"{row['range_q25_m']:.2f}-{row['range_q75_m']:.2f}", "right"),
    Column(
        "X Y Z (rig, m)",
        lambda row: " ".join(f"{row[k]:.2f}" for k in ("x_m", "y_m", "z_m")),
        "right",
    ),
    Column("kp", lambda row: str(row["n_keypoints"]), "right"),
    Column("method", lambda row: row["method"], "right"),
)
OBJECT_KEYS = (
    "pair_id",
    "object",
    "class",
    "score",
    "range_m",
    "range_q25_m",
    "range_q75_m",
    "x_m",
    "y_m",
    "z_m",
    "n_keypoints",
    "method",
)


def print_detections(out: Output, result: dict, store: str, limit: int = 15) -> None:
    """The detections table of the run: counts by class, then the highest-scoring boxes (the
    JSON holds every box)."""
    from roverpipeline.schemas import ArtifactRef
    from roverpipeline.storage import open_store

    table = open_store(store).read_table(ArtifactRef.from_dict(result["detections"])).to_pylist()
    rows = [
        {
            **{k: row[k] for k in ("pair_id", "side", "product_id", "class", "score")},
            "box_px": [row[k] for k in ("x0", "y0", "x1", "y1")],
        }
        for row in sorted(table, key=lambda row: -row["score"])
    ]
    by_class: dict[str, int] = {}
    for row in rows:
        by_class[row["class"]] = by_class.get(row["class"], 0) + 1
    out.put("detections_by_class", dict(sorted(by_class.items())))
    if not rows:
        out.put("detections", rows)
        out.show("detections: none")
        return
    title = (
        f"detections: {len(rows)} ("
        + ", ".join(f"{n} {c}" for c, n in sorted(by_class.items()))
        + f"); the {min(len(rows), limit)} highest scores"
    )
    out.table("detections", rows, DETECTION_COLUMNS, title, limit)
    sha = table[0]["model_sha256"]
    out.fact("detector_sha256", sha, f"model sha256 {sha[:16]}...")


def print_objects(out: Output, result: dict, store: str, limit: int = 15) -> None:
    """The objects table of the run, nearest first (the JSON holds every object), and its
    rejection counts."""
    from roverpipeline.schemas import ArtifactRef
    from roverpipeline.storage import open_store

    opened = open_store(store)
    objects = opened.read_table(ArtifactRef.from_dict(result["objects"])).to_pylist()
    refused: dict[str, int] = {}
    for row in opened.read_table(ArtifactRef.from_dict(result["match_rejections"])).to_pylist():
        refused[row["reason"]] = refused.get(row["reason"], 0) + row["objects"]
    rows = [{k: row[k] for k in OBJECT_KEYS} for row in sorted(objects, key=lambda r: r["range_m"])]
    title = f"objects: {len(rows)} with a distance; the {min(len(rows), limit)} nearest"
    out.table("objects", rows, OBJECT_COLUMNS, title, limit)
    dropped = ", ".join(f"{n} {reason.replace('_', ' ')}" for reason, n in sorted(refused.items()))
    out.fact(
        "objects_dropped",
        dict(sorted(refused.items())),
        f"objects dropped before triangulation: {dropped or 'none'}",
    )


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
    as_json: JsonFlag = False,
) -> None:
    """Run the nightly flow on a drop: ingest (products, pairs, quarantine), enhance, detect,
    match and triangulate (each object's distance)."""
    check_drop(drop)
    check_store(store)
    if detector is not None:
        check_input_file(detector, "--detector")
    if dask is not None:
        require_extra("nightly --dask", "dask", "prefect_dask", "distributed")
        from roverpipeline.flows.cluster import check_dask_address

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
    out = Output(as_json)
    print_summary(out, result, store)
    out.done()
    if nothing_usable(result["counts"]):
        warn_nothing_usable(result["counts"], drop, store)


def demo(
    out: Annotated[
        Path, typer.Option("--out", help="Where to put the demo drop and store.")
    ] = Path("rover-vision-demo"),
    seed: Annotated[int, typer.Option(help="Seed of the generated drop.")] = 0,
    as_json: JsonFlag = False,
) -> None:
    """Generate a small synthetic drop and run the nightly flow on it (the tables show the 15
    highest-scoring detections and nearest objects; --json holds them all)."""
    drop, store = out / "drop", out / "store"
    check_output_folder(out, "--out")
    check_output_folder(drop, "--out")
    check_store(str(store))
    from roverpipeline.synth.generate import SynthOptions, generate

    if not (drop / "nav" / "bundle.xml").exists():
        with console.status("rendering a synthetic drop (1 site, 3 stereo pairs)"):
            # four rays a pixel, as a camera's optics blur: one aliases the regolith texture
            # differently in every view, and placing the frames by SfM (reconstruct) fails
            options = SynthOptions(sites=1, frames=3, seed=seed, preview=True, supersample=True)
            generate(drop, options)
    out = Output(as_json)
    out.put("drop", drop / "nav")
    out.put("truth", drop / "truth")
    out.put("preview", drop / "preview.png")
    out.show(f"drop:  {drop / 'nav'}  (truth in {drop / 'truth'}, preview {drop / 'preview.png'})")
    try:
        result = run_nightly(str(drop), str(store), DEFAULT_WINDOW_S)
    except Exception as err:  # noqa: BLE001 - as in nightly
        run_failed("nightly run", err)
    print_summary(out, result, str(store))
    print_detections(out, result, str(store))
    print_objects(out, result, str(store))
    out.show(f"inspect: rover-vision store catalog {store}")
    out.done()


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
    as_json: JsonFlag = False,
) -> None:
    """Dense range maps of a drop's left frames: ingest, enhance, detect, match (found in the
    store when the nightly flow ran) and depth, with a preview PNG per frame."""
    check_drop(drop)
    check_store(store)
    if previews is not None:
        check_output_folder(previews, "--previews")
    from roverpipeline.tasks.depth import DepthConfig

    try:
        DepthConfig(
            method=method, mono=mono, mono_weights=str(mono_weights) if mono_weights else None
        )
    except ValueError as err:
        fail(str(err))
    if mono_weights is not None and not mono_weights.exists():
        fail(f"{mono_weights}: no such file or folder (--mono-weights)")
    prefect_defaults()
    from roverpipeline.flows.depth import depth_maps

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
    out = Output(as_json)
    print_depth(out, result, store, folder)
    out.done()


def _alignment(row: dict) -> str:
    """How a monocular map's fit to stereo went, in words ("" for a map that was not fitted)."""
    if row["align_ok"] is None:
        return ""
    fit = "ok" if row["align_ok"] else f"flagged: {row['align_reason']}"
    if row["align_residual"] is not None:
        fit += f" ({row['align_inliers']}/{row['align_points']} points, residual {row['align_residual']:.3f})"
    return fit


DEPTH_COLUMNS = (
    Column("frame", lambda row: row["product_id"]),
    Column("map", lambda row: row["map"]),
    Column("with range", lambda row: f"{row['valid_share']:.1%}", "right"),
    Column("alignment", _alignment),
)
DEPTH_KEYS = (
    "pair_id",
    "product_id",
    "map",
    "valid_share",
    "align_ok",
    "align_reason",
    "align_points",
    "align_inliers",
    "align_residual",
)


def print_depth(out: Output, result: dict, store: str, previews: Path | None) -> None:
    """The maps made, a row per frame and map, and the previews written."""
    import cv2

    from roverpipeline.schemas import ArtifactRef
    from roverpipeline.storage import open_store
    from roverpipeline.tasks.readers import decode_image, read_map
    from rovervision.depth import RangeMap
    from rovervision.depth.preview import preview
    from rovervision.depth.stereo import NEARLY_EMPTY_SHARE

    opened = open_store(store)
    rows = opened.read_table(ArtifactRef.from_dict(result["depth"])).to_pylist()
    out.put("store", store)
    out.table(
        "maps",
        [{k: row[k] for k in DEPTH_KEYS} for row in rows],
        DEPTH_COLUMNS,
        f"depth maps ({len(rows)}), store {store}",
    )
    out.put("previews", previews)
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
    out.show(f"previews: {previews}")


PERCEIVE_COLUMNS = (
    Column("#", lambda row: str(row["rank"]), "right"),
    Column("class", lambda row: row["class"]),
    Column("score", lambda row: f"{row['score']:.2f}", "right"),
    Column("range m", lambda row: f"{row['range_m']:.3f}", "right"),
    Column("IQR m", lambda row: f"{row['range_q25_m']:.2f}-{row['range_q75_m']:.2f}", "right"),
    Column("X", lambda row: f"{row['x_m']:.2f}", "right"),
    Column("Y", lambda row: f"{row['y_m']:.2f}", "right"),
    Column("Z", lambda row: f"{row['z_m']:.2f}", "right"),
    Column("kp", lambda row: str(row["n_keypoints"]), "right"),
    Column(
        "miss mm",
        lambda row: "-" if math.isnan(row["miss_m"]) else f"{row['miss_m'] * 1e3:.1f}",
        "right",
    ),
    Column(
        "method",
        lambda row: row["method"] + (" (beyond training)" if row["beyond_training"] else ""),
        "right",
    ),
)


def _object_row(rank: int, found: ObjectDistance) -> dict:
    """An object of the onboard chain, its fields named as the store's objects table names
    them (`class`), with its rank by range."""
    row = asdict(found)
    return {"rank": rank, "class": row.pop("cls"), **row}


def _grey_image(path: Path):
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        fail(f"{path}: not a readable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


# --rig files read as product labels, their model taken from the label: the Mars 2020 feed's
# JSON, PDS3 labels (a PDS4 label's model is the drop's calibration file: give that)
_LABELS_WITH_MODELS = (".json", ".lbl", ".img")


def _camera_model(path: Path, units: str):
    """A --rig file's camera model: a CAHV-family model file (in `units`), or a product label
    that carries one (in metres, as labels give it), read as ingest reads it."""
    from rovervision.camera import read_model

    if path.suffix.lower() not in _LABELS_WITH_MODELS:
        return read_model(path, units=units)  # type: ignore[arg-type]
    from roverpipeline.storage.drops import open_drop
    from rovervision.archive.readers import read_product
    from rovervision.archive.records import NotAProduct, ProductError

    try:
        return read_product(path.name, open_drop(str(path.parent)), {}, {}).model
    except (ProductError, NotAProduct) as err:
        raise ValueError(f"{path}: {err}") from None


def perceive(
    left: Annotated[Path, typer.Argument(help="Left NavCam image (PNG).")],
    right: Annotated[Path, typer.Argument(help="Right NavCam image (PNG).")],
    rig: Annotated[
        tuple[Path, Path],
        typer.Option(
            help="Left and right camera models: CAHV-family model files, or the images' "
            "labels that carry them (Mars 2020 feed JSON, PDS3 .LBL)."
        ),
    ],
    units: Annotated[str, typer.Option(help="Length unit of the model files: m or mm.")] = "m",
    detector: Annotated[
        Path | None,
        typer.Option(help="Detector ONNX model (default: the shipped int8 flight build)."),
    ] = None,
    threads: Annotated[int, typer.Option(help="onnxruntime threads.")] = DetectorConfig().threads,
    method: Annotated[
        str,
        typer.Option(help="auto (the shipped network for this rig, else CAHV), cahv or network."),
    ] = "auto",
    as_json: JsonFlag = False,
) -> None:
    """Detect the objects of one pair and measure their distances (no Prefect, no store)."""
    from rovervision.camera import CameraModelError, StereoRig, image_size_mismatch
    from rovervision.detect import Detector, DetectorConfig
    from rovervision.distance_net import shipped_network
    from rovervision.perceive import perceive_pair
    from rovervision.shipped import DETECTOR_FLIGHT, shipped_model

    try:
        models = [_camera_model(path, units) for path in rig]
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
    if method not in ("auto", "cahv", "network") or (method == "network" and network is None):
        fail(f"method {method!r}: no network for this rig, or unknown")
    result = perceive_pair(images[0], images[1], stereo, model, network)
    nearest = sorted(result.objects, key=lambda o: o.range_m)
    rows = [_object_row(rank, found) for rank, found in enumerate(nearest, 1)]
    out = Output(as_json)
    out.table(
        "objects", rows, PERCEIVE_COLUMNS, f"{left.name}: {len(rows)} objects (rig frame, metres)"
    )
    dropped = ", ".join(f"{n} {r.replace('_', ' ')}" for r, n in result.rejected.items() if n)
    detections = sum(map(len, result.detections))
    out.fact(
        "rejected",
        result.rejected,
        f"detections {detections} (left + right); dropped: {dropped or 'none'}",
    )
    out.fact(
        "milliseconds",
        result.milliseconds,
        "ms: " + ", ".join(f"{stage} {ms:.0f}" for stage, ms in result.milliseconds.items()),
    )
    out.done()
