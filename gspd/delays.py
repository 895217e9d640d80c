"""Where the control loop's delay comes from: numbers from the config, no heavy imports (the run path
and the design model both use it)."""

from __future__ import annotations

from dataclasses import dataclass

from .config import Config

SSC32_STRING_BYTES = 34  # "#0P1500T500#1P1500T500#2P1500T500\r", protocols.md §2.3 (gspd sends fewer)


@dataclass(frozen=True)
class LoopDelay:
    """Where the loop's delay comes from, in seconds."""

    frame_hold: float  # SSC-32 20 ms sample-and-hold: half a frame on average
    serial: float  # the three-servo string at the SSC-32 baud (10 bits a byte)
    ahrs: float  # AHRS filter latency
    sample: float  # half a control period (the zero-order hold of the loop itself)

    @property
    def transport(self) -> float:
        """From a command leaving the host to the measurement that shows it: the loop's one delay model.
        The estimator sees its measurements this late and predicts them forward, so its estimate
        (servo and base) is for the moment the command now sent reaches the servo."""
        return self.frame_hold + self.serial + self.ahrs

    @property
    def total(self) -> float:
        return self.transport + self.sample


def loop_delay(cfg: Config) -> LoopDelay:
    return LoopDelay(
        frame_hold=cfg["servo"]["frame_ms"] * 1e-3 / 2,
        serial=SSC32_STRING_BYTES * 10 / cfg["servo"]["baud"],
        ahrs=cfg["ahrs"]["latency_s"],
        sample=0.5 / cfg["loop"]["rate_hz"],
    )


