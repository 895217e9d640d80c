"""`gspd bench robust`: every configuration over rigs sampled from the uncertainty set, on the lockstep rig.

The set is data (`[uncertainty]` in the config): per axis the servo's natural frequency (× the
config's), damping and slew (× the config's); the AHRS latency, an extra transport delay, the AHRS
noise (× the datasheet's) and the operating pitch. N rigs are drawn by Latin hypercube (scipy.qmc,
seeded); each runs every configuration on the campaign scenario (trajectory, base motion, noise),
with the controllers designed once, for the config's nominal model, as `gspd run` would use them.

Per run: tracking RMS and max, disturbance RMS, effort, command rate, and stability: finite, the
error's RMS over the last quarter no more than 1.5× (+0.5°) that over the second quarter (no
growing oscillation), and a maximum below 45°. A double loop passes a rig when it is stable, its
tracking RMS is at most the PID's on that rig and its maximum at most 10°; the campaign reports,
per configuration, how many rigs pass each criterion (the figures issue 10 sets: stable on 100 %,
≤ 0.6× the PID on ≥ 95 %, ≤ 1.0× and ≤ 10° on every rig). `--corners` runs the set's corners too
(`corner_rigs`), for the scenario's whole duration, and judges them apart: a double loop holds them
when it is stable, ≤ 1.0× the PID and within 10° on every one.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import AXES, Config

# (name, [uncertainty] key, per axis?) in the order of the hypercube's dimensions
PARAMS = (
    ("servo_freq_scale", True), ("servo_damping", True), ("slew_scale", True), ("ahrs_latency_s", False),
    ("extra_delay_s", False), ("noise_scale", False), ("operating_pitch_deg", False),
)
DOUBLE_LOOPS = ("mpc/hinf", "idmpc/hinf", "mpc/mixed", "idmpc/mixed")
BASELINE = "pid"
# Dimensions the hypercube takes only where their interval is not a point, so a set without them
# draws the rigs it drew before they existed
OPTIONAL_PARAMS = (("servo_scale", True),)
MAX_DEG = 10.0  # issue 10: the tracking error's maximum on every rig; a run past it swung


class RobustError(ValueError):
    """Bad campaign arguments; the message names the option."""

    code = 64  # sysexits.h EX_USAGE


class SchedulerError(RobustError):
    """The dask scheduler given is not there."""

    code = 69  # sysexits.h EX_UNAVAILABLE


def check_workers(workers: int) -> None:
    """`--workers` names a count of processes: at least one."""
    if workers < 1:
        raise RobustError(f"--workers must be at least 1, got {workers}")


def _dask_client(address: str):
    """A dask.distributed client on `address` (the optional `cluster` extra)."""
    try:
        from distributed import Client
    except ImportError:
        raise SchedulerError("--scheduler needs dask.distributed: pip install 'gspd[cluster]'") from None
    try:
        return Client(address, timeout="10s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise SchedulerError(f"--scheduler {address}: no dask scheduler reachable there ({type(exc).__name__}: "
                             f"{str(exc).splitlines()[0] if str(exc) else 'no answer'})") from None


def _results(tasks: list, workers: int, scheduler: str | None, fn=None):
    """Each task's result `fn(task)` (a campaign run) as it completes: local worker processes, or the
    dask cluster at `scheduler`."""
    fn = fn or _task
    if scheduler:
        from distributed import as_completed as completed

        client = _dask_client(scheduler)
        try:
            with client.as_current():
                futures = client.map(fn, tasks, pure=False)
                for fut in completed(futures):
                    yield fut.result()
        finally:
            client.close()
        return
    # forkserver on every Python: the default (fork) until 3.14 copies a parent that has threads (tqdm's
    # monitor, BLAS pools), which can deadlock a child, and 3.12+ warns of it; 3.14 defaults to it.
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("forkserver"))
    try:
        for fut in as_completed([pool.submit(fn, t) for t in tasks]):
            yield fut.result()
    finally:  # stopped early (Ctrl-C, SIGTERM, a run that raised): the queued runs are dropped, not run
        pool.shutdown(wait=True, cancel_futures=True)


def sample_rigs(cfg: Config, n: int, seed: int) -> list[dict]:
    """`n` rigs from the uncertainty set by Latin hypercube: each a dict of parameter → value (per axis
    a dict of axis → value)."""
    from scipy.stats import qmc

    if n < 1:
        raise RobustError(f"--samples must be at least 1, got {n}")
    unc = cfg["uncertainty"]
    drawn = PARAMS + tuple((name, per_axis) for name, per_axis in OPTIONAL_PARAMS if unc[name][0] < unc[name][1])
    dims = sum(3 if per_axis else 1 for _, per_axis in drawn)
    u = qmc.LatinHypercube(d=dims, seed=seed).random(n)
    rigs = []
    for row in u:
        k, rig = 0, {}
        for name, per_axis in OPTIONAL_PARAMS:  # a point, unless drawn below
            rig[name] = dict.fromkeys(AXES, float(unc[name][0])) if per_axis else float(unc[name][0])
        for name, per_axis in drawn:
            lo, hi = unc[name]
            if per_axis:
                rig[name] = {a: float(lo + (hi - lo) * row[k + i]) for i, a in enumerate(AXES)}
                k += 3
            else:
                rig[name] = float(lo + (hi - lo) * row[k])
                k += 1
        rigs.append(rig)
    return rigs


# The corners `--corners` runs: both ends of the parameters that move the loop most, every axis
# alike, the AHRS latency and the extra delay together; the slew at its slower end. The Latin
# hypercube rarely comes near a corner, and a knob can win the samples and swing a corner
# (docs/control.md § "The H∞ rows' outer knobs": the slow, lightly damped, late corner).
CORNER_AXES = ("servo_freq_scale", "servo_damping", "delay", "noise_scale", "operating_pitch_deg", "servo_scale")


def corner_rigs(cfg: Config, pitch_deg: float | None = None) -> list[dict]:
    """The set's corners along CORNER_AXES (2⁵ = 32 with the defaults, whose servo_scale is a point;
    fewer where an interval is a point), in the sample format of `sample_rigs`; with `pitch_deg`,
    every corner at that operating pitch instead of the set's ends (16 with the defaults)."""
    import itertools

    unc = cfg["uncertainty"]
    end = lambda key, hi: unc[key][1] if hi else unc[key][0]  # noqa: E731
    out, seen = [], set()
    for ends in itertools.product((False, True), repeat=len(CORNER_AXES)):
        c = dict(zip(CORNER_AXES, ends))
        rig = {"servo_freq_scale": dict.fromkeys(AXES, end("servo_freq_scale", c["servo_freq_scale"])),
               "servo_damping": dict.fromkeys(AXES, end("servo_damping", c["servo_damping"])),
               "slew_scale": dict.fromkeys(AXES, unc["slew_scale"][0]),
               "ahrs_latency_s": end("ahrs_latency_s", c["delay"]), "extra_delay_s": end("extra_delay_s", c["delay"]),
               "noise_scale": end("noise_scale", c["noise_scale"]),
               "operating_pitch_deg": end("operating_pitch_deg", c["operating_pitch_deg"]) if pitch_deg is None else pitch_deg,
               "servo_scale": dict.fromkeys(AXES, end("servo_scale", c["servo_scale"]))}
        key = json.dumps(rig, sort_keys=True)
        if key not in seen:
            seen.add(key)
            out.append(rig)
    return out


