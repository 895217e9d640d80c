"""gspd.mcapfile: a recording cut off anywhere reads as far as it is whole, and never as more."""

import json
import threading
import time

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from mcap.writer import Writer

from gspd import record as record_mod
from gspd.mcapfile import NotMcap, messages

N, EVERY = 60, 10  # messages written, a chunk closed every EVERY (as `gspd record` does every second)


def _written(path) -> bytes:
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="test")
        sid = w.register_schema(name="gspd.telemetry", encoding="jsonschema", data=b"{}")
        ch = w.register_channel(topic="gspd/lab/telemetry", message_encoding="json", schema_id=sid)
        for i in range(N):
            w.add_message(ch, log_time=1000 + i, data=json.dumps({"seq": i}).encode(), publish_time=1000 + i, sequence=i)
            if i % EVERY == EVERY - 1:
                w.flush()
        w.finish()
    return path.read_bytes()


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    return _written(tmp_path_factory.mktemp("mcap") / "whole.mcap")


def _read(path):
    got = []
    r = messages(path, lambda topic, t, data: got.append((topic, t, data)))
    return got, r.cut


def _seqs(found) -> list[int]:
    return [json.loads(data)["seq"] for _, _, data in found]


def test_a_whole_file_reads_whole(tmp_path, whole):
    (tmp_path / "w.mcap").write_bytes(whole)
    found, cut = _read(tmp_path / "w.mcap")
    assert cut is None and _seqs(found) == list(range(N))


@settings(max_examples=150, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.floats(0.0, 1.0))
def test_a_file_cut_anywhere_reads_a_prefix_of_its_whole_chunks(tmp_path, whole, frac):
    end = int(frac * (len(whole) - 1))
    p = tmp_path / "cut.mcap"
    p.write_bytes(whole[:end])
    try:
        found, cut = _read(p)
    except NotMcap as exc:
        assert "not an MCAP file" in str(exc) or "no message before the damage" in str(exc)
        return
    seqs = _seqs(found)
    assert seqs == list(range(len(seqs)))  # in order, none invented, none skipped
    assert len(seqs) % EVERY == 0 or len(seqs) == N  # whole chunks only
    assert cut is not None and cut.size == end and 0 < cut.at_byte <= end
    if end >= len(whole) * 0.9:  # all but the last chunk and the summary: at most one flush lost
        assert len(seqs) >= N - EVERY


def test_a_damaged_chunk_ends_the_reading_there(tmp_path, whole):
    from mcap.reader import make_reader

    with _copy(tmp_path, whole).open("rb") as fh:
        third = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)[2]
    bad = bytearray(whole)
    end = third.chunk_start_offset + third.chunk_length  # the chunk's data ends its record
    bad[end - 12:end - 4] = b"\xff" * 8
    found, cut = _read(_copy(tmp_path, bytes(bad)))
    assert cut is not None and cut.at_byte <= third.chunk_start_offset, cut
    assert _seqs(found) == list(range(2 * EVERY))  # the two chunks before it, nothing of it or after


def test_a_file_that_is_not_mcap_is_refused(tmp_path):
    p = tmp_path / "zip.mcap"
    p.write_bytes(b"PK\x03\x04 a zip" * 10)
    with pytest.raises(NotMcap, match="not an MCAP file"):
        _read(p)


def _copy(tmp_path, data: bytes):
    p = tmp_path / f"c{len(list(tmp_path.iterdir()))}.mcap"
    p.write_bytes(data)
    return p


class _Feed:
    """Stands in for gspd.telemetry.Subscriber: telemetry at 200 Hz from a thread."""

    def __init__(self, rig, connect):
        from collections import deque

        self.samples, self.stop = deque(), False
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self):
        i = 0
        while not self.stop:
            self.samples.append((0, "gspd/lab/telemetry", json.dumps({"t": i / 200, "seq": i}).encode()))
            i += 1
            time.sleep(0.005)

    def alive_rigs(self):
        return ["lab"]

    def close(self):
        self.stop = True


