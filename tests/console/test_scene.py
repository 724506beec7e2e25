"""The session scene holds what the expert must see, coloured and placed as documented."""

from __future__ import annotations

import numpy as np
import pytest

from console import palette
from console.scene import (
    LABEL_CHAR_PX,
    LABEL_FONT_PX,
    LABEL_LIFT,
    LABEL_SPREAD,
    LABELLED_LANDMARKS,
    LAYERS,
    PROBE_LENGTH,
    STATE_MARKS,
    WINDOW_RADIUS,
    ScreenCamera,
    SessionScene,
    declutter,
    dimmed,
    label_anchors,
    line_group,
    polyline_segments,
    probe_segments,
    sector_mesh,
    windows,
)
from console.state import TargetState
from pipeline.geometry import matrix_to_wxyz


def test_skeleton_lines_fall_into_their_groups():
    assert line_group("sternum") == line_group("sternum_outline") == "sternum"
    assert line_group("rib_left_7") == "ribs"
    assert line_group("cartilage_right_3") == line_group("costal_margin_left") == "cartilage"
    assert line_group("clavicle_right") == "clavicles"
    assert line_group("spine") == "spine"
    assert line_group("midline") == line_group("left_parasternal") == "skin"
    assert line_group("thoracic_axis") == "axis"
    assert line_group("something_new") == "other"


def test_polylines_become_consecutive_segments():
    a = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]], float)
    segs = polyline_segments([a, a[:2]])
    assert segs.shape == (3, 2, 3)
    np.testing.assert_allclose(segs[1], [[1, 0, 0], [1, 1, 0]])
    assert polyline_segments([]).shape == (0, 2, 3)


def test_the_probe_model_points_its_beam_along_z_and_its_marker_along_y():
    beam, marker = probe_segments()
    assert len(beam) == 1 and np.allclose(beam[0, 0], 0) and beam[0, 1, 2] > 0 and np.allclose(beam[0, 1, :2], 0)
    assert np.allclose(marker[0, 1, [0, 2]], 0) and marker[0, 1, 1] > 0
    sector, _ = probe_segments(sector=True)
    assert len(sector) > len(beam)
    assert np.allclose(sector[..., 0], 0), "the imaging sector lies in the probe's y-z plane"
    assert (sector[..., 2] >= 0).all(), "and in front of the face (into the patient)"


def test_the_imaging_sector_is_a_filled_fan_in_the_probe_plane():
    vertices, faces = sector_mesh()
    assert np.allclose(vertices[:, 0], 0) and (vertices[:, 2] >= 0).all()
    assert faces.min() == 0 and faces.max() == len(vertices) - 1 and (faces[:, 0] == 0).all()


def _probe(at, beam, marker=(0.0, 1.0, 0.0)) -> np.ndarray:
    z = np.asarray(beam, float) / np.linalg.norm(beam)
    y = np.asarray(marker, float) - (np.asarray(marker, float) @ z) * z
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([np.cross(y, z), y, z])
    T[:3, 3] = at
    return T


def test_probes_at_one_window_get_labels_apart_and_off_the_probes():
    """PLAX and PSAX share a site (the same position, the marker turned 90°): their labels must not sit
    on each other or on a probe, or "plax ✓" over "psax ✗" reads as one garbled label."""
    down = (0.0, 0.0, -1.0)  # a supine chest: beams point down, the skin's outside is +z
    poses = {
        "plax": _probe((0.0, 0.0, 0.0), down),
        "psax": _probe((0.0, 0.0, 0.0), down, marker=(1.0, 0.0, 0.0)),
        "a4c": _probe((0.10, -0.05, 0.0), down),
        "lung_l_ant_upper": _probe((0.10, 0.10, 0.0), down),
        "near": _probe((0.10 + 0.8 * WINDOW_RADIUS, 0.10, 0.0), down),
    }
    assert windows(poses) == [["plax", "psax"], ["a4c"], ["lung_l_ant_upper", "near"]]
    left = np.array([1.0, 0.0, 0.0])
    anchors = label_anchors(poses, across=left)
    for plane, a in anchors.items():
        T = poses[plane]
        assert (a - T[:3, 3]) @ -T[:3, 2] == pytest.approx(LABEL_LIFT), "out from the skin beyond the probe"
        assert LABEL_LIFT > PROBE_LENGTH
    gap = anchors["psax"] - anchors["plax"]
    assert np.linalg.norm(gap) >= 0.04 and abs(gap @ left) == pytest.approx(np.linalg.norm(gap)), "side by side"
    np.testing.assert_allclose(anchors["a4c"][:2], poses["a4c"][:3, 3][:2]), "a probe alone: right over it"
    labels = np.array(list(anchors.values()))
    d = np.linalg.norm(labels[:, None] - labels[None], axis=-1) + np.eye(len(labels))
    assert d.min() >= 0.04, "no two labels on each other"


