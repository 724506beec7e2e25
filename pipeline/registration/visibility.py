"""What a depth sensor sees of a body surface, and what it saw through.

A depth point is evidence twice over: there is a surface at the point, and there is *nothing*
between the sensor and the point. A one-directional distance (points to model) uses only the
first; a body turned back to front, or fitted onto furniture, can satisfy it. This module
scores a body surface against a cloud with both, per sensor origin:

* **visible surface**: the model vertices a sensor would see (facing it, in front in its
  depth buffer) must lie near observed points ("the surface that faces a sensor is explained");
* **free space**: an observed point must not lie behind the model surface along its ray (the
  sensor would have seen the model instead).

The depth buffer is a splat of the model's vertices into a pinhole image looking at the
body, with pixels of about :data:`PIXEL` at the body's distance; one-pixel holes between
vertices are filled. Hand-written: a full rasteriser (or ray casting every point) costs far
more and the vertex spacing (~2 cm) is below the pixel size anyway.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.ndimage import minimum_filter
from scipy.spatial import cKDTree

from pipeline.registration.icp import estimate_normals

PIXEL = 0.025  # m, depth-buffer pixel size at the body's distance
VISIBLE_SLACK = 0.03  # m, a vertex this close behind the buffer's front surface is still visible
FREE_SPACE_MARGIN = 0.04  # m, a point this far behind the model surface is a violation (noise, soft tissue)
TRUNCATE = 0.10  # m, largest distance a single vertex or point contributes


@dataclass(frozen=True)
class VisibilityTerms:
    """How well a body surface agrees with a cloud seen from known sensor origins.

    Attributes:
        visible_distance: Truncated mean distance (m) from the visible model vertices to the nearest point.
        visible_median: Median of that distance (m).
        explained: Share of visible model vertices with a point within 3 cm.
        point_distance: Truncated mean distance (m) from the body's points to the nearest model vertex.
        points_explained: Share of the body's points within 3 cm of the model.
        free_space: Share of the points inside the model's silhouette that lie behind its surface.
        visible_vertices: Number of visible model vertices.
    """

    visible_distance: float
    visible_median: float
    explained: float
    point_distance: float
    points_explained: float
    free_space: float
    visible_vertices: int

    def cost(self, free_space_weight: float = 0.25) -> float:
        """One number to rank hypotheses by (m): both distances plus the free-space share."""
        return self.visible_distance + self.point_distance + free_space_weight * self.free_space


@dataclass(frozen=True, eq=False)
class DepthView:
    """A pinhole view from a sensor origin toward a body, with pixels of about :data:`PIXEL` there.

    Attributes:
        origin: (3,) the sensor origin in W.
        rows: (3,3) rows: image x, image y, forward (W).
        focal: Focal length in pixels.
        half: Half the image size in pixels (the image covers ±1.6 m around the target).
    """

    origin: np.ndarray
    rows: np.ndarray
    focal: float
    half: int

    @staticmethod
    def looking_at(origin: np.ndarray, target: np.ndarray) -> DepthView:
        forward = target - origin
        dist = float(np.linalg.norm(forward))
        forward = forward / dist
        helper = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(forward, helper)
        x /= np.linalg.norm(x)
        focal = dist / PIXEL
        half = int(np.ceil(focal * 1.6 / max(dist, 0.3))) + 2
        return DepthView(origin, np.stack([x, np.cross(forward, x), forward]), focal, half)

    @property
    def size(self) -> int:
        return 2 * self.half

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,2) pixel (row, col) and (N,) distance from the origin (pixels outside the image or
        behind the camera are −1)."""
        c = (points - self.origin) @ self.rows.T
        z = c[:, 2]
        ok = z > 0.05
        u = np.full(len(points), -1, np.int64)
        v = np.full(len(points), -1, np.int64)
        u[ok] = np.floor(self.focal * c[ok, 0] / z[ok]).astype(np.int64) + self.half
        v[ok] = np.floor(self.focal * c[ok, 1] / z[ok]).astype(np.int64) + self.half
        inside = ok & (u >= 0) & (u < self.size) & (v >= 0) & (v < self.size)
        u[~inside] = -1
        v[~inside] = -1
        return np.stack([v, u], axis=1), np.linalg.norm(points - self.origin, axis=1)

    def depth_buffer(self, pix: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """(size,size) nearest splatted depth per pixel (inf where nothing), single-pixel holes filled."""
        buf = np.full((self.size, self.size), np.inf)
        ok = pix[:, 0] >= 0
        np.minimum.at(buf, (pix[ok, 0], pix[ok, 1]), depth[ok])
        # Fill single-pixel holes between splatted vertices, not the border of the silhouette:
        # a hole has finite neighbours on both sides in a row or in a column.
        filled = minimum_filter(buf, size=3, mode="constant", cval=np.inf)
        finite = np.isfinite(buf)
        pad = np.pad(finite, 1)
        between = (pad[1:-1, :-2] & pad[1:-1, 2:]) | (pad[:-2, 1:-1] & pad[2:, 1:-1])
        return np.where(~finite & between, filled, buf)

    @staticmethod
    def lookup(buffer: np.ndarray, pix: np.ndarray) -> np.ndarray:
        """(N,) the buffer's depth at each pixel (inf outside the image)."""
        out = np.full(len(pix), np.inf)
        ok = pix[:, 0] >= 0
        out[ok] = buffer[pix[ok, 0], pix[ok, 1]]
        return out


@dataclass(frozen=True, eq=False)
class SurfaceView:
    """What one sensor origin sees of a surface, and which scene points the surface covers.

    Attributes:
        view: The depth view from the origin.
        buffer: Its depth buffer of the surface.
        visible: (V,) which vertices the origin sees (facing it, in front in the buffer).
        points: (n,) indices of the scene points seen from this origin.
        pixels: (n,2) their pixels; depths: (n,) their distances from the origin.
        surface: (n,) the buffer's depth at each of them (inf: outside the surface's silhouette).
    """

    view: DepthView
    buffer: np.ndarray
    visible: np.ndarray
    points: np.ndarray
    pixels: np.ndarray
    depths: np.ndarray
    surface: np.ndarray

    @property
    def covered(self) -> np.ndarray:
        """(n,) the points inside the surface's silhouette."""
        return np.isfinite(self.surface)

    @property
    def behind(self) -> np.ndarray:
        """(n,) the points the sensor saw through the surface (free-space violations)."""
        return self.covered & (self.depths > self.surface + FREE_SPACE_MARGIN)


def surface_views(
    vertices: np.ndarray,
    vertex_normals: np.ndarray,
    scene_points: np.ndarray,
    scene_origins: np.ndarray,
    centre: np.ndarray | None = None,
) -> list[SurfaceView]:
    """One :class:`SurfaceView` per distinct sensor origin (origins equal to the millimetre are one).

    Args:
        vertices: (V,3) surface vertices in W, with (V,3) outward ``vertex_normals``.
        scene_points: (N,3) observed points, with (N,3) ``scene_origins``.
        centre: Where the views look (default: the vertices' mean).
    """
    centre = vertices.mean(axis=0) if centre is None else centre
    origins, which = np.unique(np.round(scene_origins, 3), axis=0, return_inverse=True)
    which = which.reshape(-1)
    out = []
    for k, origin in enumerate(origins):
        view = DepthView.looking_at(origin, centre)
        vpix, vdepth = view.project(vertices)
        buf = view.depth_buffer(vpix, vdepth)
        facing = np.einsum("ij,ij->i", vertex_normals, origin - vertices) > 0
        visible = facing & (vpix[:, 0] >= 0) & (vdepth <= DepthView.lookup(buf, vpix) + VISIBLE_SLACK)
        points = np.flatnonzero(which == k)
        ppix, pdepth = view.project(scene_points[points])
        out.append(SurfaceView(view, buf, visible, points, ppix, pdepth, DepthView.lookup(buf, ppix)))
    return out


def visibility_terms(
    vertices: np.ndarray,
    vertex_normals: np.ndarray,
    body_points: np.ndarray,
    scene_points: np.ndarray,
    scene_origins: np.ndarray,
    body_tree: cKDTree | None = None,
) -> VisibilityTerms:
    """Score a body surface against the cloud (see the module docstring).

    Args:
        vertices: (V,3) model vertices in W.
        vertex_normals: (V,3) their outward unit normals.
        body_points: (M,3) the points attributed to the body (the patient's cluster).
        scene_points: (N,3) every point that may constrain free space (the body's and the scene's).
        scene_origins: (N,3) the sensor origin of each scene point (one row per point).
        body_tree: A KD-tree of ``body_points``, when the caller has one.
    """
    body_tree = body_tree or cKDTree(body_points)
    # One depth buffer per distinct origin; points seen from that origin are tested against it.
    views = surface_views(vertices, vertex_normals, scene_points, scene_origins)
    visible = np.logical_or.reduce([v.visible for v in views])
    inside = sum(int(v.covered.sum()) for v in views)
    behind = sum(int(v.behind.sum()) for v in views)
    vis = vertices[visible]
    if len(vis):
        d_vis, _ = body_tree.query(vis, distance_upper_bound=TRUNCATE)
        d_vis = np.minimum(d_vis, TRUNCATE)
    else:
        d_vis = np.full(1, TRUNCATE)
    d_pts, _ = cKDTree(vertices).query(body_points, distance_upper_bound=TRUNCATE)
    d_pts = np.minimum(d_pts, TRUNCATE)
    return VisibilityTerms(
        visible_distance=float(d_vis.mean()),
        visible_median=float(np.median(d_vis)),
        explained=float(np.mean(d_vis < 0.03)),
        point_distance=float(d_pts.mean()),
        points_explained=float(np.mean(d_pts < 0.03)),
        free_space=float(behind / inside) if inside else 0.0,
        visible_vertices=int(visible.sum()),
    )


def solid_mask(
    points: np.ndarray, origins: np.ndarray | None, normals: np.ndarray | None = None, tree: cKDTree | None = None
) -> np.ndarray:
    """(N,) bool: points on surfaces, not a depth camera's flying pixels or stray samples.

    A time-of-flight or structured-light sensor smears depth edges into streaks of points along
    its rays, between the foreground and what lies behind it. A streak is sparse and its local
    plane contains the ray, so points with few neighbours within 3 cm, or whose PCA normal is
    nearly perpendicular to their ray (grazing), are not solid.
    """
    tree = tree or cKDTree(points)
    solid = np.asarray(tree.query_ball_point(points, 0.03, return_length=True)) >= 6
    if origins is not None:
        normals = estimate_normals(points, tree, 10) if normals is None else normals
        rays = points - origins
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        solid &= np.abs(np.einsum("ij,ij->i", normals, rays)) > 0.2
    return solid


def surface_distance(
    mesh: trimesh.Trimesh, points: np.ndarray, exact_within: float = 0.05
) -> tuple[np.ndarray, np.ndarray]:
    """(N,) distance from each point to the mesh surface and (N,) the index of a nearest triangle.

    Exact (trimesh's closest point) for points within ``exact_within`` of a vertex; farther points
    take their nearest vertex, which errs by less than the vertex spacing and keeps the cost
    bounded — trimesh's candidate search grows without bound for points far from the surface.
    """
    d, vi = cKDTree(mesh.vertices).query(points)
    tri = np.asarray(mesh.vertex_faces)[vi, 0]
    near = np.flatnonzero(d < exact_within)
    for chunk in np.array_split(near, max(1, len(near) // 5000)):
        if len(chunk):
            _, dc, tc = trimesh.proximity.closest_point(mesh, points[chunk])
            d[chunk], tri[chunk] = dc, tc
    return d, tri


__all__ = [
    "FREE_SPACE_MARGIN",
    "VISIBLE_SLACK",
    "DepthView",
    "SurfaceView",
    "PIXEL",
    "TRUNCATE",
    "VisibilityTerms",
    "solid_mask",
    "surface_views",
    "surface_distance",
    "visibility_terms",
]
