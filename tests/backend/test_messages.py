import json

import numpy as np
import pytest

from backend.webrtc.messages import (
    BACKEND_TO_HEADSET,
    HEADSET_TO_BACKEND,
    MAX_MESSAGE_BYTES,
    MESSAGE_TYPES,
    NEEDS_ACK,
    Ack,
    CameraPose,
    CaptureReady,
    Error,
    Hello,
    JobProgress,
    Ping,
    ProbePose,
    ProtocolError,
    RegistrationReady,
    TargetApproved,
    TargetWithdrawn,
    decode,
    encode,
)
from pipeline.geometry import look_at, make_transform

T = look_at(np.array([0.5, -1.0, 1.5]), np.zeros(3))

EXAMPLES = [
    Hello(("ultrasound", "fpv"), "unity-0.3"),
    CameraPose(1.5, T),
    ProbePose(1.6, make_transform(np.eye(3), [0.0, 0.1, 0.8])),
    CaptureReady("c1"),
    JobProgress("j1", "fit", 0.25, "running"),
    RegistrationReady("r1"),
    TargetApproved("plax", T, "a1", "r1"),
    TargetApproved("psax", T, "a2", "r1", override=True),
    TargetWithdrawn("plax", "a1"),
    Error("bad", 4),
    Ping(),
]


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: m.TYPE)
def test_round_trip(msg):
    seq, back = decode(encode(7, msg))
    assert seq == 7 and type(back) is type(msg)
    for k, v in vars(msg).items():
        assert np.allclose(getattr(back, k), v) if isinstance(v, np.ndarray) else getattr(back, k) == v


def test_wire_form_is_plain_json_with_type_and_seq():
    d = json.loads(encode(3, CameraPose(2.0, T)))
    assert d["type"] == "camera_pose" and d["seq"] == 3 and d["t"] == 2.0
    assert np.array(d["T_world_camera"]).shape == (4, 4)


def test_target_approved_names_an_override_only_when_there_was_one():
    """A headset written before overrides existed sees the same message for every ordinary approval."""
    plain = json.loads(encode(1, TargetApproved("plax", T, "a1", "r1")))
    assert set(plain) == {"type", "seq", "plane", "T_world_probe", "approval_id", "registration_id"}
    assert json.loads(encode(2, TargetApproved("plax", T, "a1", "r1", override=True)))["override"] is True
    with pytest.raises(ProtocolError, match="override must be true or false"):
        TargetApproved.from_wire({**plain, "override": "yes"})


def test_an_ack_carries_the_acknowledged_seq():
    assert json.loads(encode(99, Ack(5))) == {"type": "ack", "seq": 5}
    assert decode('{"type": "ack", "seq": 5}') == (5, Ack(5))


def test_directions_cover_all_types_and_acks_exclude_streams():
    assert HEADSET_TO_BACKEND | BACKEND_TO_HEADSET == set(MESSAGE_TYPES)
    assert NEEDS_ACK.isdisjoint({"ack", "camera_pose", "probe_pose", "error"})


def test_the_heartbeat_goes_both_ways_and_is_acknowledged():
    """A ping is answered with an ack, so a headset that acks every message already answers it."""
    assert "ping" in HEADSET_TO_BACKEND and "ping" in BACKEND_TO_HEADSET and "ping" in NEEDS_ACK
    assert json.loads(encode(4, Ping())) == {"type": "ping", "seq": 4}


