"""The daemon's rooms on a fake clock, in milliseconds: the mode supervisor, the fault rules, the
frame guard, the tick scheduler, the start-up sessions and the servo link's short writes."""

import math

import pytest
from hypothesis import given, settings, strategies as st

from firmware_protocol import ssc32, yei3space as yei
from firmware_protocol.sessions import ahrs_probe, ahrs_startup, identity_problems, ssc32_startup
from gspd.config import load_config
from gspd.daemon.faults import FAULTS, Observations, detect, fault_names
from gspd.control.euler import ContinuousYaw
from gspd.daemon.guard import FrameGuard
from gspd.daemon.scheduler import TickScheduler
from gspd.daemon.supervisor import Supervisor
from gspd.io.devices import SLOTS, AhrsLink, ServoLink, SessionRunner
from sim.scenario import load_scenario

SAFE = {**load_config()["safe"], "hold_s": 0.2, "recover_s": 0.5}
LOST, STALE = FAULTS["ahrs_lost"], FAULTS["ahrs_stale"]

# (ms, fault bits, fresh frame) → (mode after the tick, servo output, event kinds of the tick)
SCRIPT = [
    (0, LOST, False, "STARTING", "hold", ["fault"]),
    (5, LOST, False, "STARTING", "hold", []),  # still lost: not new again
    (10, 0, False, "STARTING", "hold", []),  # no frame yet: not healthy
    (15, 0, True, "RUNNING", "control", ["transition"]),
    (20, STALE, False, "SAFE", "hold", ["fault", "transition"]),
    (25, 0, True, "SAFE", "hold", []),  # good again: the recovery clock starts
    (30, STALE, False, "SAFE", "hold", []),  # a flicker of the same fault: latched, not new, clock restarts
    (219, 0, True, "SAFE", "hold", []),
    (220, 0, True, "SAFE", "safe_pose", []),  # hold_s = 200 ms after the fault at 20 ms
    (718, 0, True, "SAFE", "safe_pose", []),  # 499 ms good since 219 ms
    (719, 0, True, "RUNNING", "control", ["recovered", "transition"]),  # recover_s = 500 ms
    (724, LOST | STALE, False, "SAFE", "hold", ["fault", "transition"]),
]


def test_supervisor_follows_its_table_on_a_fake_clock():
    sup = Supervisor(SAFE)
    for ms, bits, fresh, mode, output, kinds in SCRIPT:
        events = sup.step(ms / 1000, bits, fresh)
        assert (sup.mode, sup.output(ms / 1000), [e.kind for e in events]) == (mode, output, kinds), ms
    assert sup.faults == LOST | STALE  # latched until recovery
    assert [e.fields["to"] for e in sup.stop("signal")] == ["STOPPING"] and sup.output(1.0) == "safe_pose"


def test_a_fault_event_names_only_what_is_new_in_the_episode():
    sup = Supervisor(SAFE)
    sup.step(0.0, 0, True)
    (fault, trans) = sup.step(0.005, STALE, False)
    assert fault.fields["new"] == ["ahrs_stale"] and trans.fields["reason"] == "ahrs_stale"
    (again,) = sup.step(0.010, STALE | FAULTS["ahrs_corrupt"], False)
    assert again.fields["new"] == ["ahrs_corrupt"]
    assert fault_names(sup.faults) == ["ahrs_stale", "ahrs_corrupt"]


# (observations, fault names)
RULES = [
    (Observations(ahrs_ready=True, servo_ready=True), []),
    (Observations(ahrs_ready=False, servo_ready=True, stale_ticks=99), ["ahrs_lost"]),  # lost, not stale
    (Observations(ahrs_ready=True, servo_ready=True, stale_ticks=SAFE["stale_ticks"]), ["ahrs_stale"]),
    (Observations(ahrs_ready=True, servo_ready=True, stale_ticks=SAFE["stale_ticks"] - 1), []),
    (Observations(ahrs_ready=True, servo_ready=True, corrupt_last_s=int(SAFE["corrupt_per_s"]) + 1), ["ahrs_corrupt"]),
    (Observations(ahrs_ready=True, servo_ready=True, frame_rejected=True), ["ahrs_implausible"]),
    (Observations(ahrs_ready=True, servo_ready=False), ["servo_lost"]),
    (Observations(ahrs_ready=True, servo_ready=True, solver_fail_streak=10**6, overrun_streak=10**6), []),  # not running
    (Observations(ahrs_ready=True, servo_ready=True, running=True, solver_fail_streak=SAFE["solver_fail_streak"],
                  overrun_streak=SAFE["overrun_streak"]), ["solver", "overrun"]),
    (Observations(ahrs_ready=True, servo_ready=True, running=True, resyncs_recent=SAFE["unresponsive_resyncs"]),
     ["servo_unresponsive"]),
    (Observations(ahrs_ready=True, servo_ready=True, running=True, resyncs_recent=SAFE["unresponsive_resyncs"] - 1), []),
    (Observations(ahrs_ready=True, servo_ready=True, resyncs_recent=99), []),  # not running: nothing commanded
    # far from where it was commanded for safe.unheld_s, whichever controller has it: the same fault
    (Observations(ahrs_ready=True, servo_ready=True, running=True, unheld_s=SAFE["unheld_s"]), ["servo_unresponsive"]),
    (Observations(ahrs_ready=True, servo_ready=True, running=True, unheld_s=0.99 * SAFE["unheld_s"]), []),
    (Observations(ahrs_ready=True, servo_ready=True, unheld_s=99.0), []),
]


