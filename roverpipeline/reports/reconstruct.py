"""The reconstruction run's report: everything the nightly report has (the reconstruction runs
the same stages first), then per site its placement, depth maps, cloud, terrain, hazard map
and cross-checks, read from the artifacts as the export stage (tasks/export.py) reads them."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from roverpipeline.reports import html, sections, site_views
from roverpipeline.reports.publish import report_path, save_report
from roverpipeline.reports.run_artifacts import ref, rows
from roverpipeline.storage import ArtifactStore, open_store

FLOW = "reconstruct"
MAX_SITES = 8
MAX_DEPTH_FRAMES = 6  # per site
MAX_CHECK_ROWS = 60  # per site


def _sites(poses: dict[str, dict]) -> dict[str, list[str]]:
    """site_id -> its pair ids in the order the place stage wrote them."""
    sites: dict[str, list[str]] = {}
    for pair_id, row in poses.items():
        sites.setdefault(row["site_id"], []).append(pair_id)
    return sites


def _depth_uris(store: ArtifactStore, result: Mapping[str, Any], pair_ids: set[str]) -> dict:
    """pair_id -> the quicklook of its fused range map (a data: URI), for the pairs asked;
    one pass over the depth maps, each rendered as it is read, so few are held at once."""
    from roverpipeline.tasks.readers import left_images, read_map
    from rovervision.depth import RangeMap

    images = left_images(store, ref(result, "enhanced"), pair_ids)
    columns = ["pair_id", "map", "width", "height", "range_m", "error_m", "source"]
    uris = {}
    for table in store.iter_tables(ref(result, "depth"), columns=columns):
        for row in table.to_pylist():
            if row["map"] == "fused" and row["pair_id"] in images:
                depth_map = RangeMap(
                    read_map(row), read_map(row, "error_m"), read_map(row, "source")
                )
                uris[row["pair_id"]] = site_views.depth_uri(images[row["pair_id"]], depth_map)
    return uris


def _overview(sites, poses, models, checks) -> html.Html:
    table_rows = []
    for site, order in sites.items():
        placed = sum(1 for p in order if poses[p]["registered"])
        first = poses[order[0]]
        site_checks = [c for c in checks if c["site_id"] == site]
        table_rows.append(
            (
                site,
                f"{placed} of {len(order)}",
                bool(first["site_ok"]),
                first["site_reason"] or "",
                models.get((site, "cloud")),
                models.get((site, "mesh")),
                sum(1 for c in site_checks if c["passed"]),
                sum(1 for c in site_checks if not c["passed"]),
            )
        )
    return html.table(
        [
            "site",
            "frames placed",
            "placement ok",
            "why not",
            "cloud points",
            "mesh triangles",
            "checks passed",
            "checks failed",
        ],
        table_rows,
        table_id="sites",
    )


def _checks_table(site_checks: list[dict]) -> list[html.Html]:
    listed = site_checks[:MAX_CHECK_ROWS]
    parts = [
        html.table(
            ["check", "pair (left product)", "value", "tolerance", "unit", "passed", "detail"],
            [
                (
                    c["check"],
                    c["pair_id"].split("+")[0] if c["pair_id"] else "whole site",
                    c["value"],
                    c["tolerance"],
                    c["unit"],
                    bool(c["passed"]),
                    c["detail"] or "",
                )
                for c in listed
            ],
            failed=[not c["passed"] for c in listed],
        )
    ]
    if len(site_checks) > len(listed):
        parts.append(
            html.paragraph(f"{len(site_checks) - len(listed)} more checks not listed.", note=True)
        )
    return parts


def _depth_parts(order: list[str], maps: dict[str, str]) -> list[html.Html]:
    """The quicklooks of the site's first frames' fused range maps."""
    parts = [html.heading("Depth maps")]
    shown = [p for p in order[:MAX_DEPTH_FRAMES] if p in maps]
    for pair_id in shown:
        product = pair_id.split("+")[0]
        parts.append(
            html.figure(
                maps[pair_id],
                f"fused depth map of {product}",
                f"{product}: left image, fused range (log scale, 0.7-50 m), source of each pixel",
            )
        )
    if not shown:
        parts.append(html.paragraph("No fused depth map of this site's first frames."))
    if len(order) > MAX_DEPTH_FRAMES:
        parts.append(
            html.paragraph(
                f"{len(order) - MAX_DEPTH_FRAMES} more frames of this site not shown.", note=True
            )
        )
    return parts


def _verdicts(dem, hazards) -> html.Html:
    """The shares of the judged cells the hazard map calls safe, a hazard, or cannot tell
    (a band straddles a limit), and the DEM's median height sigma."""
    import numpy as np

    from rovervision.terrain import HAZARD, SAFE, UNKNOWN

    judged = np.isfinite(hazards.slope_deg)
    if not judged.any():
        return html.paragraph("No cell has enough DEM around it for a hazard verdict.", note=True)
    verdict = hazards.traversability[judged]
    shares = {code: 100.0 * np.mean(verdict == code) for code in (SAFE, HAZARD, UNKNOWN)}
    sigma = dem.height_sigma[np.isfinite(dem.height_sigma)]
    median = f"{np.median(sigma) * 1000:.1f} mm" if sigma.size else "not known"
    return html.paragraph(
        f"Of the {judged.sum()} cells with enough DEM around them, {shares[SAFE]:.1f} % are "
        f"safe, {shares[HAZARD]:.1f} % a hazard and {shares[UNKNOWN]:.1f} % undecided "
        f"(a measure's band straddles its limit); median height sigma {median}."
    )


