"""Real-time factor of the lockstep rig: three axes, 1 kHz plant, AHRS streaming Euler + gyro at 200 Hz,
SSC-32 fed a three-servo string every 5 ms (what the daemon does). Target (issue 2): >= 20x real time.
"""

from __future__ import annotations

import math
import time

from firmware_protocol import ssc32, yei3space as y
from sim.lockstep import Lockstep
from sim.scenario import SCENARIO_DIR, load_scenario


def main(sim_seconds: float = 10.0) -> float:
    rig = Lockstep(load_scenario(SCENARIO_DIR / "demo.toml"))
    rig.write("ahrs", y.encode_command(0xDD, y.HEADER_GSPD))
    rig.write("ahrs", y.encode_command(0x50, *y.pad_slots([0x01, 0x26])))
    rig.write("ahrs", y.encode_command(0x52, 5000, 0xFFFFFFFF, 0))
    rig.write("ahrs", y.encode_command(0x55, header=True))
    dec = y.StreamDecoder([0x01, 0x26], y.HEADER_GSPD)
    steps = int(sim_seconds / 0.005)
    t0 = time.perf_counter()
    for k in range(steps):
        rig.advance(0.005)
        dec.feed(rig.read("ahrs"))
        pw = int(1500 + 100 * math.sin(k * 0.01))
        rig.write("servo", ssc32.encode_pulses([pw, 1500, 3000 - pw]))
    el = time.perf_counter() - t0
    rtf = sim_seconds / el
    print(f"lockstep rig: {sim_seconds:.0f} s simulated at {1 / rig.dt:.0f} Hz plant in {el:.2f} s wall = {rtf:.1f}x real time "
          f"({dec.stats.frames} AHRS frames decoded, {rig.ssc.frames} SSC-32 frames)")
    return rtf


if __name__ == "__main__":
    main()
