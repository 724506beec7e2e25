import json

import numpy as np
import trimesh

from pipeline.anatomy import ThoracicSkeleton
from pipeline.capture import load_capture, read_ground_truth
from pipeline.geometry import invert_transform, transform_points
from pipeline.guidance import planes_for, targets_from_json
from pipeline.synthetic.generate import preset, synthesize, write_case
from pipeline.synthetic.render import cast
from pipeline.synthetic.scene import PILLOW, SHEET, SKIN


def test_same_seed_same_capture():
    a = synthesize(preset("small", seed=11))
    b = synthesize(preset("small", seed=11))
    c = synthesize(preset("small", seed=12))
    assert all(np.array_equal(x.image, y.image) for x, y in zip(a.capture.views, b.capture.views))
    assert np.array_equal(a.capture.pointcloud.points, b.capture.pointcloud.points)
    assert all(np.array_equal(x.vertices, y.vertices) for x, y in zip(a.capture.priors, b.capture.priors))
    assert not np.array_equal(a.capture.pointcloud.points, c.capture.pointcloud.points)


def test_capture_is_labelled_as_simulation_and_round_trips(small_case, tmp_path):
    path = write_case(small_case, tmp_path / "cap.zip")
    cap = load_capture(path)
    assert cap.is_simulation and "SIMULATION" in cap.metadata["simulation"]["notice"]
    assert all("simulation" in p.source for p in cap.priors)
    assert len(cap.views) == 8 and len(cap.priors) == 8
    assert cap.posture_hint == small_case.config.posture
    subject = json.loads(read_ground_truth(path, "subject.json"))
    assert subject["posture"] == small_case.config.posture and "SIMULATION" in subject["notice"]
    ply = read_ground_truth(path, "mesh.ply")
    assert b"comment SIMULATION" in ply.split(b"end_header")[0]
    mesh = trimesh.load(trimesh.util.wrap_as_stream(ply), file_type="ply")
    assert np.allclose(mesh.vertices, small_case.scene.body.vertices, atol=1e-5)


def test_ground_truth_landmarks_and_targets_follow_the_true_body(small_case, tmp_path):
    """gt/landmarks.json and gt/targets.json hold the rules applied to the true body, in the result formats."""
    path = write_case(small_case, tmp_path / "cap")
    skeleton = ThoracicSkeleton.from_json(json.loads(read_ground_truth(path, "landmarks.json")))
    targets = targets_from_json(json.loads(read_ground_truth(path, "targets.json")))
    true_skeleton, true_targets = small_case.ground_truth_guidance()
    assert skeleton.landmarks.keys() == true_skeleton.landmarks.keys()
    for name, point in true_skeleton.landmarks.items():
        assert np.allclose(skeleton.landmarks[name], point, atol=1e-9), name
    assert [t.plane for t in targets] == [t.plane for t in true_targets]
    assert {t.plane for t in targets} == set(planes_for(small_case.config.posture, "all"))
    skin = small_case.scene.body.trimesh()
    for t, true in zip(targets, true_targets):
        assert np.allclose(t.T_world_probe, true.T_world_probe, atol=1e-9), t.plane
        _, dist, _ = trimesh.proximity.closest_point(skin, t.position[None])
        assert dist[0] < 0.01, f"{t.plane} is {dist[0] * 1000:.1f} mm from the true skin"


def test_points_lie_on_the_surfaces_within_the_noise_model(small_case):
    pts = small_case.capture.pointcloud.points.astype(np.float64)
    _, dist, _ = trimesh.proximity.closest_point(small_case.scene.mesh, pts[::7])
    cfg = small_case.config.depth
    # Worst case at the sensor's maximum range, plus accumulated drift over 8 frames.
    sigma_max = cfg.noise_base + cfg.noise_quadratic * cfg.max_range**2
    drift = 8 * (cfg.drift_translation + np.radians(cfg.drift_rotation_deg) * cfg.max_range)
    assert np.mean(dist < 3 * sigma_max + drift) > 0.95, "all but flying pixels lie on a surface"
    on_body = small_case.point_labels[::7] >= 0
    body = small_case.scene.body.trimesh()
    _, dbody, _ = trimesh.proximity.closest_point(body, pts[::7][on_body])
    assert np.median(dbody) < 0.01 and on_body.sum() > 500


