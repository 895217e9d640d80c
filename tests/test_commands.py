"""The command channel's protocol (gspd.commands), its room in the daemon, and the config's security
rules: every bad input gets a clear denial, a flood is refused at the rate limiter."""

import json
import math
import threading

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from gspd.commands import MAX_PAYLOAD, SCHEMAS, Command, RateLimiter, Reply, parse
from gspd.config import config_from_dict
from gspd.daemon.commands import CommandServer
from gspd.telemetry import is_loopback
from gspd.tomlschema import ConfigError


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(sorted(SCHEMAS) + ["nope", ""]), st.binary(max_size=300))
def test_garbage_never_raises(verb, payload):
    r = parse(verb, payload)
    assert isinstance(r, (Command, Reply))
    if isinstance(r, Reply):
        assert r.result in ("denied", "unsupported") and r.reason


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(st.sampled_from(["pitch", "yaw", "roll", "pitch_lock", "yaw_frame", "x"]),
                       st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.booleans(), st.text(max_size=5)),
                       max_size=4))
def test_attitude_commands_are_finite_and_in_range_or_denied(body):
    r = parse("attitude", json.dumps(body).encode())
    if isinstance(r, Command):
        for a in r.args["angles"].values():
            assert math.isfinite(a) and abs(a) <= math.pi + 1e-12
    else:
        assert r.result == "denied"


@pytest.mark.parametrize("verb, payload, why", [
    ("attitude", b"{pitch: 3", "malformed JSON"),
    ("attitude", b'{"pitch": NaN}', "not a number"),
    ("attitude", b'{"pitch": Infinity}', "not a number"),
    ("attitude", b'{"pitch": 500}', "[-180, 180]"),
    ("attitude", b'{"pitch": "down"}', "finite number"),
    ("attitude", b'{"pich": 3}', "unknown field 'pich'"),
    ("attitude", b"[1, 2]", "JSON object"),
    ("attitude", b'{"quaternion": [1, 0, 0]}', "array of 4"),
    ("attitude", b'{"quaternion": [2, 0, 0, 0]}', "unit quaternion"),
    ("follow", b'{"deadband_deg": 5}', "missing field 'axis'"),
    ("follow", b'{"axis": "tilt"}', "one of pitch, yaw, roll"),
    ("follow", b'{"axis": "yaw", "lpf_hz": 0}', "[0.05, 20]"),
    ("configuration", b'{"name": "lqr"}', "one of"),
    ("attitude", b"{" + b" " * (MAX_PAYLOAD + 1) + b"}", "more than 4096"),
    ("attitude", b"{" + b'"a":' * 5000 + b"}", "more than 4096"),
])
def test_bad_commands_get_a_clear_denial(verb, payload, why):
    r = parse(verb, payload)
    assert isinstance(r, Reply) and r.result == "denied" and why in r.reason


def test_unknown_verb_is_unsupported_and_a_megabyte_is_refused_unread():
    assert parse("launch", b"{}").result == "unsupported"
    r = parse("attitude", b"x" * 1_000_000)
    assert r.result == "denied" and "1000000 bytes" in r.reason


def test_attitude_semantics_quaternion_and_frames():
    c = parse("attitude", b'{"pitch": -20, "yaw": 30, "yaw_frame": "earth"}')
    assert c.args["angles"] == {"pitch": math.radians(-20), "yaw": math.radians(30)}
    assert c.args["lock"] == {"pitch": True, "roll": True, "yaw": True}
    q = parse("attitude", json.dumps({"quaternion": [math.cos(math.radians(10)), math.sin(math.radians(10)), 0, 0]}).encode())
    assert q.args["angles"]["pitch"] == pytest.approx(math.radians(20))  # about x: the AHRS's pitch axis
    assert parse("attitude", b'{"pitch": 1, "quaternion": [1, 0, 0, 0]}').result == "denied"


def test_rate_limiter_is_a_token_bucket():
    rl = RateLimiter(20.0, 20)
    accepted = sum(rl.allow(k / 1000) for k in range(1000))  # a 1 kHz flood for 1 s
    assert accepted == pytest.approx(20 + 20, abs=2)


def test_a_flood_is_refused_before_the_loop_and_the_loop_answers_the_rest():
    c = config_from_dict({})["commands"]
    clock = [0.0]
    srv = CommandServer({**c, "reply_timeout_s": 1.0}, clock=lambda: clock[0])
    stop = threading.Event()

    def loop():  # the control thread: takes at most PER_TICK a tick
        while not stop.is_set():
            for p in srv.take():
                p.finish(Reply(p.command.verb, "accepted"))
            stop.wait(0.005)

    th = threading.Thread(target=loop)
    th.start()
    results = []
    for k in range(1000):
        clock[0] = k / 1000
        results.append(srv.handle("neutral", b"{}").result)
    stop.set()
    th.join()
    assert results.count("accepted") == pytest.approx(40, abs=2) and results.count("denied") == 1000 - results.count("accepted")


