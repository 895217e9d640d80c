"""`gspd identify` over seeds: how close it comes to servo and delay values it is not told, and
whether a design from its numbers tracks as well as one from the truth.

Per seed, a virtual rig drawn from the config's [uncertainty] (servo frequency, damping and slew
scales, AHRS latency), each servo turning up to ±`--scale-spread` more or less per µs than the
config's `us_per_rad` says, is identified axis by axis; the errors against the drawn values are
printed (targets, issue 13: ωn within 5 %, ζ within 10 %, slew within 10 %, total delay within 2 ms). With
--design, the controller designed from the identified values and the one designed from the true
values run the compare scenario's trajectory on that rig (targets: within 10 % tracking). With
--retune, the lab's whole workflow too: the identified values with the narrowed [uncertainty] that
`gspd identify` writes, the double loop's knobs re-tuned on it (`gspd tune`) and the PID's
(`gspd tune --pid`), against the defaults, PID and double loops alike, on the same rig. Prints
figures; not a pass/fail test.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from gspd.cli import Parser, number  # noqa: E402 - gspd's argument checks: one line, exit 64

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main() -> None:
    ap = Parser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=number(int, 1, 1000), default=5)
    ap.add_argument("--design", action="store_true", help="also design from identified and true values and compare tracking")
    ap.add_argument("--retune", action="store_true", help="also re-tune the double loop and the PID on the identified values "
                    "and their narrowed set, and compare them with the defaults on the rig")
    ap.add_argument("--scale-spread", type=number(float, 0.0, 0.6), default=0.15,
                    help="each servo's µs per rad drawn within ± this share of the config's (a hobby servo's is ≈)")
    ap.add_argument("--budget", type=number(int, 1, 100000), default=150, help="whole-loop evaluations of the double loop's re-tuning")
    a = ap.parse_args()
    from gspd import identify as idn
    from gspd.config import AXES, config_from_dict, load_config
    from sim.scenario import scenario_from_dict

    cfg = load_config()
    u = cfg["uncertainty"]
    serial = idn.string_time_s(cfg)
    worst = {"wn": 0.0, "zeta": 0.0, "slew": 0.0, "delay_ms": 0.0, "scale": 0.0}
    t0 = time.perf_counter()
    for seed in range(a.seeds):
        rng = np.random.default_rng(100 + seed)
        true = {x: (cfg["servos"][x]["natural_freq_hz"] * rng.uniform(*u["servo_freq_scale"]), rng.uniform(*u["servo_damping"]),
                    cfg["servos"][x]["slew_deg_s"] * rng.uniform(*u["slew_scale"])) for x in AXES}
        lat = rng.uniform(*u["ahrs_latency_s"])
        us = {x: cfg["servos"][x]["us_per_rad"] * rng.uniform(1 - a.scale_spread, 1 + a.scale_spread) for x in AXES}
        servos = {x: {"natural_freq_hz": f, "damping": z, "slew_deg_s": s, "us_per_rad": us[x]} for x, (f, z, s) in true.items()}
        sc = scenario_from_dict({"seed": seed + 1, "ahrs": {"latency_s": lat}, "servos": servos})
        fits, truths = [], []
        for i, x in enumerate(AXES):
            rec, f = idn.identify_axis(cfg, sc, i)
            fits.append(f)
            truth = idn.command_wait(rec.t_cmd, serial, cfg["servo"]["frame_ms"] * 1e-3, rec.truth["frame_phase_s"]) + \
                float(np.mean(rec.t_meas - rec.truth["sample_t"]))
            truths.append(truth)
            e = {"wn": f.natural_freq_hz / true[x][0] - 1, "zeta": f.damping / true[x][1] - 1,
                 "slew": f.slew_deg_s / true[x][2] - 1, "delay_ms": (f.total_delay_s - truth) * 1e3,
                 "scale": f.scale * us[x] / cfg["servos"][x]["us_per_rad"] - 1}
            for k, v in e.items():
                if k != "slew" or f.slew_reached:
                    worst[k] = max(worst[k], abs(v))
            print(f"seed {seed} {x:5s} ωn {f.natural_freq_hz:6.2f} (true {true[x][0]:6.2f}, {100 * e['wn']:+5.1f} %)  "
                  f"ζ {f.damping:5.3f} ({true[x][1]:5.3f}, {100 * e['zeta']:+5.1f} %)  slew {'' if f.slew_reached else '≥'}{f.slew_deg_s:6.1f} "
                  f"({true[x][2]:6.1f}, {100 * e['slew']:+5.1f} %)  delay {f.total_delay_s * 1e3:5.2f} ms ({truth * 1e3:5.2f}, "
                  f"{e['delay_ms']:+.2f} ms)  µs/rad {cfg['servos'][x]['us_per_rad'] / f.scale:6.1f} ({us[x]:6.1f}, "
                  f"{100 * e['scale']:+.2f} %)", flush=True)
        if a.design or a.retune:
            from gspd.bench import design_artifacts
            from gspd.closedloop import metrics, reference_of, run
            from gspd.control.pipeline import Pipeline
            from sim.scenario import SCENARIO_DIR, load_scenario
            import tomllib

            compare = load_scenario(SCENARIO_DIR / "compare.toml")
            rig = scenario_from_dict({**{k: v for k, v in compare.raw.items() if k in ("reference", "base", "seed")},
                                      "ahrs": {"latency_s": lat}, "servos": servos})
            frag = tomllib.loads(idn.fragment(fits, cfg))
            ident_cfg = config_from_dict({"ahrs": frag["ahrs"], "servos": frag["servos"]})
            # the true delay in the design model's terms: the rig's own total less half a frame and the string
            # (its AHRS latency alone leaves out the frame's transmission and the stream's phase)
            true_lat = float(np.mean(truths)) - cfg["servo"]["frame_ms"] * 1e-3 / 2 - idn.SSC32_STRING_BYTES * 10 / cfg["servo"]["baud"]
            true_cfg = config_from_dict({"ahrs": {"latency_s": true_lat}, "servos": servos})
            out = {}
            for name, c in (("identified", ident_cfg), ("true", true_cfg), ("defaults", cfg)):
                with tempfile.TemporaryDirectory() as d:
                    try:
                        art = design_artifacts(c, Path(d))["mixed"]
                    except Exception as exc:  # noqa: BLE001 - a bench reports, it does not stop
                        print(f"  design from the {name} values failed: {exc}")
                        continue
                r = run(c, rig, Pipeline(c, "idmpc/mixed", art, reference=reference_of(rig)), 20.0)
                out[name] = metrics(r)["tracking_rms"]
            print("  tracking RMS on this rig: " + ", ".join(f"designed from the {k} values {v:.3f}°" for k, v in out.items())
                  + (f"; identified ÷ true {out['identified'] / out['true']:.3f}" if {"identified", "true"} <= set(out) else ""))
            if a.retune:
                retune(cfg, frag, compare, rig, a.budget)
    print(f"worst over {a.seeds} seeds × 3 axes (slew: where reached): ωn {100 * worst['wn']:.1f} %, ζ {100 * worst['zeta']:.1f} %, slew "
          f"{100 * worst['slew']:.1f} %, total delay {worst['delay_ms']:.2f} ms, µs/rad {100 * worst['scale']:.2f} % "
          f"({time.perf_counter() - t0:.0f} s)")


def retune(cfg, frag: dict, compare, rig, budget: int) -> None:
    """The defaults against the identified values with their narrowed set and re-tuned knobs, PID and
    double loops alike, on `rig`; prints the tracking RMS of each and the ratios to both PIDs."""
    from gspd.baseline_tune import tune_pid
    from gspd.bench import design_artifacts
    from gspd.closedloop import metrics, reference_of, run
    from gspd.config import config_from_dict, design_key
    from gspd.control.pipeline import Pipeline
    from gspd.design.rig import design_rig
    from gspd.design.tune import tune, with_values

    ident = config_from_dict({k: frag[k] for k in ("ahrs", "servos", "uncertainty")})
    t0 = time.perf_counter()
    knobs = tune(ident, design_rig(with_values(ident, {design_key(ident, "inner_gain"): 1.0})).K, compare, budget=budget).tuned
    gains = {f"pid.{k}": v for k, v in tune_pid(ident, compare).tuned.items()}
    retuned = with_values(ident, {**knobs, **gains})
    print(f"  re-tuned on the identified set in {time.perf_counter() - t0:.0f} s: "
          + ", ".join(f"{k} {v:.4g}" for k, v in {**knobs, **gains}.items()))
    rms = {}
    for label, c in (("defaults", cfg), ("re-tuned", retuned)):
        with tempfile.TemporaryDirectory() as d:
            arts = design_artifacts(c, Path(d))
        for name in ("pid", "idmpc/mixed", "mpc/hinf"):
            art = arts[name.split("/")[1]] if "/" in name else None
            r = run(c, rig, Pipeline(c, name, art, reference=reference_of(rig)), 20.0)
            rms[label, name] = metrics(r)["tracking_rms"]
    for label in ("defaults", "re-tuned"):
        print(f"  {label:8s}: " + ", ".join(
            f"{n} {rms[label, n]:.3f}° (÷ default PID {rms[label, n] / rms['defaults', 'pid']:.2f}, ÷ re-tuned PID "
            f"{rms[label, n] / rms['re-tuned', 'pid']:.2f})" for n in ("pid", "idmpc/mixed", "mpc/hinf")), flush=True)


if __name__ == "__main__":
    main()
