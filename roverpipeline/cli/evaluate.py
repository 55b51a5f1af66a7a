"""`rover-vision eval-detector` and `eval-distances`: score the models on labelled images."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from roverpipeline.cli.checks import (
    check_drop,
    check_input_file,
    check_input_folder,
    check_output_file,
    check_output_folder,
    check_store,
)
from roverpipeline.cli.common import (
    SCORE_NAMES,
    STDOUT,
    Column,
    JsonFlag,
    MonoOption,
    MonoWeightsOption,
    Output,
    console,
    fail,
    json_file_option,
    prefect_defaults,
    print_json,
    score_cell,
)
from rovervision.detect import DetectorConfig


def print_scores(scores: dict, title: str) -> None:
    table = Table(title=title)
    for column in ("class", "boxes", *SCORE_NAMES.values()):
        table.add_column(column, justify="left" if column == "class" else "right")
    for name, four in scores["per_class"].items():
        table.add_row(
            name,
            str(scores["n_truth"][name]),
            *(score_cell(four[k]) for k in SCORE_NAMES),
        )
    table.add_row(
        "all",
        str(sum(scores["n_truth"].values())),
        *(score_cell(scores[k]) for k in SCORE_NAMES),
    )
    console.print(table)
    if "by_size" in scores:
        print_size_bands(scores)
    console.print(
        f"precision and recall at score >= {scores['score_threshold']}; "
        f"model sha256 {scores['model_sha256'][:16]}..."
    )


def print_size_bands(scores: dict) -> None:
    """mAP50 by box area at the model input, the bands of scores['size_bands_px2']."""
    table = Table(title="mAP50 by size (box area at the model input)")
    classes = list(scores["per_class"])
    for column in ("size", "px^2", "boxes", "all", *classes):
        table.add_column(column, justify="left" if column == "size" else "right")
    for band, entry in scores["by_size"].items():
        lo, hi = scores["size_bands_px2"][band]
        table.add_row(
            band,
            f"{lo:g}-{hi:g}" if hi is not None else f">= {lo:g}",
            str(entry["n_truth"]),
            score_cell(entry["map50"]),
            *(score_cell(entry["per_class"][c]["map50"]) for c in classes),
        )
    console.print(table)


def eval_detector(
    json_out: Annotated[Path, json_file_option("the scores")],
    model: Annotated[
        Path | None, typer.Option(help="The detector ONNX model (default: the shipped one).")
    ] = None,
    coco: Annotated[
        Path | None,
        typer.Option(help="A COCO split folder (_annotations.coco.json beside its images)."),
    ] = None,
    synth: Annotated[
        list[Path] | None,
        typer.Option(help="A `rover-vision synth` output folder (its held-out sites); repeatable."),
    ] = None,
    split: Annotated[str, typer.Option(help="Which split of --synth to score.")] = "test",
    overlay: Annotated[
        Path | None, typer.Option(help="Write each image with true and predicted boxes here.")
    ] = None,
    score_threshold: Annotated[
        float, typer.Option(help="Operating threshold for precision, recall and overlays.")
    ] = DetectorConfig().score_threshold,
    iou: Annotated[
        float, typer.Option(help="Class-wise NMS overlap.")
    ] = DetectorConfig().iou_threshold,
    threads: Annotated[
        int | None, typer.Option(help="onnxruntime threads (default: the detect stage's).")
    ] = None,
) -> None:
    """Score a detector: mAP50, mAP50-95, precision and recall, overall and per class."""
    from roverpipeline.training.eval_detector import (
        coco_images,
        evaluate_model,
        json_safe,
        synth_images,
    )
    from rovervision.shipped import DETECTOR, shipped_model

    if (coco is None) == (not synth):
        fail("give exactly one of --coco DIR and --synth DIR")
    if json_out != STDOUT:
        check_output_file(json_out, "--json")
    if overlay is not None:
        check_output_folder(overlay, "--overlay")
    try:
        if threads is None:
            from roverpipeline.tasks.detect import DetectConfig

            threads = DetectConfig().detector.threads
        model_path = model or shipped_model(DETECTOR)
        images = coco_images(coco) if coco else [i for d in synth for i in synth_images(d, split)]
        with console.status(f"detecting in {len(images)} images"):
            scores = evaluate_model(
                model_path,
                images,
                score_threshold=score_threshold,
                iou_threshold=iou,
                threads=threads,
                overlay=overlay,
            )
    except (OSError, ValueError) as err:  # a missing or unwritable file, bad input
        fail(str(err))
    data = str(coco) if coco else " + ".join(map(str, synth))
    scores = {**scores, "model": model_path.name, "data": data, "split": split}
    if json_out == STDOUT:
        print_json(scores)
        return
    json_out.parent.mkdir(parents=True, exist_ok=True)
    json_out.write_text(json.dumps(json_safe(scores), indent=2, allow_nan=False) + "\n")
    print_scores(scores, f"{model_path.name} on {data}")
    console.print(f"scores: {json_out}" + (f"  overlays: {overlay}" if overlay else ""))


def eval_distances(
    drop: Annotated[str, typer.Option(help="A synthetic drop (folder holding nav/).")],
    truth: Annotated[Path, typer.Option(help="Its truth folder (DROP/truth).")],
    store: Annotated[str, typer.Option(help="The artifact store to run the flows into.")],
    json_out: Annotated[Path, json_file_option("the figures")],
    plots: Annotated[
        Path | None,
        typer.Option(
            help="Folder for the PNG plots (default: beside the JSON; none with --json -)."
        ),
    ] = None,
    paper: Annotated[
        Path | None, typer.Option(help="The paper network (default: the shipped one).")
    ] = None,
    physics: Annotated[
        Path | None, typer.Option(help="The physics-informed one (default: the shipped one).")
    ] = None,
    pairs: Annotated[
        str,
        typer.Option(
            help="Held-out pairs: 'test' (the drop's test split) or 'all' (a drop the networks never saw)."
        ),
    ] = "test",
) -> None:
    """Score CAHV and both networks on a synthetic drop's held-out pairs (1-10 m), and per
    band of true range beside the rig's stereo limit."""
    if pairs not in ("test", "all"):
        fail(f"--pairs is test or all, not {pairs!r}")
    check_drop(drop, "--drop")
    check_input_folder(truth, "--truth")
    check_store(store)
    if json_out != STDOUT:
        check_output_file(json_out, "--json")
    if plots is not None:
        check_output_folder(plots, "--plots")
    for path, option in ((paper, "--paper"), (physics, "--physics")):
        if path is not None:
            check_input_file(path, option)
    from rovervision.shipped import shipped_model

    prefect_defaults()
    from roverpipeline.flows.nightly import nightly
    from roverpipeline.flows.training_set import training_set
    from roverpipeline.schemas import ArtifactRef
    from roverpipeline.storage import open_store
    from roverpipeline.training.eval_detector import json_safe
    from roverpipeline.training.eval_distances import NoHeldOutPairs, evaluate

    try:
        networks = {
            "paper": paper or shipped_model("distance-paper.onnx"),
            "physics": physics or shipped_model("distance-physics.onnx"),
        }
        with console.status(f"running the nightly and training-set flows on {drop}"):
            night = nightly(drop=drop, store=store)
            built = training_set(drop=drop, store=store, truth=str(truth))
        summary, arrays = evaluate(
            open_store(store),
            ArtifactRef.from_dict(built["training_set"]),
            ArtifactRef.from_dict(night["objects"]),
            ArtifactRef.from_dict(night["matches"]),
            truth,
            networks,
            ("test",) if pairs == "test" else ("train", "val", "test"),
        )
    except NoHeldOutPairs as err:
        hint = "; give --pairs all if the networks never saw this drop" if pairs == "test" else ""
        fail(f"{drop}: no held-out pair: {err}{hint}")
    except (FileNotFoundError, LookupError, ValueError) as err:
        fail(str(err))
    if json_out == STDOUT:
        if plots is not None:
            draw_distance_plots(arrays, plots)
        print_json(summary)
        return
    json_out.parent.mkdir(parents=True, exist_ok=True)
    json_out.write_text(json.dumps(json_safe(summary), indent=2, allow_nan=False) + "\n")
    drawn = draw_distance_plots(arrays, plots or json_out.parent)
    table = Table(title=f"distances on the held-out pairs of {drop}, 1-10 m")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for name, value in summary.items():
        if name != "bands":
            table.add_row(name, str(value if not isinstance(value, float) else f"{value:.4f}"))
    console.print(table)
    print_distance_bands(summary)
    console.print(f"scores: {json_out}; plots: {', '.join(str(p) for p in drawn) or 'none'}")


