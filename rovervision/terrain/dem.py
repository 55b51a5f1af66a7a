"""A site's digital elevation model: its fused point cloud gridded as ASP's point2dem grids one,
with each cell's height error band.

Each cell's height is the weighted average of the heights of the points whose horizontal
distance d from the cell centre is within the search radius, each weighted by the Gaussian
g = exp(-s (d / cell)^2) (point2dem's default s = ln 4: a point one cell away counts a
quarter) times its inverse variance w = 1 / sigma^2, sigma its one-sigma band on the ground's
height (`vertical_band` makes it of a band along the point's ray). Cell
centres lie at integer multiples of the cell size, as point2dem places its grid points, so
the site origin is a cell centre. Points are splatted onto the cells around them with
np.bincount, one pass per cell offset: the cost is linear in the points and there is no
per-cell loop.

A cell's height sigma is the standard error of that weighted mean, sqrt(sum g^2 w) / sum g w
(sigma / sqrt(N_eff) for N_eff points of one band), scaled up where the points disagree by
more than their bands allow, as the Particle Data Group scales an average's error: by
sqrt(chi^2 / E[chi^2]) with chi^2 = sum g w (z - mean)^2, where that ratio exceeds 1. The
bands treat the points' errors as independent, which a frame's points are not (they share
its pose, and neighbours share a stereo matching block), so averaging is not allowed to
shrink a band below `min_sigma_m`.

Gridding leaves cells with no point in reach unknown. Holes (connected unknown regions that
do not touch the grid's edge) at most `max_hole_cells` across are then filled by harmonic
interpolation from their rim, which reproduces a plane exactly, and marked in `filled`;
larger holes stay NaN, as point2dem's --dem-hole-fill-len bounds its fill. A filled cell's
sigma is the largest of its hole's rim: the fill is a weighted average of the rim heights,
so whatever their errors' correlation its error is no larger than the largest of theirs (what
the hole hides is another matter, which `max_hole_cells` bounds).

Row 0 is the north-most row (largest y) and column 0 the west-most (smallest x), the order
GeoTIFF and images expect.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class DemConfig:
    """The grid and its gridding."""

    cell_m: float = 0.02  # 2 cm cells: the resolution asked for near the rover
    # point2dem's default search radius is about one cell (--search-radius-factor 1)
    search_radius_cells: float = 1.0
    # point2dem's --gaussian-sigma-factor default, -ln 0.25
    gaussian_factor: float = math.log(4.0)
    # holes up to one 0.1 m wheel across (5 cells of 2 cm) are filled; wider ones could hide
    # a pit a wheel drops into, so they stay unknown
    max_hole_cells: int = 5
    half_extent_m: float | None = 10.0  # grid limited to +-this around the origin (None: the cloud)
    # no cell is surer than a millimetre, however many points it averages: their errors are
    # not independent (see above), and the stage's points are never surer than that either
    min_sigma_m: float = 0.001


@dataclass(frozen=True, eq=False)
class Dem:
    """A north-up height grid in the site frame: row 0 is the largest y, column 0 the
    smallest x; cell (row, col) is centred at (x0 + col * cell_m, y0 - row * cell_m)."""

    height: np.ndarray  # (rows, cols) float32 metres, NaN where unknown
    height_sigma: np.ndarray  # (rows, cols) float32 metres, height's one sigma; NaN: unknown
    count: np.ndarray  # (rows, cols) int32, points within the search radius
    spread: np.ndarray  # (rows, cols) float32, weighted std of those points' heights
    ortho: np.ndarray  # (rows, cols) float32 0-1 intensity, NaN where unknown
    filled: np.ndarray  # (rows, cols) bool, height from the hole fill rather than points
    x0: float  # site-frame x of the centre of cell (0, 0)
    y0: float  # site-frame y of the centre of cell (0, 0)
    cell_m: float

    @property
    def shape(self) -> tuple[int, int]:
        return self.height.shape

    def xy_of(self, row, col) -> tuple[np.ndarray, np.ndarray]:
        """Site-frame (x, y) of the centres of cells (row, col); scalars or arrays."""
        return (
            self.x0 + np.asarray(col, float) * self.cell_m,
            self.y0 - np.asarray(row, float) * self.cell_m,
        )

    def cell_of(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) of the cells whose centres are nearest to (x, y); may lie off the grid."""
        col = np.rint((np.asarray(x, float) - self.x0) / self.cell_m).astype(np.int64)
        row = np.rint((self.y0 - np.asarray(y, float)) / self.cell_m).astype(np.int64)
        return row, col


def vertical_band(
    xyz: np.ndarray, error_m: np.ndarray, centres: np.ndarray, normals: np.ndarray
) -> np.ndarray:
    """Each point's one-sigma band along its ray from its camera centre `centres` (N, 3) as a
    band on the height of the ground under it: a point moved e along its unit ray d moves the
    height of ground of unit normal n at its (x, y) by e (n . d) / n_z, e d_z on level ground.

    n_z is taken as at least 0.5 (60 degrees), which keeps the factor at most 2 on faces no
    DEM holds; and the factor as at least 0.1, for rays within some 6 degrees of the ground,
    whose points are no longer wrong along their ray alone (mixed pixels, curved ground)."""
    ray = np.asarray(xyz, np.float64) - centres
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    normals = np.asarray(normals, np.float64)
    along = np.abs(np.einsum("ij,ij->i", normals, ray)) / np.maximum(np.abs(normals[:, 2]), 0.5)
    return np.asarray(error_m, np.float64) * np.maximum(along, 0.1)


