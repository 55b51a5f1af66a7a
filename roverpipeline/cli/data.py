"""`rover-vision synth`, `convert-coco` and `build-training-set`: the data the models learn from.

The synth options' defaults and rig kinds are written out, not read from `SynthOptions` and
synth.rigs: those modules import Open3D, numpy and OpenCV, which `--help` should not wait for.
tests/test_cli.py holds them equal.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from roverpipeline.cli.checks import (
    check_drop,
    check_input_folder,
    check_output_file,
    check_output_folder,
    check_store,
)
from roverpipeline.cli.common import (
    STDOUT,
    Column,
    console,
    fail,
    json_file_option,
    prefect_defaults,
    print_json,
    progress_bars,
    rows_table,
    run_failed,
)
from roverpipeline.synth.rigs import RIG_KINDS


def synth(
    out: Annotated[
        Path,
        typer.Option("--out", help="Folder to write DIR/nav (the drop), DIR/truth and DIR/yolo."),
    ],
    sites: Annotated[int, typer.Option(help="Landing sites (one terrain each).", min=1)] = 2,
    frames: Annotated[
        int, typer.Option(help="Stereo pairs per site, along the rover's path.", min=1)
    ] = 4,
    seed: Annotated[int, typer.Option(help="Same seed and options, same bytes.")] = 0,
    size: Annotated[tuple[int, int], typer.Option(help="Image width and height.")] = (1024, 1024),
    rig: Annotated[str, typer.Option(help=f"Camera rig: {', '.join(RIG_KINDS)}.")] = "isro",
    preview: Annotated[
        bool, typer.Option(help="Also write DIR/preview.png, the left images with truth boxes.")
    ] = False,
    supersample: Annotated[
        bool, typer.Option(help="Four rays a pixel for the picture (slower).")
    ] = False,
) -> None:
    """Render a synthetic NavCam archive drop, laid out as ISRO's, with exact truth beside it."""
    if rig not in RIG_KINDS:
        fail(f"unknown rig {rig!r}; choose one of {', '.join(RIG_KINDS)}")
    check_output_folder(out, "--out")
    from roverpipeline.synth.generate import SynthOptions, generate

    try:
        options = SynthOptions(
            sites=sites,
            frames=frames,
            seed=seed,
            size=tuple(size),
            rig=rig,
            preview=preview,
            supersample=supersample,
        )
    except ValueError as err:
        fail(str(err))
    with progress_bars() as progress:
        task = progress.add_task("rendering pairs", total=sites * frames)
        result = generate(
            out, options, progress=lambda done, total: progress.update(task, completed=done)
        )
    console.print(f"wrote {result.pairs} stereo pairs ({result.objects} object views) to {out}")
    console.print(f"  drop:  {result.drop}")
    console.print(f"  truth: {result.truth}")
    console.print(f"  yolo:  {out / 'yolo' / 'data.yaml'}")
    if preview:
        console.print(f"  preview: {out / 'preview.png'}")


def convert_coco(
    coco: Annotated[
        Path, typer.Option(help="A COCO export with train/, valid/ and test/ folders.")
    ],
    out: Annotated[Path, typer.Option(help="Where to write the grey YOLO dataset.")],
) -> None:
    """Convert labelled lunar images (COCO) into a grey YOLO dataset with the detector's classes."""
    check_output_folder(out, "--out")
    from roverpipeline.training.detector_dataset import DROPPED, convert_coco

    try:
        report = convert_coco(coco, out)
    except (OSError, ValueError) as err:  # a missing or unwritable file, bad input
        fail(str(err))
    for split, count in report.images.items():
        boxes = ", ".join(f"{n} {c}" for c, n in report.boxes.get(split, {}).items())
        console.print(f"{split}: {count} images; {boxes}")
    console.print(f"dropped: {report.dropped} ({', '.join(DROPPED)} are areas, not objects)")
    console.print(f"data: {out / 'data.yaml'}")


def _iso_date(text: str | None, option: str) -> str | None:
    """`text` as a YYYY-MM-DD date, or the command ends with a one-line error."""
    if text is None:
        return None
    from datetime import date

    try:
        return date.fromisoformat(text).isoformat()
    except ValueError:
        fail(f"{option} {text!r}: not a date; write YYYY-MM-DD")


