"""Connected rope regions of a mask and the ordered centre line of one of them.

Imports numpy, scipy and cv2 only. ``cv2.ximgproc`` (thinning) is not in the headless build, so
the centre line is taken from geodesic level sets instead of a skeleton:

1. geodesic distance inside the region from the *seed* pixels (the cross-section nearest the
   gripper), by Dijkstra on the 8-connected pixel graph (``scipy.sparse.csgraph``);
2. pixels are binned by that distance every ``step_px``; each bin is a cross-section of the rope,
   and its centroid is a centre-line point (sub-pixel, ordered from the gripper by construction);
3. the far end: the farthest pixel is the tip of the rope's rounded end, one rope radius beyond
   the last particle, so the line stops at geodesic distance ``D_max - radius``;
4. the centroids jitter by a fraction of a pixel, which would lengthen the line by about 1 %
   (3-4 mm over the 36 cm the estimator reads), so they are smoothed along the line by a Gaussian
   with end points held (odd reflection at both ends).

Bins much larger than the rope's cross-section (its width, from the distance transform's median
over the bins, times the bin width) mean the region forks (two ropes touching or
crossing); ``CentreLine.fork_fraction`` reports how many bins do.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

FORK_AREA_FACTOR = 1.8
"""A bin with more than this times a straight rope's cross-section (width x step) counts as forked."""


@dataclasses.dataclass
class Region:
    """One connected component of a mask."""

    label: int
    area_px: int
    bbox: tuple[int, int, int, int]
    """(u0, v0, width, height) [px]."""
    pixels_uv: np.ndarray
    """(N, 2) int pixel coordinates (u = column, v = row)."""
    touches_border: bool
    """True if any pixel lies within 1 px of the image border."""

    @property
    def centroid_uv(self) -> np.ndarray:
        return self.pixels_uv.mean(axis=0)


def regions(mask: np.ndarray, min_area_px: int) -> list[Region]:
    """Connected components (8-connectivity) of a 0/255 mask with at least ``min_area_px`` pixels,
    largest first."""
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    h, w = mask.shape
    out = []
    for k in range(1, count):
        u0, v0, bw, bh, area = (int(x) for x in stats[k])
        if area < min_area_px:
            continue
        sub = labels[v0 : v0 + bh, u0 : u0 + bw] == k
        vv, uu = np.nonzero(sub)
        pix = np.stack([uu + u0, vv + v0], axis=1)
        border = u0 <= 1 or v0 <= 1 or u0 + bw >= w - 1 or v0 + bh >= h - 1
        out.append(Region(k, area, (u0, v0, bw, bh), pix, bool(border)))
    return sorted(out, key=lambda r: -r.area_px)


@dataclasses.dataclass
class CentreLine:
    """Ordered centre line of one region, from the seed (gripper) end to the far tip."""

    points_uv: np.ndarray
    """(k, 2) float centre-line points [px], first at the seed cross-section, last at the tip
    minus one rope radius."""
    radius_px: float
    """Median rope half-width [px] (distance transform on the centre line)."""
    length_px: float
    """Geodesic length from the seeds to the far tip [px]."""
    fork_fraction: float
    """Share of cross-section bins much larger than the median (the region forks)."""


def _geodesic(local: np.ndarray, seeds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Geodesic distance [px] inside the boolean image ``local`` from the flat indices ``seeds``
    (into the list of True pixels); returns (distances (N,), pixel rows/cols (N, 2))."""
    vv, uu = np.nonzero(local)
    index = np.full(local.shape, -1, dtype=np.int64)
    index[vv, uu] = np.arange(len(vv))
    rows, cols, weights = [], [], []
    h, w = local.shape
    for dv, du, weight in ((0, 1, 1.0), (1, 0, 1.0), (1, 1, np.sqrt(2)), (1, -1, np.sqrt(2))):
        v2, u2 = vv + dv, uu + du
        ok = (v2 < h) & (u2 >= 0) & (u2 < w)
        a = np.nonzero(ok)[0]
        b = index[v2[ok], u2[ok]]
        keep = b >= 0
        rows.append(a[keep])
        cols.append(b[keep])
        weights.append(np.full(int(keep.sum()), weight))
    n = len(vv)
    graph = coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    dist = dijkstra(graph, directed=False, indices=seeds, min_only=True)
    return dist, np.stack([vv, uu], axis=1)


def smooth_polyline(points, sigma: float) -> np.ndarray:
    """Gaussian smoothing of a polyline (k, d) along its index, end points kept (odd reflection)."""
    p = np.asarray(points, dtype=float)
    w = min(len(p) - 1, int(np.ceil(3 * sigma)))
    if sigma <= 0 or w < 1:
        return p
    padded = np.vstack([2 * p[0] - p[w:0:-1], p, 2 * p[-1] - p[-2 : -w - 2 : -1]])
    return gaussian_filter1d(padded, sigma, axis=0, mode="nearest")[w : w + len(p)]


def centre_line(
    region: Region, start_uv, step_px: float = 2.0, seed_band_px: float = 1.5, smooth_bins: float = 2.0
) -> CentreLine:
    """Centre line of ``region`` ordered from the end nearest ``start_uv`` (the gripper) [px];
    ``smooth_bins`` is the smoothing sigma in bins."""
    u0, v0, bw, bh = region.bbox
    pad = 2
    local = np.zeros((bh + 2 * pad, bw + 2 * pad), dtype=np.uint8)
    local[region.pixels_uv[:, 1] - v0 + pad, region.pixels_uv[:, 0] - u0 + pad] = 1
    vv, uu = np.nonzero(local)
    uv = np.stack([uu + u0 - pad, vv + v0 - pad], axis=1).astype(float)
    gap = np.linalg.norm(uv - np.asarray(start_uv, dtype=float), axis=1)
    seeds = np.nonzero(gap <= gap.min() + seed_band_px)[0]
    dist, _ = _geodesic(local.astype(bool), seeds)
    reach = np.isfinite(dist)
    uv, dist = uv[reach], dist[reach]
    depth = cv2.distanceTransform(local, cv2.DIST_L2, 5)[vv[reach], uu[reach]]
    bins = np.floor(dist / step_px).astype(np.int64)
    nbins = int(bins.max()) + 1
    count = np.bincount(bins, minlength=nbins).astype(float)
    filled = count > 0
    cu = np.bincount(bins, uv[:, 0], nbins)[filled] / count[filled]
    cv = np.bincount(bins, uv[:, 1], nbins)[filled] / count[filled]
    cg = np.bincount(bins, dist, nbins)[filled] / count[filled]
    # the half-width: the deepest pixel of each cross-section (distance transform), median over bins
    deepest = np.zeros(nbins)
    np.maximum.at(deepest, bins, depth)
    radius = float(np.median(deepest[filled]))
    length = float(dist.max())
    end = length - radius
    keep = cg < end
    line = np.stack([cu[keep], cv[keep]], axis=1)
    if keep.sum() >= 2 and keep.sum() < len(cg):
        tip = np.array([np.interp(end, cg, cu), np.interp(end, cg, cv)])
        line = np.vstack([line, tip])
    areas = count[filled]
    interior = areas[2 : -max(2, int(np.ceil(2 * radius / step_px)))]
    cross_section = max(2 * radius - 1, 1.0) * step_px
    fork = float(np.mean(interior > FORK_AREA_FACTOR * cross_section)) if len(interior) else 0.0
    return CentreLine(smooth_polyline(line, smooth_bins), radius, length, fork)
