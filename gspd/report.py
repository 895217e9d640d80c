"""`gspd report run.mcap --out DIR`: plots and a markdown summary of a recorded run, with the comparison
metrics of `gspd bench compare` (the same `closedloop.metrics`, on the measured attitude).

`gspd report a.mcap b.mcap … --out DIR`: the same per file, and the controllers the runs had compared
side by side (`compare`): what a lab does on the real rig, where `gspd bench compare` cannot go."""

from __future__ import annotations

import json
import math
from array import array
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .closedloop import Run, metrics
from .config import AXES
from .mcapfile import Cut


class ReportError(ValueError):
    """The file is not a usable recording: the message names what is missing."""


@dataclass
class Recording:
    rig: str
    telemetry: Telemetry
    status: list[dict]
    events: list[dict]
    channels: list[str]
    # per telemetry message, the configuration in command: the newest status's before it (the first
    # status's for those before any status)
    configuration: list[str] = field(default_factory=list)
    # the recorder's receive time (s from the file's first message) of each telemetry message and event
    received: list[float] = field(default_factory=list)
    event_received: list[float] = field(default_factory=list)
    cut: Cut | None = None  # gspd.mcapfile.Cut: where a damaged file stopped being readable (None: whole)


def configuration_label(status: dict, current: str | None = None) -> str | None:
    """What a status says is in command: the configuration, and for a double loop the sway its
    estimator models (`sway_model_hz`: the config's, or one the daemon adopted while it ran), so a
    run that adopted a sway compares before against after."""
    name = status.get("configuration", current)
    sway = status.get("sway_model_hz") or ()
    if name and "/" in name and any(sway):
        name += " + sway " + ", ".join(f"{a} {f:.2f} Hz" for a, f in zip(AXES, sway) if f)
    return name


def _reported(topic: str) -> bool:
    """The keys a report reads: gspd/<rig>/telemetry, status and event (not the 3-D frames)."""
    parts = topic.split("/")
    return len(parts) == 3 and parts[0] == "gspd" and parts[2] in ("telemetry", "status", "event")


VECTORS = ("attitude", "rate", "reference", "base", "command", "pulse_us")  # 3 per record, pitch/yaw/roll


class Telemetry:
    """A rig's telemetry records as columns, what a report reads of them (docs/telemetry.md): an hour
    at 200 Hz is 720 000 records, which as decoded dicts took 3 KB each; as columns, 200 bytes."""

    def __init__(self):
        self._n = 0
        self._t, self._faults, self._compute, self._jitter = (array("d") for _ in range(4))
        self.mode: list[str] = []
        self._vec = {k: array("d") for k in VECTORS}
        self._has_base = True

    def append(self, m: dict) -> None:
        t, mode = m["t"], m["mode"]  # a record without them is refused before any column grows
        if not all(len(m[k]) == 3 for k in VECTORS if k != "base"):
            raise ValueError("a telemetry vector without 3 values")
        self._n += 1
        self._t.append(t)
        self.mode.append(mode)
        self._faults.append(m.get("faults", 0))
        tick = m.get("tick") if isinstance(m.get("tick"), dict) else {}
        self._compute.append(tick.get("compute_us", math.nan))
        self._jitter.append(tick.get("jitter_us", math.nan))
        self._has_base = self._has_base and "base" in m  # recordings before telemetry had a base have none
        for k, col in self._vec.items():
            col.extend(m.get(k, (math.nan,) * 3) if k == "base" else m[k])

    def __len__(self) -> int:
        return self._n

    def column(self, name: str) -> np.ndarray | None:
        """`t`, `faults`, `compute_us`, `jitter_us` (N,) or a vector (N, 3); `base` is None where a
        record had none."""
        if name in self._vec:
            if name == "base" and not self._has_base:
                return None
            return np.frombuffer(self._vec[name], dtype=float).reshape(-1, 3).copy()
        return np.frombuffer({"t": self._t, "faults": self._faults, "compute_us": self._compute,
                              "jitter_us": self._jitter}[name], dtype=float).copy()


