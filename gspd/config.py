"""The gspd config file (TOML): the rig, its devices, the loop, the controller design, as data.

`load_config(path)` validates against `CONFIG`; every error names the file, the key and the allowed
range (exit code 78, EX_CONFIG). The servo table is shared with the virtual rig's scenarios, so the
design model and the simulated rig describe a servo with the same keys.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .effort import LOAD
from .tomlschema import ArrayOf, ConfigError, Field, Table, load, validate

AXES = ("pitch", "yaw", "roll")  # the YEI Euler output order (protocols.md §1.7)
SERVO_BAUDS = (2400, 9600, 38400, 115200)  # the SSC-32's rates: its jumpers, the SSC-32U's button (protocols.md §2.1)
INJECT_KINDS = ("solver", "overrun")
ANTIWINDUP = ("observer", "conditional")  # gspd.control.inner


def servo_table(channel: int, slew_deg_s: float, doc: str) -> Table:
    """One servo: channel, slew (seed 003 Table 2), assumed bandwidth/damping, pulse mapping."""
    return Table(
        {
            "channel": Field(int, channel, 0, 31, doc="SSC-32 channel driving this axis"),
            "slew_deg_s": Field(float, slew_deg_s, 1.0, 5000.0, doc=doc),
            "natural_freq_hz": Field(float, 9.0, 0.5, 100.0, doc="servo position loop bandwidth (assumed; not in the paper)"),
            "damping": Field(float, 0.8, 0.05, 5.0, doc="servo position loop damping ratio (assumed)"),
            "deadband_us": Field(float, 4.0, 0.0, 50.0, doc="servo dead band (Hitec: a few µs)"),
            "center_us": Field(float, 1500.0, 900.0, 2100.0, doc="pulse width at 0 rad"),
            "us_per_rad": Field(float, 1000.0 / (math.pi / 2), 100.0, 5000.0, doc="≈1000 µs per 90° on Hitec servos (a round figure: `gspd identify` measures the servo's own)"),
            "direction": Field(int, 1, -1, 1, choices=(-1, 1), doc="+1 or -1: sign of angle per µs"),
            "travel_deg": Field(float, 90.0, 5.0, 180.0, doc="mechanical travel either side of centre"),
            "pulse_min_us": Field(float, 900.0, 500.0, 2500.0, doc="lowest pulse gspd ever sends on this channel"),
            "pulse_max_us": Field(float, 2100.0, 500.0, 2500.0, doc="highest pulse gspd ever sends on this channel"),
        }
    )


# How the AHRS sits on the platform (gspd.io.mount): shared with the virtual rig's scenarios, where
# it is how the virtual sensor is mounted, so a config and a rig agree in the same words.
MOUNT = Table(
    {
        "yaw_deg": Field(float, 0.0, -180.0, 180.0, doc="the sensor turned about the platform's up axis (Y), first"),
        "pitch_deg": Field(float, 0.0, -180.0, 180.0, doc="then about its right axis (X)"),
        "roll_deg": Field(float, 0.0, -180.0, 180.0, doc="then about its forward axis (Z)"),
    },
    doc="the AHRS's orientation on the platform, as YXZ Euler angles of the sensor's axes in the platform's "
        "(the attitude's own convention); 0, 0, 0 = its axes are the platform's (X right, Y up, Z forward)",
)

# Seed 003 Table 2: pitch Hitec 60°/0.07 s ≈ 857°/s; yaw and roll 60°/0.16 s ≈ 375°/s (4.8 V).
SERVOS = Table(
    {
        "pitch": servo_table(0, 857.0, "slew limit (seed 003 Table 2: 857°/s)"),
        "yaw": servo_table(1, 375.0, "slew limit (seed 003 Table 2: 375°/s)"),
        "roll": servo_table(2, 375.0, "slew limit (seed 003 Table 2: 375°/s)"),
    }
)

CONFIG = Table(
    {
        "rig": Table({"name": Field(str, "kntu", doc="rig name: zenoh keys are gspd/<name>/..., so one key chunk: 1–64 "
                                   "letters, digits, '.', '_' or '-', starting with a letter or digit")}),
        "servos": SERVOS,
        "ahrs": Table(
            {
                "port": Field(str, "/dev/gspd-imu", doc="AHRS serial device path (relative paths: to the config file)"),
                "tare": Field(bool, False, doc="tare at start-up (the platform must be level and still)"),
                "tare_max_tilt_deg": Field(float, 5.0, 0.0, 90.0, doc="with ahrs.tare: the start-up refuses to tare a platform tilted more than this from level (its untared attitude read through ahrs.mount): a tare takes the attitude it sees as level, and the loop would hold that tilt for the whole run; 90 = no check"),
                "compass": Field(bool, True, doc="the AHRS filter takes its heading from the magnetometer (command 109, set and read back at start-up): true, the sensor's default, holds an earth-frame yaw without drift where the field is the earth's; false where the servos' magnets or the bench's steel pull the heading (a heading error that moves with the yaw servo is a pointing error the loop cannot see): the yaw then drifts with the gyro's bias (11 °/h, seed 003 Table 3)"),
                "baud": Field(int, 115200, choices=(9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600), doc="AHRS baud rate"),
                "filter_rate_hz": Field(float, 250.0, 10.0, 1300.0, doc="AHRS filter rate (≤ 250 Hz Kalman)"),
                "latency_s": Field(float, 0.004, 0.0, 0.1, doc="AHRS sample-to-output latency, for the design model"),
                "mount": MOUNT,
            }
        ),
        "servo": Table(
            {
                "port": Field(str, "/dev/gspd-ssc32", doc="SSC-32 serial device path (relative paths: to the config file)"),
                "baud": Field(int, 115200, choices=SERVO_BAUDS, doc="SSC-32 baud rate: the board's own (the SSC-32U ships at 9600; its button cycles 9600, 38400 and 115200, protocols.md §2.1); one group move a tick must take at most 80 % of the loop period on the line (at loop.rate_hz 200: 115200 only), else the strings queue and the servos act on commands ever later"),
                "frame_ms": Field(float, 20.0, 5.0, 50.0, doc="SSC-32 output frame (Guide p.5: 20 ms)"),
            }
        ),
        "loop": Table(
            {
                "rate_hz": Field(float, 200.0, 20.0, 1000.0, doc="inner loop rate"),
                "outer_every": Field(int, 4, 1, 100, doc="outer loop (MPC) every k-th tick"),
            }
        ),
        "model": Table(
            {
                "operating_pitch_deg": Field(float, 0.0, -80.0, 80.0, doc="pitch angle the axis coupling is linearized at for the inner-loop design when controller.decouple is false (with it, the daemon maps through the Jacobian at the pitch servo's angle each tick and the design sees decoupled axes)"),
                "pade_order": Field(int, 2, 1, 6, doc="order of the Padé approximant of the loop delay"),
                "disturbance_hz": Field(float, 2.0, 0.05, 50.0, doc="bandwidth of the base-motion disturbance model"),
            }
        ),
        "verify": Table(
            {
                "samples": Field(int, 50, 0, 100000, doc="plants drawn from [uncertainty] (Latin hypercube) on which `gspd design` checks the whole double loop, besides the set's vertices"),
                "seed": Field(int, 0, 0, 2**31 - 1, doc="seed of that sample"),
                "require_set_stable": Field(bool, True, doc="`gspd design` refuses (exit 65) a controller whose whole loop is unstable anywhere on the checked set (`gspd tune` finds knobs that are not); false: it says where, warns and writes the artifact (a nominally unstable loop is always refused)"),
            }
        ),
        "design": Table(
            {
                "kind": Field(str, "mixed", choices=("mixed", "hinf", "h2"), doc="inner-loop synthesis"),
                "gamma": Field(float, 0.0, 0.0, 1e6, doc="H∞ bound for mixed designs; 0 = gamma_factor × the pure H∞ optimum"),
                "gamma_factor": Field(float, 1.5, 1.0, 100.0, doc="γ = factor × γ_opt(H∞) when gamma = 0: close to the H∞ optimum (the knee of the bounds in docs/pareto.png is at ≈ 6.8×, but the actual loops cluster there)"),
                "backoff": Field(float, 0.02, 0.001, 0.5, doc="relative back-off from each LMI optimum (conditioning)"),
                "pole_radius_hz": Field(float, 25.0, 0.5, 500.0, doc="closed-loop poles inside |s| < 2π·this (realizable at the loop rate)"),
                "inner_gain": Field(float, 0.4014, 0.01, 10.0, doc="the synthesized inner loop's output scaled by this in the artifact: how hard the inner loop pushes against the rest of the double loop, chosen by `gspd tune` over the uncertainty set (1 = the LMI controller as synthesized, the default before the tuning; its bounds in the design summary are the unscaled ones)"),
                "hinf_w_effort": Field(float, 0.2, 0.0, 1e6, doc="w_effort of the pure H∞ design (kind = hinf): lighter than the mixed design's, whose H2 part also pays for effort (docs/control.md § Over the uncertainty set)"),
                "hinf_inner_gain": Field(float, 0.25, 0.01, 10.0, doc="inner_gain of the pure H∞ design (kind = hinf), chosen with hinf_w_effort on the whole-loop model over the set and judged with `gspd bench robust` (`gspd tune` with kind = hinf tunes this key)"),
                "w_error": Field(float, 1.0, 0.0, 1e6, doc="H∞ weight on attitude error (per rad)"),
                "w_effort": Field(float, 0.5, 0.0, 1e6, doc="H∞ weight on servo command (per rad); 0.5 keeps the default rig stable under ±30 % bandwidth, ±50 % delay"),
                "q_error": Field(float, 1.0, 0.0, 1e6, doc="H2 weight on attitude error"),
                "q_integral": Field(float, 1.0, 0.0, 1e6, doc="H2 weight on the error integral"),
                "r_effort": Field(float, 0.3, 1e-6, 1e6, doc="H2 weight on servo command (effort) below rolloff_hz"),
                "rolloff_hz": Field(float, 2.0, 0.01, 500.0, doc="the H2 effort weight rises above this (gspd.model.effort_rolloff): the inner loop pays for the command's high-frequency content, AHRS noise and vibration"),
                "rolloff_gain": Field(float, 1.0, 1.0, 1e4, doc="how many times higher the H2 effort weight is far above rolloff_hz (1 = flat, no roll-off); rolloff_hz × this must stay below pole_radius_hz (the weight's pole is a closed-loop pole)"),
                "disturbance_deg": Field(float, 5.0, 0.0, 90.0, doc="scale of the base disturbance input w∞"),
                "noise_deg": Field(float, 0.08, 1e-6, 10.0, doc="AHRS angle noise scale (seed 003 Table 3: 0.08°)"),
                "gyro_noise_dps": Field(float, 0.34, 1e-6, 100.0, doc="gyro noise scale (0.03 °/s/√Hz at 250 Hz ≈ 0.34 °/s)"),
                "schedule_pitch_deg": Field(float, 60.0, 0.0, 80.0, doc="the gain schedule on pitch is verified frozen over ± this (`gspd.design.schedule`); with commands on, commands.pitch_limit_deg may not exceed it"),
                "schedule_step_deg": Field(float, 15.0, 1.0, 80.0, doc="grid of that check: every this many degrees, and each midpoint"),
            }
        ),
        "controller": Table(
            {
                "artifact": Field(str, "controller.json", doc="designed controller file (relative to the config file)"),
                "configuration": Field(str, "idmpc/mixed", choices=("nlpid", "pid", "mpc/hinf", "idmpc/hinf", "mpc/mixed", "idmpc/mixed"),
                                       doc="what runs: the double loop (an artifact of the matching kind) or a baseline"),
                "dither": Field(bool, True, doc="while the loop runs, the pulses alternate ±(⌊servos.<axis>.deadband_us / 2⌋ + 1) µs about the command, one SSC-32 frame (servo.frame_ms) each way: the servo follows a command finer than its dead band instead of hunting around it (a still base: 0.17° → 0.03° RMS at 4 µs, for a 25 Hz hum of 12.5 mN·m RMS; docs/control.md § Dither); the safe pose is never dithered"),
                "antiwindup": Field(str, "observer", choices=ANTIWINDUP, doc="how the inner loop's states ride a command the limits cut (a travel stop, the slew): observer = observer-form anti-windup, the states corrected each tick by L·(realized − asked), L the steady Kalman gain of (A, C) of the designed K, so K's output tracks what the servo took and the loop leaves the stop at once (gspd.control.inner); conditional = the states that would push further past the cut are held (they hold the output wound and the loop on the stop: H∞ rows 1.16× the PID at −40° of operating pitch, docs/control.md § Anti-windup)"),
                "antiwindup_r": Field(float, 0.01, 1e-6, 1e6, doc="observer anti-windup: the output weight of the Riccati equation L comes from (the state weight is 1); smaller = the states follow the realized command faster"),
                "decouple": Field(bool, True, doc="command in platform coordinates and map to the servos through the gimbal's kinematic Jacobian at the pitch servo's angle (roll keeps its gain at any pitch; yaw no longer sees roll moves); false: each servo on its own axis"),
            }
        ),
        "safe": Table(
            {
                "pitch_deg": Field(float, 0.0, -90.0, 90.0, doc="safe pose: pitch servo angle"),
                "yaw_deg": Field(float, 0.0, -90.0, 90.0, doc="safe pose: yaw servo angle"),
                "roll_deg": Field(float, 0.0, -90.0, 90.0, doc="safe pose: roll servo angle"),
                "hold_s": Field(float, 0.5, 0.0, 60.0, doc="on a fault, hold the last pulses this long before moving to the safe pose"),
                "recover_s": Field(float, 1.0, 0.05, 600.0, doc="data must be good this long before RUNNING resumes"),
                "stale_ticks": Field(int, 10, 1, 10000, doc="AHRS stale after this many ticks without a valid frame"),
                "corrupt_per_s": Field(float, 20.0, 0.1, 1e6, doc="corrupt-frame rate (errors/s over 1 s) that counts as a fault"),
                "solver_fail_streak": Field(int, 25, 1, 100000, doc="consecutive MPC fallbacks that count as a fault"),
                "overrun_streak": Field(int, 20, 1, 100000, doc="consecutive overrun ticks that count as a fault"),
                "unresponsive_resyncs": Field(int, 2, 1, 1000, doc="estimator resyncs within 5 s that count as the servos not moving as commanded (servo_unresponsive: their supply VS off, a servo jammed, unplugged or on another channel); a resync is the attitude staying more than estimator.max_jump_deg from the estimate for 0.1 s, where the frames themselves are sound"),
                "unheld_s": Field(float, 2.0, 0.1, 600.0, doc="an axis beyond guard.max_error_deg from where it was commanded (the controller's error, or on a locked axis the part of its target the servo's reach from the base takes away) this long, whichever controller has the gimbal (the fallback in DEGRADED, or a PID configuration, which no guard hands over), counts as the servos not moving as commanded (servo_unresponsive: a servo turning the other way from its servos.<axis>.direction, jammed, unpowered or on another channel, or a base beyond the servo's reach)"),
                "reopen_backoff_s": Field(float, 0.2, 0.01, 60.0, doc="first retry delay when a port is lost (doubles to 5 s)"),
            }
        ),
        "inject": ArrayOf(
            Table(
                {
                    "kind": Field(str, choices=INJECT_KINDS, doc="solver: OSQP gets one iteration, so every solve fails into the fallback; overrun: each tick's compute is stretched by overrun_ms"),
                    "at": Field(float, lo=0.0, doc="start, s after the daemon started"),
                    "duration": Field(float, lo=0.0, hi=1e6, doc="length, s"),
                    "overrun_ms": Field(float, 8.0, 0.1, 1000.0, doc="overrun: extra compute per tick, ms"),
                }
            ),
            doc="fault injection inside the daemon, for HIL tests (faults no byte on a wire can cause); empty = none, and the daemon warns when it is not",
        ),
        "guard": Table(
            {
                "enabled": Field(bool, True, doc="watch a double loop while it runs and hand the gimbal to the fallback baseline before it swings (mode DEGRADED; left only by a restart)"),
                "fallback": Field(str, "pid", choices=("pid", "nlpid"), doc="the baseline that takes over, started bumplessly from the pulses the servos hold"),
                "fallback_kp": Field(float, 0.359, 0.0, 1e3, doc="the fallback's proportional gain (rad/rad): its own, not [pid]'s. Gains that hold rigs far outside [uncertainty] after the hand-over (test_loopguard: 60 ms of AHRS latency, servos at 0.4× and ζ 0.4); [pid]'s, tuned for the best tracking on the set, sit on its stability edge and let those rigs swing to 21–34° (docs/control.md)"),
                "fallback_ki": Field(float, 20.9, 0.0, 1e4, doc="the fallback's integral gain, 1/s"),
                "fallback_kd": Field(float, 0.011, 0.0, 1e2, doc="the fallback's derivative gain, s (the derivative low-pass is pid.d_filter_hz)"),
                "window_s": Field(float, 0.25, 0.02, 5.0, doc="window of the oscillation check"),
                "arm_s": Field(float, 0.3, 0.0, 60.0, doc="after a (re)start the oscillation check waits this long (the first pull-in of the base's offset is a step, not a swing); the max_error_deg check is armed at once"),
                "highpass_hz": Field(float, 3.0, 0.1, 50.0, doc="the error and the correction's rate are high-passed above this before their RMS is taken (reference moves and base sway are slower)"),
                "lowpass_hz": Field(float, 12.0, 0.2, 100.0, doc="… and low-passed below this (above highpass_hz): a swing is near the loop's crossover, the outer plan's 50 Hz steps and the 1 µs rounding are not"),
                "bounds": Field(str, "design", choices=("design", "config"), doc="where the window checks' bounds come from: design = per axis, the worst the whole double loop does on guard.motion at the config's plant and the stable vertices of [uncertainty], times guard.margin (gspd.design.guardbounds; computed at start); config = guard.oscillation_deg and guard.rate_dps on every axis"),
                "margin": Field(float, 1.5, 1.0, 100.0, doc="design bounds: × the worst level inside the set (the linear model misses the rig's Euler coupling, dead band and gyro sampling)"),
                "motion": Field(str, "", doc="design bounds: the scenario TOML (relative to the config file) whose base motion and trajectory the loop is measured on; '' = sim/scenarios/compare.toml"),
                "oscillation_deg": Field(float, 6.0, 0.01, 45.0, doc="the band-passed error's RMS over window_s that trips the guard on any axis: with bounds = config on every axis, with bounds = design the most a design bound may be (a loop whose own level inside the set is more swings already)"),
                "rate_dps": Field(float, 150.0, 1.0, 1e5, doc="the same for the band-passed rate of the command's correction (command − reference), °/s"),
                "max_error_deg": Field(float, 10.0, 0.1, 180.0, doc="trip at once when |attitude − reference| exceeds this on any axis"),
                "move_dps": Field(float, 5.0, 0.1, 1000.0, doc="while an axis's reference moves faster than this (°/s; a pointing command), and for the design's settle time after, the guard judges that axis's correction rate on its move bound (bounds = design: the loop's level on the reference generator's fastest moves, commands.max_rate_dps and max_accel_dps2, added to the held bounds, which cover moves up to this speed; the error's bound does not move; gspd.design.guardbounds)"),
            }
        ),
        "load": LOAD,  # the real rig's, for `gspd report`'s moment figures (not part of the design model)
        "uncertainty": Table(
            {
                "servo_freq_scale": Field(tuple, (0.55, 1.45), 0.05, 10.0, doc="servo natural frequency, × each axis's servos.<axis>.natural_freq_hz"),
                "servo_damping": Field(tuple, (0.4, 1.0), 0.05, 5.0, doc="servo damping ratio (absolute)"),
                "slew_scale": Field(tuple, (0.7, 1.3), 0.05, 10.0, doc="servo slew limit, × servos.<axis>.slew_deg_s"),
                "ahrs_latency_s": Field(tuple, (0.0, 0.016), 0.0, 0.1, doc="AHRS sample-to-output latency (the config's ahrs.latency_s is one guess in it)"),
                "extra_delay_s": Field(tuple, (0.0, 0.005), 0.0, 0.1, doc="unmodelled transport delay, added to the AHRS latency on the virtual rig (a delay anywhere in the loop acts alike)"),
                "noise_scale": Field(tuple, (0.5, 3.0), 0.0, 100.0, doc="AHRS angle and gyro noise, × the datasheet figures (seed 003 Table 3)"),
                "operating_pitch_deg": Field(tuple, (-45.0, 45.0), -80.0, 80.0, doc="pitch the camera is pointed at (a reference step at t = 0 over 1 s): the axis coupling changes with it"),
                "servo_scale": Field(tuple, (1.0, 1.0), 0.2, 5.0, doc="each servo's turn per µs, × what servos.<axis>.us_per_rad says: a loop-gain factor at every vertex and rig. 1 where `gspd identify` measured it (to 0.03 %); a config on a round figure, as the default's, has a range to cover: a servo turning 6 % more per µs already swings ID-MPC/H2-H∞ on the set's slow, lightly damped, late corner (docs/control.md § The servo's turn per µs). A point adds no dimension to `gspd bench robust`'s hypercube"),
            },
            doc="the set of rigs a controller must work on: `gspd bench robust` samples it",
        ),
        "telemetry": Table(
            {
                "mode": Field(str, "peer", choices=("peer", "client", "off"), doc="zenoh session mode; off = no telemetry"),
                "listen": Field(list, ["tcp/127.0.0.1:7447"], doc="zenoh listen endpoints (`[]` or '' = none); a second daemon on the same endpoint is refused at start (exit 69)"),
                "connect": Field(list, [], doc="zenoh connect endpoints (a router, or the peers to reach); one that is down never stops the loop: telemetry reconnects in the background"),
                "multicast_scouting": Field(bool, False, doc="zenoh multicast scouting (off: no traffic beyond the endpoints)"),
                "decimation": Field(int, 1, 1, 1000, doc="publish telemetry every k-th tick"),
                "queue": Field(int, 1024, 16, 1_000_000, doc="telemetry queue length; the oldest records are dropped (counted)"),
                "tls_ca_file": Field(str, "", doc="PEM certificate of the lab's CA (relative to the config file): with tls/ endpoints zenoh runs TLS with client certificates (mTLS), and only a peer holding a certificate this CA signed connects at all"),
                "tls_cert_file": Field(str, "", doc="PEM certificate of this daemon, signed by that CA (its name must match the host in the tls/ endpoints peers connect to)"),
                "tls_key_file": Field(str, "", doc="PEM private key of that certificate (keep it readable by the gspd user only)"),
            }
        ),
        "commands": Table(
            {
                "enabled": Field(bool, False, doc="answer commands (zenoh queries on gspd/<rig>/cmd/<verb>: attitude, rate, neutral, retract, follow, configuration, tare, reset; docs/telemetry.md); off by default: the first way into the service from the network"),
                "credentials_file": Field(str, "", doc="zenoh user/password dictionary (one user:password per line; relative to the config file): every zenoh peer must then authenticate, and only commands.users may query cmd/** (zenoh access control); required for commands on any endpoint that is not loopback"),
                "user": Field(str, "gspd", doc="the daemon's own zenoh user name in credentials_file"),
                "users": Field(list, [], doc="who may command (user names in credentials_file); the others in it can still read the telemetry"),
                "rate_per_s": Field(float, 20.0, 0.1, 1000.0, doc="commands accepted per second on average (token bucket); the rest are denied"),
                "burst": Field(int, 20, 1, 10000, doc="commands accepted at once"),
                "reply_timeout_s": Field(float, 0.5, 0.01, 10.0, doc="a command not taken by the control loop within this is answered failed"),
                "max_rate_dps": Field(float, 90.0, 1.0, 2000.0, doc="the reference generator's rate bound"),
                "max_accel_dps2": Field(float, 400.0, 1.0, 1e5, doc="the reference generator's acceleration bound"),
                "rate_timeout_s": Field(float, 0.5, 0.02, 60.0, doc="a rate command holds this long; then the axis holds where it is"),
                "follow_lpf_hz": Field(float, 2.0, 0.05, 20.0, doc="a follow's low-pass corner (SimpleBGC's follow LPF; a follow command's lpf_hz overrides it): the camera follows the vehicle's turns, not its vibration, and lags a turn at w deg/s by about 2w / (2π follow_lpf_hz) deg (5° at 30°/s); the follow speed and max_rate_dps bound its rate, max_accel_dps2 its acceleration (docs/telemetry.md § Commands)"),
                "pitch_limit_deg": Field(float, 60.0, 0.0, 90.0, doc="targets are clamped to ± this on pitch (a lock's earth angle, a follow's offset from the vehicle); the goal also stays within the servo's reach of the base (its pulse range)"),
                "yaw_limit_deg": Field(float, 90.0, 0.0, 180.0, doc="... on yaw, from the vehicle's heading for a lock too (a heading has no level: the camera's pan from the vehicle's nose)"),
                "roll_limit_deg": Field(float, 30.0, 0.0, 90.0, doc="... on roll"),
            },
            doc="the command channel and the reference generator (docs/telemetry.md, gspd cmd)",
        ),
        "realtime": Table(
            {
                "sched_fifo_priority": Field(int, 0, 0, 99, doc="SCHED_FIFO priority of the control thread only; 0 = normal scheduling"),
                "mlockall": Field(bool, False, doc="lock the process's memory (needs LimitMEMLOCK)"),
                "cpu": Field(int, -1, -1, 1023, doc="pin the control thread to this CPU; -1 = no pinning"),
                "gc": Field(str, "freeze", choices=("default", "freeze", "disable"), doc="after start-up: gc.freeze() and higher thresholds, or gc off"),
                "spin_us": Field(float, 200.0, 0.0, 5000.0, doc="sleep until this long before the deadline, then spin"),
                "frame_wait_us": Field(float, 1500.0, 0.0, 5000.0, doc="at a deadline with no new AHRS frame, wait this long for one (bounded; 0 = never)"),
                "switch_interval_s": Field(float, 0.0005, 1e-5, 0.1, doc="sys.setswitchinterval: how long another thread may hold the GIL"),
            }
        ),
        "estimator": Table(
            {
                "kind": Field(str, "kalman", choices=("kalman", "hinf"), doc="delay-aware estimator: Kalman (H2) or H∞ (seed 000, gspd.design.delay_filter)"),
                "kappa": Field(float, 3.0, 1.0, 100.0, doc="H∞ filter at κ·γ_min (κ > 1 moves it toward Kalman, less noise feed-through; with the defaults' knobs, tuned with the Kalman filter, 1.5 leaves the H∞ filter unstable on two of the uncertainty set's vertices and `gspd design` refuses it, 2 passes with moves that ring past 5 s, 3 passes; in closed loop the Kalman filter still holds more of the set's corners: docs/control.md § A known sway; was 1.5)"),
                "delay_s": Field(float, 0.0, 0.0, 0.5, doc="the delay the estimator predicts over; 0 = the loop's transport delay (SSC-32 frame hold + serial string + ahrs.latency_s, gspd.delays)"),
                "disturbance_accel": Field(float, 3.769e-4, 1e-6, 1e6, doc="base-motion acceleration density, rad/s²/√Hz (sets the estimator bandwidth against the noise; `gspd tune`, as mpc.q_error; was 0.1, then 0.002)"),
                "angle_noise": Field(float, 1.25e-4, 1e-9, 1.0, doc="AHRS angle noise density, rad/√Hz (0.08° at 250 Hz, Table 3)"),
                "gyro_noise": Field(float, 1.981e-4, 1e-9, 1.0, doc="gyro noise density the estimator assumes, rad/s/√Hz: how far it trusts the gyro against the angle (`gspd tune`, as mpc.q_error; the datasheet's 0.03 °/s/√Hz, seed 003 Table 3, is 5.2e-4, the value before)"),
                "sway_pitch_hz": Field(float, 0.0, 0.0, 3.0, doc="the base's sway frequency on pitch, when it has one (a vehicle's or a ship's dominant mode): the estimator and the MPC carry its internal model (docs/control.md § A known sway); 0 = none"),
                "sway_yaw_hz": Field(float, 0.0, 0.0, 3.0, doc="the same on yaw; 0 = none"),
                "sway_roll_hz": Field(float, 0.0, 0.0, 3.0, doc="the same on roll; 0 = none"),
                "sway_adopt": Field(bool, False, doc="model the sway the running daemon measures: once a dominant line has held 20 s of base, the whole loop is checked with its resonator over the uncertainty set (as `gspd design` does, and within `gspd tune`'s disturbance H∞ bound) and, where it holds, the double loops switch to it bumplessly (`sway_model` events; docs/daemon.md § Modelling the sway it measures); off: the `sway` events only advise the config lines"),
                "sway_noise": Field(float, 0.05, 1e-3, 100.0, doc="the sway resonator's driving noise ÷ disturbance_accel: how fast the estimate follows the sway's amplitude and phase (higher: faster, and less robust to the servo and the delay; 0.1 let ID-MPC/H∞ reach 12° on the set's slow, lightly damped, late corner, docs/control.md)"),
                "max_jump_deg": Field(float, 20.0, 0.1, 360.0, doc="a sample more than this from the estimate, or a tick's move from the last trusted frame (scaled up over a gap), is implausible"),
            }
        ),
        "mpc": Table(
            {
                "horizon_s": Field(float, 0.5, 0.05, 5.0, doc="prediction horizon (outer rate × this = steps)"),
                "solve_ahead": Field(bool, True, doc="solve an outer tick's QP one tick early, after the servo write, from the estimator's one-tick prediction: the QP leaves the frame-to-servo path"),
                "id_weights": Field(bool, True, doc="ID-MPC: the nonlinear T_i weights of eqs. (26)–(28); false = plain MPC"),
                "q_error": Field(float, 201.4, 0.0, 1e9, doc="weight on attitude error (`gspd tune`: stable on [uncertainty], best against the tuned PID over it on the whole-loop model; was 100, then 547)"),
                "q_rate": Field(float, 1.0, 0.0, 1e9, doc="weight on error rate"),
                "q_integral": Field(float, 141.8, 0.0, 1e9, doc="weight on error integral (`gspd tune`, as q_error; was 10, then 68.9)"),
                "r_effort": Field(float, 1.0, 1e-9, 1e9, doc="weight on servo command (effort)"),
                "r_rate": Field(float, 1.921, 0.0, 1e9, doc="weight on command change per step (`gspd tune`, as q_error; was 10, then 2.24)"),
                "attitude_limit_deg": Field(float, 0.0, 0.0, 180.0, doc="soft |error| limit with slacks; 0 = off"),
                "free_moves": Field(int, 0, 0, 1000, doc="move blocking: this many single-step moves, then doubling blocks; 0 = every move free"),
                "max_iter": Field(int, 60, 10, 10000, doc="OSQP iteration bound (repeatable tick time)"),
                "weight_every": Field(int, 5, 1, 1000, doc="re-evaluate the T_i weights every k-th outer solve (a change refactors P: ≈ 115 µs here)"),
                "weight_update_tol": Field(float, 0.2, 0.0, 10.0, doc="refactor P only when a T_i weight moved by more than this (relative): a refactorization costs about as much as a solve"),
            }
        ),
        "shaping": Table(
            {
                "k1p": Field(float, 1.0, 0.0, 100.0, doc="t1 = 1 + k1p(1 − sech(k2p e))"),
                "k2p": Field(float, 20.0, 0.0, 1e4, doc="1/rad"),
                "kD": Field(float, 1.0, 0.0, 100.0, doc="t2 scale"),
                "k0D": Field(float, 1.0, 0.0, 100.0, doc="t2 growing-error term"),
                "k1D": Field(float, 0.5, 0.0, 100.0, doc="t2 large-error term"),
                "k2D": Field(float, 20.0, 0.0, 1e4, doc="1/rad"),
                "kh": Field(float, 1.0, 0.0, 100.0, doc="t2 small-error term"),
                "mu": Field(float, 10.0, 0.0, 1e4, doc="1/rad"),
                "alpha_beta": Field(float, 20.0, 0.01, 1e4, doc="t3 bump width, 1/rad (αβ of eq. 28)"),
            }
        ),
        "pid": Table(
            {
                "kp": Field(float, 0.3349, 0.0, 1e3, doc="classic PID proportional gain (rad/rad), the PID and NLPID baselines' (not the loop guard's fallback: guard.fallback_*); the three gains from `gspd tune --pid` run to convergence from 0.359, 20.9, 0.011: best tracking on the compare scenario for the nominal rig, stable on every vertex of [uncertainty], and the NLPID on them at its shaping weights' corners on the nominal plant (were 0.3, 10, 0.005, then 0.359, 20.9, 0.011)"),
                "ki": Field(float, 23.71, 0.0, 1e4, doc="integral gain, 1/s"),
                "kd": Field(float, 0.01227, 0.0, 1e2, doc="derivative gain, s"),
                "d_filter_hz": Field(float, 20.0, 0.1, 500.0, doc="derivative low-pass"),
            }
        ),
    }
)


LOOP_SECTIONS = ("estimator", "mpc", "shaping", "uncertainty")
# keys of those tables the whole-loop check does not read: how the QP is solved and when, the frame
# guard's jump bound, the soft limit's slacks (inactive in the linear law the check verifies)
RUN_ONLY_KEYS = frozenset({"mpc.solve_ahead", "mpc.max_iter", "mpc.weight_every", "mpc.weight_update_tol",
                           "mpc.attitude_limit_deg", "estimator.max_jump_deg", "estimator.sway_adopt"})


@dataclass(frozen=True)
class Config:
    raw: dict[str, Any]
    source: str

    def __getitem__(self, key: str) -> Any:
        return self.raw[key]

    def path_of(self, value: str) -> Path:
        """A path from the config, relative to the config file's directory."""
        return _beside(self.source, value)

    def design_fingerprint(self) -> str:
        """Hash of every parameter the design model and synthesis are built from."""
        keys = ("servos", "ahrs", "servo", "loop", "model", "design")
        # paths do not shape K, nor does how the AHRS sits (the host reads the platform through it), nor
        # how level a tare must be, nor where the AHRS takes its heading from
        blob = {k: {kk: vv for kk, vv in self.raw[k].items() if kk not in ("port", "mount", "tare_max_tilt_deg", "compass")} for k in keys}
        blob["decouple"] = self.raw["controller"]["decouple"]  # the coupling the design sees (gspd.model.design_coupling)
        return hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()[:16]

    def loop_keys(self) -> dict[str, Any]:
        """The tables `gspd design`'s whole-loop check reads beyond the fingerprint's: the estimator,
        the MPC and its ID weights, and the uncertainty set it verifies over. The artifact records
        them, so a loop retuned after its design is not run as if verified; a key the check does not
        read (`RUN_ONLY_KEYS`: an OSQP iteration bound, solving ahead) is left out, so changing it needs
        no new design."""
        return {k: {kk: v for kk, v in self.raw[k].items() if f"{k}.{kk}" not in RUN_ONLY_KEYS} for k in LOOP_SECTIONS}


