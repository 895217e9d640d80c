"""`gspd bench pitch`: the pitch target swept through ±60° on rigs of the uncertainty set, with the
gain schedule on pitch (`controller.decouple`, `gspd.design.schedule`) and without it (the fixed
design: one K at level), each double loop against the PID, on the lockstep rig.

The sweep is a staircase 0 → +A → −A → +¾A → −¾A → 0 (A = --amplitude), each target held 4 s and
reached over 1 s, under the scenario's base motion; the figure is the tracking RMS over the holds at
|pitch| ≥ ¾A, from 0.25 s after each move. Judged over the set, as `gspd bench robust` judges: a loop
that wins on the nominal plant and swings on a slower one is a defect, not a trade-off.
"""

from __future__ import annotations

import json
import math
import os
import time

import numpy as np

from .config import AXES, Config, with_values
from .robust import MAX_DEG

DOUBLE = ("idmpc/mixed", "mpc/hinf")
HOLD_S, MOVE_S, SETTLE_S = 4.0, 1.0, 0.25
WIDE_PULSES = (500.0, 2500.0)  # the SSC-32's full pulse range (SSC-32 manual: 0.50–2.50 ms), for ±90° on pitch


def sweep_scenario(base, amplitude_deg: float = 60.0):
    """`base` (its base motion, noise and plant) under the pitch staircase; no other reference."""
    steps, at, prev = [], 1.0, 0.0
    a = amplitude_deg
    for target in (a, -a, 0.75 * a, -0.75 * a, 0.0):
        d = target - prev
        for part in ((d / 2, d / 2) if abs(d) > 90 else (d,)):  # a scenario step moves at most 90°
            steps.append({"axis": "pitch", "at": at, "amplitude_deg": part, "rise_s": MOVE_S})
        prev, at = target, at + HOLD_S
    return base.with_overrides(reference={"step": steps, "sinusoid": []}, duration=at)


def high_pitch_rms(run, amplitude_deg: float = 60.0) -> tuple[float, list[float], float]:
    """(RMS over the holds at |pitch| ≥ ¾·amplitude, its per-axis RMS, the run's peak error), degrees."""
    pitch = run.reference[:, 0]
    moving = np.abs(np.gradient(pitch, run.t)) > 1e-6
    settled = np.convolve(moving, np.ones(int(round(SETTLE_S / (run.t[1] - run.t[0])))), "full")[:len(pitch)] == 0
    keep = settled & (np.abs(np.degrees(pitch)) >= 0.75 * amplitude_deg - 0.1)
    err = np.degrees(run.attitude - run.reference)
    e = err[keep]
    peak = float(np.abs(err[run.t > 1.0]).max()) if np.all(np.isfinite(err)) else math.inf
    return float(np.sqrt(np.mean(e ** 2))), [float(x) for x in np.sqrt(np.mean(e ** 2, axis=0))], peak


def wide_pitch(cfg: Config, amplitude_deg: float) -> tuple[Config, bool]:
    """`cfg` with a pitch pulse range that reaches the sweep (±amplitude and 10° of base sway), and
    whether it had to be widened to the SSC-32's full range."""
    s = cfg["servos"]["pitch"]
    reach = min(s["center_us"] - s["pulse_min_us"], s["pulse_max_us"] - s["center_us"]) / s["us_per_rad"]
    if math.degrees(reach) >= amplitude_deg + 10.0:
        return cfg, False
    return with_values(cfg, {"servos.pitch.pulse_min_us": WIDE_PULSES[0], "servos.pitch.pulse_max_us": WIDE_PULSES[1]}), True


def fixed_of(cfg: Config) -> Config:
    """The same config without the schedule: K at model.operating_pitch_deg, each servo on its axis."""
    return with_values(cfg, {"controller.decouple": False})


def _task(args) -> tuple[int, str, dict, float]:
    from .closedloop import pulses_in_limits, reference_of, run
    from .control.pipeline import Pipeline

    i, label, cfg, scenario, name, artifact, amplitude = args
    t0 = time.perf_counter()
    r = run(cfg, scenario, Pipeline(cfg, name, artifact, reference=reference_of(scenario)), scenario["duration"])
    rms, axes, peak = high_pitch_rms(r, amplitude)
    return i, label, {"rms": rms, "per_axis_rms": dict(zip(AXES, axes)), "peak": peak, "pulses_in_limits": pulses_in_limits(r, cfg)}, time.perf_counter() - t0


