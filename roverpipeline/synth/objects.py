"""Rocks and lander hardware as triangle meshes, each triangle tagged with its instance.

Rocks are fractured, flattened blobs with a power-law size distribution, partly buried;
the lander is a body on four legs with a solar panel and a ramp. All of them go into one
mesh so the ray caster holds two geometries per site (terrain and objects).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from roverpipeline.synth.terrain import Terrain

CRATER, ROCK, ARTIFACT = "crater", "rock", "artifact"
CLASSES = (CRATER, ROCK, ARTIFACT)

# Materials decide the reflectance law in the renderer.
REGOLITH, STONE, METAL, PANEL = 0, 1, 2, 3


@dataclass(frozen=True)
class SiteObject:
    """One object instance of a site: its id, class, true centroid (site frame) and size."""

    instance_id: int
    cls: str
    centroid: tuple[float, float, float]
    size_m: float


@dataclass(frozen=True)
class ObjectMeshes:
    """All object triangles of a site with, per triangle, instance id, material and albedo."""

    vertices: np.ndarray  # (N, 3) float64
    triangles: np.ndarray  # (M, 3) uint32
    vertex_normals: np.ndarray  # (N, 3)
    instance: np.ndarray  # (M,) uint32
    material: np.ndarray  # (M,) uint8
    albedo: np.ndarray  # (M,) float32
    objects: tuple[SiteObject, ...]


def _midpoint(vertices: list, midpoints: dict[tuple[int, int], int], a: int, b: int) -> int:
    """Index of the unit vertex halfway between vertices a and b, added once."""
    key = (min(a, b), max(a, b))
    if key not in midpoints:
        m = vertices[a] + vertices[b]
        vertices.append(m / np.linalg.norm(m))
        midpoints[key] = len(vertices) - 1
    return midpoints[key]


def _icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    t = (1 + 5**0.5) / 2
    v = np.array(
        [
            [-1, t, 0],
            [1, t, 0],
            [-1, -t, 0],
            [1, -t, 0],
            [0, -1, t],
            [0, 1, t],
            [0, -1, -t],
            [0, 1, -t],
            [t, 0, -1],
            [t, 0, 1],
            [-t, 0, -1],
            [-t, 0, 1],
        ],
        float,
    )
    f = np.array(
        [
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ]
    )
    vertices = list(v / np.linalg.norm(v, axis=1, keepdims=True))
    faces = f
    for _ in range(subdivisions):
        midpoints: dict[tuple[int, int], int] = {}
        new = []
        for a, b, c in faces:
            ab, bc, ca = (_midpoint(vertices, midpoints, p, q) for p, q in ((a, b), (b, c), (c, a)))
            new += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        faces = np.array(new)
    return np.array(vertices), faces.astype(np.uint32)


_SPHERES = {k: _icosphere(k) for k in (1, 2, 3)}
# 1.5-5 cm stones near the start of the traverse. They are rocks like the others, with an
# instance each: a 4 cm stone 1.5 m away is 37 px across, as big in the image as a labelled
# rock, and the detection set labels by apparent size (synth.yolo), as a person would.
GRAVEL_PER_M2 = 12.0
GRAVEL_HALF_M = 8.0


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _rotation_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    face = np.cross(b - a, c - a)
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, triangles[:, k], face)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


def rock_mesh(rng: np.random.Generator, size: float) -> tuple[np.ndarray, np.ndarray]:
    """An irregular rock about `size` across, centred on the origin, unrotated."""
    unit, faces = _SPHERES[3 if size > 0.25 else 2 if size > 0.06 else 1]
    radius = np.ones(len(unit))
    for _ in range(6):  # lumps: random low-order waves over the sphere
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        frequency = rng.uniform(1.0, 3.5)
        radius += rng.uniform(0.03, 0.1) * np.cos(
            frequency * (unit @ direction) * np.pi + rng.uniform(0, 2 * np.pi)
        )
    points = unit * radius[:, None]
    for _ in range(int(rng.integers(2, 6))):  # fractures: flat cuts
        normal = rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        offset = rng.uniform(0.55, 0.9)
        beyond = points @ normal - offset
        points -= np.maximum(beyond, 0.0)[:, None] * normal
    axes = np.array([1.0, rng.uniform(0.6, 1.0), rng.uniform(0.35, 0.75)]) * size / 2
    return points * axes, faces


def _box(center, half, rotation) -> tuple[np.ndarray, np.ndarray]:
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    vertices = (corners * half) @ rotation.T + center
    faces = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],
        ],
        np.uint32,
    )
    return vertices, faces


def _segment_box(start: np.ndarray, end: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    """A square strut from start to end."""
    axis = end - start
    length = np.linalg.norm(axis)
    z = axis / length
    x = np.cross(z, [0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    rotation = np.stack([x, np.cross(z, x), z], axis=1)
    return _box((start + end) / 2, np.array([width / 2, width / 2, length / 2]), rotation)


def lander_parts(
    position: np.ndarray, yaw: float, ground: float
) -> list[tuple[np.ndarray, np.ndarray, int, float]]:
    """The lander's boxes: (vertices, faces, material, albedo) each, standing on `ground`."""
    rot = _rotation_z(yaw)
    base = np.array([position[0], position[1], ground])
    body_half = np.array([0.9, 0.9, 0.55])
    body_center = base + np.array([0, 0, 0.75 + body_half[2]])
    parts = [(*_box(body_center, body_half, rot), METAL, 0.4)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            top = body_center + rot @ np.array([sx * 0.8, sy * 0.8, -0.45])
            foot = base + rot @ np.array([sx * 1.5, sy * 1.5, 0.05])
            parts.append((*_segment_box(top, foot, 0.08), METAL, 0.45))
            parts.append((*_box(foot, np.array([0.18, 0.18, 0.04]), rot), METAL, 0.4))
    panel_rot = rot @ _rotation_x(np.radians(25))
    panel_center = body_center + rot @ np.array([0.0, 0.0, body_half[2] + 0.35])
    parts.append((*_box(panel_center, np.array([1.3, 0.8, 0.02]), panel_rot), PANEL, 0.07))
    ramp_top = body_center + rot @ np.array([0.9, 0.0, -0.5])
    ramp_foot = base + rot @ np.array([3.0, 0.0, 0.02])
    parts.append((*_segment_box(ramp_top, ramp_foot, 0.5), METAL, 0.5))
    return parts


ROCK_MIN_M, ROCK_MAX_M, ROCK_SLOPE = 0.05, 1.5, 2.5


def sample_rock_sizes(
    rng: np.random.Generator, count: int, d_min: float = ROCK_MIN_M
) -> np.ndarray:
    """Rock sizes from `d_min` to 1.5 m, cumulative N(>D) ~ D^-2.5."""
    u = rng.uniform(size=count)
    return d_min * (1 - u * (1 - (d_min / ROCK_MAX_M) ** ROCK_SLOPE)) ** (-1 / ROCK_SLOPE)


def share_at_least(size: float) -> float:
    """The share of the rocks `sample_rock_sizes` draws that are `size` or larger."""
    tail = size**-ROCK_SLOPE - ROCK_MAX_M**-ROCK_SLOPE
    return float(tail / (ROCK_MIN_M**-ROCK_SLOPE - ROCK_MAX_M**-ROCK_SLOPE))


def place_objects(
    rng: np.random.Generator,
    terrain: Terrain,
    path: np.ndarray,
    *,
    half_size: float = 14.0,
    rock_count: int = 2000,
    lander: bool = False,
    lander_bearing: float = 0.0,
    first_id: int = 1,
    far_half_size: float = 25.0,
    far_min_size: float = 0.1,
) -> ObjectMeshes:
    """Rocks over the site (ejecta blocks around fresh craters), optionally a lander, and
    rocks of `far_min_size` and more out to `far_half_size`, as dense as the site's rocks of
    those sizes: the far field that the distance network's 10-20 m keypoints lie on is
    strewn with rocks as the near one is (smaller ones would be a few pixels across there,
    where the ground's own grain stands for them). The far rocks draw from a generator of
    their own, so the site's other objects and everything drawn after them stay as they are."""
    sizes = list(sample_rock_sizes(rng, int(rng.poisson(rock_count))))
    centers = [rng.uniform(-half_size, half_size, 2) for _ in sizes]
    for crater in terrain.craters:
        if crater.fresh and crater.radius > 1.0:
            blocks = sample_rock_sizes(rng, int(rng.poisson(4 * crater.radius)))
            for size in np.minimum(blocks, 0.4 * crater.radius):
                angle, distance = rng.uniform(0, 2 * np.pi), crater.radius * rng.uniform(0.9, 1.8)
                sizes.append(size)
                centers.append(
                    np.array([crater.x, crater.y])
                    + distance * np.array([np.cos(angle), np.sin(angle)])
                )
    vertices, faces, instance, material, albedo, objects = [], [], [], [], [], []
    vertex_count = 0
    next_id = first_id
    keep_clear = path

    def add(v: np.ndarray, f: np.ndarray, inst: int, mat: int, alb: float) -> None:
        nonlocal vertex_count
        vertices.append(v)
        faces.append(f + vertex_count)
        vertex_count += len(v)
        instance.append(np.full(len(f), inst, np.uint32))
        material.append(np.full(len(f), mat, np.uint8))
        albedo.append(np.full(len(f), alb, np.float32))

    clear_of: list[tuple[np.ndarray, float]] = []  # (centre, radius): the lander, once placed

    def add_rocks(
        rng: np.random.Generator, sizes, centers: np.ndarray, half: float, inner: float = 0.0
    ) -> None:
        """Rocks of `sizes` at `centers` inside |x|, |y| <= half (and outside the square of
        half-size `inner`), partly buried, clear of the rover's path and of `clear_of`."""
        nonlocal next_id
        grounds = terrain.height_at(centers[:, 0], centers[:, 1])
        for size, (x, y), ground in zip(sizes, centers, grounds):
            if abs(x) > half or abs(y) > half or (abs(x) <= inner and abs(y) <= inner):
                continue
            if (
                size > 0.15
                and np.min(np.hypot(keep_clear[:, 0] - x, keep_clear[:, 1] - y)) < size + 0.6
            ):
                continue  # the rover drives around big rocks
            if any(np.hypot(x - c[0], y - c[1]) < r + size / 2 for c, r in clear_of):
                continue
            local, f = rock_mesh(rng, size)
            rotation = _rotation_z(rng.uniform(0, 2 * np.pi)) @ _rotation_x(rng.normal(0, 0.15))
            half_height = np.ptp(local[:, 2]) / 2
            burial = rng.uniform(0.2, 0.6)
            center = np.array([x, y, ground + half_height * (1 - 2 * burial)])
            v = local @ rotation.T + center
            add(v, f, next_id, STONE, float(rng.uniform(0.13, 0.24)))
            objects.append(SiteObject(next_id, ROCK, tuple(v.mean(axis=0)), float(size)))
            next_id += 1

    add_rocks(rng, sizes, np.array(centers).reshape(-1, 2), half_size)
    stones = int(rng.poisson(GRAVEL_PER_M2 * (2 * GRAVEL_HALF_M) ** 2))
    spots = path[0] + rng.uniform(-GRAVEL_HALF_M, GRAVEL_HALF_M, (stones, 2))
    for (x, y), ground in zip(spots, terrain.height_at(spots[:, 0], spots[:, 1])):
        size = rng.uniform(0.015, 0.05)
        local, f = rock_mesh(rng, size)
        v = local @ _rotation_z(rng.uniform(0, 2 * np.pi)).T + np.array([x, y, ground])
        add(v, f, next_id, STONE, float(rng.uniform(0.12, 0.22)))
        objects.append(SiteObject(next_id, ROCK, tuple(v.mean(axis=0)), float(size)))
        next_id += 1
    if lander:  # in view of the first stop, off the path
        start = path[0]
        for _ in range(50):
            angle = lander_bearing + rng.uniform(-0.35, 0.35)
            position = start + rng.uniform(12.0, 20.0) * np.array([np.cos(angle), np.sin(angle)])
            if np.min(np.hypot(path[:, 0] - position[0], path[:, 1] - position[1])) > 5.0:
                break
        ground = float(terrain.height_at(np.array([position[0]]), np.array([position[1]]))[0])
        parts = lander_parts(position, rng.uniform(0, 2 * np.pi), ground)
        for v, f, mat, alb in parts:
            add(v, f, next_id, mat, alb)
        all_v = np.concatenate([p[0] for p in parts])
        centre = (all_v.min(axis=0) + all_v.max(axis=0)) / 2
        reach = float(np.ptp(all_v[:, :2], axis=0).max())
        objects.append(SiteObject(next_id, ARTIFACT, tuple(centre), reach))
        next_id += 1
        clear_of.append((centre[:2], reach / 2))
    if far_half_size > half_size:
        (far,) = rng.spawn(1)  # draws nothing from `rng`
        density = rock_count * share_at_least(far_min_size) / (2 * half_size) ** 2
        count = int(far.poisson(density * (2 * far_half_size) ** 2))
        sizes = sample_rock_sizes(far, count, d_min=far_min_size)
        centers = far.uniform(-far_half_size, far_half_size, (count, 2))
        add_rocks(far, sizes, centers, far_half_size, inner=half_size)
    v = np.concatenate(vertices) if vertices else np.zeros((0, 3))
    f = np.concatenate(faces) if faces else np.zeros((0, 3), np.uint32)
    return ObjectMeshes(
        vertices=v,
        triangles=f.astype(np.uint32),
        vertex_normals=vertex_normals(v, f) if len(f) else v.copy(),
        instance=np.concatenate(instance) if instance else np.zeros(0, np.uint32),
        material=np.concatenate(material) if material else np.zeros(0, np.uint8),
        albedo=np.concatenate(albedo) if albedo else np.zeros(0, np.float32),
        objects=tuple(objects),
    )