def describe_rig(rig: dict) -> str:
    """One line for a rig: servos (× the config's bandwidth, damping, slew; per axis where they differ),
    delays, noise and pitch."""
    def each(key: str, fmt: str) -> str:
        v = rig[key]
        vals = {fmt.format(x) for x in v.values()}
        return vals.pop() if len(vals) == 1 else "/".join(fmt.format(v[a]) for a in AXES)
    turn = rig.get("servo_scale")
    turn = "" if turn is None or all(v == 1.0 for v in turn.values()) else f", turn {each('servo_scale', '{:.2f}')}× per µs"
    return (f"servos {each('servo_freq_scale', '{:.2f}')}×, ζ {each('servo_damping', '{:.2f}')}, slew "
            f"{each('slew_scale', '{:.2f}')}×{turn}; {1e3 * rig['ahrs_latency_s']:.0f} + {1e3 * rig['extra_delay_s']:.0f} ms; "
            f"noise {rig['noise_scale']:.2g}×; pitch {rig['operating_pitch_deg']:+.0f}°")


def rig_scenario(cfg: Config, base, rig: dict):
    """The campaign scenario with the plant of `rig` (the config's servos scaled; latency, noise, pitch)."""
    from sim.scenario import scenario_from_dict

    raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.raw.items()}
    raw["servos"] = {}
    for a in AXES:
        s = dict(cfg["servos"][a])
        s["natural_freq_hz"] *= rig["servo_freq_scale"][a]
        s["damping"] = rig["servo_damping"][a]
        s["slew_deg_s"] *= rig["slew_scale"][a]
        s["us_per_rad"] /= rig.get("servo_scale", {}).get(a, 1.0)  # turns more per µs: fewer µs per rad
        raw["servos"][a] = s
    ahrs = dict(base["ahrs"])
    ahrs["latency_s"] = rig["ahrs_latency_s"] + rig["extra_delay_s"]
    ahrs["euler_noise_deg"] *= rig["noise_scale"]
    ahrs["gyro_noise_dps_rthz"] *= rig["noise_scale"]
    raw["ahrs"] = ahrs
    ref = {k: list(v) for k, v in base["reference"].items()}
    if rig["operating_pitch_deg"]:
        ref["step"] = ref["step"] + [{"axis": "pitch", "at": 0.0, "amplitude_deg": rig["operating_pitch_deg"], "rise_s": 1.0}]
    raw["reference"] = ref
    return scenario_from_dict(raw, f"{base.source} (robust sample)")