def draw_distance_plots(arrays: dict, folder: Path) -> list[Path]:
    """The two PNG plots of eval-distances into `folder`; returns those drawn (a plot with
    no finite distance is skipped, and said so)."""
    from roverpipeline.training.distance_plots import plot_error_by_distance, plot_true_vs_predicted

    folder.mkdir(parents=True, exist_ok=True)
    made = {
        plot.__name__.removeprefix("plot_"): plot(arrays, folder)
        for plot in (plot_true_vs_predicted, plot_error_by_distance)
    }
    skipped = [name for name, path in made.items() if path is None]
    if skipped:
        console.print(f"{folder}: no finite distances to draw, skipped {', '.join(skipped)}")
    return [path for path in made.values() if path is not None]


# The band table's rows: label, and the key of each band's median it shows.
BAND_ROWS = {
    "paper vs CAHV cm": "paper_vs_cahv_median_cm",
    "physics vs CAHV cm": "physics_vs_cahv_median_cm",
    "CAHV vs truth cm": "cahv_vs_truth_median_cm",
    "paper vs truth cm": "paper_vs_truth_median_cm",
    "physics vs truth cm": "physics_vs_truth_median_cm",
    "CAHV vs truth %": "cahv_vs_truth_median_pct",
    "objects vs truth %": "objects_vs_truth_median_pct",
}


