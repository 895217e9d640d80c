"""Scenario files: the virtual rig's parameters, base motion and fault schedule, as TOML data.

Defaults model the paper's KNTU rig (seed 003, Tables 2–3) and the devices' documented behaviour
(protocols.md). Anything protocols.md marks [UNCONFIRMED] is a knob here with the documented default.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gspd.config import AXES, MOUNT, SERVOS
from gspd.effort import LOAD
from gspd.tomlschema import ArrayOf, ConfigError, Field, Table, load, validate
FAULT_KINDS = ("unplug", "stall", "garbage", "bitflip", "drop", "reset", "implausible", "nonfinite", "unpowered")
AHRS_ONLY_FAULTS = ("implausible", "nonfinite")  # well-framed packets with impossible values
SERVO_ONLY_FAULTS = ("unpowered",)  # the servos' supply (the SSC-32's VS) off, its logic (VL) on
DEVICES = ("ahrs", "servo")
BAUDS = (1200, 2400, 4800, 9600, 19200, 28800, 38400, 57600, 115200, 230400, 460800, 921600)


def _motion(with_noise: bool, what: str) -> Table:
    """Sinusoids, smooth steps and (for the base) filtered noise per axis: the same keys for the base
    disturbance and for a reference trajectory."""
    fields = {
        "sinusoid": ArrayOf(
            Table(
                {
                    "axis": Field(str, choices=AXES),
                    "amplitude_deg": Field(float, lo=0.0, hi=90.0),
                    "frequency_hz": Field(float, lo=0.0, hi=50.0),
                    "phase_deg": Field(float, 0.0, -360.0, 360.0),
                }
            ),
            doc=f"{what}: A·sin(2πft+φ) about one axis",
        ),
        "step": ArrayOf(
            Table(
                {
                    "axis": Field(str, choices=AXES),
                    "at": Field(float, lo=0.0),
                    "amplitude_deg": Field(float, lo=-90.0, hi=90.0),
                    "rise_s": Field(float, 0.05, 0.001, 10.0),
                }
            ),
            doc=f"{what}: a step, raised-cosine over rise_s",
        ),
    }
    if with_noise:
        fields["noise"] = ArrayOf(
            Table(
                {
                    "axis": Field(str, choices=AXES),
                    "std_deg": Field(float, lo=0.0, hi=45.0),
                    "cutoff_hz": Field(float, 1.0, 0.01, 100.0),
                }
            ),
            doc=f"{what}: first-order filtered white noise (stationary std, cutoff)",
        )
    return Table(fields)


SCENARIO = Table(
    {
        "name": Field(str, "default", doc="scenario name"),
        "seed": Field(int, 1, 0, 2**32 - 1, doc="seed of every random stream (noise, faults)"),
        "duration": Field(float, 0.0, 0.0, 1e6, doc="default run length in s for `gspd sim` (0 = until Ctrl-C)"),
        "plant": Table({"rate_hz": Field(float, 1000.0, 500.0, 20000.0, doc="plant integration rate")}),
        "servos": SERVOS,  # the same servo keys the daemon's design model uses
        "load": LOAD,  # what the servos turn: the control moment and power of a lockstep run
        "ahrs": Table(
            {
                "baud": Field(int, 115200, choices=BAUDS, doc="line rate used for byte pacing (protocols.md §1.1)"),
                "filter_rate_hz": Field(float, 250.0, 10.0, 1300.0, doc="Kalman filter update rate (≤ 250 Hz, §1.8); quantizes timestamps"),
                "latency_s": Field(float, 0.004, 0.0, 0.1, doc="sample-to-output latency [UNCONFIRMED; one filter period]"),
                "euler_noise_deg": Field(float, 0.08, 0.0, 10.0, doc="orientation noise std (seed 003 Table 3: accuracy < 0.08°)"),
                "gyro_noise_dps_rthz": Field(float, 0.03, 0.0, 10.0, doc="gyro noise density (seed 003 Table 3: 0.03 °/s/√Hz)"),
                "gyro_bias_dph": Field(float, 11.0, 0.0, 3600.0, doc="gyro bias std (seed 003 Table 3: 11 °/h)"),
                "committed_header": Field(int, 0, 0, 0x7F, doc="header bitfield committed by earlier software (§1.11)"),
                "committed_slots": Field(str, "", doc="comma-separated slot numbers committed earlier, '' = all empty"),
                "committed_interval_us": Field(int, 10000, 0, 2**32 - 1, doc="committed streaming interval (default 10 ms)"),
                "committed_euler_order": Field(int, 5, 0, 5, doc="Euler decomposition order committed earlier (command 16: 0 XYZ … 5 YXZ, the default)"),
                "committed_filter_mode": Field(int, 1, 0, 3, doc="filter mode committed earlier (command 123: 0 IMU, which outputs no orientation [UNCONFIRMED: modelled as the orientation held at power-on's], 1 Kalman, the default, 2 Q-COMP, 3 Q-GRAD)"),
                "committed_compass": Field(bool, True, doc="compass enabled as committed earlier (command 109; on by default)"),
                "committed_gyro_range": Field(int, 2, 0, 2, doc="gyroscope range committed earlier (command 125: 0 ±250, 1 ±500, 2 ±2000 °/s, the default); the rates it reports clip at it [the orientation is not modelled as suffering from it]"),
                "magnetic_yaw_error_deg": Field(float, 0.0, 0.0, 90.0, doc="with the compass on, the heading is off by this times sin(the yaw servo's angle): a magnet fixed to the base (a servo motor's, the bench's steel) read by a sensor that turns with the platform [a model; 0 = the earth's field alone]. With it off, the heading drifts with the gyro's bias about the vertical"),
                "committed_axis_directions": Field(int, 0, 0, 0x3F, doc="axis directions committed earlier (command 116: axis order, bits 0x08/0x10/0x20 negate Z/Y/X)"),
                "mount": MOUNT,  # how the virtual sensor sits on the platform: the config's ahrs.mount must say the same
                "heading_deg": Field(float, 0.0, -180.0, 180.0, doc="where the rig faces from the sensor's yaw reference (magnetic north, Manual §3.1.7): its yaw reads this at rest; ±180 = south, where the reading wraps"),
                "streaming_at_connect": Field(bool, False, doc="a previous session left it streaming (§1.11)"),
                "stream_with_header_at_connect": Field(bool, True, doc="that leftover stream was started with 0xF9"),
                "timestamp_start_us": Field(int, 0, 0, 2**32 - 1, doc="initial µs timestamp; near 2**32 tests the wrap"),
                "ascii_stream": Field(str, "binary", choices=("binary", "ascii"), doc="what an ASCII-started stream emits (§1.5 [UNCONFIRMED])"),
                "ascii_empty_reply": Field(bool, False, doc="commands with no output print an empty CRLF line in ASCII [UNCONFIRMED]"),
                "reply_delay_s": Field(float, 0.001, 0.0, 0.5, doc="command-to-reply delay [UNCONFIRMED; drivers assume 1–12 ms round trips]"),
                "overflow_bytes": Field(int, 16384, 256, 2**24, doc="unread bytes at which the firmware stops the stream (§1.8)"),
                "serial_number": Field(int, 0x12345678, 0, 2**32 - 1, doc="reported by command 237"),
                "firmware": Field(str, "21Aug2014A00", doc="12-character firmware string (command 223): a %d%b%Y date the vendor API accepts (08Aug2013 or later) and 3 characters"),
                "hardware": Field(str, "TSS-USB".ljust(24) + "v2.0.1".ljust(8), doc="hardware string (command 230): TSS-<type> padded to 32, the version in the last 8 characters"),
            }
        ),
        "servo": Table(
            {
                "baud": Field(int, 115200, choices=(2400, 9600, 38400, 115200), doc="SSC-32 line rate (§2.1)"),
                "version": Field(str, "SSC32-V2.50USB", doc="VER reply (docs/protocols.md, SSC-32; a firmware number d.d in it)"),
                "tx_delay_us": Field(float, 600.0, 0.0, 5000.0, doc="delay before a reply (Guide p.37 default 600 µs)"),
                "tx_pacing_us": Field(float, 70.0, 0.0, 1000.0, doc="gap between reply bytes (Guide p.37 default 70 µs)"),
                "frame_ms": Field(float, 20.0, 5.0, 50.0, doc="servo output frame (Guide p.5: 20 ms)"),
                "high_channels": Field(str, "alias", choices=("alias", "ignore"), doc="channels > 31 [UNCONFIRMED]"),
                "mixed_groups": Field(str, "ignore", choices=("ignore", "first"), doc="lines mixing command types [UNCONFIRMED]"),
                "offset_mode": Field(str, "set", choices=("set", "additive"), doc="repeated PO [UNCONFIRMED]"),
                "committed_registers": Field(str, "", doc="EEPROM registers at power-on, as the writes that set them, e.g. 'R0=4,R34=-50' (SSC-32U User Guide p.37: R0 bit 2 enables the start-up pulse offsets R32 + channel, µs); '' = factory (R4 = baud/10 only)"),
                "analog_volts": Field(float, 0.0, 0.0, 4.98, doc="voltage the analog inputs VA–VH read"),
            }
        ),
        "base": _motion(with_noise=True, what="base rotation"),
        "reference": _motion(with_noise=False, what="attitude reference for the controller (closed-loop runs)"),
        "faults": ArrayOf(
            Table(
                {
                    "at": Field(float, lo=0.0, doc="start, s"),
                    "duration": Field(float, lo=0.0, hi=1e6, doc="length, s"),
                    "device": Field(str, choices=DEVICES),
                    "kind": Field(str, choices=FAULT_KINDS),
                    "probability": Field(float, 0.01, 0.0, 1.0, doc="bitflip/drop: probability per byte"),
                    "bytes_per_s": Field(float, 500.0, 0.0, 1e6, doc="garbage: random bytes injected per second"),
                    "direction": Field(str, "to_host", choices=("to_host", "to_device", "both"), doc="which way bitflip/drop/garbage act"),
                    "offset_deg": Field(float, 45.0, 0.0, 180.0, doc="implausible: the reported orientation jumps by this about the sensor's x axis (checksum sound)"),
                }
            ),
            doc="fault schedule",
        ),
    }
)


@dataclass(frozen=True)
class Fault:
    at: float
    duration: float
    device: str
    kind: str
    probability: float
    bytes_per_s: float
    direction: str
    offset_deg: float

    def active(self, t: float) -> bool:
        return self.at <= t < self.at + self.duration


@dataclass(frozen=True)
class Scenario:
    """A validated scenario; `raw` holds every table with defaults filled in."""

    raw: dict[str, Any]
    source: str = "<defaults>"

    @property
    def seed(self) -> int:
        return self.raw["seed"]

    @property
    def faults(self) -> tuple[Fault, ...]:
        return tuple(Fault(**f) for f in self.raw["faults"])

    def __getitem__(self, key: str) -> Any:
        return self.raw[key]

    def with_overrides(self, **tables: dict[str, Any]) -> "Scenario":
        """A copy with some tables' keys replaced (tests and benches), validated again."""
        raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.raw.items()}
        for name, values in tables.items():
            if isinstance(raw.get(name), dict) and isinstance(values, dict):
                raw[name].update(values)
            else:
                raw[name] = values
        return Scenario(validate(raw, SCENARIO, self.source), self.source)