def campaign(cfg: Config, scenario, artifacts: dict, *, rigs: int, seed: int, workers: int, amplitude: float,
             progress: bool = True, corners: bool = False) -> dict:
    """The nominal rig (the scenario's plant) and `rigs` from the set, every row on each; with
    `corners`, the set's corners too (`corner_rigs`, level: the sweep sets the pitch; 16 with the defaults)."""
    from .robust import _results, check_workers, corner_rigs, rig_scenario, sample_rigs

    check_workers(workers)
    samples = [dict(r, operating_pitch_deg=0.0) for r in sample_rigs(cfg, rigs, seed)] if rigs else []
    cnr = corner_rigs(cfg, pitch_deg=0.0) if corners else []
    scenarios = [sweep_scenario(scenario, amplitude)] + [rig_scenario(cfg, sweep_scenario(scenario, amplitude), r) for r in samples + cnr]
    fixed = fixed_of(cfg)
    rows = [("pid", cfg, "pid", None)]
    for name in DOUBLE:
        art = artifacts[name.split("/")[1]]
        rows += [(f"{name} scheduled", cfg, name, art), (f"{name} fixed", fixed, name, art)]
    tasks = [(i, label, c, sc, name, art, amplitude) for i, sc in enumerate(scenarios) for label, c, name, art in rows]
    results: list[dict] = [{} for _ in scenarios]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), unit="run", desc="gspd bench pitch")
    t0, cpu = time.perf_counter(), 0.0
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    for i, label, m, dt in _results(tasks, workers, None, fn=_task):
        results[i][label] = m
        cpu += dt
        if bar is not None:
            bar.update()
    if bar is not None:
        bar.close()
    labels = [r[0] for r in rows]
    return {"amplitude_deg": amplitude, "seed": seed, "rigs": samples, "nominal": results[0],
            "sampled": results[1:1 + len(samples)], "corner_rigs": cnr, "corners": results[1 + len(samples):],
            "labels": labels, "wall_s": time.perf_counter() - t0, "cpu_s": cpu, "workers": workers}


TARGET_RATIO = 0.7  # issue 12: the schedule's tracking at |pitch| ≥ ¾A, ÷ the fixed design's


def ratios(sched: np.ndarray, fixed: np.ndarray) -> dict:
    """Scheduled ÷ fixed over the rigs (the nominal first): on the nominal plant, the medians', the
    worst rigs' (each design's own worst), the set's pooled RMS, and per rig (median, range, how many
    at most TARGET_RATIO). Judged over the set, as `gspd bench robust` judges: the worst and the
    pooled figures are where a design that swings on some rigs shows."""
    per = sched / fixed
    pooled = float(np.sqrt(np.mean(sched ** 2)) / np.sqrt(np.mean(fixed ** 2)))
    return {"nominal_rms": float(per[0]), "median_rms": float(np.median(sched) / np.median(fixed)),
            "worst_rms": float(sched.max() / fixed.max()), "pooled_rms": pooled,
            "per_rig": {"median": float(np.median(per)), "min": float(per.min()), "max": float(per.max()),
                        "at_most_target": int(np.sum(per <= TARGET_RATIO)), "rigs": len(per)}}


def summary(c: dict, with_corners: bool = False) -> dict:
    """Per row: nominal RMS, the set's median and worst RMS, how many rigs swung (peak > 10°); per
    double loop the scheduled ÷ fixed ratios (`ratios`). Over the nominal and the sampled rigs, and
    the corners too `with_corners`."""
    out = {}
    every = [c["nominal"]] + c["sampled"] + (c.get("corners", []) if with_corners else [])
    rms = {label: np.array([r[label]["rms"] for r in every]) for label in c["labels"]}
    for label, x in rms.items():
        peak = np.array([r[label]["peak"] for r in every])
        out[label] = {"nominal_rms": float(x[0]), "median_rms": float(np.median(x)), "worst_rms": float(x.max()),
                      "pooled_rms": float(np.sqrt(np.mean(x ** 2))), "swung": int(np.sum(peak > MAX_DEG)),
                      "rigs": len(every), "pulses_in_limits": all(r[label]["pulses_in_limits"] for r in every)}
    for name in DOUBLE:
        out[f"{name} scheduled"]["ratio_to_fixed"] = ratios(rms[f"{name} scheduled"], rms[f"{name} fixed"])
    return out


