"""Lunar terrain of one site: a fractal heightfield, a crater population and rover tracks.

The site frame is x east, y north, z up, metres, origin at the site centre. Heights are
sampled on a tensor grid with 2 cm cells over the site (a NavCam pixel covers 2 cm at
28 m, so nothing finer is seen) and cells growing outwards to a far field of a few
hundred metres, seen only at grazing angles, that gives frames a horizon.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

# Roughness spectrum: power spectral density ~ k^-SPECTRAL_SLOPE (a fractal surface with
# Hurst exponent (slope - 2) / 2 = 0.8), scaled to RMS_ROUGHNESS_M over the site, plus a
# rougher centimetre-scale component and a field of pebbles and clods, which is most of
# what the near field of a real NavCam frame shows.
SPECTRAL_SLOPE = 3.6
RMS_ROUGHNESS_M = 0.03
MICRO_SLOPE = 2.4
MICRO_RMS_M = 0.003
CLODS_PER_M2 = 25.0
# Below the 2 cm mesh: a periodic texture of grain-scale albedo and slope (bump mapping).
GRAIN_CELL_M = 0.004
GRAIN_TILE = 512
GRAIN_RMS_M = 0.0012
GRAIN_ALBEDO = 0.16


@dataclass(frozen=True)
class Crater:
    """A crater: rim centre (x, y), rim radius, depth below the surrounding plain, freshness."""

    x: float
    y: float
    radius: float
    depth: float
    rim_height: float
    fresh: bool


@dataclass(frozen=True)
class GridCells:
    """Grid cells (row i, column j) of points and their fractional positions in them."""

    i: np.ndarray
    j: np.ndarray
    fx: np.ndarray
    fy: np.ndarray

    def interpolate(self, grid: np.ndarray) -> np.ndarray:
        """Bilinear interpolation of a node field."""
        i, j, fx, fy = self.i, self.j, self.fx, self.fy
        top = grid[i, j] * (1 - fx) + grid[i, j + 1] * fx
        bottom = grid[i + 1, j] * (1 - fx) + grid[i + 1, j + 1] * fx
        return top * (1 - fy) + bottom * fy

    def nearest(self, grid: np.ndarray) -> np.ndarray:
        """The value at each point's nearest node."""
        return grid[self.i + (self.fy >= 0.5), self.j + (self.fx >= 0.5)]


@dataclass(frozen=True)
class Terrain:
    """Heights on a tensor grid: z[i, j] is the height at (xs[j], ys[i])."""

    xs: np.ndarray
    ys: np.ndarray
    z: np.ndarray
    craters: tuple[Crater, ...]
    albedo: np.ndarray  # relative albedo on the same grid (fresh ejecta is brighter)
    crater_ids: np.ndarray  # 1 + index of the smallest crater bowl at a node, 0 outside
    grain: Grain

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinearly interpolated height at points (x, y)."""
        return self.cells(x, y).interpolate(self.z)

    def cells(self, x: np.ndarray, y: np.ndarray) -> GridCells:
        """Where points (x, y) fall on the grid, to interpolate several fields at once."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        j = np.clip(np.searchsorted(self.xs, x) - 1, 0, len(self.xs) - 2)
        i = np.clip(np.searchsorted(self.ys, y) - 1, 0, len(self.ys) - 2)
        fx = np.clip((x - self.xs[j]) / (self.xs[j + 1] - self.xs[j]), 0.0, 1.0)
        fy = np.clip((y - self.ys[i]) / (self.ys[i + 1] - self.ys[i]), 0.0, 1.0)
        return GridCells(i, j, fx, fy)

    def vertex_normals(self) -> np.ndarray:
        """Unit surface normals at the grid nodes, (N, 3) in the order of mesh()'s vertices."""
        dz_dy, dz_dx = np.gradient(self.z, self.ys, self.xs)
        normals = np.stack([-dz_dx, -dz_dy, np.ones_like(self.z)], axis=-1).reshape(-1, 3)
        return (normals / np.linalg.norm(normals, axis=1, keepdims=True)).astype(np.float32)

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """(vertices (N, 3) float32, triangles (M, 3) uint32) of the heightfield."""
        gx, gy = np.meshgrid(self.xs, self.ys)
        vertices = np.stack([gx.ravel(), gy.ravel(), self.z.ravel()], axis=1).astype(np.float32)
        rows, cols = self.z.shape
        index = np.arange(rows * cols, dtype=np.uint32).reshape(rows, cols)
        a, b = index[:-1, :-1].ravel(), index[:-1, 1:].ravel()
        c, d = index[1:, :-1].ravel(), index[1:, 1:].ravel()
        triangles = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
        return vertices, triangles