def load(path: Path, rig: str | None = None) -> Recording:
    """The recording of one rig in `path` (`rig`, or the only one it holds); see `load_rigs`."""
    recs = load_rigs(path, rig)
    if len(recs) > 1:
        raise ReportError(f"{path}: holds rigs {', '.join(r.rig for r in recs)}: name one")
    return recs[0]


def load_rigs(path: Path, rig: str | None = None) -> list[Recording]:
    """The recording in `path`, one Recording per rig it holds (`gspd record` records every rig by
    default; two daemons' telemetry is two runs, never one), in the order they first appear, or only
    `rig`'s. One cut off by a killed recorder is read as far as it is whole (its `cut` says where),
    one with nothing readable is refused."""
    from .mcapfile import NotMcap, messages

    path = Path(path)
    if not path.exists():
        raise ReportError(f"{path}: no such file")
    per: dict[str, dict] = {}  # rig → its messages as they come
    t0: list[int] = []  # the first message's log time

    def on(topic: str, log_time: int, data: bytes) -> None:
        _, name, kind = topic.split("/")
        if not t0:
            t0.append(log_time)
        d = per.setdefault(name, {"telemetry": Telemetry(), "status": [], "event": [], "configuration": [],
                                  "current": None, "rx_telemetry": [], "rx_event": []})
        payload = json.loads(data)
        d[kind].append(payload)
        if kind != "status":
            d["rx_" + kind].append((log_time - t0[0]) * 1e-9)
        if kind == "status":
            d["current"] = configuration_label(payload, d["current"])
        elif kind == "telemetry":
            d["configuration"].append(d["current"])

    try:
        read = messages(path, on, _reported)
        cut, channels = read.cut, read.topics
    except NotMcap as exc:
        raise ReportError(f"{path}: {exc}") from None
    except (ValueError, OSError) as exc:  # a whole chunk whose JSON is not JSON; a read error
        raise ReportError(f"{path}: a corrupt recording ({type(exc).__name__}: {exc})") from None
    except (KeyError, TypeError) as exc:  # a record of another shape than docs/telemetry.md's
        raise ReportError(f"{path}: a telemetry record without the fields a report reads ({type(exc).__name__}: {exc}; "
                          f"each needs t, mode and {', '.join(VECTORS[:3])}, ... as 3 numbers)") from None
    with_telemetry = [r for r, d in per.items() if d["telemetry"]]
    if rig is not None and rig not in with_telemetry:
        raise ReportError(f"{path}: no telemetry of rig {rig!r} (rigs with telemetry: {', '.join(with_telemetry) or 'none'})")
    if not with_telemetry:
        present = ", ".join(sorted(channels)) or "none"
        hint = ("; an identification recording: `gspd identify --from` reads it" if any("/identify/" in c for c in channels) else "")
        raise ReportError(f"{path}: no gspd telemetry (channel gspd/<rig>/telemetry missing or empty; channels present: {present})"
                          + hint + (f"; {cut}" if cut else ""))
    out = []
    for name in [rig] if rig is not None else with_telemetry:
        d = per[name]
        first = next((c for c in d["configuration"] if c is not None), "unknown")
        configuration = [first if c is None else c for c in d["configuration"]]
        out.append(Recording(name, d["telemetry"], d["status"], d["event"], sorted(channels), configuration,
                             d["rx_telemetry"], d["rx_event"], cut))
    return out


@dataclass
class Timeline:
    """The report's time axis: the daemon's clock (its telemetry's `t`); where the daemon restarted
    within the recording (its clock starts again), each later run follows the one before after the
    time the recorder saw between them, so the axis only moves forward."""

    t: np.ndarray  # per telemetry message
    starts: list[int]  # the first message of each daemon run
    offsets: list[float]  # added to a run's daemon time

    @property
    def restarted(self) -> bool:
        return len(self.starts) > 1

    def at(self, t: float, received: float, received_t: list[float], daemon_t: np.ndarray) -> float:
        """Where a record of daemon time `t`, received at `received`, falls: in the run whose daemon
        time and receive time it is nearest to (an event carries its run's clock)."""
        ends = self.starts[1:] + [len(self.t)]

        def off(lo, hi, x):
            return max(lo - x, 0.0, x - hi)

        k = min(range(len(self.starts)), key=lambda k: off(daemon_t[self.starts[k]], daemon_t[ends[k] - 1], t)
                + off(received_t[self.starts[k]], received_t[ends[k] - 1], received))
        return t + self.offsets[k]