def _picture_parts(site: str, order: list[str], poses, rigs, clouds, terrain) -> list[html.Html]:
    """The cloud from above and from the first left camera, the DEM, its height sigma,
    hillshade, hazards, and the shares of the hazard verdicts."""
    from roverpipeline.tasks.readers import rover_camera

    pictures = []
    if site in clouds:
        views = site_views.cloud_uris(clouds[site], rover_camera(order, poses, rigs))
        pictures.append(
            html.figure(views["top"], "cloud from above", "cloud from above, north up, 20 m across")
        )
        if "rover" in views:
            pictures.append(
                html.figure(
                    views["rover"], "cloud from the rover", "cloud through the first left camera"
                )
            )
    if site in terrain:
        rendered = site_views.terrain_uris(*terrain[site])
        pictures.append(html.figure(rendered["dem"], "DEM heights", "DEM heights (m)"))
        pictures.append(
            html.figure(rendered["sigma"], "DEM height sigma", "DEM height sigma (mm), one sigma")
        )
        pictures.append(
            html.figure(
                rendered["hillshade"], "DEM hillshade", "hillshade, lit from the north-west"
            )
        )
        pictures.append(
            html.figure(
                rendered["hazards"],
                "hazard map",
                "hazards for a Pragyan-size rover (traversability)",
            )
        )
    parts = [html.heading("Cloud and terrain")]
    if pictures:
        parts.append(html.gallery(pictures))
        return parts + ([_verdicts(*terrain[site])] if site in terrain else [])
    return [*parts, html.paragraph("The site was not fused: no cloud, no terrain.")]


def _site_section(
    index: int, site: str, order: list[str], poses, rigs, clouds, terrain, maps, checks
) -> sections.Section:
    """One site: its depth maps, pictures and checks."""
    site_checks = [c for c in checks if c["site_id"] == site]
    parts = _depth_parts(order, maps) + _picture_parts(site, order, poses, rigs, clouds, terrain)
    parts.append(html.heading("Checks"))
    parts += (
        _checks_table(site_checks) if site_checks else [html.paragraph("No check of this site.")]
    )
    return html.section(f"site-{index}", f"Site {site}", parts)


def reconstruct_page(
    store: ArtifactStore,
    result: Mapping[str, Any],
    *,
    drop: str,
    truth: str | None = None,
    store_uri: str | None = None,
) -> str:
    """The report of a reconstruct flow's `result` (the dict the flow returns) as one page."""
    from roverpipeline.tasks.readers import pair_rigs, read_poses, read_site_clouds, read_terrain

    poses = read_poses(store, ref(result, "poses"))
    sites = _sites(poses)
    models = {
        (r["site_id"], r["kind"]): r["count"]
        for r in rows(store, result, "site_models", ["site_id", "kind", "count"])
    }
    checks = rows(store, result, "checks")
    chosen = list(sites)[:MAX_SITES]
    overview = [_overview(sites, poses, models, checks)]
    if len(sites) > len(chosen):
        overview.append(
            html.paragraph(f"{len(sites) - len(chosen)} more sites not shown.", note=True)
        )
    parts = [
        sections.outcomes(store, result),
        sections.quarantine(store, result),
        sections.contact_sheet(store, result),
        sections.objects_table(store, result),
        sections.rejections(store, result),
    ]
    if truth is not None:
        parts.append(sections.distances(store, result, truth))
    parts.append(html.section("sites", "Sites", overview))
    if chosen:
        rigs = pair_rigs(store, ref(result, "pairs"))
        clouds = read_site_clouds(store, ref(result, "site_models"))
        terrain = read_terrain(store, ref(result, "terrain"))
        wanted = {p for site in chosen for p in sites[site][:MAX_DEPTH_FRAMES]}
        maps = _depth_uris(store, result, wanted)
        for index, site in enumerate(chosen, start=1):
            parts.append(
                _site_section(index, site, sites[site], poses, rigs, clouds, terrain, maps, checks)
            )
    intro = sections.intro(store_uri or store.uri, drop)
    return html.page("Reconstruction run report", intro, parts)


def write_reconstruct_report(
    store_uri: str, result: dict, *, drop: str, truth: str | None = None
) -> str:
    """Write the report of a reconstruction run into its store, at
    reports/reconstruct/<key>.html; returns where it is (a file path for a local store, an
    s3:// URI otherwise). `truth`, a synthetic drop's truth folder, adds the distances."""
    store = open_store(store_uri)
    page = reconstruct_page(store, result, drop=drop, truth=truth, store_uri=store_uri)
    return save_report(store, report_path(FLOW, result), page)