RIG_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")


def rig_name_problem(name: str) -> str | None:
    """Why `name` cannot be a rig's name, or None. It is one chunk of the zenoh keys gspd/<name>/...: a
    '/' would move the daemon's keys where `gspd/*/status` never looks, an empty chunk is no key at all,
    and '*', '$', '?', '#' are zenoh's wildcards and reserved characters."""
    if RIG_NAME.fullmatch(name):
        return None
    return (f"must be 1–64 letters, digits, '.', '_' or '-', starting with a letter or digit (one chunk of the "
            f"zenoh keys gspd/<name>/...), got {name!r}")


def _check(raw: dict[str, Any], source: str) -> dict[str, Any]:
    why = rig_name_problem(raw["rig"]["name"])
    if why:
        raise ConfigError(source, "rig.name", why)
    for dev, example in (("ahrs", "/dev/gspd-imu"), ("servo", "/dev/gspd-ssc32")):
        if not raw[dev]["port"].strip():  # Path('') is '.': the daemon would retry opening a folder for ever
            raise ConfigError(source, f"{dev}.port", f"must be a serial device path (e.g. {example}), got {raw[dev]['port']!r}")
    ports = [_beside(source, raw[dev]["port"]).resolve() for dev in ("ahrs", "servo")]  # symlinks followed while plugged
    if ports[0] == ports[1]:
        raise ConfigError(source, "servo.port", f"names the device ahrs.port names ({ports[0]}): the AHRS and the SSC-32 "
                          "each need their own port")
    chans = [raw["servos"][a]["channel"] for a in AXES]
    if len(set(chans)) != len(chans):
        raise ConfigError(source, "servos", f"each axis needs its own channel, got {dict(zip(AXES, chans))}")
    _check_servo_line(raw, source, chans)
    for a in AXES:
        sv = raw["servos"][a]
        if not sv["pulse_min_us"] < sv["center_us"] < sv["pulse_max_us"]:
            raise ConfigError(source, f"servos.{a}", f"need pulse_min_us < center_us < pulse_max_us, got "
                              f"{sv['pulse_min_us']} / {sv['center_us']} / {sv['pulse_max_us']}")
    if raw["telemetry"]["mode"] != "off":
        from .telemetry import endpoint_problem

        for key in ("listen", "connect"):
            why = endpoint_problem(raw["telemetry"][key])
            if why:
                raise ConfigError(source, f"telemetry.{key}", why)
    _check_tls(raw, source)
    _check_commands(raw, source)
    nyquist = raw["loop"]["rate_hz"] / 2
    if raw["design"]["pole_radius_hz"] >= nyquist:
        raise ConfigError(source, "design.pole_radius_hz", f"must be below the loop's Nyquist frequency {nyquist} Hz")
    d = raw["design"]
    if d["rolloff_gain"] > 1 and d["rolloff_hz"] * d["rolloff_gain"] >= d["pole_radius_hz"]:
        raise ConfigError(source, "design.rolloff_gain", f"rolloff_hz × rolloff_gain = {d['rolloff_hz'] * d['rolloff_gain']:g} Hz "
                          f"must stay below design.pole_radius_hz = {d['pole_radius_hz']:g} Hz (the weight's pole is a closed-loop pole)")
    g = raw["guard"]
    if g["motion"] and not _beside(source, g["motion"]).is_file():
        raise ConfigError(source, "guard.motion", f"{_beside(source, g['motion'])}: no such file (a scenario TOML; '' = the compare scenario)")
    if not g["highpass_hz"] < g["lowpass_hz"] < nyquist:
        raise ConfigError(source, "guard.lowpass_hz", f"must lie above guard.highpass_hz = {g['highpass_hz']:g} Hz and below the loop's "
                          f"Nyquist frequency {nyquist:g} Hz, got {g['lowpass_hz']:g} Hz")
    return raw