def stable(err_deg: np.ndarray) -> bool:
    """Finite, no growing oscillation (last quarter vs second quarter), below 45°."""
    if not np.all(np.isfinite(err_deg)):
        return False
    n = len(err_deg)
    rms = lambda x: float(np.sqrt(np.mean(x ** 2)))  # noqa: E731
    return rms(err_deg[3 * n // 4:]) <= 1.5 * rms(err_deg[n // 4: n // 2]) + 0.5 and float(np.abs(err_deg).max()) < 45.0


def run_one(cfg: Config, scenario, name: str, artifact, duration: float, guarded: bool = False) -> dict:
    """One configuration on one sampled rig: the compare metrics and stability; `guarded`: with the
    daemon's loop guard and its fallback, as `gspd run` runs a double loop (`guard_trip_s`: when it tripped)."""
    from .closedloop import metrics, pulses_in_limits, reference_of, run
    from .control.pipeline import Pipeline, guard_fallback
    from .daemon.loopguard import LoopGuard

    ref = reference_of(scenario)
    pipe = Pipeline(cfg, name, artifact, reference=ref)
    guard = None
    if guarded and pipe.double:
        from .design.guardbounds import guard_bounds

        guard = (LoopGuard(cfg["guard"], pipe.dt, guard_bounds(cfg, artifact, name)),
                 guard_fallback(cfg, ref))
    r = run(cfg, scenario, pipe, duration, guard=guard)
    m = metrics(r)
    trip = r.stats.get("guard_trip")
    m["guard_trip_s"], m["guard_reason"] = (None, None) if trip is None else (float(trip[0]), trip[1])
    err = np.degrees(r.attitude - r.reference)[r.t >= 1.0]
    m["stable"] = stable(err)
    m["pulses_in_limits"] = pulses_in_limits(r, cfg)
    return m


def _task(args) -> tuple[int, str, dict, float]:
    i, name, cfg, scenario, artifact, duration, guarded = args
    t0 = time.perf_counter()
    return i, name, run_one(cfg, scenario, name, artifact, duration, guarded), time.perf_counter() - t0


def summarize(results: list[dict]) -> dict:
    """Per configuration over the rigs of `results` (per rig: configuration → metrics): the pass rates
    of issue 10's criteria and the medians and worsts."""
    out = {}
    pid = np.array([r[BASELINE]["tracking_rms"] for r in results])
    for name in results[0]:
        rms = np.array([r[name]["tracking_rms"] for r in results])
        mx = np.array([r[name]["tracking_max"] for r in results])
        st = np.array([r[name]["stable"] for r in results])
        ratio = rms / pid
        row = {"stable_pct": 100 * st.mean(), "tracking_rms_median": float(np.median(rms)), "tracking_rms_worst": float(rms.max()),
               "tracking_max_worst": float(mx.max()), "ratio_to_pid_median": float(np.median(ratio)),
               "ratio_to_pid_worst": float(ratio.max()), "worst_rig": int(np.argmax(ratio)),
               "le_0p6_pid_pct": 100 * float(np.mean(ratio <= 0.6)), "le_1p0_pid_pct": 100 * float(np.mean(ratio <= 1.0)),
               "max_le_10deg_pct": 100 * float(np.mean(mx <= MAX_DEG)),
               "pulses_in_limits": bool(all(r[name]["pulses_in_limits"] for r in results)),
               "guard_tripped_pct": 100 * float(np.mean([r[name]["guard_trip_s"] is not None for r in results])),
               "control_moment_median": float(np.median([r[name]["control_moment_rms"] for r in results])),
               "command_rate_median": float(np.median([r[name]["effort_rate_rms"] for r in results]))}
        if name in DOUBLE_LOOPS:
            row["holds"] = bool(row["stable_pct"] == 100 and row["le_1p0_pid_pct"] == 100 and row["max_le_10deg_pct"] == 100)
        out[name] = row
    return out


@dataclass
class Campaign:
    rigs: list[dict]
    results: list[dict]  # per rig: configuration → metrics
    wall_s: float
    workers: int
    cpu_s: float
    corners: list[dict] = field(default_factory=list)  # `--corners`: the set's corners (corner_rigs)
    corner_results: list[dict] = field(default_factory=list)
    sampled_wall_s: float | None = None  # until the last sampled rig's last run (the corners' queue after them)

    def summary(self) -> dict:
        out = summarize(self.results)
        for name, row in out.items():
            if name in DOUBLE_LOOPS:
                row["meets_issue_10"] = bool(row["holds"] and row["le_0p6_pid_pct"] >= 95)
        return out

    def corner_summary(self) -> dict:
        return summarize(self.corner_results) if self.corner_results else {}


def controllers_in(cfg: Config, directory: Path) -> dict:
    """Designed controllers to judge instead of designing them: `controller-mixed.json` and
    `controller-hinf.json` in `directory` (as `gspd bench` writes them), checked against the config."""
    from .design.artifact import ArtifactError, check_fingerprint, load_artifact

    out = {}
    for kind in ("mixed", "hinf"):
        try:
            art = load_artifact(directory / f"controller-{kind}.json")
            check_fingerprint(art, type(cfg)({**cfg.raw, "design": {**cfg["design"], "kind": kind}}, cfg.source))
        except ArtifactError as exc:
            raise RobustError(f"--controllers: {exc}") from None
        if art.meta.get("kind") != kind:
            raise RobustError(f"--controllers: {directory / f'controller-{kind}.json'} holds a {art.meta.get('kind')!r} design")
        out[kind] = art
    return out


def campaign(cfg: Config, scenario, *, samples: int, workers: int, seed: int, duration: float, workdir: Path,
             progress: bool = True, log=print, controllers: dict | None = None, guarded: bool = False,
             scheduler: str | None = None, corners: bool = False) -> Campaign:
    """`samples` rigs from the set, `duration` s each; with `corners`, the set's corners too
    (`corner_rigs`), each for the scenario's whole duration, so a transient late in a short run is
    not read as growth."""
    from .bench import design_artifacts
    from .control.pipeline import CONFIGURATIONS

    check_workers(workers)
    rigs = sample_rigs(cfg, samples, seed)
    cnr = corner_rigs(cfg) if corners else []
    if scheduler:
        _dask_client(scheduler).close()  # before the design: an unreachable scheduler says so at once
    where = f"the dask cluster at {scheduler}" if scheduler else f"{workers} worker process(es)"
    log(f"{'the given controllers' if controllers else 'designing the inner loops for the nominal model'}; then {samples} "
        f"rigs × {len(CONFIGURATIONS)} configurations, {duration:g} s each"
        + (f", and the set's {len(cnr)} corners, {scenario['duration']:g} s each" if cnr else "") + f", on {where}")
    arts = controllers or design_artifacts(cfg, workdir)
    tasks = [(i, name, cfg, rig_scenario(cfg, scenario, rig), arts[name.split("/")[1]] if "/" in name else None,
              duration if i < len(rigs) else scenario["duration"], guarded)
             for i, rig in enumerate(rigs + cnr) for name in CONFIGURATIONS]
    results: list[dict] = [{} for _ in rigs + cnr]
    cpu, left, sampled_wall = 0.0, len(rigs) * len(CONFIGURATIONS), None
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), unit="run", desc="gspd bench robust", smoothing=0.05)
    env = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}  # one core per worker, no BLAS pools
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        for i, name, m, dt in _results(tasks, workers, scheduler):
            results[i][name] = m
            cpu += dt if i < len(rigs) else 0.0  # the sampled runs' rate (the corners' runs are longer)
            left -= i < len(rigs)
            if left == 0 and sampled_wall is None:
                sampled_wall = time.perf_counter() - t0
            if bar is not None:
                bar.update()
    finally:
        if bar is not None:
            bar.close()
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    order = list(CONFIGURATIONS)
    results = [{n: r[n] for n in order} for r in results]
    return Campaign(rigs, results[:len(rigs)], time.perf_counter() - t0, workers, cpu, cnr, results[len(rigs):], sampled_wall)


