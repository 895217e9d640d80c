"""Serial links in simulated time: byte pacing at the line rate, and the faults a cable or port has.

A byte takes 10 bits (start, 8 data, stop) at the configured baud, so a 34-byte SSC-32 string at
9600 baud arrives over 35.4 ms (protocols.md §2.13). Faults act on the bytes in flight: bit flips,
dropped bytes, injected garbage, a port that vanishes (unplug), a device that goes silent (stall).
"""

from __future__ import annotations

from collections import deque
from typing import Callable

import numpy as np


class LinkDown(OSError):
    """The port is gone (unplugged): what a read or write on a vanished tty raises."""


class PacedLine:
    """One direction of a serial line. Bytes queue behind each other; each arrives at its stop bit."""

    def __init__(self, baud: int):
        self.baud = baud
        self.byte_time = 10.0 / baud
        self._chunks: deque[list] = deque()  # [start time of first byte, bytes, bytes already delivered]
        self._free = 0.0
        self.bytes_sent = 0

    def push(self, t: float, data: bytes) -> None:
        if not data:
            return
        start = max(t, self._free)
        self._chunks.append([start, data, 0])
        self._free = start + len(data) * self.byte_time
        self.bytes_sent += len(data)

    def pop_due(self, t: float) -> bytes:
        """Every byte whose last bit has arrived by `t`."""
        out = []
        chunks = self._chunks
        bt = self.byte_time
        while chunks:
            start, data, done = chunks[0]
            arrived = min(len(data), int((t - start) / bt + 1e-9))
            if arrived <= done:
                break
            out.append(data[done:arrived])
            if arrived == len(data):
                chunks.popleft()
            else:
                chunks[0][2] = arrived
                break
        return b"".join(out)

    def next_arrival(self) -> float | None:
        """When the next byte completes, or None when the line is idle."""
        if not self._chunks:
            return None
        start, _, done = self._chunks[0]
        return start + (done + 1) * self.byte_time

    def in_flight(self) -> int:
        return sum(len(c[1]) - c[2] for c in self._chunks)

    def clear(self, t: float) -> None:
        self._chunks.clear()
        self._free = t


class Link:
    """Both directions of one device's port, with fault filters and the host's unread input."""

    def __init__(self, name: str, baud: int, rng: np.random.Generator):
        self.name = name
        self.to_device = PacedLine(baud)
        self.to_host = PacedLine(baud)
        self.rng = rng
        self.connected = True
        self.stalled = False
        self.unread = bytearray()  # delivered to the host's input buffer, not yet read
        self.corrupt: dict[str, tuple[float, float]] = {}  # direction -> (flip probability, drop probability)
        self.garbage_rate = 0.0  # bytes/s injected towards the host
        self.extra_backlog: Callable[[], int] = lambda: 0  # bytes buffered outside the rig (the pty)
        self.counts = {"flipped": 0, "dropped": 0, "garbage": 0, "lost_unplugged": 0, "lost_stalled": 0}

    def _filter(self, direction: str, data: bytes) -> bytes:
        flip, drop = self.corrupt.get(direction, (0.0, 0.0))
        if not (flip or drop) or not data:
            return data
        arr = np.frombuffer(data, dtype=np.uint8).copy()
        if flip:
            mask = self.rng.random(arr.size) < flip
            n = int(mask.sum())
            if n:
                arr[mask] ^= (1 << self.rng.integers(0, 8, n)).astype(np.uint8)
                self.counts["flipped"] += n
        if drop:
            keep = self.rng.random(arr.size) >= drop
            self.counts["dropped"] += int(arr.size - keep.sum())
            arr = arr[keep]
        return arr.tobytes()

    def host_write(self, t: float, data: bytes) -> None:
        if not self.connected:
            raise LinkDown(f"{self.name}: port is unplugged")
        self.to_device.push(t, self._filter("to_device", data))

    def device_write(self, t: float, data: bytes) -> None:
        if not self.connected:
            self.counts["lost_unplugged"] += len(data)
            return
        if self.stalled:
            self.counts["lost_stalled"] += len(data)
            return
        self.to_host.push(t, self._filter("to_host", data))

    def inject_garbage(self, t: float, dt: float) -> None:
        if self.garbage_rate <= 0 or not self.connected:
            return
        n = int(self.rng.poisson(self.garbage_rate * dt))
        if n:
            self.counts["garbage"] += n
            self.to_host.push(t, self.rng.integers(0, 256, n, dtype=np.uint8).tobytes())

    def deliver(self, t: float) -> None:
        """Move bytes that reached the host into its input buffer."""
        if self.to_host._chunks:
            self.unread += self.to_host.pop_due(t)

    def host_read(self) -> bytes:
        if not self.connected:
            raise LinkDown(f"{self.name}: port is unplugged")
        data = bytes(self.unread)
        self.unread.clear()
        return data

    def backlog(self) -> int:
        """Bytes the host has not taken yet (in flight or buffered): what overflows a device's buffer."""
        return len(self.unread) + self.to_host.in_flight() + self.extra_backlog()

    def unplug(self, t: float) -> None:
        self.connected = False
        self.to_device.clear(t)
        self.to_host.clear(t)
        self.unread.clear()

    def replug(self, t: float) -> None:
        self.connected = True
        self.to_device.clear(t)
        self.to_host.clear(t)
