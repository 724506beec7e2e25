"""The console's fixed colours: body parts, target states, anatomy (documented in docs/console.md).

Fixed rather than generated so that a colour means the same part in every session,
screenshot and document. Left limbs are greens and oranges, right limbs purples and
browns (three shades per limb), so the patient's sides stay
distinguishable at a glance.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import numpy as np

from pipeline.body import PART_NAMES

RGB = tuple[int, int, int]

#: One colour per body part of :data:`pipeline.body.PART_NAMES`.
PART_COLORS: Mapping[str, RGB] = MappingProxyType(
    {
        "head": (237, 201, 72),
        "neck": (255, 157, 167),
        "upper_torso": (78, 121, 167),
        "lower_torso": (118, 183, 178),
        "left_upper_arm": (89, 161, 79),
        "right_upper_arm": (176, 122, 161),
        "left_forearm": (140, 200, 110),
        "right_forearm": (205, 160, 200),
        "left_hand": (50, 110, 45),
        "right_hand": (120, 70, 110),
        "left_thigh": (242, 142, 43),
        "right_thigh": (156, 117, 95),
        "left_calf": (250, 190, 120),
        "right_calf": (196, 160, 140),
        "left_foot": (190, 100, 20),
        "right_foot": (110, 80, 60),
    }
)
#: Points no body part claimed (the bed, the room, stray depth).
UNLABELLED: RGB = (150, 150, 150)
#: How the scene draws unlabelled points once the cloud is segmented (lighter, to recede).
BACKGROUND: RGB = (200, 200, 200)

#: Probe colours by target state (docs/protocol.md target states).
STATE_COLORS: Mapping[str, RGB] = MappingProxyType(
    {
        "proposed": (245, 166, 35),  # amber: awaiting the expert
        "approved": (46, 170, 85),  # green: sent to the headset
        "rejected": (200, 64, 64),  # red: will not be shown to the operator
    }
)
#: The adjusted probe while the expert moves it (a colour no target state uses).
ADJUSTED: RGB = (60, 140, 255)
#: Marker axis, fitted body and anatomy. A probe's beam takes its state's colour. The bones are dark and
#: saturated: seen through the light, translucent skin, ivory or tan bone (as anatomy atlases draw it)
#: all but vanished, so that the clavicles and the spine could not be told apart from the skin.
MARKER: RGB = (230, 40, 160)
BODY: RGB = (232, 190, 160)
PRIOR: RGB = (120, 170, 230)
CAMERA: RGB = (70, 70, 90)
BONE: RGB = (28, 52, 120)
CARTILAGE: RGB = (0, 100, 92)
SPINE: RGB = (92, 34, 120)
SKIN_LINE: RGB = (90, 90, 200)
LANDMARK: RGB = (200, 30, 30)
#: Intercostal and lung-border reference points (with the skin lines).
REFERENCE_POINT: RGB = (110, 110, 210)

_TABLE = np.array([PART_COLORS[n] for n in PART_NAMES] + [UNLABELLED], dtype=np.uint8)


def part_colors(labels: np.ndarray) -> np.ndarray:
    """(N,3) uint8 colours for (N,) part indices into PART_NAMES; -1 (or any index out of range) is grey."""
    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    idx = np.where((labels >= 0) & (labels < len(PART_NAMES)), labels, len(PART_NAMES))
    return _TABLE[idx]


def state_color(state: str) -> RGB:
    """The probe colour of a target state; an unknown state is drawn grey."""
    return STATE_COLORS.get(state, UNLABELLED)


def hex_color(rgb: RGB) -> str:
    """``#rrggbb`` for the web page and the docs."""
    return "#{:02x}{:02x}{:02x}".format(*rgb)