def plot(c: Campaign, path: Path) -> Path:
    """Tracking RMS against each uncertain parameter (per-axis ones: the mean over the axes), per configuration."""
    from .plots import _plt, _save

    plt = _plt()
    fig, axes = plt.subplots(2, 4, figsize=(16, 7), sharey=True)
    names = list(c.results[0])
    def varies(name: str, per_axis: bool) -> bool:
        vals = {x for r in c.rigs if name in r for x in (r[name].values() if per_axis else [r[name]])}
        return len(vals) > 1

    drawn = PARAMS + tuple(p for p in OPTIONAL_PARAMS if varies(*p))  # a point has no panel
    for k, (param, per_axis) in enumerate(drawn):
        ax = axes.flat[k]
        x = np.array([np.mean(list(r[param].values())) if per_axis else r[param] for r in c.rigs])
        for name in names:
            ax.scatter(x, [res[name]["tracking_rms"] for res in c.results], s=10, label=name)
        ax.set_xlabel(param + (" (axis mean)" if per_axis else ""))
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes.flat[0].set_ylabel("tracking RMS (deg)")
    axes.flat[4].set_ylabel("tracking RMS (deg)")
    for ax in axes.flat[len(drawn):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=8)
    fig.suptitle(f"gspd bench robust: {len(c.rigs)} rigs from the uncertainty set, tracking RMS per configuration")
    return _save(fig, path)