@pytest.mark.parametrize("obs,names", RULES)
def test_fault_rules(obs, names):
    assert fault_names(detect(obs, SAFE)) == names


def frame(ts_us: int, angles, rates=(0.0, 0.0, 0.0)) -> yei.Frame:
    data = yei.encode_stream_packet(SLOTS, [angles, rates], yei.HEADER_GSPD, timestamp_us=ts_us)
    return yei.StreamDecoder(SLOTS, yei.HEADER_GSPD).feed(data)[0]


def test_frame_guard_rejects_jumps_until_the_data_comes_back_and_flipped_timestamps():
    g = FrameGuard(0.005, max_jump_deg=20.0)
    stats = yei.StreamStats()
    d = math.radians
    assert g.update([frame(0, (0.0, 0.0, 0.0))], stats, 0.0) and g.frame_ok
    assert g.update([frame(5000, (d(45), 0.0, 0.0))], stats, 0.005) and not g.frame_ok  # a 45° jump in 5 ms
    assert g.update([frame(10000, (d(45), 0.0, 0.0))], stats, 0.010) and not g.frame_ok  # sustained: still not trusted
    assert g.update([frame(15000, (d(1), 0.0, 0.0))], stats, 0.015) and g.frame_ok  # back near the trusted frame
    assert not g.update([frame(15000 + 3_000_000, (d(1), 0.0, 0.0))], stats, 0.020)  # a 3 s timestamp step
    assert g.timestamp_jumps == 1 and g.implausible_frames == 2
    assert not g.update([], stats, 0.025) and g.stale == 1
    g.new_link(stats)  # a re-made link may be tared differently: the next frame is trusted afresh
    assert g.update([frame(0, (d(45), 0.0, 0.0))], stats, 0.030) and g.frame_ok


def test_a_frame_gap_inside_a_sustained_jump_does_not_let_the_jump_in():
    g = FrameGuard(0.005, max_jump_deg=20.0)
    stats = yei.StreamStats()
    d = math.radians
    assert g.update([frame(0, (0.0, 0.0, 0.0))], stats, 0.0) and g.frame_ok
    assert g.update([frame(5000, (d(45), 0.0, 0.0))], stats, 0.005) and not g.frame_ok
    assert g.update([frame(20000, (d(45), 0.0, 0.0))], stats, 0.020) and not g.frame_ok  # 15 ms gap: still a jump
    assert g.update([frame(25000, (d(1), 0.0, 0.0))], stats, 0.025) and g.frame_ok
    assert g.update([frame(40000, (d(40), 0.0, 0.0))], stats, 0.040) and g.frame_ok  # a gap after a trusted frame: it may have moved


def test_a_host_stall_at_a_jump_does_not_let_the_jump_in():
    """The host misses three ticks as a 45° glitch starts: the frames it then reads together are the
    sensor's own, 5 ms apart, and the jump is judged over 5 ms, not over the 20 ms since the last
    trusted frame (which allowed 80°: on a loaded CI machine the glitch was taken for the attitude)."""
    g = FrameGuard(0.005, max_jump_deg=20.0)
    stats = yei.StreamStats()
    d = math.radians
    assert g.update([frame(0, (0.0, 0.0, 0.0))], stats, 0.0) and g.frame_ok
    batch = [frame(5000, (d(1), 0.0, 0.0)), frame(10000, (d(46), 0.0, 0.0)), frame(15000, (d(46), 0.0, 0.0))]
    assert g.update(batch, stats, 0.020) and not g.frame_ok and g.implausible_frames == 2
    assert g.update([frame(20000, (d(1.5), 0.0, 0.0))], stats, 0.025) and g.frame_ok  # the data is back
    # a real gap in the stream (frames lost on the wire) after a trusted frame still allows for motion
    assert g.update([frame(40000, (d(40), 0.0, 0.0))], stats, 0.045) and g.frame_ok


def test_frame_guard_wraps_yaw_at_180_degrees():
    g = FrameGuard(0.005, max_jump_deg=20.0)
    stats = yei.StreamStats()
    g.update([frame(0, (0.0, math.radians(179.5), 0.0))], stats, 0.0)
    assert g.update([frame(5000, (0.0, math.radians(-179.5), 0.0))], stats, 0.005) and g.frame_ok
    # the loop reads it continuous: a 2π step here resynced the estimator, and a rig facing south
    # (its heading at ±180°) cycled SAFE <-> RUNNING as a servo that did not move
    assert g.angles[1] == pytest.approx(math.radians(180.5), abs=1e-6)
    assert g.update([frame(10000, (0.0, math.radians(10.0), 0.0))], stats, 0.010) and not g.frame_ok  # a glitch
    assert g.angles[1] == pytest.approx(math.radians(370.0) - 2 * math.pi, abs=1e-6)  # on the nearest turn, untrusted
    g.new_link(stats)  # a reconnected sensor: the loop's yaw goes on where it was
    assert g.update([frame(0, (0.0, math.radians(-178.0), 0.0))], stats, 0.015) and g.frame_ok
    assert g.angles[1] == pytest.approx(math.radians(182.0), abs=1e-6)


