"""Render a synthetic archive drop: sites, traverses, stereo pairs, and the truth beside them.

    DIR/nav/      the drop, laid out as ISRO's NavCam bundle (what ingest reads)
    DIR/truth/    what ingest never reads: per-image range, instance, normal and shadow maps,
                  objects, poses, sites (sun geometry), site objects, the rig, the options
    DIR/yolo/     the truth as a YOLO detection dataset, split by site

Everything is a function of the options: the same seed and options give the same bytes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import timedelta
from pathlib import Path

import cv2
import numpy as np

from roverpipeline.synth.archive import Observation, product_id, write_drop
from roverpipeline.synth.objects import CRATER, place_objects
from roverpipeline.synth.preview import write_preview
from roverpipeline.synth.render import SiteScene, build_scene, render_view
from roverpipeline.synth.rigs import SynthRig, make_rig
from roverpipeline.synth.sensor import Detector, expose, exposure_for
from roverpipeline.synth.terrain import make_terrain
from roverpipeline.synth.traverse import Stop, plan_path, plan_track, stops
from roverpipeline.synth.truth import (
    SilhouetteCaster,
    bowl_contrast,
    plain_shadow_share,
    view_objects,
)
from roverpipeline.synth.truth_io import TruthWriter
from roverpipeline.synth.yolo import YoloExample, keep_for_training, write_yolo
from rovervision import __version__
from rovervision.camera import CameraModel

NOMINAL_ELECTRONS_PER_UNIT = 400_000.0  # what 7 ms (20 lines) of integration gives
RIGHT_GAIN = 1.015  # the right camera reads 1.5 % brighter than the left


@dataclass(frozen=True)
class SynthOptions:
    """Everything a drop depends on."""

    sites: int = 2
    frames: int = 4
    seed: int = 0
    size: tuple[int, int] = (1024, 1024)
    rig: str = "isro"
    supersample: bool = False
    preview: bool = False
    lander_probability: float = 0.4
    track_probability: float = 0.5
    val_fraction: float = 0.2
    test_fraction: float = 0.2

    def __post_init__(self) -> None:
        if self.sites < 1 or self.frames < 1:
            raise ValueError(
                f"need at least one site and one frame, got {self.sites} and {self.frames}"
            )


@dataclass
class SynthResult:
    """Where the drop and its truth went, and what is in them."""

    root: Path
    pairs: int = 0
    objects: int = 0
    files: list[Path] = field(default_factory=list)

    @property
    def drop(self) -> Path:
        return self.root / "nav"

    @property
    def truth(self) -> Path:
        return self.root / "truth"


def _sun(rng: np.random.Generator) -> tuple[float, float, np.ndarray]:
    elevation, azimuth = rng.uniform(5.0, 40.0), rng.uniform(0.0, 360.0)
    el, az = np.radians([elevation, azimuth])
    return (
        elevation,
        azimuth,
        np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]),
    )


def _split_of_sites(options: SynthOptions) -> list[str]:
    """train/val/test per site: a seeded shuffle, held-out sites first."""
    rng = np.random.default_rng([options.seed, 7])
    order = rng.permutation(options.sites)
    n_test = round(options.test_fraction * options.sites)
    n_val = round(options.val_fraction * options.sites)
    split = ["train"] * options.sites
    for rank, site in enumerate(order):
        if rank < n_test:
            split[site] = "test"
        elif rank < n_test + n_val:
            split[site] = "val"
    return split


@dataclass
class Site:
    """One site ready to render: its scene, sun, traverse and split."""

    index: int
    scene: SiteScene
    sun: np.ndarray
    sun_elevation_deg: float
    sun_azimuth_deg: float
    stops: list[Stop]
    lander: bool
    track: bool
    split: str
    rng: np.random.Generator


def build_site(options: SynthOptions, index: int) -> Site:
    """Site `index` of the drop `options` describe (the same every time)."""
    rng = np.random.default_rng(
        np.random.SeedSequence(options.seed).spawn(options.sites + 1)[index]
    )
    path, headings = plan_path(rng, options.frames)
    track = plan_track(rng, path, headings) if rng.uniform() < options.track_probability else None
    terrain = make_terrain(rng, path=path, track=track)
    lander = bool(rng.uniform() < options.lander_probability)
    objects = place_objects(
        rng,
        terrain,
        path,
        lander=lander,
        lander_bearing=headings[0],
        first_id=len(terrain.craters) + 1,
    )
    scene = build_scene(terrain, objects)
    elevation, azimuth, sun = _sun(rng)
    return Site(
        index,
        scene,
        sun,
        elevation,
        azimuth,
        stops(rng, terrain, path, headings, index),
        lander,
        track is not None,
        _split_of_sites(options)[index],
        rng,
    )


def site_cameras(rig: SynthRig, stop: Stop) -> dict[str, CameraModel]:
    """The rig's models moved to the site frame at a stop."""
    rotation, position = stop.rotation(), np.array(stop.position)
    return {
        "left": rig.left.moved(rotation, position),
        "right": rig.right.moved(rotation, position),
    }


