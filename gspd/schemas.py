"""JSON Schemas of the telemetry payloads (docs/telemetry.md), as data: written into MCAP files so
Foxglove and PlotJuggler know every field."""

from __future__ import annotations

_VEC3 = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
_COMMON = {"v": {"type": "integer", "const": 1}, "t": {"type": "number", "description": "s since start"},
           "mode": {"type": "string", "enum": ["STARTING", "RUNNING", "DEGRADED", "SAFE", "STOPPING"]},
           "faults": {"type": "integer", "description": "fault bitfield"}}

TELEMETRY = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "gspd.telemetry", "type": "object",
    "properties": {
        **_COMMON,
        "seq": {"type": "integer"}, "fresh": {"type": "boolean"},
        "attitude": {**_VEC3, "description": "measured [pitch, yaw, roll], rad; the yaw continuous (the heading on the turn nearest the last)"},
        "rate": {**_VEC3, "description": "gyro [x, y, z], rad/s"},
        "reference": {**_VEC3, "description": "reference [pitch, yaw, roll], rad"},
        "error": {**_VEC3, "description": "attitude - reference, rad"},
        "base": {**_VEC3, "description": "the base's attitude as the estimator sees it [pitch, yaw, roll], rad"},
        "command": {**_VEC3, "description": "servo angles commanded, rad"},
        "pulse_us": {"type": "array", "items": {"type": "integer"}, "minItems": 3, "maxItems": 3},
        "tick": {"type": "object", "properties": {"compute_us": {"type": "number"}, "jitter_us": {"type": "number"}}},
        "target": {**_VEC3, "description": "the reference generator's goal per axis (earth frame), rad"},
        "axis_modes": {"type": "array", "items": {"type": "string", "enum": ["lock", "follow", "rate"]}, "minItems": 3,
                       "maxItems": 3, "description": "per axis: lock (earth frame), follow (the vehicle), rate"},
    },
    "required": ["v", "t", "seq", "mode", "attitude", "rate", "reference", "error", "command", "pulse_us"],
}
STATUS = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "gspd.status", "type": "object",
    "properties": {**_COMMON, "fault_names": {"type": "array", "items": {"type": "string"}},
                   "configuration": {"type": "string"}, "artifact": {"type": ["string", "null"]},
                   "links": {"type": "object"},
                   "link_problems": {"type": "object", "description": "per device (ahrs, servo): why its link is down, in the journal's words (a port that cannot be opened, a hand-shake that failed and what the port answers as instead); null while up"},
                   "timing": {"type": "object"}, "solver": {"type": ["object", "null"]},
                   "telemetry": {"type": "object", "description": "zenoh session state (up/connecting/down) and why"},
                   "stabilization": {"type": "object", "description": "per axis: the platform's error (attitude - reference) RMS / the base's RMS over the last second (null: base still)"},
                   "sway": {"type": "object", "description": "the base's sway as the daemon sees it (gspd.daemon.swaywatch): window_s, the seconds of base analysed (30 at most), and per axis the strongest line in 0.2-3 Hz, frequency_hz, amplitude_deg, share of the band's power, dominant (share >= 0.5, amplitude >= 0.5 deg, a peak of the whole spectrum) and the config's modelled_hz (0: none); an axis is null before 10 s of base"},
                   "sway_model_hz": {**_VEC3, "description": "the sway frequency per axis (pitch, yaw, roll; Hz, 0: none) the double loops' estimator models: the config's estimator.sway_<axis>_hz, or what the daemon adopted while it ran (estimator.sway_adopt)"},
                   "guard": {"type": ["object", "null"], "description": "the loop guard: level and peak (÷ bound; 1 trips), per axis whether it judges the correction's rate on the move bound (moving), and its bounds; null: no double loop watched"},
                   "counters": {"type": "object"}},
    "required": ["v", "t", "mode", "faults"],
}
EVENT = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "gspd.event", "type": "object",
    "properties": {**_COMMON, "kind": {"type": "string"}, "fault_names": {"type": "array", "items": {"type": "string"}},
                   "from": {"type": "string"}, "to": {"type": "string"}, "reason": {"type": "string"}},
    "required": ["v", "t", "kind", "mode"],
}
BY_KIND = {"telemetry": TELEMETRY, "status": STATUS, "event": EVENT}
