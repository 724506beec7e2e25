"""Ray-cast rendering of the simulated room (trimesh + Embree) (SIMULATION).

Why ray casting rather than a rasteriser: these machines have no GPU, and
Embree casts the ~300k rays of a 640x480 view in a fraction of a second, giving
exact per-pixel depth, hit triangle and normal for the depth sensor too.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from pipeline.synthetic.scene import FLOOR, Scene

#: Burnt into every simulated image: nobody may mistake it for a patient.
SIMULATION_LABEL = "SIMULATION"
_LIGHT = np.array([0.35, -0.25, 1.0]) / np.linalg.norm([0.35, -0.25, 1.0])
_BACKGROUND = np.array([0.80, 0.82, 0.84])


@dataclass(frozen=True, eq=False)
class RayHits:
    """The first hit of each pixel's ray.

    Attributes:
        hit: (H,W) bool, whether the ray hit the scene.
        distance: (H,W) distance along the ray in metres (inf on a miss).
        depth: (H,W) depth along the optical axis (inf on a miss).
        face: (H,W) hit face index (-1 on a miss).
        normal: (H,W,3) unit surface normal in W (smooth on the body).
        points: (H,W,3) hit points in W.
        directions: (H,W,3) unit ray directions in W.
    """

    hit: np.ndarray
    distance: np.ndarray
    depth: np.ndarray
    face: np.ndarray
    normal: np.ndarray
    points: np.ndarray
    directions: np.ndarray


def pixel_rays(K: np.ndarray, T_world_camera: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions in W (H,W,3) through pixel centres, and their cosine to the optical axis (H,W)."""
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    pix = np.stack([u, v, np.ones_like(u)], axis=-1).astype(np.float64)
    d_cam = pix @ np.linalg.inv(K).T
    d_cam /= np.linalg.norm(d_cam, axis=-1, keepdims=True)
    return d_cam @ T_world_camera[:3, :3].T, d_cam[..., 2]


def cast(scene: Scene, K: np.ndarray, T_world_camera: np.ndarray, width: int, height: int) -> RayHits:
    """First hit of every pixel ray of a pinhole camera."""
    dirs, cos_axis = pixel_rays(K, T_world_camera, width, height)
    flat = dirs.reshape(-1, 3)
    origins = np.broadcast_to(T_world_camera[:3, 3], flat.shape)
    face_ids, ray_ids, locations = scene.mesh.ray.intersects_id(
        origins, flat, multiple_hits=False, return_locations=True
    )
    n = width * height
    face = np.full(n, -1)
    points = np.full((n, 3), np.nan)
    face[ray_ids], points[ray_ids] = face_ids, locations
    hit = face >= 0
    distance = np.full(n, np.inf)
    distance[hit] = np.linalg.norm(points[hit] - T_world_camera[:3, 3], axis=1)
    normal = np.zeros((n, 3))
    normal[hit] = _smooth_normals(scene.mesh, face[hit], points[hit])
    # Face the viewer (the floor and slabs are seen from either side).
    flip = np.einsum("ij,ij->i", normal, flat) > 0
    normal[flip] *= -1
    shape = (height, width)
    return RayHits(
        hit=hit.reshape(shape),
        distance=distance.reshape(shape),
        depth=distance.reshape(shape) * cos_axis,
        face=face.reshape(shape),
        normal=normal.reshape(shape + (3,)),
        points=points.reshape(shape + (3,)),
        directions=dirs,
    )


def _smooth_normals(mesh: trimesh.Trimesh, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Vertex normals interpolated at the hit points (barycentric)."""
    tri = mesh.faces[faces]
    bary = trimesh.triangles.points_to_barycentric(mesh.vertices[tri], points)
    n = np.einsum("ij,ijk->ik", bary, mesh.vertex_normals[tri])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def shade(scene: Scene, hits: RayHits) -> np.ndarray:
    """(H,W,3) uint8 sRGB image: Lambertian shading of the scene's albedo, a chequered floor."""
    albedo = scene.albedo()
    img = np.broadcast_to(_BACKGROUND, hits.hit.shape + (3,)).copy()
    h = hits.hit
    face = hits.face[h]
    col = albedo[face].copy()
    floor = scene.material[face] == FLOOR
    p = hits.points[h][floor]
    tiles = (np.floor(p[:, 0] / 0.5) + np.floor(p[:, 1] / 0.5)) % 2
    col[floor] *= (0.92 + 0.08 * tiles)[:, None]
    lambert = np.clip(hits.normal[h] @ _LIGHT, 0.0, 1.0)
    # Headlamp term: what faces the camera is lit too, as under room lighting.
    facing = np.clip(-np.einsum("ij,ij->i", hits.normal[h], hits.directions[h]), 0.0, 1.0)
    img[h] = col * (0.25 + 0.5 * lambert + 0.3 * facing)[:, None]
    return (np.clip(img, 0, 1) ** (1 / 1.1) * 255).astype(np.uint8)


def render_rgb(scene: Scene, K: np.ndarray, T_world_camera: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H,W,3) uint8 RGB view of the scene."""
    return shade(scene, cast(scene, K, T_world_camera, width, height))


def burn_label(image: np.ndarray, text: str = SIMULATION_LABEL) -> np.ndarray:
    """Write ``text`` in the top-left corner of an (H,W,3) uint8 image, on a dark box, in place."""
    scale = max(0.35, image.shape[1] / 640)
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(image, (4, 4), (12 + w, 12 + h + base), (0, 0, 0), thickness=-1)
    cv2.putText(image, text, (8, 8 + h), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 220, 0), 1, cv2.LINE_AA)
    return image
