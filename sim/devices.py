"""Byte-level emulations of the YEI 3-Space AHRS and the SSC-32, built on `firmware_protocol`.

Both are driven in simulated time: `receive(data, t)` hands them bytes that arrived by `t`, `tick(t)`
advances them, and their replies wait in `out` as (ready time, bytes) for the link to carry. They
never touch a clock or a port, so the lockstep rig and the pty server run the very same code.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from firmware_protocol import ssc32, yei3space as yei
from firmware_protocol.yei3space import Request
from gspd.control.euler import euler_yxz, matrix_yxz
from gspd.io.mount import is_aligned, mount_matrix

from .scenario import registers_of

SampleFn = Callable[[], tuple[np.ndarray, np.ndarray]]  # (attitude matrix world<-body, body rate rad/s)


def _small_rotation(a: float, b: float, c: float) -> np.ndarray:
    """Rx(a)·Ry(b)·Rz(c) for small noise angles (first-order equal to the rotation vector (a, b, c))."""
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    return np.array([
        [cb * cc, -cb * sc, sb],
        [ca * sc + sa * sb * cc, ca * cc - sa * sb * sc, -sa * cb],
        [sa * sc - ca * sb * cc, sa * cc + ca * sb * sc, ca * cb],
    ])

_UP = np.array([0.0, 1.0, 0.0])
_DOWN = -_UP
_NORTH = np.array([0.0, 0.0, 1.0])
EARTH_FIELD_GAUSS = 0.5  # order of the geomagnetic field; direction taken as world +Z
# Raw-count scales from seed 003 Table 3 (±2000 dps: 0.070 °/s/digit; ±2 g: 0.00024 g/digit; 5 mGa/digit).
RAW_GYRO_PER_COUNT = math.radians(0.070)
RAW_ACCEL_PER_COUNT = 0.00024
RAW_COMPASS_PER_COUNT = 0.005
# Axis orders of command 116's low bits (Manual §4.5.7): which natural axis feeds X, Y, Z.
_AXIS_ORDERS = ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0))
ALLOWED_BAUDS = (1200, 2400, 4800, 9600, 19200, 28800, 38400, 57600, 115200, 230400, 460800, 921600)

# Simple one-value settings: setter number -> key, getter number -> key (Manual §4.5.7–4.5.15).
_SETTERS = {
    0x10: "euler_order", 0x69: "reference_mode", 0x6A: "oversample", 0x6B: "gyro_enabled",
    0x6C: "accel_enabled", 0x6D: "compass_enabled", 0x74: "axis_directions", 0x79: "accel_range",
    0x7B: "filter_mode", 0x7D: "gyro_range", 0x7E: "compass_range", 0xC4: "led_mode", 0xDD: "header",
    0xE3: "sleep_mode", 0xE7: "baud", 0xE9: "usb_mode", 0xEE: "led_color",
}
_GETTERS = {
    0x9C: "euler_order", 0x8E: "compass_enabled", 0x9A: "gyro_range", 0x8F: "axis_directions", 0x98: "filter_mode", 0xC8: "led_mode", 0xDE: "header",
    0xE4: "sleep_mode", 0xE8: "baud", 0xEA: "usb_mode", 0xEF: "led_color",
}
# Allowed values of the setters; anything else fails (header success byte non-zero).
_VALID = {
    "euler_order": range(6), "reference_mode": range(3), "accel_range": range(3), "filter_mode": range(4),
    "gyro_range": range(3), "compass_range": range(8), "led_mode": range(2), "sleep_mode": range(2),
    "usb_mode": range(2), "header": range(0x80), "baud": ALLOWED_BAUDS, "axis_directions": range(0x40),
    "gyro_enabled": range(2), "accel_enabled": range(2), "compass_enabled": range(2), "oversample": range(1, 256),
}


def factory_settings() -> dict:
    """Manual §3.4.4 defaults."""
    return {
        "header": 0, "slots": (yei.EMPTY_SLOT,) * 8, "timing": (10000, 0xFFFFFFFF, 0), "euler_order": 5,
        "tare": (0.0, 0.0, 0.0, 1.0), "offset": (0.0, 0.0, 0.0, 1.0), "axis_directions": 0, "filter_mode": 1,
        "reference_mode": 1, "oversample": 1, "gyro_enabled": 1, "accel_enabled": 1, "compass_enabled": 1,
        "accel_range": 0, "gyro_range": 2, "compass_range": 1, "led_mode": 0, "led_color": (0.0, 0.0, 1.0),
        "sleep_mode": 0, "baud": 115200, "usb_mode": 0,
    }


class VirtualYEI3Space:
    """The AHRS: filter ticks that sample the plant, polled replies, streaming, tare, settings."""

    def __init__(self, cfg: dict, sample: SampleFn, rng: np.random.Generator, backlog: Callable[[], int] = lambda: 0,
                 joint_yaw: Callable[[], float] = lambda: 0.0):
        self.cfg = cfg
        self._sample_plant = sample
        self._rng = rng
        self._backlog = backlog
        self.parser = yei.DeviceParser()
        self.period = 1.0 / cfg["filter_rate_hz"]
        self.latency = cfg["latency_s"]
        self.reply_delay = cfg["reply_delay_s"]
        self._euler_sigma = math.radians(cfg["euler_noise_deg"])
        # White gyro noise sampled at the filter rate: σ = density·√(fs/2) (Table 3 density in °/s/√Hz).
        self._gyro_sigma = math.radians(cfg["gyro_noise_dps_rthz"]) * math.sqrt(cfg["filter_rate_hz"] / 2.0)
        self._bias = rng.standard_normal(3) * math.radians(cfg["gyro_bias_dph"] / 3600.0)
        self._draws, self._k = np.empty((0, 6)), 0  # the filter's noise, drawn 1024 steps at a time (the same stream)
        committed = factory_settings()
        committed["header"] = cfg["committed_header"]
        if cfg["committed_slots"]:
            committed["slots"] = yei.pad_slots(int(s, 0) for s in cfg["committed_slots"].split(","))
        committed["timing"] = (cfg["committed_interval_us"], 0xFFFFFFFF, 0)
        committed["euler_order"] = cfg["committed_euler_order"]
        committed["axis_directions"] = cfg["committed_axis_directions"]
        committed["filter_mode"] = cfg["committed_filter_mode"]
        committed["compass_enabled"] = int(cfg["committed_compass"])
        committed["gyro_range"] = cfg["committed_gyro_range"]
        self.committed = committed
        mount = cfg["mount"]
        # how the sensor sits on the platform (gspd.io.mount): R_sensor = R_platform·M, ω_sensor = Mᵀ·ω_platform
        self._mount = None if is_aligned(mount) else np.array(mount_matrix(mount))
        h = math.radians(cfg["heading_deg"])  # the world the sensor references its yaw to, turned by the heading
        self._heading = None if h == 0.0 else np.array(matrix_yxz(h, 0.0, 0.0))
        self._magnet = math.radians(cfg["magnetic_yaw_error_deg"])
        self._joint_yaw = joint_yaw  # the yaw servo's angle, rad: where the base's magnet sits from the sensor
        self.out: list[tuple[float, bytes]] = []
        self.ignored = 0  # commands the device accepts and does nothing for (bootloader, calibration)
        self.overflow_stops = 0
        self.packets_sent = 0
        self.jump: np.ndarray | None = None  # `implausible` fault: the rotation the reported orientation jumps by
        self.nonfinite = False  # `nonfinite` fault: every value NaN, packets framed as ever
        self._ts0 = float(cfg["timestamp_start_us"])
        self._power_on(0.0)
        if cfg["streaming_at_connect"]:
            self._start_stream(0.0, header=cfg["stream_with_header_at_connect"], ascii=False)

    # ---- power and time -------------------------------------------------------------------
    def _power_on(self, t: float) -> None:
        self.settings = dict(self.committed)
        self.streaming = False
        self._stream_header = False
        self._stream_ascii = False
        self._next_packet = math.inf
        self._stream_end = math.inf
        self._filter_index = math.ceil(t / self.period - 1e-9)  # filter ticks at multiples of the period
        self._next_filter = self._filter_index * self.period
        self._samples: deque = deque()
        self._current = None
        self._previous = None
        self._mats: dict[tuple, np.ndarray] = {}
        self._drift = 0.0  # the heading the filter has integrated from the gyro's bias, compass off (rad)
        self.parser = yei.DeviceParser()

    def power_cycle(self, t: float) -> None:
        """USB unplug or reset: volatile settings revert to the committed ones, the stream stops."""
        self._power_on(t)

    def timestamp_us(self, t: float) -> int:
        return int(self._ts0 + t * 1e6) % yei.TIMESTAMP_MODULUS

    def tick(self, t: float) -> None:
        while self._next_filter <= t:
            self._filter_step(self._next_filter)
            self._filter_index += 1
            self._next_filter = self._filter_index * self.period
        while self._samples and self._samples[0][0] <= t:
            if self._current is not None:
                self._previous = self._current[2]
            self._current = self._samples.popleft()
        while self.streaming and self._next_packet <= t:
            tp = self._next_packet
            if tp >= self._stream_end:
                self.streaming = False
                break
            if self._backlog() > self.cfg["overflow_bytes"]:
                self.streaming = False  # Manual §3.2.1: an overflowed buffer stops the session
                self.overflow_stops += 1
                break
            self._emit_packet(tp)
            interval = self.settings["timing"][0]
            self._next_packet += self.period if interval == 0 else max(interval, 1000) * 1e-6

    def _filter_step(self, t: float) -> None:
        m, gyro = self._sample_plant()
        if self._mount is not None:
            m, gyro = m @ self._mount, self._mount.T @ gyro
        if self._heading is not None:
            m = self._heading @ m
        off = self._heading_error(m)
        if off:
            m = np.array(matrix_yxz(off, 0.0, 0.0)) @ m
        if self._k >= len(self._draws):
            self._draws, self._k = self._rng.standard_normal((1024, 6)), 0
        n = self._draws[self._k]
        self._k += 1
        e = self._euler_sigma
        noise = _small_rotation(n[0] * e, n[1] * e, n[2] * e)
        gyro_meas = gyro + self._bias + n[3:] * self._gyro_sigma
        if self.settings["filter_mode"] == 0:  # IMU mode: the sensors, no orientation filter [UNCONFIRMED: held at identity]
            m, noise = np.eye(3), np.eye(3)
        self._samples.append((t + self.latency, self.timestamp_us(t), m @ noise, gyro_meas))

    def _heading_error(self, m: np.ndarray) -> float:
        """What the filter's heading is off by (rad). Compass on: the base's magnet (a servo motor's,
        the bench's steel) read by a sensor that turns with the yaw servo, `magnetic_yaw_error_deg`
        times sin of its angle [a model; the size is the rig's]. Compass off: nothing holds the
        heading, so the gyro's bias about the vertical integrates from power-on."""
        if self.settings["compass_enabled"]:
            self._drift = 0.0
            return self._magnet * math.sin(self._joint_yaw()) if self._magnet else 0.0
        self._drift += float(m[1] @ self._bias) * self.period  # the world's up (Y) component of the body-frame bias
        return self._drift

    def _sample(self) -> tuple:
        if self._current is None:  # before the first filter output: level, at rest
            return (0.0, self.timestamp_us(0.0), np.eye(3), np.zeros(3))
        return self._current

    # ---- outputs ----------------------------------------------------------------------------
    def _matrix(self, quat: tuple) -> np.ndarray:
        m = self._mats.get(quat)
        if m is None:
            m = self._mats[quat] = Rotation.from_quat(quat).as_matrix()
        return m

    def _tared(self, m: np.ndarray) -> np.ndarray:
        """Tared orientation = tare⁻¹ · filtered · offset (Manual §3.1.8, order as modelled here)."""
        return self._matrix(self.settings["tare"]).T @ m @ self._matrix(self.settings["offset"])

    def _euler(self, m: np.ndarray) -> tuple[float, float, float]:
        seq = yei.EULER_ORDERS[self.settings["euler_order"]]
        if seq == "YXZ":  # the default order (and gspd's): closed form, 50 µs less a packet
            yaw, pitch, roll = euler_yxz(m)
            return (pitch, yaw, roll)
        angles = Rotation.from_matrix(m, assume_valid=True).as_euler(seq)
        by_axis = dict(zip(seq, angles))
        return (float(by_axis["X"]), float(by_axis["Y"]), float(by_axis["Z"]))  # pitch, yaw, roll (§4.5.1)

    def _axes(self, v: np.ndarray) -> tuple[float, ...]:
        """Command 116's axis remapping, applied to sensor-frame vectors (not to Euler angles, §3.1.8)."""
        code = self.settings["axis_directions"]
        if not code:
            return (float(v[0]), float(v[1]), float(v[2]))
        out = v[list(_AXIS_ORDERS[min(code & 7, 5)])].copy()
        for bit, idx in ((0x08, 2), (0x10, 1), (0x20, 0)):
            if code & bit:
                out[idx] = -out[idx]
        return tuple(float(x) for x in out)

    def _clipped(self, gyro: np.ndarray) -> np.ndarray:
        """The rates as the gyro's range (command 125) lets it read them."""
        lim = math.radians(yei.GYRO_RANGES_DPS[self.settings["gyro_range"]])
        return np.clip(gyro, -lim, lim)

    def output(self, number: int) -> tuple:
        """Values of a data command (a streamable one), from the newest filter sample."""
        _, _, untared, gyro = self._sample()
        if self.jump is not None:
            untared = untared @ self.jump
        m = self._tared(untared) if number in (0, 1, 2, 3, 4, 11) else untared
        if number in (0, 6):
            return tuple(float(x) for x in Rotation.from_matrix(m, assume_valid=True).as_quat())
        if number in (1, 7):
            return self._euler(m)
        if number in (2, 8):
            return tuple(float(x) for x in m.ravel())
        if number in (3, 9):
            rv = Rotation.from_matrix(m, assume_valid=True).as_rotvec()
            angle = float(np.linalg.norm(rv))
            axis = rv / angle if angle > 1e-12 else np.array([0.0, 0.0, 1.0])
            return (*map(float, axis), angle)
        if number in (4, 10):
            return (*map(float, m @ _NORTH), *map(float, m @ _DOWN))
        if number in (11, 12):
            return (*map(float, m.T @ _NORTH), *map(float, m.T @ _DOWN))
        if number == 5:
            prev = self._previous if self._previous is not None else m
            return tuple(float(x) for x in Rotation.from_matrix(prev.T @ m, assume_valid=True).as_quat())
        accel = m.T @ _UP  # specific force at rest: +1 g up, in the sensor frame
        north = m.T @ _NORTH
        gyro = self._clipped(gyro)
        if number in (0x21, 0x26):
            return self._axes(gyro)
        if number == 0x22:
            return self._axes(accel / np.linalg.norm(accel))
        if number == 0x23:
            return self._axes(north)
        if number == 0x27:
            return self._axes(accel)
        if number == 0x28:
            return self._axes(north * EARTH_FIELD_GAUSS)
        if number == 0x29:
            return (0.0, 0.0, 0.0)
        if number == 0x20:
            return (*self._axes(gyro), *self._axes(m.T @ _DOWN), *self._axes(north))
        if number == 0x25:
            return (*self._axes(gyro), *self._axes(accel), *self._axes(north * EARTH_FIELD_GAUSS))
        if number == 0x40:
            return (*self.output(0x41), *self.output(0x42), *self.output(0x43))
        if number == 0x41:
            return tuple(v / RAW_GYRO_PER_COUNT for v in self._axes(gyro))
        if number == 0x42:
            return tuple(v / RAW_ACCEL_PER_COUNT for v in self._axes(accel))
        if number == 0x43:
            return tuple(v / RAW_COMPASS_PER_COUNT for v in self._axes(north * EARTH_FIELD_GAUSS))
        if number == 0x2B:
            return (25.0,)
        if number == 0x2C:
            return (77.0,)
        if number == 0x2D:  # 1 = stationary; falls with the rotation rate
            return (float(max(0.0, 1.0 - np.linalg.norm(gyro) / 10.0)),)
        if number == 0xFA:
            return (0,)
        raise KeyError(number)

    # ---- commands ---------------------------------------------------------------------------
    def receive(self, data: bytes, t: float) -> None:
        self.parser.receive_data(data)
        while (req := self.parser.next_event()) is not yei.NEED_DATA:
            self._handle(req, t)

    def _reply(self, req: Request, t: float, values: tuple = (), *, success: int = 0, out_fmt: str | None = None) -> None:
        data = yei.encode_reply(
            req, values, self.settings["header"], out_fmt=out_fmt, success=success,
            timestamp_us=self._sample()[1], serial=self.cfg["serial_number"],
            ascii_empty_line=self.cfg["ascii_empty_reply"],
        )
        if data:
            self.out.append((t + self.reply_delay, data))

    def _handle(self, req: Request, t: float) -> None:
        n, args, s = req.command.number, req.args, self.settings
        if n in _SETTERS:
            key = _SETTERS[n]
            value = tuple(args) if len(args) > 1 else args[0]
            ok = key not in _VALID or value in _VALID[key]
            if ok:
                s[key] = value
            return self._reply(req, t, success=0 if ok else 1)
        if n in _GETTERS:
            v = s[_GETTERS[n]]
            return self._reply(req, t, tuple(v) if isinstance(v, tuple) else (v,))
        if n in yei.STREAMABLE:  # the data commands: what a slot can stream, a poll can read
            return self._reply(req, t, self.output(n))
        handler = _HANDLERS.get(n)
        if handler is None:
            self.ignored += 1
            return self._reply(req, t)
        handler(self, req, t)

    def _set_slots(self, req: Request, t: float) -> None:
        try:
            self.settings["slots"] = yei.validate_slots(req.args)
            ok = 0
        except yei.RemoteProtocolError:
            self.settings["slots"] = (yei.EMPTY_SLOT,) * 8  # Manual: on failure all slots reset to 0xFF
            ok = 1
        self._reply(req, t, success=ok)

    def _set_timing(self, req: Request, t: float) -> None:
        interval, duration, delay = req.args
        if 0 < interval < 1000:
            interval = 1000  # Manual §3.2.1: non-zero intervals below 1000 µs clamp to 1000
        self.settings["timing"] = (interval, duration, delay)
        self._reply(req, t)

    def _start_stream(self, t: float, *, header: bool, ascii: bool) -> None:
        if all(sl == yei.EMPTY_SLOT for sl in self.settings["slots"]):
            return
        interval, duration, delay = self.settings["timing"]
        self.streaming = True
        self._stream_header = header
        self._stream_ascii = ascii and self.cfg["ascii_stream"] == "ascii"
        self._next_packet = t + delay * 1e-6
        self._stream_end = math.inf if duration == 0xFFFFFFFF else self._next_packet + duration * 1e-6

    def _emit_packet(self, t: float) -> None:
        slots = self.settings["slots"]
        values = [self.output(sl) for sl in slots if sl != yei.EMPTY_SLOT]
        if self.nonfinite:
            values = [tuple(math.nan for _ in v) for v in values]
        if self._stream_ascii:
            data = yei.encode_stream_ascii(slots, values)
        else:
            flags = self.settings["header"] if self._stream_header else 0
            data = yei.encode_stream_packet(slots, values, flags, timestamp_us=self._sample()[1], serial=self.cfg["serial_number"])
        self.packets_sent += 1
        self.out.append((t, data))

    def _cmd_start(self, req: Request, t: float) -> None:
        self._reply(req, t)
        self._start_stream(t + self.reply_delay, header=req.header, ascii=req.ascii)

    def _cmd_stop(self, req: Request, t: float) -> None:
        self.streaming = False
        self._reply(req, t)

    def _cmd_batch(self, req: Request, t: float) -> None:
        slots = self.settings["slots"]
        values = tuple(v for sl in slots if sl != yei.EMPTY_SLOT for v in self.output(sl))
        self._reply(req, t, values, out_fmt=yei.stream_format(slots))

    def _cmd_timestamp(self, req: Request, t: float) -> None:
        self._ts0 = req.args[0] - t * 1e6
        self._reply(req, t)

    def _cmd_tare(self, req: Request, t: float) -> None:
        n = req.command.number
        if n == 0x60:
            q = Rotation.from_matrix(self._sample()[2], assume_valid=True).as_quat()
        elif n == 0x61:
            q = req.args
        else:
            q = Rotation.from_matrix(np.array(req.args).reshape(3, 3)).as_quat()
        norm = math.sqrt(sum(x * x for x in q))
        if not norm > 1e-9:
            return self._reply(req, t, success=1)
        self.settings["tare"] = tuple(float(x) / norm for x in q)
        self._reply(req, t)

    def _cmd_offset(self, req: Request, t: float) -> None:
        n = req.command.number
        if n == 0x14:
            self.settings["offset"] = (0.0, 0.0, 0.0, 1.0)
        elif n == 0x15:
            q = np.array(req.args, dtype=float)
            self.settings["offset"] = tuple(q / np.linalg.norm(q)) if np.linalg.norm(q) > 1e-9 else (0.0, 0.0, 0.0, 1.0)
        else:  # 0x13 / 0x16: the current orientation becomes the mounting offset
            self.settings["offset"] = tuple(float(x) for x in Rotation.from_matrix(self._sample()[2].T, assume_valid=True).as_quat())
        self._reply(req, t)

    def _cmd_config_read(self, req: Request, t: float) -> None:
        s, n = self.settings, req.command.number
        values = {
            0x51: lambda: s["slots"], 0x53: lambda: s["timing"], 0x80: lambda: s["tare"],
            0x81: lambda: tuple(Rotation.from_quat(s["tare"]).as_matrix().ravel()),
            0x84: lambda: (int(self.period * 1e6),), 0x9F: lambda: s["offset"],
            0xDF: lambda: (self.cfg["firmware"].encode("ascii"),),
            0xE6: lambda: (self.cfg["hardware"].ljust(32).encode("ascii"),),
            0xED: lambda: (self.cfg["serial_number"],),
        }[n]()
        self._reply(req, t, tuple(values))

    def _cmd_system(self, req: Request, t: float) -> None:
        n = req.command.number
        self._reply(req, t)
        if n == 0xE0:
            self.committed = factory_settings()
            self.settings = dict(self.committed)
        elif n == 0xE1:
            self.committed = dict(self.settings)
        elif n == 0xE2:
            self.power_cycle(t)

    def _cmd_correct(self, req: Request, t: float) -> None:
        scale = {0x30: RAW_GYRO_PER_COUNT, 0x31: RAW_ACCEL_PER_COUNT, 0x32: RAW_COMPASS_PER_COUNT}[req.command.number]
        self._reply(req, t, tuple(v * scale for v in req.args))


_HANDLERS: dict[int, Callable[[VirtualYEI3Space, Request, float], None]] = {
    0x50: VirtualYEI3Space._set_slots, 0x52: VirtualYEI3Space._set_timing,
    0x55: VirtualYEI3Space._cmd_start, 0x56: VirtualYEI3Space._cmd_stop, 0x54: VirtualYEI3Space._cmd_batch,
    0x5F: VirtualYEI3Space._cmd_timestamp,
    0x60: VirtualYEI3Space._cmd_tare, 0x61: VirtualYEI3Space._cmd_tare, 0x62: VirtualYEI3Space._cmd_tare,
    0x13: VirtualYEI3Space._cmd_offset, 0x14: VirtualYEI3Space._cmd_offset, 0x15: VirtualYEI3Space._cmd_offset,
    0x16: VirtualYEI3Space._cmd_offset,
    0x51: VirtualYEI3Space._cmd_config_read, 0x53: VirtualYEI3Space._cmd_config_read,
    0x80: VirtualYEI3Space._cmd_config_read, 0x81: VirtualYEI3Space._cmd_config_read,
    0x84: VirtualYEI3Space._cmd_config_read, 0x9F: VirtualYEI3Space._cmd_config_read,
    0xDF: VirtualYEI3Space._cmd_config_read, 0xE6: VirtualYEI3Space._cmd_config_read,
    0xED: VirtualYEI3Space._cmd_config_read,
    0xE0: VirtualYEI3Space._cmd_system, 0xE1: VirtualYEI3Space._cmd_system, 0xE2: VirtualYEI3Space._cmd_system,
    0x30: VirtualYEI3Space._cmd_correct, 0x31: VirtualYEI3Space._cmd_correct, 0x32: VirtualYEI3Space._cmd_correct,
}


# ============================================================================================
# SSC-32
# ============================================================================================


class _Channel:
    __slots__ = ("pulse", "start", "target", "t0", "duration", "initialised", "offset", "mode")

    def __init__(self) -> None:
        self.pulse = 0.0  # pulse currently output (before offset), µs
        self.start = 0.0
        self.target = 0.0
        self.t0 = 0.0
        self.duration = 0.0
        self.initialised = False  # no position yet: the first move ignores S and T
        self.offset = 0
        self.mode = "off"  # 'off' (P0 / power-up), 'pulse', 'H', 'L'

    def output_us(self) -> float:
        return self.pulse + self.offset if self.mode == "pulse" else 0.0


class VirtualSSC32:
    """The servo board: a 20 ms output frame, group-move interpolation, queries with their delays."""

    def __init__(self, cfg: dict, on_frame: Callable[[float, list[float]], None] | None = None):
        self.cfg = cfg
        self.frame = cfg["frame_ms"] * 1e-3
        self.on_frame = on_frame
        self.out: list[tuple[float, bytes]] = []
        self.registers = self._factory() | registers_of(cfg["committed_registers"])  # the EEPROM: kept across power-offs
        self.frames = 0
        self._power_on(0.0)

    def _factory(self) -> dict[int, int]:
        return {4: self.cfg["baud"] // 10}

    def _power_on(self, t: float) -> None:
        self.parser = ssc32.DeviceParser(ssc32.DeviceParserOptions(
            high_channels=self.cfg["high_channels"], mixed_groups=self.cfg["mixed_groups"]))
        self.channels = [_Channel() for _ in range(ssc32.CHANNELS)]
        self._pending: list[ssc32.DeviceCommand] = []
        self._group_end = 0.0
        self._frame_index = math.floor(t / self.frame + 1e-9) + 1  # frames at integer multiples of 20 ms
        self._next_frame = self._frame_index * self.frame
        self._analog_read: set[str] = set()
        enable = self.registers.get(ssc32.R_ENABLE, 0)
        if enable & ssc32.ENABLE_OFFSETS and not enable & ssc32.ENABLE_NONE:  # start-up pulse offsets (Guide p.37)
            for ch, c in enumerate(self.channels):
                off = self.registers.get(ssc32.R_OFFSET0 + ch, 0)
                c.offset = max(-ssc32.OFFSET_MAX_US, min(ssc32.OFFSET_MAX_US, off))

    def power_cycle(self, t: float) -> None:
        """Brown-out or power loss: positions, PO offsets and first-move state are gone (forum reports);
        the EEPROM's start-up offsets apply again."""
        self._power_on(t)

    def pulses(self) -> list[float]:
        """Pulse width each channel outputs now, µs (0 = no pulses)."""
        return [c.output_us() for c in self.channels]

    def receive(self, data: bytes, t: float) -> None:
        self.parser.receive_data(data)
        for ev in self.parser.events():
            if isinstance(ev, (ssc32.QueryMotion, ssc32.QueryPulses, ssc32.QueryVersion, ssc32.ReadDigital,
                               ssc32.ReadAnalog, ssc32.ReadRegister, ssc32.RestoreDefaults)):
                self._query(ev, t)
            elif isinstance(ev, ssc32.Stop):
                self._stop(ev.channel, t)
            elif isinstance(ev, ssc32.WriteRegister):
                self.registers[ev.register] = ev.value
            else:
                self._pending.append(ev)  # outputs change at the next 20 ms frame (Guide p.32)

    def tick(self, t: float) -> None:
        while self._next_frame <= t:
            tf = self._next_frame
            for ev in self._pending:
                self._apply(ev, tf)
            self._pending.clear()
            for c in self.channels:
                if c.mode == "pulse":
                    x = 1.0 if c.duration <= 0 else min(1.0, (tf - c.t0) / c.duration)
                    c.pulse = c.start + (c.target - c.start) * x
            self.frames += 1
            if self.on_frame is not None:
                self.on_frame(tf, self.pulses())
            self._frame_index += 1
            self._next_frame = self._frame_index * self.frame

    def _apply(self, ev: ssc32.DeviceCommand, tf: float) -> None:
        if isinstance(ev, ssc32.GroupMove):
            self._group_move(ev, tf)
        elif isinstance(ev, ssc32.SetOffsets):
            for ch, off in ev.offsets:
                c = self.channels[ch]
                c.offset = max(-100, min(100, c.offset + off)) if self.cfg["offset_mode"] == "additive" else off
        elif isinstance(ev, ssc32.SetLevels):
            for ch, high in ev.levels:
                self.channels[ch].mode = "H" if high else "L"
        elif isinstance(ev, ssc32.SetByteOutput):
            for bit in range(8):
                self.channels[ev.bank * 8 + bit].mode = "H" if ev.value >> bit & 1 else "L"

    def _group_move(self, ev: ssc32.GroupMove, tf: float) -> None:
        duration = (ev.time_ms or 0) * 1e-3
        moving = []
        for m in ev.moves:
            c = self.channels[m.channel]
            if m.pulse_us == 0:  # P0: pulses off; the board no longer knows where the servo is
                c.mode, c.initialised = "off", False
                continue
            if not c.initialised or c.mode != "pulse":
                c.pulse = c.start = c.target = float(m.pulse_us)
                c.duration, c.initialised, c.mode = 0.0, True, "pulse"
                continue
            moving.append((c, m))
            if m.speed_us_per_s:
                duration = max(duration, abs(m.pulse_us - c.pulse) / m.speed_us_per_s)
        for c, m in moving:
            c.start, c.target, c.t0, c.duration = c.pulse, float(m.pulse_us), tf, duration
        if moving:
            self._group_end = max(self._group_end, tf + duration)

    def _stop(self, ch: int, t: float) -> None:
        c = self.channels[ch]
        c.start = c.target = c.pulse
        c.duration = 0.0  # Q still reports '+' until the original group time has passed (Guide p.38)

    def _query(self, ev: ssc32.DeviceCommand, t: float) -> None:
        if isinstance(ev, ssc32.QueryMotion):
            data = ssc32.encode_motion_reply(t < self._group_end)
        elif isinstance(ev, ssc32.QueryPulses):
            data = ssc32.encode_pulse_reply([self.channels[ch].output_us() for ch in ev.channels])
        elif isinstance(ev, ssc32.QueryVersion):
            data = ssc32.encode_version_reply(self.cfg["version"])
        elif isinstance(ev, ssc32.ReadDigital):
            data = ssc32.encode_digital_reply([True] * len(ev.pins))  # weak pull-ups, nothing connected
        elif isinstance(ev, ssc32.ReadAnalog):
            volts = [self.cfg["analog_volts"] if p in self._analog_read else 0.0 for p in ev.pins]
            self._analog_read.update(ev.pins)  # the first read converts the pin and is invalid (Guide p.34)
            data = ssc32.encode_analog_reply(volts)
        elif isinstance(ev, ssc32.ReadRegister):
            data = f"{self.registers.get(ev.register, 0)}\r".encode("ascii")
        else:  # RDFLT: "OK" after more than a second (Guide p.37)
            self.registers = self._factory()
            self.out.append((t + 1.2, b"OK\r"))
            return
        delay, pace = self.cfg["tx_delay_us"] * 1e-6, self.cfg["tx_pacing_us"] * 1e-6
        for i, b in enumerate(data):
            self.out.append((t + delay + i * pace, bytes([b])))