def run_starts(t) -> list[int]:
    """The first sample of each daemon run in telemetry times `t`: its clock starts again at a restart."""
    return [0] + [int(i) + 1 for i in np.flatnonzero(np.diff(np.asarray(t, dtype=float)) <= 0)]


def timeline(rec: Recording) -> Timeline:
    daemon = rec.telemetry.column("t")
    rx = np.array(rec.received, dtype=float) if len(rec.received) == len(daemon) else daemon
    starts = run_starts(daemon)
    t, offsets = daemon.copy(), [0.0]
    for k in starts[1:]:
        offsets.append(float(t[k - 1] + max(rx[k] - rx[k - 1], 0.0) - daemon[k]))
        t[k:] = daemon[k:] + offsets[-1]
    return Timeline(t, starts, offsets)


def _continuous_yaw(att, *others):
    """The yaw (column 1) of the attitude and of the earth-frame `others` (reference, base), each
    made continuous and on the attitude's turn at the start: the daemon's yaw is continuous
    (gspd.control.euler.ContinuousYaw); a recording made before it wraps at ±180°, and on a rig facing south
    its yaw error read 360° at each crossing."""
    if att is None or len(att) == 0:
        return (att, *others)
    att = att.copy()
    att[:, 1] = np.unwrap(att[:, 1])
    out = [att]
    for x in others:
        if x is not None and len(x):
            x = x.copy()
            x[:, 1] = np.unwrap(x[:, 1])
            x[:, 1] += 2.0 * np.pi * np.round((att[0, 1] - x[0, 1]) / (2.0 * np.pi))
        out.append(x)
    return tuple(out)


def as_run(rec: Recording, load: dict | None = None) -> Run:
    """The recording as a Run; with `load` (a config's [load]) the moment figures come from the
    AHRS's gyro rates and the rate of the commanded servo angles (a real rig reports no joint angle)."""
    col = rec.telemetry.column
    att, ref, base = _continuous_yaw(col("attitude"), col("reference"), col("base"))
    t, command = timeline(rec).t, col("command")
    joint = np.gradient(command, t, axis=0) if len(t) > 1 else np.zeros_like(command)
    return Run(t=t, attitude=att, reference=ref, base=base, command=command,
               pulses=col("pulse_us"), measured=att, stats={}, platform_rate=col("rate"), joint_rate=joint, load=load)


