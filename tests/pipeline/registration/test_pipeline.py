import dataclasses
import json

import numpy as np
import pytest

from pipeline.capture import PointCloud
from pipeline.registration import RegistrationConfig, RegistrationError, load_result, register
from pipeline.registration.evaluation import torso_surface_distance
from pipeline.synthetic.scene import OBJECT_INDEX


@pytest.mark.parametrize("posture", ["supine", "left_lateral"])
def test_fit_improves_a_lot_on_its_initialisation(body_registrations, posture):
    case, reg = body_registrations[posture]
    gt = case.scene.body
    # The cloud fit starts from the fused prior: the body fitted to the ICP-corrected priors.
    before = torso_surface_distance(reg.prior_fit.body, gt)
    after = torso_surface_distance(reg.body, gt)
    assert after < 0.6 * before, f"{after * 1000:.1f} mm after vs {before * 1000:.1f} mm before"
    assert after < 0.012


def test_ablation_ordering_full_icp_only_rgb_only(supine_case, supine_result):
    gt = supine_case.scene.body
    errors = {"full": torso_surface_distance(supine_result.body, gt)}
    for mode in ("icp_only", "rgb_only"):
        errors[mode] = torso_surface_distance(register(supine_case.capture, RegistrationConfig(mode=mode)).body, gt)
    assert errors["full"] < errors["icp_only"] < errors["rgb_only"], errors
    assert errors["rgb_only"] > 0.02, "the simulated priors alone are centimetres off, as the paper's RGB-only row"


def test_result_has_targets_skeleton_and_timings(supine_result):
    r = supine_result
    assert r.posture == "supine" and r.body_model == "anny" and r.simulation
    assert {"priors", "icp", "segmentation", "prior_fit", "fitting", "anatomy", "guidance"} <= set(r.timings)
    assert len(r.icp) == 8 and all(abs(v.outcome.delta) < 0.25 and v.used for v in r.icp.values())
    assert {t.plane for t in r.targets} >= {"plax", "psax", "a4c", "sc4c", "ssn"}
    assert all(t.on_surface for t in r.targets if t.plane in ("plax", "psax", "sc4c", "ssn"))


def test_result_round_trips_on_disk(supine_result, tmp_path):
    path = supine_result.save(tmp_path / "res")
    back = load_result(path)
    assert back.posture == supine_result.posture and back.body_model == "anny"
    assert np.allclose(back.body.vertices, supine_result.body.vertices, atol=1e-6)
    assert np.array_equal(back.point_labels, supine_result.point_labels)
    assert [t.plane for t in back.targets] == [t.plane for t in supine_result.targets]
    for a, b in zip(back.targets, supine_result.targets):
        assert np.allclose(a.T_world_probe, b.T_world_probe)
    assert set(back.skeleton.landmarks) == set(supine_result.skeleton.landmarks)
    assert back.params.shape.shape == supine_result.params.shape.shape
    with pytest.raises(Exception, match="not empty"):
        supine_result.save(path)


def test_progress_is_reported_in_order(supine_case):
    seen = []
    register(supine_case.capture, RegistrationConfig(mode="rgb_only"), progress=lambda s, f: seen.append((s, f)))
    fractions = [f for _, f in seen]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert {"priors", "prior_fit", "anatomy", "guidance"} <= {s for s, _ in seen}


def test_a_raising_progress_callback_aborts_the_run(supine_case):
    class Stop(Exception):
        pass

    def cancel(stage, fraction):
        if stage == "prior_fit":
            raise Stop

    with pytest.raises(Stop):
        register(supine_case.capture, progress=cancel)


def _with_points(case, points):
    return dataclasses.replace(case.capture, pointcloud=PointCloud(np.asarray(points, np.float32)))


def test_a_tiny_point_cloud_is_refused(supine_case):
    with pytest.raises(RegistrationError, match="at least 500"):
        register(_with_points(supine_case, supine_case.capture.pointcloud.points[:100]))


def test_a_point_cloud_far_from_the_priors_is_refused(supine_case):
    far = supine_case.capture.pointcloud.points + np.array([5.0, 0.0, 0.0], np.float32)
    with pytest.raises(RegistrationError, match="do not overlap"):
        register(_with_points(supine_case, far))


def test_a_sparse_point_cloud_is_called_sparse(supine_case):
    rng = np.random.default_rng(0)
    points = supine_case.capture.pointcloud.points
    with pytest.raises(RegistrationError, match="too sparse on the patient"):
        register(_with_points(supine_case, points[rng.choice(len(points), 1500, replace=False)]))