def verdicts(s: dict) -> list[str]:
    """One line per double loop: the schedule against the fixed design over the set."""
    lines = []
    for name in DOUBLE:
        sch, fix = s[f"{name} scheduled"], s[f"{name} fixed"]
        r = sch["ratio_to_fixed"]
        held = r["worst_rms"] <= TARGET_RATIO and sch["swung"] == 0
        lines.append(
            f"{name}: over the set, scheduled ÷ fixed {r['worst_rms']:.2f} worst, {r['pooled_rms']:.2f} pooled "
            f"({'≤' if held else 'not ≤'} {TARGET_RATIO:g}; swung {sch['swung']}/{sch['rigs']} against the fixed "
            f"design's {fix['swung']}/{fix['rigs']}); per rig {r['per_rig']['median']:.2f} at the median "
            f"({r['per_rig']['min']:.2f}–{r['per_rig']['max']:.2f}, ≤ {TARGET_RATIO:g} on {r['per_rig']['at_most_target']}"
            f"/{r['per_rig']['rigs']}), {r['nominal_rms']:.2f} on the nominal plant")
    return lines


def main(args) -> int:
    from sim.scenario import SCENARIO_DIR, load_scenario

    from .bench import design_artifacts
    from .cli import UsageError, out_dir, out_file
    from .config import load_config
    from .robust import RobustError, check_workers, corner_rigs

    if not 10.0 <= args.amplitude <= 75.0:
        raise UsageError(f"--amplitude must be in [10, 75] degrees, got {args.amplitude:g}")
    if args.rigs < 0:
        raise UsageError(f"--rigs must be at least 0, got {args.rigs}")
    try:
        check_workers(args.workers)  # before the design, not after it
    except RobustError as exc:
        raise UsageError(str(exc), exc.code) from None
    cfg, widened = wide_pitch(load_config(args.config), args.amplitude)
    sc = load_scenario(args.scenario or SCENARIO_DIR / "compare.toml")
    json_out = out_file(args.json, "--json") if args.json else None
    if widened:
        print(f"gspd bench pitch: the config's pitch pulses do not reach ±{args.amplitude + 10:g}°: the sweep runs with "
              f"servos.pitch.pulse_min_us/pulse_max_us = {WIDE_PULSES[0]:g}/{WIDE_PULSES[1]:g} (the SSC-32's range)")
    print(f"gspd bench pitch: designing the inner loops; then the nominal plant and {args.rigs} rigs of the set"
          + (f" and its {len(corner_rigs(cfg, pitch_deg=0.0))} corners" if args.corners else "")
          + f" × {1 + 2 * len(DOUBLE)} rows, {sweep_scenario(sc, args.amplitude)['duration']:g} s each")
    arts = design_artifacts(cfg, out_dir(args.workdir, "--workdir"))
    try:
        c = campaign(cfg, sc, arts, rigs=args.rigs, seed=args.seed, workers=args.workers, amplitude=args.amplitude,
                     progress=not args.no_progress, corners=args.corners)
    except RobustError as exc:
        raise UsageError(str(exc), exc.code) from None
    n = len(c["sampled"])
    print(f"tracking RMS at |pitch| ≥ {0.75 * args.amplitude:g}° (degrees), in {c['wall_s']:.0f} s on {c['workers']} worker(s)")
    tables = [(f"the nominal plant and {n} rig{'' if n == 1 else 's'} of the set", summary(c))]
    if args.corners:
        tables.append((f"the same and the set's {len(c['corners'])} corners", summary(c, with_corners=True)))
    for title, s in tables:
        print(f"{title}:")
        print(f"{'row':24s} {'nominal':>8s} {'median':>8s} {'worst':>8s} {'swung':>6s}  scheduled ÷ fixed (nominal, median, worst)")
        for label, r in s.items():
            ratio = r.get("ratio_to_fixed")
            tail = "" if ratio is None else f"  {ratio['nominal_rms']:.2f}, {ratio['median_rms']:.2f}, {ratio['worst_rms']:.2f}"
            print(f"{label:24s} {r['nominal_rms']:7.2f}° {r['median_rms']:7.2f}° {r['worst_rms']:7.2f}° {r['swung']:3d}/{r['rigs']}{tail}")
        for line in verdicts(s):
            print(line)
    if json_out:
        out = {**c, "summary": tables[0][1], "widened_pitch_pulses": widened}
        if args.corners:
            out["summary_with_corners"] = tables[1][1]
        json_out.write_text(json.dumps(out, indent=1, default=float))
        print(f"wrote {json_out}")
    return 0
