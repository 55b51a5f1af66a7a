"""The sections every run report has, nightly or reconstruction: what the run was, its
outcomes, its quarantine, the contact sheet, the objects and their rejections, and the
distances against the truth where a truth folder is given.

Each section is capped (pairs shown, rows listed) and says how much it left out, so a drop of
thousands of pairs still gives a page a browser opens at once.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from roverpipeline.reports import html
from roverpipeline.reports.contact_sheet import pair_tile
from roverpipeline.reports.run_artifacts import (
    artifact_refs,
    quarantine_rows,
    ref,
    rejection_counts,
    rows,
)
from roverpipeline.reports.truth import (
    error_by_distance_png,
    in_band,
    measured_vs_true_png,
    true_distances,
)
from roverpipeline.storage import ArtifactStore

MAX_PAIRS = 24  # tiles on the contact sheet
MAX_OBJECT_ROWS = 100
MAX_QUARANTINE_ROWS = 50
TILE_JPEG_QUALITY = 82
# what a tile draws of a detection, and of an object
DETECTION_COLUMNS = ("pair_id", "side", "class", "x0", "y0", "x1", "y1")
OBJECT_BOX_COLUMNS = ("pair_id", "class", "left_x0", "left_y0", "left_x1", "left_y1", "range_m")

Section = tuple[str, str, html.Html]

# the nightly outcomes first, in this order; the report and the nightly command show them so
MAIN_COUNTS = (
    "files_ingested",
    "files_known",
    "files_quarantined",
    "files_ignored",
    "products_new",
    "products_redelivered",
    "products_known",
    "pairs",
    "images_enhanced",
    "detections",
    "matched_keypoints",
    "objects",
)
_GROUPED = ("quarantined_", "ignored_")


def _words(name: str) -> str:
    return name.replace("_", " ")


def _metres(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def _left_product(pair_id: str) -> str:
    return pair_id.split("+")[0]


def intro(store_uri: str, drop: str) -> list[html.Html]:
    """Which drop and which store, as the run was given them.

    Nothing of the run itself (its time, whether it found its work done) is on the page: a
    report shows the artifacts its name is made from, so a re-run that finds them all
    makes the same bytes and writes nothing."""
    return [html.paragraph(f"drop: {drop}"), html.paragraph(f"store: {store_uri}")]


def outcome_rows(counts: Mapping[str, int]) -> list[tuple[str, int]]:
    """(label, count) of a run's outcomes: the main ones in their order, any others, then
    the quarantine and ignore codes as they are (`quarantined: empty_file`)."""
    shown = [(_words(name), counts.get(name, 0)) for name in MAIN_COUNTS]
    shown += [
        (_words(name), count)
        for name, count in sorted(counts.items())
        if name not in MAIN_COUNTS and not name.startswith(_GROUPED)
    ]
    for prefix in _GROUPED:
        shown += [
            (f"{prefix[:-1]}: {name[len(prefix) :]}", count)
            for name, count in sorted(counts.items())
            if name.startswith(prefix)
        ]
    return shown


def outcomes(store: ArtifactStore, result: Mapping[str, Any]) -> Section:
    """The run's outcome counts, and the artifacts it made or found (stage, key, rows)."""
    shown = outcome_rows(result.get("counts", {}))
    refs = artifact_refs(result)
    return html.section(
        "outcomes",
        "Outcomes",
        [
            html.table(["outcome", "count"], shown, table_id="counts"),
            html.heading("Artifacts"),
            html.table(
                ["artifact", "stage", "key", "rows"],
                [(name, r.stage, r.key, r.rows) for name, r in refs.items()],
                table_id="artifacts",
            ),
        ],
    )


def quarantine(store: ArtifactStore, result: Mapping[str, Any]) -> Section:
    """What the run refused: counts by code, then the refused items with the reason."""
    counts: Mapping[str, int] = result.get("counts", {})
    codes = [
        (name[len("quarantined_") :], n)
        for name, n in sorted(counts.items())
        if name.startswith("quarantined_")
    ]
    found = quarantine_rows(store, result)
    parts = [
        html.paragraph(
            f"{counts.get('files_quarantined', 0)} files quarantined by ingest, "
            f"{len(found)} quarantine rows written by this run's ingest and enhance."
        )
    ]
    if codes:
        parts.append(html.table(["code", "count"], codes, table_id="quarantine-codes"))
    if found:
        listed = found[:MAX_QUARANTINE_ROWS]
        parts.append(
            html.table(
                ["item", "stage", "code", "message"],
                [(r["item"], r["stage"], r["code"], r["message"]) for r in listed],
                table_id="quarantine",
            )
        )
        if len(found) > len(listed):
            parts.append(
                html.paragraph(
                    f"{len(found) - len(listed)} more rows not listed "
                    f"(rover-vision store quarantine {store.uri}).",
                    note=True,
                )
            )
    return html.section("quarantine", "Quarantine", parts)


