"""Lunar terrain of one site: a fractal heightfield, a crater population and rover tracks.

The site frame is x east, y north, z up, metres, origin at the site centre. Heights are
sampled on a tensor grid with 2 cm cells near the rover (a NavCam pixel covers 2 cm at
28 m, so nothing finer is seen) and cells growing outwards to a far field of a few
hundred metres, seen only at grazing angles, that gives frames a horizon.

The site's fine relief and albedo are periodic 2 cm fields over the site, and a grain
texture of 4 mm texels lies under them. Each is kept as a level-of-detail pyramid
(`Pyramid`): a mesh node takes the heights of the level that matches its spacing, so
the coarse outer mesh carries the band-limited relief rather than aliased samples of
it, and the renderer reads albedo and bump slopes at the level of each pixel's
footprint, so that both cameras of a pair see the same band-limited texture at every
range.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cv2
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
    """Heights on a tensor grid: z[i, j] is the height at (xs[j], ys[i]), and the textures
    the renderer reads below the mesh."""

    xs: np.ndarray
    ys: np.ndarray
    z: np.ndarray
    craters: tuple[Crater, ...]
    ejecta: np.ndarray  # relative albedo of fresh ejecta on the same grid (1 elsewhere)
    crater_ids: np.ndarray  # 1 + index of the smallest crater bowl at a node, 0 outside
    fine: Pyramid  # the site's fine field: relative albedo, dz/dx, dz/dy of its relief
    grain: Pyramid  # the grain under it: relative albedo, dz/dx, dz/dy

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinearly interpolated height at points (x, y)."""
        return self.cells(x, y).interpolate(self.z)

    def cells(self, x: np.ndarray, y: np.ndarray) -> GridCells:
        """Where points (x, y) fall on the grid, to interpolate several fields at once."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        j = np.clip(np.searchsorted(self.xs, x) - 1, 0, len(self.xs) - 2)
        i = np.clip(np.searchsorted(self.ys, y) - 1, 0, len(self.ys) - 2)
        return self._in_cells(i, j, x, y)

    def triangle_cells(self, triangles: np.ndarray, x: np.ndarray, y: np.ndarray) -> GridCells:
        """The cells of points (x, y) on mesh() triangles `triangles`: mesh() lists the
        cells' first triangles, then their second ones, row by row (no search needed)."""
        cell = np.asarray(triangles, np.int64) % ((len(self.ys) - 1) * (len(self.xs) - 1))
        i, j = np.divmod(cell, len(self.xs) - 1)
        return self._in_cells(i, j, np.asarray(x, np.float64), np.asarray(y, np.float64))

    def _in_cells(self, i: np.ndarray, j: np.ndarray, x: np.ndarray, y: np.ndarray) -> GridCells:
        fx = np.clip((x - self.xs[j]) / (self.xs[j + 1] - self.xs[j]), 0.0, 1.0)
        fy = np.clip((y - self.ys[i]) / (self.ys[i + 1] - self.ys[i]), 0.0, 1.0)
        return GridCells(i, j, fx, fy)

    def mesh_level(self, cells: GridCells) -> np.ndarray:
        """The fine pyramid's level whose relief the mesh carries at points in `cells`."""
        level_x, level_y = node_levels(self.fine, self.xs, self.ys)
        along_x = level_x[cells.j] * (1 - cells.fx) + level_x[cells.j + 1] * cells.fx
        along_y = level_y[cells.i] * (1 - cells.fy) + level_y[cells.i + 1] * cells.fy
        return np.maximum(along_x, along_y)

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
class Pyramid:
    """Level-of-detail pyramid of a periodic square field with a few channels.

    Level L is the field band-limited and resampled to m_L = n / 2^L texels a period
    (Fourier cropping, exact for a periodic field of any size), down to the mean at one
    texel. Texel (i, j) of a level lies at (x, y) = (j, i) x period / m_L. The levels lie
    side by side in one atlas image, each with its first row and column repeated after
    its last, so that OpenCV's remap reads every point at its own level bilinearly in one
    call.
    """

    atlas: np.ndarray  # (rows, columns, channels) float32
    sizes: np.ndarray  # (levels,) m_L, texels along each side of level L
    origins: np.ndarray  # (levels, 2) atlas column and row of level L's texel (0, 0)
    period: float  # metres

    @classmethod
    def of_fields(cls, fields: list[np.ndarray], period: float) -> Pyramid:
        """The pyramid of periodic n x n fields (one channel each) over `period` metres."""
        n = fields[0].shape[0]
        spectra = [np.fft.fft2(f) for f in fields]
        k = np.fft.fftfreq(n, d=1.0 / n).astype(np.int64)  # integer wavenumbers
        sizes = [n]
        while sizes[-1] > 1:  # halving, until 3 texels (the first harmonics) and then the mean
            half = round(sizes[-1] / 2)
            sizes.append(half if half >= 3 else 1)
        # level 0 at the top left, the coarser ones in a column to its right
        origins = [(0, 0)] + [(n + 1, sum(m + 1 for m in sizes[1:i])) for i in range(1, len(sizes))]
        rows = max(n + 1, origins[-1][1] + sizes[-1] + 1)
        atlas = np.zeros((rows, n + 1 + sizes[1] + 1, len(fields)), np.float32)
        for m, (column, row) in zip(sizes, origins, strict=True):
            if m == n:
                level = np.stack(fields, axis=-1)
            else:
                half = (m - 1) // 2  # a symmetric band without the Nyquist term: real
                keep = np.flatnonzero(np.abs(k) <= half)
                dest = k[keep] % m
                cropped = np.zeros((m, m, len(fields)), complex)
                cropped[np.ix_(dest, dest)] = np.stack([f[np.ix_(keep, keep)] for f in spectra], -1)
                level = np.fft.ifft2(cropped, axes=(0, 1)).real * (m * m / (n * n))
            wrapped = np.pad(level, ((0, 1), (0, 1), (0, 0)), mode="wrap")
            atlas[row : row + m + 1, column : column + m + 1] = wrapped
        return cls(atlas, np.array(sizes, np.int64), np.array(origins, np.float64), float(period))

    @property
    def cell(self) -> float:
        """Texel size of level 0, metres."""
        return self.period / int(self.sizes[0])

    @property
    def top(self) -> int:
        """The coarsest level (one texel: the mean)."""
        return len(self.sizes) - 1

    def level(self, index: int) -> np.ndarray:
        """Level `index` as an (m, m, channels) array."""
        m = int(self.sizes[index])
        column, row = self.origins[index].astype(int)
        return self.atlas[row : row + m, column : column + m]

    def level_of(self, footprint: np.ndarray) -> np.ndarray:
        """The fractional level whose texels are as large as `footprint` (metres): 0 for
        anything finer than level 0, the top for anything coarser than the period."""
        with np.errstate(divide="ignore"):
            scale = np.log2(np.asarray(footprint, np.float64))
        cells = np.log2(self.period / self.sizes)
        return np.interp(scale, cells, np.arange(len(self.sizes), dtype=np.float64))

    def sample(self, x: np.ndarray, y: np.ndarray, level: np.ndarray | float) -> np.ndarray:
        """(N, channels) at points (x, y), trilinear: bilinear in the two levels around each
        point's fractional `level`, blended."""
        x, y = np.asarray(x, np.float32).ravel(), np.asarray(y, np.float32).ravel()
        level = np.clip(np.broadcast_to(np.asarray(level, np.float32), x.shape), 0, self.top)
        fine = level.astype(np.int64)
        t = level - fine
        # positions in the period (float32: 20 um 300 m out), then in the atlas
        period, inverse = np.float32(self.period), np.float32(1.0 / self.period)
        wx, wy = x - period * np.floor(x * inverse), y - period * np.floor(y * inverse)
        out = self._bilinear(wx, wy, fine)
        blend = np.flatnonzero(t)
        if 4 * blend.size > x.size:  # most points: reading all is cheaper than picking them
            coarse = self._bilinear(wx, wy, np.minimum(fine + 1, self.top))
            coarse -= out
            coarse *= t[:, None]
            out += coarse
        elif blend.size:
            coarse = self._bilinear(wx[blend], wy[blend], fine[blend] + 1)
            out[blend] += t[blend, None] * (coarse - out[blend])
        return out

    def _bilinear(self, wx: np.ndarray, wy: np.ndarray, level: np.ndarray) -> np.ndarray:
        """Bilinear samples at positions in the period (float32) at whole levels."""
        scale = np.take((self.sizes / self.period).astype(np.float32), level)
        column, row = (np.take(origin, level) for origin in self.origins.T.astype(np.float32))
        return _remap(self.atlas, wx * scale + column, wy * scale + row)


