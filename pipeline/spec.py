"""The closed sets and limits PIPG's parts share: one light module, with nothing heavy to import.

Why a module of its own: the service validates requests and builds its HTTP schema and database
constraints from these names, and the console and the expert page show them, without importing
torch, trimesh or the rules' geometry (that takes seconds, or is not installed at all). The
modules that *use* the names (``pipeline.registration``, ``pipeline.guidance``,
``pipeline.postures``, ``backend.storage``, ...) import them from here, so each name is written
once; the page reads them from the service's ``GET /api/spec`` (docs/protocol.md).

Each closed set is a ``Literal`` type (for type checkers and the HTTP schema) and the tuple of its
values (for checks at run time), the tuple read from the type so that the two cannot differ.
Standard library only: a test imports this module in a fresh interpreter and checks that torch,
trimesh and numpy stay unloaded.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Literal, get_args

#: The paper's ablation (Table 2): "rgb_only" fits the fused priors alone; "icp_only" fits them
#: after the depth-constrained ICP; "full" also fits the body-part-segmented point cloud.
Mode = Literal["full", "icp_only", "rgb_only"]
MODES: tuple[Mode, ...] = get_args(Mode)

#: The built-in human-mesh prior providers a request may name: ``auto`` (the capture's priors if
#: it has some, else ``pointcloud``), ``capture`` (the priors the capture carries) or
#: ``pointcloud`` (placed from the point cloud). ``pipeline.registration.providers`` registers them.
PriorsName = Literal["auto", "capture", "pointcloud"]
PRIORS: tuple[PriorsName, ...] = get_args(PriorsName)

#: Guidance availability presets: which scan planes each posture offers
#: (``pipeline.guidance.rules.PRESET_OMISSIONS`` says what each leaves out and why).
Preset = Literal["paper", "reachable", "all"]
PRESETS: tuple[Preset, ...] = get_args(Preset)
DEFAULT_PRESET: Preset = "paper"

#: The files of a registration result (formats in docs/conventions.md), the only names the
#: service's files endpoint serves.
ResultFile = Literal["result.json", "mesh.ply", "labels.npz", "skeleton.json", "targets.json"]
RESULT_FILES: tuple[ResultFile, ...] = get_args(ResultFile)

#: Every posture PIPG knows (docs/conventions.md); ``pipeline.postures`` says how each holds the body.
Posture = Literal["supine", "left_lateral", "right_lateral", "prone", "semi_recumbent", "seated", "standing"]
POSTURES: tuple[Posture, ...] = get_args(Posture)
#: Lying flat on a support: the trunk within about 20° of horizontal.
LYING_POSTURES: tuple[Posture, ...] = ("supine", "left_lateral", "right_lateral", "prone")
#: Trunk raised or upright.
RAISED_POSTURES: tuple[Posture, ...] = ("semi_recumbent", "seated", "standing")

#: Scan plane -> its title, in the conventions' order (docs/conventions.md); the rules
#: (``pipeline.guidance.rules.RULES``) say where each view is taken.
PLANE_TITLES: Mapping[str, str] = MappingProxyType(
    {
        "plax": "Parasternal long axis",
        "psax": "Parasternal short axis",
        "a4c": "Apical four-chamber",
        "sc4c": "Subcostal four-chamber",
        "sc_ivc": "Subcostal inferior vena cava",
        "ssn": "Suprasternal notch",
        "lung_r_ant_upper": "Right anterior upper lung (upper BLUE point)",
        "lung_r_ant_lower": "Right anterior lower lung (lower BLUE point)",
        "lung_l_ant_upper": "Left anterior upper lung (upper BLUE point)",
        "lung_l_ant_lower": "Left anterior lower lung (lower BLUE point)",
        "lung_r_lat": "Right lateral lung (phrenic point)",
        "lung_l_lat": "Left lateral lung (phrenic point)",
        "lung_r_cpa": "Right costophrenic angle (PLAPS point)",
        "lung_l_cpa": "Left costophrenic angle (PLAPS point)",
    }
)
#: Scan planes in the conventions' order.
PLANES: tuple[str, ...] = tuple(PLANE_TITLES)

#: A job's life: queued, running, then one of the terminal states.
JobStateName = Literal["queued", "running", "done", "failed", "cancelled"]
JOB_STATES: tuple[JobStateName, ...] = get_args(JobStateName)
#: The states a job never leaves.
TERMINAL_JOB_STATES: frozenset[JobStateName] = frozenset({"done", "failed", "cancelled"})
#: The states of a job still to finish (a restarted service fails those a previous one left).
ACTIVE_JOB_STATES: tuple[JobStateName, ...] = tuple(s for s in JOB_STATES if s not in TERMINAL_JOB_STATES)

#: A proposed target's state: the expert approves or rejects it (docs/protocol.md).
TargetStateName = Literal["proposed", "approved", "rejected"]
TARGET_STATES: tuple[TargetStateName, ...] = get_args(TargetStateName)

#: What a session's token authorises: the headset's or the expert's requests (docs/protocol.md).
SessionRole = Literal["headset", "expert"]
SESSION_ROLES: tuple[SessionRole, ...] = get_args(SessionRole)
#: Who may decide on a target: a session's roles, or the operator (with the operator token).
Decider = Literal[SessionRole, "operator"]
DECIDERS: tuple[Decider, ...] = get_args(Decider)

#: Largest distance (m) between an expert's adjusted probe position and the proposed one: the
#: probe stays on the patient, near the rule's site. The default of the service's
#: ``max_adjustment_m`` setting, which is what the service enforces and ``GET /api/spec`` reports.
MAX_ADJUSTMENT_M = 0.05

__all__ = [
    "ACTIVE_JOB_STATES",
    "DECIDERS",
    "DEFAULT_PRESET",
    "JOB_STATES",
    "LYING_POSTURES",
    "MAX_ADJUSTMENT_M",
    "MODES",
    "PLANES",
    "PLANE_TITLES",
    "POSTURES",
    "PRESETS",
    "PRIORS",
    "RAISED_POSTURES",
    "RESULT_FILES",
    "SESSION_ROLES",
    "TARGET_STATES",
    "TERMINAL_JOB_STATES",
    "Decider",
    "JobStateName",
    "Mode",
    "Posture",
    "Preset",
    "PriorsName",
    "ResultFile",
    "SessionRole",
    "TargetStateName",
]
