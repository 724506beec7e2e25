"""The simulator's postures, supports and harder scenes: one-sided views, a tripod, clutter, a patient off the bed."""

import json
import math
from dataclasses import fields, replace

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from pipeline.body import JOINT_NAMES, PART_INDEX
from pipeline.capture import PointCloud, load_capture, read_ground_truth
from pipeline.postures import FAMILIES, POSTURES, SUPPORTS, classify_posture
from pipeline.synthetic.generate import preset, simulate_patient, synthesize, write_case
from pipeline.synthetic.headset import view_direction
from pipeline.synthetic.postures import POSTURE_SPECS
from pipeline.synthetic.scene import CLUTTER_ITEMS, OBJECT_INDEX, PILLOW, SHEET, UPHOLSTERY, SceneConfig

UP = np.array([0.0, 0.0, 1.0])
HAS_SENSOR_FIELDS = {"sensor_origins", "sensor_index"} <= {f.name for f in fields(PointCloud)}


def _config(posture="supine", seed=7, **trajectory):
    config = preset("small", posture=posture, seed=seed, with_priors=False)
    return replace(config, trajectory=replace(config.trajectory, **trajectory)) if trajectory else config


def _joints(body):
    return dict(zip(JOINT_NAMES, body.joints))


def _support_gap(scene, faces, points, up=UP):
    """(N,) height of each point along ``up`` above the highest of ``faces`` below it (nan where none is)."""
    R = np.linalg.qr(np.column_stack([up, [0.3, 0.5, 0.1], [0.1, 0.2, 0.9]]))[0]
    R = np.column_stack([R[:, 1], R[:, 2], R[:, 0] * np.sign(R[:, 0] @ up)])  # third axis = up
    support = scene.submesh(faces)
    support = trimesh.Trimesh(support.vertices @ R, support.faces, process=False)
    local = points @ R
    origins = np.column_stack([local[:, :2], np.full(len(points), 10.0)])
    loc, ray, _ = support.ray.intersects_location(origins, np.tile(-UP, (len(points), 1)), multiple_hits=True)
    top = np.full(len(points), -np.inf)
    np.maximum.at(top, ray, loc[:, 2])
    return np.where(np.isfinite(top), local[:, 2] - top, np.nan)


def _surface_distance(mesh, points, spacing=0.004):
    """(N,) distance from each point to ``mesh`` (to within ``spacing``: a dense sample of its surface)."""
    count = int(np.clip(mesh.area / spacing**2, 1000, 400_000))
    samples, _ = trimesh.sample.sample_surface(mesh, count, seed=0)
    return cKDTree(samples).query(points)[0]


def _inside_bed_footprint(scene, xy, margin=0.0):
    (x0, y0), (x1, y1) = scene.support["bed"]["footprint_xy"]
    return (xy[:, 0] > x0 - margin) & (xy[:, 0] < x1 + margin) & (xy[:, 1] > y0 - margin) & (xy[:, 1] < y1 + margin)


@pytest.fixture(scope="module", params=POSTURES)
def patient(request):
    config = _config(request.param, seed=5)
    _, scene = simulate_patient(config, np.random.default_rng(config.seed))
    return request.param, scene


def test_every_posture_has_a_spec_from_its_family():
    assert set(POSTURE_SPECS) == set(POSTURES)
    for name, spec in POSTURE_SPECS.items():
        assert spec.support == SUPPORTS[name]
        assert np.allclose(spec.R_support_body, FAMILIES[name].R_support_body)


def test_each_posture_gives_a_body_in_that_posture(patient):
    posture, scene = patient
    assert classify_posture(_joints(scene.body), UP) == posture
    assert scene.support["type"] == SUPPORTS[posture]