LINE_SHARE = 0.8  # of the loop period, at most, that one group move may take on the SSC-32's line


def _check_servo_line(raw: dict, source: str, chans: list[int]) -> None:
    """The servo line must carry a tick's group move in LINE_SHARE of the period: a string that
    takes longer queues behind the last, and the servos act on commands ever later (a backlog of
    seconds; servos moving after the daemon stopped: protocols.md §2.13). The SSC-32U ships at
    9600 baud, where the daemon's 22-byte string takes 23 ms."""
    from firmware_protocol import ssc32

    n = len(ssc32.encode_pulses({c: ssc32.PULSE_MAX_US for c in chans}))
    baud, rate = raw["servo"]["baud"], raw["loop"]["rate_hz"]
    line_s = n * 10 / baud  # 10 bits a byte (start, 8 data, stop)
    if line_s <= LINE_SHARE / rate:
        return
    fast = max(SERVO_BAUDS)
    top = lambda b: math.floor(LINE_SHARE * b / (n * 10))  # noqa: E731 - the highest loop rate a baud carries
    fixes = [f"loop.rate_hz at most {top(baud)}"]
    if baud < fast:
        fixes.insert(0, f"set the SSC-32 to {fast} baud (the SSC-32U's baud button: both LEDs lit) and servo.baud = {fast}"
                     + ("" if n * 10 / fast <= LINE_SHARE / rate else f" with loop.rate_hz at most {top(fast)}"))
    raise ConfigError(source, "servo.baud", f"{baud} carries the {n}-byte group move of each tick in {1e3 * line_s:.1f} ms, "
                      f"more than {LINE_SHARE:.0%} of the loop's {1e3 / rate:.1f} ms period (loop.rate_hz = {rate:g}): the strings "
                      f"would queue and the servos act on commands ever later; " + ", or ".join(fixes))


