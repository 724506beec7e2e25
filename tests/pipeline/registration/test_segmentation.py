import numpy as np
import pytest
import trimesh

from pipeline.body import PART_INDEX
from pipeline.registration.config import SegmentationConfig
from pipeline.registration.priors import ViewPrior
from pipeline.registration.segmentation import find_orphans, segment_points


def _prior(vertices, labels):
    return ViewPrior(None, vertices, np.zeros((0, 3), int), labels, np.zeros((19, 3)), None, None, "test")


def test_majority_vote_with_inverse_distance_weights():
    # Two vertices of part 2 slightly farther than one vertex of part 3: IDW still lets the pair win
    # only if their summed weight is larger.
    verts = np.array([[0.010, 0, 0], [0.012, 0, 0], [0.004, 0, 0]])
    labels = np.array([2, 2, 3])
    seg = segment_points(np.zeros((1, 3)), [_prior(verts, labels)], SegmentationConfig(neighbours=3))
    # weights: 1/(0.011), 1/(0.013) vs 1/(0.005): 91 + 77 = 168 < 200
    assert seg.labels[0] == 3
    verts[2] = [0.008, 0, 0]  # 1/0.009 = 111 < 168
    seg = segment_points(np.zeros((1, 3)), [_prior(verts, labels)], SegmentationConfig(neighbours=3))
    assert seg.labels[0] == 2


def test_far_points_stay_unlabelled_and_ineligible_points_too():
    verts = np.zeros((5, 3))
    seg = segment_points(
        np.array([[0.0, 0, 0.01], [0.0, 0, 0.5]]), [_prior(verts, np.full(5, 2))], SegmentationConfig()
    )
    assert list(seg.labels) == [2, -1]
    seg = segment_points(
        np.array([[0.0, 0, 0.01]]), [_prior(verts, np.full(5, 2))], SegmentationConfig(), eligible=np.array([False])
    )
    assert seg.labels[0] == -1


def test_orphans_are_the_unclaimed_vertices_of_each_part():
    verts = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    vlab = np.array([2, 2, 3])
    pts = np.array([[0.0, 0, 0.005], [2.0, 0, 0.005]])
    plab = np.array([2, 2])  # the point at x=2 belongs to part 2, so vertex 2 (part 3) stays unclaimed
    assert list(find_orphans(verts, vlab, pts, plab, radius=0.02)) == [1, 2]


def _torso_agreement(case, labels):
    gt = case.point_labels
    torso = np.isin(gt, [PART_INDEX["upper_torso"], PART_INDEX["lower_torso"]])
    return float(np.mean(labels[torso] == gt[torso]))


@pytest.mark.parametrize("posture", ["supine", "left_lateral"])
def test_segmentation_agrees_with_ground_truth_on_the_torso(body_registrations, posture):
    case, reg = body_registrations[posture]
    # The prior vote (segmentation stage) and the labels the result keeps: voted again from the body
    # fitted after the torso stage, which lies closer to the cloud than any prior.
    first_pass, final = _torso_agreement(case, reg.segmentation.labels), _torso_agreement(case, reg.point_labels)
    assert first_pass >= 0.85 and final >= 0.90 and final > first_pass, (first_pass, final)
    labels = reg.point_labels
    torso_labelled = np.isin(labels, [PART_INDEX["upper_torso"], PART_INDEX["lower_torso"]])
    _, dist, _ = trimesh.proximity.closest_point(
        case.scene.body.trimesh(), case.capture.pointcloud.points[torso_labelled]
    )
    assert np.mean(dist < 0.02) > 0.95, "what is labelled torso lies on the patient"
    # Nothing on the mattress or the floor is labelled (the pillow beside the head may be).
    mattress_top = case.config.bed.mattress_top
    assert np.all(case.capture.pointcloud.points[labels >= 0][:, 2] > mattress_top)