def _grid_span(xy: np.ndarray, conf: DemConfig) -> tuple[int, int, int, int]:
    """The cell centres' x and y as integer multiples of the cell size: (lowest x, highest x,
    lowest y, highest y) multiple."""
    if conf.half_extent_m is not None:
        k = math.floor(conf.half_extent_m / conf.cell_m + 1e-6)
        return -k, k, -k, k
    lo = np.rint(xy.min(axis=0) / conf.cell_m).astype(int)
    hi = np.rint(xy.max(axis=0) / conf.cell_m).astype(int)
    return int(lo[0]), int(hi[0]), int(lo[1]), int(hi[1])


@dataclass(frozen=True)
class _Sums:
    """Per-cell sums over the points within the search radius, g each point's Gaussian and
    w its weight."""

    g: np.ndarray  # sum g
    gw: np.ndarray  # sum g w
    g2w: np.ndarray  # sum g^2 w
    values: list[np.ndarray]  # sum g w v for each of the values v
    count: np.ndarray  # the points


def _splat(
    fr: np.ndarray,
    fc: np.ndarray,
    values: list[np.ndarray],
    weight: np.ndarray,
    shape: tuple[int, int],
    conf: DemConfig,
) -> _Sums:
    """The sums over each cell of the points within the search radius of its centre;
    fr, fc are the points' fractional (row, col)."""
    rows, cols = shape
    n = rows * cols
    radius = conf.search_radius_cells
    reach = math.floor(radius + 0.5)  # farther offsets are beyond the radius of any point
    r0 = np.rint(fr).astype(np.int64)
    c0 = np.rint(fc).astype(np.int64)
    base = r0 * cols + c0
    sum_g, sum_gw, sum_g2w = np.zeros(n), np.zeros(n), np.zeros(n)
    sums = [np.zeros(n) for _ in values]
    count = np.zeros(n, np.int64)
    for dr in range(-reach, reach + 1):
        dy2 = (fr - (r0 + dr)) ** 2
        row_ok = (r0 + dr >= 0) & (r0 + dr < rows)
        for dc in range(-reach, reach + 1):
            d2 = dy2 + (fc - (c0 + dc)) ** 2
            near = np.flatnonzero(row_ok & (c0 + dc >= 0) & (c0 + dc < cols) & (d2 <= radius**2))
            index = base[near] + (dr * cols + dc)
            g = np.exp(-conf.gaussian_factor * d2[near])
            gw = g * weight[near]
            sum_g += np.bincount(index, g, n)
            sum_gw += np.bincount(index, gw, n)
            sum_g2w += np.bincount(index, g * gw, n)
            for total, v in zip(sums, values):
                total += np.bincount(index, gw * v[near], n)
            count += np.bincount(index, minlength=n)
    return _Sums(
        *(a.reshape(shape) for a in (sum_g, sum_gw, sum_g2w)),
        [s.reshape(shape) for s in sums],
        count.reshape(shape),
    )


def _fillable_holes(unknown: np.ndarray, max_cells: int) -> tuple[np.ndarray, int]:
    """Mask of the unknown cells in holes at most `max_cells` across that do not touch the
    grid's edge (4-connected, so every neighbour of a hole cell is known or in the hole),
    and the largest such hole's size across."""
    if max_cells < 1 or not unknown.any():
        return np.zeros_like(unknown), 0
    _, labels, stats, _ = cv2.connectedComponentsWithStats(unknown.astype(np.uint8), None, 4)
    x, y, w, h = (stats[:, i] for i in range(4))
    rows, cols = unknown.shape
    small = (w <= max_cells) & (h <= max_cells)
    inside = (x > 0) & (y > 0) & (x + w < cols) & (y + h < rows)
    keep = small & inside
    keep[0] = False  # label 0 is the known cells
    across = int(np.maximum(w, h)[keep].max()) if keep.any() else 0
    return keep[labels], across