@settings(max_examples=200, deadline=None)
@given(st.floats(-math.pi, math.pi), st.lists(st.tuples(st.floats(-3.0, 3.0), st.booleans()), min_size=1, max_size=300))
def test_continuous_yaw_follows_the_turns_and_a_glitch_does_not_move_it(y0, moves):
    """Steps under π between trusted readings (the AHRS streams at 200 Hz): the output is the angle
    itself (from the first reading's turn), however often the heading wraps; a glitch (untrusted,
    anywhere on the circle) is read on the nearest turn and leaves the turn where it was."""
    cy = ContinuousYaw()
    assert cy(y0) == y0
    true = y0
    for step, glitch in moves:
        if glitch:
            cy(math.remainder(true + 3.1 * step, 2 * math.pi), trusted=False)
        true += step
        got = cy(math.remainder(true, 2 * math.pi))
        assert got == pytest.approx(true, abs=1e-6)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 0.02), st.one_of(st.none(), st.floats(-0.005, 0.005))), min_size=1, max_size=200))
def test_scheduler_keeps_deadlines_on_the_period_grid_and_never_hides_an_overrun(ticks):
    period = 0.005
    s = TickScheduler(period, 0.0)
    for compute, arrival in ticks:
        start = s.deadline
        end = start + compute
        out = s.finished(end, None if arrival is None else start + arrival, locked=True)
        assert s.deadline >= end - 1e-12  # the next tick never starts inside this one (to float rounding)
        assert s.deadline - start <= period * (out.missed + 1) + TickScheduler.LOCK_STEP + 1e-12
        if compute < period - TickScheduler.LOCK_STEP:
            assert out.missed == 0


class FakeLine:
    """A device on a fake clock: replies to what the host wrote after `delay_s`."""

    def __init__(self, answer, delay_s=0.002):
        self.answer, self.delay_s = answer, delay_s
        self.t = 0.0
        self.inbox = []
        self.written = []

    def write(self, data: bytes) -> int:
        self.written.append(data)
        reply = self.answer(data)
        if reply:
            self.inbox.append((self.t + self.delay_s, reply))
        return len(data)

    def read(self) -> bytes:
        out = b"".join(r for at, r in self.inbox if at <= self.t)
        self.inbox = [(at, r) for at, r in self.inbox if at > self.t]
        return out


def yei_device(firmware=b"21Aug2014A00", header_reads_back=int(yei.HEADER_GSPD), committed=None, refuses=()):
    """A YEI that answers the start-up's reads; `committed`: its settings at power-on (euler_order,
    axis_directions, offset, filter_mode, compass, gyro_range); `refuses`: the settings whose set commands it ignores;
    `answer.commands`: the numbers of the commands it received, in order."""
    settings = {"euler_order": 5, "axis_directions": 0, "offset": (0.0, 0.0, 0.0, 1.0), "filter_mode": 1, "compass": 1,
                "gyro_range": 2, **(committed or {})}
    sets = {0x10: "euler_order", 0x74: "axis_directions", 0x7B: "filter_mode", 0x6D: "compass", 0x7D: "gyro_range"}
    reads = {0x9C: "euler_order", 0x8F: "axis_directions", 0x9F: "offset", 0x98: "filter_mode", 0x8E: "compass",
             0x9A: "gyro_range"}
    commands = []

    def answer(data: bytes) -> bytes:
        parser, out = yei.DeviceParser(), b""
        parser.receive_data(data)
        while (req := parser.next_event()) is not yei.NEED_DATA:
            n = req.command.number
            commands.append(n)
            if n in sets and sets[n] not in refuses:
                settings[sets[n]] = int(req.args[0])
            elif n == 0x14 and "offset" not in refuses:
                settings["offset"] = (0.0, 0.0, 0.0, 1.0)
            elif n in reads:
                v = settings[reads[n]]
                out += yei.encode_reply(req, v if isinstance(v, tuple) else (v,), 0)
            elif n == 0xDF:
                out += firmware
            elif n == 0xE6:
                out += ("TSS-USB".ljust(24) + "v2.0.1".ljust(8)).encode()
            elif n == 0xED:
                out += (0x12345678).to_bytes(4, "big")
            elif n == 0xDE:
                out += header_reads_back.to_bytes(4, "big")
            elif n == 0x55 and req.header:
                out += yei.encode_reply(req, (), yei.HEADER_GSPD)
        return out
    answer.settings, answer.commands = settings, commands
    return answer


def drive(session, line, limit_s=3.0):
    runner = SessionRunner(session, line.write, line.read)
    while runner.poll(line.t) == "busy" and line.t < limit_s:
        line.t += 0.001
    return session


def test_the_ahrs_start_up_session_reads_the_identity_and_starts_the_stream():
    session, ident = ahrs_startup(5000, tare=False, slots=SLOTS)
    line = FakeLine(yei_device())
    assert drive(session, line).state == "done", session.error
    assert (ident.firmware, ident.hardware.split()[0], ident.serial) == ("21Aug2014A00", "TSS-USB", 0x12345678)
    assert line.written[0] == yei.encode_command(0x56) and line.written[-1] == yei.encode_command(0x55, header=True)
    assert 0.1 <= line.t < 0.2  # the flush, then thirteen round trips of a few ms
    assert ident.overridden() == []  # its settings were gspd's already: nothing to say
    assert 0x7B not in line.answer.commands  # a Kalman filter is not restarted (a restarted one must settle)


