"""Stage 5, segmentation: body-part segmentation of the point cloud by label transfer from the registered priors.

Each point takes the inverse-distance-weighted majority vote of the part labels
of its k nearest registered prior vertices (paper, after Lascheit et al.),

    s_i = argmax_k Σ_j α_j 1[label(v_j) = k],   α_j = 1 / (‖p_i − v_j‖ + ε),

points far from every prior vertex stay unlabelled (bed, floor, clutter), and
the vertices of the fused prior that no labelled point claims are the orphans:
the unobserved regions (the back against the mattress, occluded limbs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from pipeline.body import PART_NAMES
from pipeline.registration.config import SegmentationConfig
from pipeline.registration.priors import ViewPrior

UNLABELLED = -1
_EPS = 1e-3  # m, keeps α finite for a point on a vertex


@dataclass(frozen=True, eq=False)
class Segmentation:
    """Part labels of the point cloud.

    Attributes:
        labels: (N,) part index per cloud point, -1 where unlabelled.
        candidates: (N,) bool, points near enough to the priors to be considered at all.
    """

    labels: np.ndarray
    candidates: np.ndarray

    @property
    def labelled(self) -> np.ndarray:
        return np.flatnonzero(self.labels >= 0)

    def counts(self) -> dict[str, int]:
        c = np.bincount(self.labels[self.labels >= 0], minlength=len(PART_NAMES))
        return {n: int(k) for n, k in zip(PART_NAMES, c)}


def stack_priors(priors: list[ViewPrior]) -> tuple[np.ndarray, np.ndarray]:
    """All prior vertices (M,3) and their labels (M,)."""
    return np.concatenate([p.vertices for p in priors]), np.concatenate([p.part_labels for p in priors])


def near_priors(points: np.ndarray, priors: list[ViewPrior], margin: float) -> np.ndarray:
    """(N,) bool: points within ``margin`` of some prior vertex."""
    verts, _ = stack_priors(priors)
    d, _ = cKDTree(verts).query(points, distance_upper_bound=margin)
    return np.isfinite(d)


def segment_points(
    points: np.ndarray, priors: list[ViewPrior], config: SegmentationConfig, eligible: np.ndarray | None = None
) -> Segmentation:
    """Label each point by the IDW majority vote of its k nearest registered prior vertices.

    Args:
        points: (N,3) cloud in W.
        priors: The registered priors.
        config: Vote parameters.
        eligible: (N,) bool, points that may be patient at all (e.g. not the bed); default all.
    """
    verts, vlabels = stack_priors(priors)
    tree = cKDTree(verts)
    k = min(config.neighbours, len(verts))
    dist, idx = tree.query(points, k=k, distance_upper_bound=config.crop_margin)
    dist, idx = dist.reshape(len(points), k), idx.reshape(len(points), k)
    candidates = np.isfinite(dist[:, 0])
    labels = np.full(len(points), UNLABELLED, dtype=np.int64)
    close = candidates & (dist[:, 0] <= config.max_distance)
    if eligible is not None:
        close &= eligible
    if close.any():
        d, i = dist[close], idx[close]
        valid = np.isfinite(d)
        alpha = np.where(valid, 1.0 / (np.where(valid, d, 1.0) + _EPS), 0.0)
        lab = vlabels[np.where(valid, i, 0)]
        votes = np.zeros((len(d), len(PART_NAMES)))
        np.add.at(votes, (np.repeat(np.arange(len(d)), k), lab.ravel()), alpha.ravel())
        labels[close] = votes.argmax(axis=1)
    return Segmentation(labels=labels, candidates=candidates)


def find_orphans(
    vertices: np.ndarray, vertex_labels: np.ndarray, points: np.ndarray, point_labels: np.ndarray, radius: float
) -> np.ndarray:
    """Ids of the vertices that no labelled point of the same part lies within ``radius`` of."""
    claimed = np.zeros(len(vertices), dtype=bool)
    for part in np.unique(vertex_labels):
        vi = np.flatnonzero(vertex_labels == part)
        pts = points[point_labels == part]
        if len(pts) == 0:
            continue
        d, _ = cKDTree(pts).query(vertices[vi], distance_upper_bound=radius)
        claimed[vi] = np.isfinite(d)
    return np.flatnonzero(~claimed)