def registers_of(text: str) -> dict[int, int]:
    """`servo.committed_registers`: 'R0=4,R34=-50' -> {0: 4, 34: -50}, each write read by the board's
    own parser (firmware_protocol.ssc32) as it would take it from a terminal (ValueError naming what is wrong)."""
    from firmware_protocol import ssc32

    out = {}
    for item in filter(None, (x.strip() for x in text.split(","))):
        parser = ssc32.DeviceParser()
        parser.receive_data(item.encode("ascii", "replace") + ssc32.CR)
        evs = parser.events()
        if len(evs) != 1 or not isinstance(evs[0], ssc32.WriteRegister) or not 0 <= evs[0].register <= 255:
            raise ValueError(f"{item!r} is not a register write R<0..255>=<integer>")
        out[evs[0].register] = evs[0].value
    return out


def _check(raw: dict[str, Any], source: str) -> dict[str, Any]:
    try:
        registers_of(raw["servo"]["committed_registers"])
    except ValueError as exc:
        raise ConfigError(source, "servo.committed_registers", f"{exc} (e.g. 'R0=4,R34=-50')") from None
    slots = raw["ahrs"]["committed_slots"]
    if slots:
        try:
            vals = [int(s, 0) for s in slots.split(",")]
        except ValueError:
            raise ConfigError(source, "ahrs.committed_slots", f"must be comma-separated integers, got {slots!r}") from None
        if len(vals) > 8 or any(not 0 <= v <= 255 for v in vals):
            raise ConfigError(source, "ahrs.committed_slots", "at most 8 command numbers in 0..255")
    if raw["ahrs"]["streaming_at_connect"] and not slots:
        raise ConfigError(source, "ahrs.committed_slots", "streaming_at_connect needs the slots that stream (e.g. '1,38')")
    chans = [raw["servos"][a]["channel"] for a in AXES]
    if len(set(chans)) != len(chans):
        raise ConfigError(source, "servos", f"each axis needs its own channel, got {dict(zip(AXES, chans))}")
    for i, f in enumerate(raw["faults"]):
        if f["kind"] in AHRS_ONLY_FAULTS and f["device"] != "ahrs":
            raise ConfigError(source, f"faults[{i}].device", f"a {f['kind']!r} fault acts on the AHRS's values: device must be 'ahrs'")
        if f["kind"] in SERVO_ONLY_FAULTS and f["device"] != "servo":
            raise ConfigError(source, f"faults[{i}].device", f"a {f['kind']!r} fault acts on the servos' supply: device must be 'servo'")
    from firmware_protocol.sessions import identity_problems

    for problem in identity_problems(raw["ahrs"]["firmware"], raw["ahrs"]["hardware"].ljust(32)):
        key = "ahrs.firmware" if problem.startswith("firmware") else "ahrs.hardware"
        raise ConfigError(source, key, problem)
    if len(raw["ahrs"]["firmware"]) != 12:
        raise ConfigError(source, "ahrs.firmware", "must be exactly 12 characters (command 223 returns 12 bytes)")
    if len(raw["ahrs"]["hardware"]) > 32:
        raise ConfigError(source, "ahrs.hardware", "at most 32 characters (command 230 returns 32 bytes)")
    return raw


def load_scenario(path: str | Path | None = None) -> Scenario:
    """The scenario at `path`, or the defaults when None."""
    if path is None:
        return Scenario(_check(validate({}, SCENARIO, "<defaults>"), "<defaults>"))
    raw = load(path, SCENARIO)
    return Scenario(_check(raw, str(path)), str(path))


def scenario_from_dict(data: dict[str, Any], source: str = "<dict>") -> Scenario:
    return Scenario(_check(validate(data, SCENARIO, source), source), source)


SCENARIO_DIR = Path(__file__).parent / "scenarios"
