"""`gspd report run.mcap --out DIR`: plots and a markdown summary of a recorded run, with the comparison
metrics of `gspd bench compare` (the same `closedloop.metrics`, on the measured attitude)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .closedloop import Run, metrics


class ReportError(ValueError):
    """The file is not a usable recording: the message names what is missing."""


@dataclass
class Recording:
    rig: str
    telemetry: list[dict]
    status: list[dict]
    events: list[dict]
    channels: list[str]


def load(path: Path) -> Recording:
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    path = Path(path)
    if not path.exists():
        raise ReportError(f"{path}: no such file")
    data = {"telemetry": [], "status": [], "event": []}
    channels: set[str] = set()
    rig = None
    try:
        with path.open("rb") as fh:
            for _, channel, message in make_reader(fh).iter_messages():
                channels.add(channel.topic)
                parts = channel.topic.split("/")
                if len(parts) == 3 and parts[0] == "gspd" and parts[2] in data:
                    rig = parts[1]
                    data[parts[2]].append(json.loads(message.data))
    except McapError as exc:
        kind = "not an MCAP file" if "magic" in type(exc).__name__.lower() or "magic" in str(exc).lower() else "a truncated or corrupt MCAP file"
        raise ReportError(f"{path}: {kind} ({type(exc).__name__}: {exc})") from None
    except (EOFError, ValueError, KeyError, OSError) as exc:
        raise ReportError(f"{path}: a truncated or corrupt MCAP file ({type(exc).__name__}: {exc})") from None
    if not data["telemetry"]:
        present = ", ".join(sorted(channels)) or "none"
        raise ReportError(f"{path}: no gspd telemetry (channel gspd/<rig>/telemetry missing or empty; channels present: {present})")
    return Recording(rig, data["telemetry"], data["status"], data["event"], sorted(channels))


def as_run(rec: Recording, load: dict | None = None) -> Run:
    """The recording as a Run; with `load` (a config's [load]) the moment figures come from the
    AHRS's gyro rates and the rate of the commanded servo angles (a real rig reports no joint angle)."""
    tel = rec.telemetry
    arr = lambda k: np.array([m[k] for m in tel], dtype=float)  # noqa: E731
    att = arr("attitude")
    base = arr("base") if all("base" in m for m in tel) else None  # recordings before telemetry had a base have none
    t, command = arr("t"), arr("command")
    joint = np.gradient(command, t, axis=0) if len(t) > 1 else np.zeros_like(command)
    return Run(t=t, attitude=att, reference=arr("reference"), base=base, command=command,
               pulses=arr("pulse_us"), measured=att, stats={}, platform_rate=arr("rate"), joint_rate=joint, load=load)


def report(path: Path, out: Path, log=print, load_table: dict | None = None) -> dict:
    """`load_table`: the rig's [load] (a config's; default the built-in one) for the moment figures."""
    from . import plots
    from .config import load_config

    rec = load(path)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run = as_run(rec, load_table if load_table is not None else load_config()["load"])
    running = np.array([m["mode"] in ("RUNNING", "DEGRADED") for m in rec.telemetry])  # a pipeline in command
    m = _metrics_running(run, running if running.sum() >= 2 else np.ones(len(running), bool))
    axis = "daemon time (s)"  # the telemetry's t: the same clock as the summary's transitions
    files = {
        "attitude": plots.time_histories({rec.rig: run}, out / "attitude.png", title=f"{path.name}: attitude, reference",
                                         time_label=axis),
        "commands": plots.commands_pulses(run, out / "commands.png", time_label=axis),
        "timing": plots.timing_histogram([x.get("tick", {}).get("compute_us", np.nan) for x in rec.telemetry],
                                         [x.get("tick", {}).get("jitter_us", np.nan) for x in rec.telemetry], out / "timing.png"),
        "modes": plots.mode_timeline(run.t, [x["mode"] for x in rec.telemetry], [x.get("faults", 0) for x in rec.telemetry],
                                     out / "modes.png", time_label=axis),
    }
    transitions = [e for e in rec.events if e.get("kind") == "transition"]
    summary = {"file": str(path), "rig": rec.rig, "t_start_s": float(run.t[0]), "t_end_s": float(run.t[-1]),
               "duration_s": float(run.t[-1] - run.t[0]), "telemetry_messages": len(rec.telemetry),
               "status_messages": len(rec.status), "events": len(rec.events), "metrics_while_running": m,
               "transitions": [{"t": e["t"], "from": e.get("from"), "to": e.get("to"), "reason": e.get("reason")} for e in transitions],
               "plots": {k: str(v.name) for k, v in files.items()}, "sway": base_sway(run)}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    lines = [f"# Run report: {path.name}", "", f"Rig `{rec.rig}`, daemon time {run.t[0]:.1f}–{run.t[-1]:.1f} s (the plots' "
             f"time axis), {len(rec.telemetry)} telemetry messages, "
             f"{len(rec.status)} status, {len(rec.events)} events.", "", "## Metrics (while RUNNING; degrees, except control_moment_rms in mN·m and power_mean in W)", "",
             "| metric | value |", "|---|---|"]
    lines += [f"| {k} | {v:.4f} |" for k, v in m.items() if isinstance(v, float)]
    lines += ["", "Definitions as in `gspd bench compare` (docs/control.md), on the measured attitude; `disturbance_rms`",
              "is taken over the whole RUNNING time; the moment and power from the gyro rates, the commanded servo angles'",
              "rate and the config's [load] (gspd.effort).", "", "## Transitions (daemon time)", ""]
    lines += [f"- t = {e['t']:.2f} s: {e.get('from')} → {e.get('to')} ({e.get('reason')})" for e in transitions] or ["- none"]
    lines += ["", "## Base sway", ""] + sway_lines(summary["sway"])
    lines += ["", "## Plots", ""] + [f"![{k}]({v.name})" for k, v in files.items()]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    log(f"wrote {out}/summary.md, summary.json and {len(files)} plots")
    return summary


def base_sway(run: Run) -> dict:
    """Per axis the base's dominant line (`gspd.sway`), from the attitude less the commanded servo
    angle; {"none": reason} when the recording is too short to tell."""
    from .config import AXES
    from .sway import line

    base, t = run.attitude - run.command, run.t
    back = np.flatnonzero(np.diff(t) <= 0)
    if len(back):  # the daemon restarted within the recording (its clock starts again): its last run
        base, t = base[back[-1] + 1:], t[back[-1] + 1:]
    out = {}
    for i, a in enumerate(AXES):
        try:
            s = line(t, base[:, i])
        except ValueError as exc:
            return {"none": str(exc)}
        out[a] = {"frequency_hz": s.frequency_hz, "amplitude_deg": math.degrees(s.amplitude), "share": s.share,
                  "resolution_hz": s.resolution_hz, "dominant": s.dominant}
    return out


def sway_lines(sway: dict) -> list[str]:
    """The report's section: per axis the line found, and the config lines for the axes that sway."""
    from .sway import MIN_AMPLITUDE_DEG, SHARE

    if "none" in sway:
        return [f"Not measured: {sway['none']}."]
    lines = ["The base's motion (the attitude less the commanded servo angle): per axis its strongest line in "
             f"0.2–3 Hz and that line's share of the band's power (a sway: a peak of the whole spectrum, from {SHARE:.0%} "
             f"and {MIN_AMPLITUDE_DEG:g}°).", "",
             "| axis | line (Hz) | amplitude (°) | share | sway |", "|---|---|---|---|---|"]
    lines += [f"| {a} | {v['frequency_hz']:.3f} | {v['amplitude_deg']:.2f} | {v['share']:.0%} | {'yes' if v['dominant'] else 'no'} |"
              for a, v in sway.items()]
    found = {a: v for a, v in sway.items() if v["dominant"]}
    if not found:
        return lines + ["", "No axis has a dominant sway: leave `estimator.sway_*_hz` at 0."]
    res = max(v["resolution_hz"] for v in found.values())
    return lines + ["", f"For the estimator's internal model of it (docs/control.md § A known sway; frequencies good to "
                    f"about {res / 10:.3f} Hz from this recording's length), in the config, then `gspd design` to verify it:", "",
                    "```toml", "[estimator]"] + [f"sway_{a}_hz = {v['frequency_hz']:.3f}" for a, v in found.items()] + ["```"]


def _metrics_running(run: Run, running: np.ndarray) -> dict:
    sub = Run(t=run.t[running], attitude=run.attitude[running], reference=run.reference[running],
              base=None if run.base is None else run.base[running],
              command=run.command[running], pulses=run.pulses[running], measured=run.measured[running], stats={},
              platform_rate=run.platform_rate[running], joint_rate=run.joint_rate[running], load=run.load)
    sub.t = sub.t - sub.t[0]
    return metrics(sub, disturbance_window=(0.0, float("inf")), settle_s=0.0)

