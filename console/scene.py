"""The viser scene of one session: capture, fitted body, thoracic skeleton and probe targets.

:class:`SessionScene` draws into a viser scene (``server.scene``) and nothing
else: no HTTP, no GUI. Its owner (:mod:`console.server`) feeds it the capture, the
registration result and the target states as they arrive from the backend.

Scene tree (node names are stable; tests and the browser read them):

=====================================  ==============================================================
``/capture/pointcloud/points``         the accumulated depth points on the body (RGB, or by body part)
``/capture/background/points``         once segmented: the other points (bed, room), light grey
``/capture/cameras/<view>``            one frustum per capture view (OpenCV camera, its image)
``/capture/priors/<view>``             the per-view mesh-recovery priors, in W (hidden by default)
``/body/mesh``                         the fitted body, semi-transparent
``/skeleton/<group>``                  sternum, ribs, cartilage (and costal margins), clavicles, spine
``/skin_lines/{lines,points}``         surface reference lines (midline, parasternal...) and the
                                       intercostal / lung-border points (hidden by default)
``/landmarks/points``                  the bony landmarks as dots
``/landmarks/labels/<name>``           the labelled landmarks (:data:`LABELLED_LANDMARKS`)
``/targets/<plane>``                   probe frame P at the target (``T_world_probe``), children:
``/targets/<plane>/transducer``        the probe body (box behind the face, colour = state)
``/targets/<plane>/beam``              beam (+z, into the patient), in the state's colour
``/targets/<plane>/sector``            the selected target only: its imaging sector (y-z plane), filled
``/targets/<plane>/marker``            orientation-marker axis (+y); ``marker_tip`` its end
``/targets/<plane>/label``             plane name and state, beside a state-coloured ``badge``, joined
                                       to the probe by a ``leader`` line (the labels of one window apart)
``/adjust/gizmo`` / ``/adjust/probe``  fine adjustment: the skin-frame gizmo and the adjusted probe
=====================================  ==============================================================

All positions are in W (metres, +z up, viser's default up direction).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar, cast

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from console import palette
from console.state import TargetState
from pipeline.anatomy import LINES, ThoracicSkeleton
from pipeline.capture import Capture
from pipeline.geometry import invert_transform, matrix_to_wxyz, transform_points, wxyz_to_matrix
from pipeline.registration import RegistrationResult
from pipeline.spec import MAX_ADJUSTMENT_M

if TYPE_CHECKING:  # viser is imported by the console's server only, when it starts
    import viser

#: A viser scene-node handle, kept as its own type by :meth:`SessionScene._add`.
NodeT = TypeVar("NodeT", bound="viser.SceneNodeHandle")

#: Toggleable layers: name -> (root node, visible by default).
LAYERS: Mapping[str, tuple[str, bool]] = {
    # Off by default: over the chest the part-coloured points hid the ribs (the body is drawn instead).
    "pointcloud": ("/capture/pointcloud", False),
    "background": ("/capture/background", False),
    "cameras": ("/capture/cameras", True),
    "priors": ("/capture/priors", False),
    "body": ("/body", True),
    "skeleton": ("/skeleton", True),
    "skin_lines": ("/skin_lines", False),
    "landmarks": ("/landmarks", True),
    "targets": ("/targets", True),
}

#: Landmarks that get a text label (the others are drawn as dots only).
LABELLED_LANDMARKS: tuple[str, ...] = (
    "jugular_notch",
    "sternal_angle",
    "xiphoid",
    "pmi",
    "left_acromion",
    "right_acromion",
    "left_costal_margin_lowest",
    "right_costal_margin_lowest",
)

#: Skeleton line groups (see :func:`line_group`) and their colours, drawn in this order.
SKELETON_GROUPS: tuple[tuple[str, palette.RGB], ...] = (
    ("sternum", palette.BONE),
    ("ribs", palette.BONE),
    ("cartilage", palette.CARTILAGE),
    ("clavicles", palette.BONE),
    ("spine", palette.SPINE),
    ("other", palette.BONE),
)

#: Most points sent to the browser (a deterministic subsample beyond this).
MAX_DISPLAY_POINTS = 120_000
#: Probe model, in metres (P: +z beam, +y marker): transducer face size and body length.
PROBE_FACE = (0.014, 0.024)
PROBE_LENGTH = 0.06
#: Drawn beam depth and imaging-sector half-angle (a phased array's ~90° sector).
BEAM_DEPTH = 0.10
SECTOR_HALF_ANGLE = np.deg2rad(40.0)
MARKER_LENGTH = 0.035
THUMBNAIL_WIDTH = 160
#: Probes touching the skin within this distance of each other share a window (PLAX and PSAX, SC4C and
#: SC IVC, neighbouring lung points): their labels are fanned out side by side instead of stacked.
WINDOW_RADIUS = 0.03
#: A label's badge sits this far out from the skin (beyond the 6 cm probe) along its window's outward
#: direction, and the labels of one window this far apart across the patient's long axis.
LABEL_LIFT = 0.075
LABEL_SPREAD = 0.06
BADGE_RADIUS = 0.006
#: Labels in screen space: viser's 1.0 is about 10 px; target labels must be read at a glance.
TARGET_LABEL_SCALE = 1.3
LANDMARK_LABEL_SCALE = 0.85
#: With a target selected, the others are drawn this much toward white (and their bodies see-through).
DIM = 0.6
DIMMED_OPACITY = 0.45
SECTOR_OPACITY = 0.5
#: "Look at target": how far the camera stands from the imaging sector, and how far it rises out of the
#: sector's plane toward the skin's outside (a view exactly in the plane would look through the body).
TARGET_VIEW_DISTANCE = 0.4
TARGET_VIEW_LIFT = np.deg2rad(25.0)
STATE_MARKS: Mapping[str, str] = {"proposed": "?", "approved": "✓", "rejected": "✗"}


def line_group(name: str) -> str:
    """The skeleton group of a skeleton.json line, or ``skin`` for a surface reference line."""
    if name == "midline" or any(name == f"{s}_{ln}" for s in ("left", "right") for ln in LINES):
        return "skin"
    if name == "thoracic_axis":
        return "axis"
    if name.startswith("sternum"):
        return "sternum"
    if name.startswith("rib_"):
        return "ribs"
    if name.startswith(("cartilage_", "costal_margin")):
        return "cartilage"
    if name.startswith("clavicle"):
        return "clavicles"
    if name == "spine":
        return "spine"
    return "other"


def is_reference_point(name: str) -> bool:
    """Whether a landmark is an intercostal-space or lung-border reference point (drawn with the skin lines)."""
    return name.startswith(("ics", "lung_border"))


def polyline_segments(lines: Iterable[np.ndarray]) -> np.ndarray:
    """(N,2,3) segments of the given (K,3) polylines (for ``add_line_segments``)."""
    segs = [np.stack([p[:-1], p[1:]], axis=1) for p in lines if len(p) >= 2]
    return np.concatenate(segs).astype(np.float32) if segs else np.zeros((0, 2, 3), np.float32)


def probe_segments(sector: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(beam, marker) line segments of the probe model in P: the beam axis (+z) and, with
    ``sector``, the outline of the imaging sector in the y-z plane (the probe's imaging
    plane); the marker axis along +y."""
    o = np.zeros(3)
    beam = [[o, [0.0, 0.0, BEAM_DEPTH]]]
    if sector:
        a = np.linspace(-SECTOR_HALF_ANGLE, SECTOR_HALF_ANGLE, 13)
        arc = np.stack([np.zeros_like(a), BEAM_DEPTH * np.sin(a), BEAM_DEPTH * np.cos(a)], axis=1)
        beam += [[o, arc[0]], [o, arc[-1]]] + [[arc[i], arc[i + 1]] for i in range(len(arc) - 1)]
    marker = [[o, [0.0, MARKER_LENGTH, 0.0]]]
    return np.asarray(beam, np.float32), np.asarray(marker, np.float32)