def test_the_body_rests_on_the_mattress_without_sinking_through(small_case):
    scene = small_case.scene
    support = scene.mesh.submesh([np.isin(scene.material, [SHEET, PILLOW])], append=True)
    v = scene.body.vertices
    origins = np.column_stack([v[:, :2], np.full(len(v), 3.0)])
    loc, ray, _ = support.ray.intersects_location(origins, np.tile([0, 0, -1.0], (len(v), 1)), multiple_hits=True)
    top = np.full(len(v), -np.inf)
    np.maximum.at(top, ray, loc[:, 2])  # highest support surface under each vertex
    under = np.isfinite(top)
    penetration = top[under] - v[under, 2]
    assert penetration.max() < 0.005, f"body sinks {penetration.max() * 1000:.1f} mm into the bed"
    lowest = v[:, 2].min()
    assert lowest < scene.mesh.vertices[scene.mesh.faces[scene.material == SHEET]].max() + 0.01, "it does rest on it"


def test_every_camera_sees_the_torso_and_the_person(small_case):
    scene = small_case.scene
    torso_faces = np.isin(scene.face_part, [2, 3])
    cam = small_case.config.rgb
    for T in small_case.true_poses:
        hits = cast(scene, cam.K, T, cam.width, cam.height)
        face = hits.face[hits.hit]
        assert np.mean(scene.face_part[face] >= 0) > 0.08, "a good share of the image is the patient"
        assert np.sum(torso_faces[face]) > 0.02 * cam.width * cam.height, "the torso is in view"
    for T in small_case.true_poses:
        c = transform_points(invert_transform(T), scene.torso_center[None])[0]
        assert c[2] > 0.5, "the torso is in front of the camera"
        u, v = (cam.K @ (c / c[2]))[:2]
        assert 0 <= u < cam.width and 0 <= v < cam.height


def test_cameras_stand_at_eye_height_around_the_bed(small_case):
    tr = small_case.config.trajectory
    for T in small_case.true_poses:
        assert tr.eye_height[0] <= T[2, 3] <= tr.eye_height[1]
        assert T[:3, 2][2] < -0.2, "looking down at the bed"


def test_prior_depth_bias_matches_the_configuration():
    """Measured from the meshes: each prior's pelvis, back in W, is displaced along the optical axis by the bias."""
    offsets = []
    for seed in range(4):
        case = synthesize(preset("small", seed=100 + seed))
        gt_pelvis = case.scene.body_params.translation[0].double().numpy()
        for prior, T in zip(case.capture.priors, case.true_poses):
            pelvis_w = transform_points(T, prior.joints[prior.joint_names.index("pelvis")][None].astype(float))[0]
            offsets.append((pelvis_w - gt_pelvis) @ T[:3, 2])
    offsets = np.array(offsets)
    hmr = preset("small").hmr
    n = len(offsets)
    assert abs(offsets.mean() - hmr.depth_bias_mean) < 3 * hmr.depth_bias_sd / np.sqrt(n) + 0.002
    assert 0.6 * hmr.depth_bias_sd < offsets.std() < 1.5 * hmr.depth_bias_sd


def _chromaticity(rgb: np.ndarray) -> np.ndarray:
    rgb = rgb.astype(np.float64)
    return rgb / np.maximum(rgb.sum(-1, keepdims=True), 1.0)


def test_images_show_a_patient_on_a_bed(small_case):
    """Where a view's rays hit skin the image is skin-coloured, distinct from the sheet around it."""
    scene = small_case.scene
    skin_tone = _chromaticity(np.array(scene.skin_tone))
    for v, T in zip(small_case.capture.views, small_case.true_poses):
        assert v.image.shape == (240, 320, 3)
        hits = cast(scene, v.K, T, v.width, v.height)
        material = np.where(hits.hit, scene.material[np.maximum(hits.face, 0)], -1)
        material[:40, :150] = -1  # the SIMULATION label
        chroma = _chromaticity(v.image)
        skin, sheet = chroma[material == SKIN], chroma[material == SHEET]
        assert len(skin) > 0.05 * v.width * v.height and len(sheet) > 0.05 * v.width * v.height
        sheet_tone = sheet.mean(0)
        closer_to_skin = np.linalg.norm(skin - skin_tone, axis=1) < np.linalg.norm(skin - sheet_tone, axis=1)
        assert closer_to_skin.mean() > 0.95, f"view {v.id}: the body is not drawn in skin colour"


def test_every_image_is_labelled_simulation(small_case):
    for v in small_case.capture.views:
        corner = v.image[:40, :150].astype(int)
        yellow = (corner[..., 0] > 200) & (corner[..., 1] > 150) & (corner[..., 2] < 80)
        assert yellow.sum() > 50, f"view {v.id} lacks the burnt-in SIMULATION label"
