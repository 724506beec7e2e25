"""Bedding under the patient's head: a pillow, found in the patient's cluster and taken out of it.

A pillow touches the head, so it joins the patient's cluster: on our simulated beds it is a
quarter of a supine patient's points. The prior-free start, pulled onto all of them, shifts the
body by ~10 cm towards the head end; the label transfer then hands the pillow to the head and
shoulders. A pillow's visible top is a broad, level patch a few centimetres above the mattress
(:func:`find_bedding`); a body's level patches at that height are smaller (on a flat abdomen
or thighs: seen on real scans). Since that distinction is thin, a patch is
only taken for bedding when the body placed on the patient does not explain it
(:func:`unexplained_share`): a fitted body explains its own abdomen, never the pillow beside its head.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from pipeline.registration.config import BeddingConfig
from pipeline.registration.scene_analysis import Plane, in_plane_axes, ransac_horizontal_plane

_DEFAULT = BeddingConfig()


@dataclass(frozen=True, eq=False)
class Bedding:
    """A pillow's top plane and footprint: what lies on or under that top within it is bedding.

    Attributes:
        plane: The level plane of its top (normal up).
        basis: (3,2) the plane's in-plane axes (the footprint grid's rows and columns).
        origin: (2,) the footprint grid's corner in those axes (m).
        footprint: (I,J) bool, the grid cells its top covers (dilated by one cell).
        cell: Grid cell size (m).
        tolerance: Points within this above the top plane are still on it (m).
    """

    plane: Plane
    basis: np.ndarray
    origin: np.ndarray
    footprint: np.ndarray
    cell: float
    tolerance: float

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: points within the footprint, on or below the top plane."""
        ij = np.floor((points @ self.basis - self.origin) / self.cell).astype(np.int64)
        inside = np.all((ij >= 0) & (ij < self.footprint.shape), axis=1)
        out = np.zeros(len(points), dtype=bool)
        out[inside] = self.footprint[ij[inside, 0], ij[inside, 1]]
        return out & (self.plane.height(points) < self.tolerance)

    @property
    def area(self) -> float:
        """Area (m²) of the footprint."""
        return float(self.footprint.sum()) * self.cell**2


def find_bedding(
    points: np.ndarray,
    normals: np.ndarray,
    support: Plane,
    rng: np.random.Generator,
    config: BeddingConfig = _DEFAULT,
) -> Bedding | None:
    """The largest broad level patch of the patient's cluster above the support, or None.

    Args:
        points: (N,3) the patient's cluster in W.
        normals: (N,3) their unit normals (either sign).
        support: The plane the patient lies on.
        rng: Random source (RANSAC).
        config: The thresholds.
    """
    height = support.height(points)
    lo, hi = config.heights
    level = (np.abs(normals @ support.normal) > config.level_cos) & (height > lo) & (height < hi)
    candidates = points[level]
    for _ in range(2):  # the best plane may be a body's own level patch: then the next one
        if len(candidates) < 50:
            return None
        plane = ransac_horizontal_plane(
            candidates, rng, iterations=200, threshold=config.tolerance, max_tilt_deg=config.max_tilt_deg
        )
        if plane is None:
            return None
        on = np.abs(plane.height(candidates)) < config.tolerance
        bedding = _footprint(plane, candidates[on], config)
        if bedding is not None:
            return bedding
        candidates = candidates[~on]
    return None


def _footprint(plane: Plane, on_top: np.ndarray, config: BeddingConfig) -> Bedding | None:
    """The bedding whose top holds ``on_top``: its largest connected patch of cells, if broad enough."""
    basis = in_plane_axes(plane)
    uv = on_top @ basis
    origin = uv.min(axis=0) - 2 * config.cell
    ij = np.floor((uv - origin) / config.cell).astype(np.int64)
    grid = np.zeros(tuple(ij.max(axis=0) + 3), dtype=bool)
    grid[ij[:, 0], ij[:, 1]] = True
    patches, n = ndimage.label(grid, np.ones((3, 3), dtype=bool))
    if n == 0:
        return None
    sizes = ndimage.sum_labels(grid, patches, np.arange(1, n + 1))
    largest = patches == int(np.argmax(sizes)) + 1
    cells = np.argwhere(largest)
    extent = (np.ptp(cells, axis=0) + 1) * config.cell
    if float(largest.sum()) * config.cell**2 < config.min_area or extent.min() < config.min_extent:
        return None
    footprint = ndimage.binary_dilation(largest, np.ones((3, 3), dtype=bool))
    return Bedding(plane, basis, origin, footprint, config.cell, config.tolerance)


def unexplained_share(bedding: Bedding, points: np.ndarray, body_vertices: np.ndarray, distance: float) -> float:
    """The share of ``points`` on the bedding that lie farther than ``distance`` from the body (0 if none)."""
    on = points[bedding.contains(points)]
    if len(on) == 0:
        return 0.0
    d, _ = cKDTree(body_vertices).query(on, distance_upper_bound=distance)
    return float(np.mean(~np.isfinite(d)))


__all__ = ["Bedding", "find_bedding", "unexplained_share"]
