"""`gspd cmd`: send one command to a running daemon and print its reply.

The verb's arguments become the JSON payload of a zenoh query on gspd/<rig>/cmd/<verb>
(gspd.commands has the schemas); the reply is printed as the daemon gave it. Exit codes: 0
accepted, 77 denied (EX_NOPERM), 70 failed (EX_SOFTWARE), 69 unsupported or no reply
(EX_UNAVAILABLE: no daemon there, commands off, or zenoh's access control dropped the query).
"""

from __future__ import annotations

import json
import sys

EXIT = {"accepted": 0, "denied": 77, "failed": 70, "unsupported": 69}
EXIT_NO_REPLY = 69


def payload_of(args) -> tuple[str, dict]:
    """The wire verb and payload for the CLI's verb and options (degrees, as typed)."""
    v = args.verb
    if v == "point":
        body = {a: getattr(args, a) for a in ("pitch", "yaw", "roll") if getattr(args, a) is not None}
        if args.quaternion:
            body = {"quaternion": args.quaternion}
        for a in ("pitch", "roll"):
            if getattr(args, f"{a}_follow"):
                body[f"{a}_lock"] = False
        if args.yaw_frame:
            body["yaw_frame"] = args.yaw_frame
        return "attitude", body
    if v == "rate":
        return "rate", {a: getattr(args, a) for a in ("pitch", "yaw", "roll") if getattr(args, a) is not None}
    if v == "follow":
        body = {"axis": args.axis, "deadband_deg": args.deadband, "offset_deg": args.offset, "enabled": not args.off}
        if args.speed is not None:
            body["speed_dps"] = args.speed
        if args.lpf is not None:
            body["lpf_hz"] = args.lpf
        return "follow", body
    if v == "configuration":
        return "configuration", {"name": args.name}
    return v, {}


def send(rig: str, connect: str, verb: str, body: bytes, timeout: float) -> dict | None:
    """One query; the first reply decoded, or None when none came within `timeout`."""
    import zenoh

    from .telemetry import client_auth, client_tls, zenoh_config

    conf = zenoh_config({"mode": "peer", "listen": "", "connect": connect, "multicast_scouting": False}, client_auth(), client_tls())
    with zenoh.open(conf) as session:
        for r in session.get(f"gspd/{rig}/cmd/{verb}", payload=body, timeout=timeout):
            if r.ok is not None:
                try:
                    return json.loads(r.ok.payload.to_bytes())
                except ValueError:
                    return {"result": "failed", "reason": "the reply is not JSON", "verb": verb}
    return None


def main(rig: str, connect: str, verb: str, body: dict | bytes, timeout: float = 2.0, out=sys.stdout) -> int:
    from .telemetry import one_line, endpoint_list, tls_hint

    data = body if isinstance(body, bytes) else json.dumps(body).encode()
    try:
        reply = send(rig, connect, verb, data, timeout)
    except Exception as exc:  # noqa: BLE001 - zenoh's ZError: a session it cannot open
        print(f"gspd cmd: no zenoh session to {connect}: {one_line(exc)}{tls_hint(endpoint_list(connect))}", file=sys.stderr)
        return EXIT_NO_REPLY
    if reply is None:
        print(f"gspd cmd: no reply from rig {rig!r} at {connect} within {timeout:g} s: is the daemon running with "
              "commands.enabled, and is this user allowed to command (commands.users; GSPD_ZENOH_USER)?"
              + tls_hint(endpoint_list(connect)), file=sys.stderr)
        return EXIT_NO_REPLY
    print(f"{reply.get('result', '?')}: {verb}" + (f" ({reply['reason']})" if reply.get("reason") else ""), file=out)
    return EXIT.get(reply.get("result"), 70)