def _axis(fine_half: float, fine_cell: float, site_half: float, far_half: float) -> np.ndarray:
    """Node coordinates: uniform fine_cell inside |x| <= fine_half, cells growing slowly
    (3 % a step) to the site's edge, then fast (12 %) out to far_half."""
    fine = np.arange(0.0, fine_half + 1e-9, fine_cell)
    outer = [fine[-1]]
    cell = fine_cell
    while outer[-1] < far_half:
        cell *= 1.03 if outer[-1] < site_half else 1.12
        outer.append(outer[-1] + cell)
    positive = np.concatenate([fine, outer[1:]])
    return np.concatenate([-positive[:0:-1], positive])


def _fractal_noise(
    rng: np.random.Generator, n: int, cell: float, slope: float = SPECTRAL_SLOPE
) -> np.ndarray:
    """A periodic n x n fractal field (RMS 1) by spectral synthesis, PSD ~ k^-slope."""
    k = np.fft.fftfreq(n, d=cell)
    kk = np.sqrt(k[None, :] ** 2 + k[:, None] ** 2)
    kk[0, 0] = np.inf
    amplitude = kk ** (-slope / 2.0)
    spectrum = (rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n))) * amplitude
    field = np.fft.ifft2(spectrum).real
    return field / field.std()


def _clods(rng: np.random.Generator, n: int, cell: float) -> np.ndarray:
    """Heights of scattered clods and buried pebbles (5-15 cm across, about half as high)."""
    k = np.fft.fftfreq(n, d=cell)
    k2 = k[None, :] ** 2 + k[:, None] ** 2
    heights = np.zeros((n, n))
    for sigma, density in ((0.015, 0.7), (0.03, 0.3)):  # two sizes of rounded bump
        count = int(rng.poisson(density * CLODS_PER_M2 * (n * cell) ** 2))
        impulses = np.zeros((n, n))
        rows, cols = rng.integers(0, n, count), rng.integers(0, n, count)
        np.add.at(impulses, (rows, cols), sigma * rng.uniform(0.15, 0.5, count))
        kernel = np.exp(-2 * np.pi**2 * sigma**2 * k2)  # unit-peak Gaussian bumps
        heights += np.fft.ifft2(np.fft.fft2(impulses) * kernel).real * (
            2 * np.pi * sigma**2 / cell**2
        )
    return heights


