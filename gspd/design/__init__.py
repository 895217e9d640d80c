"""The design toolchain: LMI synthesis, verification, the rig's inner-loop design, the Pareto sweep,
the delay filter and the controller artifact.

The public names below are importable from `gspd.design` directly; each is loaded from its module
on first use (PEP 562), so `gspd.design.artifact` — on the run path — never pulls in cvxpy.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "lmi": ("hinf_lmi", "h2_lmi", "mixed_h2hinf", "Design", "Disk", "HalfPlane", "Sector", "in_region",
            "check_stabilizable_detectable", "split"),
    "verify": ("verify_closed_loop", "Verification", "hinf_norm", "h2_norm", "abscissa", "is_stable", "channel"),
    "rig": ("design_rig", "design_axis", "verify_rig", "RigDesign", "AxisDesign", "ROBUSTNESS_GRID"),
    "pareto": ("sweep", "Front", "ParetoPoint", "knee_index"),
    "delay_filter": ("hinf_delay_filter", "DelayFilter", "TargetModel"),
    "artifact": ("write_artifact", "load_artifact", "check_fingerprint", "artifact_for", "Artifact", "ArtifactError"),
    "errors": ("SynthesisError",),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module 'gspd.design' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