def sector_mesh() -> tuple[np.ndarray, np.ndarray]:
    """(vertices (K,3), faces (K-2,3)) of the imaging sector in P, filled: a fan in the y-z plane."""
    a = np.linspace(-SECTOR_HALF_ANGLE, SECTOR_HALF_ANGLE, 13)
    arc = np.stack([np.zeros_like(a), BEAM_DEPTH * np.sin(a), BEAM_DEPTH * np.cos(a)], axis=1)
    vertices = np.vstack([np.zeros((1, 3)), arc]).astype(np.float32)
    faces = np.array([[0, i, i + 1] for i in range(1, len(arc))], dtype=np.int32)
    return vertices, faces


def dimmed(color: palette.RGB, amount: float = DIM) -> palette.RGB:
    """``color`` moved ``amount`` of the way toward white (an unselected target beside a selected one)."""
    r, g, b = (int(round(c + amount * (255 - c))) for c in color)
    return (r, g, b)


def windows(poses: Mapping[str, np.ndarray], radius: float = WINDOW_RADIUS) -> list[list[str]]:
    """The targets grouped by window: planes whose probes touch the skin within ``radius`` (single
    linkage: the connected groups of SciPy's neighbour pairs), groups and members in the order of ``poses``."""
    planes = list(poses)
    if not planes:
        return []
    pos = np.array([np.asarray(poses[p])[:3, 3] for p in planes]).reshape(-1, 3)
    pairs = np.array(sorted(cKDTree(pos).query_pairs(radius)), dtype=np.int64).reshape(-1, 2)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(planes), len(planes)))
    _, group = connected_components(graph, directed=False)
    out: dict[int, list[str]] = {}
    for i, p in enumerate(planes):
        out.setdefault(int(group[i]), []).append(p)
    return list(out.values())