def test_a_view_the_icp_cannot_place_is_left_out(supine_case, tmp_path):
    moved = supine_case.capture.priors[3]
    shift = np.array([1.5, 0.0, 0.0], np.float32)  # across the optical axis: no depth offset can undo it
    moved = dataclasses.replace(moved, vertices=moved.vertices + shift, joints=moved.joints + shift)
    priors = supine_case.capture.priors[:3] + (moved,) + supine_case.capture.priors[4:]
    result = register(dataclasses.replace(supine_case.capture, priors=priors))
    assert any(w.startswith(f"view {moved.view} left out") for w in result.warnings), result.warnings
    assert result.icp[moved.view].used is False
    assert all(v.used for k, v in result.icp.items() if k != moved.view)
    assert torso_surface_distance(result.body, supine_case.scene.body) < 0.012, "the other seven views carry the fit"
    path = result.save(tmp_path / "res")
    doc = json.loads((path / "result.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in result.json"))
    assert doc["icp"][moved.view]["used"] is False
    assert {v: e.to_json() for v, e in load_result(path).icp.items()} == doc["icp"], "read back as written"


def test_a_bed_without_a_patient_is_refused(supine_case):
    rng = np.random.default_rng(0)
    bed = np.c_[rng.uniform(-1, 1, (20000, 2)), np.full(20000, 0.7)]
    with pytest.raises(RegistrationError, match="shows no patient on the bed"):
        register(_with_points(supine_case, bed))


def test_priors_without_a_torso_are_named(supine_case):
    headless = tuple(
        dataclasses.replace(p, part_labels=np.zeros_like(p.part_labels)) for p in supine_case.capture.priors
    )
    with pytest.raises(RegistrationError, match="view 000: its prior has no upper_torso/lower_torso vertices"):
        register(dataclasses.replace(supine_case.capture, priors=headless))


def test_rgb_only_needs_rgb_priors(supine_case):
    bare = dataclasses.replace(supine_case.capture, priors=())
    with pytest.raises(RegistrationError, match="rgb_only fits the RGB mesh-recovery priors alone"):
        register(bare, RegistrationConfig(mode="rgb_only"))


def test_no_priors_and_no_person_in_the_cloud_is_refused(supine_case):
    rng = np.random.default_rng(0)
    blob = rng.normal(0, 0.3, (5000, 3))
    bare = dataclasses.replace(_with_points(supine_case, blob), priors=())
    with pytest.raises(RegistrationError, match="no person-sized object|shows no person"):
        register(bare)


def test_unknown_mode_and_provider_are_refused(supine_case):
    with pytest.raises(RegistrationError, match="unknown mode"):
        register(supine_case.capture, RegistrationConfig(mode="fast"))
    with pytest.raises(RegistrationError, match="unknown prior provider"):
        register(supine_case.capture, RegistrationConfig(priors="magic"))
    with pytest.raises(RegistrationError, match="sam3d_body"):
        register(supine_case.capture, RegistrationConfig(priors="sam3d_body"))


@pytest.mark.parametrize("posture", ["supine", "left_lateral"])
def test_pointcloud_provider_alone_registers_the_patient(pointcloud_results, posture):
    case, result = pointcloud_results[posture]
    assert result.posture == posture, "posture found from the point cloud alone (no hint)"
    assert torso_surface_distance(result.body, case.scene.body) < 0.025


def test_the_prior_free_fit_gives_the_pillow_to_no_body_part(pointcloud_results):
    # It touches the head; without the bedding step a quarter of the labelled points were the pillow's.
    case, result = pointcloud_results["supine"]
    labelled = result.point_labels >= 0
    assert np.mean(case.point_objects[labelled] == OBJECT_INDEX["bed"]) < 0.03


def test_a_prior_free_fit_pulls_no_unseen_surface_toward_its_template(pointcloud_results, body_registrations):
    # The orphan term brings an RGB prior's view of the surface the cloud misses; a template
    # placed on that same cloud knows nothing there, so it pulls nowhere (orphans still reported).
    _, prior_free = pointcloud_results["supine"]
    _, with_priors = body_registrations["supine"]
    assert len(prior_free.orphans) > 0
    assert "orphans" not in prior_free.fit_log.terms
    assert with_priors.fit_log.terms["orphans"] > 0


def test_labels_cover_the_capture(supine_case, supine_result):
    assert supine_result.point_labels.shape == (len(supine_case.capture.pointcloud),)
