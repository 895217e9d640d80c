"""The controller artifact: one JSON file carrying the designed discrete controller to the daemon.

It holds K = (Ak, Bk, Ck, Dk), its sample time, the design model's fingerprint (a hash of the config
sections the model and synthesis are built from), bounds and actuals, the solver and package
versions and the date. Loading needs only json and numpy: the daemon's run path never imports cvxpy.
"""

from __future__ import annotations

import datetime as _dt
import json
import platform
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from .. import atomicfile

FORMAT = "gspd-controller"
VERSION = 1
INPUTS = ["e_pitch", "e_yaw", "e_roll", "edot_pitch", "edot_yaw", "edot_roll", "xi_pitch", "xi_yaw", "xi_roll"]
OUTPUTS = ["u_pitch", "u_yaw", "u_roll"]


class ArtifactError(ValueError):
    """The artifact is unreadable, malformed, or was designed for another config."""


@dataclass(frozen=True)
class Artifact:
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt: float
    fingerprint: str
    meta: dict[str, Any]

    @property
    def order(self) -> int:
        return self.A.shape[0]


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("numpy", "scipy", "control", "cvxpy", "clarabel"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "absent"
    return out


def _clean(obj: Any) -> Any:
    """JSON-safe copy: numpy scalars and arrays to Python, inf/nan to strings."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if np.isfinite(f) else str(f)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj


def write_artifact(path: str | Path, K, *, fingerprint: str, rig: str, kind: str, summary: dict) -> dict:
    if not K.dt:
        raise ArtifactError("the artifact carries a discrete controller; got a continuous one")
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "rig": rig,
        "kind": kind,
        "fingerprint": fingerprint,
        "dt": float(K.dt),
        "inputs": INPUTS,
        "outputs": OUTPUTS,
        "units": "inputs rad and rad/s and rad·s; outputs rad (servo angle corrections)",
        "K": {name: np.asarray(M, dtype=float).tolist() for name, M in zip("ABCD", (K.A, K.B, K.C, K.D))},
        "design": _clean(summary),
        "software": _versions(),
    }
    atomicfile.write_text(path, json.dumps(doc, indent=1))
    return doc


def load_artifact(path: str | Path) -> Artifact:
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ArtifactError(f"{path}: no such controller artifact (run `gspd design`)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"{path}: not a readable controller artifact: {exc}") from None
    except UnicodeDecodeError:  # a binary file given as the artifact
        raise ArtifactError(f"{path}: not a controller artifact (not JSON text; run `gspd design`)") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ArtifactError(f"{path}: not a gspd controller artifact (format {doc.get('format') if isinstance(doc, dict) else None!r})")
    if doc.get("version") != VERSION:
        raise ArtifactError(f"{path}: artifact version {doc.get('version')!r}, this gspd reads {VERSION}")
    try:
        A, B, C, D = (np.array(doc["K"][k], dtype=float).reshape(len(doc["K"][k]), -1) if doc["K"][k] else np.zeros((0, 0)) for k in "ABCD")
        dt = float(doc["dt"])
        fp = str(doc["fingerprint"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ArtifactError(f"{path}: malformed artifact: {exc}") from None
    n = A.shape[0]
    if A.shape != (n, n) or B.shape != (n, len(INPUTS)) or C.shape != (len(OUTPUTS), n) or D.shape != (len(OUTPUTS), len(INPUTS)):
        raise ArtifactError(f"{path}: K has shapes A{A.shape} B{B.shape} C{C.shape} D{D.shape}, expected "
                            f"{len(INPUTS)} inputs and {len(OUTPUTS)} outputs")
    if not all(np.all(np.isfinite(M)) for M in (A, B, C, D)) or not dt > 0:
        raise ArtifactError(f"{path}: K has non-finite entries or a non-positive sample time")
    return Artifact(A, B, C, D, dt, fp, doc)


def check_fingerprint(artifact: Artifact, cfg) -> None:
    """Refuse an artifact designed from other model parameters than `cfg`'s."""
    want = cfg.design_fingerprint()
    if artifact.fingerprint != want:
        raise ArtifactError(
            f"controller artifact fingerprint {artifact.fingerprint} does not match the config's {want}: "
            "the rig, loop, model or design parameters changed since it was designed; run `gspd design` again")
    rate = cfg["loop"]["rate_hz"]
    if abs(artifact.dt * rate - 1.0) > 1e-9:
        raise ArtifactError(f"artifact sample time {artifact.dt} s does not match loop.rate_hz = {rate}")


def _flat(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def loop_changes(art: Artifact, cfg) -> list[str]:
    """The keys (`Config.loop_keys`: estimator, MPC, uncertainty set) that differ from those the
    artifact's whole-loop check was made with, as "key old → new". An artifact without that check
    (one `gspd bench` writes for its own runs, or an older gspd's) is refused: nothing verified it."""
    rec = (art.meta.get("design") or {}).get("whole_loop") or {}
    if "keys" not in rec:
        raise ArtifactError(f"{cfg['controller']['artifact']}: holds no whole-loop check of its double loop "
                            "(written by a bench or an older gspd): run `gspd design` again")
    from ..config import RUN_ONLY_KEYS

    was = {k: v for k, v in _flat(rec["keys"]).items() if k not in RUN_ONLY_KEYS}  # an older gspd recorded them
    now = _flat(json.loads(json.dumps(_clean(cfg.loop_keys()))))
    return [f"{k} {was.get(k, '(none)')} → {now.get(k, '(none)')}" for k in sorted(set(was) | set(now)) if was.get(k) != now.get(k)]


def artifact_for(cfg) -> Artifact | None:
    """The controller artifact the config's `controller.configuration` runs, checked as `gspd run`
    and `gspd config check` both need it: present, readable, of this config's fingerprint and of the
    configuration's kind, its whole loop verified with the config's estimator, MPC and uncertainty
    keys (`loop_changes`). None for a baseline (PID/NLPID), which needs none. Raises ArtifactError."""
    configuration = cfg["controller"]["configuration"]
    if "/" not in configuration:
        return None
    art = load_artifact(cfg.path_of(cfg["controller"]["artifact"]))
    check_fingerprint(art, cfg)
    kind = configuration.split("/")[1]
    if art.meta.get("kind") != kind:
        raise ArtifactError(f"controller.configuration {configuration!r} needs a {kind!r} artifact, "
                            f"{cfg['controller']['artifact']} holds a {art.meta.get('kind')!r} one")
    changed = loop_changes(art, cfg)
    if changed:
        more = f" and {len(changed) - 4} more" if len(changed) > 4 else ""
        raise ArtifactError(f"{cfg['controller']['artifact']}: `gspd design` verified the whole double loop with other "
                            f"keys than the config's ({', '.join(changed[:4])}{more}): run `gspd design` again")
    c = cfg["commands"]
    verified = (art.meta.get("design") or {}).get("schedule") or {}
    if c["enabled"] and c["pitch_limit_deg"] > verified.get("range_deg", 0.0):
        raise ArtifactError(f"commands.pitch_limit_deg = {c['pitch_limit_deg']:g} lets a command point beyond the "
                            f"±{verified.get('range_deg', 0.0):g}° its pitch schedule is verified over "
                            "(design.schedule_pitch_deg): lower it, or design again over a wider range")
    return art
