"""The `gspd` command: run | sim | config | design | bench … (each subcommand imports only what it needs)."""

from __future__ import annotations

import argparse
import errno
import json
import math
import os
import sys
from pathlib import Path

from .design.errors import SynthesisError
from .identify import IdentifyError
from .tomlschema import EXIT_CONFIG, ConfigError

EXIT_USAGE = 64  # sysexits.h EX_USAGE: a command-line argument is wrong
EXIT_CANTCREAT = 73  # sysexits.h EX_CANTCREAT: an output cannot be created where asked


class UsageError(Exception):
    """A command-line argument is wrong; the message names the option. Exits `code`."""

    def __init__(self, message: str, code: int = EXIT_USAGE):
        super().__init__(message)
        self.code = code


def number(kind: type, lo: float, hi: float = math.inf, *, above: bool = False):
    """An argparse `type` for a finite number in [lo, hi] ((lo, hi] with `above`): a bad value is
    refused while parsing, before any design or connection, naming the option and the range."""

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not {'an integer' if kind is int else 'a number'}: {text!r}") from None
        if not (math.isfinite(v) and (v > lo if above else v >= lo) and v <= hi):
            where = [f"more than {lo:g}" if above else f"at least {lo:g}"] if math.isfinite(lo) else []
            where += [f"at most {hi:g}"] if math.isfinite(hi) else []
            raise argparse.ArgumentTypeError(f"must be {' and '.join(where) or 'a finite number'}, got {text}")
        return v

    parse.__name__ = kind.__name__
    return parse


FINITE = number(float, -math.inf)  # any finite float: its range is the daemon's to judge (gspd.commands)


class Parser(argparse.ArgumentParser):
    """argparse, exiting EX_USAGE (64) on a bad argument as gspd's own checks do (not argparse's 2)."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: {message} (see {self.prog} --help)\n")


def out_file(path: str | Path, option: str) -> Path:
    """An output file's path, checked before any work (a design or a campaign is not lost to a path
    it cannot write): its folder exists, it is not a folder, it can be opened for writing."""
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{option} {p}: is a folder; give a file name", EXIT_CANTCREAT)
    if not p.parent.is_dir():
        raise UsageError(f"{option} {p}: folder {p.parent} does not exist", EXIT_CANTCREAT)
    if p.exists() and not p.is_file():  # a FIFO, a device: opening one to probe it could block; ask instead
        if not os.access(p, os.W_OK):
            raise UsageError(f"{option} {p}: cannot write it (Permission denied)", EXIT_CANTCREAT)
        return p
    existed = p.exists()
    try:  # opened for appending, so an existing file keeps its bytes; one created here is removed again
        with open(p, "ab"):
            pass
    except OSError as exc:
        raise UsageError(f"{option} {p}: cannot write it ({exc.strerror or exc})", EXIT_CANTCREAT) from None
    if not existed:
        p.unlink(missing_ok=True)
    return p


def out_dir(path: str | Path, option: str) -> Path:
    """An output folder, created (with its parents) when missing; refused when it is a file."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UsageError(f"{option} {p}: is a file, not a folder", EXIT_CANTCREAT)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{option} {p}: cannot create it ({exc.strerror})", EXIT_CANTCREAT) from None
    return p


def endpoint(value: str, option: str) -> str:
    from .telemetry import endpoint_list, endpoint_problem

    why = endpoint_problem(value)
    if why:
        raise UsageError(f"{option}: {why}")
    return ",".join(endpoint_list(value))


def _cmd_sim(args: argparse.Namespace) -> int:
    from sim.lockstep import Lockstep
    from sim.scenario import load_scenario
    from sim.server import LAG_EVERY_S, LAG_S, RigServer

    scenario = load_scenario(args.scenario)
    duration = scenario["duration"] if args.duration is None else args.duration
    server = RigServer(Lockstep(scenario), out_dir(args.run_dir, "--run-dir"))
    for name, path in server.paths().items():
        print(f"{name}: {path}", flush=True)

    said = [-LAG_EVERY_S]  # the rig time a lag was last said

    def line(rig) -> None:
        print(rig.state_line(), flush=True)
        if server.lag_s > LAG_S and rig.t >= said[0] + LAG_EVERY_S:
            # the rig's physics hold; its timing against the host's did not (at most every LAG_EVERY_S)
            print(f"gspd sim: t={rig.t:.0f} s: behind real time by up to {server.lag_s * 1e3:.0f} ms (a loaded host): the "
                  "host's bytes reached the virtual devices that late", file=sys.stderr, flush=True)
            server.lag_s, said[0] = 0.0, rig.t

    server.serve(duration=duration, every_second=line, ready=lambda: print("ready", flush=True))
    return 0


EXIT_DESIGN = 65  # sysexits.h EX_DATAERR: the design problem has no solution as posed


