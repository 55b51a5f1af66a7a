"""Per-object truth of a stereo pair: visible boxes, pixel counts, occlusion, truncation, range,
and the share of the visible pixels in shadow.

Occlusion and truncation compare what is visible with the object's whole silhouette: for
rocks and hardware the silhouette is ray-cast against the object alone (exact); for
craters it is the projected disc inside the rim (their bowls are part of the terrain).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

import cv2
import numpy as np
import open3d as o3d

from roverpipeline.synth.objects import CRATER, SiteObject
from roverpipeline.synth.render import SiteScene, ViewTruth
from rovervision.camera import CameraModel

# Each object's own ray-casting scene is kept for the next views of it, but only so many:
# thousands of live Embree scenes (a site's gravel) crashed Open3D.
MAX_CACHED_SCENES = 256
MAX_SILHOUETTE_RAYS = 250_000  # larger silhouettes are sampled on a coarser pixel lattice


@dataclass(frozen=True)
class VisibleObject:
    """One object as one camera sees it."""

    box: tuple[int, int, int, int]  # x0, y0, x1, y1 of the visible pixels, inclusive
    visible_px: int
    median_range_m: float
    occlusion: float
    truncation: float
    shadowed: float  # share of the visible pixels the sun does not reach


def visible_stats(
    view: ViewTruth,
) -> dict[int, tuple[tuple[int, int, int, int], int, float, float]]:
    """instance -> (box, visible pixel count, median range, share in shadow) for every instance."""
    labels = view.instance.ravel()
    pixels = np.flatnonzero(labels)
    if pixels.size == 0:
        return {}
    ranges = view.range.ravel()[pixels]
    ids = labels[pixels]
    order = np.lexsort((ranges, ids))
    ids, pixels, ranges = ids[order], pixels[order], ranges[order]
    in_shadow = view.shadow.ravel()[pixels].astype(np.int64)
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    counts = np.diff(np.r_[starts, len(ids)])
    width = view.instance.shape[1]
    xs, ys = pixels % width, pixels // width
    x0, x1 = np.minimum.reduceat(xs, starts), np.maximum.reduceat(xs, starts)
    y0, y1 = np.minimum.reduceat(ys, starts), np.maximum.reduceat(ys, starts)
    medians = [float(np.median(ranges[s : s + c])) for s, c in zip(starts, counts)]
    shadow_shares = np.add.reduceat(in_shadow, starts) / counts
    return {
        int(ids[s]): ((int(a), int(b), int(c), int(d)), int(n), m, float(f))
        for s, a, b, c, d, n, m, f in zip(starts, x0, y0, x1, y1, counts, medians, shadow_shares)
    }


def plain_shadow_share(view: ViewTruth) -> float:
    """Share of the bare plain (ground outside every object, sky left out) in shadow: the grain's
    and the relief's own shadow under this sun, with what rocks and the lander cast on it; the
    floor against which a crater's shadow counts. 0 for a frame with no plain in sight."""
    plain = (view.instance == 0) & np.isfinite(view.range)
    return float(view.shadow[plain].mean()) if plain.any() else 0.0


MIN_CONTRAST_PX = 20  # fewer bowl or plain pixels than this tell nothing


def bowl_contrast(
    image: np.ndarray, view: ViewTruth, instance_id: int, box: tuple[int, int, int, int]
) -> float:
    """How much a crater's visible bowl (its pixels in `view`, inside `box`, its
    `VisibleObject.box`) differs from the bare plain around it in the image: the share of its
    pixels outside the plain's 10-90 % brightness range, beyond the plain's own share outside
    it (20 %, less where grey levels tie at the ends), as a share of the rest. A sunlit or
    shaded wall counts as much as a cast shadow; a dent no different from the plain scores
    about 0 (it can go below). The plain is a ring half the bowl's short side wide (4 px at
    least); 0 when the image holds too little of either. `image` is the grey frame."""
    if image.shape != view.instance.shape:
        raise ValueError(f"image {image.shape} is not one grey plane of the truth maps' shape")
    x0, y0, x1, y1 = box
    pad = int(max(4, 0.5 * min(x1 - x0 + 1, y1 - y0 + 1)))
    height, width = view.instance.shape
    window = np.s_[
        max(0, y0 - pad) : min(height, y1 + pad + 1), max(0, x0 - pad) : min(width, x1 + pad + 1)
    ]
    instance = view.instance[window]
    bowl = instance == instance_id
    if bowl.sum() < MIN_CONTRAST_PX:
        return 0.0
    near = cv2.dilate(bowl.astype(np.uint8), np.ones((2 * pad + 1, 2 * pad + 1), np.uint8)) > 0
    plain = near & (instance == 0) & np.isfinite(view.range[window])
    if plain.sum() < MIN_CONTRAST_PX:
        return 0.0
    patch = image[window]
    reference = patch[plain]
    low, high = np.percentile(reference, [10, 90])
    plain_tails = float(np.mean((reference < low) | (reference > high)))
    inside = patch[bowl]
    tails = float(np.mean((inside < low) | (inside > high)))
    return (tails - plain_tails) / (1.0 - plain_tails)