def credentials(path: Path) -> dict[str, str]:
    """A zenoh usrpwd dictionary file: user → password (one `user:password` a line)."""
    out = {}
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ValueError("not a text file (one user:password a line)") from None
    for n, line in enumerate(text.splitlines(), 1):
        if line.strip():
            user, sep, pw = line.strip().partition(":")
            if not sep or not user or not pw:  # by number: the line may hold a password, and this goes to the journal
                raise ValueError(f"line {n} is not user:password")
            out[user] = pw
    return out


TLS_KEYS = ("tls_ca_file", "tls_cert_file", "tls_key_file")


def _beside(source: str, name: str) -> Path:
    """A file named in a config, relative to the config file's folder."""
    path = Path(name)
    return path if path.is_absolute() or source.startswith("<") else Path(source).parent / path


def tls_files(raw: dict[str, Any], source: str) -> dict[str, str] | None:
    """The daemon's TLS files {"ca", "cert", "key"} (resolved paths), None without TLS."""
    tel = raw["telemetry"]
    if not all(tel[k] for k in TLS_KEYS):
        return None
    return {k.split("_")[1]: str(_beside(source, tel[k]).resolve()) for k in TLS_KEYS}


def _check_tls(raw: dict[str, Any], source: str) -> None:
    """tls/ endpoints need the three files, and the files need a tls/ endpoint; each must be readable."""
    tel = raw["telemetry"]
    if tel["mode"] == "off":
        return
    from .telemetry import endpoint_list

    tls = [e for key in ("listen", "connect") for e in endpoint_list(tel[key]) if e.startswith("tls/")]
    given = [k for k in TLS_KEYS if tel[k]]
    if tls and len(given) < len(TLS_KEYS):
        missing = next(k for k in TLS_KEYS if not tel[k])
        raise ConfigError(source, f"telemetry.{missing}", f"required: endpoint {tls[0]} is TLS (mutual: the daemon "
                          "shows a certificate and checks each peer's against the CA)")
    if given and not tls:
        raise ConfigError(source, f"telemetry.{given[0]}", "is set but no telemetry.listen or telemetry.connect endpoint is "
                          "tls/…: it would not be used (write the endpoints as tls/host:port, or remove the TLS keys)")
    for k in given:
        path = _beside(source, tel[k])
        try:
            head = path.read_bytes()[:4096]
        except OSError as exc:
            raise ConfigError(source, f"telemetry.{k}", f"cannot read {path}: {exc.strerror}") from None
        if b"-----BEGIN " not in head:
            raise ConfigError(source, f"telemetry.{k}", f"{path} is not a PEM file (no -----BEGIN line)")