def test_the_ahrs_start_up_session_sets_the_frame_it_reads_the_sensor_in_and_says_what_it_replaced():
    """A sensor a lab set up with the vendor's suite keeps what was committed: another Euler order,
    negated or swapped axes, an offset orientation. Read as gspd reads it, the double loops swung by
    36-44 deg RMS (one axis negated, the compare scenario), and one left in IMU mode (no orientation
    filter) by 12-27 deg; the session sets gspd's and reads them back."""
    device = yei_device(committed={"euler_order": 3, "axis_directions": 0x20, "offset": (0.0, 0.0, 0.3827, 0.9239), "filter_mode": 0,
                                   "gyro_range": 0})
    session, ident = ahrs_startup(5000, tare=True, slots=SLOTS)
    assert drive(session, FakeLine(device)).state == "done", session.error
    assert device.settings == {"euler_order": 5, "axis_directions": 0, "offset": (0.0, 0.0, 0.0, 1.0), "filter_mode": 1, "compass": 1,
                               "gyro_range": 2}
    assert device.commands.index(0x7B) < device.commands.index(0x60)  # the filter restarts before the tare
    said = ident.overridden()
    assert len(said) == 5 and "Euler decomposition ZYX (command 16 code 3) -> YXZ" in said[0]
    assert "axis directions 0x20" in said[1] and "filter mode IMU (no orientation) (command 123 code 0) -> Kalman (1)" in said[2]
    assert said[3] == "gyro range ±250 °/s (command 125 code 0) -> ±2000 °/s (2)"  # it clips a servo's slew
    assert "0.383" in said[4]


@pytest.mark.parametrize("committed,compass", [(1, False), (0, True)])
def test_the_ahrs_start_up_sets_where_the_heading_comes_from_before_the_tare_and_says_what_it_replaced(committed, compass):
    """ahrs.compass: command 109 goes out before the tare (the filter's heading source changes what
    it takes for level's yaw) and command 142 reads it back; a committed setting it replaced is said."""
    device = yei_device(committed={"compass": committed})
    session, ident = ahrs_startup(5000, tare=True, slots=SLOTS, compass=compass)
    assert drive(session, FakeLine(device)).state == "done", session.error
    assert device.settings["compass"] == int(compass)
    assert device.commands.index(0x6D) < device.commands.index(0x60) < len(device.commands) - device.commands[::-1].index(0x8E)
    was, now = ("on", "off") if committed else ("off", "on")
    assert ident.overridden() == [f"compass {was} (command 109) -> {now} (ahrs.compass)"]


@pytest.mark.parametrize("setting,why", [
    ("compass", "the compass on (ahrs.compass) did not take (reads back 0"),
    ("euler_order", "the Euler decomposition order YXZ did not take (reads back 3"),
    ("axis_directions", "the natural axis directions did not take (reads back 32"),
    ("offset", "the offset orientation reset did not take"),
    ("filter_mode", "the Kalman filter mode did not take (reads back 0"),
    ("gyro_range", "the gyro range ±2000 °/s did not take (reads back 1"),
])
def test_an_ahrs_that_will_not_take_gspds_frame_fails_the_start_up_naming_it(setting, why):
    device = yei_device(committed={"euler_order": 3, "axis_directions": 0x20, "offset": (0.0, 0.0, 0.3827, 0.9239),
                                   "filter_mode": 0, "compass": 0, "gyro_range": 1}, refuses=(setting,))
    session, _ = ahrs_startup(5000, tare=False, slots=SLOTS)
    assert drive(session, FakeLine(device)).state == "failed" and why in session.error, session.error


@pytest.mark.parametrize("device,why", [
    (yei_device(header_reads_back=0), "did not take"),
    (lambda data: b"", "no reply to firmware version (0xDF) within 0.5 s"),
])
def test_the_ahrs_start_up_session_fails_naming_the_step(device, why):
    session, _ = ahrs_startup(5000, tare=False, slots=SLOTS)
    assert drive(session, FakeLine(device)).state == "failed" and why in session.error


def ssc_device(version=b"SSC32-V2.50USB", registers=True):
    """An SSC-32 that answers VER (its own line parser: ESC and CR as the firmware takes them) and,
    with `registers`, a register read with 0 (a factory SSC-32U's start-up registers)."""
    parser = ssc32.DeviceParser()
    replies = {ssc32.QueryVersion: version + b"\r", ssc32.ReadRegister: b"0\r" if registers else b""}

    def answer(data: bytes) -> bytes:
        parser.receive_data(data)
        return b"".join(replies.get(type(ev), b"") for ev in parser.events())
    return answer


def test_the_ssc32_session_needs_a_ver_line_of_text():
    session, ident = ssc32_startup()
    line = FakeLine(ssc_device())
    assert drive(session, line).state == "done" and ident.version == "SSC32-V2.50USB"
    # ESC first: a line a killed daemon (or another device's start-up) left half sent is discarded
    assert line.written == [ssc32.encode_cancel() + ssc32.encode_version()]
    half = FakeLine(ssc_device())
    half.write(b"#0P15")
    assert drive(ssc32_startup()[0], half).state == "done"
    session, _ = ssc32_startup()
    assert drive(session, FakeLine(lambda d: b"")).state == "failed" and "VER" in session.error
    # a YEI streaming binary frames has CR bytes in them: a "line", not an SSC-32's version
    session, ident = ssc32_startup()
    assert drive(session, FakeLine(lambda d: bytes([0x3A, 0x40, 0xB3, 0x3E, 0x0D]))).state == "failed"
    assert "is not an SSC-32's version text (5 bytes: 3a 40 b3 3e 0d)" in session.error and ident.version == ""
    # ... and now and then the bytes before such a CR are printable: no firmware number, no version
    for line in (b":\r", b"\x1b:>\r", b"SSC32\r"):
        session, ident = ssc32_startup()
        assert drive(session, FakeLine(lambda d, line=line: line)).state == "failed" and ident.version == "", line
        assert "is not an SSC-32's version text" in session.error
    for known in (b"SSC32-V2.50USB", b"SSC32-v2.01XE", b"SSC32-1.06XE", b"SSC32-2.01GP", b"2.07Alfa1A-EGP"):
        session, ident = ssc32_startup()  # every VER reply docs/protocols.md lists
        assert drive(session, FakeLine(lambda d, known=known: known + b"\r")).state == "done" and ident.version == known.decode()


