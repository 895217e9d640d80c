"""The command channel's protocol: verbs, their JSON Schemas, parsing and replies (sans-I/O).

A command is a zenoh query on `gspd/<rig>/cmd/<verb>` with a JSON object as its payload; the reply
is a JSON object {"v": 1, "verb", "result", "reason"} with a result as MAVLink's MAV_RESULT has
them: accepted, denied (the request is wrong or not allowed now), failed (allowed, but it did not
work), unsupported (no such verb, or not on this rig). Nothing here touches a socket or a clock:
`parse` turns bytes into a Command or a denial, `RateLimiter` is fed the time by its caller. Angles
are degrees at this edge, as a user types them; `Command.args` carries radians.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

from .config import AXES

MAX_PAYLOAD = 4096  # bytes: a command is a few fields; anything longer is refused before parsing
RESULTS = ("accepted", "denied", "failed", "unsupported")
CONFIGURATIONS = ("nlpid", "pid", "mpc/hinf", "idmpc/hinf", "mpc/mixed", "idmpc/mixed")

_NUM = {"type": "number"}
_DEG = {"type": "number", "minimum": -180, "maximum": 180}
_AXIS_ANGLES = {a: {**_DEG, "description": f"{a} target, deg"} for a in AXES}
SCHEMAS = {
    "attitude": {
        "title": "gspd.cmd.attitude", "type": "object", "additionalProperties": False,
        "description": "GIMBAL_DEVICE_SET_ATTITUDE: target angles (deg) or a quaternion [w, x, y, z] (YXZ Euler "
                       "as the AHRS reads it); lock flags per axis (true: earth frame; false: relative to the vehicle); "
                       "yaw_frame overrides yaw_lock. Axes left out keep their target.",
        "properties": {**_AXIS_ANGLES,
                       "quaternion": {"type": "array", "items": _NUM, "minItems": 4, "maxItems": 4},
                       "pitch_lock": {"type": "boolean", "default": True}, "roll_lock": {"type": "boolean", "default": True},
                       "yaw_lock": {"type": "boolean", "default": False},
                       "yaw_frame": {"type": "string", "enum": ["vehicle", "earth"]}},
    },
    "rate": {
        "title": "gspd.cmd.rate", "type": "object", "additionalProperties": False,
        "description": "angular rate per axis (deg/s), earth frame; held for commands.rate_timeout_s, then the axis holds",
        "properties": {a: {"type": "number", "minimum": -1000, "maximum": 1000} for a in AXES},
        "minProperties": 1,
    },
    "neutral": {"title": "gspd.cmd.neutral", "type": "object", "additionalProperties": False, "properties": {},
                "description": "level, yaw with the vehicle (MAVLink NEUTRAL)"},
    "retract": {"title": "gspd.cmd.retract", "type": "object", "additionalProperties": False, "properties": {},
                "description": "the safe pose ([safe]) relative to the vehicle (MAVLink RETRACT)"},
    "follow": {
        "title": "gspd.cmd.follow", "type": "object", "additionalProperties": False, "required": ["axis"],
        "description": "follow the vehicle on one axis (STorM32 / SimpleBGC): inside the dead band the camera keeps "
                       "its angle, outside it turns through a low-pass filter (lpf_hz; default commands.follow_lpf_hz) at up to "
                       "the follow speed; enabled false locks the axis where it is",
        "properties": {"axis": {"type": "string", "enum": list(AXES)},
                       "deadband_deg": {"type": "number", "minimum": 0, "maximum": 90, "default": 0},
                       "speed_dps": {"type": "number", "exclusiveMinimum": 0, "maximum": 1000},
                       "lpf_hz": {"type": "number", "minimum": 0.05, "maximum": 20},
                       "offset_deg": {**_DEG, "default": 0}, "enabled": {"type": "boolean", "default": True}},
    },
    "configuration": {"title": "gspd.cmd.configuration", "type": "object", "additionalProperties": False,
                      "required": ["name"], "description": "switch the running controller, bumplessly",
                      "properties": {"name": {"type": "string", "enum": list(CONFIGURATIONS)}}},
    "tare": {"title": "gspd.cmd.tare", "type": "object", "additionalProperties": False, "properties": {},
             "description": "tare the AHRS (not supported while running: set ahrs.tare and restart)"},
    "reset": {"title": "gspd.cmd.reset", "type": "object", "additionalProperties": False, "properties": {},
              "description": "leave DEGRADED (hand the gimbal back to the double loop) or SAFE once no fault is active"},
}
REPLY = {"title": "gspd.cmd.reply", "type": "object", "required": ["v", "verb", "result", "reason"],
         "properties": {"v": {"const": 1}, "verb": {"type": "string"}, "result": {"enum": list(RESULTS)},
                        "reason": {"type": "string"}}}


@dataclass(frozen=True)
class Command:
    verb: str
    args: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Reply:
    verb: str
    result: str
    reason: str = ""

    def to_json(self) -> bytes:
        return json.dumps({"v": 1, "verb": self.verb, "result": self.result, "reason": self.reason}).encode()


def _reject_constant(name: str):
    raise ValueError(f"{name} is not a number")


def _number(v, key: str, lo: float, hi: float) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{key} must be a finite number, got {v!r}")
    if not lo <= v <= hi:
        raise ValueError(f"{key} must be in [{lo:g}, {hi:g}], got {v:g}")
    return float(v)


def _check(obj: dict, schema: dict) -> None:
    """The subset of JSON Schema the verbs use: types, enums, ranges, required, no extra keys."""
    props = schema.get("properties", {})
    extra = sorted(set(obj) - set(props))
    if extra:
        raise ValueError(f"unknown field {extra[0]!r} (allowed: {', '.join(props) or 'none'})")
    for k in schema.get("required", []):
        if k not in obj:
            raise ValueError(f"missing field {k!r}")
    if len(obj) < schema.get("minProperties", 0):
        raise ValueError(f"give at least one of {', '.join(props)}")
    for k, v in obj.items():
        p = props[k]
        if p.get("type") == "number":
            _number(v, k, p.get("minimum", p.get("exclusiveMinimum", -math.inf)), p.get("maximum", math.inf))
            if "exclusiveMinimum" in p and v <= p["exclusiveMinimum"]:
                raise ValueError(f"{k} must be above {p['exclusiveMinimum']:g}, got {v:g}")
        elif p.get("type") == "boolean" and not isinstance(v, bool):
            raise ValueError(f"{k} must be true or false, got {v!r}")
        elif p.get("type") == "string" and (not isinstance(v, str) or ("enum" in p and v not in p["enum"])):
            raise ValueError(f"{k} must be one of {', '.join(p['enum'])}, got {v!r}")
        elif p.get("type") == "array":
            if not isinstance(v, list) or len(v) != p["minItems"]:
                raise ValueError(f"{k} must be an array of {p['minItems']} numbers")
            for x in v:
                _number(x, k, -math.inf, math.inf)


def quaternion_to_euler(q: list[float]) -> tuple[float, float, float]:
    """(pitch, yaw, roll), rad, of a unit quaternion [w, x, y, z] by the AHRS's YXZ decomposition."""
    from scipy.spatial.transform import Rotation

    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not 0.9 < n < 1.1:
        raise ValueError(f"quaternion must be a unit quaternion, |q| = {n:.3g}")
    yaw, pitch, roll = Rotation.from_quat([x / n, y / n, z / n, w / n]).as_euler("YXZ")
    return pitch, yaw, roll