def test_each_posture_rests_on_its_support_without_penetrating_it(patient):
    posture, scene = patient
    v = scene.body.vertices
    # Height fields of 12 mm cells: the body may dip a few mm between two grid points.
    for box in scene.boxes:  # chair frame, backrest, armrests
        assert not box.contains(v, margin=-0.002).any(), f"the body enters the {box.object}"
    support = SUPPORTS[posture]
    if support == "bed":
        bed = scene.support["bed"]
        sheet, pillow = (
            scene.object_mask("bed") & (scene.material == SHEET),
            scene.object_mask("bed") & (scene.material == PILLOW),
        )
        if posture == "semi_recumbent":  # each section along its own normal
            c = scene.mesh.triangles_center
            flat = sheet & (c[:, 0] < bed["hinge"][0] + 0.15) & (c[:, 2] <= bed["mattress_top"] + 1e-6)
            sections = [(flat, UP), ((sheet & ~flat) | pillow, np.array(bed["back_section_normal"]))]
        else:
            sections = [(sheet | pillow, UP)]
        for faces, up in sections:
            gap = _support_gap(scene, faces, v, up)
            assert np.nanmin(gap) > -0.008, f"the body sinks {-np.nanmin(gap) * 1000:.1f} mm into the bed"
            assert np.nanmin(gap) < 0.01, "it does rest on the bed"
        assert v[:, 2].min() > bed["mattress_top"] - 0.03
    elif support == "chair":
        seat = scene.object_mask("seat") & (scene.material == UPHOLSTERY)
        sit = np.isin(scene.body.part_labels, [PART_INDEX[p] for p in ("lower_torso", "left_thigh", "right_thigh")])
        gap = _support_gap(scene, seat, v[sit])
        assert -0.005 < np.nanmin(gap) < 0.01, "sitting on the seat, not in it"
        assert 0.0 <= v[:, 2].min() < 0.005, "feet on the floor"
        # Leaning on the backrest: the body's back lies on its front face, never behind it.
        p, n = np.array(scene.support["backrest_point"]), np.array(scene.support["backrest_normal"])
        behind = (v - p) @ n
        band = (v[:, 2] > scene.support["seat_top"]) & (v[:, 2] < scene.support["backrest_top"])
        assert behind[band].min() > -0.002 and behind[band].min() < 0.01
    else:
        assert 0.0 <= v[:, 2].min() < 0.005, "standing on the floor"
        others = scene.submesh(~scene.object_mask("patient", "floor"))
        assert _surface_distance(others, v).min() > 0.02, "touching nothing but the floor"
    if support != "bed":
        assert not _inside_bed_footprint(scene, v[:, :2]).any(), "beside the bed, not on it"


def test_semi_recumbent_raises_the_back_section_under_the_back():
    config = replace(_config("semi_recumbent", seed=2), scene=SceneConfig(trunk_elevation_deg=(30.0, 60.0)))
    _, scene = simulate_patient(config, np.random.default_rng(config.seed))
    bed = scene.support["bed"]
    trunk, angle = bed["trunk_elevation_deg"], bed["head_of_bed_deg"]
    assert 30.0 <= trunk <= 60.0 and trunk < angle < trunk + 15.0, "the back leans back from the hip-thorax line"
    d = scene.body.joint("thorax") - scene.body.joint("pelvis")
    assert abs(math.degrees(math.asin(d[2] / np.linalg.norm(d))) - trunk) < 1.0
    sheet = scene.object_mask("bed") & (scene.material == SHEET)
    tri = scene.mesh.triangles[sheet]
    normals = scene.mesh.face_normals[sheet]
    hinge, n = np.array(bed["hinge"]), np.array(bed["back_section_normal"])
    raised = (tri.mean(axis=1)[:, 0] > hinge[0] + 0.1) & (np.abs(normals @ n) > 0.99)
    assert raised.sum() > 500, "the back section's top is a surface tilted to the head-of-bed angle"
    assert tri[raised][..., 2].max() > bed["mattress_top"] + 0.5 * bed["back_section_length"] * math.sin(
        math.radians(angle)
    )
    # The back rests on it at the buttocks and at the upper back (sunk 15 mm into the mattress).
    for part in ("upper_torso", "lower_torso"):
        depth = ((scene.body.vertices[scene.body.part_mask(part)] - hinge) @ n).min()
        assert abs(depth + 0.015) < 0.005, f"{part}: {depth * 1000:.0f} mm from the back section's surface"


@pytest.fixture(scope="module")
def one_sided():
    return synthesize(_config("supine", mode="one-sided"))


def _azimuths(case, direction):
    c = case.scene.torso_center
    base = math.atan2(direction[1], direction[0])
    return np.degrees(
        [
            (math.atan2(T[1, 3] - c[1], T[0, 3] - c[0]) - base + math.pi) % (2 * math.pi) - math.pi
            for T in case.true_poses
        ]
    )


def _body_points_facing(case, direction):
    """Per capture point on the body: the true skin normal there (nearest vertex), dotted with the
    horizontal ``direction``."""
    body = case.scene.body.trimesh()
    pts = case.capture.pointcloud.points[case.point_labels >= 0].astype(np.float64)
    _, nearest = cKDTree(body.vertices).query(pts)
    d = np.array([direction[0], direction[1], 0.0])
    return body.vertex_normals[nearest] @ (d / np.linalg.norm(d))