def virtual_ssc(**servo):
    """The virtual SSC-32 (sim.devices) as a FakeLine answer; `servo`: scenario [servo] keys."""
    from sim.devices import VirtualSSC32

    board = VirtualSSC32(load_scenario().with_overrides(servo=servo)["servo"])

    def answer(data: bytes) -> bytes:
        board.receive(data, 0.0)
        out, board.out = b"".join(b for _, b in sorted(board.out, key=lambda x: x[0])), []
        return out
    answer.board = board
    return answer


NAMES = {0: "servos.pitch", 1: "servos.yaw", 2: "servos.roll"}


def test_an_ssc32u_whose_start_up_pulse_offsets_move_the_pulses_is_refused_naming_them():
    """R0 bit 2 makes an SSC-32U add R32 + ch to every pulse it outputs (User Guide p.37): a roll
    servo sent gspd's 2100 µs limit would get 2150. The hand-shake reads them and refuses, naming each
    channel, its offset and the fix; it writes nothing (the registers are the lab's)."""
    dev = virtual_ssc(committed_registers="R0=4,R34=50,R32=-20,R40=30")
    dev(ssc32.encode_pulses({2: 2100}))
    dev.board.tick(0.02)
    assert dev.board.pulses()[2] == 2150  # the hazard: the board's output is not what was sent
    session, ident = ssc32_startup(channels=NAMES)
    line = FakeLine(dev)
    assert drive(session, line).state == "failed"
    assert ident.enable == 4 and ident.offsets_us == {0: -20, 1: 0, 2: 50}  # channel 8's (R40) is no servo of ours
    assert ("start-up pulse offsets (R0 = 4, bit 2): servos.pitch (channel 0, R32) -20 µs, servos.roll (channel 2, R34) "
            "+50 µs" in session.error and "clear them (R32=0 and R34=0, or R0 without bit 2" in session.error), session.error
    assert not any(b"=" in w for w in line.written)  # read, never written
    assert not any(w in session.error for w in ("no reply to", "is not an SSC-32's"))  # no probe for another device


@pytest.mark.parametrize("registers,reads", [
    ("", [b"R0\r"]),  # factory: R0 = 0, nothing enabled
    ("R0=4", [b"R0\r", b"R32\r", b"R33\r", b"R34\r"]),  # enabled, every offset 0
    ("R0=32772,R34=50", [b"R0\r"]),  # bit 15: every start-up setting disabled
])
def test_an_ssc32u_whose_offsets_leave_the_pulses_alone_is_driven(registers, reads):
    session, ident = ssc32_startup(channels=NAMES)
    line = FakeLine(virtual_ssc(committed_registers=registers))
    assert drive(session, line).state == "done", session.error
    assert line.written[1:] == reads and ident.notes == []


def test_an_ssc32_without_registers_is_not_asked_and_one_that_does_not_answer_is_said():
    """The original SSC-32 (VER without USB) has no registers: nothing is asked. An SSC-32U that does
    not answer R0 is driven, and the link's journal says what is not known."""
    session, ident = ssc32_startup(channels=NAMES)
    line = FakeLine(ssc_device(b"SSC32-v2.01XE"))
    assert drive(session, line).state == "done" and len(line.written) == 1 and ident.enable is None
    said = []
    link = run_link(ServoLink(LinePort("/dev/ttyUSB1", ssc_device(registers=False)), [0, 1, 2], said.append), 2.0)
    assert link.ready and link.version == "SSC32-V2.50USB"
    assert said == ["gspd: servo: /dev/ttyUSB1: no reply to R0 (the start-up enable register): its start-up pulse "
                    "offset is not known (SSC-32U V2 firmware answers it: an older one may not)"], said
    # an offset read that goes unanswered does not hide the ones that did answer
    regs = {b"R0\r": b"4\r", b"R32\r": b"-20\r", b"R33\r": b"0\r"}
    session, ident = ssc32_startup(channels=NAMES)
    half = FakeLine(lambda d: b"SSC32-V2.50USB\r" if d.endswith(b"VER\r") else regs.get(d, b""))
    assert drive(session, half).state == "failed" and "servos.pitch (channel 0, R32) -20 µs" in session.error
    assert ident.notes == ["no reply to R34 (servos.roll's start-up pulse offset): that start-up pulse offset is not known "
                           "(SSC-32U V2 firmware answers it: an older one may not)"]
    bad = FakeLine(lambda d: b"SSC32-V2.50USB\r" if d.endswith(b"VER\r") else b"?\r")
    session, _ = ssc32_startup(channels=NAMES)
    assert drive(session, bad).state == "failed" and "the reply to R0 (the start-up enable register) is not a number" in session.error


