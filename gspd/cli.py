"""The `gspd` command: run | sim | config | design | bench … (each subcommand imports only what it needs)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .tomlschema import EXIT_CONFIG, ConfigError


def _cmd_sim(args: argparse.Namespace) -> int:
    from sim.lockstep import Lockstep
    from sim.scenario import load_scenario
    from sim.server import RigServer

    scenario = load_scenario(args.scenario)
    duration = scenario["duration"] if args.duration is None else args.duration
    server = RigServer(Lockstep(scenario), Path(args.run_dir))
    for name, path in server.paths().items():
        print(f"{name}: {path}", flush=True)

    def line(rig) -> None:
        print(rig.state_line(), flush=True)

    server.serve(duration=duration, every_second=line, ready=lambda: print("ready", flush=True))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gspd", description="Controller service for a 3-axis gyro-stabilized camera platform.")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("sim", help="serve the virtual rig on ptys in real time")
    s.add_argument("--scenario", type=Path, default=None, help="scenario TOML (default: built-in defaults)")
    s.add_argument("--run-dir", default="run", help="directory for the device symlinks (default: ./run)")
    s.add_argument("--duration", type=float, default=None, help="seconds to run (default: the scenario's; 0 = until Ctrl-C)")
    s.set_defaults(func=_cmd_sim)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"gspd: config error: {exc}", file=sys.stderr)
        return EXIT_CONFIG


if __name__ == "__main__":
    sys.exit(main())
