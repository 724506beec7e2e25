"""What the service makes of a registration's quality assessment (``result.json``'s ``quality``).

The pipeline checks its own fit (free-space violations, explained points, part coverage,
left/right consistency, a plausible support, a clear posture) and writes the verdict into
``result.json`` as ``"quality": {"ok", "reasons", <measured terms>..., "thresholds"}``.
The service passes it on, normalised, wherever a client reads a registration (the job
result, the session's registrations, ``GET .../targets``), and refuses to approve a
target of a registration whose check failed unless the expert overrides it explicitly
(:mod:`backend.approvals`).

Normalisation, so that a client only ever tests ``ok``:

- no ``quality`` (a result written before the check existed) or ``null`` (``rgb_only``
  mode: the check needs the point cloud): ``ok`` true, ``assessed`` false, no reasons:
  such a registration behaves as it always did;
- a ``quality`` whose ``ok`` is not a boolean, or a ``result.json`` that cannot be read:
  ``ok`` false with a reason saying so. Why: an approval sends a probe pose to a patient,
  so a verdict that cannot be read must not pass for a good one;
- ``ok`` false without reasons gets one, so that the warning is never empty.

Result directories never change once stored, so the normalised verdict is cached per
directory (the page and the console ask for it every second).
"""

from __future__ import annotations

import copy
import functools
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

#: Longest override reason an approval accepts (characters): enough for a sentence or two
#: in the audit log, short enough that a pasted document is refused.
MAX_OVERRIDE_REASON = 500

_NOT_ASSESSED: dict[str, Any] = {"ok": True, "assessed": False, "reasons": []}


def normalize_quality(raw: Any) -> dict[str, Any]:
    """The served form of ``result.json``'s ``quality`` value (None: absent or null, not assessed).

    Returns:
        ``{"ok": bool, "assessed": bool, "reasons": [str], ...}`` plus the pipeline's measured
        terms (``visible_distance_mm``, ``free_space_violation``, ``thresholds``...) as written.
    """
    if raw is None:
        return copy.deepcopy(_NOT_ASSESSED)
    if not isinstance(raw, Mapping):
        return {
            "ok": False,
            "assessed": True,
            "reasons": [f"the registration's quality assessment is unreadable (a {type(raw).__name__}, not an object)"],
        }
    out = {k: v for k, v in raw.items() if k not in ("ok", "assessed", "reasons")}
    reasons = raw.get("reasons")
    reasons = [str(r) for r in reasons] if isinstance(reasons, list) else []
    ok = raw.get("ok")
    if not isinstance(ok, bool):
        ok = False
        reasons.append(f"the registration's quality assessment has no true/false verdict (ok = {ok!r:.40})")
    if not ok and not reasons:
        reasons.append("the registration's quality check failed (it gave no reason)")
    return {"ok": ok, "assessed": True, "reasons": reasons, **out}


@functools.lru_cache(maxsize=512)
def _quality_at(result_json: str) -> dict[str, Any]:
    try:
        doc = json.loads(Path(result_json).read_text())
    except (OSError, ValueError) as e:
        return {
            "ok": False,
            "assessed": False,
            "reasons": [
                f"the registration's result.json cannot be read ({type(e).__name__}), so its quality is unknown"
            ],
        }
    if not isinstance(doc, Mapping):
        return {
            "ok": False,
            "assessed": False,
            "reasons": ["the registration's result.json is not a JSON object, so its quality is unknown"],
        }
    return normalize_quality(doc.get("quality"))


def quality_of(result_dir: str | Path) -> dict[str, Any]:
    """The normalised quality of the stored result directory ``result_dir`` (a fresh copy)."""
    return copy.deepcopy(_quality_at(str(Path(result_dir) / "result.json")))


def override_needed_message(registration_id: str, quality: Mapping[str, Any]) -> str:
    """The refusal (HTTP 409) of an approval without override: which checks failed and how to override."""
    reasons = "; ".join(quality.get("reasons") or []) or "no reason given"
    return (
        f"registration {registration_id} is low-confidence: its quality check failed ({reasons}). Check the "
        'targets against the patient; to approve anyway send {"override": true, "override_reason": "<why>"} '
        f"(at most {MAX_OVERRIDE_REASON} characters; recorded in the audit log), or register again"
    )