def main(args) -> int:
    from sim.scenario import SCENARIO_DIR, load_scenario

    from .cli import out_dir, out_file
    from .config import load_config

    cfg = load_config(args.config)
    sc = load_scenario(args.scenario or SCENARIO_DIR / "compare.toml")
    json_out = out_file(args.json, "--json") if args.json else None
    plot_out = out_file(args.plot, "--plot") if args.plot else None
    try:
        given = controllers_in(cfg, Path(args.controllers)) if args.controllers else None
        c = campaign(cfg, sc, samples=args.samples, workers=args.workers, seed=args.seed, duration=args.duration,
                     workdir=out_dir(args.workdir, "--workdir"), progress=not args.no_progress, controllers=given,
                     guarded=args.guarded, scheduler=args.scheduler, corners=args.corners)
    except RobustError as exc:
        from .cli import UsageError

        raise UsageError(str(exc), exc.code) from None
    s = c.summary()
    runs = len(c.rigs) * len(c.results[0])
    wall = c.sampled_wall_s or c.wall_s
    print(f"{len(c.rigs)} rigs × {len(c.results[0])} configurations in {wall:.0f} s"
          + (f" (with the {len(c.corners)} corners, {c.wall_s:.0f} s in all)" if c.corners else "")
          + f" on {c.workers} worker(s): {len(c.rigs) / wall:.3f} rigs/s, {runs / c.cpu_s:.2f} runs/s per worker")
    print(f"{'configuration':13s} {'stable':>7s} {'≤0.6×PID':>9s} {'≤1.0×PID':>9s} {'max≤10°':>8s} {'RMS med':>8s} "
          f"{'RMS worst':>9s} {'max worst':>9s} {'÷PID med':>8s} {'moment med':>10s} {'rate med':>8s}"
          + (f" {'guard':>6s}" if args.guarded else ""))
    for name, r in s.items():
        flag = "" if "meets_issue_10" not in r else ("  meets issue 10" if r["meets_issue_10"] else "  fails issue 10")
        print(f"{name:13s} {r['stable_pct']:6.1f}% {r['le_0p6_pid_pct']:8.1f}% {r['le_1p0_pid_pct']:8.1f}% "  # 99.5 is not 100
              f"{r['max_le_10deg_pct']:7.1f}% {r['tracking_rms_median']:7.2f}° {r['tracking_rms_worst']:8.2f}° "
              f"{r['tracking_max_worst']:8.1f}° {r['ratio_to_pid_median']:8.2f} {r['control_moment_median']:6.1f} mN·m "
              f"{r['command_rate_median']:4.0f}°/s"
              + (f" {r['guard_tripped_pct']:5.0f}%" if args.guarded else "") + flag)
    cs = c.corner_summary()
    if cs:
        print(f"the set's {len(c.corners)} corners, {sc['duration']:g} s each (a double loop holds them: stable, ≤ 1.0× the PID "
              f"and within 10° on every one)")
        print(f"{'configuration':13s} {'stable':>7s} {'≤1.0×PID':>9s} {'max≤10°':>8s} {'÷PID med':>8s} {'÷PID worst':>10s} "
              f"{'max worst':>9s}" + (f" {'guard':>6s}" if args.guarded else "") + "  worst corner")
        for name, r in cs.items():
            flag = "" if "holds" not in r else ("  holds" if r["holds"] else "  fails")
            print(f"{name:13s} {r['stable_pct']:6.1f}% {r['le_1p0_pid_pct']:8.1f}% {r['max_le_10deg_pct']:7.1f}% "
                  f"{r['ratio_to_pid_median']:8.2f} {r['ratio_to_pid_worst']:10.2f} {r['tracking_max_worst']:8.1f}°"
                  + (f" {r['guard_tripped_pct']:5.0f}%" if args.guarded else "")
                  + f"  {describe_rig(c.corners[r['worst_rig']])}{flag}")
    if json_out:
        doc = {"samples": len(c.rigs), "seed": args.seed, "duration_s": args.duration, "guarded": args.guarded,
               "uncertainty": {k: list(v) for k, v in cfg["uncertainty"].items()},
               "wall_s": c.wall_s, "sampled_wall_s": c.sampled_wall_s, "workers": c.workers, "summary": s,
               "rigs": [{"rig": rig, "results": res} for rig, res in zip(c.rigs, c.results)]}
        if cs:
            doc["corners"] = {"duration_s": sc["duration"], "summary": cs,
                              "rigs": [{"rig": rig, "results": res} for rig, res in zip(c.corners, c.corner_results)]}
        json_out.write_text(json.dumps(doc, indent=1, default=float))
    if plot_out:
        plot(c, plot_out)
    return 0
