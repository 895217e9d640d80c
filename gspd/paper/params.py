"""The paper's simulation case as data: the gyro platform's parameters, the trajectory, the known
disturbance, the Fig. 9 uncertainty and the controllers' weights (`gspd bench paper --model FILE`).

Seed 003 gives the structure of eqs. (2)–(16) but no numbers: the defaults are documented choices for
a 250 g platform (its Table 2) with one small control-moment gyro per axis, kept here in one place.
Every key is checked: a non-physical value (a negative inertia, zero rotor momentum) is a config
error naming the key (exit 78), as a config file's is.
"""

from __future__ import annotations

from pathlib import Path

from ..tomlschema import ConfigError, Field, Table, defaults, load, validate

POSITIVE = 1e-9  # inclusive lower bound standing in for "> 0" (inertias, momentum)
CHANNELS = ("x", "y", "z")  # the paper's channels and outputs s_x, s_y, s_z (eqs. 8–10)
# per output: (step deg, step start s, sine amplitude deg, sine Hz)
TRAJECTORY = {"x": (10.0, 1.0, 3.0, 0.4), "y": (-8.0, 2.5, 3.0, 0.55), "z": (6.0, 4.0, 3.0, 0.7)}
# per platform axis: (sine amplitude mN·m, sine Hz, pulse mN·m)
DISTURBANCE = {"x": (3.0, 1.5, 5.0), "y": (3.0, 2.0, -5.0), "z": (3.0, 2.5, 5.0)}


def _trajectory(c: str, step: float, at: float, amp: float, hz: float) -> Table:
    return Table({
        "step_deg": Field(float, step, -90.0, 90.0, doc=f"s_{c}: a raised-cosine step of this size"),
        "step_at_s": Field(float, at, 0.0, 600.0, doc="its start"),
        "step_len_s": Field(float, 0.6, 0.01, 60.0, doc="its rise time"),
        "sine_deg": Field(float, amp, 0.0, 90.0, doc="a sinusoid on top, amplitude"),
        "sine_hz": Field(float, hz, 0.0, 50.0, doc="its frequency"),
    })


def _disturbance(c: str, amp: float, hz: float, pulse: float) -> Table:
    return Table({
        "sine_mNm": Field(float, amp, 0.0, 1e4, doc=f"T_d{c}: sinusoid amplitude"),
        "sine_hz": Field(float, hz, 0.0, 100.0, doc="its frequency"),
        "pulse_mNm": Field(float, pulse, -1e4, 1e4, doc="the pulse's torque"),
    })


