"""The real-data benchmark's reader and captures, on a SegFit-layout folder the test writes.

The folder holds a SIMULATED person (an Anny body seen by a Kinect-like sensor), written exactly as
SegFit ships its EgoBody examples; the real scans themselves are research data and never enter
the repository. ``test_real_development_persons`` runs on them when ``PIPG_REAL_DATA`` points at a
copy of SegFit's ``example/egobody`` folder.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.benchmark.real import score_case, summarize_real
from pipeline.benchmark.real_data import (
    SMPLX_PARTS,
    RealDataError,
    development_persons,
    development_scans,
    lying_case,
    upright_case,
)
from pipeline.body import PART_NAMES, load_body_model

DEV_SCAN = "recording_20210910_S01_S02_01_frame_00001"
HELD_OUT = "recording_20210918_S01_S02_01_frame_00001"
_SMPLX_ID = {name: min(k for k, v in SMPLX_PARTS.items() if v == name) for name in set(SMPLX_PARTS.values())}


def _write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray, inst: np.ndarray, label: np.ndarray) -> None:
    fields = [
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("red", "u1"),
        ("green", "u1"),
        ("blue", "u1"),
        ("inst_label", "u1"),
        ("label", "u1"),
    ]
    data = np.zeros(len(xyz), dtype=fields)
    data["x"], data["y"], data["z"] = xyz.T
    data["red"], data["green"], data["blue"] = rgb.T
    data["inst_label"], data["label"] = inst, label
    types = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(xyz)}"]
    header += [f"property {types[t]} {n}" for n, t in fields] + ["end_header"]
    path.write_bytes(("\n".join(header) + "\n").encode() + data.tobytes())


@pytest.fixture(scope="module")
def segfit_dir(tmp_path_factory) -> Path:
    """A SegFit-layout folder with one development scan (a simulated person facing the sensor) and a held-out one."""
    root = tmp_path_factory.mktemp("egobody")
    (root / "scans").mkdir()
    (root / "truths").mkdir()
    body = load_body_model("anny")
    rest = body.posed(body.default_params())
    # Kinect frame: x right, y down, z forward. The person stands 2.5 m in front, facing the sensor.
    # B's left, posterior, cranial: facing the sensor, the person's left is the image's right.
    R = np.column_stack([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    t = np.array([0.1, 0.05, 2.5])
    verts = rest.vertices @ R.T + t
    import trimesh

    mesh = trimesh.Trimesh(verts, rest.faces, process=False)
    rng = np.random.default_rng(0)
    targets = t + rng.uniform([-0.5, -1.0, -0.3], [0.5, 0.95, 0.3], (60000, 3))
    dirs = targets / np.linalg.norm(targets, axis=1, keepdims=True)
    hits, _, tri = mesh.ray.intersects_location(np.zeros_like(dirs), dirs, multiple_hits=False)
    parts = rest.part_labels[mesh.faces[tri][:, 0]]
    label = np.array([_SMPLX_ID[PART_NAMES[p]] for p in parts])
    floor_y = float(verts[:, 1].max()) + 0.005  # y down: the floor under the feet
    fx, fz = np.meshgrid(np.linspace(-1.5, 1.5, 120), np.linspace(1.2, 4.0, 120))
    floor = np.column_stack([fx.ravel(), np.full(fx.size, floor_y), fz.ravel()])
    wy, wx = np.meshgrid(np.linspace(-1.2, floor_y, 100), np.linspace(-1.5, 1.5, 120))
    wall = np.column_stack([wx.ravel(), wy.ravel(), np.full(wx.size, 4.0)])
    xyz = np.vstack([hits, floor, wall])
    inst = np.concatenate([np.ones(len(hits)), np.zeros(len(floor) + len(wall))]).astype(np.uint8)
    labels = np.concatenate([label, np.zeros(len(floor) + len(wall))]).astype(np.uint8)
    _write_ply(root / "scans" / f"{DEV_SCAN}.ply", xyz, np.full((len(xyz), 3), 128, np.uint8), inst, labels)
    # SMPL-X's root axes: x left, y up, z forward (anterior).
    R_smplx = np.column_stack([R[:, 0], R[:, 2], -R[:, 1]])
    truth = {
        "global_orient": Rotation.from_matrix(R_smplx).as_rotvec()[None].astype(np.float32),
        "transl": t[None].astype(np.float32),
        "betas": np.zeros((1, 10), np.float32),
    }
    with open(root / "truths" / f"camera_wearer_{DEV_SCAN}.pkl", "wb") as f:
        pickle.dump(truth, f)
    # A held-out recording: garbage, so that opening it would fail the tests.
    (root / "scans" / f"{HELD_OUT}.ply").write_bytes(b"not a ply: held out")
    return root


def test_only_development_recordings_are_listed_and_held_out_ones_never_opened(segfit_dir):
    scans = development_scans(segfit_dir)
    assert [p.stem for p in scans] == [DEV_SCAN]
    persons = development_persons(scans)
    assert len(persons) == 1 and persons[0].role == "camera_wearer"


def test_a_folder_without_development_scans_is_refused(tmp_path):
    with pytest.raises(RealDataError, match="scans/ and truths/"):
        development_scans(tmp_path)
    (tmp_path / "scans").mkdir()
    (tmp_path / "truths").mkdir()
    (tmp_path / "scans" / f"{HELD_OUT}.ply").write_bytes(b"x")
    with pytest.raises(RealDataError, match="no development scans"):
        development_scans(tmp_path)


def test_a_truth_file_that_would_run_code_is_refused(segfit_dir, tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    import shutil

    shutil.copytree(segfit_dir, tmp_path / "d")
    with open(tmp_path / "d" / "truths" / f"camera_wearer_{DEV_SCAN}.pkl", "wb") as f:
        pickle.dump({"global_orient": Evil(), "transl": np.zeros((1, 3))}, f)
    with pytest.raises(RealDataError, match="not plain numpy data"):
        development_persons(development_scans(tmp_path / "d"))


def test_the_upright_capture_turns_the_kinects_down_axis_down(segfit_dir):
    person = development_persons(development_scans(segfit_dir))[0]
    case = upright_case(person)
    np.testing.assert_allclose(case.T_world_kinect[:3, :3] @ [0.0, -1.0, 0.0], [0.0, 0.0, 1.0], atol=1e-12)
    anterior, cranial = case.truth_directions()
    np.testing.assert_allclose(cranial, [0.0, 0.0, 1.0], atol=1e-6)
    assert case.capture.views == () and case.capture.priors == ()
    assert "real_data" in case.capture.metadata and not case.capture.is_simulation
    np.testing.assert_allclose(case.capture.ray_origins()[0], case.T_world_kinect[:3, 3], atol=1e-6)


def test_the_lying_capture_puts_the_sensor_above_and_a_mattress_under_the_person(segfit_dir):
    person = development_persons(development_scans(segfit_dir))[0]
    case = lying_case(person)
    sensor = case.capture.pointcloud.sensor_origins[0]
    centre = np.median(case.points, axis=0)
    direction = (sensor - centre) / np.linalg.norm(sensor - centre)
    np.testing.assert_allclose(direction, [0.0, 0.0, 1.0], atol=1e-3)  # float32 storage
    anterior, cranial = case.truth_directions()
    assert anterior[2] > 0.95, "the side that faced the sensor faces up"
    pts = np.asarray(case.capture.pointcloud.points)
    mattress = pts[len(case.points) :]
    assert len(mattress) > 1000 and np.ptp(mattress[:, 2]) < 1e-6
    assert np.all(case.points[:, 2] > mattress[0, 2])


@pytest.mark.slow
def test_a_simulated_person_in_the_segfit_layout_registers_and_scores(segfit_dir):
    person = development_persons(development_scans(segfit_dir))[0]
    upright = score_case(upright_case(person))
    assert upright.error is None and upright.posture == "standing"
    assert upright.scan_mesh_median_mm < 30 and upright.facing_error_deg < 90, upright
    lying = score_case(lying_case(person))
    # Laid face-up the person must fit, or the gate must say it did not: never a confident wrong fit.
    assert lying.flagged or (lying.scan_mesh_median_mm < 30 and lying.facing_error_deg < 90), lying
    summary = summarize_real([upright, lying])
    assert summary["all"]["cases"] == 2 and summary["all"]["unflagged_bad_fits"] == 0


@pytest.mark.skipif(
    not os.environ.get("PIPG_REAL_DATA"), reason="set PIPG_REAL_DATA to SegFit's example/egobody folder"
)
def test_real_development_persons():
    """REAL DATA: two development persons; each fit is either sound or flagged, never a confident wrong fit."""
    persons = development_persons(development_scans(os.environ["PIPG_REAL_DATA"]))[:2]
    for person in persons:
        for make in (upright_case, lying_case):
            s = score_case(make(person))
            assert s.flagged or (s.scan_mesh_median_mm < 30 and s.facing_error_deg < 90), s