def parse(verb: str, payload: bytes | None) -> Command | Reply:
    """A Command with radians inside, or the Reply that refuses it. Never raises."""
    if verb not in SCHEMAS:
        return Reply(verb[:40], "unsupported", f"unknown verb {verb[:40]!r} (verbs: {', '.join(SCHEMAS)})")
    raw = payload or b"{}"
    if len(raw) > MAX_PAYLOAD:
        return Reply(verb, "denied", f"payload of {len(raw)} bytes, more than {MAX_PAYLOAD}")
    try:
        obj = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
        if not isinstance(obj, dict):
            raise ValueError(f"payload must be a JSON object, got {type(obj).__name__}")
        _check(obj, SCHEMAS[verb])
        args = _args(verb, obj)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        return Reply(verb, "denied", f"malformed JSON: {exc}")
    except (ValueError, RecursionError) as exc:
        return Reply(verb, "denied", str(exc))
    return Command(verb, args)


def _args(verb: str, obj: dict) -> dict:
    rad = math.radians
    if verb == "attitude":
        if "quaternion" in obj:
            if any(a in obj for a in AXES):
                raise ValueError("give angles or a quaternion, not both")
            angles = dict(zip(AXES, quaternion_to_euler(obj["quaternion"])))
        else:
            angles = {a: rad(obj[a]) for a in AXES if a in obj}
        if not angles:
            raise ValueError("give at least one of pitch, yaw, roll, or a quaternion")
        yaw_lock = obj.get("yaw_lock", False)
        if "yaw_frame" in obj:
            yaw_lock = obj["yaw_frame"] == "earth"
        return {"angles": angles, "lock": {"pitch": obj.get("pitch_lock", True), "roll": obj.get("roll_lock", True),
                                           "yaw": yaw_lock}}
    if verb == "rate":
        return {"rates": {a: rad(obj[a]) for a in AXES if a in obj}}
    if verb == "follow":
        return {"axis": obj["axis"], "deadband": rad(obj.get("deadband_deg", 0.0)),
                "speed": rad(obj["speed_dps"]) if "speed_dps" in obj else math.inf, "lpf_hz": obj.get("lpf_hz"),
                "offset": rad(obj.get("offset_deg", 0.0)), "enabled": obj.get("enabled", True)}
    if verb == "configuration":
        return {"name": obj["name"]}
    return {}


class RateLimiter:
    """Token bucket: `rate` commands a second on average, `burst` at once; the caller gives the time."""

    def __init__(self, rate: float, burst: int):
        self.rate, self.burst = rate, float(burst)
        self.tokens = float(burst)
        self.t = None
        self.refused = 0

    def allow(self, now: float) -> bool:
        if self.t is not None:
            self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        self.refused += 1
        return False