def print_distance_bands(summary: dict) -> None:
    """The median errors per band of true range beside the rig's stereo limit, so a far
    band's figure is read against what the rig can do there, not against the near field's.
    A column a band, so that it fits a terminal of 80 columns."""
    bands = summary["bands"]
    table = Table(title=f"by true range (sigma_d {summary['sigma_d_px']:g} px)")
    table.add_column("figure (medians)")
    for band in bands:
        table.add_column("{:g}-{:g} m".format(*band["band_m"]), justify="right")
    table.add_row("keypoints", *(str(band["n_points"]) for band in bands))
    for label, key in BAND_ROWS.items():
        table.add_row(label, *(score_cell(band[key]) for band in bands))
    table.add_row("objects", *(str(band["n_objects"]) for band in bands))
    table.add_row(
        "stereo limit cm, edges",
        *("-".join(f"{v:.2f}" for v in band["stereo_limit_cm_at_edges"]) for band in bands),
    )
    console.print(table)
    console.print("stereo limit: Z^2 sigma_d / (f B) at each band's edges, the rig's f and B")


def eval_depth(
    drop: Annotated[str, typer.Option(help="A synthetic drop (folder holding nav/).")],
    truth: Annotated[Path, typer.Option(help="Its truth folder (DROP/truth).")],
    store: Annotated[str, typer.Option(help="The artifact store to run the flows into.")],
    json_out: Annotated[Path, json_file_option("the figures")],
    method: Annotated[str, typer.Option(help="fused, stereo or mono (as `depth`).")] = "fused",
    mono: MonoOption = None,
    mono_weights: MonoWeightsOption = None,
) -> None:
    """Score the depth stage's maps against a synthetic drop's true ranges, 1-10 m and by band;
    error maps and the error-by-range plot beside the JSON (none with --json -)."""
    check_drop(drop, "--drop")
    if not (truth / "options.json").is_file():
        fail(f"{truth}: not a synthetic drop's truth folder (no options.json)")
    check_store(store)
    if json_out != STDOUT:
        check_output_file(json_out, "--json")
    prefect_defaults()
    from roverpipeline.flows.depth import depth_maps
    from roverpipeline.schemas import ArtifactRef
    from roverpipeline.storage import open_store
    from roverpipeline.training.eval_depth import evaluate, plot_error_by_range
    from roverpipeline.training.eval_detector import json_safe

    weights = str(mono_weights) if mono_weights else None
    try:
        with console.status(f"running the depth flow on {drop}"):
            made = depth_maps(
                drop=drop, store=store, method=method, mono=mono, mono_weights=weights
            )
        folder = json_out.parent
        error_maps = None if json_out == STDOUT else folder / "depth-errors"
        summary = evaluate(
            open_store(store), ArtifactRef.from_dict(made["depth"]), truth, error_maps
        )
    except (FileNotFoundError, LookupError, ValueError) as err:
        fail(str(err))
    if json_out == STDOUT:
        print_json(summary)
        return
    json_out.parent.mkdir(parents=True, exist_ok=True)
    json_out.write_text(json.dumps(json_safe(summary), indent=2, allow_nan=False) + "\n")
    plot = plot_error_by_range(summary, folder / "depth_error_by_range.png")
    table = Table(title=f"depth of {summary['n_frames']} frames of {drop}, 1-10 m and by band")
    for column in ("band m", "map", "AbsRel", "RMSE m", "delta<1.25", "completeness"):
        table.add_column(column, justify="left" if column in ("band m", "map") else "right")
    for name, scores in summary["maps"].items():
        for label, entry in [("1-10", scores["main"])] + [
            (f"{b['band_m'][0]:g}-{b['band_m'][1]:g}", b) for b in scores["bands"]
        ]:
            table.add_row(
                label,
                name,
                score_cell(entry["abs_rel"]),
                score_cell(entry["rmse_m"]),
                score_cell(entry["delta1"]),
                score_cell(entry["completeness"]),
            )
    console.print(table)
    console.print(f"scores: {json_out}; error maps: {folder / 'depth-errors'}; plot: {plot}")


