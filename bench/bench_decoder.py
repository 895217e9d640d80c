"""Streaming-decoder throughput: frames/s for a two-slot stream (Euler + corrected gyro) with header.

Target (issue 2): >= 100 000 frames/s. Prints figures; not a pass/fail test.
"""

from __future__ import annotations

import time

from firmware_protocol import yei3space as y


def main(n_frames: int = 200_000, chunk: int = 4096) -> dict:
    slots = [0x01, 0x26]
    packets = [
        y.encode_stream_packet(y.pad_slots(slots), [(0.1, -0.2, 0.3 + k * 1e-6), (0.01, 0.02, 0.03)], y.HEADER_GSPD, timestamp_us=4000 * k)
        for k in range(1000)
    ]
    wire = b"".join(packets) * (n_frames // 1000)
    results = {}
    for label, data in (("clean", wire), ("1% garbage", _with_garbage(wire, len(packets[0])))):
        dec = y.StreamDecoder(slots, y.HEADER_GSPD)
        t0 = time.perf_counter()
        frames = 0
        for i in range(0, len(data), chunk):
            frames += len(dec.feed(data[i : i + chunk]))
        el = time.perf_counter() - t0
        results[label] = frames / el
        print(f"stream decoder [{label}]: {frames} frames ({len(data)} bytes) in {el:.3f} s = {frames / el:,.0f} frames/s, "
              f"{len(data) / el / 1e6:.1f} MB/s, resyncs={dec.stats.resyncs}")
    return results


def _with_garbage(wire: bytes, size: int) -> bytes:
    out = bytearray()
    for k in range(0, len(wire), size):
        out += wire[k : k + size]
        if k // size % 100 == 50:
            out += b"\x13\x37\x00"
    return bytes(out)


if __name__ == "__main__":
    main()