@dataclass
class SilhouetteCaster:
    """Whole silhouettes of objects, each cast against a small scene of that object alone."""

    scene: SiteScene
    _scenes: OrderedDict[int, o3d.t.geometry.RaycastingScene] = field(default_factory=OrderedDict)
    _triangles: dict[int, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        instance = self.scene.objects.instance
        if instance.size:
            order = np.argsort(instance, kind="stable")
            ids, starts = np.unique(instance[order], return_index=True)
            bounds = np.r_[starts, len(order)]
            for k, inst in enumerate(ids):
                self._triangles[int(inst)] = order[bounds[k] : bounds[k + 1]]

    def _object_scene(self, instance: int) -> o3d.t.geometry.RaycastingScene:
        if instance in self._scenes:
            self._scenes.move_to_end(instance)
        else:
            objects = self.scene.objects
            triangles = objects.triangles[self._triangles[instance]]
            used, local = np.unique(triangles, return_inverse=True)
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor(objects.vertices[used].astype(np.float32)),
                o3d.core.Tensor(local.reshape(-1, 3).astype(np.uint32)),
            )
            self._scenes[instance] = scene
            if len(self._scenes) > MAX_CACHED_SCENES:
                self._scenes.popitem(last=False)
        return self._scenes[instance]

    def _window(self, camera: CameraModel, points: np.ndarray) -> tuple[np.ndarray, int] | None:
        """Pixel lattice covering the projection of `points`, within half an image of the frame."""
        width, height = camera.image_size
        projected = camera.project(points)
        projected = projected[np.all(np.isfinite(projected), axis=1)]
        if projected.size == 0:
            return None
        lo = np.maximum(np.floor(projected.min(axis=0)) - 1, [-width / 2, -height / 2])
        hi = np.minimum(np.ceil(projected.max(axis=0)) + 1, [1.5 * width, 1.5 * height])
        if np.any(hi < lo):
            return None
        area = float(np.prod(hi - lo + 1))
        step = max(1, int(np.ceil(np.sqrt(area / MAX_SILHOUETTE_RAYS))))
        xs, ys = np.meshgrid(np.arange(lo[0], hi[0] + 1, step), np.arange(lo[1], hi[1] + 1, step))
        return np.stack([xs.ravel(), ys.ravel()], axis=1), step

    def silhouette(self, camera: CameraModel, obj: SiteObject) -> tuple[float, float]:
        """(whole silhouette pixels inside the image, outside it) of an object."""
        width, height = camera.image_size
        if obj.cls == CRATER:
            return self._crater_footprint(camera, obj)
        vertices = self.scene.objects.vertices[
            np.unique(self.scene.objects.triangles[self._triangles[obj.instance_id]])
        ]
        window = self._window(camera, vertices)
        if window is None:
            return 0.0, 0.0
        pixels, step = window
        origins, directions = camera.unproject(pixels)
        rays = np.hstack([origins, directions]).astype(np.float32)
        hit = np.isfinite(
            self._object_scene(obj.instance_id).cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        )
        inside = (
            (pixels[:, 0] >= -0.5)
            & (pixels[:, 0] < width - 0.5)
            & (pixels[:, 1] >= -0.5)
            & (pixels[:, 1] < height - 0.5)
        )
        weight = float(step * step)
        return weight * float(np.sum(hit & inside)), weight * float(np.sum(hit & ~inside))

    def _crater_footprint(self, camera: CameraModel, obj: SiteObject) -> tuple[float, float]:
        crater = self.scene.terrain.craters[obj.instance_id - 1]
        angles = np.linspace(0, 2 * np.pi, 97)[:-1]
        xs, ys = (
            crater.x + crater.radius * np.cos(angles),
            crater.y + crater.radius * np.sin(angles),
        )
        rim = np.stack([xs, ys, self.scene.terrain.height_at(xs, ys)], axis=1)
        projected = camera.project(rim)
        if not np.all(np.isfinite(projected)):
            return 0.0, 0.0  # part of the rim is behind the camera: no footprint to compare
        width, height = camera.image_size
        lo = np.floor(projected.min(axis=0)).astype(int)
        hi = np.ceil(projected.max(axis=0)).astype(int)
        lo = np.maximum(lo, [-width, -height])
        hi = np.minimum(hi, [2 * width, 2 * height])
        if np.any(hi < lo):
            return 0.0, 0.0
        canvas = np.zeros((hi[1] - lo[1] + 1, hi[0] - lo[0] + 1), np.uint8)
        cv2.fillPoly(canvas, [np.round(projected - lo).astype(np.int32)], 1)
        total = float(canvas.sum())
        x_in = slice(max(0, -lo[0]), max(0, min(canvas.shape[1], width - lo[0])))
        y_in = slice(max(0, -lo[1]), max(0, min(canvas.shape[0], height - lo[1])))
        inside = float(canvas[y_in, x_in].sum())
        return inside, total - inside


def view_objects(
    caster: SilhouetteCaster, camera: CameraModel, view: ViewTruth
) -> dict[int, VisibleObject]:
    """Every object visible in one view, with its box, counts, fractions and median range."""
    by_id = {o.instance_id: o for o in caster.scene.site_objects}
    result = {}
    for instance, (box, count, median, shadowed) in visible_stats(view).items():
        inside, outside = caster.silhouette(camera, by_id[instance])
        inside = max(inside, float(count))  # the lattice or the disc can undercount a sliver
        whole = inside + outside
        result[instance] = VisibleObject(
            box=box,
            visible_px=count,
            median_range_m=median,
            occlusion=float(np.clip(1.0 - count / inside, 0.0, 1.0)),
            truncation=float(outside / whole) if whole > 0 else 0.0,
            shadowed=shadowed,
        )
    return result


__all__ = [
    "SilhouetteCaster",
    "VisibleObject",
    "bowl_contrast",
    "plain_shadow_share",
    "view_objects",
    "visible_stats",
]