def _store_rigs(store: str) -> list[str]:
    """The rig ids of the pairs the store holds; the command ends if it holds no pair."""
    from roverpipeline.schemas import PAIRS
    from roverpipeline.storage import open_store

    opened = open_store(store)
    rigs: set[str] = set()
    manifests = [
        m for m in opened.catalog("pairs").to_pylist() if m["schema_version"] == PAIRS.version
    ]
    for manifest in manifests:
        table = opened.read_table(opened.ref("pairs", manifest["key"]), columns=["rig_id"])
        rigs |= {rig for rig in table.column("rig_id").to_pylist() if rig}
    if not manifests:
        fail(f"{store}: the store holds no pairs; ingest a drop first (nightly, or --drop)")
    return sorted(rigs)


SPLIT_COLUMNS = (
    Column("rig", lambda row: row["rig_id"][:12]),
    Column("set", lambda row: row["key"][:12]),
    Column("split", lambda row: row["split"]),
    *(
        Column(header, lambda row, key=key: str(row[key]), "right")
        for header, key in (
            ("pairs", "pairs"),
            ("keypoints", "keypoints"),
            ("new pairs", "new_pairs"),
        )
    ),
)


def _split_rows(result: dict) -> list[dict]:
    """A row a rig's split, from the flow's summary (the JSON), then the totals'."""
    rows = [
        {"rig_id": rig_id, "key": built["training_set"]["key"], "split": name, **counts}
        for rig_id, built in result["rigs"].items()
        for name, counts in built["splits"].items()
    ]
    totals = {key: result[key] for key in ("pairs", "keypoints", "new_pairs")}
    return [*rows, {"rig_id": "all", "key": "", "split": "", **totals}]


def build_training_set(
    store: Annotated[str, typer.Option(help="The artifact store: a folder or s3://bucket/prefix.")],
    drop: Annotated[
        str | None,
        typer.Option(help="A drop (folder or s3:// prefix) to ingest and enhance first."),
    ] = None,
    rig: Annotated[
        str | None, typer.Option("--rig", help="Only this rig's pairs (a rig id).")
    ] = None,
    mission: Annotated[str | None, typer.Option(help="Only this mission's pairs.")] = None,
    since: Annotated[
        str | None, typer.Option(help="Only pairs acquired on or after this date (YYYY-MM-DD).")
    ] = None,
    until: Annotated[
        str | None, typer.Option(help="Only pairs acquired on or before this date (YYYY-MM-DD).")
    ] = None,
    truth: Annotated[
        list[Path] | None,
        typer.Option(
            help="A synthetic drop's truth folder (repeatable): its pairs carry true points "
            "for evaluation."
        ),
    ] = None,
    json_out: Annotated[Path | None, json_file_option("the summary")] = None,
) -> None:
    """Label whole-frame keypoints of every pair in the store by CAHV triangulation (only
    pairs not labelled before), one training set per rig, split by scene."""
    if drop is not None:
        check_drop(drop, "--drop")
        check_store(store)
    else:
        check_store(store, must_exist=True)
    for folder in truth or []:
        check_input_folder(folder, "--truth")
        if not (folder / "options.json").is_file():
            fail(f"{folder}: not a synthetic drop's truth folder (no options.json) (--truth)")
    if json_out not in (None, STDOUT):
        check_output_file(json_out, "--json")
    since, until = _iso_date(since, "--since"), _iso_date(until, "--until")
    if since and until and since > until:
        fail(f"--since {since} is after --until {until}")
    if drop is None:
        rigs = _store_rigs(store)
        if rig is not None and rig not in rigs:
            fail(f"{store}: no pair of rig {rig}; its pairs' rigs: {', '.join(rigs) or 'none'}")
    prefect_defaults()
    from roverpipeline.flows.training_set import training_sets
    from roverpipeline.tasks.training_set import NoPairs

    try:
        with console.status(f"labelling the new pairs of {store}"):
            result = training_sets(
                store=store,
                drop=drop,
                truth=[str(folder) for folder in truth or []],
                rig_id=rig,
                mission=mission,
                since=since,
                until=until,
            )
    except NoPairs as err:
        fail(str(err))
    except Exception as err:  # noqa: BLE001 - whatever failed the run, say what and exit non-zero
        run_failed("training set", err)
    if json_out == STDOUT:
        print_json(result)
        return
    console.print(rows_table(f"training sets of {store}", SPLIT_COLUMNS, _split_rows(result)))
    skipped = ", ".join(f"{n} {reason}" for reason, n in result["skipped"].items())
    console.print(f"labelled now: {result['labelled']} pairs; left out: {skipped or 'none'}")
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(result, indent=2) + "\n")
        console.print(f"summary: {json_out}")
    console.print(f"store: {store}")