def _check_commands(raw: dict[str, Any], source: str) -> None:
    c, tel = raw["commands"], raw["telemetry"]
    if not c["enabled"]:
        return
    if tel["mode"] == "off":
        raise ConfigError(source, "commands.enabled", "commands come over zenoh: telemetry.mode must be peer or client")
    from .telemetry import endpoint_list, is_loopback

    remote = [e for key in ("listen", "connect") for e in endpoint_list(tel[key]) if not is_loopback(e)]
    if not c["credentials_file"]:
        if remote or tel["multicast_scouting"]:
            why = f"endpoint {remote[0]}" if remote else "telemetry.multicast_scouting"
            raise ConfigError(source, "commands.credentials_file", f"required: commands are enabled and {why} reaches "
                              "beyond this machine; give a zenoh user/password dictionary (or keep the endpoints on loopback)")
        return
    path = _beside(source, c["credentials_file"])
    try:
        creds = credentials(path)
    except OSError as exc:
        raise ConfigError(source, "commands.credentials_file", f"cannot read {path}: {exc.strerror}") from None
    except ValueError as exc:
        raise ConfigError(source, "commands.credentials_file", f"{path}: {exc}") from None
    if c["user"] not in creds:
        raise ConfigError(source, "commands.user", f"{c['user']!r} is not in {path}")
    if not c["users"]:
        raise ConfigError(source, "commands.users", "name the users who may command (user names in credentials_file)")
    missing = [u for u in c["users"] if u not in creds]
    if missing:
        raise ConfigError(source, "commands.users", f"{missing[0]!r} is not in {path}")