def test_what_an_ssc32u_does_at_power_on_before_gspd_drives_it_is_said():
    said = []
    link = run_link(ServoLink(LinePort("/dev/ttyUSB1", virtual_ssc(committed_registers="R0=13")), [0, 1, 2], said.append), 2.0)
    assert link.ready and said == [
        "gspd: servo: /dev/ttyUSB1: the SSC-32U runs its start-up string (bit 0) and outputs its stored initial pulse "
        "widths (bit 3) at power-on (R0 = 13): after a reset (a brown-out under the servos' load) the servos go there "
        "until gspd's next string"], said  # 13 = bits 0, 2, 3: the offsets on, all of them 0


def test_a_link_on_a_board_with_offsets_stays_down_and_says_so_once():
    said = []
    link = ServoLink(LinePort("/dev/ttyUSB1", virtual_ssc(committed_registers="R0=4,R33=-7")), [0, 1, 2], said.append)
    run_link(link, 12.0)
    assert not link.ready and "servos.yaw (channel 1, R33) -7 µs" in link.problem
    assert len([s for s in said if "R33" in s]) == 1, said


def test_committed_registers_in_a_scenario_are_checked():
    from gspd.tomlschema import ConfigError
    from sim.scenario import scenario_from_dict

    with pytest.raises(ConfigError, match="servo.committed_registers.*'R34:50' is not a register write"):
        scenario_from_dict({"servo": {"committed_registers": "R0=4,R34:50"}})


def test_the_ahrs_probe_knows_a_yei_by_its_firmware_date():
    session, ident = ahrs_probe()
    assert drive(session, FakeLine(yei_device())).state == "done" and ident.firmware == "21Aug2014A00"
    session, ident = ahrs_probe()
    assert drive(session, FakeLine(yei_device(firmware=b"SSC32-V2.50U"))).state == "failed"
    assert "not a YEI firmware string" in session.error and ident.firmware == ""
    assert drive(ahrs_probe()[0], FakeLine(ssc_device())).state == "failed"


class LinePort:
    """A Port on a FakeLine's clock (opens at once; `lose` closes it)."""

    def __init__(self, path, answer):
        self.path, self.baud, self.answer = path, 115200, answer
        self.line, self.opens, self.failed_opens, self.last_error = None, 0, 0, ""

    @property
    def is_open(self):
        return self.line is not None

    def try_open(self, now):
        if self.line is None:
            self.line, self.opens, self.rate = FakeLine(self.answer), self.opens + 1, self.baud
            self.line.t = now
        return True

    def set_line_rate(self, baud):
        self.rate = baud

    def write(self, data):
        return self.line.write(data)

    def read(self, readable=False):
        return self.line.read()

    def lose(self, now):
        self.line = None


def run_link(link, seconds):
    now = 0.0
    while now < seconds and not link.ready:
        if link.port.line is not None:
            link.port.line.t = now
        link.poll(now)
        now += 0.001
    return link


def test_an_ssc32_at_another_rate_is_found_at_it_and_named():
    """An SSC-32 that answers only at 38400 (its rate; the config's servo.baud is 115200): the link
    asks VER at the board's other rates, the likeliest first, and names the one that answers; the
    next attempt opens at the config's rate again. One that answers at none keeps the question."""
    ssc = ssc_device()
    port = LinePort("/dev/gspd-ssc32", lambda d: ssc(d) if port.rate == 38400 else b"")
    lines = []
    link = ServoLink(port, [0, 1, 2], lines.append)
    run_link(link, 4.0)
    assert not link.ready
    assert ("it answers VER at 38400 baud ('SSC32-V2.50USB'): the SSC-32 is set to 38400 and servo.baud to 115200: "
            "set the board to 115200") in lines[0], lines
    mute = ServoLink(LinePort("/dev/gspd-ssc32", lambda d: b""), [0, 1, 2], lines.append)
    run_link(mute, 4.0)
    assert mute.last_failure.endswith("it does not answer as a YEI 3-Space either, nor as an SSC-32 at another baud)")


def test_a_port_that_cannot_be_opened_is_said_once_then_counted_then_its_opening():
    class Unplugged(LinePort):
        def try_open(self, now):
            if now < 12.0:
                self.failed_opens, self.last_error = self.failed_opens + 1, "[Errno 2] No such file or directory"
                return False
            self.last_error = ""
            return super().try_open(now)

    lines = []
    link = ServoLink(Unplugged("/dev/gspd-ssc32", ssc_device()), [0, 1, 2], lines.append)
    link.port.retry_in = 0.2
    assert run_link(link, 13.0).ready
    assert lines[0].startswith("gspd: servo: cannot open /dev/gspd-ssc32: [Errno 2] No such file or directory; retrying")
    counts = [ln for ln in lines if "still cannot be opened" in ln]
    assert len(counts) == 2 and all(ln.endswith("more attempt(s) failed") for ln in counts), lines
    assert lines[-1].startswith("gspd: servo: /dev/gspd-ssc32 opened after ") and len(lines) == 4, lines