@pytest.mark.parametrize(
    "text, reason, seq",
    [
        ("not json", "not valid JSON", None),
        ("[1, 2]", "JSON object", None),
        ('{"type": "camera_pose"}', "'seq' must be a positive integer", None),
        ('{"type": "camera_pose", "seq": true}', "'seq'", None),
        ('{"type": "teleport", "seq": 1}', "unknown message type 'teleport'", 1),
        ('{"type": "camera_pose", "seq": 2, "t": 0, "T_world_camera": [[1, 0], [0, 1]]}', "4x4", 2),
        (
            '{"type": "camera_pose", "seq": 2, "T_world_camera": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}',
            "t must be",
            2,
        ),
        (
            '{"type": "probe_pose", "seq": 3, "t": 0, "T_world_probe": [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}',
            "proper rotation",
            3,
        ),
        (
            '{"type": "probe_pose", "seq": 3, "t": 0, "T_world_probe": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,1,1]]}',
            "last row",
            3,
        ),
        ('{"type": "capture_ready", "seq": 4, "capture_id": ""}', "non-empty string", 4),
        ('{"type": "hello", "seq": 1, "tracks": ["fpv", "fpv"]}', "distinct roles", 1),
        ('{"type": "hello", "seq": 1, "tracks": ["thermal"]}', "distinct roles", 1),
        ('{"type": "ack", "seq": 0}', "'seq' must be a positive integer", None),
        # issue 13: inputs that used to raise something else than ProtocolError (and drop the link)
        ("[" * 100_000, f"at most {MAX_MESSAGE_BYTES} bytes; this one has 100000", None),
        ("[" * 50_000, "nested too deeply", None),
        ('{"type": "ack", "seq": ' + "9" * 5000 + "}", "too many digits", None),
        ('{"type": "camera_pose", "seq": 5, "t": 1' + "0" * 400 + ', "T_world_camera": []}', "t must be a finite", 5),
        (
            '{"type": "probe_pose", "seq": 6, "t": 0, "T_world_probe": [[1' + "0" * 400 + ", 0, 0, 0]]}",
            "4x4 matrix of numbers",
            6,
        ),
        (
            '{"type": "job_progress", "seq": 7, "job_id": "j", "stage": "s", "fraction": 1' + "0" * 400 + "}",
            "fraction must be a finite",
            7,
        ),
        ('{"type": ["ack"], "seq": 8}', "'type' must be a string naming the message type, got a JSON list", 8),
        ('{"type": ' + "[" * 900 + "]" * 900 + ', "seq": 9}', "got a JSON list", 9),
        ('{"type": "' + "x" * 1000 + '", "seq": 10}', r"unknown message type 'x{56}\.\.\.$", 10),
        (b"\xff\xfe", "UTF-8", None),
    ],
)
def test_malformed_messages_are_explained(text, reason, seq):
    with pytest.raises(ProtocolError, match=reason) as e:
        decode(text)
    assert e.value.seq == seq


def test_direction_is_enforced():
    with pytest.raises(ProtocolError, match="not accepted in this direction"):
        decode(encode(1, TargetApproved("plax", T, "a")), HEADSET_TO_BACKEND)
    assert decode(encode(1, CaptureReady("c")), HEADSET_TO_BACKEND)[1] == CaptureReady("c")


def test_documented_unity_conversion(rng):
    """docs/protocol.md section 8: T_W = S · M_U · L yields poses the backend accepts, and inverts."""
    from scipy.spatial.transform import Rotation

    S = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, 1, 0, 0], [0, 0, 0, 1.0]])
    L_camera, L_probe = np.diag([1, -1, 1, 1.0]), np.diag([-1, 1, 1, 1.0])
    for _ in range(20):
        M_U = make_transform(Rotation.random(random_state=rng.integers(1 << 31)).as_matrix(), rng.normal(size=3))
        for L, msg in ((L_camera, "camera_pose"), (L_probe, "probe_pose")):
            T_W = S @ M_U @ L
            key = "T_world_camera" if msg == "camera_pose" else "T_world_probe"
            decode(json.dumps({"type": msg, "seq": 1, "t": 0.0, key: T_W.tolist()}))  # a proper rigid transform
            assert np.allclose(S @ T_W @ L, M_U)
            with pytest.raises(ProtocolError, match="proper rotation"):  # unconverted (one side only) is refused
                decode(json.dumps({"type": msg, "seq": 1, "t": 0.0, key: (S @ M_U).tolist()}))
    # the documented check: a Unity camera at (0.3, 1.6, 0.2) looking along Unity +z
    T = S @ make_transform(np.eye(3), [0.3, 1.6, 0.2]) @ L_camera
    assert (
        np.allclose(T[:3, 3], [0.3, 0.2, 1.6])
        and np.allclose(T[:3, 2], [0, 1, 0])
        and np.allclose(T[:3, 1], [0, 0, -1])
    )