_REMAP_WIDTH = 1024  # remap's maps are images, each side under 32767


def _remap(image: np.ndarray, columns: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Bilinear samples (N, channels) of an image at fractional (column, row) positions."""
    n = columns.size
    padded = -(-n // _REMAP_WIDTH) * _REMAP_WIDTH
    maps = np.empty((2, padded), np.float32)
    maps[0, :n], maps[1, :n] = columns, rows
    maps[:, n:] = 0.0
    shape = (padded // _REMAP_WIDTH, _REMAP_WIDTH)
    out = cv2.remap(
        image,
        maps[0].reshape(shape),
        maps[1].reshape(shape),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return out.reshape(padded, image.shape[2])[:n]


def _slopes(height: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """(dz/dx, dz/dy) of a periodic field by central differences (as np.gradient, wrapped)."""
    slope_x = (np.roll(height, -1, axis=1) - np.roll(height, 1, axis=1)) / (2 * cell)
    slope_y = (np.roll(height, -1, axis=0) - np.roll(height, 1, axis=0)) / (2 * cell)
    return slope_x, slope_y


def _grain_pyramid(rng: np.random.Generator) -> Pyramid:
    """Sub-mesh surface texture on a periodic tile: channels relative albedo, dz/dx, dz/dy."""
    height = GRAIN_RMS_M * _fractal_noise(rng, GRAIN_TILE, GRAIN_CELL_M, 2.2)
    albedo = 1.0 + GRAIN_ALBEDO * _fractal_noise(rng, GRAIN_TILE, GRAIN_CELL_M, 1.6)
    return Pyramid.of_fields([albedo, *_slopes(height, GRAIN_CELL_M)], GRAIN_TILE * GRAIN_CELL_M)


def node_levels(pyramid: Pyramid, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pyramid's levels matching a tensor grid's node spacing along x (per column) and
    y (per row); a node's relief is band-limited to the coarser of its two."""
    return pyramid.level_of(np.gradient(xs)), pyramid.level_of(np.gradient(ys))


def grid_heights(heights: Pyramid, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """A periodic relief's heights at the nodes of the tensor grid (xs, ys), each node's
    band-limited to its spacing: the fine cells carry the relief itself, coarser cells the
    relief they can hold, never aliases of what is finer than them."""
    level_x, level_y = node_levels(heights, xs, ys)
    gx, gy = np.meshgrid(xs, ys)
    level = np.maximum(level_x[None, :], level_y[:, None])
    z = heights.sample(gx.ravel(), gy.ravel(), level.ravel())[:, 0]
    return z.reshape(gx.shape).astype(np.float64)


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
    period = n * cell
    field = RMS_ROUGHNESS_M * _fractal_noise(rng, n, cell)
    field += MICRO_RMS_M * _fractal_noise(rng, n, cell, MICRO_SLOPE) + _clods(rng, n, cell)
    z = grid_heights(Pyramid.of_fields([field], period), xs, ys) + _far_undulation(rng, xs, ys)
    albedo_field = (
        1.0 + 0.07 * _fractal_noise(rng, n, cell, 3.0) + 0.06 * _fractal_noise(rng, n, cell, 1.2)
    )
    fine = Pyramid.of_fields([albedo_field, *_slopes(field, cell)], period)
    craters = sample_craters(rng, half_size, path)
    gx, gy = np.meshgrid(xs, ys)
    ejecta = np.ones(z.shape)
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
            ejecta[window] *= 1.0 + 0.18 * np.clip(2.0 - s, 0.0, 1.0) * (s > 0.6)
    if track is not None:
        z -= _track_depth(xs, ys, track)
    return Terrain(
        xs=xs,
        ys=ys,
        z=z,
        craters=craters,
        ejecta=ejecta,
        crater_ids=crater_ids,
        fine=fine,
        grain=_grain_pyramid(rng),
    )