def _hole_cells(holes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The flat indices of the hole cells, of their four neighbours (4, n), and each cell's
    hole label."""
    cols = holes.shape[1]
    index = np.flatnonzero(holes)
    around = np.stack([index - 1, index + 1, index - cols, index + cols])
    hole_of = cv2.connectedComponents(holes.astype(np.uint8), None, 4)[1].ravel()[index]
    return index, around, hole_of


def _harmonic_fill(layers: list[np.ndarray], holes: np.ndarray, across: int) -> None:
    """Fill `holes` in each layer in place with the solution of Laplace's equation whose
    boundary values are the known cells around them: Jacobi iterations from each hole's rim
    mean, 2 (n+1)^2 of them for holes up to n cells across, which shrink the starting error
    some ten-thousandfold."""
    index, around, hole_of = _hole_cells(holes)
    for layer in layers:
        flat = layer.reshape(-1).astype(np.float64)
        rim = flat[around]
        known = np.isfinite(rim)
        rim_sum = np.bincount(hole_of, np.where(known, rim, 0.0).sum(axis=0))
        rim_count = np.bincount(hole_of, known.sum(axis=0))
        flat[index] = rim_sum[hole_of] / rim_count[hole_of]
        for _ in range(2 * (across + 1) ** 2):
            flat[index] = 0.25 * flat[around].sum(axis=0)
        layer.reshape(-1)[index] = flat[index]


def _rim_max_fill(layer: np.ndarray, holes: np.ndarray) -> None:
    """Fill `holes` in `layer` in place with the largest known value on each hole's rim."""
    index, around, hole_of = _hole_cells(holes)
    flat = layer.reshape(-1)
    largest = np.full(hole_of.max() + 1, np.nan, flat.dtype)
    np.fmax.at(largest, hole_of, np.fmax.reduce(flat[around], axis=0))
    flat[index] = largest[hole_of]


def _height_sigma(sums: _Sums, spread: np.ndarray, floor: float) -> np.ndarray:
    """The standard error of each cell's weighted mean, scaled up by sqrt(chi^2 / E[chi^2])
    where that exceeds 1, and at least `floor`; NaN where no point is in reach.

    With w = 1 / sigma^2, chi^2 = sum g w (z - mean)^2 = spread^2 sum g w, whose expectation
    for points within their bands is sum g - sum g^2 w / sum g w (zero for a single point,
    which says nothing of disagreement)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        internal = sums.g2w / sums.gw**2
        expected_chi2 = sums.g - sums.g2w / sums.gw
        scale = np.where(expected_chi2 > 1e-9 * sums.g, spread**2 * sums.gw / expected_chi2, 0)
        sigma = np.sqrt(internal * np.maximum(scale, 1.0))
    return np.where(sums.count > 0, np.maximum(sigma, floor), np.nan)


def grid_dem(
    xyz: np.ndarray,
    intensity: np.ndarray | None = None,
    conf: DemConfig = DemConfig(),
    error_m: np.ndarray | None = None,
) -> Dem:
    """Grid a site-frame point cloud (N, 3) into a DEM, with an orthoimage from the points'
    intensities (N,) 0-1 if given. `error_m` (N,) is each point's vertical one-sigma band:
    it weighs the point (1 / error^2) and makes the cells' height sigma; without it the
    points weigh alike and the height sigma is unknown (NaN)."""
    xyz = np.asarray(xyz, np.float64)
    good = np.isfinite(xyz).all(axis=1)
    error = np.ones(len(xyz)) if error_m is None else np.asarray(error_m, np.float64)
    good &= np.isfinite(error) & (error > 0)
    if intensity is not None:
        intensity = np.asarray(intensity, np.float64)
        good &= np.isfinite(intensity)
    if not good.any():
        raise ValueError("no finite point to grid")
    ix_lo, ix_hi, iy_lo, iy_hi = _grid_span(xyz[good, :2], conf)
    shape = (iy_hi - iy_lo + 1, ix_hi - ix_lo + 1)
    fc = xyz[:, 0] / conf.cell_m - ix_lo  # fractional column and row; row 0 is the highest y
    fr = iy_hi - xyz[:, 1] / conf.cell_m
    margin = conf.search_radius_cells
    good &= (fc > -margin) & (fc < shape[1] - 1 + margin)
    good &= (fr > -margin) & (fr < shape[0] - 1 + margin)
    z_ref = float(np.median(xyz[good, 2])) if good.any() else 0.0
    z = xyz[good, 2] - z_ref  # heights near zero keep the second moment exact
    values = [z, z * z] + ([intensity[good]] if intensity is not None else [])
    sums = _splat(fr[good], fc[good], values, 1.0 / error[good] ** 2, shape, conf)
    seen = sums.count > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(seen, sums.values[0] / sums.gw, np.nan)
        variance = np.where(seen, sums.values[1] / sums.gw, np.nan) - mean * mean
        ortho = sums.values[2] / sums.gw if intensity is not None else np.full(shape, np.nan)
    height = (mean + z_ref).astype(np.float32)
    spread = np.sqrt(np.maximum(variance, 0.0))
    if error_m is None:
        sigma = np.full(shape, np.nan, np.float32)
    else:
        sigma = _height_sigma(sums, spread, conf.min_sigma_m).astype(np.float32)
    ortho = np.where(seen, ortho, np.nan).astype(np.float32)
    holes, across = _fillable_holes(~seen, conf.max_hole_cells)
    if holes.any():
        _harmonic_fill([height] + ([ortho] if intensity is not None else []), holes, across)
        _rim_max_fill(sigma, holes)
    return Dem(
        height=height,
        height_sigma=sigma,
        count=sums.count.astype(np.int32),
        spread=spread.astype(np.float32),
        ortho=ortho,
        filled=holes,
        x0=ix_lo * conf.cell_m,
        y0=iy_hi * conf.cell_m,
        cell_m=conf.cell_m,
    )