def contact_sheet(
    store: ArtifactStore, result: Mapping[str, Any], max_pairs: int = MAX_PAIRS
) -> Section:
    """The first `max_pairs` pairs (in time order): left image, boxes, distances."""
    from roverpipeline.tasks.readers import (  # enhanced images, as they are stored
        enhanced_sides,
        left_images,
    )

    enhanced = ref(result, "enhanced")
    pair_ids = sorted(
        {pair_id for pair_id, side in enhanced_sides(store, enhanced) if side == "left"}
    )
    chosen = pair_ids[:max_pairs]
    images = left_images(store, enhanced, set(chosen))
    detections: dict[str, list[dict]] = {}
    for row in rows(store, result, "detections", DETECTION_COLUMNS):
        if row["side"] == "left" and row["pair_id"] in images:
            detections.setdefault(row["pair_id"], []).append(row)
    objects: dict[str, list[dict]] = {}
    for row in rows(store, result, "objects", OBJECT_BOX_COLUMNS):
        if row["pair_id"] in images:
            objects.setdefault(row["pair_id"], []).append(row)
    tiles = []
    for pair_id in chosen:
        found, measured = detections.get(pair_id, []), objects.get(pair_id, [])
        tile = pair_tile(images[pair_id], found, measured)
        tiles.append(
            html.figure(
                html.image_uri(tile, jpeg_quality=TILE_JPEG_QUALITY),
                f"left image of {_left_product(pair_id)}",
                f"{_left_product(pair_id)}: {len(found)} detections, "
                f"{len(measured)} with a distance",
            )
        )
    parts = [
        html.paragraph(
            "Each pair's enhanced left image: thick boxes are objects with a distance (class "
            "and metres from the left camera), thin boxes detections that got none."
        )
    ]
    if tiles:
        parts.append(html.gallery(tiles))
    else:
        parts.append(html.paragraph("No pair has an enhanced left image."))
    if len(pair_ids) > len(chosen):
        parts.append(
            html.paragraph(
                f"{len(pair_ids) - len(chosen)} of {len(pair_ids)} pairs not shown "
                f"(the first {len(chosen)} in time order are).",
                note=True,
            )
        )
    return html.section("contact-sheet", "Contact sheet", parts)


def objects_table(
    store: ArtifactStore, result: Mapping[str, Any], max_rows: int = MAX_OBJECT_ROWS
) -> Section:
    """The objects with a distance, pair by pair, nearest first within a pair."""
    found = sorted(rows(store, result, "objects"), key=lambda r: (r["pair_id"], r["range_m"]))
    listed = found[:max_rows]
    table_rows = [
        (
            _left_product(r["pair_id"]),
            r["class"],
            round(float(r["score"]), 3),
            r["range_m"],
            f"{_metres(r['range_q25_m'])}-{_metres(r['range_q75_m'])}",
            " ".join(_metres(r[k]) for k in ("x_m", "y_m", "z_m")),
            r["n_keypoints"],
            r["method"] + (" (beyond training)" if r["beyond_training"] else ""),
        )
        for r in listed
    ]
    parts = [
        html.paragraph(f"{len(found)} objects with a distance."),
        html.table(
            [
                "pair (left product)",
                "class",
                "score",
                "range m",
                "IQR m",
                "X Y Z (rig, m)",
                "keypoints",
                "method",
            ],
            table_rows,
            table_id="objects",
        ),
    ]
    if len(found) > len(listed):
        parts.append(
            html.paragraph(f"{len(found) - len(listed)} more objects not listed.", note=True)
        )
    return html.section("objects", "Objects", parts)


def rejections(store: ArtifactStore, result: Mapping[str, Any]) -> Section:
    """The objects dropped before triangulation, by reason."""
    counts = rejection_counts(store, result)
    if not counts:
        return html.section("rejections", "Rejections", [html.paragraph("No object was dropped.")])
    return html.section(
        "rejections",
        "Rejections",
        [
            html.paragraph(
                f"{sum(counts.values())} detected objects dropped before triangulation."
            ),
            html.table(
                ["reason", "objects"],
                [(_words(k), v) for k, v in counts.items()],
                table_id="rejections",
            ),
        ],
    )


def distances(store: ArtifactStore, result: Mapping[str, Any], truth: str) -> Section:
    """The objects' distances against the truth folder's, as figures and one median."""
    objects = rows(store, result, "objects")
    matches = rows(store, result, "matches", ["pair_id", "object", "x_left", "y_left"])
    found = true_distances(objects, matches, truth)
    parts = [html.paragraph(f"truth: {truth}")]
    if not found:
        parts.append(html.paragraph(f"None of the {len(objects)} objects lies on a true object."))
        return html.section("distances", "Distances against the truth", parts)
    scored = in_band(found)
    summary = f"{len(found)} of {len(objects)} objects lie on a true object; "
    if scored:
        median = float(np.median([d.relative_error for d in scored])) * 100
        summary += f"{len(scored)} of them 1-10 m away, median relative error {median:.1f} %."
    else:
        summary += "none of them is 1-10 m away."
    parts.append(html.paragraph(summary))
    parts.append(
        html.gallery(
            [
                html.figure(
                    html.data_uri(measured_vs_true_png(found), "image/png"),
                    "measured against true distance",
                    "measured against true distance, per object",
                ),
                html.figure(
                    html.data_uri(error_by_distance_png(found), "image/png"),
                    "relative distance error against true distance",
                    "relative error against true distance",
                ),
            ]
        )
    )
    return html.section("distances", "Distances against the truth", parts)