def generate(
    out: Path, options: SynthOptions, progress: Callable[[int, int], None] | None = None
) -> SynthResult:
    """Render the drop described by `options` into `out` (made if absent)."""
    out = Path(out)
    rig = make_rig(options.rig, options.size)
    detector_rng = np.random.default_rng(
        np.random.SeedSequence(options.seed).spawn(options.sites + 1)[-1]
    )
    detectors = {
        "left": Detector.create(detector_rng, options.size),
        "right": Detector.create(detector_rng, options.size, gain=RIGHT_GAIN),
    }
    truth = TruthWriter(out / "truth")
    observations: list[Observation] = []
    examples: list[YoloExample] = []
    result = SynthResult(out)
    for index in range(options.sites):
        site = build_site(options, index)
        rng = site.rng
        truth.add_site(
            index,
            site.sun_elevation_deg,
            site.sun_azimuth_deg,
            site.sun,
            site.scene,
            lander=site.lander,
            track=site.track,
            split=site.split,
        )
        caster = SilhouetteCaster(site.scene)
        for stop in site.stops:
            cameras = site_cameras(rig, stop)
            rendered = {
                side: render_view(site.scene, cam, site.sun, supersample=options.supersample)
                for side, cam in cameras.items()
            }
            electrons_per_unit = exposure_for(rendered["left"][0])
            integration_ms = 7.0 * electrons_per_unit / NOMINAL_ELECTRONS_PER_UNIT
            frame_obs, images = {}, {}
            for side, (radiance, view) in rendered.items():
                image = expose(radiance, detectors[side], electrons_per_unit, rng)
                images[side] = image
                start = stop.left_time if side == "left" else stop.right_time
                obs = Observation(
                    camera=side,
                    start_time=start,
                    stop_time=start + timedelta(milliseconds=integration_ms),
                    station=stop.station,
                    mobility_id=stop.mobility_id,
                    png=cv2.imencode(".png", image)[1].tobytes(),
                    width=options.size[0],
                    height=options.size[1],
                    gain=2,
                    integration_lines=max(1, round(integration_ms / 0.35)),
                    integration_ms=round(integration_ms, 3),
                    frame_index=3,
                    roll_deg=round(stop.roll_deg + float(rng.normal(0, 0.05)), 3),
                    pitch_deg=round(stop.pitch_deg + float(rng.normal(0, 0.05)), 3),
                    inclinometer_time=start - timedelta(seconds=1),
                )
                frame_obs[side] = obs
                observations.append(obs)
                truth.add_view(product_id(obs), view)
            visible = {
                side: view_objects(caster, cameras[side], rendered[side][1]) for side in cameras
            }
            ids = {side: product_id(o) for side, o in frame_obs.items()}
            truth.add_pair(index, stop, ids, cameras, visible)
            for side in ("left", "right"):
                view = rendered[side][1]
                plain = plain_shadow_share(view)
                boxes = []
                for inst, seen in sorted(visible[side].items()):
                    cls = truth.class_of(index, inst)
                    contrast = (
                        bowl_contrast(images[side], view, inst, seen.box) if cls == CRATER else 0.0
                    )
                    if keep_for_training(seen, options.size, cls, plain, contrast):
                        boxes.append((cls, seen.box))
                examples.append(
                    YoloExample(
                        ids[side], frame_obs[side].png, site.split, tuple(boxes), options.size
                    )
                )
            result.pairs += 1
            result.objects += len(set(visible["left"]) | set(visible["right"]))
            if progress:
                progress(result.pairs, options.sites * options.frames)
    result.files += write_drop(out, observations, rig.calibration)
    truth.write_rig({"left": rig.left, "right": rig.right})
    truth.write_options({"code_version": __version__, **asdict(options)})
    result.files += truth.finish()
    result.files += write_yolo(out, examples)
    if options.preview:
        result.files.append(write_preview(out / "preview.png", examples).relative_to(out))
    return result