def test_one_sided_views_see_one_side_only(one_sided):
    case = one_sided
    R = case.scene.body_params.R_world_body()[0].double().numpy()
    direction = view_direction(R, True, "front")
    arc = case.config.trajectory.one_sided_arc_deg
    assert arc <= 120.0
    assert np.all(np.abs(_azimuths(case, direction)) <= arc / 2 + 10.0), "every camera within the arc"
    facing = _body_points_facing(case, direction)
    assert len(facing) > 1000
    assert np.mean(facing < -0.7) < 0.015, "nothing of the far flank (a few noisy points at the silhouette aside)"
    assert np.mean(facing > 0.7) > 0.05, "the near flank is seen"


def test_views_from_the_back_see_the_other_side():
    case = synthesize(_config("left_lateral", side="back", mode="one-sided"))
    R = case.scene.body_params.R_world_body()[0].double().numpy()
    front = view_direction(R, True, "front")
    assert np.all(np.abs(np.abs(_azimuths(case, front)) - 180.0) <= case.config.trajectory.one_sided_arc_deg / 2 + 10.0)
    facing = _body_points_facing(case, front)
    assert np.mean(facing > 0.7) < 0.015, "the chest (facing the front side) is not seen from behind"
    assert np.mean(facing < -0.7) > 0.05, "the back is"
    assert classify_posture(_joints(case.scene.body), UP) == "left_lateral"


def test_a_tripod_capture_comes_from_one_distant_viewpoint():
    case = synthesize(_config("supine", mode="tripod"))
    tr = case.config.trajectory
    assert len(case.capture.views) == 1 and len(case.true_poses) == 1
    eye = case.true_poses[0][:3, 3]
    c = case.scene.torso_center
    assert tr.tripod_distance[0] - 0.01 <= np.linalg.norm((eye - c)[:2]) <= tr.tripod_distance[1] + 0.01
    assert tr.tripod_height[0] <= eye[2] <= tr.tripod_height[1]
    assert len(case.true_sensor_origins) == tr.tripod_frames
    assert np.ptp(case.true_sensor_origins, axis=0).max() < 1e-9, "every frame from the same pose"
    assert (case.point_labels >= 0).sum() > 300, "the patient is in the depth cloud"
    assert case.config.depth_sensor.max_range >= 4.0


@pytest.fixture(scope="module")
def cluttered():
    return synthesize(replace(_config("supine", seed=4), scene=SceneConfig(clutter=CLUTTER_ITEMS)))


def test_clutter_is_in_the_cloud_near_the_patient_and_off_its_body(cluttered):
    case = cluttered
    assert {i["item"] for i in case.scene.items} == set(CLUTTER_ITEMS)
    pts = case.capture.pointcloud.points.astype(np.float64)
    body = case.scene.body.trimesh()
    centre = case.scene.torso_center
    for item in ("table", "chair", "monitor", "person", "blanket"):
        on = case.point_objects == OBJECT_INDEX[item]
        assert on.sum() > 50, f"the {item} is in the depth cloud"
        assert np.all(case.point_labels[on] == -1), f"the {item} is not labelled as the patient"
        near = np.linalg.norm((pts[on] - centre)[:, :2], axis=1)
        assert np.median(near) < 1.6, f"the {item} stands near the patient"
        if item != "blanket":
            assert np.mean(_surface_distance(body, pts[on]) > 0.01) > 0.99, f"the {item}'s points are off the true body"
    # Nothing of the furniture or the bystander enters the patient.
    v = case.scene.body.vertices
    for box in case.scene.boxes:
        assert not box.contains(v, margin=0.01).any(), box.object
    person = case.scene.submesh(case.scene.object_mask("person"))
    assert _surface_distance(person, v).min() > 0.03, "the bystander does not touch the patient"
    # The blanket hides the lower legs.
    legs = np.isin(case.point_labels, [PART_INDEX[p] for p in ("left_calf", "right_calf", "left_foot", "right_foot")])
    assert legs.sum() < 0.01 * (case.point_labels >= 0).sum()


@pytest.fixture(scope="module")
def seated():
    return synthesize(replace(_config("seated", seed=3), scene=SceneConfig(clutter=("person", "table"))))


