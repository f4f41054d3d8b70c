"""Status of the detector for diagnostics: a level (values match
diagnostic_msgs/DiagnosticStatus) and one line of text.  Wording only: it reads the
detector's public state and decides nothing the events depend on.

OK=0; WARN=1 when some default-profile axis is above ``warn_fraction`` times its
threshold, a scalar sequential statistic is above that fraction of its threshold, a
sequential profile is paused for another reason than its first loop, or the current
sample is out of domain (before that becomes a fault); ERROR=2 when any detection
profile is in FAULT.  ``out_of_domain`` alone in FAULT is WARN, not ERROR: it says the
model no longer applies (the arm is where it was never trained), not that the arm is
faulty -- its DETECTED event is still published once per episode when its events are
faults, for a user who wants to treat it as one.
"""

from __future__ import annotations

from .residuals import WAITING
from .thresholds import OUT_OF_DOMAIN

OK = 0
WARN = 1
ERROR = 2
STATUS_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR"}



def detector_status(det, norm, in_domain: bool, stats=None, inactive=None) -> tuple[int, str]:
    """(level, message) of a :class:`~.detector.FaultDetector` after one update with
    norm error ``norm``, the sample's ``in_domain``, the profiles' statistics and the
    reasons of the inactive ones."""
    active = det.active_faults()
    if [a for a in active if a != OUT_OF_DOMAIN]:
        return ERROR, "fault: " + ", ".join(active)
    if active or det.warnings():
        return WARN, (f"out of the trained domain (episode since step "
                      f"{det.out_of_domain_since}): the model does not apply here")
    th, wf = det.thresholds, det.warn_fraction
    near = [a for a, (n, t) in zip("xyz", zip(norm, th.default.threshold)) if n > wf * t]
    parts = []
    warn = False
    if near:
        warn = True
        parts.append(f"norm error above {wf:g} of default threshold on {','.join(near)}")
    for name, value in (stats or {}).items():
        prof = th.profiles[name]
        if not prof.norm_error_profile and prof.scalar and value is not None \
                and value > wf * prof.threshold:
            warn = True
            parts.append(f"{name} statistic above {wf:g} of its threshold")
    for name, why in (inactive or {}).items():
        # the first loop of a segment is normal start-up; any other pause is a warning
        warn = warn or why != WAITING
        parts.append(f"{name} paused: {why}")
    if not in_domain:
        warn = True
        parts.append(f"out of domain ({det.out_of_domain_run}/"
                     f"{th.out_of_domain_samples} samples)")
    if parts:
        return (WARN if warn else OK), "; ".join(parts)
    return OK, "ok" if det.window_full else "ok (norm-error window filling)"