@dataclass(frozen=True)
class Grain:
    """Sub-mesh surface texture: relative albedo and height slopes on a periodic tile."""

    albedo: np.ndarray
    slope_x: np.ndarray
    slope_y: np.ndarray

    @classmethod
    def create(cls, rng: np.random.Generator) -> Grain:
        height = GRAIN_RMS_M * _fractal_noise(rng, GRAIN_TILE, GRAIN_CELL_M, 2.2)
        slope_y, slope_x = np.gradient(height, GRAIN_CELL_M)
        albedo = 1.0 + GRAIN_ALBEDO * _fractal_noise(rng, GRAIN_TILE, GRAIN_CELL_M, 1.6)
        return cls(
            albedo.astype(np.float32), slope_x.astype(np.float32), slope_y.astype(np.float32)
        )

    def sample(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(albedo, dz/dx, dz/dy) of the texture at points (x, y), nearest texel."""
        j = np.floor(x / GRAIN_CELL_M).astype(np.int64) % GRAIN_TILE
        i = np.floor(y / GRAIN_CELL_M).astype(np.int64) % GRAIN_TILE
        return self.albedo[i, j], self.slope_x[i, j], self.slope_y[i, j]


def _sample_periodic(field: np.ndarray, cell: float, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of a periodic uniform-grid field at the tensor grid (x, y)."""
    n = field.shape[0]
    fx, fy = x / cell, y / cell
    j0, i0 = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
    tx, ty = (fx - j0)[None, :], (fy - i0)[:, None]
    j0, i0 = j0 % n, i0 % n
    j1, i1 = (j0 + 1) % n, (i0 + 1) % n
    top = field[i0[:, None], j0[None, :]] * (1 - tx) + field[i0[:, None], j1[None, :]] * tx
    bottom = field[i1[:, None], j0[None, :]] * (1 - tx) + field[i1[:, None], j1[None, :]] * tx
    return top * (1 - ty) + bottom * ty


def _far_undulation(rng: np.random.Generator, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Long-wavelength relief (20-150 m waves, about 1 m high at 150 m) that shapes the horizon."""
    gx, gy = np.meshgrid(x, y)
    z = np.zeros_like(gx)
    for _ in range(12):
        wavelength = rng.uniform(20.0, 150.0)
        angle, phase = rng.uniform(0, 2 * np.pi, 2)
        amplitude = 0.25 * (wavelength / 100.0) ** 1.5 * rng.uniform(0.5, 1.0)
        z += amplitude * np.sin(
            2 * np.pi * (gx * np.cos(angle) + gy * np.sin(angle)) / wavelength + phase
        )
    # flat where the rover works, so the site keeps the statistics of its fine roughness
    r = np.hypot(gx, gy)
    return z * np.clip((r - 10.0) / 30.0, 0.0, 1.0) ** 2


def crater_profile(r: np.ndarray, crater: Crater) -> np.ndarray:
    """Height change at distance r from a crater's centre: bowl, raised rim, ejecta blanket."""
    s = r / crater.radius
    if crater.fresh:
        inside = (
            crater.rim_height
            - (crater.depth + crater.rim_height) * np.clip(1.0 - s * s, 0, 1) ** 1.3
        )
        outside = crater.rim_height * np.maximum(s, 1.0) ** -3.0
    else:  # degraded: shallow, softened rim, no sharp edge
        inside = (
            crater.rim_height * np.cos(np.pi * 0.5 * np.clip(1 - s, 0, 1)) ** 2
            - crater.depth * np.clip(1 - s * s, 0, 1) ** 2
        )
        outside = crater.rim_height * np.exp(-(((np.maximum(s, 1.0) - 1.0) / 0.35) ** 2))
    return np.where(s < 1.0, inside, np.where(s < 3.0, outside, 0.0))


def sample_craters(
    rng: np.random.Generator, half_size: float, keep_clear: np.ndarray
) -> tuple[Crater, ...]:
    """A power-law crater population, 0.1 m to tens of metres across, none under the rover path."""
    count = int(rng.poisson(900))
    d_min, d_max, slope = 0.1, 30.0, 1.8  # cumulative N(>D) ~ D^-1.8
    u = rng.uniform(size=count)
    diameters = d_min * (1 - u * (1 - (d_min / d_max) ** slope)) ** (-1 / slope)
    if rng.uniform() < 0.5:  # some sites have a big crater in view
        diameters = np.append(diameters, rng.uniform(6.0, 24.0))
    craters = []
    for diameter in np.sort(diameters)[::-1]:
        radius = diameter / 2
        for _ in range(20):
            x, y = rng.uniform(-half_size + radius, half_size - radius, 2)
            if np.min(np.hypot(keep_clear[:, 0] - x, keep_clear[:, 1] - y)) > radius + 0.8:
                break
        else:
            continue  # no room for it off the path
        fresh = bool(rng.uniform() < (0.35 if diameter > 1.0 else 0.2))
        depth_ratio = rng.uniform(0.15, 0.2) if fresh else rng.uniform(0.04, 0.1)
        rim_ratio = rng.uniform(0.03, 0.045) if fresh else rng.uniform(0.005, 0.015)
        craters.append(Crater(x, y, radius, depth_ratio * diameter, rim_ratio * diameter, fresh))
    return tuple(craters)


def _track_depth(x: np.ndarray, y: np.ndarray, track: np.ndarray) -> np.ndarray:
    """Depth of two wheel ruts along a polyline track (0.6 m apart, 0.15 m wide, 1.5 cm deep, treaded)."""
    gx, gy = np.meshgrid(x, y)
    depth = np.zeros_like(gx)
    for (x0, y0), (x1, y1) in itertools.pairwise(track):
        seg = np.array([x1 - x0, y1 - y0])
        length = np.linalg.norm(seg)
        along_dir, across_dir = seg / length, np.array([-seg[1], seg[0]]) / length
        box = (np.abs(gx - (x0 + x1) / 2) < length / 2 + 1) & (
            np.abs(gy - (y0 + y1) / 2) < length / 2 + 1
        )
        px, py = gx[box] - x0, gy[box] - y0
        along = px * along_dir[0] + py * along_dir[1]
        across = px * across_dir[0] + py * across_dir[1]
        on = (along >= 0) & (along <= length)
        rut = np.zeros_like(along)
        for offset in (-0.3, 0.3):
            w = np.abs(across - offset) / 0.075
            tread = 0.5 + 0.5 * np.cos(2 * np.pi * along / 0.06)
            rut = np.maximum(rut, np.where(w < 1, (1 - w * w) * (0.012 + 0.004 * tread), 0.0))
        depth[box] = np.maximum(depth[box], np.where(on, rut, 0.0))
    return depth


def make_terrain(
    rng: np.random.Generator,
    *,
    path: np.ndarray,
    track: np.ndarray | None = None,
    half_size: float = 15.0,
    fine_half: float = 8.0,
    cell: float = 0.02,
    far_half: float = 300.0,
) -> Terrain:
    """The terrain of one site around a rover path ((N, 2) stops) and an optional old track."""
    xs = _axis(fine_half, cell, half_size, far_half)
    ys = xs.copy()
    n = round(2 * half_size / cell)
    field = RMS_ROUGHNESS_M * _fractal_noise(rng, n, cell)
    field += MICRO_RMS_M * _fractal_noise(rng, n, cell, MICRO_SLOPE) + _clods(rng, n, cell)
    z = _sample_periodic(field, cell, xs, ys) + _far_undulation(rng, xs, ys)
    albedo_field = (
        1.0 + 0.07 * _fractal_noise(rng, n, cell, 3.0) + 0.06 * _fractal_noise(rng, n, cell, 1.2)
    )
    albedo = _sample_periodic(albedo_field, cell, xs, ys)
    craters = sample_craters(rng, half_size, path)
    gx, gy = np.meshgrid(xs, ys)
    crater_ids = np.zeros(z.shape, np.uint32)
    for index, crater in enumerate(craters):  # largest first: smaller bowls overwrite ids
        reach = 3.0 * crater.radius
        cols = np.flatnonzero(np.abs(xs - crater.x) < reach)
        rows = np.flatnonzero(np.abs(ys - crater.y) < reach)
        if cols.size == 0 or rows.size == 0:
            continue
        window = np.ix_(rows, cols)
        r = np.hypot(gx[window] - crater.x, gy[window] - crater.y)
        z[window] += crater_profile(r, crater)
        crater_ids[window] = np.where(r < crater.radius, index + 1, crater_ids[window])
        if crater.fresh:  # bright ejecta, fading out to two radii
            s = r / crater.radius
            albedo[window] *= 1.0 + 0.18 * np.clip(2.0 - s, 0.0, 1.0) * (s > 0.6)
    if track is not None:
        z -= _track_depth(xs, ys, track)
    return Terrain(
        xs=xs,
        ys=ys,
        z=z,
        craters=craters,
        albedo=albedo,
        crater_ids=crater_ids,
        grain=Grain.create(rng),
    )