def report(path: Path, out: Path, log=print, load_table: dict | None = None, rec: Recording | None = None) -> dict:
    """`load_table`: the rig's [load] (a config's; default the built-in one) for the moment figures;
    `rec`: the file already loaded."""
    from . import plots
    from .config import load_config

    rec = rec if rec is not None else load(path)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run = as_run(rec, load_table if load_table is not None else load_config()["load"])
    tl = timeline(rec)
    running = np.array([m in ("RUNNING", "DEGRADED") for m in rec.telemetry.mode])  # a pipeline in command
    ran = bool(running.sum() >= 2)
    m = _metrics_running(run, running if ran else np.ones(len(running), bool))
    # the telemetry's t: the same clock as the summary's transitions (later daemon runs placed after the first)
    axis = "daemon time (s)" + (f"; {len(tl.starts) - 1} restart(s): later runs placed at the recorder's time" if tl.restarted else "")
    drawn = _broken(run, tl.starts)
    files = {
        "attitude": plots.time_histories({rec.rig: drawn}, out / "attitude.png", title=f"{path.name}: attitude, reference",
                                         time_label=axis),
        "commands": plots.commands_pulses(drawn, out / "commands.png", time_label=axis),
        "timing": plots.timing_histogram(rec.telemetry.column("compute_us"), rec.telemetry.column("jitter_us"), out / "timing.png"),
        "modes": plots.mode_timeline(run.t, rec.telemetry.mode, rec.telemetry.column("faults"),
                                     out / "modes.png", time_label=axis),
    }
    daemon_t = rec.telemetry.column("t")
    rx = rec.event_received if len(rec.event_received) == len(rec.events) else [None] * len(rec.events)
    transitions = [{"t": tl.at(e["t"], r, rec.received, daemon_t) if tl.restarted and r is not None else e["t"], "daemon_t": e["t"],
                    "from": e.get("from"), "to": e.get("to"), "reason": e.get("reason")}
                   for e, r in zip(rec.events, rx) if e.get("kind") == "transition"]
    ends = tl.starts[1:] + [len(daemon_t)]
    daemon_runs = [{"daemon_t_start_s": float(daemon_t[a]), "daemon_t_end_s": float(daemon_t[b - 1]), "t_start_s": float(run.t[a])}
                   for a, b in zip(tl.starts, ends)]
    summary = {"file": str(path), "rig": rec.rig, "t_start_s": float(run.t[0]), "t_end_s": float(run.t[-1]),
               "duration_s": float(run.t[-1] - run.t[0]), "telemetry_messages": len(rec.telemetry),
               "status_messages": len(rec.status), "events": len(rec.events), "daemon_runs": daemon_runs,
               "metrics_while_running": m, "loop_ran": ran, "transitions": transitions,
               "plots": {k: str(v.name) for k, v in files.items()}, "sway": base_sway(run, tl.starts[-1]),
               "cut_off": None if rec.cut is None else str(rec.cut)}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    restarts = ([] if not tl.restarted else [
        "", f"The daemon restarted within the recording (its clock started again): {len(daemon_runs)} runs, daemon time "
        + " and ".join(f"{d['daemon_t_start_s']:.1f}–{d['daemon_t_end_s']:.1f} s" for d in daemon_runs)
        + f". The plots' time axis ({run.t[0]:.1f}–{run.t[-1]:.1f} s) is the first run's clock, each later run placed after "
        "the one before at the time the recorder saw between them; so are the transitions below. The base sway is the last run's."])
    span = f"daemon time {daemon_t[0]:.1f}–{daemon_t[-1]:.1f} s (the plots' time axis)" if not tl.restarted else "restarted (below)"
    lines = [f"# Run report: {path.name}", "", f"Rig `{rec.rig}`, {span}, {len(rec.telemetry)} telemetry messages, "
             f"{len(rec.status)} status, {len(rec.events)} events.", *restarts, *([] if rec.cut is None else ["", f"**Incomplete:** {rec.cut}; "
             f"this report covers what was recorded {rec.cut.until}."]), "", "## Metrics (" + ("while RUNNING" if ran else "over the whole recording: the loop never ran in it (never RUNNING or "
             "DEGRADED), so these are of the safe pose") + "; degrees, except control_moment_rms in mN·m and power_mean in W)", "",
             "| metric | value |", "|---|---|"]
    lines += [f"| {k} | {v:.4f} |" for k, v in m.items() if isinstance(v, float)]
    lines += ["", "Definitions as in `gspd bench compare` (docs/control.md), on the measured attitude; `disturbance_rms`",
              "is taken over the whole RUNNING time; the moment and power from the gyro rates, the commanded servo angles'",
              "rate and the config's [load] (gspd.effort).", "",
              "## Transitions (" + ("the plots' time axis; its daemon time in brackets" if tl.restarted else "daemon time") + ")", ""]
    lines += [_transition_line(e, tl.restarted) for e in transitions] or ["- none"]
    lines += ["", "## Base sway", ""] + sway_lines(summary["sway"])
    lines += ["", "## Plots", ""] + [f"![{k}]({v.name})" for k, v in files.items()]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    log(f"wrote {out}/summary.md, summary.json and {len(files)} plots")
    return summary


def base_sway(run: Run, start: int | None = None) -> dict:
    """Per axis the base's dominant line (`gspd.sway`), from the attitude less the commanded servo
    angle, over the samples from `start` (default: the last daemon run's first, where the clock
    started again); {"none": reason} when the recording is too short to tell."""
    from .config import AXES
    from .sway import line

    start = run_starts(run.t)[-1] if start is None else start  # a restart within the recording: its last run
    base, t = (run.attitude - run.command)[start:], run.t[start:]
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