PAPER = Table(
    {
        "name": Field(str, "seed003", doc="case name, in the report"),
        "gyro": Table(
            {
                "platform_inertia_kgm2": Field(float, 2.0e-3, POSITIVE, 10.0, doc="J of eqs. (2), (4), (6): platform inertia about each axis (250 g, seed 003 Table 2, at a ≈ 9 cm radius of gyration)"),
                "gimbal_inertia_kgm2": Field(float, 1.0e-4, POSITIVE, 1.0, doc="I of eqs. (3), (5), (7): the gyro gimbal's inertia about its precession axis"),
                "precession_damping_Nms": Field(float, 5.0e-3, 0.0, 10.0, doc="D: precession damping (with I and the momentum: nutation at 7.5 Hz, damping ratio 0.53)"),
                "precession_stiffness_Nm": Field(float, 2.0e-2, 0.0, 100.0, doc="K: precession spring (centring)"),
                "rotor_momentum_Nms": Field(float, 2.0e-2, POSITIVE, 10.0, doc="H: rotor angular momentum (≈ 1e-5 kg·m² spinning at 2000 rad/s); 0 would leave the platform uncontrollable"),
            },
            doc="the gyro-stabilized platform of eqs. (2)–(16)",
        ),
        "run": Table(
            {
                "rate_hz": Field(float, 200.0, 20.0, 2000.0, doc="controller rate (the rig's loop rate)"),
                "outer_every": Field(int, 4, 1, 100, doc="MPC every k-th tick"),
                "duration_s": Field(float, 8.0, 1.0, 600.0, doc="length of each run"),
                "settle_s": Field(float, 0.5, 0.0, 60.0, doc="RMS figures are taken after this"),
                "seed": Field(int, 1, 0, 2**31 - 1, doc="seed of the measurement noise (the same noise for every controller)"),
                "noise_deg": Field(float, 0.08, 0.0, 10.0, doc="attitude noise, 1σ (seed 003 Table 3: 0.08°)"),
                "gyro_noise_dps": Field(float, 0.34, 0.0, 100.0, doc="rate noise, 1σ at the loop rate (Table 3: 0.03 °/s/√Hz over 125 Hz ≈ 0.34 °/s)"),
                "torque_limit_mNm": Field(float, 50.0, 0.01, 1e4, doc="precession torquer limit (|U_p| per channel)"),
            }
        ),
        "trajectory": Table({c: _trajectory(c, *v) for c, v in TRAJECTORY.items()},
                            doc="the equal tracking trajectory every controller follows, per output s_x, s_y, s_z"),
        "disturbance": Table({"pulse_at_s": Field(float, 5.5, 0.0, 600.0, doc="start of the torque pulse (a knock on the platform)"),
                              "pulse_len_s": Field(float, 0.3, 0.001, 60.0, doc="its length"),
                              **{c: _disturbance(c, *v) for c, v in DISTURBANCE.items()}},
                             doc="the known disturbance torque T_d of eq. (11), Table 1 and Fig. 9, per platform axis"),
        "uncertainty": Table(
            {
                "platform_inertia_scale": Field(float, 1.3, 0.05, 20.0, doc="Fig. 9 case: the true J over the design's"),
                "rotor_momentum_scale": Field(float, 0.8, 0.05, 20.0, doc="the true H over the design's (a slower rotor)"),
                "precession_stiffness_scale": Field(float, 1.5, 0.0, 20.0, doc="the true K over the design's"),
                "precession_damping_scale": Field(float, 0.7, 0.0, 20.0, doc="the true D over the design's"),
            },
            doc="the Fig. 9 plant: the controllers are designed on the nominal one",
        ),
        "design": Table(
            {
                "torque_scale_mNm": Field(float, 10.0, 1e-3, 1e4, doc="the torque the weights are normalized by"),
                "disturbance_scale_mNm": Field(float, 5.0, 1e-3, 1e4, doc="scale of the disturbance input w∞"),
                "disturbance_leak_hz": Field(float, 1.0, 1e-3, 50.0, doc="the platform momentum, which no precession torque changes, leaks at this in the design model: the disturbance model's bandwidth, as model.disturbance_hz is the rig's (the LMIs need the mode stable; below ≈ 0.1 Hz they are too ill-conditioned to certify; gspd.paper.model.design_gyro)"),
                "w_error": Field(float, 1.0, 0.0, 1e6, doc="H∞ weight on the attitude error (per rad)"),
                "w_effort": Field(float, 0.5, 0.0, 1e6, doc="H∞ weight on the torque (per torque_scale); below ≈ 0.1 the pure H∞ loop, designed per channel, is unstable on the coupled platform (the design says so)"),
                "q_error": Field(float, 1.0, 0.0, 1e6, doc="H2 weight on the attitude error"),
                "q_integral": Field(float, 1.0, 0.0, 1e6, doc="H2 weight on the error integral"),
                "r_effort": Field(float, 0.05, 1e-6, 1e6, doc="H2 weight on the torque at low frequency (per torque_scale)"),
                "rolloff_hz": Field(float, 1.0, 0.01, 1e4, doc="the H2 effort weight rises above this (about the loop bandwidth): keeps noise out of the command"),
                "rolloff_gain": Field(float, 20.0, 1.0, 1e4, doc="high-frequency over low-frequency effort weight; rolloff_hz × this must stay inside pole_radius_hz (the weight's pole is a closed-loop pole)"),
                "gamma_factor": Field(float, 1.5, 1.0, 100.0, doc="the mixed design's γ = this × the pure H∞ optimum"),
                "pole_radius_hz": Field(float, 25.0, 0.5, 500.0, doc="closed-loop poles inside |s| < 2π·this"),
                "backoff": Field(float, 0.02, 0.001, 0.5, doc="relative back-off from each LMI optimum"),
            },
            doc="the inner loop's generalized plant (as the rig's, gspd.model.inner_plant)",
        ),
        "mpc": Table(
            {
                "horizon_s": Field(float, 0.5, 0.05, 5.0, doc="prediction horizon"),
                "q_error": Field(float, 1.0e3, 0.0, 1e9, doc="weight on the attitude error"),
                "q_rate": Field(float, 3.0, 0.0, 1e9, doc="ID-MPC: weight on the error rate (plain MPC: 0)"),
                "q_integral": Field(float, 3.0e3, 0.0, 1e9, doc="ID-MPC: weight on the error integral (plain MPC: 0)"),
                "r_effort": Field(float, 1.0e-3, 1e-12, 1e9, doc="weight on the outer torque U0 (per torque_scale)"),
                "r_rate": Field(float, 1.0e-2, 0.0, 1e9, doc="weight on its change per outer step"),
            },
            doc="the outer loop; T_i weights from the config's [shaping] (eqs. 26–28)",
        ),
        "pid": Table(
            {
                "d_filter_hz": Field(float, 20.0, 0.1, 500.0, doc="NLPID derivative low-pass"),
                "budget": Field(int, 100, 10, 100000, doc="simulations the NLPID gain tuning may spend (a coarse grid, then Nelder–Mead: best tracking on the training case)"),
                "train_freq_scale": Field(float, 0.8, 0.05, 20.0, doc="the training case is the nominal plant and the trajectory with a disturbance of the same class, not Table 1's: its sinusoids at this × the frequencies ..."),
                "train_pulse_at_s": Field(float, 2.0, 0.0, 600.0, doc="... and its pulse at this time"),
            }
        ),
    }
)


def _check(case: dict, source: str) -> dict:
    d = case["design"]
    top = d["rolloff_hz"] * d["rolloff_gain"]
    if top >= d["pole_radius_hz"]:
        raise ConfigError(source, "design.rolloff_gain", f"rolloff_hz × rolloff_gain = {top:g} Hz must stay below "
                          f"design.pole_radius_hz = {d['pole_radius_hz']:g} Hz (the weight's pole is a closed-loop pole)")
    nyquist = case["run"]["rate_hz"] / 2
    if d["pole_radius_hz"] >= nyquist:
        raise ConfigError(source, "design.pole_radius_hz", f"must be below the run's Nyquist frequency {nyquist:g} Hz")
    return case


def load_case(path: str | Path | None = None) -> dict:
    """The case from a TOML file (every key optional), or the defaults."""
    return case_from_dict({}, "<defaults>") if path is None else _check(load(path, PAPER), str(path))


def case_from_dict(data: dict, source: str = "<dict>") -> dict:
    return _check(validate(data, PAPER, source), source)


DEFAULTS = defaults(PAPER)
