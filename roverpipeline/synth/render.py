"""Ray casting a site as a NavCam sees it: radiance with hard sun shadows, and exact truth.

Every pixel's ray comes from the camera model's unproject (so CAHVOR/CAHVORE distortion
and moving pupils are rendered exactly); Open3D's RaycastingScene finds the first hit
and tests the shadow ray. Regolith follows the Lommel-Seeliger law with a lunar phase
curve, rocks a Lommel-Seeliger/Lambert mix, hardware is diffuse with a specular lobe.

The ground's texture (terrain.Pyramid) is averaged over each ray's footprint on the
ground, read at the level of detail the footprint's width calls for: albedo from the
site's fine field and the grain, and, as bump slopes on the mesh's smooth normal, the
grain's relief and the fine relief as the footprint sees it in place of what the mesh
carries there, so both cameras of a pair see the same band-limited texture at any range;
the range truth is the mesh alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from roverpipeline.synth.objects import (
    CLASSES,
    CRATER,
    METAL,
    PANEL,
    STONE,
    ObjectMeshes,
    SiteObject,
)
from roverpipeline.synth.terrain import GridCells, Pyramid, Terrain
from rovervision.camera import CameraModel

REGOLITH_ALBEDO = 0.12
AMBIENT = 0.012  # light scattered from the sunlit surroundings into shadows, relative
LEVEL_TOLERANCE = 0.01  # of a pyramid level: node spacings off 2 cm by rounding are 2 cm
# A ray's footprint on the ground is its spacing x range across and 1 / cos(incidence)
# times that along the view (30 times at 15 m from a NavCam 0.5 m above the ground). Read
# in taps along the view, each at most TAP_ANISOTROPY times as long as it is wide and read
# at its geometric mean width, the texture is under-filtered along the view by at most
# sqrt(4) = 2 fold, which the two rows of rays a pixel of supersampling cover.
TAP_ANISOTROPY = 4.0
MAX_TAPS = 8  # 8 x 4 = 32, the footprint at 15 m: longer ones get wider, blurrier taps
MIN_INCIDENCE = 1e-3  # cos(incidence) floor: a ray grazing the ground


@dataclass
class SiteScene:
    """A site ready to ray-cast: terrain and objects in one Open3D scene."""

    terrain: Terrain
    objects: ObjectMeshes
    site_objects: tuple[SiteObject, ...]
    raycaster: o3d.t.geometry.RaycastingScene
    terrain_geometry: int
    object_geometry: int | None
    terrain_triangles: np.ndarray
    terrain_normals: np.ndarray

    def class_of(self) -> dict[int, str]:
        return {o.instance_id: o.cls for o in self.site_objects}


def crater_objects(terrain: Terrain) -> tuple[SiteObject, ...]:
    """The craters as instances 1..N (their order in the terrain), centroid at the bowl's floor."""
    xs = np.array([c.x for c in terrain.craters])
    ys = np.array([c.y for c in terrain.craters])
    zs = terrain.height_at(xs, ys) if len(xs) else xs
    return tuple(
        SiteObject(index + 1, CRATER, (float(c.x), float(c.y), float(z)), 2 * c.radius)
        for index, (c, z) in enumerate(zip(terrain.craters, zs))
    )


def build_scene(terrain: Terrain, objects: ObjectMeshes) -> SiteScene:
    """One ray-casting scene for a site (the BVH is built on the first cast)."""
    raycaster = o3d.t.geometry.RaycastingScene()
    vertices, triangles = terrain.mesh()
    terrain_geometry = raycaster.add_triangles(
        o3d.core.Tensor(vertices), o3d.core.Tensor(triangles)
    )
    object_geometry = None
    if len(objects.triangles):
        object_geometry = raycaster.add_triangles(
            o3d.core.Tensor(objects.vertices.astype(np.float32)), o3d.core.Tensor(objects.triangles)
        )
    return SiteScene(
        terrain,
        objects,
        crater_objects(terrain) + objects.objects,
        raycaster,
        terrain_geometry,
        object_geometry,
        triangles,
        terrain.vertex_normals(),
    )