@pytest.mark.parametrize("which", ["ahrs", "servo"])
def test_ports_swapped_are_named_as_swapped_and_said_calmly(which):
    """ahrs.port and servo.port given the other device's path (two USB serial adapters plugged in the
    other order): each link's hand-shake fails, the port is asked whether the other device is on it,
    and the journal names the swap with both keys, once; the same failure again is a count every
    5 s. A port that answers as neither keeps the question about the port and the baud."""
    lines = []
    if which == "ahrs":
        link = AhrsLink(LinePort("/dev/ttyUSB0", ssc_device()), 5000, False, lines.append, sibling=("servo.port", "/dev/ttyUSB1"))
        found = "it answers as an SSC-32 does (VER: 'SSC32-V2.50USB'): ahrs.port and servo.port look swapped (servo.port = /dev/ttyUSB1)"
    else:
        link = ServoLink(LinePort("/dev/ttyUSB0", yei_device()), [0, 1, 2], lines.append, sibling=("ahrs.port", "/dev/ttyUSB1"))
        found = "it answers as a YEI 3-Space does (firmware '21Aug2014A00'): servo.port and ahrs.port look swapped (ahrs.port = /dev/ttyUSB1)"
    run_link(link, 12.0)
    assert not link.ready and link.handshake_failures >= 8
    assert lines[0].startswith(f"gspd: {which} hand-shake failed: /dev/ttyUSB0: no reply to") and found in lines[0], lines[0]
    assert found in link.problem and link.last_failure in lines[0]
    repeats = lines[1:]
    assert 1 <= len(repeats) <= 2 and all("still fails the same way on /dev/ttyUSB0" in r for r in repeats), lines
    silent = AhrsLink(LinePort("/dev/ttyUSB0", lambda d: b""), 5000, False, lines.append, sibling=("servo.port", "/dev/ttyUSB1"))
    run_link(silent, 2.0)
    assert "(is this the ahrs's port, at ahrs.baud = 115200? it does not answer as an SSC-32 either)" in silent.last_failure
    # the right device on the port: up, and nothing is left to say
    good = ServoLink(LinePort("/dev/ttyUSB1", ssc_device()), [0, 1, 2], lines.append, sibling=("ahrs.port", "/dev/ttyUSB0"))
    assert run_link(good, 1.0).ready and good.problem is None and good.version == "SSC32-V2.50USB"


def test_a_swap_whose_symptom_varies_is_still_said_once():
    """The YEI streaming from a session before, on the servo's port: whether VER meets one of its
    binary frames' CR bytes (a "reply" that is no version text, its bytes each time others) or a
    quiet moment (no reply) is chance. The reason is the swap the probe finds, said once, then
    counted: seen in the HIL test as a second journal line a second under load."""
    yei = yei_device()
    frame = iter(range(10**6))

    def answer(data):
        if b"VER" in data and port.opens % 2:  # every other attempt: a frame's tail for a reply
            return bytes([0x3A, next(frame) % 256, 0xB3, 0x3E, 0x0D])
        return yei(data)

    class Seen(ServoLink):
        def _fail(self, now, why, same=None):
            whys.append(why)
            super()._fail(now, why, same)

    lines, whys = [], []
    port = LinePort("/dev/ttyUSB0", answer)
    link = Seen(port, [0, 1, 2], lines.append, sibling=("ahrs.port", "/dev/ttyUSB1"))
    run_link(link, 12.0)
    assert len(whys) >= 8 and len(set(whys)) >= 5  # no reply, and a different "reply" each other time
    assert any("no reply to VER" in w for w in whys) and any("is not an SSC-32's version text" in w for w in whys)
    said = [ln for ln in lines if "hand-shake failed" in ln]
    assert len(said) == 1 and "servo.port and ahrs.port look swapped" in said[0], lines
    assert 1 <= len(lines) - 1 <= 2 and all("still fails the same way on /dev/ttyUSB0" in r for r in lines[1:]), lines
    assert "look swapped" in link.problem


def test_the_virtual_ahrs_reports_identity_strings_the_vendor_api_accepts():
    a = load_scenario(None)["ahrs"]
    assert identity_problems(a["firmware"], a["hardware"]) == []
    assert identity_problems("08Jan2013K25", a["hardware"])  # older than 08Aug2013: refused by the vendor API
    assert identity_problems(a["firmware"], "TSS-WL".ljust(24) + "v2.0.0  ")  # not a USB type


class ShortPort:
    """A port whose output buffer takes `room[i]` bytes of the i-th write."""

    def __init__(self, room):
        self.room, self.out = list(room), []
        self.path = "fake"

    def write(self, data: bytes) -> int:
        n = min(len(data), self.room.pop(0) if self.room else len(data))
        self.out.append(data[:n])
        return n


def test_a_short_servo_write_is_resynchronized_with_esc_and_counted():
    port = ShortPort([5, 0, 1000])
    link = ServoLink(port, [0, 1, 2], log=lambda s: None)
    assert link.send([1500, 1500, 1500])  # a fragment of 5 bytes is on the line
    assert not link.send([1510, 1500, 1500])  # the buffer took nothing: dropped, the fragment still there
    assert link.send([1520, 1500, 1500])
    assert port.out[2].startswith(ssc32.encode_cancel()) and port.out[2].endswith(b"\r")
    assert (link.partial, link.dropped, link.resyncs) == (1, 1, 2)
    dev = ssc32.DeviceParser()  # what the SSC-32 makes of the line: the fragment discarded, the last move whole
    dev.receive_data(b"".join(port.out))
    moves = dev.events()
    assert dev.stats.cancelled == 1 and len(moves) == 1
    assert [m.pulse_us for m in moves[0].moves] == [1520, 1500, 1500]