def test_a_command_the_loop_never_takes_fails_in_bounded_time():
    srv = CommandServer({**config_from_dict({})["commands"], "reply_timeout_s": 0.05})
    r = srv.handle("neutral", b"{}")
    assert r.result == "failed" and "0.05 s" in r.reason


@pytest.mark.parametrize("ep, local", [("tcp/127.0.0.1:7447", True), ("tcp/localhost:1", True), ("tcp/[::1]:7447", True),
                                       ("unixsock-stream/tmp/z.sock", True), ("tcp/0.0.0.0:7447", False),
                                       ("tcp/192.168.1.5:7447", False), ("udp/10.0.0.1:7447", False)])
def test_loopback_endpoints(ep, local):
    assert is_loopback(ep) is local


def test_commands_on_a_network_endpoint_need_authentication(tmp_path):
    with pytest.raises(ConfigError) as e:
        config_from_dict({"commands": {"enabled": True}, "telemetry": {"listen": "tcp/0.0.0.0:7447"}})
    assert e.value.key == "commands.credentials_file"
    with pytest.raises(ConfigError) as e:
        config_from_dict({"commands": {"enabled": True}, "telemetry": {"multicast_scouting": True}})
    assert e.value.key == "commands.credentials_file"
    with pytest.raises(ConfigError) as e:
        config_from_dict({"commands": {"enabled": True}, "telemetry": {"mode": "off"}})
    assert e.value.key == "commands.enabled"
    creds = tmp_path / "creds.txt"
    creds.write_text("gspd:a\noperator:b\n")
    base = {"telemetry": {"listen": "tcp/0.0.0.0:7447"}}
    for commands, key in ((dict(users=["operator"], user="nobody"), "commands.user"), (dict(users=[]), "commands.users"),
                          (dict(users=["eve"]), "commands.users")):
        with pytest.raises(ConfigError) as e:
            config_from_dict({**base, "commands": {"enabled": True, "credentials_file": str(creds), **commands}})
        assert e.value.key == key
    cfg = config_from_dict({**base, "commands": {"enabled": True, "credentials_file": str(creds), "users": ["operator"]}})
    assert cfg["commands"]["users"] == ["operator"]
    assert config_from_dict({"commands": {"enabled": True}})["commands"]["enabled"]  # loopback: no auth needed


def test_tls_needs_its_three_files_and_a_tls_endpoint(tmp_path):
    """telemetry.tls_*: a tls/ endpoint without the files, the files without a tls/ endpoint, and a
    file that is not PEM each name their key; with all three, the session config carries mTLS."""
    from gspd.config import tls_files
    from gspd.telemetry import zenoh_config

    pem = "-----BEGIN CERTIFICATE-----\nMII=\n-----END CERTIFICATE-----\n"
    for name in ("ca.pem", "me.pem", "me.key"):
        (tmp_path / name).write_text(pem)
    (tmp_path / "junk.pem").write_text("not a certificate")
    files = {"tls_ca_file": str(tmp_path / "ca.pem"), "tls_cert_file": str(tmp_path / "me.pem"), "tls_key_file": str(tmp_path / "me.key")}
    tls_ep = {"listen": "tls/localhost:7447"}
    for tel, key in (({**tls_ep}, "telemetry.tls_ca_file"), ({**tls_ep, **files, "tls_key_file": ""}, "telemetry.tls_key_file"),
                     ({**files}, "telemetry.tls_ca_file"), ({**tls_ep, **files, "tls_cert_file": str(tmp_path / "junk.pem")}, "telemetry.tls_cert_file"),
                     ({**tls_ep, **files, "tls_ca_file": str(tmp_path / "none.pem")}, "telemetry.tls_ca_file")):
        with pytest.raises(ConfigError) as e:
            config_from_dict({"telemetry": tel})
        assert e.value.key == key, (tel, e.value)
    cfg = config_from_dict({"telemetry": {**tls_ep, **files}})
    tls = tls_files(cfg.raw, cfg.source)
    assert tls == {"ca": str(tmp_path / "ca.pem"), "cert": str(tmp_path / "me.pem"), "key": str(tmp_path / "me.key")}
    conf = zenoh_config(cfg["telemetry"], None, tls)
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(conf.get_json("transport/link/tls/listen_certificate")) == tls["cert"]
    assert tls_files(config_from_dict({}).raw, "<defaults>") is None