def _camera(eye, look, width=1280, height=720, fov_deg=50.0) -> ScreenCamera:
    """A viser-style camera (OpenCV axes: z forward, y down) at ``eye`` looking at ``look``, +z up."""
    z = np.asarray(look, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = eye
    return ScreenCamera(T, np.deg2rad(fov_deg), width, height)


def _boxes(anchors, texts, camera):
    uv, _ = camera.project(np.array([anchors[p] for p in anchors]))
    out = {}
    for p, (u, v) in zip(anchors, uv, strict=True):
        w, h = max(3, len(texts[p])) * LABEL_CHAR_PX + 6, LABEL_FONT_PX + 6
        out[p] = (u - w / 2, v - h, u + w / 2, v)
    return out


def _overlaps(boxes) -> list[tuple[str, str]]:
    names = list(boxes)
    return [
        (a, b)
        for i, a in enumerate(names)
        for b in names[i + 1 :]
        if min(boxes[a][2], boxes[b][2]) - max(boxes[a][0], boxes[b][0]) > 0.5
        and min(boxes[a][3], boxes[b][3]) - max(boxes[a][1], boxes[b][1]) > 0.5
    ]


def test_labels_that_meet_on_a_viewers_screen_are_moved_apart_there():
    """Two labels 6 cm apart in depth along the view line land on one spot of the screen: the viewer's
    layout parts them, each moved parallel to the screen at its own depth; a label alone stays."""
    camera = _camera([0.0, -1.0, 0.5], [0.0, 0.0, 0.5])
    anchors = {"plax": np.array([0.0, 0.0, 0.5]), "psax": np.array([0.0, 0.06, 0.5]), "ssn": np.array([0.3, 0.0, 0.5])}
    texts = {"plax": "plax ?", "psax": "psax ?", "ssn": "ssn ?"}
    assert _overlaps(_boxes(anchors, texts, camera)) == [("plax", "psax")]
    shown = declutter(anchors, texts, camera)
    assert _overlaps(_boxes(shown, texts, camera)) == []
    np.testing.assert_allclose(shown["ssn"], anchors["ssn"]), "a label alone stays where it was"
    _, z0 = camera.project(np.array(list(anchors.values())))
    _, z1 = camera.project(np.array(list(shown.values())))
    np.testing.assert_allclose(z1, z0, atol=1e-9), "moved parallel to the screen"


def test_dimming_moves_a_colour_toward_white():
    assert dimmed((0, 0, 0), 0.5) == (128, 128, 128) and dimmed((255, 255, 255)) == (255, 255, 255)
    r, g, b = dimmed(palette.STATE_COLORS["approved"])
    assert min(r, g, b) > min(palette.STATE_COLORS["approved"])


def test_bone_stands_out_against_the_skin():
    """The clavicles, ribs and spine are seen through the translucent skin-coloured body: each of their
    colours differs from the body's by a luminance ratio of at least 3 (WCAG's floor for graphics)."""

    def luminance(rgb) -> float:
        c = np.asarray(rgb, float) / 255
        c = np.where(c <= 0.03928, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
        return float(c @ [0.2126, 0.7152, 0.0722])

    body = luminance(palette.BODY)
    for color in (palette.BONE, palette.CARTILAGE, palette.SPINE):
        assert (body + 0.05) / (luminance(color) + 0.05) >= 3.0, color


def _color(handle) -> tuple[int, ...]:
    """A node's colour; a line-segments node's only colour (all its points alike)."""
    if hasattr(handle, "colors"):
        colors = np.unique(np.asarray(handle.colors).reshape(-1, 3), axis=0)
        assert len(colors) == 1, "one colour per line node"
        return tuple(int(c) for c in colors[0])
    return tuple(int(c) for c in handle.color)


@pytest.mark.slow
def test_a_capture_alone_shows_points_cameras_and_priors(viser_server, registration):
    _, capture = registration
    scene = SessionScene(viser_server.scene)
    scene.show_capture(capture)
    nodes = scene.nodes()
    assert nodes["/capture/pointcloud/points"] == "pointcloud"
    assert {f"/capture/cameras/{v.id}" for v in capture.views} <= set(nodes)
    assert {f"/capture/priors/{p.view}" for p in capture.priors} <= set(nodes)
    assert not any(n.startswith(("/body/", "/targets/")) for n in nodes)
    pts = scene.handle("/capture/pointcloud/points")
    np.testing.assert_array_equal(pts.colors, capture.pointcloud.colors), "before segmentation: the sensor's colours"
    cam = capture.views[0]
    frustum = scene.handle(f"/capture/cameras/{cam.id}")
    np.testing.assert_allclose(frustum.position, cam.T_world_camera[:3, 3], atol=1e-6)
    assert frustum.aspect == pytest.approx(cam.width / cam.height)
    assert frustum.fov == pytest.approx(2 * np.arctan2(cam.height / 2, cam.K[1, 1]))
    assert scene.layer_visible("priors") is False and scene.handle("/capture/priors").visible is False
    assert scene.layer_visible("pointcloud") is True, "before a registration the points are all there is to see"


@pytest.mark.slow
def test_a_registration_shows_body_skeleton_landmarks_and_one_probe_per_target(viser_server, registration):
    result, capture = registration
    scene = SessionScene(viser_server.scene)
    scene.show_capture(capture)
    scene.show_registration(result)
    nodes = scene.nodes()
    for n in (
        "/body/mesh",
        "/skeleton/sternum",
        "/skeleton/ribs",
        "/skeleton/cartilage",
        "/skeleton/clavicles",
        "/skeleton/spine",
        "/landmarks/points",
        "/skin_lines/lines",
    ):
        assert n in nodes, n
    mesh = scene.handle("/body/mesh")
    assert len(mesh.vertices) == len(result.body.vertices) and 0 < mesh.opacity < 1, "semi-transparent fitted body"
    ribs = [v for k, v in result.skeleton.lines.items() if k.startswith("rib_")]
    assert len(ribs) == 24
    assert len(scene.handle("/skeleton/ribs").points) == sum(len(r) - 1 for r in ribs)
    for lm in LABELLED_LANDMARKS:
        label = scene.handle(f"/landmarks/labels/{lm}")
        np.testing.assert_allclose(label.position, result.skeleton.landmarks[lm], atol=1e-6)
    assert {p for p in scene.targets} == {t.plane for t in result.targets}
    for t in result.targets:
        frame = scene.handle(f"/targets/{t.plane}")
        np.testing.assert_allclose(frame.position, t.position, atol=1e-6)
        q = np.asarray(frame.wxyz)
        assert abs(q @ matrix_to_wxyz(t.T_world_probe[:3, :3])) == pytest.approx(1.0, abs=1e-6)
        assert _color(scene.handle(f"/targets/{t.plane}/transducer")) == palette.STATE_COLORS["proposed"]
        for part in ("beam", "marker", "marker_tip", "label", "badge", "leader"):
            assert f"/targets/{t.plane}/{part}" in nodes
    # Every label is apart from every other, and out over the skin beyond its probe.
    labels = []
    for t in result.targets:
        at = np.asarray(scene.handle(f"/targets/{t.plane}/label").position, float)
        labels.append(t.T_world_probe[:3, :3] @ at + t.T_world_probe[:3, 3])
        assert -at[2] > PROBE_LENGTH, f"{t.plane}: the label lies beyond the probe's back end"
        label = scene.handle(f"/targets/{t.plane}/label")
        assert label.depth_test and label.font_screen_scale >= 1.3, "hidden behind the body, and legible"
    labels = np.array(labels)
    gaps = np.linalg.norm(labels[:, None] - labels[None], axis=-1) + np.eye(len(labels))
    assert gaps.min() >= LABEL_SPREAD - 1e-3, f"two labels {gaps.min() * 100:.1f} cm apart"
    # Seen from the first view, no two labels overlap on the viewer's screen once it has laid them out.
    view = scene.camera_pose()
    camera = _camera(view.position, view.look_at)
    scene.set_camera(camera)
    shown = {t.plane: scene.label_position(t.plane) for t in result.targets}
    texts = {t.plane: scene.handle(f"/targets/{t.plane}/label").text for t in result.targets}
    assert _overlaps(_boxes(shown, texts, camera)) == []
    for t in result.targets:  # the drawn label is where the layout put it
        at = np.asarray(scene.handle(f"/targets/{t.plane}/label").position, float)
        np.testing.assert_allclose(t.T_world_probe[:3, :3] @ at + t.T_world_probe[:3, 3], shown[t.plane], atol=1e-6)
    # Points: the labelled ones in part colours, the others (bed, room) apart and hidden by default.
    labels = result.point_labels
    body_pts = scene.handle("/capture/pointcloud/points")
    bg = scene.handle("/capture/background/points")
    assert len(body_pts.points) == int((labels >= 0).sum()) and len(bg.points) == int((labels < 0).sum())
    np.testing.assert_array_equal(body_pts.colors, palette.part_colors(labels[labels >= 0]))
    np.testing.assert_allclose(body_pts.points, capture.pointcloud.points[labels >= 0], atol=1e-6)
    assert scene.layer_visible("background") is False
    scene.set_point_colors("rgb")
    np.testing.assert_array_equal(
        scene.handle("/capture/pointcloud/points").colors, capture.pointcloud.colors[labels >= 0]
    )


@pytest.mark.slow
def test_target_states_colour_and_place_the_probes(viser_server, registration):
    result, _ = registration
    scene = SessionScene(viser_server.scene)
    scene.show_registration(result)
    a, b, c, *rest = result.targets
    moved = a.T_world_probe.copy()
    moved[:3, 3] += 0.01 * moved[:3, 0]
    scene.set_targets(
        [
            TargetState(a.plane, "approved", a.T_world_probe, approved_pose=moved, adjusted=True),
            TargetState(b.plane, "rejected", b.T_world_probe),
            TargetState(c.plane, "proposed", c.T_world_probe),
        ]
    )
    assert _color(scene.handle(f"/targets/{a.plane}/transducer")) == palette.STATE_COLORS["approved"]
    assert _color(scene.handle(f"/targets/{b.plane}/transducer")) == palette.STATE_COLORS["rejected"]
    assert _color(scene.handle(f"/targets/{c.plane}/transducer")) == palette.STATE_COLORS["proposed"]
    np.testing.assert_allclose(scene.handle(f"/targets/{a.plane}").position, moved[:3, 3]), "drawn at the approved pose"
    assert "adjusted" in scene.handle(f"/targets/{a.plane}/label").text
    assert not any(n.startswith(f"/targets/{t.plane}") for t in rest for n in scene.nodes()), "unlisted planes go"
    for t, state in ((a, "approved"), (b, "rejected"), (c, "proposed")):
        assert _color(scene.handle(f"/targets/{t.plane}/beam")) == palette.STATE_COLORS[state], "beam in its state"
        assert _color(scene.handle(f"/targets/{t.plane}/badge")) == palette.STATE_COLORS[state]
        assert scene.handle(f"/targets/{t.plane}/label").text.startswith(f"{t.plane} {STATE_MARKS[state]}")
    assert "/targets/" + c.plane + "/sector" not in scene.nodes(), "no sector before a selection"
    scene.select(c.plane)
    assert scene.handle(f"/targets/{c.plane}/label").text.startswith("▶")
    assert len(scene.handle(f"/targets/{c.plane}/beam").points) > len(scene.handle(f"/targets/{b.plane}/beam").points)
    assert {n for n in scene.nodes() if n.endswith("/sector")} == {f"/targets/{c.plane}/sector"}
    assert _color(scene.handle(f"/targets/{c.plane}/transducer")) == palette.STATE_COLORS["proposed"], "in focus"
    assert _color(scene.handle(f"/targets/{a.plane}/transducer")) == dimmed(palette.STATE_COLORS["approved"])
    assert scene.handle(f"/targets/{a.plane}/transducer").opacity < 1, "the others dimmed"
    scene.select(b.plane)
    assert not scene.handle(f"/targets/{c.plane}/label").text.startswith("▶")
    assert f"/targets/{c.plane}/sector" not in scene.nodes()
    scene.select(None)
    assert _color(scene.handle(f"/targets/{a.plane}/transducer")) == palette.STATE_COLORS["approved"], "none dimmed"


@pytest.mark.slow
def test_layers_toggle_and_the_camera_looks_at_the_chest(viser_server, registration):
    result, _ = registration
    scene = SessionScene(viser_server.scene)
    scene.show_registration(result)
    for layer, (root, default) in LAYERS.items():
        assert scene.handle(root).visible is default
        scene.set_layer_visible(layer, not default)
        assert scene.handle(root).visible is (not default) and scene.layer_visible(layer) is (not default)
    with pytest.raises(KeyError, match="layers"):
        scene.set_layer_visible("nonsense", True)
    pose = scene.camera_pose()
    sk = result.skeleton
    assert np.linalg.norm(pose.look_at - sk.landmarks["thorax_centre"]) < 0.1
    assert pose.position[2] > pose.look_at[2] + 0.3, "from above"
    assert 0.5 < np.linalg.norm(pose.position - pose.look_at) < 1.5
    for t in result.targets:
        close = scene.target_camera_pose(t.plane)
        T = t.T_world_probe
        view = close.look_at - close.position
        view /= np.linalg.norm(view)
        assert abs(view @ T[:3, 0]) > np.cos(np.deg2rad(30)), f"{t.plane}: the imaging sector seen face-on"
        assert np.linalg.norm(close.look_at - t.position) < 0.06, "at the sector, just under the probe"
        assert (close.position - t.position) @ T[:3, 2] < 0, "from outside the patient"
        centre = result.body.vertices.mean(axis=0)
        assert np.linalg.norm(close.position - centre) > np.linalg.norm(close.look_at - centre), "not through the body"
