"""Where the patient lies: the bed's support plane and the points above it.

W's +z is opposite to gravity, so the floor and the mattress are near-horizontal
planes; the mattress is the highest large one. Points on or below it (mattress,
bed frame, floor) are support, never patient — without this the label transfer
would hand the mattress beside the torso to the torso.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import binary_dilation

from pipeline.postures import support_frame


@dataclass(frozen=True)
class Plane:
    """A plane nᵀx = offset with unit normal ``normal`` pointing up, and its inlier count."""

    normal: np.ndarray
    offset: float
    inliers: int

    def height(self, points: np.ndarray) -> np.ndarray:
        """(N,) signed distance of points above the plane (m)."""
        return points @ self.normal - self.offset


def ransac_horizontal_plane(
    points: np.ndarray,
    rng: np.random.Generator,
    iterations: int = 300,
    threshold: float = 0.01,
    max_tilt_deg: float = 15.0,
) -> Plane | None:
    """The near-horizontal plane with the most inliers (RANSAC, then a least-squares refit).

    Hand-written: a few lines of numpy, where a point-cloud library (Open3D) would be a heavy dependency.
    """
    if len(points) < 3:
        return None
    cos_tilt = np.cos(np.radians(max_tilt_deg))
    best, best_count = None, 0
    for _ in range(iterations):
        a, b, c = points[rng.choice(len(points), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n = n / norm * np.sign(n[2] or 1.0)
        if n[2] < cos_tilt:
            continue
        count = int(np.sum(np.abs(points @ n - n @ a) < threshold))
        if count > best_count:
            best, best_count = (n, float(n @ a)), count
    if best is None:
        return None
    n, d = best
    inl = points[np.abs(points @ n - d) < threshold]
    centroid = inl.mean(axis=0)
    _, _, vt = np.linalg.svd(inl - centroid, full_matrices=False)
    n = vt[2] * np.sign(vt[2][2] or 1.0)
    return Plane(normal=n, offset=float(n @ centroid), inliers=len(inl))


@dataclass(frozen=True, eq=False)
class Support:
    """What the patient rests on.

    Attributes:
        kind: ``bed`` (a raised horizontal plane under the patient), ``floor`` or ``none``.
        plane: The support plane (None for ``none``).
        up: (3,) the scene's up direction (the support's normal, else W's +z).
        floor: The floor plane, when one was seen (may be the support itself).
    """

    kind: str
    plane: Plane | None
    up: np.ndarray
    floor: Plane | None = None


def analyse_support(
    points: np.ndarray, rng: np.random.Generator, min_fraction: float = 0.03, max_tilt_deg: float = 30.0
) -> Support:
    """Floor and raised support planes of the scene (RANSAC), or none.

    The floor is the lowest large near-horizontal plane; a bed (or another raised surface) is a
    large one at least 25 cm above it. Planes may tilt up to ``max_tilt_deg`` from W's +z (a
    handheld or tripod sensor is rarely level); the support's normal is then the scene's up.
    Which of them carries the patient is decided later, from where the patient's points are.

    A plane is a support only if its points cover a support's area (:func:`is_support`), and a
    raised one only if it is level with the floor: a tilted plane can slice a lying patient
    along their front, and taken as the bed it would turn the patient's own surface into
    support and tilt the scene's up by the slope of their body (seen on real scans).
    """
    sample = points if len(points) <= 30_000 else points[rng.choice(len(points), 30_000, replace=False)]
    planes: list[tuple[Plane, float]] = []  # (plane, level: its inliers' mean height in W)
    rest = sample
    for _ in range(3):
        plane = ransac_horizontal_plane(rest, rng, max_tilt_deg=max_tilt_deg)
        if plane is None or plane.inliers < min_fraction * len(sample):
            break
        rest = rest[np.abs(plane.height(rest)) >= 0.02]
        inliers = sample[np.abs(plane.height(sample)) < 0.01]
        if is_support(plane, inliers):
            planes.append((plane, float(inliers[:, 2].mean())))
    if not planes:
        return Support("none", None, np.array([0.0, 0.0, 1.0]))
    floor, floor_level = min(planes, key=lambda pl: pl[1])
    level_with_floor = np.cos(np.radians(RAISED_MAX_TILT_DEG))
    raised = [p for p, level in planes if level > floor_level + 0.25 and p.normal @ floor.normal > level_with_floor]
    bed = max(raised, key=lambda p: p.inliers) if raised else None
    # Kept as the floor only if it is really the lowest thing: points far below it mean it is a table top.
    below = float(np.mean(floor.height(sample) < -0.1))
    floor_plane = floor if below < 0.02 else None
    if bed is not None:
        return Support("bed", bed, bed.normal, floor_plane)
    return Support("floor" if floor_plane is not None else "bed", floor, floor.normal, floor_plane)


SUPPORT_MIN_AREA = (
    0.6  # m² covered by a support's inliers (5 cm cells); slices through a body cover ≤ 0.45 on real scans
)
RAISED_MAX_TILT_DEG = 10.0  # a raised support (bed, table) is level with the floor; a slice through a body is not


def is_support(plane: Plane, inliers: np.ndarray, cell: float = 0.05) -> bool:
    """Whether a plane is a surface things rest on (a floor, a mattress, a table top), from its inliers.

    Such a surface is large and covered by its points. A plane can instead slice a lying
    patient along their front: its inliers then span a body's length and width (a band over
    the body, a line across the mattress beside it) but cover little of that area.

    Args:
        plane: The candidate plane.
        inliers: (K,3) the points within 1 cm of it.
        cell: Grid cell (m) of the covered area; larger where the inliers are too sparse to
            fill it (about four points a cell), so that a sparse cloud's bed is still a bed.
    """
    extent = _extent(inliers)
    if extent is None or extent[0] < 1.0 or extent[1] < 0.5:
        return False
    cell = max(cell, 2.0 * float(np.sqrt(extent[0] * extent[1] / len(inliers))))
    basis = in_plane_axes(plane)
    cells = np.unique(np.floor(inliers @ basis / cell).astype(np.int64), axis=0)
    return len(cells) * cell**2 >= SUPPORT_MIN_AREA


def within_outline(points: np.ndarray, plane: Plane, inliers: np.ndarray, cell: float = 0.05) -> np.ndarray:
    """(N,) bool: points whose projection onto ``plane`` falls on a cell its inliers occupy (dilated by one)."""
    if len(inliers) == 0:
        return np.zeros(len(points), dtype=bool)
    basis = in_plane_axes(plane)
    lo = (inliers @ basis).min(axis=0) - 2 * cell
    occupied_ij = np.floor((inliers @ basis - lo) / cell).astype(np.int64)
    grid = np.zeros(tuple(occupied_ij.max(axis=0) + 3), dtype=bool)
    grid[occupied_ij[:, 0], occupied_ij[:, 1]] = True
    grid = binary_dilation(grid, np.ones((3, 3), dtype=bool))
    ij = np.floor((points @ basis - lo) / cell).astype(np.int64)
    inside = np.all((ij >= 0) & (ij < grid.shape), axis=1)
    out = np.zeros(len(points), dtype=bool)
    out[inside] = grid[ij[inside, 0], ij[inside, 1]]
    return out


def in_plane_axes(plane: Plane) -> np.ndarray:
    """(3,2) two orthonormal axes in ``plane`` (its grid's rows and columns)."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(plane.normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    return support_frame(helper, plane.normal)[:, :2]


def _extent(inliers: np.ndarray) -> np.ndarray | None:
    """(2,) the inliers' horizontal extent (m) along their principal axes (5th–95th percentile), longest
    first; None for fewer than 10 points."""
    if len(inliers) < 10:
        return None
    xy = inliers[:, :2] - inliers[:, :2].mean(axis=0)
    _, _, vt = np.linalg.svd(xy, full_matrices=False)
    proj = xy @ vt.T
    return np.percentile(proj, 95, axis=0) - np.percentile(proj, 5, axis=0)


def support_mask(points: np.ndarray, bed: Plane, margin: float = 0.012) -> np.ndarray:
    """(N,) bool: points on or below the bed's top surface (support, not patient)."""
    return bed.height(points) < margin


__all__ = [
    "Plane",
    "Support",
    "analyse_support",
    "in_plane_axes",
    "is_support",
    "ransac_horizontal_plane",
    "support_mask",
    "within_outline",
]