def _transition_line(e: dict, restarted: bool) -> str:
    when = f"{e['t']:.2f} s" + (f" [{e['daemon_t']:.2f} s]" if restarted else "")
    return f"- t = {when}: {e['from']} → {e['to']} ({e['reason']})"


DRAWN_BUCKETS = 2000  # a plot is 1000 px wide: more than the extremes of this many slices draws nothing more


def _envelope(run: Run, starts: list[int], buckets: int = DRAWN_BUCKETS) -> tuple[Run, list[int]]:
    """`run` thinned for drawing: in each of `buckets` slices of it, the samples where any drawn
    column (attitude, reference, base, command, pulses) has its minimum or maximum, so every peak
    is drawn where it was; and where each daemon run starts in it. An hour at 200 Hz drew 720 000
    points a line (1.2 GB, tens of seconds); now at most a few tens of thousands."""
    n = len(run.t)
    if n <= 8 * buckets:
        return run, starts
    cols = np.hstack([c for c in (run.attitude, run.reference, run.base, run.command, run.pulses) if c is not None])
    size = -(-n // buckets)
    padded = np.pad(cols, ((0, buckets * size - n), (0, 0)), mode="edge").reshape(buckets, size, -1)
    base = (np.arange(buckets) * size)[:, None]
    ends = [0, n - 1] + [i for k in starts[1:] for i in (k - 1, k)]
    idx = np.unique(np.concatenate([(padded.argmin(axis=1) + base).ravel(), (padded.argmax(axis=1) + base).ravel(), ends]))
    idx = idx[idx < n]

    return _mapped(run, lambda x: x[idx]), [int(i) for i in np.searchsorted(idx, starts)]


def _broken(run: Run, starts: list[int]) -> Run:
    """`run` for drawing: thinned to its extremes (`_envelope`), with a row of NaN before each later
    daemon run, so no line joins two runs."""
    run, starts = _envelope(run, starts)
    if len(starts) < 2:
        return run
    cut = np.array(starts[1:])
    gapped = _mapped(run, lambda x: np.insert(np.asarray(x, dtype=float), cut, np.nan, axis=0))
    gapped.t = np.insert(run.t, cut, run.t[cut - 1])  # the NaN rows at the time before them
    return gapped


def _mapped(run: Run, f) -> Run:
    """`run` with `f` applied to each of its per-sample arrays (t and the series; a missing base stays
    None): the one place a report derives a Run from another."""
    def g(x):
        return None if x is None else f(x)

    return Run(t=f(run.t), attitude=g(run.attitude), reference=g(run.reference), base=g(run.base), command=g(run.command),
               pulses=g(run.pulses), measured=g(run.measured), stats={}, platform_rate=g(run.platform_rate),
               joint_rate=g(run.joint_rate), load=run.load)


def _sub_run(run: Run, keep: np.ndarray) -> Run:
    """The samples of `run` where `keep`, on a clock from 0."""
    sub = _mapped(run, lambda x: x[keep])
    sub.t = sub.t - sub.t[0]
    return sub


def _metrics_running(run: Run, running: np.ndarray) -> dict:
    return metrics(_sub_run(run, running), disturbance_window=(0.0, float("inf")), settle_s=0.0)



# A part of a run shorter than this is listed but not compared: its RMS says little, and a move's
# settling would dominate it.
MIN_SEGMENT_S = 2.0
# Base motion below this RMS on an axis is nothing to stabilize against (as the status's ratio,
# gspd.daemon.reporter.Stabilization).
MIN_BASE_DEG = 0.2
# Runs whose base moved by more than this factor apart on an axis are flagged: on a real rig two
# runs never see the same motion, and then their error ÷ base motion is the fairer figure.
BASE_ALIKE = 1.25


def segments(rec: Recording) -> list[tuple[str, np.ndarray]]:
    """The parts of the run a controller had the rig: each stretch of RUNNING or DEGRADED telemetry
    with one configuration in command (DEGRADED's is the fallback's), labelled by it, with its
    samples as a mask. A daemon restart (the clock starts again) also ends a stretch."""
    tel = rec.telemetry
    keys = [(c, m) if m in ("RUNNING", "DEGRADED") else None for c, m in zip(rec.configuration, tel.mode)]
    t = tel.column("t")
    out, start = [], None
    for i in range(len(tel) + 1):
        ends = i == len(tel) or keys[i] != keys[i - 1] or (i > 0 and t[i] <= t[i - 1])
        if start is not None and ends:
            mask = np.zeros(len(tel), bool)
            mask[start:i] = True
            c, mode = keys[start]
            out.append((c if mode == "RUNNING" else f"{c} (DEGRADED)", mask))
            start = None
        if i < len(tel) and keys[i] is not None and start is None:
            start = i
    return out


def segment_figures(run: Run, mask: np.ndarray) -> dict:
    """The comparison metrics of one part, with its base motion (the attitude less the commanded
    servo angle, RMS about its mean) and per axis the error ÷ that motion: the share of the base's
    motion the loop let through, comparable across runs that saw different motion."""
    from .config import AXES

    sub = _sub_run(run, mask)
    m = metrics(sub, disturbance_window=(0.0, float("inf")), settle_s=0.0)
    base = np.degrees(sub.attitude - sub.command).std(axis=0)
    per = m["per_axis_tracking_rms"]
    through = {a: (per[a] / float(base[i]) if base[i] >= MIN_BASE_DEG else None) for i, a in enumerate(AXES)}
    return {**m, "duration_s": float(sub.t[-1]), "samples": int(mask.sum()),
            "base_rms": {a: float(base[i]) for i, a in enumerate(AXES)}, "error_over_base": through}


def _names(paths: list[Path], rigs: list[str] | None = None) -> list[str]:
    """A folder name per recording: its file's stem (and its rig's name where the file holds several
    rigs), numbered where two are alike."""
    names, seen = [], {}
    rigs = rigs or [None] * len(paths)
    for p, rig in zip(paths, rigs):
        shared = len({r for q, r in zip(paths, rigs) if q == p}) > 1  # one file, several rigs
        stem = Path(p).stem + (f"-{rig}" if shared else "")
        seen[stem] = seen.get(stem, 0) + 1
        names.append(stem if seen[stem] == 1 else f"{stem}-{seen[stem]}")
    return names


def compare(paths: list[Path], out: Path, log=print, load_table: dict | None = None,
            recs: list[Recording] | None = None) -> dict:
    """Each recording's own report (in `out`/<name> when there are several, else in `out`) and the
    controllers they ran compared: per configuration stretch the tracking, its ratio to the first
    stretch's, the base motion and the error ÷ base motion, the effort; compare.md, compare.json and
    compare.png (every stretch's error per axis on one scale). Every file is read (or `recs`, the
    files already loaded) before anything is written, so a bad one leaves no half-made folder."""
    from . import plots
    from .config import AXES, load_config

    paths = [Path(p) for p in paths]
    recs = recs if recs is not None else [load(p) for p in paths]
    load_table = load_table if load_table is not None else load_config()["load"]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    several = len(paths) > 1
    rows, runs, short = [], {}, []
    for name, path, rec in zip(_names(paths, [r.rig for r in recs]), paths, recs):
        report(path, out / name if several else out, log, load_table, rec=rec)
        run = as_run(rec, load_table)
        labels: dict[str, int] = {}
        for conf, mask in segments(rec):
            labels[conf] = labels.get(conf, 0) + 1
            label = (f"{name}: " if several else "") + conf + (f" #{labels[conf]}" if labels[conf] > 1 else "")
            if mask.sum() < 3 or run.t[mask][-1] - run.t[mask][0] < MIN_SEGMENT_S:
                short.append(label)
                continue
            f = segment_figures(run, mask)
            rows.append({"label": label, "file": str(path), "rig": rec.rig, "configuration": conf,
                         "t_start_s": float(run.t[mask][0]), **f})
            runs[label] = _sub_run(run, mask)
    summary = {"files": [str(p) for p in paths], "rows": rows, "too_short": short, "min_segment_s": MIN_SEGMENT_S}
    if len(rows) < 2:
        why = ("one controller stretch" if rows else "no controller stretch") + f" of {MIN_SEGMENT_S:g} s or more"
        summary["compared"] = False
        if several or short:
            log(f"no comparison: the recording{'s' if several else ''} had {why}"
                + (f" ({len(short)} shorter: {', '.join(short)})" if short else ""))
        stale = [f for f in (out / "compare.md", out / "compare.json", out / "compare.png") if f.is_file()]
        for f in stale:  # an earlier report's comparison in the same --out would read as this one's
            f.unlink()
        if stale:
            log(f"removed the comparison an earlier report left in {out} ({', '.join(f.name for f in stale)})")
        return summary
    first = rows[0]
    for r in rows:
        r["tracking_rms_over_first"] = r["tracking_rms"] / first["tracking_rms"] if first["tracking_rms"] > 0 else None
        r["base_unlike_first"] = [a for a in AXES if max(r["base_rms"][a], first["base_rms"][a]) >= MIN_BASE_DEG
                                  and max(r["base_rms"][a], first["base_rms"][a])
                                  > BASE_ALIKE * max(min(r["base_rms"][a], first["base_rms"][a]), 1e-9)]
    summary["compared"] = True
    summary["plot"] = plots.compare_grid(runs, {k: r["per_axis_tracking_rms"] for k, r in zip(runs, rows)},
                                         out / "compare.png", "tracking error per controller stretch").name
    (out / "compare.json").write_text(json.dumps(summary, indent=1))
    (out / "compare.md").write_text("\n".join(compare_lines(summary)) + "\n")
    log(f"wrote {out}/compare.md, compare.json and compare.png: {len(rows)} controller stretches compared")
    return summary


def compare_lines(summary: dict) -> list[str]:
    """compare.md: the table, and which rows saw a base motion unlike the first's."""
    from .config import AXES

    def trio(d: dict, fmt: str = "{:.2f}") -> str:
        return " / ".join("–" if d[a] is None else fmt.format(d[a]) for a in AXES)

    rows = summary["rows"]
    lines = ["# Controllers compared: " + ", ".join(Path(f).name for f in summary["files"]), "",
             "Each row is a stretch of RUNNING (or DEGRADED) with one configuration in command, in the order the "
             f"recordings give; stretches under {summary['min_segment_s']:g} s are left out. Degrees, per axis "
             "pitch / yaw / roll; the control moment in mN·m.", "",
             "| stretch | rig | s | tracking RMS | ÷ first | max | RMS per axis | base motion RMS | error ÷ base motion "
             "| command rate (°/s) | moment |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ratio = r["tracking_rms_over_first"]
        lines.append(f"| {r['label']} | {r['rig']} | {r['duration_s']:.1f} | {r['tracking_rms']:.3f} | "
                     f"{'–' if ratio is None else f'{ratio:.2f}'} | {r['tracking_max']:.2f} | "
                     f"{trio(r['per_axis_tracking_rms'])} | {trio(r['base_rms'])} | {trio(r['error_over_base'])} | "
                     f"{r['effort_rate_rms']:.1f} | {r.get('control_moment_rms', float('nan')):.1f} |")
    lines += ["", "The base motion is the attitude less the commanded servo angle, RMS about its mean (the servo's "
              "lag adds to it); error ÷ base motion is the share of it the loop let through (– where the base "
              f"moved under {MIN_BASE_DEG:g}° RMS). On a real rig no two runs see the same motion: where it differs, "
              "compare that share, not the RMS."]
    unlike = [(r["label"], r["base_unlike_first"]) for r in rows[1:] if r["base_unlike_first"]]
    lines += [""] + ([f"- {label}: the base moved more than {BASE_ALIKE:g}× unlike the first stretch's on "
                      f"{', '.join(axes)}" for label, axes in unlike] or ["- Every stretch saw a base motion within "
                                                                           f"{BASE_ALIKE:g}× of the first's on every axis."])
    if summary["too_short"]:
        lines += [f"- Left out, under {summary['min_segment_s']:g} s: {', '.join(summary['too_short'])}."]
    return lines + ["", f"![tracking error]({summary['plot']})"]