@dataclass(frozen=True)
class Hits:
    """What each ray hit: range (inf for sky), instance, material, albedo, unit normal, point."""

    range: np.ndarray
    instance: np.ndarray
    material: np.ndarray
    albedo: np.ndarray
    normal: np.ndarray
    point: np.ndarray


def _rays(origins: np.ndarray, directions: np.ndarray) -> o3d.core.Tensor:
    rays = np.empty((len(directions), 6), np.float32)
    rays[:, :3] = origins
    rays[:, 3:] = directions
    return o3d.core.Tensor(rays)


def _interpolate(values: np.ndarray, triangles: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Barycentric blend of per-vertex values over the hit triangles (uv from the caster)."""
    u, v = uv[:, :1], uv[:, 1:]
    a, b, c = (np.take(values, triangles[:, k], axis=0) for k in range(3))
    return (1 - u - v) * a + u * b + v * c


def pixel_angle(camera: CameraModel) -> float:
    """The angle a pixel subtends at the principal point, radians."""
    return 1.0 / float(np.sqrt(camera.hs * camera.vs))


def _footprint_mean(
    pyramid: Pyramid,
    x: np.ndarray,
    y: np.ndarray,
    minor: np.ndarray,
    major: np.ndarray,
    along: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A pyramid's channels averaged over footprints at points (x, y), `minor` metres across
    and `major` along the unit (x, y) directions `along`; with the level and the number of
    taps each was read with.

    A footprint narrower than the pyramid's finest texel is read as wide as one (magnified,
    bilinearly at level 0). Along its major axis it is read in taps, each covering at most
    TAP_ANISOTROPY times its width, at the level of the geometric mean of that share: the
    texture is band-limited in both directions at any range and incidence.
    """
    minor = np.maximum(minor, np.float32(pyramid.cell))
    major = np.maximum(major, minor)
    taps = np.clip(np.ceil(major / (minor * TAP_ANISOTROPY)), 1, MAX_TAPS).astype(np.int64)
    level = pyramid.level_of(np.sqrt(minor * major / taps))
    out = pyramid.sample(x, y, level)  # one tap: the point itself
    many = np.flatnonzero(taps > 1)
    if not many.size:
        return out, level, taps
    counts = taps[many]
    first = np.cumsum(counts) - counts
    hit = np.repeat(many, counts)
    rank = (np.arange(hit.size) - np.repeat(first, counts)).astype(np.float32)
    offset = major[hit] * ((rank + 0.5) / np.repeat(counts, counts) - 0.5)
    values = pyramid.sample(
        x[hit] + offset * along[hit, 0], y[hit] + offset * along[hit, 1], level[hit]
    )
    out[many] = np.add.reduceat(values, first, axis=0) / counts[:, None]
    return out, level, taps


def _ground_texture(
    terrain: Terrain,
    cells: GridCells,
    x: np.ndarray,
    y: np.ndarray,
    minor: np.ndarray,
    mu: np.ndarray,
    ray: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(relative albedo, (dz/dx, dz/dy) to add to the mesh's slopes) of the ground at points
    (x, y) seen along unit rays `ray` at incidence cosines `mu`, their footprints `minor`
    metres across and minor / mu along the view: the fine field's and the grain's albedo,
    the grain's slopes, and the fine relief as the footprint sees it less the fine relief
    the mesh itself carries at the point (what its smooth normal already shows)."""
    x, y, minor, mu = (np.asarray(a, np.float32) for a in (x, y, minor, mu))
    along = np.asarray(ray[:, :2], np.float32)
    along /= np.maximum(np.hypot(along[:, 0], along[:, 1]), 1e-6)[:, None]
    major = minor / mu
    fine, fine_level, fine_taps = _footprint_mean(terrain.fine, x, y, minor, major, along)
    grain = _footprint_mean(terrain.grain, x, y, minor, major, along)[0]
    mesh_level = terrain.mesh_level(cells)
    slopes = grain[:, 1:] + fine[:, 1:]
    # off the mesh's finest cells, or seen coarser or in several taps
    own = np.flatnonzero((fine_taps > 1) | (np.abs(mesh_level - fine_level) > LEVEL_TOLERANCE))
    carried = fine[:, 1:].copy()  # elsewhere the footprint sees what the mesh carries
    if own.size:
        carried[own] = terrain.fine.sample(x[own], y[own], mesh_level[own])[:, 1:]
    return fine[:, 0] * grain[:, 0], slopes - carried


def cast(
    scene: SiteScene, origins: np.ndarray, directions: np.ndarray, *, ray_spacing: float
) -> Hits:
    """First hits of rays (origins (N, 3) or one (3,), unit directions (N, 3)), textured
    for rays `ray_spacing` radians apart (a pixel's angle, half of it when supersampled)."""
    origins = np.broadcast_to(origins, directions.shape)
    result = scene.raycaster.cast_rays(_rays(origins, directions))
    t_hit = result["t_hit"].numpy().astype(np.float64)
    geometry = result["geometry_ids"].numpy()
    primitive = result["primitive_ids"].numpy()
    facet = result["primitive_normals"].numpy().astype(np.float64)
    normal = facet.copy()
    hit = np.isfinite(t_hit)
    point = origins + np.where(hit, t_hit, 0.0)[:, None] * directions
    on_terrain = hit & (geometry == scene.terrain_geometry)
    on_object = hit & ~on_terrain
    n = len(t_hit)
    instance = np.zeros(n, np.uint32)
    material = np.zeros(n, np.uint8)
    albedo = np.zeros(n, np.float64)
    uv = result["primitive_uvs"].numpy()
    if on_terrain.any():  # smooth shading across the heightfield's facets
        x, y = point[on_terrain, 0], point[on_terrain, 1]
        terrain = scene.terrain
        cells = terrain.triangle_cells(primitive[on_terrain], x, y)
        instance[on_terrain] = cells.nearest(terrain.crater_ids)
        corners = scene.terrain_triangles[primitive[on_terrain]]
        smooth = _interpolate(scene.terrain_normals, corners, uv[on_terrain])
        smooth /= np.linalg.norm(smooth, axis=1, keepdims=True)
        ray = directions[on_terrain]
        mu = np.clip(np.abs(np.einsum("ij,ij->i", smooth, ray)), MIN_INCIDENCE, 1.0)
        minor = t_hit[on_terrain] * ray_spacing
        texture, slopes = _ground_texture(terrain, cells, x, y, minor, mu, ray)
        albedo[on_terrain] = REGOLITH_ALBEDO * cells.interpolate(terrain.ejecta) * texture
        smooth[:, 0] -= slopes[:, 0] * smooth[:, 2]  # bump-map onto the smooth normal
        smooth[:, 1] -= slopes[:, 1] * smooth[:, 2]
        normal[on_terrain] = smooth
    if on_object.any():
        objects = scene.objects
        prim = primitive[on_object]
        instance[on_object] = objects.instance[prim]
        material[on_object] = objects.material[prim]
        albedo[on_object] = objects.albedo[prim]
        smooth = objects.material[prim] == STONE
        if smooth.any():  # rocks: smooth between vertices, flat on the fracture faces
            rows = np.flatnonzero(on_object)[smooth]
            normal[rows] = _interpolate(
                objects.vertex_normals, objects.triangles[prim[smooth]], uv[rows]
            )
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    # The side the ray sees is the facet's: a smoothed or bump-mapped normal can lean away from a
    # grazing ray (a far slope, a rock's rim) and must not be turned over with it.
    facing = np.einsum("ij,ij->i", facet, directions) > 0
    normal[facing] *= -1.0
    normal[~hit] = 0.0
    return Hits(np.where(hit, t_hit, np.inf), instance, material, albedo, normal, point)


def sunlit(scene: SiteScene, hits: Hits, sun: np.ndarray) -> np.ndarray:
    """Which hits the sun reaches: facing it and not in another surface's cast shadow."""
    lit = np.isfinite(hits.range) & (hits.normal @ sun > 0)
    candidates = np.flatnonzero(lit)
    if candidates.size:
        start = hits.point[candidates] + 2e-3 * hits.normal[candidates]
        occluded = scene.raycaster.test_occlusions(
            _rays(start, np.broadcast_to(sun, start.shape))
        ).numpy()
        lit[candidates[occluded]] = False
    return lit


def shade(
    scene: SiteScene,
    hits: Hits,
    directions: np.ndarray,
    sun: np.ndarray,
    lit: np.ndarray | None = None,
) -> np.ndarray:
    """Radiance (relative units) of each hit, with cast shadows; 0 for sky.

    `lit`: sunlit() of these hits, where it is already known.
    """
    hit = np.isfinite(hits.range)
    n = hits.normal
    mu0 = n @ sun
    mu = np.clip(-np.einsum("ij,ij->i", n, directions), 1e-3, None)
    lit = sunlit(scene, hits, sun) if lit is None else lit
    mu0 = np.clip(mu0, 0.0, None)
    phase = np.arccos(np.clip(-(directions @ sun), -1.0, 1.0))
    phase_curve = np.exp(-0.75 * phase) * (1.0 + 0.35 * np.exp(-phase / 0.08))
    lommel_seeliger = mu0 / (mu0 + mu) * phase_curve
    brdf = lommel_seeliger.copy()
    stone = hits.material == STONE
    brdf[stone] = 0.5 * lommel_seeliger[stone] + 0.3 * mu0[stone]
    for material, diffuse, gloss, power in ((METAL, 0.45, 1.5, 40.0), (PANEL, 0.3, 2.5, 200.0)):
        shiny = hits.material == material
        if shiny.any():
            half = sun - directions[shiny]
            half /= np.linalg.norm(half, axis=1, keepdims=True)
            specular = np.clip(np.einsum("ij,ij->i", n[shiny], half), 0, 1) ** power
            brdf[shiny] = diffuse * mu0[shiny] + gloss * specular * (mu0[shiny] > 0)
    radiance = hits.albedo * np.where(lit, brdf, 0.0) + AMBIENT * hits.albedo
    radiance[~hit] = 0.0
    return radiance


@dataclass(frozen=True)
class ViewTruth:
    """Per-pixel truth of one image: range along each ray (NaN: sky), instance, normal, shadow."""

    range: np.ndarray  # (H, W) float32, metres from the ray origin
    instance: np.ndarray  # (H, W) uint32, 0 where no object
    normal: np.ndarray  # (H, W, 3) float32, site frame
    shadow: np.ndarray  # (H, W) bool, a surface the sun does not reach (sky: False)


def pixel_grid(width: int, height: int, offset: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    xs, ys = np.meshgrid(np.arange(width) + offset[0], np.arange(height) + offset[1])
    return np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)


SUPERSAMPLE_OFFSETS = ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25))


def render_view(
    scene: SiteScene, camera: CameraModel, sun: np.ndarray, *, supersample: bool = True
) -> tuple[np.ndarray, ViewTruth]:
    """Radiance (H, W) and truth of the image `camera` (a model in the site frame) takes."""
    width, height = camera.image_size
    angle = pixel_angle(camera)
    origins, directions = camera.unproject(pixel_grid(width, height))
    hits = cast(scene, origins, directions, ray_spacing=angle)
    lit = sunlit(scene, hits, sun)
    if supersample:  # four rays a pixel for the picture; the truth stays at pixel centres
        radiance = np.zeros(width * height)
        for offset in SUPERSAMPLE_OFFSETS:
            o, d = camera.unproject(pixel_grid(width, height, offset))
            radiance += shade(scene, cast(scene, o, d, ray_spacing=angle / 2), d, sun)
        radiance /= len(SUPERSAMPLE_OFFSETS)
    else:
        radiance = shade(scene, hits, directions, sun, lit)
    truth = ViewTruth(
        range=np.where(np.isfinite(hits.range), hits.range, np.nan)
        .astype(np.float32)
        .reshape(height, width),
        instance=hits.instance.reshape(height, width),
        normal=hits.normal.astype(np.float32).reshape(height, width, 3),
        shadow=(np.isfinite(hits.range) & ~lit).reshape(height, width),
    )
    return radiance.reshape(height, width), truth


__all__ = [
    "CLASSES",
    "Hits",
    "SiteScene",
    "ViewTruth",
    "build_scene",
    "cast",
    "pixel_angle",
    "render_view",
    "shade",
    "sunlit",
]
