"""The virtual rig stepped in simulated time: plant, devices and links, fed bytes by a caller.

No ptys and no wall clock: the caller writes host bytes, advances time, and reads what the devices
sent. For a given scenario and seed every run is byte-for-byte the same. The pty server
(`sim.server`) drives this same object from the wall clock, so tests, benches and demos share it.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .devices import VirtualSSC32, VirtualYEI3Space
from .link import Link
from .plant import Plant
from .scenario import AXES, Fault, Scenario, load_scenario

DEVICES = ("ahrs", "servo")


class Lockstep:
    """Plant + VirtualYEI3Space + VirtualSSC32 + two links, advanced one plant step at a time."""

    def __init__(self, scenario: Scenario | None = None, *, seed: int | None = None):
        self.scenario = scenario or load_scenario()
        seq = np.random.SeedSequence(self.scenario.seed if seed is None else seed)
        r_plant, r_ahrs, r_ahrs_link, r_servo_link = (np.random.default_rng(s) for s in seq.spawn(4))
        self.plant = Plant(self.scenario, r_plant)
        self.links = {
            "ahrs": Link("ahrs", self.scenario["ahrs"]["baud"], r_ahrs_link),
            "servo": Link("servo", self.scenario["servo"]["baud"], r_servo_link),
        }
        self.ahrs = VirtualYEI3Space(self.scenario["ahrs"], self.plant.platform_matrix, r_ahrs, self.links["ahrs"].backlog,
                                     joint_yaw=lambda: float(self.plant.angle[1]))
        self.ssc = VirtualSSC32(self.scenario["servo"], on_frame=self._on_frame)
        self.devices = {"ahrs": self.ahrs, "servo": self.ssc}
        self._pairs = tuple((self.links[d], self.devices[d]) for d in DEVICES)  # `step`'s loop, in the links' order
        self._axis_of_channel = {p.channel: i for i, p in enumerate(self.plant.params)}
        self.dt = self.plant.dt
        self.t = 0.0
        self._steps = 0
        self._transitions = sorted(
            [(f.at, 0, i, True) for i, f in enumerate(self.scenario.faults)]
            + [(f.at + f.duration, 1, i, False) for i, f in enumerate(self.scenario.faults)]
        )
        self._next_transition = 0
        self.active_faults: list[Fault] = []
        self.fault_log: list[tuple[float, str, str, bool]] = []  # (t, device, kind, started)

    # ---- the host's side of the ports ---------------------------------------------------------
    def write(self, device: str, data: bytes) -> None:
        """Host bytes onto the line at the current time (raises LinkDown while unplugged)."""
        self.links[device].host_write(self.t, data)

    def read(self, device: str) -> bytes:
        """Every byte that has reached the host by now (raises LinkDown while unplugged)."""
        return self.links[device].host_read()

    def connected(self, device: str) -> bool:
        return self.links[device].connected

    # ---- time ---------------------------------------------------------------------------------
    def advance(self, duration: float) -> None:
        self.run_until(self.t + duration)

    def run_until(self, t_end: float) -> None:
        n = int(round((t_end - self.t) / self.dt + 1e-9)) if t_end > self.t else 0
        for _ in range(n):
            self.step()

    def step(self) -> None:
        """One plant step: faults, host bytes to the devices, devices and plant, device bytes to the host."""
        self._steps += 1
        t = self._steps * self.dt
        while self._next_transition < len(self._transitions) and self._transitions[self._next_transition][0] <= t:
            _, _, i, start = self._transitions[self._next_transition]
            self._next_transition += 1
            self._fault(self.scenario.faults[i], start, t)
        pairs = self._pairs
        for link, dev in pairs:
            if link.to_device._chunks:
                data = link.to_device.pop_due(t)
                if data and not link.stalled:
                    dev.receive(data, t)
        self.ssc.tick(t)
        self.plant.step()
        self.ahrs.tick(t)
        for link, dev in pairs:
            if dev.out:
                keep = []
                for ready, data in dev.out:
                    if ready <= t:
                        link.device_write(ready, data)
                    else:
                        keep.append((ready, data))
                dev.out = keep
            if link.garbage_rate:
                link.inject_garbage(t, self.dt)
            link.deliver(t)
        self.t = t

    def _on_frame(self, t: float, pulses: list[float]) -> None:
        for ch, axis in self._axis_of_channel.items():
            self.plant.set_pulse(axis, pulses[ch])

    def _fault(self, f: Fault, start: bool, t: float) -> None:
        link, dev = self.links[f.device], self.devices[f.device]
        self.fault_log.append((t, f.device, f.kind, start))
        if start:
            self.active_faults.append(f)
        else:
            self.active_faults.remove(f)
        if f.kind == "unplug":
            if start:
                link.unplug(t)
            else:
                link.replug(t)
                if f.device == "ahrs":
                    dev.power_cycle(t)  # the YEI is USB-powered: replugging it resets it
                # The SSC-32's MCU runs on VL/VS, not USB: it keeps its state across a replug.
        elif f.kind == "stall":
            link.stalled = start
        elif f.kind == "reset":
            if start:
                dev.power_cycle(t)
        elif f.kind == "implausible":
            dev.jump = Rotation.from_euler("x", f.offset_deg, degrees=True).as_matrix() if start else None
        elif f.kind == "nonfinite":
            dev.nonfinite = start
        elif f.kind == "unpowered":  # the servos' supply (VS) off: the board answers, no servo moves
            self.plant.vs_off = start
        elif f.kind == "garbage":
            link.garbage_rate = f.bytes_per_s if start else 0.0
        elif f.kind in ("bitflip", "drop"):
            dirs = ("to_host", "to_device") if f.direction == "both" else (f.direction,)
            for d in dirs:
                flip, drop = link.corrupt.get(d, (0.0, 0.0))
                p = f.probability if start else 0.0
                link.corrupt[d] = (p, drop) if f.kind == "bitflip" else (flip, p)

    # ---- truth, for tests and the status line -----------------------------------------------------
    def state_line(self) -> str:
        """One line of plant state: time, base and platform attitude (deg), pulses (µs)."""
        base, _ = self.plant.base_state()
        plat = self.plant.platform_euler()
        deg = np.degrees
        pulses = [self.plant.pulse_in[i] for i in range(3)]
        faults = ",".join(f"{f.device}:{f.kind}" for f in self.active_faults) or "-"
        return (
            f"t={self.t:7.2f}s base[{' '.join(f'{a}={v:+6.2f}' for a, v in zip(AXES, deg(base)))}]deg "
            f"platform[{' '.join(f'{a}={v:+6.2f}' for a, v in zip(AXES, deg(plat)))}]deg "
            f"pulse_us[{' '.join(f'{p:.0f}' for p in pulses)}] ahrs_pkts={self.ahrs.packets_sent} "
            f"ssc_frames={self.ssc.frames} faults={faults}"
        )