def test_a_seated_patient_is_seen_off_the_bed(seated):
    case = seated
    assert classify_posture(_joints(case.scene.body), UP) == "seated"
    pts = case.capture.pointcloud.points.astype(np.float64)
    on_body = case.point_labels >= 0
    assert on_body.sum() > 500
    assert not _inside_bed_footprint(case.scene, pts[on_body][:, :2], margin=-0.05).any(), (
        "the patient's points are off the bed"
    )
    assert (case.point_objects == OBJECT_INDEX["seat"]).sum() > 50, "the chair is seen"
    bed = case.point_objects == OBJECT_INDEX["bed"]
    assert bed.sum() > 200 and np.all(case.point_labels[bed] == -1), "the empty bed is seen, and is not the patient"
    assert case.scene.support["bed"]["occupied"] is False


def test_a_standing_patient_may_have_no_bed_in_the_room():
    config = replace(_config("standing", seed=1), scene=SceneConfig(bed=False))
    _, scene = simulate_patient(config, np.random.default_rng(config.seed))
    assert not scene.object_mask("bed").any() and scene.support == {
        "type": "floor",
        "floor_z": 0.0,
        "bed": {"present": False},
    }
    assert classify_posture(_joints(scene.body), UP) == "standing"


def _consistent(scene, origins, points, tol):
    """Whether each point's ray from its origin reaches it before meeting any other surface (within ``tol``)."""
    d = points - origins
    dist = np.linalg.norm(d, axis=1)
    d /= dist[:, None]
    loc, ray, _ = scene.mesh.ray.intersects_location(origins, d, multiple_hits=False)
    first = np.full(len(points), np.inf)
    first[ray] = np.linalg.norm(loc - origins[ray], axis=1)
    return first >= dist - tol


@pytest.mark.skipif(not HAS_SENSOR_FIELDS, reason="the capture format has no sensor origins yet")
def test_sensor_origins_are_consistent_with_the_points(small_case):
    cloud = small_case.capture.pointcloud
    assert cloud.sensor_origins.shape == (len(small_case.true_poses), 3)
    assert cloud.sensor_index.shape == (len(cloud),) and cloud.sensor_index.min() >= 0
    assert cloud.sensor_index.max() == len(cloud.sensor_origins) - 1
    assert np.linalg.norm(cloud.sensor_origins - small_case.true_sensor_origins, axis=1).max() < 0.03, "reported ≈ true"
    sub = slice(None, None, 5)
    pts = cloud.points[sub].astype(np.float64)
    origins = cloud.sensor_origins[cloud.sensor_index[sub]].astype(np.float64)
    cfg = small_case.config.depth
    rng = np.linalg.norm(pts - origins, axis=1)
    tol = 4 * (cfg.noise_base + cfg.noise_quadratic * rng**2) + 0.015  # noise, voxel, drift
    ok = _consistent(small_case.scene, origins, pts, tol)
    assert ok.mean() > 0.97, f"{(1 - ok.mean()) * 100:.1f}% of the points are hidden from their own sensor"
    # The check has teeth: seen from under the bed, most points are hidden.
    wrong = np.tile([0.0, 0.0, 0.2], (len(pts), 1))
    assert _consistent(small_case.scene, wrong, pts, tol).mean() < 0.5


def test_scene_options_reach_the_ground_truth_and_metadata(seated, tmp_path):
    path = write_case(seated, tmp_path / "cap.zip")
    cap = load_capture(path)
    assert cap.is_simulation and cap.posture_hint == "seated"
    sim = cap.metadata["simulation"]
    assert (
        "SIMULATION" in sim["notice"] and sim["support"] == "chair" and sim["scene"]["clutter"] == ["person", "table"]
    )
    subject = json.loads(read_ground_truth(path, "subject.json"))
    assert subject["posture"] == "seated" and subject["support"]["type"] == "chair"
    assert subject["scene"]["views"] == "headset" and {i["item"] for i in subject["scene"]["items"]} == {
        "person",
        "table",
    }
    assert subject["config"]["scene"]["clutter"] == ["person", "table"]
    assert len(subject["true_sensor_origins"]) == len(seated.true_poses)
    if HAS_SENSOR_FIELDS:
        assert np.array_equal(cap.pointcloud.sensor_index, seated.sensor_index)
    for v in cap.views:
        corner = v.image[:40, :150].astype(int)
        assert ((corner[..., 0] > 200) & (corner[..., 1] > 150) & (corner[..., 2] < 80)).sum() > 50, (
            "SIMULATION burnt in"
        )
