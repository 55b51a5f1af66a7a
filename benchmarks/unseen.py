"""Accuracy on seeds nobody tuned on: the README's accuracy figures as a spread over seeds
drawn for this run, beside the development seeds.

A figure measured on the seeds used while building is not evidence. This script draws
`--seeds` fresh seeds (printed, so a run can be repeated with `--seed-list`), renders a drop
for each and runs the user's commands on it, as the README gives them:

- `rover-vision eval-depth --mono mono`: stereo and fused AbsRel and completeness, 1-10 m and
  5-10 m;
- `rover-vision eval-distances --pairs all`: the objects' median distance error and the paper
  network's median against CAHV per band of true range, beside CAHV's own against the truth;
- `rover-vision eval-site` (odometry, `--supersample` drops): camera centres and DEM RMSE.

    python benchmarks/unseen.py [--seeds 4] [--seed-list S ...] [--dev-seeds 3000 3100]
        [--what depth distances site] [--work DIR] [--json OUT]

Each row gives the development seeds' values, then the unseen seeds' median and range, and the
goal where the issue sets one.
"""

from __future__ import annotations

import argparse
import json
import platform
import secrets
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

RV = str(Path(sys.executable).parent / "rover-vision")
SEED_RANGE = (10_000, 1_000_000)  # never a seed the code, tests or cards use (all below 10,000)
BANDS = ("1-2", "2-5", "5-10", "10-20")


def _run(args: list[str], log: Path) -> None:
    """One command, its output to `log`; a failure stops the run naming the command and log."""
    with log.open("w") as out:
        done = subprocess.run([RV, *args], stdout=out, stderr=subprocess.STDOUT, check=False)
    if done.returncode:
        raise SystemExit(f"{' '.join(args[:2])} failed (exit {done.returncode}): see {log}")


def _drop(work: Path, seed: int, sites: int, frames: int, supersample: bool) -> Path:
    """The drop of `seed`, rendered unless it is there."""
    name = f"seed{seed}-{sites}x{frames}{'-ss' if supersample else ''}"
    drop = work / name
    if not (drop / "truth" / "options.json").is_file():
        extra = ["--supersample"] if supersample else []
        args = ["synth", "--out", str(drop), "--sites", str(sites), "--frames", str(frames)]
        _run([*args, "--seed", str(seed), *extra], work / f"{name}.synth.log")
    return drop


def _scores(work: Path, drop: Path, command: str, extra: list[str]) -> dict:
    """The JSON figures of one eval command on `drop` (into a store of its own)."""
    out = work / f"{drop.name}.{command}.json"
    if not out.is_file():
        store = work / f"{drop.name}.{command}.store"
        args = [command, "--drop", str(drop), "--truth", str(drop / "truth")]
        _run([*args, "--store", str(store), "--json", str(out), *extra], out.with_suffix(".log"))
    return json.loads(out.read_text())


def _band(scores: dict, band: str, key: str) -> float | None:
    """`key` of the entry of `scores["bands"]` for `band` ("5-10"), None if there is none."""
    low, high = (float(v) for v in band.split("-"))
    for entry in scores.get("bands", []):
        if entry.get("band_m") == [low, high]:
            return entry.get(key)
    return None


def figures(work: Path, seed: int, what: list[str], sites: int, frames: int) -> dict:
    """Every figure of one seed, by name."""
    found: dict[str, float | None] = {}
    if "depth" in what:
        drop = _drop(work, seed, sites, frames, False)
        depth = _scores(work, drop, "eval-depth", ["--mono", "mono"])
        found |= {
            "stereo AbsRel 1-10 m": depth.get("stereo_abs_rel"),
            "fused AbsRel 1-10 m": depth.get("fused_abs_rel"),
            "fused completeness 1-10 m": depth.get("fused_completeness"),
            "fused AbsRel 5-10 m": _band(depth, "5-10", "fused_abs_rel"),
        }
    if "distances" in what:
        drop = _drop(work, seed, sites, frames, False)
        dist = _scores(work, drop, "eval-distances", ["--pairs", "all"])
        found["objects median error % 1-10 m"] = dist.get("objects_vs_truth_median_pct")
        for band in BANDS:
            paper = _band(dist, band, "paper_vs_cahv_median_cm")
            cahv = _band(dist, band, "cahv_vs_truth_median_cm")
            found[f"paper vs CAHV / CAHV vs truth {band} m"] = (
                paper / cahv if paper is not None and cahv else None
            )
    if "site" in what:
        site = _scores(work, _drop(work, seed, sites, frames, True), "eval-site", [])
        found["site camera centres mm (worst)"] = site.get("pose_center_error_mm")
        found["site DEM RMSE cm 1-5 m"] = site.get("dem_rmse_cm")
    return found


GOALS = {
    "fused AbsRel 1-10 m": "<= 0.01",
    "fused completeness 1-10 m": ">= 0.97",
    "fused AbsRel 5-10 m": "<= 0.02",
    **{f"paper vs CAHV / CAHV vs truth {band} m": "<= 0.5" for band in BANDS},
    "site DEM RMSE cm 1-5 m": "<= 1.5",
}


def _cell(value: float | None) -> str:
    return "-" if value is None else f"{value:.4g}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=4, help="seeds to draw for this run")
    parser.add_argument("--seed-list", type=int, nargs="*", help="these seeds, not drawn ones")
    parser.add_argument("--dev-seeds", type=int, nargs="*", default=[3000, 3100])
    parser.add_argument("--what", nargs="+", default=["depth", "distances", "site"])
    parser.add_argument("--sites", type=int, default=2)
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--work", type=Path, default=None, help="kept drops and scores (reused)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    low, high = SEED_RANGE
    seeds = args.seed_list or [low + secrets.randbelow(high - low) for _ in range(args.seeds)]
    console = Console()
    console.width = max(console.width, 140)
    console.print(f"unseen seeds, drawn for this run: {' '.join(map(str, seeds))}")
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as temp:
        work = args.work or Path(temp)
        work.mkdir(parents=True, exist_ok=True)
        dev = {s: figures(work, s, args.what, args.sites, args.frames) for s in args.dev_seeds}
        unseen = {s: figures(work, s, args.what, args.sites, args.frames) for s in seeds}
    names = list(next(iter(unseen.values())))
    table = Table(title=f"{args.sites} sites x {args.frames} pairs a seed")
    dev_columns = [f"dev {s}" for s in args.dev_seeds]
    for column in ("figure", *dev_columns, "unseen median", "unseen range", "goal"):
        table.add_column(column, justify="left" if column == "figure" else "right")
    rows = []
    for name in names:
        values = sorted(v for s in seeds if (v := unseen[s][name]) is not None)
        spread = f"{_cell(values[0])} - {_cell(values[-1])}" if values else "-"
        middle = statistics.median(values) if values else None
        cells = [_cell(dev[s][name]) for s in args.dev_seeds]
        table.add_row(name, *cells, _cell(middle), spread, GOALS.get(name, ""))
        rows.append(
            {
                "figure": name,
                "dev": {str(s): dev[s][name] for s in args.dev_seeds},
                "unseen": {str(s): unseen[s][name] for s in seeds},
                "goal": GOALS.get(name),
            }
        )
    console.print(
        f"machine: {platform.processor() or platform.machine()}; {time.perf_counter() - start:.0f} s"
    )
    console.print(table)
    if args.json:
        report = {"seeds": seeds, "dev_seeds": args.dev_seeds, "rows": rows}
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
