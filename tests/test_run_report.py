"""The run reports: the HTML builder, the store's raw-bytes writer, and a nightly and a
reconstruction run's report opened in headless Chromium, every image loaded."""

from __future__ import annotations

import base64
import os
import shutil
from datetime import timedelta
from pathlib import Path

import cv2
import numpy as np
import pytest

from roverpipeline.reports import html, write_nightly_report
from roverpipeline.reports.contact_sheet import pair_tile
from roverpipeline.reports.publish import report_path, save_report
from roverpipeline.reports.sections import MAX_OBJECT_ROWS
from roverpipeline.reports.truth import true_distances
from roverpipeline.storage import open_store
from roverpipeline.storage.gc import TEMPORARY, find_garbage, remove_garbage
from roverpipeline.storage.layout import temporary_name

# --- the page builder -------------------------------------------------------------------


def test_page_escapes_every_name_and_inlines_its_images():
    image = np.zeros((6, 8, 3), np.uint8)
    image[2:4, 2:6] = (0, 0, 255)
    uri = html.image_uri(image)
    assert uri.startswith("data:image/png;base64,")
    decoded = cv2.imdecode(
        np.frombuffer(base64.b64decode(uri.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR
    )
    assert np.array_equal(decoded, image)  # PNG in, the same pixels out
    assert html.image_uri(image, jpeg_quality=80).startswith("data:image/jpeg;base64,")
    name = 'rock <b>"one"</b> & <script>alert(1)</script>'
    page = html.page(
        "run of <drop> & co",
        [html.paragraph(name)],
        [
            html.section(
                "objects",
                "Objects & <more>",
                [
                    html.table(["name", "range m", "known"], [(name, 1.5, None)], table_id="t"),
                    html.figure(uri, alt=name, caption=name),
                ],
            )
        ],
    )
    assert "<title>run of &lt;drop&gt; &amp; co</title>" in page
    assert "<script>" not in page and "<b>" not in page
    assert page.count("rock &lt;b&gt;&quot;one&quot;&lt;/b&gt; &amp; &lt;script&gt;") == 4
    assert '<td class="num">1.500</td>' in page and '<td class="num">-</td>' in page
    assert f'src="{uri}"' in page and "http" not in page.replace("http-equiv", "")
    with pytest.raises(ValueError, match="inline"):
        html.figure("https://example.org/a.png", "a")
    with pytest.raises(TypeError, match="Html"):
        html.section("a", "A", ["<p>not escaped</p>"])  # type: ignore[list-item]
    with pytest.raises(ValueError, match="row 0 has 1 cells for 2 columns"):
        html.table(["a", "b"], [(1,)])


def test_a_tile_scales_the_left_image_and_draws_the_boxes():
    left = np.full((200, 100), 90, np.uint16) << 8  # a 16-bit frame
    detection = {"class": "rock", "x0": 10.0, "y0": 20.0, "x1": 40.0, "y1": 60.0}
    measured = {
        "class": "crater",
        "left_x0": 50.0,
        "left_y0": 100.0,
        "left_x1": 90.0,
        "left_y1": 150.0,
        "range_m": 3.25,
    }
    tile = pair_tile(left, [detection], [measured], tile_px=400)
    assert tile.shape == (400, 200, 3) and tile.dtype == np.uint8
    assert (tile != 90).any(axis=2).sum() > 200  # boxes and the label were drawn
    assert (tile[40, 20:81] == (0, 220, 255)).all()  # the rock's box, thin, at twice the size
    assert (tile[200:202, 100:181] == (255, 200, 0)).all()  # the crater's, thick


# --- the store's bytes and the sweep ----------------------------------------------------


def test_put_bytes_writes_a_file_whole_and_read_bytes_reads_it(store):
    path = "reports/nightly/abc.html"
    store.put_bytes(path, b"<html>one</html>")
    assert store.file_exists(path) and store.read_bytes(path) == b"<html>one</html>"
    store.put_bytes(path, bytearray(b"<html>two</html>"))  # replaced, never appended
    assert store.read_bytes(path) == b"<html>two</html>"
    assert store.list_files("reports") == []  # not a Parquet file of the store
    for bad in ("../outside.html", "/etc/passwd", "reports//a.html", "reports/.hidden", ""):
        with pytest.raises(ValueError, match="store path"):
            store.put_bytes(bad, b"x")
    with pytest.raises(TypeError, match="must be bytes"):
        store.put_bytes(path, "text")  # type: ignore[arg-type]
    with pytest.raises(FileNotFoundError, match=r"reports/nightly/none\.html: no such file"):
        store.read_bytes("reports/nightly/none.html")
    if store.uri.startswith("/"):  # local: a plain file, and no temporary left beside it
        folder = Path(store.root) / "reports" / "nightly"
        assert sorted(p.name for p in folder.iterdir()) == ["abc.html"]


def test_the_sweep_leaves_reports_and_takes_a_crashed_report_write(tmp_path):
    store = open_store(str(tmp_path / "store"))
    store.put_bytes("reports/nightly/abc.html", b"<html></html>")
    crashed = f"reports/nightly/{temporary_name('def.html')}"
    store.put_bytes("reports/nightly/placeholder.html", b"")  # makes the folder
    (tmp_path / "store" / crashed).write_bytes(b"<html")
    found = find_garbage(store, grace=timedelta(0))
    assert [(g.path, g.kind) for g in found] == [(crashed, TEMPORARY)]
    remove_garbage(store, found)
    assert store.read_bytes("reports/nightly/abc.html") == b"<html></html>"
    assert not (tmp_path / "store" / crashed).exists()


def test_a_report_written_again_unchanged_is_not_rewritten(tmp_path):
    store = open_store(str(tmp_path / "store"))
    result = {
        "objects": {
            "stage": "triangulate",
            "key": "k" * 32,
            "schema_name": "objects",
            "schema_version": 1,
            "rows": 0,
        },
        "counts": {},
        "reused": False,
    }
    path = report_path("nightly", result)
    assert path.startswith("reports/nightly/") and path.endswith(".html")
    where = save_report(store, path, "<html>é</html>")
    assert where == f"{tmp_path / 'store'}/{path}" and Path(where).read_text() == "<html>é</html>"
    before = os.stat(where).st_mtime_ns
    assert save_report(store, path, "<html>é</html>") == where
    assert os.stat(where).st_mtime_ns == before
    with pytest.raises(ValueError, match="names no artifact"):
        report_path("nightly", {"counts": {}, "reused": True})
    with pytest.raises(ValueError, match="flow name"):
        report_path("../nightly", result)


def test_a_truth_folder_that_is_not_one_is_named(tmp_path):
    with pytest.raises(ValueError, match="no such truth folder"):
        true_distances([], [], tmp_path / "nowhere")
    with pytest.raises(ValueError, match=r"objects\.parquet: no such file"):
        true_distances([], [], tmp_path)
    (tmp_path / "objects.parquet").write_bytes(b"not parquet")
    with pytest.raises(ValueError, match=r"objects\.parquet: not a truth objects table"):
        true_distances([], [], tmp_path)


# --- whole runs, in a browser -----------------------------------------------------------


def _browser_paths() -> tuple[str, str]:
    chromium, driver = shutil.which("chromium"), shutil.which("chromedriver")
    if chromium is None or driver is None:
        pytest.skip(
            "no headless browser: install Debian's chromium and chromium-driver packages "
            "(scripts/bootstrap does, as root, with the test extra)"
        )
    return chromium, driver


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    chromium, driver_path = _browser_paths()
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium: the test extra")
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for argument in (
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--window-size=1280,1600",
        f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}",
    ):
        options.add_argument(argument)
    driver = webdriver.Chrome(options=options, service=webdriver.ChromeService(driver_path))
    driver.set_page_load_timeout(60)
    yield driver
    driver.quit()


@pytest.fixture(scope="module")
def runs(prefect_api, synth_drop, tmp_path_factory):
    """A small drop with one broken product, run nightly and then reconstructed (truth
    poses) under a real Prefect server; both reports written and published."""
    from prefect.artifacts import Artifact

    from roverpipeline.flows.nightly import nightly
    from roverpipeline.flows.reconstruct import reconstruct
    from roverpipeline.synth.generate import SynthOptions

    root = synth_drop(SynthOptions(sites=1, frames=3, seed=9, size=(256, 256)))
    last_right = max((root / "nav" / "data" / "calibrated").glob("*/*_ncr_*.png"))
    last_right.write_bytes(b"")  # quarantined; its left image is left without a pair
    store = str(tmp_path_factory.mktemp("report-runs") / "store")
    drop, truth = str(root), str(root / "truth")
    with prefect_api.active():
        # each flow writes its report at its end (the truth found beside nav/) and publishes it
        nightly_result = nightly(drop=drop, store=store)
        nightly_at = nightly_result["report"]
        written = os.stat(nightly_at).st_mtime_ns
        again = nightly(drop=drop, store=store)  # finds every stage done
        assert again["reused"] and again["report"] == nightly_at
        assert os.stat(nightly_at).st_mtime_ns == written  # the same report: not rewritten
        assert write_nightly_report(store, again, drop=drop, truth=truth) == nightly_at
        assert os.stat(nightly_at).st_mtime_ns == written
        site_result = reconstruct(drop=drop, store=store, poses="truth", truth=truth)
        site_at = site_result["report"]
        linked = {
            name: str(Artifact.get(f"{name}-report").data) for name in ("nightly", "reconstruct")
        }
    return {
        "nightly": (nightly_result, nightly_at),
        "reconstruct": (site_result, site_at),
        "linked": linked,
        "store": store,
        "broken": last_right.name,
    }


def _open(browser, where: str):
    browser.get(Path(where).as_uri())
    return browser


def _images(browser) -> list[dict]:
    return browser.execute_script(
        "return Array.from(document.images).map(i => ({alt: i.alt, complete: i.complete,"
        " width: i.naturalWidth, src: i.src.slice(0, 15)}));"
    )


def _texts(browser, selector: str) -> list[str]:
    from selenium.webdriver.common.by import By

    return [e.text for e in browser.find_elements(By.CSS_SELECTOR, selector)]


def _counts(browser) -> dict[str, str]:
    from selenium.webdriver.common.by import By

    rows = browser.find_elements(By.CSS_SELECTOR, "#counts tbody tr")
    return dict(tuple(c.text for c in r.find_elements(By.TAG_NAME, "td")) for r in rows)


@pytest.mark.slow
def test_the_nightly_report_renders_with_every_image(browser, runs):
    result, where = runs["nightly"]
    assert where == f"{runs['store']}/{report_path('nightly', result)}" and Path(where).is_file()
    assert Path(where).as_uri() in runs["linked"]["nightly"]  # the Prefect artifact links it
    page = _open(browser, where)
    assert page.title == "Nightly run report" and _texts(page, "h1") == ["Nightly run report"]
    assert _texts(page, "h2") == [
        "Outcomes",
        "Quarantine",
        "Contact sheet",
        "Objects",
        "Rejections",
        "Distances against the truth",
    ]
    counts = _counts(page)
    assert counts["objects"] == str(result["counts"]["objects"]) == str(result["objects"]["rows"])
    quarantined_files = result["counts"]["files_quarantined"]
    assert counts["pairs"] == "2" and counts["files quarantined"] == str(quarantined_files) != "0"
    assert "quarantined: empty_file" in counts
    quarantined = _texts(page, "#quarantine tbody tr")
    assert any(runs["broken"] in row and "empty_file" in row for row in quarantined), quarantined
    assert result["objects"]["rows"] > 0
    assert len(_texts(page, "#objects tbody tr")) == min(result["objects"]["rows"], MAX_OBJECT_ROWS)
    assert _texts(page, "#rejections tbody tr")  # the reasons are tabled
    images = _images(page)
    tiles = [i for i in images if i["alt"].startswith("left image of")]
    assert len(tiles) == 2 and len(images) == 4  # 2 pairs, 2 distance figures
    assert all(i["complete"] and i["width"] > 0 for i in images), images
    assert all(i["src"].startswith("data:image/") for i in images)


@pytest.mark.slow
def test_the_reconstruction_report_shows_each_site(browser, runs):
    result, where = runs["reconstruct"]
    assert (
        "/reports/reconstruct/" in where and Path(where).as_uri() in runs["linked"]["reconstruct"]
    )
    page = _open(browser, where)
    assert page.title == "Reconstruction run report"
    headings = _texts(page, "h2")
    assert headings[:7] == [
        "Outcomes",
        "Quarantine",
        "Contact sheet",
        "Objects",
        "Rejections",
        "Distances against the truth",
        "Sites",
    ]
    assert len(headings) == 8 and headings[7].startswith("Site ")
    assert len(_texts(page, "#sites tbody tr")) == result["counts"]["sites_placed"] == 1
    assert _counts(page)["sites fused"] == "1"
    images = _images(page)
    alts = [i["alt"] for i in images]
    assert sum(a.startswith("fused depth map of") for a in alts) == 2
    for alt in (
        "cloud from above",
        "cloud from the rover",
        "DEM heights",
        "DEM hillshade",
        "hazard map",
    ):
        assert alt in alts
    assert all(i["complete"] and i["width"] > 0 for i in images), images


@pytest.mark.slow
def test_the_nightly_report_needs_nothing_of_the_site_extra(runs):
    """The core install writes the nightly report: building it loads neither pycolmap nor
    Open3D nor rasterio (the [site] extra), which a core install lacks."""
    import json
    import subprocess
    import sys

    result, _ = runs["nightly"]
    probe = (
        "import json, sys\n"
        "from roverpipeline.reports.nightly import nightly_page\n"
        "from roverpipeline.storage import open_store\n"
        "page = nightly_page(open_store(sys.argv[1]), json.loads(sys.argv[2]), drop='d')\n"
        "assert 'Contact sheet' in page\n"
        "print(sorted(m for m in ('pycolmap', 'open3d', 'rasterio', 'scipy') if m in sys.modules))"
    )
    done = subprocess.run(
        [sys.executable, "-c", probe, runs["store"], json.dumps(result)],
        capture_output=True,
        text=True,
        check=True,
    )
    assert done.stdout.strip().splitlines()[-1] == "[]"