def label_anchors(poses: Mapping[str, np.ndarray], across: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Where each target's label and state badge go, in W: out from the skin beyond the probe, the labels
    of one window (:func:`windows`) side by side and every two labels at least :data:`LABEL_SPREAD` apart,
    so that no label lies on a probe or on another label.

    Args:
        poses: Plane -> (4,4) ``T_world_probe``.
        across: (3,) the direction to spread a window's labels along (the patient's left, so that they
            read as a row for an expert facing the chest); None: any direction across the window.
    """
    anchors: dict[str, np.ndarray] = {}
    outward: dict[str, np.ndarray] = {}
    for group in windows(poses):
        Ts = [np.asarray(poses[p], dtype=np.float64) for p in group]
        centre = np.mean([T[:3, 3] for T in Ts], axis=0)
        out = -np.mean([T[:3, 2] for T in Ts], axis=0)
        out /= max(np.linalg.norm(out), 1e-9)
        side = np.asarray(across, dtype=np.float64) if across is not None else np.zeros(3)
        side = side - (side @ out) * out
        if np.linalg.norm(side) < 1e-6:  # no direction given, or along the outward one
            side = np.cross(out, [0.0, 0.0, 1.0] if abs(out[2]) < 0.9 else [1.0, 0.0, 0.0])
        side /= np.linalg.norm(side)
        for i, plane in enumerate(group):
            anchors[plane] = centre + LABEL_LIFT * out + (i - (len(group) - 1) / 2.0) * LABEL_SPREAD * side
            outward[plane] = out
    return _spread(anchors, outward)


def _spread(anchors: dict[str, np.ndarray], outward: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Labels of neighbouring windows (PLAX's and the upper left lung point's, 6-8 cm apart) can still
    meet: push every pair closer than :data:`LABEL_SPREAD` apart, each within the plane across its own
    outward direction, so that it stays at its height over the skin (a few rounds of pairwise repulsion;
    the layout must not depend on the viewer's camera, which the scene does not know)."""
    planes = list(anchors)
    for _ in range(40):
        moved = False
        for i, a in enumerate(planes):
            for b in planes[i + 1 :]:
                d = anchors[b] - anchors[a]
                dist = float(np.linalg.norm(d))
                if dist >= LABEL_SPREAD - 1e-6:
                    continue
                u = d / dist if dist > 1e-9 else np.cross(outward[a], [0.0, 0.0, 1.0])
                push = 0.5 * (LABEL_SPREAD - dist) + 1e-4
                for plane, sign in ((a, -1.0), (b, 1.0)):
                    o = outward[plane]
                    step = u - (u @ o) * o
                    n = np.linalg.norm(step)
                    if n > 1e-9:
                        anchors[plane] = anchors[plane] + sign * push * step / n
                moved = True
        if not moved:
            break
    return anchors


@dataclass(frozen=True)
class ScreenCamera:
    """A viewer's camera as viser reports it: ``T_world_camera`` (OpenCV: x right, y down, z forward),
    the vertical field of view (rad) and the canvas size (px)."""

    T_world_camera: np.ndarray
    fov: float
    width: int
    height: int

    @staticmethod
    def of(camera: viser.CameraHandle) -> ScreenCamera:
        T = np.eye(4)
        T[:3, :3] = wxyz_to_matrix(np.asarray(camera.wxyz, float))
        T[:3, 3] = np.asarray(camera.position, float)
        return ScreenCamera(T, float(camera.fov), int(camera.image_width), int(camera.image_height))

    @property
    def focal_px(self) -> float:
        return 0.5 * self.height / np.tan(0.5 * self.fov)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((N,2) pixels, (N,) depths) of (N,3) points in W."""
        c = transform_points(invert_transform(self.T_world_camera), np.asarray(points, float).reshape(-1, 3))
        z = c[:, 2]
        f = self.focal_px
        uv = np.stack(
            [f * c[:, 0] / np.maximum(z, 1e-6) + self.width / 2, f * c[:, 1] / np.maximum(z, 1e-6) + self.height / 2],
            axis=1,
        )
        return uv, z


#: A target label's box on screen: about 0.6 of the font's height per character, the font's height and a
#: little. Estimated, since the browser lays the text out; generous, so that boxes part a little early.
LABEL_FONT_PX = 13.0
LABEL_CHAR_PX = 0.62 * LABEL_FONT_PX


def declutter(
    anchors: Mapping[str, np.ndarray], texts: Mapping[str, str], camera: ScreenCamera
) -> dict[str, np.ndarray]:
    """The labels moved apart on one viewer's screen: each label's box (its text's estimated size, drawn
    above its anchor) pushed away from every box it overlaps, in pixels, and each anchor moved parallel to
    the screen at its own depth, so that the badge stays near its probe. Anchors behind the camera stay.

    Hand-written: a few rounds of pairwise repulsion between axis-aligned boxes; no library here lays
    out labels of a 3D scene.
    """
    planes = [p for p in anchors]
    if not planes:
        return {}
    pts = np.array([anchors[p] for p in planes], float)
    uv, z = camera.project(pts)
    size = np.array([[max(3, len(texts.get(p, p))) * LABEL_CHAR_PX + 6, LABEL_FONT_PX + 6] for p in planes])
    centre = uv - np.stack([np.zeros(len(planes)), 0.5 * size[:, 1]], axis=1)  # the text sits above its anchor
    moved = centre.copy()
    front = z > 0.05
    for _ in range(60):
        pushed = False
        for i in range(len(planes)):
            for j in range(i + 1, len(planes)):
                if not (front[i] and front[j]):
                    continue
                gap = moved[j] - moved[i]
                overlap = 0.5 * (size[i] + size[j]) - np.abs(gap)
                if (overlap <= 0).any():
                    continue
                axis = int(np.argmin(overlap / (0.5 * (size[i] + size[j]))))  # part them along the cheaper axis
                sign = 1.0 if gap[axis] > 0 or (gap[axis] == 0 and i < j) else -1.0
                step = 0.5 * overlap[axis] + 0.5
                moved[i, axis] -= sign * step
                moved[j, axis] += sign * step
                pushed = True
        if not pushed:
            break
    R = camera.T_world_camera[:3, :3]
    out = {}
    for k, p in enumerate(planes):
        d_px = moved[k] - centre[k]
        out[p] = pts[k] + (z[k] / camera.focal_px) * (d_px[0] * R[:, 0] + d_px[1] * R[:, 1]) if front[k] else pts[k]
    return out


def thumbnail(image: np.ndarray, width: int = THUMBNAIL_WIDTH) -> np.ndarray:
    """A downscaled copy (aspect kept) of an (H,W,3) uint8 image, for a frustum."""
    h, w = image.shape[:2]
    if w <= width:
        return image
    return cv2.resize(image, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)


@dataclass(frozen=True)
class CameraPose:
    """A viewpoint for the expert's camera: ``position`` and ``look_at`` (3,) in W, ``up`` (3,)."""

    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray


class SessionScene:
    """Builds and updates one session's viser scene.

    Thread-safe: the console's poller and viser's GUI callbacks call it from
    different threads, so every public method holds one lock.

    Args:
        scene: A viser scene (``server.scene``).
        max_points: Point-cloud display budget.

    Attributes:
        capture: The capture shown, if any.
        result: The registration shown, if any.
        targets: Plane -> the target state shown.
        selected: The selected plane, if any.
    """

    def __init__(self, scene: viser.SceneApi, max_points: int = MAX_DISPLAY_POINTS):
        self.scene = scene
        self.max_points = max_points
        self.capture: Capture | None = None
        self.result: RegistrationResult | None = None
        self.targets: dict[str, TargetState] = {}
        self.selected: str | None = None
        self.point_colors = "part"
        self._lock = threading.RLock()
        self._nodes: dict[str, tuple[str, viser.SceneNodeHandle]] = {}
        self._point_idx: np.ndarray | None = None
        self._click_cb: Callable[[str], None] | None = None
        self._anchors: dict[str, np.ndarray] = {}  # where each label goes (label_anchors), in W
        self._shown: dict[str, np.ndarray] = {}  # where it is drawn: moved apart on this viewer's screen
        self._camera: ScreenCamera | None = None
        self._layers = {k: v[1] for k, v in LAYERS.items()}
        self._layers_chosen: set[str] = set()  # layers the viewer has set: the defaults leave them alone
        for root, visible in LAYERS.values():
            self._add(root, "frame", self.scene.add_frame(root, show_axes=False, visible=visible))

    # ------------------------------------------------------------------ bookkeeping

    def _add(self, name: str, kind: str, handle: NodeT) -> NodeT:
        # Adding a node under an existing name replaces it in viser; only the bookkeeping changes here.
        self._nodes[name] = (kind, handle)
        return handle

    def _add_see_through_mesh(
        self, name: str, vertices: np.ndarray, faces: np.ndarray, color: palette.RGB, opacity: float
    ) -> None:
        """A translucent mesh seen from both sides (the points stay visible through it), casting no shadows."""
        self._add(
            name,
            "mesh",
            self.scene.add_mesh_simple(
                name,
                vertices,
                faces,
                color=color,
                opacity=opacity,
                side="double",
                cast_shadow=False,
                receive_shadow=False,
            ),
        )

    def _remove_under(self, prefix: str, keep_root: bool = True) -> None:
        names = [n for n in self._nodes if n.startswith(prefix + "/") or (n == prefix and not keep_root)]
        # Deepest first: viser removes a node's children with it, and a second removal only warns.
        for name in sorted(names, key=lambda n: n.count("/"), reverse=True):
            _remove(self._nodes.pop(name)[1])

    def nodes(self) -> dict[str, str]:
        """Node name -> kind (``pointcloud``, ``mesh``, ``lines``, ``frustum``, ``label``, ``box``...)
        of every node this scene has added and not removed."""
        with self._lock:
            return {n: kind for n, (kind, _) in sorted(self._nodes.items())}

    def handle(self, name: str) -> viser.SceneNodeHandle:
        """The viser handle of node ``name`` (KeyError if absent)."""
        with self._lock:
            return self._nodes[name][1]

    def describe(self) -> dict[str, Any]:
        """A JSON-able summary: nodes, layers, targets with state (for the console's status and tests)."""
        with self._lock:
            return {
                "nodes": self.nodes(),
                "layers": dict(self._layers),
                "targets": {p: t.state for p, t in self.targets.items()},
                "selected": self.selected,
                "registration": self.result is not None,
            }

    # ------------------------------------------------------------------ layers

    def set_layer_visible(self, layer: str, visible: bool) -> None:
        """Show or hide one of :data:`LAYERS`."""
        with self._lock:
            if layer not in LAYERS:
                raise KeyError(f"unknown layer {layer!r}; layers: {', '.join(LAYERS)}")
            self._layers_chosen.add(layer)
            self._show_layer(layer, visible)

    def _show_layer(self, layer: str, visible: bool) -> None:
        self._layers[layer] = bool(visible)
        self._nodes[LAYERS[layer][0]][1].visible = bool(visible)

    def _default_points_layer(self) -> None:
        """Before a registration the points are all there is to see; after it they hide the ribs, so the
        default turns them off (unless the viewer has chosen)."""
        if "pointcloud" not in self._layers_chosen:
            self._show_layer("pointcloud", self.result is None)

    def layer_visible(self, layer: str) -> bool:
        return self._layers[layer]

    # ------------------------------------------------------------------ capture

    def show_capture(self, capture: Capture) -> None:
        """Draw the capture: point cloud, camera frustums with their images, priors in W."""
        with self._lock:
            self.capture = capture
            self._default_points_layer()
            n = len(capture.pointcloud)
            if n > self.max_points:
                # Deterministic subsample (same points on every redraw, so part colours line up).
                self._point_idx = np.random.default_rng(0).choice(n, self.max_points, replace=False)
                self._point_idx.sort()
            else:
                self._point_idx = np.arange(n)
            self._draw_points()
            self._remove_under("/capture/cameras")
            for view in capture.views:
                fy = float(view.K[1, 1])
                fov = 2.0 * np.arctan2(view.height / 2.0, fy)
                T = view.T_world_camera
                name = f"/capture/cameras/{view.id}"
                self._add(
                    name,
                    "frustum",
                    self.scene.add_camera_frustum(
                        name,
                        fov=float(fov),
                        aspect=view.width / view.height,
                        scale=0.07,
                        thickness=0.002,
                        color=palette.CAMERA,
                        image=thumbnail(view.image),
                        format="jpeg",
                        jpeg_quality=80,
                        wxyz=matrix_to_wxyz(T[:3, :3]),
                        position=T[:3, 3],
                        cast_shadow=False,
                        receive_shadow=False,
                    ),
                )
            self._remove_under("/capture/priors")
            for prior in capture.priors:
                try:
                    T = capture.view(prior.view).T_world_camera
                except KeyError:
                    continue
                name = f"/capture/priors/{prior.view}"
                vertices = transform_points(T, prior.vertices.astype(np.float64))
                self._add_see_through_mesh(name, vertices, prior.faces, palette.PRIOR, 0.25)

    def set_point_colors(self, mode: str) -> None:
        """``"part"`` (body part once segmented, grey unlabelled) or ``"rgb"`` (the sensor's colours)."""
        if mode not in ("part", "rgb"):
            raise ValueError(f"point colours are 'part' or 'rgb', not {mode!r}")
        with self._lock:
            self.point_colors = mode
            self._draw_points()

    def _point_labels(self) -> np.ndarray | None:
        if self.result is None or self.capture is None:
            return None
        labels = self.result.point_labels
        return labels if len(labels) == len(self.capture.pointcloud) else None

    def _draw_points(self) -> None:
        """Body points (part colours once segmented, else RGB) and, once segmented, the rest
        (bed, room) in light grey under ``/capture/background``."""
        if self.capture is None or self._point_idx is None:
            return
        pc, idx = self.capture.pointcloud, self._point_idx
        points = np.asarray(pc.points, np.float32)[idx]
        labels = self._point_labels()
        if labels is None:
            colors = (
                np.asarray(pc.colors)[idx]
                if pc.colors is not None
                else np.full((len(idx), 3), palette.UNLABELLED, np.uint8)
            )
            self._points("/capture/pointcloud/points", points, colors, 0.003)
            self._remove_under("/capture/background")
            return
        lab = labels[idx]
        body = lab >= 0
        if self.point_colors == "part":
            colors = palette.part_colors(lab[body])
        elif pc.colors is not None:
            colors = np.asarray(pc.colors)[idx][body]
        else:
            colors = np.full((int(body.sum()), 3), palette.UNLABELLED, np.uint8)
        self._points("/capture/pointcloud/points", points[body], colors, 0.0025)
        self._points(
            "/capture/background/points",
            points[~body],
            np.full((int((~body).sum()), 3), palette.BACKGROUND, np.uint8),
            0.002,
        )

    def _points(self, name: str, points: np.ndarray, colors: np.ndarray, size: float) -> None:
        self._add(
            name,
            "pointcloud",
            self.scene.add_point_cloud(
                name,
                points.reshape(-1, 3),
                np.ascontiguousarray(colors).reshape(-1, 3),
                point_size=size,
                point_shape="circle",
                precision="float32",
            ),
        )

    # ------------------------------------------------------------------ registration

    def show_registration(self, result: RegistrationResult) -> None:
        """Draw a registration: part-coloured points, the body, the skeleton, landmarks, proposed targets.

        Target states default to ``proposed``; :meth:`set_targets` updates them.
        """
        with self._lock:
            self.result = result
            self._default_points_layer()
            self._draw_points()
            body = result.body
            self._add_see_through_mesh("/body/mesh", body.vertices, body.faces, palette.BODY, 0.3)
            self._draw_skeleton(result.skeleton)
            self._remove_under("/targets")
            self.targets = {}
            self.set_targets(
                [
                    TargetState(
                        t.plane, "proposed", t.T_world_probe, landmark=t.landmark, rule=t.rule, on_surface=t.on_surface
                    )
                    for t in result.targets
                ]
            )

    def _draw_skeleton(self, sk: ThoracicSkeleton) -> None:
        self._remove_under("/skeleton")
        self._remove_under("/skin_lines")
        self._remove_under("/landmarks")
        groups: dict[str, list[np.ndarray]] = {}
        for name, line in sk.lines.items():
            groups.setdefault(line_group(name), []).append(np.asarray(line))
        for group, color in SKELETON_GROUPS:
            if group in groups:
                name = f"/skeleton/{group}"
                thick = 0.004 if group in ("sternum", "spine", "clavicles") else 0.0025
                self._add(
                    name,
                    "lines",
                    self.scene.add_line_segments(name, polyline_segments(groups[group]), color, thickness=thick),
                )
        if "skin" in groups:
            self._add(
                "/skin_lines/lines",
                "lines",
                self.scene.add_line_segments(
                    "/skin_lines/lines", polyline_segments(groups["skin"]), palette.SKIN_LINE, thickness=0.0015
                ),
            )
        key = [n for n in sk.landmarks if not is_reference_point(n)]
        ref = [n for n in sk.landmarks if is_reference_point(n)]
        self._add(
            "/landmarks/points",
            "pointcloud",
            self.scene.add_point_cloud(
                "/landmarks/points",
                np.array([sk.landmarks[n] for n in key], np.float32).reshape(-1, 3),
                palette.LANDMARK,
                point_size=0.007,
                point_shape="circle",
                precision="float32",
            ),
        )
        if ref:
            self._add(
                "/skin_lines/points",
                "pointcloud",
                self.scene.add_point_cloud(
                    "/skin_lines/points",
                    np.array([sk.landmarks[n] for n in ref], np.float32),
                    palette.REFERENCE_POINT,
                    point_size=0.004,
                    point_shape="circle",
                    precision="float32",
                ),
            )
        for lm in LABELLED_LANDMARKS:
            if lm in sk.landmarks:
                name = f"/landmarks/labels/{lm}"
                self._add(
                    name,
                    "label",
                    self.scene.add_label(
                        name,
                        lm.replace("_", " "),
                        position=sk.landmarks[lm],
                        font_screen_scale=LANDMARK_LABEL_SCALE,
                        anchor="bottom-left",
                    ),
                )

    # ------------------------------------------------------------------ targets

    def set_targets(self, targets: Sequence[TargetState]) -> None:
        """Show these targets (their state colour and pose); planes not listed are removed."""
        with self._lock:
            wanted = {t.plane: t for t in targets}
            for plane in [p for p in self.targets if p not in wanted]:
                self._remove_under(f"/targets/{plane}", keep_root=False)
                del self.targets[plane]
            changed = set(p for p in self._anchors if p not in wanted)
            for plane, t in wanted.items():
                old = self.targets.get(plane)
                if (
                    old is None
                    or old.state != t.state
                    or old.adjusted != t.adjusted
                    or not np.array_equal(old.pose, t.pose)
                ):
                    changed.add(plane)
                self.targets[plane] = t
            # A moved probe can join or leave a window, which moves its neighbours' labels too.
            anchors = label_anchors({p: t.pose for p, t in self.targets.items()}, self._across())
            for plane in self.targets:
                if plane in changed or not np.allclose(anchors[plane], self._anchors.get(plane, np.full(3, np.inf))):
                    changed.add(plane)
                    self._anchors[plane] = anchors[plane]
                    self._draw_target(self.targets[plane])
            for plane in [p for p in self._anchors if p not in self.targets]:
                del self._anchors[plane]
            if changed:  # a poll that changed nothing lays nothing out again
                self._relayout()

    def _across(self) -> np.ndarray | None:
        """The patient's left (from the fitted thorax), along which a window's labels are spread."""
        return None if self.result is None else np.asarray(self.result.skeleton.left, dtype=np.float64)

    def _draw_target(self, t: TargetState) -> None:
        root = f"/targets/{t.plane}"
        self._remove_under(root, keep_root=False)
        selected = t.plane == self.selected
        dim = self.selected is not None and not selected
        color = palette.state_color(t.state)
        opacity = 0.55 if t.state == "rejected" else None
        if dim:
            color, opacity = dimmed(color), DIMMED_OPACITY
        self._draw_probe(
            root,
            t.pose,
            color,
            self._label(t),
            opacity=opacity,
            sector=selected,
            anchor=self._shown.get(t.plane, self._anchors.get(t.plane)),
        )
        self._attach_click(t.plane)

    def set_camera(self, camera: ScreenCamera) -> None:
        """This viewer's camera moved: lay its target labels out again so that none overlaps on its screen."""
        with self._lock:
            self._camera = camera
            self._relayout()

    def _relayout(self) -> None:
        if self._camera is None or not self._anchors:
            self._shown = dict(self._anchors)
            return
        texts = {p: self._label(t) for p, t in self.targets.items() if p in self._anchors}
        shown = declutter({p: self._anchors[p] for p in texts}, texts, self._camera)
        for plane, at in shown.items():
            if plane in self._shown and np.linalg.norm(self._shown[plane] - at) < 1e-4:
                continue
            self._shown[plane] = at
            self._move_label(plane, at)

    def _move_label(self, plane: str, at_world: np.ndarray) -> None:
        """Move a drawn label, its badge and its leader to ``at_world`` (W)."""
        t = self.targets.get(plane)
        root = f"/targets/{plane}"
        if t is None or f"{root}/label" not in self._nodes:
            return
        at = transform_points(invert_transform(np.asarray(t.pose, float)), at_world[None])[0]
        tail = np.array([0.0, 0.0, -PROBE_LENGTH])
        self._nodes[f"{root}/label"][1].position = at
        self._nodes[f"{root}/badge"][1].position = at
        leader = cast("viser.LineSegmentsHandle", self._nodes[f"{root}/leader"][1])
        leader.points = np.array([[tail, at]], np.float32)

    def label_position(self, plane: str) -> np.ndarray:
        """(3,) where a target's label is drawn, in W."""
        with self._lock:
            return np.asarray(self._shown.get(plane, self._anchors[plane]), float).copy()

    def _label(self, t: TargetState) -> str:
        # Short: the state is the badge's colour and the mark; the state's word and the rule are in the panel.
        # Longer labels ran into the next window's in an oblique view.
        sel = "▶ " if t.plane == self.selected else ""
        adj = " adjusted" if t.adjusted else ""
        return f"{sel}{t.plane} {STATE_MARKS.get(t.state, '')}{adj}"

    def _draw_probe(
        self,
        root: str,
        T: np.ndarray,
        color: palette.RGB,
        label: str | None,
        opacity: float | None = None,
        sector: bool = False,
        anchor: np.ndarray | None = None,
    ) -> None:
        """One probe at ``T``: its body, beam (and, with ``sector``, the filled imaging sector) in ``color``,
        the marker, and a label with a state badge at ``anchor`` (W; default just behind the probe),
        joined to the probe by a leader line."""
        T = np.asarray(T, dtype=np.float64)
        self._add(
            root,
            "frame",
            self.scene.add_frame(root, show_axes=False, wxyz=matrix_to_wxyz(T[:3, :3]), position=T[:3, 3]),
        )
        w, d = PROBE_FACE
        box = self.scene.add_box(
            f"{root}/transducer",
            color=color,
            dimensions=(w, d, PROBE_LENGTH),
            opacity=opacity,
            position=(0.0, 0.0, -PROBE_LENGTH / 2),
            cast_shadow=False,
            receive_shadow=False,
        )
        self._add(f"{root}/transducer", "box", box)
        beam, marker = probe_segments(sector)
        self._add(
            f"{root}/beam",
            "lines",
            self.scene.add_line_segments(f"{root}/beam", beam, color, thickness=0.004 if sector else 0.0025),
        )
        if sector:
            vertices, faces = sector_mesh()
            self._add(
                f"{root}/sector",
                "mesh",
                self.scene.add_mesh_simple(
                    f"{root}/sector",
                    vertices,
                    faces,
                    color=color,
                    opacity=SECTOR_OPACITY,
                    side="double",
                    cast_shadow=False,
                    receive_shadow=False,
                ),
            )
        self._add(
            f"{root}/marker",
            "lines",
            self.scene.add_line_segments(f"{root}/marker", marker, palette.MARKER, thickness=0.003),
        )
        self._add(
            f"{root}/marker_tip",
            "sphere",
            self.scene.add_icosphere(
                f"{root}/marker_tip",
                radius=0.004,
                color=palette.MARKER,
                subdivisions=2,
                position=(0.0, MARKER_LENGTH, 0.0),
                cast_shadow=False,
                receive_shadow=False,
            ),
        )
        if label is None:
            return
        tail = np.array([0.0, 0.0, -PROBE_LENGTH])
        at = (
            tail + np.array([0.0, 0.0, -0.02])
            if anchor is None
            else transform_points(invert_transform(T), anchor[None])[0]
        )
        self._add(
            f"{root}/leader",
            "lines",
            self.scene.add_line_segments(f"{root}/leader", np.array([[tail, at]], np.float32), color, thickness=0.0015),
        )
        self._add(
            f"{root}/badge",
            "sphere",
            self.scene.add_icosphere(
                f"{root}/badge",
                radius=BADGE_RADIUS,
                color=color,
                subdivisions=2,
                position=at,
                cast_shadow=False,
                receive_shadow=False,
            ),
        )
        self._add(
            f"{root}/label",
            "label",
            # Depth-tested: a label behind the body (a lung point on the far side) is hidden with its probe.
            self.scene.add_label(
                f"{root}/label",
                label,
                position=at,
                font_screen_scale=TARGET_LABEL_SCALE,
                anchor="bottom-center",
                depth_test=True,
            ),
        )

    def select(self, plane: str | None) -> None:
        """Select ``plane`` (▶ in its label, its imaging sector drawn, the other targets dimmed); None
        clears the selection."""
        with self._lock:
            previous, self.selected = self.selected, plane
            if previous != plane:
                for t in self.targets.values():
                    self._draw_target(t)

    def on_target_click(self, callback: Callable[[str], None]) -> None:
        """Call ``callback(plane)`` when a probe body is clicked in the scene (re-attached on redraw)."""
        with self._lock:
            self._click_cb = callback
            for plane in self.targets:
                self._attach_click(plane)

    def _attach_click(self, plane: str) -> None:
        cb = self._click_cb
        entry = self._nodes.get(f"/targets/{plane}/transducer")
        if cb is None or entry is None:
            return
        box = cast("viser.BoxHandle", entry[1])  # the transducer is drawn as a box (_draw_probe)
        box.on_click(lambda _event: cb(plane))

    # ------------------------------------------------------------------ adjustment preview

    def show_adjustment(
        self, T_world_probe: np.ndarray | None, within_limit: bool = True, limit_m: float = MAX_ADJUSTMENT_M
    ) -> None:
        """Draw the adjusted probe (blue, or red beyond the backend's limit, ``limit_m`` metres); None removes it."""
        with self._lock:
            self._remove_under("/adjust/probe", keep_root=False)
            if T_world_probe is not None:
                color = palette.ADJUSTED if within_limit else palette.STATE_COLORS["rejected"]
                label = "adjusted" if within_limit else f"too far (> {100 * limit_m:g} cm)"
                self._draw_probe("/adjust/probe", T_world_probe, color, label, opacity=0.85)

    def add_gizmo(self, T_world_skin: np.ndarray) -> viser.TransformControlsHandle:
        """Transform controls in the skin frame: slide in its x-y plane (on the skin), spin about its z (the normal)."""
        with self._lock:
            T = np.asarray(T_world_skin, dtype=np.float64)
            g = self.scene.add_transform_controls(
                "/adjust/gizmo",
                scale=0.12,
                active_axes=(True, True, False),
                depth_test=False,
                wxyz=matrix_to_wxyz(T[:3, :3]),
                position=T[:3, 3],
            )
            return self._add("/adjust/gizmo", "gizmo", g)

    def remove_adjustment(self) -> None:
        with self._lock:
            for name in ("/adjust/gizmo", "/adjust/probe"):
                self._remove_under(name, keep_root=False)

    # ------------------------------------------------------------------ camera

    def camera_pose(self) -> CameraPose | None:
        """The first view of what this scene shows (:func:`first_view`)."""
        with self._lock:
            return first_view(self.capture, self.result)

    def target_camera_pose(self, plane: str) -> CameraPose:
        """A close view of one target from the side of its imaging plane, so that its sector is seen
        face-on (as the ultrasound image will show it), from outside the patient: 40 cm from the
        sector's middle, raised 25° out of the plane toward the skin's outside."""
        with self._lock:
            T = self.targets[plane].pose
            beam, across = T[:3, 2], T[:3, 0]
            c = T[:3, 3] + 0.5 * BEAM_DEPTH * beam
            # Of the plane's two sides, the one away from the body's centre (the other looks through it).
            centre = self.result.body.vertices.mean(axis=0) if self.result is not None else c + beam
            side = across if across @ (c - centre) >= 0 else -across
            view = np.cos(TARGET_VIEW_LIFT) * side - np.sin(TARGET_VIEW_LIFT) * beam
            eye = c + TARGET_VIEW_DISTANCE * view
            up = np.array([0.0, 0.0, 1.0])
            if abs(view @ up) > 0.95:  # looking straight down: keep the probe at the top of the picture
                up = -beam - (-beam @ view) * view
                up /= max(np.linalg.norm(up), 1e-9)
            return CameraPose(eye, c, up)