def load_config(path: str | Path | None = None) -> Config:
    if path is None:
        return Config(_check(validate({}, CONFIG, "<defaults>"), "<defaults>"), "<defaults>")
    return Config(_check(load(path, CONFIG), str(path)), str(path))


def config_from_dict(data: dict[str, Any], source: str = "<dict>") -> Config:
    return Config(_check(validate(data, CONFIG, source), source), source)


def design_key(cfg: Config, key: str) -> str:
    """The dotted key of the inner design's `key` (w_effort, inner_gain) for the config's kind: the
    pure H∞ design has its own (design.hinf_<key>), the mixed and H2 designs share design.<key>."""
    return f"design.hinf_{key}" if cfg["design"]["kind"] == "hinf" else f"design.{key}"


def design_value(cfg: Config, key: str) -> float:
    return cfg["design"][design_key(cfg, key).split(".")[1]]


def with_values(cfg: Config, values: dict[str, Any]) -> Config:
    """`cfg` with the dotted-key → value pairs of `values` set ("design.inner_gain",
    "servos.pitch.pulse_min_us"), validated again as a config file is; `cfg` is not changed."""
    def copy(obj):
        return {k: copy(v) for k, v in obj.items()} if isinstance(obj, dict) else obj

    raw = copy(cfg.raw)
    for name, v in values.items():
        *path, key = name.split(".")
        table = raw
        for part in path:
            table = table[part]
        table[key] = v
    return config_from_dict(raw, cfg.source)
