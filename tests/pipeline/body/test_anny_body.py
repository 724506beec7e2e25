import numpy as np
import roma
import torch

from pipeline.body import JOINT_INDEX, PART_INDEX, PART_NAMES, POSE_INDEX, POSE_JOINTS


def test_forward_shapes_and_finite_gradients(anny):
    p = anny.default_params(batch_size=2)
    for t in p.tensors():
        t.requires_grad_(True)
    out = anny(p)
    assert out.vertices.shape == (2, anny.num_vertices, 3)
    assert out.joints.shape == (2, len(anny.joint_names), 3)
    assert anny.faces.shape[1] == 3 and anny.faces.max() < anny.num_vertices
    (out.vertices.square().sum() + out.joints.sum()).backward()
    for name in ("global_orient", "translation", "pose", "shape"):
        g = getattr(p, name).grad
        assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0, name


def test_part_labels_cover_every_vertex(anny):
    labels = anny.part_labels
    assert labels.shape == (anny.num_vertices,)
    assert labels.min() >= 0 and labels.max() < len(PART_NAMES)
    assert set(np.unique(labels)) == set(range(len(PART_NAMES))), "every part owns vertices"
    assert anny.torso_mask.sum() == (anny.part_mask("upper_torso") | anny.part_mask("lower_torso")).sum()


def test_rest_joints_are_anatomically_plausible(anny):
    j = anny(anny.default_params()).joints[0]
    pelvis, head = j[JOINT_INDEX["pelvis"]], j[JOINT_INDEX["head"]]
    assert torch.allclose(pelvis, torch.zeros(3), atol=1e-5), "B's origin is the pelvis"
    assert head[2] > j[JOINT_INDEX["thorax"]][2] > pelvis[2], "B's +z is cranial"
    width = torch.linalg.norm(j[JOINT_INDEX["left_shoulder"]] - j[JOINT_INDEX["right_shoulder"]])
    assert 0.3 < width < 0.5
    assert j[JOINT_INDEX["left_shoulder"]][0] > 0 > j[JOINT_INDEX["right_shoulder"]][0], "B's +x is the patient's left"
    verts = anny(anny.default_params()).vertices[0]
    nose_side = verts[anny.part_mask("head")][:, 1].min()
    assert nose_side < j[JOINT_INDEX["head"]][1] - 0.05, "the face is on B's -y (anterior) side"


def test_global_transform_is_rigid(anny):
    p = anny.default_params()
    base = anny(p).vertices[0]
    R = roma.rotvec_to_rotmat(torch.tensor([0.3, -1.2, 0.7]))
    t = torch.tensor([1.0, -2.0, 0.5])
    moved = anny(p.with_transform(R[None], t[None])).vertices[0]
    assert torch.allclose(moved, base @ R.T + t, atol=1e-5)


def test_posing_in_the_body_frame_then_placing_is_the_forward_pass(anny):
    # The fit poses the body once for a stage that moves only the global transform: the two
    # halves must give the forward pass exactly, and the placed half must carry its gradients.
    g = torch.Generator().manual_seed(0)
    p = anny.default_params(batch_size=2)
    p.pose = 0.2 * torch.randn(p.pose.shape, generator=g)
    p = p.with_transform(roma.rotvec_to_rotmat(torch.randn(2, 3, generator=g)), torch.randn(2, 3, generator=g))
    p.global_orient.requires_grad_(True)
    local = anny.in_body_frame(p)
    assert torch.allclose(local.joints[:, JOINT_INDEX["pelvis"]], torch.zeros(2, 3), atol=1e-5), "pelvis at B's origin"
    placed, full = anny.placed(local, p), anny(p)
    assert torch.equal(placed.vertices, full.vertices) and torch.equal(placed.joints, full.joints)
    placed.vertices.sum().backward()
    assert p.global_orient.grad is not None and p.global_orient.grad.abs().sum() > 0


def test_elbow_rotation_moves_only_that_forearm(anny):
    p = anny.default_params()
    rest = anny(p).vertices[0]
    p.pose[0, POSE_INDEX["left_elbow"]] = torch.tensor([1.0, 0.0, 0.0])
    bent = anny(p).vertices[0]
    moved = (bent - rest).norm(dim=-1) > 1e-4
    lab = torch.as_tensor(anny.part_labels.astype(np.int64))
    assert moved[lab == PART_INDEX["left_hand"]].all()
    assert not moved[lab == PART_INDEX["right_forearm"]].any()
    assert not moved[lab == PART_INDEX["lower_torso"]].any()


def test_shape_changes_height(anny):
    p = anny.default_params(batch_size=2)
    p.shape[0, anny.shape_names.index("height")] = 0.1
    p.shape[1, anny.shape_names.index("height")] = 0.9
    v = anny(p).vertices
    heights = v[..., 2].amax(1) - v[..., 2].amin(1)
    assert heights[1] > heights[0] + 0.1


def test_priors_penalise_departures(anny):
    p = anny.default_params()
    assert anny.pose_prior(p.pose).item() == 0.0
    bent = p.pose.clone()
    bent[0, POSE_INDEX["spine_middle"]] = torch.tensor([0.5, 0.0, 0.0])
    assert anny.pose_prior(bent).item() > 0.0
    extreme = p.shape.clone()
    extreme[0, 0] = 1.5
    assert anny.shape_penalty(extreme).item() > anny.shape_penalty(p.shape).item() + 1.0
    assert len(POSE_JOINTS) == p.pose.shape[1]