def first_view(capture: Capture | None, result: RegistrationResult | None) -> CameraPose | None:
    """A good first view: in front of the chest and to the patient's right, about 0.7 m away; before a
    registration, the capture's points from above and in front; None with neither."""
    if result is not None:
        sk = result.skeleton
        # In the thorax's own axes (supine, lateral alike), the long axis taken horizontal.
        head = _horizontal(sk.cranial)
        front = _perpendicular(sk.anterior, head)
        right = _perpendicular(-sk.left, head)
        c = sk.landmarks["thorax_centre"] - 0.04 * head
        eye = c + 0.5 * front + 0.42 * right - 0.1 * head
        return CameraPose(eye, c, np.array([0.0, 0.0, 1.0]))
    if capture is not None and len(capture.pointcloud):
        pts = np.asarray(capture.pointcloud.points, np.float64)
        c = np.median(pts, axis=0)
        return CameraPose(c + np.array([0.0, -1.0, 1.0]), c, np.array([0.0, 0.0, 1.0]))
    return None


def _horizontal(v: np.ndarray) -> np.ndarray:
    """(3,) ``v`` without its vertical part, unit length (x if ``v`` is vertical)."""
    h = np.array([v[0], v[1], 0.0])
    n = np.linalg.norm(h)
    return h / n if n > 1e-6 else np.array([1.0, 0.0, 0.0])


def _perpendicular(v: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """(3,) unit ``v`` without its component along the unit ``axis``."""
    w = v - (v @ axis) * axis
    return w / max(np.linalg.norm(w), 1e-9)


def _remove(handle: viser.SceneNodeHandle) -> None:
    handle.remove()