def test_degraded_is_left_only_by_a_restart():
    sup = Supervisor(SAFE)
    sup.step(0.0, 0, True)
    (fault, trans) = sup.degrade("pitch oscillating")
    assert fault.fields["new"] == ["degraded"] and trans.fields == {"from": "RUNNING", "to": "DEGRADED", "reason": "pitch oscillating"}
    assert sup.output(0.01) == "control" and sup.degrade("again") == []
    assert [e.kind for e in sup.step(0.02, STALE, False)] == ["fault", "transition"] and sup.mode == "SAFE"
    sup.step(0.03, 0, True)
    events = sup.step(0.6, 0, True)  # recover_s later: back to DEGRADED, not RUNNING
    assert sup.mode == "DEGRADED" and events[0].fields["cleared"] == ["ahrs_stale"]
    assert fault_names(sup.faults) == ["degraded"]  # the flag stays while degraded


def test_reset_leaves_safe_and_the_degraded_latch_once_no_fault_is_active():
    """An operator's reset in SAFE: refused while a fault is active; once none is, RUNNING, the loop
    guard's latch from before the fault cleared too (the reset is the action DEGRADED waits for)."""
    sup = Supervisor(SAFE)
    sup.step(0.0, 0, True)
    sup.degrade("pitch oscillating")
    sup.step(0.02, STALE, False)
    assert sup.mode == "SAFE" and sup.reset() == [] and sup.mode == "SAFE"  # the AHRS still stale
    sup.step(0.03, 0, True)
    events = sup.reset()
    assert sup.mode == "RUNNING" and sup.faults == 0 and not sup.degraded
    assert events[0].kind == "recovered" and set(events[0].fields["cleared"]) == {"ahrs_stale", "degraded"}


def test_servo_unresponsive_back_to_back_waits_twice_as_long_each_time():
    """The servos' supply off: each SAFE spell (the safe pose held) waits twice the last before the
    loop tries again, up to BACKOFF_MAX_S, so the servos are at the safe pose, not at a travel stop,
    when the supply comes back; BACKOFF_CLEAR_S in control without it, and the next waits recover_s."""
    from gspd.daemon.supervisor import BACKOFF_CLEAR_S, BACKOFF_MAX_S

    UNRESP = FAULTS["servo_unresponsive"]
    sup = Supervisor(SAFE)
    sup.step(0.0, 0, True)
    t, waits = 1.0, []
    for _ in range(8):
        assert sup.mode == "RUNNING"
        sup.step(t, UNRESP, True)
        assert sup.mode == "SAFE"
        start = t + 0.001
        t = start
        while sup.mode == "SAFE":
            sup.step(t, 0, True)
            t = round(t + 0.001, 6)
        waits.append(round(t - 0.001 - start, 2))
        t += 0.5  # half a second in control, then the servos are found unresponsive again
    r = SAFE["recover_s"]
    assert waits[:4] == [r, 2 * r, 4 * r, 8 * r] and waits[-1] == BACKOFF_MAX_S, waits
    sup.step(t, 0, True)
    sup.step(t + BACKOFF_CLEAR_S, 0, True)  # in control long enough: the supply is back
    sup.step(t + BACKOFF_CLEAR_S + 0.001, UNRESP, True)
    assert sup.recover_wait() == r
    ev = None
    t = t + BACKOFF_CLEAR_S + 0.002
    while sup.mode == "SAFE":
        ev = sup.step(t, 0, True) or ev
        t = round(t + 0.001, 6)
    assert ev[0].kind == "recovered" and ev[0].fields["waited_s"] == pytest.approx(r, abs=0.002)
    sup.step(t, STALE, False)  # another fault is not backed off
    assert sup.recover_wait() == r


def test_unheld_counts_a_base_beyond_the_reach_not_a_target_an_operator_put_beyond_it():
    """What safe.unheld_s times, per tick: the controller's error, and on a locked axis whose base is
    itself beyond the servo's reach what the reach took from the target (a reversed servo's run-off
    estimate: a base 108° off, level held at the edge, no error against the reference). A target out
    of reach of a base within it (pitch -50° on a base pitched 20°) is held at the edge, not timed."""
    import math
    from types import SimpleNamespace

    import numpy as np

    from gspd.control.reference import LOCK, Limits, ReferenceGenerator
    from gspd.daemon.core import Daemon

    reach = math.radians(54.0)
    d = Daemon.__new__(Daemon)  # only what the rule reads
    d.reference = ReferenceGenerator(Limits(travel=(reach,) * 3, vmax=1.0, amax=5.0, rate_timeout_s=1.0, reach=(reach,) * 3))
    d.pipeline = SimpleNamespace(error=np.zeros(3))
    d._max_error, d._unheld_far, d._unheld_since, d._unheld_said, d.t = math.radians(10.0), np.zeros(3), None, False, 0.0

    def far_after(base_deg, target_deg=(0.0, 0.0, 0.0)):
        for i, a in enumerate(target_deg):
            d.reference.set_axis(i, LOCK, math.radians(a))
        d._unheld_since = None
        d.reference.update(0.0, np.radians(base_deg))
        d.t = 0.0
        d._watch_unheld()
        return None if d._unheld_since is None else round(math.degrees(d._unheld_off), 1)

    assert far_after([0.0, 0.0, -108.0]) == 54.0  # the reversed roll servo's estimate: timed
    assert far_after([20.0, 0.0, 0.0], [-50.0, 0.0, 0.0]) is None  # the operator's target beyond the reach
    assert far_after([0.0, 0.0, 60.0]) is None  # a base 6° beyond the reach: within guard.max_error_deg
    d.pipeline.error[1] = math.radians(-12.0)
    assert far_after([0.0, 0.0, 0.0]) == 12.0  # the controller's own error, whatever the base
