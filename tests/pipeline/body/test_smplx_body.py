"""SmplxBody on a small SMPL-X-format file written by the test (real model files need a licence)."""

import subprocess
import sys

import numpy as np
import pytest
import torch

from pipeline.body import JOINT_INDEX, PART_INDEX, PART_NAMES, SmplxBody, find_smplx_file
from pipeline.body.smplx_body import SMPLX_JOINTS
from pipeline.errors import BodyModelError

# SMPL-X's kinematic tree.
PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15]
for wrist in (20, 21):
    base = len(PARENTS)
    for finger in range(5):
        PARENTS += [wrist, base + 3 * finger, base + 3 * finger + 1]

# fmt: off
# Rest joint positions of a T-posed adult, SMPL-X native frame (x left, y up, z front).
BODY = {
    0: (0, 0.0, 0), 1: (0.09, -0.08, 0), 2: (-0.09, -0.08, 0), 3: (0, 0.1, -0.02), 4: (0.1, -0.5, 0),
    5: (-0.1, -0.5, 0), 6: (0, 0.22, 0), 7: (0.1, -0.9, -0.03), 8: (-0.1, -0.9, -0.03), 9: (0, 0.28, 0.01),
    10: (0.11, -0.95, 0.1), 11: (-0.11, -0.95, 0.1), 12: (0, 0.5, -0.01), 13: (0.07, 0.42, 0),
    14: (-0.07, 0.42, 0), 15: (0, 0.58, 0.02), 16: (0.19, 0.43, -0.01), 17: (-0.19, 0.43, -0.01),
    18: (0.45, 0.43, -0.02), 19: (-0.45, 0.43, -0.02), 20: (0.7, 0.43, -0.01), 21: (-0.7, 0.43, -0.01),
    22: (0, 0.56, 0.05), 23: (0.03, 0.63, 0.08), 24: (-0.03, 0.63, 0.08),
}
# fmt: on