def test_a_recorder_killed_mid_run_leaves_all_but_its_last_second(tmp_path, monkeypatch):
    """What is on the disk while `gspd record` runs is what a kill leaves: chunks of every second."""
    monkeypatch.setattr(record_mod, "Subscriber", _Feed)
    monkeypatch.setattr(record_mod, "_frames_schema", lambda w, log: None)
    out, snap = tmp_path / "r.mcap", {}

    def snapshot():
        time.sleep(2.6)
        snap["bytes"] = out.read_bytes()

    t = threading.Thread(target=snapshot)
    t.start()
    record_mod.record(out, "lab", "tcp/127.0.0.1:1", 3.5, log=lambda *_: None)
    t.join()
    found, cut = _read(_copy(tmp_path, snap["bytes"]))
    assert cut is not None and len(found) > 0  # the default 1 MB chunk would hold all of it in memory still
    seqs = _seqs(found)
    assert seqs == list(range(len(seqs)))
    whole, cut = _read(out)
    assert cut is None and len(whole) > len(found)


def test_a_file_read_while_it_is_recorded_says_so_and_a_second_recorder_is_refused(tmp_path, monkeypatch):
    """`gspd report` of a run still being recorded reads what is written; a second `gspd record` to
    the same path (another terminal, the shell's history) is refused before it truncates anything."""
    from gspd.mcapfile import Busy, being_written

    monkeypatch.setattr(record_mod, "Subscriber", _Feed)
    monkeypatch.setattr(record_mod, "_frames_schema", lambda w, log: None)
    out, seen = tmp_path / "r.mcap", {}

    def meanwhile():
        time.sleep(0.3)
        try:
            _read(out)
        except NotMcap as exc:  # nothing written yet: said so, not "corrupt"
            seen["early"] = str(exc)
        time.sleep(2.3)
        seen["live"] = being_written(out)
        seen["found"], seen["cut"] = _read(out)
        before = out.read_bytes()
        with pytest.raises(Busy):
            record_mod.record(out, "lab", "tcp/127.0.0.1:1", 1.0, log=lambda *_: None)
        seen["kept"] = out.read_bytes()[: len(before)] == before

    t = threading.Thread(target=meanwhile)
    t.start()
    record_mod.record(out, "lab", "tcp/127.0.0.1:1", 3.5, log=lambda *_: None)
    t.join()
    assert "still being recorded, and no message written yet" in seen["early"]
    assert seen["live"] and seen["kept"] and len(seen["found"]) > 0
    assert seen["cut"].live and "still being recorded" in str(seen["cut"]) and "killed" not in str(seen["cut"])
    assert not being_written(out) and _read(out)[1] is None  # finished: whole, and no longer held


def test_a_full_disk_is_a_record_error_after_what_was_written(monkeypatch):
    monkeypatch.setattr(record_mod, "Subscriber", _Feed)
    monkeypatch.setattr(record_mod, "_frames_schema", lambda w, log: None)
    with pytest.raises(record_mod.RecordError) as exc:
        record_mod.record("/dev/full", "lab", "tcp/127.0.0.1:1", 5.0, log=lambda *_: None)
    assert exc.value.strerror == "No space left on device" and exc.value.counts["telemetry"] > 0
    assert exc.value.seconds < 4.0  # the first flush found it, not the end of the run



def test_an_error_of_the_reader_is_its_own_not_a_cut_file(tmp_path, whole):
    p = _copy(tmp_path, whole)

    def on(topic, t, data):
        raise KeyError("attitude")

    with pytest.raises(KeyError, match="attitude"):
        messages(p, on)
    p.write_bytes(whole[: len(whole) // 2])  # and through the reading of a cut file
    with pytest.raises(KeyError, match="attitude"):
        messages(p, on)


def test_a_wall_clock_stepped_back_mid_recording_does_not_reorder_it(tmp_path, monkeypatch):
    """NTP steps a lab PC's clock at boot: the recording's log times stay in the order received."""
    monkeypatch.setattr(record_mod, "Subscriber", _Feed)
    monkeypatch.setattr(record_mod, "_frames_schema", lambda w, log: None)
    real = time.time_ns
    start = real()
    monkeypatch.setattr(record_mod.time, "time_ns", lambda: real() - (3_600_000_000_000 if real() - start > 0.7e9 else 0))
    out = tmp_path / "r.mcap"
    record_mod.record(out, "lab", "tcp/127.0.0.1:1", 1.5, log=lambda *_: None)
    found, cut = _read(out)
    assert cut is None and _seqs(found) == list(range(len(found))) and len(found) > 100
    times = [t for _, t, _ in found]
    assert times == sorted(times) and abs(times[0] - start) < 5e9  # near the wall clock of the start