def test_follow_carries_its_filter_corner_or_leaves_it_to_the_config():
    assert parse("follow", b'{"axis": "yaw", "lpf_hz": 0.5}').args["lpf_hz"] == 0.5
    assert parse("follow", b'{"axis": "yaw"}').args["lpf_hz"] is None  # commands.follow_lpf_hz


# Lines as eclipse-zenoh 1.10 writes them (colours and all) when the daemon turns its log on
# (gspd.daemon.zenohlog.FILTER): a reader's denied query, the permissions zenoh lists when that
# reader's peer declares a key (applied to no message), usrpwd's three refusals, TLS's two.
ZLOG = "\x1b[2m2026-12-22T00:53:03.709726Z\x1b[0m \x1b[35mTRACE\x1b[0m  rx-1 ThreadId(09) \x1b[2m{t}\x1b[0m\x1b[2m:\x1b[0m {m}\n"
ACL_T, AUTH_T = "zenoh::net::routing::interceptor::access_control", "zenoh_transport::unicast::establishment::accept"
WHO = "e383bcddc1e15204a1bc715dbf2d577c on Interface(lo)+Username(viewer)+Transport(Tcp)+e383bcddc1e15204a1bc715dbf2d577c"


def test_zenohs_log_lines_become_refusals_and_its_chatter_is_dropped():
    from gspd.daemon.zenohlog import ZenohLog

    log = ZenohLog()
    feed = lambda t, m: log.feed(ZLOG.format(t=t, m=m))  # noqa: E731
    assert feed(ACL_T, "ACL (ingress): caching permissions for `gspd/lab/cmd` ...") is None
    assert feed(ACL_T, f"{WHO} is unauthorized to Query (ingress) on gspd/lab/cmd") is None  # listed, not applied
    assert feed(ACL_T, f"{WHO} is authorized to Put (ingress) on gspd/lab/cmd") is None
    assert feed(ACL_T, f"{WHO} is unauthorized to Query (ingress) on gspd/lab/cmd/attitude") == {
        "by": "access control", "reason": "not allowed to query (ingress)", "user": "viewer",
        "key": "gspd/lab/cmd/attitude", "interface": "lo"}
    src = " at /root/.cargo/git/checkouts/zenoh/io/zenoh-transport/src/unicast/establishment/ext/auth/usrpwd.rs:380."
    for words, reason in (("Recv InitSyn. Expected extension.", "no credentials"), ("Recv OpenSyn. Invalid user.", "unknown user"),
                          ("Recv OpenSyn. Invalid password.", "wrong password")):
        assert feed(AUTH_T, f"UsrPwd extension - {words}{src}") == {
            "by": "authentication", "reason": reason, "user": None, "key": None, "interface": None}
    assert feed(AUTH_T, "New transport link accepted from a to b: TransportLinkUnicast { … }") is None
    tls = "zenoh_link_tls::unicast"
    hint = ". Hint: increase the system open file limit."
    assert feed(tls, f"invalid peer certificate: UnknownIssuer{hint}") == {
        "by": "tls", "reason": "a certificate the lab's CA did not sign (UnknownIssuer)", "user": None, "key": None, "interface": None}
    assert feed(tls, f"received fatal alert: UnknownCA{hint}")["reason"] == "the peer does not trust this daemon's certificate (UnknownCA)"
    assert feed(tls, "Accepted TLS connection on 127.0.0.1:7447: 127.0.0.1:45668. Common Name: operator.").endswith("Common Name: operator.")
    assert feed("zenoh::net::runtime", "some other target's line") == "2026-12-22T00:53:03.709726Z TRACE  rx-1 ThreadId(09) zenoh::net::runtime: some other target's line"
    assert log.feed("not zenoh's format\n") == "not zenoh's format"
    assert log.feed("\n") is None


def test_refusals_are_summed_a_second_at_a_time():
    from gspd.daemon.zenohlog import Refusals

    now = [0.0]
    r = Refusals(clock=lambda: now[0])
    assert r.take() == []
    viewer = {"by": "access control", "reason": "not allowed to query (ingress)", "user": "viewer", "key": "gspd/lab/cmd/rate", "interface": "lo"}
    r.add(viewer)
    assert r.take() == [dict(viewer, count=1)]  # the first at once
    for _ in range(1000):  # a flood: one event with its count, a second later
        r.add(viewer)
    r.add({"by": "authentication", "reason": "wrong password", "user": None, "key": None, "interface": None})
    assert r.take() == []
    now[0] = 1.0
    got = r.take()
    assert sorted((e["by"], e["count"]) for e in got) == [("access control", 1000), ("authentication", 1)]
    assert r.total == 1002 and r.take() == []