def _cmd_design(args: argparse.Namespace) -> int:
    import time
    import warnings

    from .config import load_config
    from .design.artifact import write_artifact
    from .design.lmi import SynthesisError
    from .design import schedule, wholeloop
    from .design.rig import design_rig

    cfg = load_config(args.config)
    out = out_file(args.out, "--out")  # before the design, not after it
    pareto_png = out_file(args.pareto, "--pareto") if args.pareto else None
    t0 = time.perf_counter()
    warnings.filterwarnings("ignore", message="Solution may be inaccurate")  # statuses are checked and logged
    try:
        rd = design_rig(cfg, progress=lambda s: print(f"gspd design: {s}", file=sys.stderr, flush=True))
        front = None
        if args.pareto:
            from .design import pareto

            front = pareto.sweep(cfg, axis="pitch", n=args.pareto_points)
        from .config import AXES
        from .control.estimator import sway_hz

        sway = ", ".join(f"{a} {f:g} Hz" for a, f in zip(AXES, sway_hz(cfg)) if f > 0)
        print("gspd design: checking the whole double loop (estimator + MPC law + inner loop + servo + delays) "
              f"on the nominal plant, the uncertainty set's vertices and {cfg['verify']['samples']} sampled rigs"
              + (f", with the base's sway modelled ({sway})" if sway else ""), file=sys.stderr, flush=True)
        whole = wholeloop.check(cfg, rd.K, samples=cfg["verify"]["samples"], seed=cfg["verify"]["seed"])
    except SynthesisError as exc:
        print(f"gspd: design failed: {exc}", file=sys.stderr)
        return EXIT_DESIGN
    for line in wholeloop.describe(whole):
        print(line)
    if not whole["nominal_stable"]:
        print("gspd: design failed: the whole double loop is unstable on the config's own plant (see above); nothing written", file=sys.stderr)
        return EXIT_DESIGN
    if not whole["set_stable"]:
        if cfg["verify"]["require_set_stable"]:
            e = cfg["estimator"]
            print("gspd: design failed: the whole double loop is unstable in the uncertainty set (see above) and "
                  "verify.require_set_stable is true; nothing written (`gspd tune` finds knobs stable on the set"
                  + (f"; the H∞ estimator (estimator.kind = \"hinf\") is not what they were tuned with: a larger estimator.kappa "
                     f"(now {e['kappa']:g}) moves it toward their Kalman filter" if e["kind"] == "hinf" else "")
                  + (f"; with the sway modelled ({sway}), a lower estimator.sway_noise (now {e['sway_noise']:g}) "
                     "follows it more slowly and holds more of the set" if sway else "") + ")", file=sys.stderr)
            return EXIT_DESIGN
        print("gspd design: warning: the whole double loop is unstable on part of the uncertainty set (see above): on such a rig "
              "the daemon's loop guard hands the gimbal to the PID", file=sys.stderr)
    summary = rd.summary()
    summary["whole_loop"] = {**whole, "keys": cfg.loop_keys()}  # what it verified (gspd.design.artifact.loop_changes)
    summary["design_time_s"] = time.perf_counter() - t0
    write_artifact(out, rd.K, fingerprint=cfg.design_fingerprint(), rig=cfg["rig"]["name"], kind=cfg["design"]["kind"], summary=summary)
    for a in rd.axes:
        s = a.design.summary()
        print(f"{a.axis:5s}: gamma bound {s['gamma_bound'] if s['gamma_bound'] is None else round(s['gamma_bound'], 5)} "
              f"actual {s['gamma_actual'] if s['gamma_actual'] is None else round(s['gamma_actual'], 5)}; "
              f"H2 bound {s['h2_bound'] if s['h2_bound'] is None else round(s['h2_bound'], 5)} "
              f"actual {s['h2_actual'] if s['h2_actual'] is None else round(s['h2_actual'], 6)}; "
              f"order {s['controller_order']}, cond(I-XY) {s['cond_I_minus_XY']:.3g}")
    vd = rd.discrete
    print(f"discrete closed loop at {cfg['loop']['rate_hz']:g} Hz: max |z| {vd.abscissa:.5f}, H-inf {vd.hinf:.5g}, H2 {vd.h2:.5g}")
    bad = [r for r in rd.robustness if not r["stable"]]
    print(f"robustness (bandwidth ±30 %, delay ±50 %): {len(rd.robustness) - len(bad)}/{len(rd.robustness)} stable")
    print(schedule.describe(rd.schedule))
    from .design.artifact import load_artifact
    from .design.guardbounds import guard_bounds

    art = load_artifact(out)
    for name in (f"mpc/{cfg['design']['kind']}", f"idmpc/{cfg['design']['kind']}"):
        print(f"{name}: loop guard: {guard_bounds(cfg, art, name).describe()}")
    if front is not None:
        from .design import pareto

        data = pareto.save(front, pareto_png)
        k = front.points[front.knee]
        print(f"Pareto front: {len(front.points)} designs, knee at gamma {k.gamma_bound:.5g} "
              f"({k.gamma_bound / front.gamma_opt:.2f} x gamma_opt); {args.pareto}, {data}")
    print(f"wrote {out} (fingerprint {cfg.design_fingerprint()}) in {summary['design_time_s']:.1f} s")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from .config import load_config
    from .daemon import EXIT_UNAVAILABLE, Daemon, ListenInUse
    from .design.artifact import ArtifactError

    cfg = load_config(args.config)
    try:
        daemon = Daemon(cfg, status_lines=args.status_lines)
    except ArtifactError as exc:
        print(f"gspd: config error: controller.artifact: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except ListenInUse as exc:
        print(f"gspd: {exc}", file=sys.stderr)
        return EXIT_UNAVAILABLE
    return daemon.run(duration=args.duration)


def _cmd_config_check(args: argparse.Namespace) -> int:
    from .config import load_config
    from .design.artifact import ArtifactError, artifact_for

    given = {p for p in (args.file, args.config) if p is not None}
    if len(given) != 1:  # none, or two that differ
        raise UsageError("give the config file once: gspd config check FILE (or --config FILE)")
    args.file = given.pop()
    cfg = load_config(args.file)
    try:
        art = artifact_for(cfg)  # the same check `gspd run` makes
    except ArtifactError as exc:
        print(f"gspd: config error: controller.artifact: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    print(f"{args.file}: config OK (rig {cfg['rig']['name']}, {cfg['loop']['rate_hz']:g} Hz, {cfg['controller']['configuration']})")
    if art is not None:
        print(f"{cfg['controller']['artifact']}: artifact OK (fingerprint {art.fingerprint}, kind {art.meta.get('kind')})")
        print(f"{cfg['controller']['artifact']}: {verified_line(art.meta['design']['whole_loop'])}")
    return 0


def verified_line(whole: dict) -> str:
    """What the artifact's whole-loop check found, as `gspd config check` says it."""
    axes = whole.get("axes", {})
    per = ", ".join(f"{a} {v['vertices_stable']}/{v['vertices']} vertices and {v['sampled_stable']}/{whole.get('samples', 0)} sampled rigs"
                    for a, v in axes.items())
    if whole.get("set_stable"):
        return f"whole double loop verified stable on its plant and the uncertainty set ({per})"
    return (f"whole double loop stable on its plant but NOT on the whole uncertainty set ({per}; designed with "
            "verify.require_set_stable = false): on such a rig the loop guard hands the gimbal to the PID")


def _rig_and_connect(args: argparse.Namespace) -> tuple[str, str]:
    """`--rig` (default: every rig, or the rig of `--config`) and the endpoint to reach it."""
    rig, connect = args.rig, args.connect
    if rig is not None and rig != "*":
        from .config import rig_name_problem

        why = rig_name_problem(rig)
        if why:
            raise UsageError(f"--rig: {why}")
    if args.config is not None:
        from .config import load_config
        from .telemetry import endpoint_list

        cfg = load_config(args.config)
        rig = rig or cfg["rig"]["name"]
        if connect is None:
            eps = endpoint_list(cfg["telemetry"]["listen"]) or endpoint_list(cfg["telemetry"]["connect"])
            connect = ",".join(ep.replace("0.0.0.0", "127.0.0.1") for ep in eps)
    return rig or "*", endpoint(connect or DEFAULT_CONNECT, "--connect")


DEFAULT_CONNECT = "tcp/127.0.0.1:7447"


def _cmd_cmd(args: argparse.Namespace) -> int:
    from . import cmd
    from .commands import SCHEMAS, Reply, parse

    if args.verb == "schema":
        if args.name not in SCHEMAS:
            raise UsageError(f"no verb {args.name!r} (verbs: {', '.join(SCHEMAS)})")
        print(json.dumps(SCHEMAS[args.name], indent=1))
        return 0
    if args.user:
        os.environ["GSPD_ZENOH_USER"] = args.user
    if args.password_file:
        try:
            os.environ["GSPD_ZENOH_PASSWORD"] = Path(args.password_file).read_text().strip()
        except OSError as exc:
            raise UsageError(f"--password-file {args.password_file}: {exc.strerror}", EXIT_NO_DATA) from None
        except UnicodeDecodeError:
            raise UsageError(f"--password-file {args.password_file}: not a text file (the password, one line)") from None
    rig, connect = _rig_and_connect(args)
    if rig == "*":
        raise UsageError("name the rig: --rig NAME or --config FILE")
    verb, body = cmd.payload_of(args)
    refused = parse(verb, json.dumps(body).encode())  # the daemon's own check, before any session
    if isinstance(refused, Reply):
        raise UsageError(f"not sent: {refused.reason} (the daemon would answer {refused.result})")
    return cmd.main(rig, connect, verb, body, timeout=args.timeout)


def _cmd_monitor(args: argparse.Namespace) -> int:
    from .monitor import PlotUnavailable, monitor

    rig, connect = _rig_and_connect(args)
    try:
        seen = monitor(rig, connect, duration=args.duration, plot=args.plot)
    except PlotUnavailable as exc:
        raise UsageError(str(exc), EXIT_UNAVAILABLE) from None
    if not seen:
        print(f"gspd: monitor: nothing received from rig {rig!r} at {connect}: {NO_DATA_HINT}", file=sys.stderr)
        return EXIT_NO_DATA
    return 0


def _cmd_record(args: argparse.Namespace) -> int:
    from .mcapfile import FLUSH_S, Busy, being_written, holds_messages
    from .record import RecordError, record

    out = out_file(args.out, "--out")
    busy = f"--out {out}: another gspd record is writing it now; give another name"
    if being_written(out):
        raise UsageError(busy, EXIT_CANTCREAT)
    if not args.overwrite and holds_messages(out):
        raise UsageError(f"--out {out}: holds a recording already; give another name, or --overwrite to replace it",
                         EXIT_CANTCREAT)
    rig, connect = _rig_and_connect(args)
    try:
        counts = record(out, rig, connect, args.duration)
    except Busy:  # it started between the check above and the open
        raise UsageError(busy, EXIT_CANTCREAT) from None
    except RecordError as exc:
        print(f"gspd: record: writing {out} failed after {exc.seconds:.1f} s ({exc.strerror}); it holds what reached it "
              f"before, all but the last {FLUSH_S:g} s at most (gspd report reads it); received " +
              ", ".join(f"{k} {v}" for k, v in exc.counts.items()), file=sys.stderr)
        return EXIT_IOERR
    if not sum(counts.values()):
        print(f"gspd: record: nothing received from rig {rig!r} at {connect}: {NO_DATA_HINT} ({out} holds no messages)",
              file=sys.stderr)
        return EXIT_NO_DATA
    return 0


EXIT_IOERR = 74  # sysexits.h EX_IOERR: writing an output failed part way (a full disk)
EXIT_NO_DATA = 66  # sysexits.h EX_NOINPUT: the input (the rig's telemetry) never came
NO_DATA_HINT = "is the daemon running, with telemetry on, and reachable there?"


def _cmd_foxglove(args: argparse.Namespace) -> int:
    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port must be in 0..65535, got {args.port}")
    rig, connect = _rig_and_connect(args)
    if args.layout:
        out = out_file(args.layout, "--layout")
        if rig == "*":
            from .config import load_config

            rig = load_config(None)["rig"]["name"]
        from .foxglove_layout import layout_json

        try:
            text = layout_json(rig)
        except ImportError:
            print("gspd: foxglove: --layout needs the foxglove-sdk: pip install 'gspd[foxglove]'", file=sys.stderr)
            return EXIT_UNAVAILABLE
        out.write_text(text + "\n")
        print(f"wrote {out}: the Foxglove layout for rig {rig!r} (Foxglove: Layouts → Import from file)")
        return 0
    try:
        from .foxglove_bridge import serve

        counts = serve(rig, connect, "", args.host, args.port, args.duration)
    except (RuntimeError, OSError) as exc:  # the optional SDK missing, or the port taken
        print(f"gspd: foxglove: {exc}", file=sys.stderr)
        return EXIT_UNAVAILABLE
    if not counts:
        print(f"gspd: foxglove: nothing received from rig {rig!r} at {connect}: {NO_DATA_HINT}", file=sys.stderr)
        return EXIT_NO_DATA
    print("gspd foxglove: forwarded " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    return 0


EXIT_UNAVAILABLE = 69  # sysexits.h EX_UNAVAILABLE


def _cmd_report(args: argparse.Namespace) -> int:
    from .report import ReportError, compare, load_rigs, timeline

    paths = [Path(f) for f in args.file]
    for p in paths:
        if not p.is_file():  # before --out is created: a mistyped name leaves no empty folder
            why = (f"is a folder; give its recordings ({p}/*.mcap)" if p.is_dir() else
                   "no such file" if not p.exists() else "not a regular file")
            print(f"gspd: report: {p}: {why}", file=sys.stderr)
            return EXIT_NO_DATA
    from .config import load_config

    load_table = load_config(args.config)["load"]
    if Path(args.out).exists():
        out_dir(args.out, "--out")  # a file there is refused before the recordings are read
    try:
        pairs = [(p, rec) for p in paths for rec in load_rigs(p, args.rig)]  # every file read before --out is made
        paths, recs = [p for p, _ in pairs], [rec for _, rec in pairs]
        for p in dict.fromkeys(paths):
            cut = [rec for q, rec in pairs if q == p and rec.cut is not None]
            if cut:
                t = timeline(cut[0]).t
                print(f"gspd: report: {p}: {cut[0].cut}; reporting the {t[-1] - t[0]:.1f} s of telemetry recorded {cut[0].cut.until}", file=sys.stderr)
        compare(paths, out_dir(args.out, "--out"), load_table=load_table, recs=recs)
    except ReportError as exc:
        print(f"gspd: report: {exc}", file=sys.stderr)
        return EXIT_DATA
    return 0


EXIT_DATA = 65  # sysexits.h EX_DATAERR


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("gspd")
    except PackageNotFoundError:
        return "unknown (not installed)"


class _Help(argparse.HelpFormatter):
    """Every option's help shows its default (unless the help already says what it is)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text or action.default in (None, argparse.SUPPRESS, False) or not action.option_strings:
            return text
        return f"{text} (default: {action.default})"


def _cmd_tune(args: argparse.Namespace) -> int:
    import warnings

    from .config import design_key, load_config
    from .design.lmi import SynthesisError
    from .design.rig import design_rig
    from .design.tune import MAX_HINF, format_figure, tune, with_values
    from sim.scenario import SCENARIO_DIR, load_scenario

    if args.budget < 1:
        raise UsageError(f"--budget must be at least 1, got {args.budget}")
    if not 0.0 <= args.margin_ms <= 100.0:
        raise UsageError(f"--margin-ms must be in [0, 100], got {args.margin_ms:g}")
    cfg = load_config(args.config)
    out = out_file(args.out, "--out") if args.out else None
    sc = load_scenario(args.scenario or SCENARIO_DIR / "compare.toml")
    warnings.filterwarnings("ignore", message="Solution may be inaccurate")
    if args.pid:
        from .baseline_tune import UNSTABLE, tune_pid

        res = tune_pid(cfg, sc, budget=args.budget, progress=lambda k, best: print(
            f"\rgspd tune: {k}/{args.budget} runs, PID tracking RMS {best:.3f}°", end="", file=sys.stderr, flush=True))
        print(file=sys.stderr)
        for name in res.start:
            print(f"pid.{name:28s} {res.start[name]:>10.4g} -> {res.tuned[name]:.4g}")
        print(f"PID tracking RMS on the nominal rig: {res.start_rms:.3f}° -> {res.tuned_rms:.3f}°; NLPID with these gains "
              f"{res.nlpid_rms:.3f}°; {res.evaluations} runs")
        if res.tuned_rms >= UNSTABLE:
            print("gspd: tune failed: no gains were stable on every vertex of the set; nothing written", file=sys.stderr)
            return EXIT_DESIGN
        return _write_fragment(res.fragment(), out)
    try:
        K = design_rig(with_values(cfg, {design_key(cfg, "inner_gain"): 1.0})).K
    except SynthesisError as exc:
        print(f"gspd: design failed: {exc}", file=sys.stderr)
        return EXIT_DESIGN
    try:
        res = tune(cfg, K, sc, budget=args.budget, margin_s=args.margin_ms / 1e3, max_hinf=args.max_hinf or MAX_HINF,
                   objective_of=args.objective,
                   progress=lambda k, best: print(f"\rgspd tune: {k}/{args.budget} evaluations, {args.objective} "
                                                  + format_figure(args.objective, best),
                                                  end="", file=sys.stderr, flush=True))
    except ValueError as exc:
        raise UsageError(f"--scenario {args.scenario or 'compare.toml'}: {exc}") from None
    print(file=sys.stderr)
    for name in res.start:
        print(f"{name:32s} {res.start[name]:>10.4g} -> {res.tuned[name]:.4g}")
    print(f"worst case over the set: {res.format(res.start_worst)} -> {res.format(res.tuned_worst)}; nominal plant "
          f"{res.format(res.tuned_nominal)}; {res.evaluations} evaluations")
    if not math.isfinite(res.tuned_worst):
        print("gspd: tune failed: no candidate was stable on every vertex of the set with at most --max-hinf "
              f"{args.max_hinf or MAX_HINF:g} of the base's motion through; nothing written", file=sys.stderr)
        return EXIT_DESIGN
    return _write_fragment(res.fragment(), out)


def _write_fragment(text: str, out: Path | None) -> int:
    if out is None:
        print(text, end="")
    else:
        from . import atomicfile

        atomicfile.write_text(out, text)
        print(f"wrote {out}: `gspd design --config` with it, then `gspd bench robust --config` to judge it in closed loop")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="gspd", description="Controller service for a 3-axis gyro-stabilized camera platform.",
                                formatter_class=_Help)
    p.add_argument("--version", action="version", version=f"gspd {_version()}")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run the controller daemon on the devices named in the config")
    r.add_argument("--config", type=Path, required=True, help="gspd config TOML")
    r.add_argument("--duration", type=number(float, 0.0, above=True), default=None, help="stop after this many seconds (default: until SIGTERM)")
    r.add_argument("--status-lines", action="store_true", help="print one status line a second")
    r.set_defaults(func=_cmd_run)
    cf = sub.add_parser("config", help="config tools")
    cfs = cf.add_subparsers(dest="config_command", required=True)
    ck = cfs.add_parser("check", help="validate a config file and its controller artifact")
    ck.add_argument("file", type=Path, nargs="?", default=None, help="gspd config TOML")
    ck.add_argument("--config", type=Path, default=None, help="the same, as the other commands take it")
    ck.set_defaults(func=_cmd_config_check)
    s = sub.add_parser("sim", help="serve the virtual rig on ptys in real time")
    s.add_argument("--scenario", type=Path, default=None, help="scenario TOML (default: built-in defaults)")
    s.add_argument("--run-dir", default="run", help="directory for the device symlinks (default: ./run)")
    s.add_argument("--duration", type=number(float, 0.0), default=None, help="seconds to run (default: the scenario's; 0 = until Ctrl-C)")
    s.set_defaults(func=_cmd_sim)
    d = sub.add_parser("design", help="design the inner-loop controller and write the artifact")
    d.add_argument("--config", type=Path, default=None, help="gspd config TOML (default: built-in defaults)")
    d.add_argument("--out", default="controller.json", help="artifact path (default: controller.json)")
    d.add_argument("--pareto", default=None, help="also sweep gamma and save the front as PNG (+ .json)")
    d.add_argument("--pareto-points", type=number(int, 2, 1000), default=20, help="designs in the sweep")
    d.set_defaults(func=_cmd_design)
    tu = sub.add_parser("tune", help="tune the double loop's knobs for stability over the uncertainty set (whole-loop model), or the PID's gains")
    tu.add_argument("--config", type=Path, default=None, help="gspd config TOML: the start point and the set (default: built-in defaults)")
    tu.add_argument("--scenario", type=Path, default=None, help="training scenario: its base motion (and, for pid-ratio, AHRS noise) is the disturbance to reject "
                    "(default: sim/scenarios/compare.toml)")
    tu.add_argument("--budget", type=int, default=250, help="whole-loop evaluations of the search (each ≈ 1 s here)")
    tu.add_argument("--objective", choices=("pid-ratio", "worst", "nominal", "balanced"), default="pid-ratio",
                    help="pid-ratio: the training scenario's whole motion with the AHRS's noise, the double loop's error ÷ the "
                    "tuned PID's on the nominal plant and every vertex (mean of the worst and the mean, over the axes); or, on "
                    "its sway and bumps alone, the worst vertex's error, the nominal plant's, or their mean; stable on the whole "
                    "set in every case")
    tu.add_argument("--margin-ms", type=float, default=3.0, help="the set's vertices are also checked with this much extra delay")
    tu.add_argument("--max-hinf", type=number(float, 1.0, 1e6), default=None, help="with that delay, the most of the base's "
                    "motion the loop may pass at a vertex (the whole loop's disturbance H-inf; stable is not enough: above "
                    "about 15 the lockstep rig's slow, late corners swung) (default: 15, gspd.design.tune.MAX_HINF)")
    tu.add_argument("--out", default=None, help="write the tuned knobs as a config fragment (TOML) here (default: print it)")
    tu.add_argument("--pid", action="store_true", help="tune the PID baseline's gains instead (the NLPID shares them): lockstep "
                    "runs of the training scenario on the config's nominal rig (a run ≈ 1–3 s here; --budget 60 is plenty)")
    tu.set_defaults(func=_cmd_tune)
    mo = sub.add_parser("monitor", help="live view of a running daemon from zenoh")
    mo.add_argument("--rig", default=None, help="rig name (default: every rig, or the rig of --config)")
    mo.add_argument("--config", type=Path, default=None, help="take the rig and endpoint from this daemon config")
    mo.add_argument("--connect", default=None, help=f"zenoh endpoint of the daemon (default: {DEFAULT_CONNECT}, or --config's)")
    mo.add_argument("--duration", type=number(float, 0.0, above=True), default=None, help="seconds (default: until Ctrl-C)")
    mo.add_argument("--plot", action="store_true", help="also a live matplotlib window")
    mo.set_defaults(func=_cmd_monitor)
    idf = sub.add_parser("identify", help="measure each servo (natural frequency, damping, slew, µs per rad) and the loop delay on the "
                         "rig, with intervals, and write the design model's numbers (a config fragment)")
    idf.add_argument("--config", type=Path, default=None, help="gspd config TOML: the pulse mapping and the start values (default: built-in defaults)")
    idf.add_argument("--scenario", type=Path, default=None, help="identify this virtual rig in simulated time (its servo and latency "
                     "values are not told to the fit) instead of the rig on the config's ports")
    idf.add_argument("--axis", default="all", choices=("all", "pitch", "yaw", "roll"), help="which axis")
    idf.add_argument("--out", default="build/ident", help="folder for the records, the fragment and the plots (created if missing)")
    idf.add_argument("--from", dest="from_", default=None, help="fit the recordings of an earlier run (a folder of *.mcap, "
                     "or one, as gspd identify wrote them) instead of running")
    idf.add_argument("--apply", action="store_true", help="also write <config>.identified.toml beside --config with the values (never over it)")
    idf.add_argument("--overwrite", action="store_true", help="replace the recordings an earlier run left in --out (refused without it)")
    idf.set_defaults(func=lambda a: __import__("gspd.identify", fromlist=["x"]).main(a))
    cm = sub.add_parser("cmd", help="command a running daemon (commands.enabled): point, rate, follow, neutral, retract, "
                        "configuration, tare, reset; the reply is printed (exit 0 accepted, 77 denied, 70 failed, 69 no reply)")
    cm.add_argument("--rig", default=None, help="rig name (default: the rig of --config)")
    cm.add_argument("--config", type=Path, default=None, help="take the rig and endpoint from this daemon config")
    cm.add_argument("--connect", default=None, help=f"zenoh endpoint of the daemon (default: {DEFAULT_CONNECT}, or --config's)")
    cm.add_argument("--user", default=None, help="zenoh user (commands.users; default: $GSPD_ZENOH_USER)")
    cm.add_argument("--password-file", default=None, help="file holding that user's password (default: $GSPD_ZENOH_PASSWORD)")
    cm.add_argument("--timeout", type=number(float, 0.0, 600.0, above=True), default=2.0, help="seconds to wait for the reply")
    cv = cm.add_subparsers(dest="verb", required=True)
    pt = cv.add_parser("point", help="attitude target (deg): pitch and roll locked to the horizon, yaw with the vehicle unless --yaw-frame earth")
    for a in ("pitch", "yaw", "roll"):
        pt.add_argument(f"--{a}", type=FINITE, default=None, help=f"{a} target, deg (left out: unchanged)")
    pt.add_argument("--quaternion", type=FINITE, nargs=4, metavar=("W", "X", "Y", "Z"), default=None, help="target as a quaternion instead")
    pt.add_argument("--yaw-frame", choices=("vehicle", "earth"), default=None, help="yaw relative to the vehicle or locked in the earth frame")
    pt.add_argument("--pitch-follow", action="store_true", help="pitch relative to the vehicle instead of the horizon")
    pt.add_argument("--roll-follow", action="store_true", help="roll relative to the vehicle instead of the horizon")
    rt = cv.add_parser("rate", help="angular rate per axis (deg/s), held for commands.rate_timeout_s")
    for a in ("pitch", "yaw", "roll"):
        rt.add_argument(f"--{a}", type=FINITE, default=None, help=f"{a} rate, deg/s")
    fo = cv.add_parser("follow", help="follow the vehicle on one axis, with a dead band and a speed")
    fo.add_argument("--axis", required=True, choices=("pitch", "yaw", "roll"), help="the axis")
    fo.add_argument("--deadband", type=FINITE, default=0.0, help="dead band, deg")
    fo.add_argument("--speed", type=FINITE, default=None, help="follow speed, deg/s (default: as fast as the generator allows)")
    fo.add_argument("--lpf", type=FINITE, default=None, help="follow low-pass corner, Hz (default: commands.follow_lpf_hz)")
    fo.add_argument("--offset", type=FINITE, default=0.0, help="angle relative to the vehicle, deg")
    fo.add_argument("--off", action="store_true", help="stop following: lock the axis where it points")
    cf = cv.add_parser("configuration", help="switch the running controller, bumplessly")
    cf.add_argument("name", help="nlpid, pid, or mpc/<kind>, idmpc/<kind> of the loaded artifact")
    for v, h in (("neutral", "level, yaw with the vehicle"), ("retract", "the safe pose relative to the vehicle"),
                 ("tare", "tare the AHRS"), ("reset", "leave DEGRADED, or SAFE when no fault is active")):
        cv.add_parser(v, help=h)
    sc = cv.add_parser("schema", help="print a verb's JSON Schema and exit")
    sc.add_argument("name", help="attitude, rate, neutral, retract, follow, configuration, tare, reset")
    cm.set_defaults(func=_cmd_cmd)
    rc = sub.add_parser("record", help="record every gspd key to MCAP (JSON channels with JSON Schemas)")
    rc.add_argument("--out", required=True, help="MCAP file to write (its folder must exist)")
    rc.add_argument("--rig", default=None, help="rig name (default: every rig, or the rig of --config)")
    rc.add_argument("--config", type=Path, default=None, help="take the rig and endpoint from this daemon config")
    rc.add_argument("--connect", default=None, help=f"zenoh endpoint of the daemon (default: {DEFAULT_CONNECT}, or --config's)")
    rc.add_argument("--duration", type=number(float, 0.0, above=True), default=None, help="seconds (default: until Ctrl-C)")
    rc.add_argument("--overwrite", action="store_true", help="replace a recording already at --out (refused otherwise: "
                    "the command run again from the shell's history must not erase the last run)")
    rc.set_defaults(func=_cmd_record)
    fx = sub.add_parser("foxglove", help="serve the rig's telemetry and 3-D frames to Foxglove (WebSocket, foxglove-sdk)")
    fx.add_argument("--rig", default=None, help="rig name (default: every rig, or the rig of --config)")
    fx.add_argument("--config", type=Path, default=None, help="take the rig and endpoint from this daemon config")
    fx.add_argument("--connect", default=None, help=f"zenoh endpoint of the daemon (default: {DEFAULT_CONNECT}, or --config's)")
    fx.add_argument("--host", default="127.0.0.1", help="address the WebSocket server binds (0.0.0.0: every interface)")
    fx.add_argument("--port", type=int, default=8765, help="WebSocket port (Foxglove's default 8765; 0: any free port)")
    fx.add_argument("--duration", type=number(float, 0.0, above=True), default=None, help="seconds (default: until Ctrl-C)")
    fx.add_argument("--layout", default=None, help="write the Foxglove layout for the rig (3-D frames, error and command "
                    "plots, mode) to this file and exit (the repo's docs/foxglove-layout.json is the default rig's)")
    fx.set_defaults(func=_cmd_foxglove)
    rp = sub.add_parser("report", help="plots and a markdown summary of a recorded run; of several, also the "
                        "controllers they ran compared")
    rp.add_argument("file", nargs="+", help="recordings of `gspd record` (MCAP); the first's first controller is "
                    "the baseline of the comparison (compare.md), a run that switched configuration compares within itself")
    rp.add_argument("--out", required=True, help="folder for the plots and summaries (created if missing); with several "
                    "files, each file's report goes to a folder of its name in it")
    rp.add_argument("--config", type=Path, default=None, help="gspd config TOML whose [load] gives the control moment "
                    "and power figures (default: built-in defaults)")
    rp.add_argument("--rig", default=None, help="report only this rig of recordings that hold several (default: each rig "
                    "its own report, in a folder <file>-<rig>, compared)")
    rp.set_defaults(func=_cmd_report)
    b = sub.add_parser("bench", help="controller benchmarks on the lockstep rig")
    bsub = b.add_subparsers(dest="bench", required=True)
    c = bsub.add_parser("compare", help="every configuration on one scenario: the paper's Table 1 on our rig")
    c.add_argument("--config", type=Path, default=None, help="gspd config TOML (default: built-in defaults)")
    c.add_argument("--scenario", type=Path, default=None, help="scenario TOML (default: sim/scenarios/compare.toml)")
    c.add_argument("--seeds", type=number(int, 1, 1000), default=3, help="noise realizations per configuration (means and ranges)")
    c.add_argument("--duration", type=number(float, 2.0), default=None, help="seconds per run, at least 2: the first second settles (default: the scenario's)")
    c.add_argument("--json", type=Path, default=None, help="write the results as JSON here")
    c.add_argument("--plot", type=Path, default=None, help="write the comparison figure (PNG) here")
    c.add_argument("--workdir", default="build/bench", help="where the designed controllers are written (created if missing)")
    c.set_defaults(func=lambda a: __import__("gspd.bench", fromlist=["x"]).main_compare(a))
    rb = bsub.add_parser("robust", help="every configuration over rigs sampled from the uncertainty set ([uncertainty])")
    rb.add_argument("--config", type=Path, default=None, help="gspd config TOML: the nominal model and the set (default: built-in defaults)")
    rb.add_argument("--scenario", type=Path, default=None, help="trajectory, base motion and noise (default: sim/scenarios/compare.toml)")
    rb.add_argument("--samples", type=int, default=40, help="rigs drawn from the set (Latin hypercube)")
    rb.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 1)), help="local worker processes")
    rb.add_argument("--scheduler", default=None, help="run on the dask.distributed cluster at this scheduler address "
                    "(tcp://host:8786; the optional `cluster` extra) instead of local processes")
    rb.add_argument("--seed", type=number(int, 0, 2**32 - 1), default=1, help="seed of the hypercube")
    rb.add_argument("--duration", type=number(float, 2.0), default=10.0, help="seconds of closed loop per run (at least 2: the first second settles)")
    rb.add_argument("--json", type=Path, default=None, help="write every rig's results as JSON here")
    rb.add_argument("--plot", type=Path, default=None, help="write tracking RMS against each parameter (PNG) here")
    rb.add_argument("--workdir", default="build/bench", help="where the designed controllers are written (created if missing)")
    rb.add_argument("--controllers", default=None, help="judge the controller-mixed.json and controller-hinf.json in this folder "
                    "instead of designing them (default: design for the config)")
    rb.add_argument("--guarded", action="store_true", help="run the double loops with the daemon's loop guard and its "
                    "fallback (guard.*), as `gspd run` does; the 'guard' column is how often it took over")
    rb.add_argument("--corners", action="store_true", help="run the set's corners too (32 with the defaults: servo speed, damping, delay, "
                    "noise and pitch at their ends, each for the scenario's whole duration), in a table of their own")
    rb.add_argument("--no-progress", action="store_true", help="no progress bar")
    rb.set_defaults(func=lambda a: __import__("gspd.robust", fromlist=["x"]).main(a))
    sw = bsub.add_parser("pitch", help="the pitch target swept through ±60° on rigs of the uncertainty set, with the gain "
                         "schedule on pitch and without it (the fixed design), against the PID")
    sw.add_argument("--config", type=Path, default=None, help="gspd config TOML (default: built-in defaults)")
    sw.add_argument("--scenario", type=Path, default=None, help="base motion and noise (default: sim/scenarios/compare.toml); its reference is replaced by the sweep")
    sw.add_argument("--amplitude", type=float, default=60.0, help="the staircase's widest pitch, degrees (10–75)")
    sw.add_argument("--rigs", type=int, default=12, help="rigs drawn from the set (Latin hypercube) besides the nominal")
    sw.add_argument("--seed", type=number(int, 0, 2**32 - 1), default=1, help="seed of the hypercube")
    sw.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 1)), help="local worker processes")
    sw.add_argument("--json", type=Path, default=None, help="write every rig's results as JSON here")
    sw.add_argument("--workdir", default="build/bench", help="where the designed controllers are written (created if missing)")
    sw.add_argument("--corners", action="store_true", help="the set's corners too (16 with the defaults: servo speed, damping, "
                    "delay and noise at their ends), judged with the rigs in a table of their own")
    sw.add_argument("--no-progress", action="store_true", help="no progress bar")
    sw.set_defaults(func=lambda a: __import__("gspd.pitch_sweep", fromlist=["x"]).main(a))
    pp = bsub.add_parser("paper", help="seed 003's Table 1 and Fig. 9 on the paper's own gyro-platform model (its five "
                         "controllers designed by gspd's toolchain), claim by claim, with a sensitivity table")
    pp.add_argument("--model", type=Path, default=None, help="the case TOML: platform parameters, trajectory, disturbance, "
                    "weights (docs/paper.md; default: built-in defaults)")
    pp.add_argument("--json", type=Path, default=None, help="write the results as JSON here")
    pp.add_argument("--plot", type=Path, default=None, help="write the tracking and control-moment figure (PNG) here")
    pp.add_argument("--no-sensitivity", action="store_true", help="skip the sensitivity table (one redesign per row)")
    pp.set_defaults(func=lambda a: __import__("gspd.paper.bench", fromlist=["x"]).main(a))
    t = bsub.add_parser("tick", help="per-tick compute time of each stage, and the MPC against cvxpy")
    t.add_argument("--config", type=Path, default=None, help="gspd config TOML (default: built-in defaults)")
    t.add_argument("--seconds", type=number(float, 2.0), default=20.0, help="simulated seconds of closed loop to time (at least 2: the first second is warm-up, left out)")
    t.add_argument("--json", type=Path, default=None, help="write the figures as JSON here")
    t.add_argument("--workdir", default="build/bench", help="where the designed controllers are written (created if missing)")
    t.set_defaults(func=lambda a: __import__("gspd.bench", fromlist=["x"]).main_tick(a))
    return p


def _with_defaults(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Every (sub)command's help shows its options' defaults."""
    parser.formatter_class = _Help
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _with_defaults(child)
    return parser


class Stopped(KeyboardInterrupt):
    """A stop signal (service.STOP_SIGNALS) during a command without handlers of its own: raised where
    the command is, so its `finally` runs (`gspd identify` parks the servo it was exciting)."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _raise_stopped(signum: int, _frame) -> None:
    raise Stopped(signum)


def main(argv: list[str] | None = None) -> int:
    import signal

    from .service import STOP_SIGNALS

    args = _with_defaults(build_parser()).parse_args(argv)
    for s in STOP_SIGNALS:  # the daemon, record, foxglove and sim set their own while they run
        signal.signal(s, _raise_stopped)
    try:
        return args.func(args)
    except KeyboardInterrupt as exc:  # Ctrl-C, SIGTERM, a hang-up: what was cleaned up was, one line
        signum = exc.signum if isinstance(exc, Stopped) else signal.SIGINT
        name = signal.Signals(signum).name
        if args.command == "run":  # stopped while it set up, before it commanded anything: the stop asked for
            print(f"gspd: stopped by {name} before the loop started; nothing was commanded", file=sys.stderr)
            return 0  # as a stop in the loop exits: `systemctl stop` during start-up is no failure
        print(("\n" if sys.stderr.isatty() else "") + f"gspd {args.command}: stopped by {name}", file=sys.stderr)
        return 128 + signum
    except ConfigError as exc:
        print(f"gspd: config error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except UsageError as exc:
        print(f"gspd {args.command}: {exc}", file=sys.stderr)
        return exc.code
    except IdentifyError as exc:
        print(f"gspd {args.command}: refused: {exc}", file=sys.stderr)
        return EXIT_DESIGN
    except SynthesisError as exc:  # a design inside any command (bench compare, tick, robust)
        print(f"gspd {args.command}: design failed: {exc}", file=sys.stderr)
        return EXIT_DESIGN
    except BrokenPipeError:  # `gspd ... | head`: the reader has what it wanted; no traceback at exit
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE
    except OSError as exc:  # an output that the disk refused part way: a line, not a traceback
        if exc.errno not in _WRITE_REFUSED:
            raise
        where = f" {exc.filename}" if exc.filename else " an output"
        print(f"gspd {args.command}: writing{where} failed: {exc.strerror}", file=sys.stderr)
        return EXIT_IOERR


_WRITE_REFUSED = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS}  # what a full or read-only disk raises


if __name__ == "__main__":
    sys.exit(main())
