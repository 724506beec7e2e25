"""Stage 2, depth ICP: depth-constrained ICP of each prior mesh along its camera's optical axis.

Monocular mesh recovery gets the direction to the patient right but the depth
wrong, so each prior may only slide along its optical axis d̂ by a scalar δ
(paper, "Body-part point cloud segmentation"):

    min_{δ ∈ [δmin, δmax]}  Σ_i w_i [n_iᵀ(m_i + δ d̂ − q_i)]² + λ (δ − δ0)²

with q_i the nearest cloud point of vertex m_i, n_i its normal, w_i Huber IRLS
weights and λ a pull toward the depth prior δ0. Its closed-form update is

    δ* = clip(−(Σ w_i c_i e_i − λ δ0) / (Σ w_i c_i² + λ), δmin, δmax),
    c_i = n_iᵀ d̂,   e_i = n_iᵀ(m_i − q_i),

and the nearest neighbours are recomputed at every iteration until δ settles.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from pipeline.body import PART_INDEX
from pipeline.registration.config import ICPConfig
from pipeline.registration.priors import ViewPrior

#: Fewer matched vertices than this cannot place a prior along its axis.
MIN_CORRESPONDENCES = 10


def estimate_normals(points: np.ndarray, tree: cKDTree, k: int) -> np.ndarray:
    """(N,3) unit normals by PCA of each point's k nearest neighbours (unoriented).

    Point-to-plane residuals are squared and c_i e_i is invariant to the normal's
    sign, so no orientation step is needed.
    """
    _, idx = tree.query(points, k=k)
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    _, vecs = np.linalg.eigh(cov)
    return vecs[:, :, 0]


@dataclass(frozen=True, eq=False)
class CloudIndex:
    """A point cloud with its KD-tree and normals (the ICP's target)."""

    points: np.ndarray
    tree: cKDTree
    normals: np.ndarray

    @staticmethod
    def build(points: np.ndarray, k: int = 12) -> CloudIndex:
        pts = np.asarray(points, np.float64)
        tree = cKDTree(pts)
        return CloudIndex(pts, tree, estimate_normals(pts, tree, min(k, len(pts))))


def depth_update(
    c: np.ndarray, e: np.ndarray, w: np.ndarray, lam: float, delta0: float, dmin: float, dmax: float
) -> float:
    """The paper's closed-form δ* = clip(−(Σ w c e − λ δ0) / (Σ w c² + λ), δmin, δmax)."""
    den = float(np.sum(w * c * c) + lam)
    if den <= 0:
        return float(np.clip(delta0, dmin, dmax))
    return float(np.clip(-(np.sum(w * c * e) - lam * delta0) / den, dmin, dmax))


def icp_objective(delta: float, c: np.ndarray, e: np.ndarray, w: np.ndarray, lam: float, delta0: float) -> float:
    """Σ w_i (e_i + δ c_i)² + λ (δ − δ0)²: the objective the update minimises for fixed correspondences."""
    return float(np.sum(w * (e + delta * c) ** 2) + lam * (delta - delta0) ** 2)


def huber_weights(residuals: np.ndarray, k: float) -> np.ndarray:
    """IRLS weights of the Huber loss: 1 inside ±k, k/|r| outside."""
    a = np.abs(residuals)
    return np.where(a <= k, 1.0, k / np.maximum(a, 1e-12))


@dataclass(frozen=True)
class ICPResult:
    """Outcome of one prior's depth ICP.

    Attributes:
        delta: The depth offset δ along the optical axis (m; + = away from the camera).
        iterations: Iterations run.
        converged: Whether δ settled within the tolerance.
        correspondences: Correspondences used in the last iteration.
        rms_before: Point-to-plane RMS residual at δ = 0 (m).
        rms_after: Point-to-plane RMS residual at δ (m).
        vertices: Prior vertices the ICP used (camera-facing, of the configured parts).
    """

    delta: float
    iterations: int
    converged: bool
    correspondences: int
    rms_before: float
    rms_after: float
    vertices: int | None = None

    def failure(self, config: ICPConfig) -> str | None:
        """Why this view's depth cannot be trusted, or None when it can.

        A prior with almost no depth points near it (the camera pose is wrong, or the
        mesh recovery missed the patient) or whose offset ran into the clip limit would
        pull the fusion and the fit toward a wrong place: such a view is left out.
        """
        if self.vertices == 0:
            return f"its prior has no {'/'.join(config.parts) or 'vertices'} vertices facing the camera"
        if self.correspondences < MIN_CORRESPONDENCES:
            return f"only {self.correspondences} depth points lie within {config.max_correspondence:.2f} m of its prior"
        if not config.delta_min < self.delta < config.delta_max:
            return f"its depth offset ran into the limit ({self.delta:+.2f} m)"
        return None

    def to_json(self) -> dict[str, float | int | bool | None]:
        """The result.json entry; residuals that could not be measured are null."""

        def finite(x: float) -> float | None:
            return x if np.isfinite(x) else None

        return {
            "delta_m": self.delta,
            "iterations": self.iterations,
            "converged": self.converged,
            "correspondences": self.correspondences,
            "vertices": self.vertices,
            "rms_before_m": finite(self.rms_before),
            "rms_after_m": finite(self.rms_after),
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> ICPResult:
        """Read :meth:`to_json`'s entry back (a null residual is NaN again).

        Raises:
            KeyError, TypeError, ValueError: a malformed entry.
        """

        def measured(x: Any) -> float:
            return float("nan") if x is None else float(x)

        vertices = d.get("vertices")
        return cls(
            delta=float(d["delta_m"]),
            iterations=int(d["iterations"]),
            converged=bool(d["converged"]),
            correspondences=int(d["correspondences"]),
            rms_before=measured(d["rms_before_m"]),
            rms_after=measured(d["rms_after_m"]),
            vertices=None if vertices is None else int(vertices),
        )


@dataclass(frozen=True)
class ViewICP:
    """One view's entry of the result's ``icp``: its ICP outcome and whether the registration used the view.

    Why a type of its own: ``used`` is the registration's verdict on the view (its ICP failed, or its
    body disagreed with the other views', see ``pipeline.registration.pipeline``), not the ICP's.

    Attributes:
        outcome: What the depth ICP found.
        used: False when the view was left out of fusion, prior fit and segmentation.
    """

    outcome: ICPResult
    used: bool

    def to_json(self) -> dict[str, float | int | bool | None]:
        """The result.json entry: the ICP's figures and ``used``."""
        return {**self.outcome.to_json(), "used": self.used}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> ViewICP:
        """Read :meth:`to_json`'s entry back.

        Raises:
            KeyError, TypeError, ValueError: a malformed entry.
        """
        if not isinstance(d, Mapping):
            raise TypeError(f"an icp entry is an object, got {type(d).__name__}")
        if not isinstance(d.get("used"), bool):
            raise ValueError(f"an icp entry's 'used' is true or false, got {d.get('used')!r}")
        return cls(ICPResult.from_json(d), d["used"])


def visible_vertices(prior: ViewPrior) -> np.ndarray:
    """Indices of the prior's vertices facing its camera (the only ones the depth camera can see)."""
    normals = trimesh.Trimesh(prior.vertices, prior.faces, process=False).vertex_normals
    to_cam = prior.camera_center - prior.vertices
    return np.flatnonzero(np.einsum("ij,ij->i", normals, to_cam) > 0.1 * np.linalg.norm(to_cam, axis=1))


def depth_icp(vertices: np.ndarray, axis: np.ndarray, cloud: CloudIndex, config: ICPConfig) -> ICPResult:
    """Depth-constrained ICP of mesh vertices (V,3) in W along the unit ``axis`` against ``cloud``."""
    d = np.asarray(axis, np.float64)
    delta = float(np.clip(config.delta_prior, config.delta_min, config.delta_max))
    rms_before = None
    converged, it, n_corr, rms = False, 0, 0, float("nan")
    for it in range(1, config.max_iterations + 1):  # noqa: B007 - `it` is reported after the loop
        moved = vertices + delta * d
        dist, idx = cloud.tree.query(moved, distance_upper_bound=config.max_correspondence)
        ok = np.isfinite(dist)
        n_corr = int(ok.sum())
        if n_corr < MIN_CORRESPONDENCES:
            break
        q, n, m = cloud.points[idx[ok]], cloud.normals[idx[ok]], vertices[ok]
        c = n @ d
        e = np.einsum("ij,ij->i", n, m - q)
        r = e + delta * c
        if rms_before is None:
            rms_before = float(np.sqrt(np.mean(e**2)))
        # Huber threshold from a robust scale of the residuals (MAD), never below config.huber:
        # a fixed small threshold would down-weight every residual while δ is still far off.
        k = max(config.huber, 1.345 * 1.4826 * float(np.median(np.abs(r - np.median(r)))))
        w = huber_weights(r, k)
        lam = config.prior_weight * float(w.sum())
        new = depth_update(c, e, w, lam, config.delta_prior, config.delta_min, config.delta_max)
        rms = float(np.sqrt(np.mean((e + new * c) ** 2)))
        step, delta = abs(new - delta), new
        if step < config.tolerance:
            converged = True
            break
    return ICPResult(
        delta=delta,
        iterations=it,
        converged=converged,
        correspondences=n_corr,
        rms_before=float("nan") if rms_before is None else rms_before,
        rms_after=rms,
    )


def register_priors(
    priors: list[ViewPrior], cloud: CloudIndex, config: ICPConfig, rng: np.random.Generator
) -> tuple[list[ViewPrior], dict[str, ICPResult]]:
    """Depth-ICP every view prior; priors without a camera pass through unchanged."""
    out, results = [], {}
    for p in priors:
        if p.optical_axis is None:
            out.append(p)
            continue
        vis = visible_vertices(p)
        if config.parts:
            # δ is one number per mesh: estimate it where the prior is most reliable. Limbs carry
            # per-joint pose error that a depth shift cannot explain.
            vis = vis[np.isin(p.part_labels[vis], [PART_INDEX[n] for n in config.parts])]
        if len(vis) > config.max_vertices:
            vis = rng.choice(vis, config.max_vertices, replace=False)
        res = replace(depth_icp(p.vertices[vis], p.optical_axis, cloud, config), vertices=len(vis))
        results[p.view or ""] = res
        out.append(p.shifted(res.delta))
    return out, results