def write_tiny_smplx(path, num_betas=10):
    """A valid SMPL-X-format .npz: one small cube of skin per joint, rigidly skinned to it."""
    rng = np.random.default_rng(1)
    J = len(SMPLX_JOINTS)
    joints = np.zeros((J, 3))
    for j in range(J):
        joints[j] = BODY[j] if j in BODY else joints[PARENTS[j]] + (0.02 * np.sign(joints[PARENTS[j]][0]), 0, 0)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * 0.03
    # fmt: off
    cube_faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                           [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    # fmt: on
    v = (joints[:, None] + corners[None]).reshape(-1, 3)
    f = (cube_faces[None] + 8 * np.arange(J)[:, None, None]).reshape(-1, 3)
    weights = np.repeat(np.eye(J), 8, axis=0)
    regressor = weights.T / 8.0
    np.savez(
        path,
        v_template=v,
        f=f.astype(np.int32),
        J_regressor=regressor,
        kintree_table=np.array([PARENTS, list(range(J))], dtype=np.int64),
        weights=weights,
        shapedirs=rng.normal(scale=0.01, size=(len(v), 3, 20)),
        posedirs=np.zeros((len(v), 3, (J - 1) * 9)),
        hands_componentsl=np.eye(45),
        hands_componentsr=np.eye(45),
        hands_meanl=np.zeros(45),
        hands_meanr=np.zeros(45),
        lmk_faces_idx=np.zeros(51, dtype=np.int64),
        lmk_bary_coords=np.full((51, 3), 1 / 3),
    )
    return path


@pytest.fixture
def smplx_dir(tmp_path, monkeypatch):
    write_tiny_smplx(tmp_path / "SMPLX_NEUTRAL.npz")
    monkeypatch.setenv("PIPG_SMPLX_DIR", str(tmp_path))
    return tmp_path


def test_loads_from_the_environment_variable(smplx_dir):
    assert find_smplx_file(None) == smplx_dir / "SMPLX_NEUTRAL.npz"
    body = SmplxBody()
    assert body.num_vertices == 8 * len(SMPLX_JOINTS)
    assert len(body.shape_names) == 10


def test_forward_backward_and_frame(smplx_dir):
    body = SmplxBody()
    p = body.default_params(batch_size=2)
    for t in p.tensors():
        t.requires_grad_(True)
    out = body(p)
    assert out.vertices.shape == (2, body.num_vertices, 3)
    (out.vertices.square().sum() + out.joints.sum()).backward()
    for name in ("global_orient", "translation", "pose", "shape"):
        g = getattr(p, name).grad
        assert torch.isfinite(g).all() and g.abs().sum() > 0, name
    j = out.joints[0].detach()
    assert torch.allclose(j[JOINT_INDEX["pelvis"]], torch.zeros(3), atol=1e-6)
    assert j[JOINT_INDEX["head"], 2] > 0.5, "native +y (up) becomes B's +z (cranial)"
    assert j[JOINT_INDEX["left_shoulder"], 0] > 0, "the patient's left stays +x"
    assert j[JOINT_INDEX["left_ankle"], 1] > j[JOINT_INDEX["left_knee"], 1] - 0.05


def test_part_labels_follow_the_skinning(smplx_dir):
    body = SmplxBody()
    labels = body.part_labels
    assert labels.shape == (body.num_vertices,)
    assert set(np.unique(labels)) == set(range(len(PART_NAMES)))
    head_cube = slice(8 * 15, 8 * 16)
    assert (labels[head_cube] == PART_INDEX["head"]).all()
    finger_cube = slice(8 * 30, 8 * 31)
    assert (labels[finger_cube] == PART_INDEX["left_hand"]).all()


def test_pose_axes_are_body_axes(smplx_dir):
    """A rotation about B's +y (posterior axis) lifts the left arm the same way in both models' convention."""
    body = SmplxBody()
    p = body.default_params()
    rest = body(p).joints[0, JOINT_INDEX["left_wrist"]]
    p.pose[0, body.pose_joint_names.index("left_shoulder")] = torch.tensor([0.0, 0.5, 0.0])
    moved = body(p).joints[0, JOINT_INDEX["left_wrist"]]
    # Rotating +x (left) about +y (posterior) turns it toward -z: the arm goes down.
    assert moved[2] < rest[2] - 0.1


def test_missing_files_name_the_variable_and_the_source(tmp_path, monkeypatch):
    monkeypatch.delenv("PIPG_SMPLX_DIR", raising=False)
    with pytest.raises(BodyModelError, match="PIPG_SMPLX_DIR is not set.*smpl-x.is.tue.mpg.de"):
        SmplxBody()
    monkeypatch.setenv("PIPG_SMPLX_DIR", str(tmp_path))
    with pytest.raises(BodyModelError, match=r"no SMPL-X model file found .*SMPLX_NEUTRAL\.npz"):
        SmplxBody()


def test_corrupt_file_is_a_clear_error(tmp_path, monkeypatch):
    (tmp_path / "SMPLX_NEUTRAL.npz").write_bytes(b"not a model")
    monkeypatch.setenv("PIPG_SMPLX_DIR", str(tmp_path))
    with pytest.raises(BodyModelError, match="not a usable SMPL-X model file"):
        SmplxBody()


def test_cli_reports_missing_smplx_without_traceback(tmp_path):
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    r = subprocess.run(
        [sys.executable, "-m", "backend.cli", "body", "--model", "smplx"], capture_output=True, text=True, env=env
    )
    assert r.returncode == 2
    assert "PIPG_SMPLX_DIR" in r.stderr and "Traceback" not in r.stderr


def test_a_configured_folder_wins_over_the_variable(tmp_path, monkeypatch):
    from pipeline.body import load_body_model
    from pipeline.registration import RegistrationConfig

    (tmp_path / "mine").mkdir()
    write_tiny_smplx(tmp_path / "mine" / "SMPLX_NEUTRAL.npz")
    monkeypatch.setenv("PIPG_SMPLX_DIR", str(tmp_path / "elsewhere"))
    config = RegistrationConfig(body_model="smplx", smplx_dir=str(tmp_path / "mine"))
    body = load_body_model(config.body_model, **config.body_model_options())
    assert body.name == "smplx" and body.num_vertices == 8 * len(SMPLX_JOINTS)