def _object_heights(row: dict) -> str:
    low, high = row["object_height_min_m"], row["object_height_max_m"]
    return "-" if low is None else f"{low:.2f} to {high:.2f}"


GROUND_COLUMNS = (
    Column("pair", lambda row: row["pair_id"]),
    Column("keypoints", lambda row: str(row["keypoints"]), "right"),
    Column(
        "on plane",
        lambda row: str(row["on_plane"]) if row["ground_ok"] else row["reason"],
        "right",
    ),
    Column("camera height m", lambda row: f"{row['camera_height_m']:.3f}", "right"),
    Column("tilt deg", lambda row: f"{row['tilt_deg']:.1f}", "right"),
    Column("baseline m", lambda row: f"{row['baseline_m']:.4f}", "right"),
    Column("objects", lambda row: str(row["objects"]), "right"),
    Column("object heights m", _object_heights, "right"),
)


def check_geometry(
    store: Annotated[str, typer.Option(help="The artifact store the nightly flow wrote.")],
    pair: Annotated[str | None, typer.Option(help="One pair's id (default: every pair).")] = None,
    as_json: JsonFlag = False,
) -> None:
    """Whether each pair's camera models and matches agree with the ground it stands on: the
    left camera's height above the plane of the pair's keypoints, the plane's tilt from the
    rig frame's x-y plane, and the heights of the pair's objects above it."""
    check_store(store, must_exist=True)
    import numpy as np

    from roverpipeline.storage import open_store
    from roverpipeline.tasks.readers import decode_image, pair_rigs
    from rovervision.ground import check_ground

    opened = open_store(store)
    rigs, images, objects = {}, {}, {}
    for stage, into in (("pairs", None), ("enhance", images), ("triangulate", objects)):
        for manifest in opened.catalog(stage).to_pylist():
            ref = opened.ref(stage, manifest["key"])
            if into is None:
                rigs |= pair_rigs(opened, ref)
                continue
            for row in opened.read_table(ref).to_pylist():
                if pair in (None, row["pair_id"]):
                    into.setdefault(row["pair_id"], []).append(row)
    wanted = [p for p in sorted(images) if rigs.get(p) is not None]
    if pair is not None and pair not in wanted:
        fail(f"{store}: no pair {pair!r} with its images and camera models")
    rows = []
    for pair_id in wanted:
        sides = sorted(images[pair_id], key=lambda r: r["side"])
        if len(sides) != 2:
            continue
        rig = rigs[pair_id]
        ground = check_ground(decode_image(sides[0]), decode_image(sides[1]), rig)
        found = objects.get(pair_id, [])
        heights = [None, None]
        if ground.ok and found:
            points = np.array([[o["x_m"], o["y_m"], o["z_m"]] for o in found])
            above = ground.height_above(points, rig.left.center)
            heights = [float(above.min()), float(above.max())]
        rows.append(
            {
                "pair_id": pair_id,
                "keypoints": ground.n_points,
                "ground_ok": ground.ok,
                "on_plane": ground.n_inliers if ground.ok else None,
                "reason": ground.reason,
                "camera_height_m": ground.camera_height_m,
                "tilt_deg": ground.tilt_deg,
                "baseline_m": ground.baseline_m,
                "objects": len(found),
                "object_height_min_m": heights[0],
                "object_height_max_m": heights[1],
            }
        )
    out = Output(as_json)
    out.put("store", store)
    out.table("pairs", rows, GROUND_COLUMNS, f"ground under the pairs of {store}")
    out.done()
