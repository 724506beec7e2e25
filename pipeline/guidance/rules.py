"""The scan-plane rule table: where each standard view starts and how the probe is held.

Each :class:`ScanPlaneRule` is data: the skeleton landmark (or weighted mix of
landmarks) the probe starts over, how the beam is tilted, where the orientation
marker points relative to the patient's anatomy, and the postures in which the
view is offered. :mod:`pipeline.guidance.placement` turns a rule into a probe
pose on the registered skin; nothing there is specific to one plane.

Directions are given as an :class:`Aim`: toward a skeleton landmark (the beam
of A4C and SC4C aims at the point of the shoulder), toward the same-level point
of a skeleton line (the PLAX beam "toward the spine"), or along a fixed
direction of the thorax frame (x patient left, y cranial, z anterior). Marker
directions are the latter: clock positions relative to the anatomical axes
(PLAX 10:30 "toward the right shoulder", PSAX 1:30 "toward the left shoulder"),
so that the guideline's "PSAX is PLAX rotated 90° clockwise" holds whatever
the body model's shoulder joints. Rotations about the beam are "clockwise as
the operator sees it", looking along the beam into the patient, which is a
right-handed rotation about the probe's +z.

Where a view can be taken at all is part of each rule: ``postures`` lists the
postures (:data:`pipeline.postures.POSTURES`) in which the guideline offers it,
and ``not_offered`` says, for every other posture, why not. Nothing defaults: a
posture added to PIPG must be decided rule by rule (a rule that names neither is
refused). Which of those views a setup offers is configuration
(:data:`AVAILABILITY_PRESETS`): the paper's setup could not reach A4C and the
left costophrenic view in left lateral decubitus, which is the ``"paper"``
preset. :func:`not_offered` gives the reason for every plane a posture and a
preset leave out, so that a caller receiving few or no targets can say why.

Postures beyond the paper's (the rules' ``postures``/``not_offered``; docs/guidance.md):

- ``semi_recumbent`` (head of bed raised 30–60°, the usual position of an ICU patient):
  the supine set. The windows are the same anatomy with the trunk raised; the subcostal
  window may be harder (the hips are flexed) and IVC size and collapsibility are referenced
  to a supine patient (ASE/EACVI chamber quantification, Lang et al., J Am Soc Echocardiogr
  2015;28:1–39: the IVC "measured in the subcostal view with the patient in the supine
  position"), but both are taken semi-recumbent in ICU practice, so they are offered.
  Lung: for a pneumothorax "the supine or semi recumbent position should be used", and "the
  semi recumbent or supine position can be used when looking for interstitial syndrome and
  consolidation" (pocus.sg lung module, "Patient position",
  https://pocus.sg/topic/patient-position-2).
- ``seated`` / ``standing``: the parasternal (PLAX, PSAX) and apical windows are obtained with
  the patient sitting, leaning slightly forward and to the left (like the left lateral
  decubitus, this brings the heart against the chest wall); the suprasternal window with the
  neck extended (POCUS practice; we cite no guideline sentence for it). The subcostal windows
  (SC4C, SC IVC) are not offered: seated, with the hips flexed the abdomen bunches up under
  the costal margin and the probe cannot be laid nearly flat under it as the rule requires;
  standing, the abdominal wall is tense; and an upright IVC cannot be read against reference
  values taken supine (Lang et al. 2015, above). Lung: "in well patients, the sitting position
  can be used. This allows for easy access to the front and back of the chest", and for an
  effusion "scan the bases of the lungs in the sitting or semi recumbent position" (pocus.sg,
  "Patient position"): the anterior and lateral BLUE points and the costophrenic point
  (posterior axillary line) are offered. (Lichtenstein's PLAPS point proper is a supine construct, the probe pushed
  against the bed; the rules' ``lung_*_cpa`` site is the anatomical lower lung border on the posterior
  axillary line, which is free seated or standing.)
- ``prone``: no cardiac window. The precordium, the epigastrium and the jugular notch lie
  against the bed; prone transthoracic echo has been reported only after repositioning the
  patient (swimmer's position with the left arm raised, or a cushion under the left
  hemithorax) with the probe slid between the chest and the mattress (Gibson et al., Crit
  Care Explor 2020;2:e0179; apical-subcostal protocol, Cardiovasc Ultrasound 2024,
  doi:10.1186/s12947-024-00326-y), which these rules do not describe. The anterior lung
  points are on the bed. The lateral (midaxillary) and costophrenic (posterior axillary)
  points face sideways and up, clear of the bed: they stay reachable (our reading of the
  geometry; the arms lie along the sides as they do supine).

Guideline sources: University of Toronto PIE FoCUS and lung POCUS modules
(``uoftpiefocus2020``, ``uoftpiepocus2013`` in the paper), the ASE guideline for
the comprehensive transthoracic examination (Mitchell et al., J Am Soc
Echocardiogr 2019;32:1–64) for the suprasternal window, and Lichtenstein's BLUE
protocol for the lung points (Lichtenstein, "BLUE-protocol and FALLS-protocol",
Chest 2015;147:1659–1670).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from pipeline.errors import PipgError
from pipeline.postures import POSTURES
from pipeline.spec import DEFAULT_PRESET, PLANE_TITLES, PLANES, PRESETS


class GuidanceError(PipgError, ValueError):
    """A guidance request names an unknown plane, posture or preset, or its inputs are malformed."""


@dataclass(frozen=True)
class Aim:
    """A direction in the patient's anatomy, resolved at the probe's contact point.

    Exactly one of:
        landmark: Toward this skeleton landmark (e.g. ``"right_acromion"``, the point of the shoulder).
        line: Toward the point of this skeleton polyline at the contact point's level along the
            thoracic long axis (e.g. ``"spine"``: "toward the spine").
        direction: Along this (3,) direction of the thorax frame (x left, y cranial, z anterior).
    """

    landmark: str | None = None
    line: str | None = None
    direction: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        if sum(v is not None for v in (self.landmark, self.line, self.direction)) != 1:
            raise GuidanceError("an Aim needs exactly one of landmark, line or direction")

    def describe(self) -> str:
        """In words; frontal-plane directions as a clock position (12 cephalad, 3 the patient's left)."""
        if self.landmark is not None:
            if self.landmark.endswith("_acromion"):
                return f"toward the {self.landmark.split('_')[0]} shoulder (acromion)"
            return f"toward the {self.landmark.replace('_', ' ')}"
        if self.line is not None:
            return f"toward the {self.line.replace('_', ' ')}"
        hours = self.clock_hours()
        if hours is not None:
            return f"at {clock_position(hours)}"
        d = np.asarray(self.direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        return f"along thorax ({d[0]:.2f}, {d[1]:.2f}, {d[2]:.2f})"

    def clock_hours(self) -> float | None:
        """A frontal-plane direction as hours on the chest's clock, in [0, 12) (None for other aims)."""
        if self.direction is None:
            return None
        d = np.asarray(self.direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        if abs(d[2]) >= 1e-9:
            return None
        return float((np.degrees(np.arctan2(d[0], d[1])) / 30.0) % 12)


def clock_position(hours: float) -> str:
    """Hours on the chest's clock as ``"H:MM"`` (0 reads 12:00)."""
    minutes = int(round((hours % 12) * 60)) % 720
    h, m = divmod(minutes, 60)
    return f"{h or 12}:{m:02d}"


#: Common aims. Marker directions are clock positions on the chest as the operator faces it,
#: 12 o'clock cephalad and 3 o'clock the patient's left (thorax frame, x left, y cranial).
CEPHALAD = Aim(direction=(0.0, 1.0, 0.0))  # 12 o'clock
CAUDAL = Aim(direction=(0.0, -1.0, 0.0))
PATIENT_LEFT = Aim(direction=(1.0, 0.0, 0.0))  # 3 o'clock
RIGHT_SHOULDER = Aim(direction=(-1.0, 1.0, 0.0))  # 10:30, up and to the patient's right
LEFT_SHOULDER = Aim(direction=(1.0, 1.0, 0.0))  # 1:30
LEFT_AXILLA = Aim(direction=(1.0, 0.577, 0.0))  # 2 o'clock, out toward the left armpit


@dataclass(frozen=True)
class ScanPlaneRule:
    """One anatomy-referenced rule mapping skeleton landmarks to an initial probe pose.

    Attributes:
        plane: Scan-plane name (docs/conventions.md).
        title: Human-readable view name.
        landmarks: ((name, weight), ...) skeleton landmarks whose weighted mean (weights sum to 1)
            is projected to the skin along the outward thoracic normal.
        beam_toward: Where the beam leans (None: along the inward reference normal).
        beam_tilt: Angle (rad) between the beam and the inward reference normal, leaning toward
            ``beam_toward``; None aims the beam exactly at ``beam_toward``.
        tilt_reference: ``"skin"`` (the probe-footprint-averaged skin normal) or ``"thorax"`` (the
            outward thoracic normal at the landmark; for sites where the skin normal is ill-defined,
            like the jugular notch).
        marker_toward: Where the orientation marker (+y of the probe) points, projected onto the
            probe face.
        rotate_from: Plane whose pose this rule rotates about the beam (same site and beam), or None.
        rotation: That rotation (rad), clockwise as the operator sees it (right-handed about +z).
        postures: Postures in which the guideline offers the view at all (required: no default, so
            that a posture added to :data:`POSTURES` is never claimed silently).
        not_offered: ((posture, reason), ...) for every other posture of :data:`POSTURES`: why the
            view cannot be taken there. Each posture is in exactly one of the two.
        description: The rule in words (what :attr:`ProbeTarget.rule` carries).
        source: Guideline source.
        expected_view: What the ultrasound image shows when the probe is right, in a clinician's words
            (the console shows it before an approval, so that the expert knows what the novice should see).
    """

    plane: str
    title: str
    landmarks: tuple[tuple[str, float], ...]
    beam_toward: Aim | None
    beam_tilt: float | None
    marker_toward: Aim | None
    description: str
    source: str
    postures: tuple[str, ...]
    expected_view: str
    not_offered: tuple[tuple[str, str], ...] = ()
    tilt_reference: str = "skin"
    rotate_from: str | None = None
    rotation: float = 0.0

    def __post_init__(self) -> None:
        w = np.array([v for _, v in self.landmarks], dtype=np.float64)
        if not len(w) or (w < 0).any() or abs(w.sum() - 1.0) > 1e-9:
            raise GuidanceError(f"rule {self.plane!r}: landmark weights must be non-negative and sum to 1")
        if self.tilt_reference not in ("skin", "thorax"):
            raise GuidanceError(f"rule {self.plane!r}: tilt_reference must be 'skin' or 'thorax'")
        if self.rotate_from is None and self.marker_toward is None:
            raise GuidanceError(f"rule {self.plane!r}: needs marker_toward or rotate_from")
        if not self.expected_view.strip():
            raise GuidanceError(f"rule {self.plane!r}: needs the view it expects (expected_view)")
        if self.beam_tilt is not None and not 0.0 <= self.beam_tilt < np.pi / 2:
            raise GuidanceError(f"rule {self.plane!r}: beam_tilt must be in [0, 90°)")
        excluded = [p for p, _ in self.not_offered]
        bad = [p for p in (*self.postures, *excluded) if p not in POSTURES]
        if bad:
            raise GuidanceError(f"rule {self.plane!r}: unknown postures {bad}")
        both = sorted(set(self.postures) & set(excluded))
        if both or len(set(self.postures)) != len(self.postures) or len(set(excluded)) != len(excluded):
            raise GuidanceError(f"rule {self.plane!r}: a posture is listed twice (offered and not offered: {both})")
        if any(not str(reason).strip() for _, reason in self.not_offered):
            raise GuidanceError(f"rule {self.plane!r}: every posture not offered needs a reason")
        undecided = [p for p in POSTURES if p not in self.postures and p not in excluded]
        if undecided:
            raise GuidanceError(
                f"rule {self.plane!r}: postures {undecided} are neither offered nor given a reason in not_offered"
            )

    @property
    def landmark(self) -> str:
        """The landmark name, or the names joined by ``+`` for a weighted combination."""
        return "+".join(n for n, _ in self.landmarks)

    @property
    def landmark_weights(self) -> Mapping[str, float]:
        return MappingProxyType(dict(self.landmarks))

    def why_not(self, posture: str) -> str | None:
        """Why the view is not offered in ``posture`` (None where it is)."""
        return dict(self.not_offered).get(posture)


def _deg(d: float) -> float:
    return float(np.deg2rad(d))


# --- Where each view can be taken at all (sources: the module docstring; docs/guidance.md) ----------
# Listed by name, never derived from POSTURES, so that a new posture is a decision, not a default.
_WINDOWS_FREE = ("supine", "left_lateral", "right_lateral", "semi_recumbent", "seated", "standing")
_SUBCOSTAL = ("supine", "left_lateral", "right_lateral", "semi_recumbent")
_EVERY_POSTURE = ("supine", "left_lateral", "right_lateral", "prone", "semi_recumbent", "seated", "standing")
_PRONE_PRECORDIUM = (
    "prone: the precordium lies against the bed; prone transthoracic echo needs the patient repositioned "
    "(swimmer's position, a cushion under the left hemithorax) and the probe slid under the chest, which "
    "this rule does not describe"
)
_PRONE_EPIGASTRIUM = "prone: the epigastrium (the subxiphoid site) lies against the bed"
_SEATED_SUBCOSTAL = (
    "seated: with the hips flexed the abdomen bunches up under the costal margin (more so leaning forward, as "
    "the parasternal and apical windows want), so the probe cannot be laid nearly flat under it"
)
_STANDING_SUBCOSTAL = (
    "standing: the upright abdominal wall is tense and the probe cannot be laid nearly flat under the costal "
    "margin; the subcostal window is taken lying"
)
_UPRIGHT_IVC = (
    "; an upright IVC cannot be read against the IVC reference values, which are taken supine (Lang et al., JASE 2015)"
)
_PRONE_NOTCH = "prone: the jugular notch faces the bed and the neck cannot be extended over it"
_PRONE_ANTERIOR_LUNG = "prone: the anterior chest lies against the bed"
_CARDIAC_NOT_OFFERED = (("prone", _PRONE_PRECORDIUM),)


def _lung(
    plane: str,
    landmarks: tuple[tuple[str, float], ...],
    site: str,
    source: str,
    postures: tuple[str, ...],
    not_offered: tuple[tuple[str, str], ...] = (),
    expected_view: str = "",
) -> ScanPlaneRule:
    return ScanPlaneRule(
        plane=plane,
        title=PLANE_TITLES[plane],
        landmarks=landmarks,
        beam_toward=None,
        beam_tilt=0.0,
        marker_toward=CEPHALAD,
        description=f"{site}; longitudinal, marker cephalad, beam perpendicular to the pleura",
        source=source,
        postures=postures,
        not_offered=not_offered,
        expected_view=expected_view or _PLEURA_VIEW,
    )


_PLEURA_VIEW = (
    "two rib shadows with the bright pleural line between them, about 0.5 cm deeper than the ribs (the bat "
    "sign); the pleura sliding with each breath and A-lines repeating it below"
)
_BLUE = "Lichtenstein's BLUE protocol (Chest 2015;147:1659); U of T PIE lung POCUS"
_PLAX_SITE = (
    ("ics3_left_sternal_border", 0.25),
    ("ics3_left_parasternal", 0.25),
    ("ics4_left_sternal_border", 0.25),
    ("ics4_left_parasternal", 0.25),
)


def _side_rules(side: str) -> list[ScanPlaneRule]:
    s = side[0]
    name = "right" if side == "right" else "left"
    return [
        _lung(
            f"lung_{s}_ant_upper",
            ((f"ics2_{side}_midclavicular", 1.0),),
            f"{name} 2nd intercostal space, midclavicular line",
            _BLUE + ": the upper BLUE point lies in the middle of the upper hand placed below the clavicle",
            _WINDOWS_FREE,
            (("prone", _PRONE_ANTERIOR_LUNG),),
        ),
        _lung(
            f"lung_{s}_ant_lower",
            ((f"ics5_{side}_midclavicular", 0.5), (f"ics5_{side}_anterior_axillary", 0.5)),
            f"{name} 5th intercostal space between the midclavicular and anterior axillary lines",
            _BLUE + ": the lower BLUE point lies in the middle of the lower palm",
            _WINDOWS_FREE,
            (("prone", _PRONE_ANTERIOR_LUNG),),
        ),
    ]


def _build_rules() -> dict[str, ScanPlaneRule]:
    r = [
        ScanPlaneRule(
            plane="plax",
            title=PLANE_TITLES["plax"],
            landmarks=_PLAX_SITE,
            beam_toward=Aim(line="spine"),
            beam_tilt=None,
            marker_toward=RIGHT_SHOULDER,
            description=(
                "left sternal border, 3rd-4th intercostal space; beam toward the spine; marker toward the right "
                "shoulder (10:30)"
            ),
            source="U of T PIE FoCUS (PLAX): left sternal border, 3rd-4th ICS, indicator to the right shoulder",
            expected_view=(
                "the left ventricle's long axis across the screen: the RV outflow tract in the near field, the septum "
                "and the LV posterior wall, the mitral and aortic valves, the aortic root and the left atrium"
            ),
            postures=_WINDOWS_FREE,
            not_offered=_CARDIAC_NOT_OFFERED,
        ),
        ScanPlaneRule(
            plane="psax",
            title=PLANE_TITLES["psax"],
            landmarks=_PLAX_SITE,
            beam_toward=Aim(line="spine"),
            beam_tilt=None,
            marker_toward=None,
            rotate_from="plax",
            rotation=_deg(90.0),
            description="PLAX window rotated 90° clockwise; marker toward the left shoulder (1:30)",
            source="U of T PIE FoCUS (PSAX): from PLAX rotate 90° clockwise, indicator to the left shoulder",
            expected_view=(
                "the left ventricle in cross-section, a ring with two papillary muscles, the RV a crescent beside it; "
                "tilting finds the mitral 'fish mouth' and the aortic valve's three cusps"
            ),
            postures=_WINDOWS_FREE,
            not_offered=_CARDIAC_NOT_OFFERED,
        ),
        ScanPlaneRule(
            plane="a4c",
            title=PLANE_TITLES["a4c"],
            landmarks=(("pmi", 1.0),),
            beam_toward=Aim(landmark="right_acromion"),
            beam_tilt=_deg(30.0),
            marker_toward=LEFT_AXILLA,
            description=(
                "point of maximal impulse (5th ICS, midclavicular); beam tilted ~30° toward the right shoulder; "
                "marker toward the left axilla (2 o'clock)"
            ),
            source=(
                "U of T PIE FoCUS (A4C): apex at the PMI, indicator to the left axilla, "
                "beam aimed at the right shoulder"
            ),
            expected_view=(
                "all four chambers with the apex at the top: the septum running down the middle, the left ventricle "
                "and atrium on the screen's right, the mitral and tricuspid valves"
            ),
            postures=_WINDOWS_FREE,
            not_offered=_CARDIAC_NOT_OFFERED,
        ),
        ScanPlaneRule(
            plane="sc4c",
            title=PLANE_TITLES["sc4c"],
            landmarks=(("subxiphoid", 1.0),),
            beam_toward=Aim(landmark="left_acromion"),
            beam_tilt=_deg(75.0),
            marker_toward=PATIENT_LEFT,
            description=(
                "just below the xiphoid; probe nearly flat (~15° to the abdominal wall), beam toward the left "
                "shoulder; marker to the patient's left"
            ),
            source=(
                "U of T PIE FoCUS (subcostal): subxiphoid, probe flat on the abdomen, aim at the left shoulder, "
                "indicator to the patient's left"
            ),
            expected_view=(
                "the four chambers seen through the liver: the liver in the near field, the right ventricle nearest "
                "to it, the septum oblique; the pericardium around the heart"
            ),
            postures=_SUBCOSTAL,
            not_offered=(
                ("prone", _PRONE_EPIGASTRIUM),
                ("seated", _SEATED_SUBCOSTAL),
                ("standing", _STANDING_SUBCOSTAL),
            ),
        ),
        ScanPlaneRule(
            plane="sc_ivc",
            title=PLANE_TITLES["sc_ivc"],
            landmarks=(("subxiphoid", 1.0),),
            beam_toward=CEPHALAD,
            beam_tilt=_deg(30.0),
            marker_toward=CEPHALAD,
            description=(
                "just below the xiphoid; SC4C rotated 90° counter-clockwise, marker cephalad; beam tilted ~30° "
                "cranially through the liver"
            ),
            source="U of T PIE FoCUS (IVC): from the subcostal view rotate 90° counter-clockwise, indicator cephalad",
            expected_view=(
                "the inferior vena cava along its length through the liver, entering the right atrium, with a hepatic "
                "vein joining it; its diameter is read 1-2 cm from the atrium"
            ),
            postures=_SUBCOSTAL,
            not_offered=(
                ("prone", _PRONE_EPIGASTRIUM),
                ("seated", _SEATED_SUBCOSTAL + _UPRIGHT_IVC),
                ("standing", _STANDING_SUBCOSTAL + _UPRIGHT_IVC),
            ),
        ),
        ScanPlaneRule(
            plane="ssn",
            title=PLANE_TITLES["ssn"],
            landmarks=(("jugular_notch", 1.0),),
            beam_toward=CAUDAL,
            beam_tilt=_deg(60.0),
            tilt_reference="thorax",
            marker_toward=LEFT_SHOULDER,
            description=(
                "in the jugular notch; beam directed caudally behind the manubrium; marker toward the left shoulder"
            ),
            source=(
                "ASE comprehensive TTE guideline (2019), suprasternal window: transducer in the notch aimed "
                "inferiorly, indicator toward the left shoulder"
            ),
            expected_view=(
                "the aortic arch in its long axis with the brachiocephalic, left common carotid and left subclavian "
                "arteries leaving it, the right pulmonary artery in cross-section below it"
            ),
            postures=_WINDOWS_FREE,
            not_offered=(("prone", _PRONE_NOTCH),),
        ),
        *_side_rules("right"),
        *_side_rules("left"),
    ]
    for side in ("right", "left"):
        s = side[0]
        r.append(
            _lung(
                f"lung_{s}_lat",
                ((f"lung_border_{side}_midaxillary", 1.0),),
                f"{side} midaxillary line at the lower lung border (8th rib)",
                _BLUE + ": the phrenic point is where the lower edge of the lower hand (the diaphragm) meets "
                "the midaxillary line",
                _EVERY_POSTURE,
                expected_view=(
                    "the pleural line between rib shadows and, at its lower end, the diaphragm with the liver or "
                    "the spleen below it; the lung sliding down over them with each breath (the curtain sign)"
                ),
            )
        )
    for side in ("right", "left"):
        s = side[0]
        r.append(
            _lung(
                f"lung_{s}_cpa",
                ((f"lung_border_{side}_posterior_axillary", 1.0),),
                f"{side} posterior axillary line at the lower lung border (9th rib), over the costophrenic recess",
                _BLUE + ": the costophrenic recess lies at the lower lung border on the posterior axillary line; "
                "the PLAPS point is on the same line at the lower BLUE point's level, a few cm higher",
                _EVERY_POSTURE,
                expected_view=(
                    "the costophrenic recess above the diaphragm, with the curtain sign in a normal lung; an "
                    "effusion is dark above the diaphragm, a consolidation looks like tissue (PLAPS)"
                ),
            )
        )
    order = {p: i for i, p in enumerate(PLANES)}
    r.sort(key=lambda x: order[x.plane])
    assert [x.plane for x in r] == list(PLANES)
    return {x.plane: x for x in r}


#: The rule of every scan plane, keyed and ordered as in docs/conventions.md.
RULES: Mapping[str, ScanPlaneRule] = MappingProxyType(_build_rules())


#: The marker's clock positions the rules use, in words (the patient's sides: as the console names them).
_CLOCK_WORDS: Mapping[str, str] = MappingProxyType(
    {
        "12:00": "cephalad, toward the head",
        "1:30": "toward the patient's left shoulder",
        "2:00": "toward the patient's left axilla",
        "3:00": "to the patient's left",
        "6:00": "caudal, toward the feet",
        "9:00": "to the patient's right",
        "10:30": "toward the patient's right shoulder",
    }
)


def marker_clock(plane: str) -> str:
    """Where a plane's orientation marker points, as a clock position on the chest (12 cephalad, 3 the
    patient's left, as the operator faces the chest); a rotated plane from its base plane's marker.

    Raises:
        GuidanceError: unknown plane, or a marker aim out of the frontal plane.
    """
    rule = RULES.get(plane)
    if rule is None:
        raise GuidanceError(f"unknown scan plane {plane!r}; planes: {', '.join(RULES)}")
    if rule.rotate_from is not None:
        base = marker_clock(rule.rotate_from)
        h, m = (int(x) for x in base.split(":"))
        # Clockwise as the operator sees it: the clock's own direction.
        return clock_position(h + m / 60.0 + np.degrees(rule.rotation) / 30.0)
    assert rule.marker_toward is not None  # __post_init__: a rule that rotates no other has a marker aim
    hours = rule.marker_toward.clock_hours()
    if hours is None:
        raise GuidanceError(f"rule {plane!r}: its marker aim is not a clock position")
    return clock_position(hours)


def marker_description(plane: str) -> str:
    """The orientation marker's direction in words with its clock position, e.g. ``"toward the
    patient's right shoulder (10:30)"``."""
    clock = marker_clock(plane)
    words = _CLOCK_WORDS.get(clock)
    return f"{words} ({clock})" if words else f"at {clock} on the chest's clock"


_PAPER_LEFT_LATERAL = "not offered in the paper's left lateral decubitus: out of reach in its setup (Lee et al. 2026)"
_PAPER_RIGHT_LATERAL = "not in the paper (no right lateral posture): mirrors its left costophrenic omission"


def _dependent(side: str) -> str:
    return f"the {side} lateral chest wall is the dependent side, against the bed, in {side} lateral decubitus"


_NOTHING_MORE: dict[str, str] = {}
_OMISSIONS: dict[str, dict[str, dict[str, str]]] = {
    "paper": {
        "supine": _NOTHING_MORE,
        "left_lateral": {"a4c": _PAPER_LEFT_LATERAL, "lung_l_cpa": _PAPER_LEFT_LATERAL},
        "right_lateral": {"lung_r_cpa": _PAPER_RIGHT_LATERAL},
        "prone": _NOTHING_MORE,
        "semi_recumbent": _NOTHING_MORE,
        "seated": _NOTHING_MORE,
        "standing": _NOTHING_MORE,
    },
    "reachable": {
        "supine": _NOTHING_MORE,
        "left_lateral": {"lung_l_lat": _dependent("left"), "lung_l_cpa": _dependent("left")},
        "right_lateral": {"lung_r_lat": _dependent("right"), "lung_r_cpa": _dependent("right")},
        "prone": _NOTHING_MORE,
        "semi_recumbent": _NOTHING_MORE,
        "seated": _NOTHING_MORE,
        "standing": _NOTHING_MORE,
    },
    "all": {p: _NOTHING_MORE for p in POSTURES},  # by definition: nothing beyond the rules' own reasons
}
if tuple(_OMISSIONS) != PRESETS:  # the spec names the presets a request may choose, in this order
    raise GuidanceError(f"availability presets {list(_OMISSIONS)} differ from pipeline.spec.PRESETS {list(PRESETS)}")
for _name, _by_posture in _OMISSIONS.items():
    if set(_by_posture) != set(POSTURES):
        _missing = sorted(set(POSTURES).difference(_by_posture))
        raise GuidanceError(f"availability preset {_name!r} does not decide the postures {_missing}")
    for _posture, _planes in _by_posture.items():
        # A preset leaves out only views the rules offer there, each with a reason.
        if not all(_posture in RULES[n].postures and str(r).strip() for n, r in _planes.items()):
            raise GuidanceError(
                f"availability preset {_name!r}, {_posture}: omits a view the rules do not offer, or gives no reason"
            )

#: Preset name -> posture -> {plane: reason} the preset leaves out, on top of the rules' own
#: ``not_offered``. Every preset decides every posture (an empty mapping: nothing more left out), so a
#: posture added to POSTURES fails here until someone decides it.
#:
#: - ``"paper"`` (default): the paper's pilot, which has supine and left lateral decubitus only. In left
#:   lateral decubitus A4C and the left costophrenic view were out of reach in its setup. The paper has
#:   no right lateral posture; we mirror its costophrenic omission there (the dependent right
#:   costophrenic view). For the postures it did not study (prone, semi-recumbent, seated, standing)
#:   there is nothing of the paper's to reproduce, and a default that offered nothing would leave a
#:   novice without guidance in the ICU's usual semi-recumbent position: the preset offers what the
#:   rules allow there, as ``"reachable"`` does.
#: - ``"reachable"``: every view the rules allow except those on the dependent side's lateral chest
#:   wall (lateral and costophrenic lung points), which lie against the bed in lateral decubitus.
#:   Nothing more in the other postures: the rules already leave out what lies against the bed prone,
#:   and a semi-recumbent, seated or standing patient's lateral chest walls are free.
#: - ``"all"``: every view in every posture its rule allows.
PRESET_OMISSIONS: Mapping[str, Mapping[str, Mapping[str, str]]] = MappingProxyType(
    {
        name: MappingProxyType({posture: MappingProxyType(dict(by_posture[posture])) for posture in POSTURES})
        for name, by_posture in _OMISSIONS.items()
    }
)


def _offered(omit: Mapping[str, Mapping[str, str]]) -> Mapping[str, tuple[str, ...]]:
    return MappingProxyType(
        {p: tuple(n for n, r in RULES.items() if p in r.postures and n not in omit[p]) for p in POSTURES}
    )


#: Preset name -> posture -> offered planes (in RULES order): the rules' postures less the preset's
#: omissions (:data:`PRESET_OMISSIONS`). A posture may offer no plane at all under some preset:
#: :func:`planes_for` then returns ``()``, :func:`~pipeline.guidance.placement.place_probes` no target,
#: and :func:`not_offered` says why.
AVAILABILITY_PRESETS: Mapping[str, Mapping[str, tuple[str, ...]]] = MappingProxyType(
    {name: _offered(omit) for name, omit in PRESET_OMISSIONS.items()}
)


def rule_landmarks(planes: tuple[str, ...] = PLANES) -> frozenset[str]:
    """Skeleton landmark names the rules of ``planes`` read (sites and aims): what a backend must provide."""
    out: set[str] = set()
    for p in planes:
        r = RULES[p]
        out.update(n for n, _ in r.landmarks)
        out.update(a.landmark for a in (r.beam_toward, r.marker_toward) if a is not None and a.landmark is not None)
    return frozenset(out)


def rule_lines(planes: tuple[str, ...] = PLANES) -> frozenset[str]:
    """Skeleton line names the rules of ``planes`` aim at (e.g. ``spine``)."""
    return frozenset(
        a.line
        for p in planes
        for a in (RULES[p].beam_toward, RULES[p].marker_toward)
        if a is not None and a.line is not None
    )


def planes_for(posture: str, preset: str = DEFAULT_PRESET) -> tuple[str, ...]:
    """The planes offered in ``posture`` under ``preset``, in RULES order.

    Raises:
        GuidanceError: for an unknown posture or preset.
    """
    if preset not in AVAILABILITY_PRESETS:
        raise GuidanceError(f"unknown availability preset {preset!r}; choose one of {', '.join(AVAILABILITY_PRESETS)}")
    if posture not in POSTURES:
        raise GuidanceError(f"unknown posture {posture!r}; choose one of {', '.join(POSTURES)}")
    return AVAILABILITY_PRESETS[preset][posture]


def not_offered(posture: str, preset: str = DEFAULT_PRESET) -> Mapping[str, str]:
    """Plane -> why it is not offered in ``posture`` under ``preset``, for every plane :func:`planes_for`
    leaves out (RULES order): the rule's own reason, else the preset's.

    What a caller shows when a posture gets few or no targets (prone offers no cardiac view at all).

    Raises:
        GuidanceError: for an unknown posture or preset.
    """
    offered = planes_for(posture, preset)
    out: dict[str, str] = {}
    for plane, rule in RULES.items():
        if plane in offered:
            continue
        reason = rule.why_not(posture)
        out[plane] = reason if reason is not None else f"preset {preset!r}: {PRESET_OMISSIONS[preset][posture][plane]}"
    return MappingProxyType(out)


__all__ = [
    "AVAILABILITY_PRESETS",
    "Aim",
    "DEFAULT_PRESET",
    "GuidanceError",
    "PLANES",
    "POSTURES",
    "PRESET_OMISSIONS",
    "RULES",
    "ScanPlaneRule",
    "not_offered",
    "planes_for",
    "rule_landmarks",
    "rule_lines",
]
