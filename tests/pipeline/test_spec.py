"""The light spec (pipeline/spec.py): nothing heavy to import, and the names the pipeline's modules use."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from pipeline import spec

REPO = Path(__file__).resolve().parents[2]
HEAVY = ("torch", "trimesh", "numpy", "scipy", "cv2")


def test_importing_the_spec_loads_nothing_heavy():
    """The service's schema and the console read the spec; importing it must cost nothing (no torch, no numpy)."""
    code = f"import json, sys, pipeline.spec; print(json.dumps([m for m in {list(HEAVY)!r} if m in sys.modules]))"
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60, check=True)
    assert json.loads(r.stdout) == []


def test_each_closed_set_is_its_literal_types_values():
    from typing import get_args

    sets = [
        (spec.MODES, spec.Mode),
        (spec.PRIORS, spec.PriorsName),
        (spec.PRESETS, spec.Preset),
        (spec.POSTURES, spec.Posture),
        (spec.RESULT_FILES, spec.ResultFile),
        (spec.JOB_STATES, spec.JobStateName),
        (spec.TARGET_STATES, spec.TargetStateName),
        (spec.SESSION_ROLES, spec.SessionRole),
        (spec.DECIDERS, spec.Decider),
    ]
    for values, literal in sets:
        assert values == get_args(literal) and len(set(values)) == len(values)
    assert spec.TERMINAL_JOB_STATES < set(spec.JOB_STATES) and spec.DEFAULT_PRESET in spec.PRESETS
    assert set(spec.ACTIVE_JOB_STATES) == set(spec.JOB_STATES) - spec.TERMINAL_JOB_STATES == {"queued", "running"}
    assert set(spec.SESSION_ROLES) < set(spec.DECIDERS)
    assert set(spec.LYING_POSTURES) | set(spec.RAISED_POSTURES) == set(spec.POSTURES)
    assert spec.PLANES == tuple(spec.PLANE_TITLES) and all(t.strip() for t in spec.PLANE_TITLES.values())


def test_the_pipeline_uses_the_specs_names():
    """Each name is written once: the modules that use them hold the spec's own objects."""
    from pipeline import postures
    from pipeline.guidance import rules
    from pipeline.registration import MODES, pipeline, result

    assert MODES is spec.MODES and pipeline.MODES is spec.MODES and result.FILES is spec.RESULT_FILES
    assert postures.POSTURES is spec.POSTURES and set(postures.FAMILIES) == set(spec.POSTURES)
    assert rules.PLANES is spec.PLANES and tuple(rules.RULES) == spec.PLANES
    assert {p: r.title for p, r in rules.RULES.items()} == dict(spec.PLANE_TITLES)
    assert tuple(rules.AVAILABILITY_PRESETS) == spec.PRESETS and rules.DEFAULT_PRESET == spec.DEFAULT_PRESET
