"""Telemetry over Eclipse Zenoh: a bounded drop-oldest queue filled by the control loop, emptied by a
publisher thread of its own, so publishing never blocks or slows the loop.

Keys under `gspd/<rig>/`: `telemetry` (every `decimation`-th tick), `status` (1 Hz), `event`
(transitions and faults), and the liveliness token `alive`. Payloads are JSON, schema version
`SCHEMA_VERSION` (docs/telemetry.md). The loop hands over plain tuples; JSON encoding happens on
the publisher thread.
"""

from __future__ import annotations

import collections
import itertools
import errno
import ipaddress
import json
import os
import socket
import threading
import time
from pathlib import Path
from typing import Any

SCHEMA_VERSION = 1


def endpoint_list(value) -> list[str]:
    """A config's endpoints: a TOML list, or one string, comma-separated ('' = none)."""
    items = value if isinstance(value, list) else str(value).split(",")
    return [e.strip() for e in items if e.strip()]


def endpoint_problem(endpoints) -> str | None:
    """Why zenoh's own parser refuses one of `endpoints` (a list or a comma-separated string), or None."""
    import zenoh

    for ep in endpoint_list(endpoints):
        try:
            zenoh.Config().insert_json5("connect/endpoints", json.dumps([ep]))
        except Exception as exc:  # noqa: BLE001 - zenoh raises its own ZError type
            why = str(exc).split('msg: "', 1)[-1].split(" at /", 1)[0].split(": " + ep, 1)[0]
            return f"{ep!r} is not a zenoh endpoint ({why})"
    return None


def listen_conflicts(endpoints: list[str]) -> list[str]:
    """The tcp/tls/udp listen endpoints another process already holds (checked by binding, as zenoh
    will: with SO_REUSEADDR, so a socket in TIME_WAIT is no conflict)."""
    taken = []
    for ep in endpoints:
        proto, _, addr = ep.partition("/")
        addr = addr.split("?", 1)[0].split("#", 1)[0]
        host, _, port = addr.rpartition(":")
        if proto not in ("tcp", "tls", "udp") or not port.isdigit() or int(port) == 0:
            continue
        host = host.strip("[]")
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        kind = socket.SOCK_DGRAM if proto == "udp" else socket.SOCK_STREAM  # TLS runs over TCP
        with socket.socket(family, kind) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((host, int(port)))
            except OSError as exc:
                if exc.errno == errno.EADDRINUSE:
                    taken.append(ep)
    return taken


def port_holder(endpoint: str, proc: Path = Path("/proc")) -> tuple[int, str] | None:
    """(pid, command name) of the process that holds a tcp/tls/udp endpoint's port, from Linux's
    /proc/net tables and the processes' sockets; None where that cannot be read (another user's
    process, another OS) or nobody holds it."""
    proto, _, addr = endpoint.partition("/")
    port = addr.split("?", 1)[0].split("#", 1)[0].rpartition(":")[2]
    if proto not in ("tcp", "tls", "udp") or not port.isdigit():
        return None
    table = "udp" if proto == "udp" else "tcp"
    inodes = set()
    for name in (table, table + "6"):
        try:
            rows = (proc / "net" / name).read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            f = row.split()
            # local address hex:PORT, state (0A: TCP LISTEN; UDP has no listen state), inode
            if len(f) > 9 and int(f[1].rpartition(":")[2], 16) == int(port) and (table == "udp" or f[3] == "0A"):
                inodes.add(f"socket:[{f[9]}]")
    if not inodes:
        return None
    for pid_dir in proc.iterdir():
        if not pid_dir.name.isdigit():
            continue
        try:
            fds = list((pid_dir / "fd").iterdir())
            if any(os.readlink(fd) in inodes for fd in fds):
                return int(pid_dir.name), (pid_dir / "comm").read_text().strip()
        except OSError:  # gone meanwhile, or not ours to read
            continue
    return None


def who_holds(endpoint: str) -> str:
    """What to say of a listen endpoint another process holds: who, and what to do."""
    held = port_holder(endpoint)
    if held is None:
        return "is already in use (is another gspd running?)"
    pid, comm = held
    if comm.startswith("zenohd"):
        return (f"is already in use by {comm} (pid {pid}), a zenoh router: publish through it (telemetry.mode = \"client\", "
                f"telemetry.connect = \"{endpoint}\", telemetry.listen = \"\") or listen on another port")
    return f"is already in use by {comm} (pid {pid}){' (another gspd?)' if 'gspd' in comm or comm.startswith('python') else ''}"


def is_loopback(endpoint: str) -> bool:
    """An endpoint no other machine can reach: a Unix socket, or TCP/UDP/QUIC on a loopback address."""
    proto, _, addr = endpoint.partition("/")
    if proto.startswith("unixsock"):
        return True
    host = addr.rsplit(":", 1)[0].strip("[]").split("#")[0]
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def zenoh_config(tel: dict, auth: dict | None = None, tls: dict | None = None):
    """The session's config. `auth` (the daemon's, with commands secured): {"user", "password",
    "dictionary_file", "deny_commands": [users], "rig"}: zenoh's usrpwd transport authentication, and
    an access-control rule that drops queries on gspd/<rig>/cmd/** from every user but the commanders.
    A client's: {"user", "password"}. `tls` {"ca", "cert", "key"} (PEM paths): TLS on the tls/
    endpoints with client certificates both ways (mTLS: listening, the session asks each peer for a
    certificate the CA signed; connecting, it shows its own)."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(tel["mode"]))
    conf.insert_json5("listen/endpoints", json.dumps(endpoint_list(tel["listen"])))
    conf.insert_json5("connect/endpoints", json.dumps(endpoint_list(tel["connect"])))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(tel["multicast_scouting"])))
    if tls:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(tls["ca"]))
        for side in ("listen", "connect"):
            conf.insert_json5(f"transport/link/tls/{side}_certificate", json.dumps(tls["cert"]))
            conf.insert_json5(f"transport/link/tls/{side}_private_key", json.dumps(tls["key"]))
        conf.insert_json5("transport/link/tls/enable_mtls", "true")
    if auth:
        usrpwd = {"user": auth["user"], "password": auth["password"]}
        if auth.get("dictionary_file"):
            usrpwd["dictionary_file"] = str(auth["dictionary_file"])
        conf.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
        if auth.get("deny_commands"):
            conf.insert_json5("access_control", json.dumps({
                "enabled": True, "default_permission": "allow",
                "rules": [{"id": "gspd-commands", "permission": "deny", "flows": ["ingress"], "messages": ["query"],
                           "key_exprs": [f"gspd/{auth['rig']}/cmd/**"]}],
                "subjects": [{"id": "readers", "usernames": list(auth["deny_commands"])}],
                "policies": [{"rules": ["gspd-commands"], "subjects": ["readers"]}]}))
    return conf


def client_auth() -> dict | None:
    """A tool's zenoh credentials, for a daemon whose commands are secured: GSPD_ZENOH_USER and
    GSPD_ZENOH_PASSWORD (as PGPASSWORD is for psql; `gspd cmd --user --password-file` sets them)."""
    user = os.environ.get("GSPD_ZENOH_USER")
    return {"user": user, "password": os.environ.get("GSPD_ZENOH_PASSWORD", "")} if user else None


TLS_ENV = {"ca": "GSPD_ZENOH_TLS_CA", "cert": "GSPD_ZENOH_TLS_CERT", "key": "GSPD_ZENOH_TLS_KEY"}


def client_tls() -> dict | None:
    """A tool's TLS files, for a daemon on tls/ endpoints: GSPD_ZENOH_TLS_CA, _CERT and _KEY (PEM
    paths: the lab's CA, and the tool's own certificate and key, which the CA signed)."""
    files = {k: os.environ.get(v, "") for k, v in TLS_ENV.items()}
    return {k: str(Path(v).resolve()) for k, v in files.items()} if all(files.values()) else None


def tls_hint(endpoints) -> str:
    """What a tool's user needs for a tls/ endpoint, when the environment does not give it."""
    if any(str(e).startswith("tls/") for e in endpoints) and client_tls() is None:
        return f" (a tls/ endpoint needs {', '.join(TLS_ENV.values())}: the CA, and this tool's certificate and key)"
    return ""


def one_line(exc: BaseException) -> str:
    """zenoh's error text without the Rust source location."""
    return str(exc).split(" at /", 1)[0].strip().rstrip(".") or type(exc).__name__


class Telemetry:
    """Publisher side. `submit(kind, payload)` is what the loop calls: O(1), never blocks.

    The zenoh session is opened by the publisher thread, not by the loop: a router that is down
    never gates control. The thread retries with backoff (1 s doubling to 10 s) and reports each
    change of state through `on_state(state, detail)` ("up", or "down" with zenoh's reason); records
    submitted meanwhile wait in the bounded queue (the oldest dropped, counted)."""

    RETRY_S, RETRY_MAX_S = 1.0, 10.0

    def __init__(self, rig: str, tel: dict, on_state=None, *, auth: dict | None = None, tls: dict | None = None,
                 commands=None):
        self.prefix = f"gspd/{rig}"
        self.tel = tel
        self.auth = auth  # zenoh_config's: usrpwd and the commands' access control
        self.tls = tls  # zenoh_config's: the daemon's certificate, key and the lab's CA (gspd.config.tls_files)
        self.commands = commands  # gspd.daemon.commands.CommandServer: its queryable rides on this session
        self.enabled = tel["mode"] != "off"
        self.queue: collections.deque = collections.deque(maxlen=tel["queue"])
        self.dropped = 0
        self.published = 0
        self.errors = 0
        self.state = "off" if not self.enabled else "connecting"
        self.detail = ""
        self.on_state = on_state or (lambda state, detail: None)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._session = None
        self._pubs: dict[str, Any] = {}
        self._token = None
        # this daemon's seniority among claims of its rig name: its start, then a random tie-break; kept
        # across reconnects, so a daemon that was up keeps its name when a router comes back
        self._order = f"{time.time_ns():020d}-{os.urandom(4).hex()}"
        self._claim: list = []  # the subscriber that watches rival claims, and the claim token
        self._outranked = threading.Event()

    def open(self) -> None:
        """Start the publisher thread; it connects in the background."""
        if not self.enabled:
            return
        self._thread = threading.Thread(target=self._run, name="gspd-telemetry", daemon=True)
        self._thread.start()

    def _connect(self) -> bool:
        import zenoh

        try:
            session = zenoh.open(zenoh_config(self.tel, self.auth, self.tls))
        except Exception as exc:  # noqa: BLE001 - zenoh's ZError; the loop must not see it
            self._set_state("down", one_line(exc))
            return False
        try:  # a key zenoh refuses, or a router that drops us here: the state says so, the thread lives on
            if self._outranked_now(session) or self._held_elsewhere(session):  # two rigs of one name: every tool
                self._yield(session)                                               # would mix them, a command move both
                return False
            if self._stop.is_set():  # closed while it waited: declare nothing on a session nobody will close
                self._close_quietly(session)
                return False
            pubs = {kind: session.declare_publisher(f"{self.prefix}/{kind}") for kind in ("telemetry", "status", "event")}
            token = session.liveliness().declare_token(f"{self.prefix}/alive")
            if self.commands is not None:
                self.commands.attach(session, self.prefix)
        except Exception as exc:  # noqa: BLE001 - zenoh's ZError
            self._set_state("down", f"declaring {self.prefix}/...: {one_line(exc)}")
            self._close_quietly(session)
            return False
        self._session, self._pubs, self._token = session, pubs, token
        self._set_state("up", "")
        return True

    CLAIM_S = 1.0  # how long a new session waits for another daemon of this rig name to show itself

    def _held_elsewhere(self, session) -> bool:
        """Whether a daemon elsewhere on this network holds this rig's liveliness token. One that
        died without closing holds it until zenoh's lease drops it (seconds): retried meanwhile."""
        return any(r.ok is not None for r in session.liveliness().get(f"{self.prefix}/alive", timeout=self.CLAIM_S))

    def _outranked_now(self, session) -> bool:
        """Claim the rig name, and say whether an earlier daemon claims it too.

        A session just opened answers a liveliness query with nothing for its first milliseconds
        (seen: 3 ms on loopback), so two daemons that start together, or one that reconnects, can
        each miss the other's `alive`. Each also holds a claim token (`<rig>/claim/<start>-<random>`)
        for its whole life and watches the others' claims from the start: a new session waits
        `CLAIM_S` for an earlier one, and one that is up yields when an earlier claim reaches it.
        Both sides order the two keys alike, so exactly one keeps the name; a daemon that was up
        keeps it against one started later."""
        import zenoh

        self._outranked.clear()
        claims = f"{self.prefix}/claim"
        # The rivals' claims arrive in a ring this thread drains, not in a callback: a callback runs
        # Python on zenoh's own threads, and one that came as the interpreter exited (our own claim's
        # DELETE, as the session closes) aborted the process ("FATAL: exception not rethrown").
        rivals = session.liveliness().declare_subscriber(f"{claims}/*", zenoh.handlers.RingChannel(64), history=True)
        self._claim = [rivals, session.liveliness().declare_token(f"{claims}/{self._order}")]
        end = time.monotonic() + self.CLAIM_S
        while not self._rival_claimed() and not self._stop.is_set() and time.monotonic() < end:
            self._stop.wait(0.05)  # a daemon stopped meanwhile (close) is not kept waiting
        return self._outranked.is_set()

    def _rival_claimed(self) -> bool:
        """Drain the claims that arrived; whether one earlier than ours is among them (ever, this session)."""
        import zenoh

        claim = self._claim
        try:
            while claim and (sample := claim[0].try_recv()) is not None:
                if sample.kind == zenoh.SampleKind.PUT and str(sample.key_expr).rsplit("/", 1)[-1] < self._order:
                    self._outranked.set()
        except Exception:  # noqa: BLE001 - undeclared as the session closes: nothing more arrives
            pass
        return self._outranked.is_set()

    def _yield(self, session) -> None:
        self._set_state("down", f"rig name {self.prefix.split('/', 1)[1]!r} is held by another daemon on this zenoh "
                        f"network (its {self.prefix}/alive token, or its earlier claim of the name): give each rig its "
                        "own rig.name; nothing is "
                        "published or commanded meanwhile")
        self._close_quietly(session)

    def _close_quietly(self, session) -> None:
        """Undeclare what this session declared and close it; a failure here changes nothing the state has not said."""
        if self.commands is not None and session is self._session:
            self.commands.close()
        for entity in [*self._pubs.values(), self._token, *self._claim] if session is self._session else self._claim:
            try:
                if entity is not None:
                    entity.undeclare()
            except Exception:  # noqa: BLE001 - the session is going anyway
                pass
        self._claim = []
        if session is self._session:
            self._session, self._pubs, self._token = None, {}, None
        try:
            session.close()
        except Exception:  # noqa: BLE001 - already failing; the state says why
            pass

    def _set_state(self, state: str, detail: str) -> None:
        changed = (state, detail) != (self.state, self.detail)
        self.state, self.detail = state, detail
        if changed:
            self.on_state(state, detail)

    def submit(self, kind: str, payload: dict) -> None:
        if not self.enabled:
            return
        if len(self.queue) == self.queue.maxlen:
            self.dropped += 1  # deque(maxlen) drops the oldest on append
        self.queue.append((kind, payload))

    def kick(self) -> None:
        """Let the publisher thread run now: the loop calls this after a tick, when it is about to
        sleep, so JSON encoding takes the GIL in the loop's idle time and not in the middle of a tick."""
        if self.queue and self._session is not None:
            self._wake.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            retry = self.RETRY_S
            while not self._stop.is_set() and not self._connect():
                self._stop.wait(retry)
                retry = min(retry * 2, self.RETRY_MAX_S)
            self._publish()
            if self._outranked.is_set() and self._session is not None:  # an earlier claim reached us while up
                self._yield(self._session)
                self._stop.wait(self.RETRY_S)

    def _publish(self) -> None:
        """Send what the loop queued until closed, or until an earlier daemon of this rig name claims it."""
        while not self._stop.is_set() and not self._rival_claimed():
            self._wake.wait(0.1)
            self._wake.clear()
            while self.queue:
                try:
                    kind, payload = self.queue.popleft()
                except IndexError:
                    break
                try:
                    self._pubs[kind].put(json.dumps(payload, separators=(",", ":")))
                    self.published += 1
                except Exception:  # noqa: BLE001 - a telemetry failure must never reach the loop
                    self.errors += 1

    def close(self, timeout: float = 1.0) -> None:
        """Flush what is queued (bounded by `timeout`), then undeclare and close: an unclosed zenoh
        session can hang interpreter exit (zenoh-python docs)."""
        if not self.enabled or self._thread is None:
            return
        end = time.monotonic() + timeout
        while self.queue and self._session is not None and time.monotonic() < end:
            self._wake.set()
            time.sleep(0.01)
        self._stop.set()
        self._wake.set()
        # Long enough for a liveliness query under way (CLAIM_S) to return: a daemon thread still in
        # zenoh's native code when the interpreter exits would abort the process as it took the GIL back.
        self._thread.join(timeout + self.CLAIM_S)
        if self._session is not None:
            self._close_quietly(self._session)


class Subscriber:
    """For tools and tests: collect every gspd/<rig>/** sample as (receive time, key, payload): the
    last `keep` of them, and the last `keep` of each kind (telemetry, status, event, …) apart, so a
    live view reads the newest few without decoding the whole run (at 200 Hz a monitor left open
    for ten minutes would otherwise decode 120 000 messages twice a second)."""

    def __init__(self, rig: str, connect: str = "", keys: str = "**", listen: str = "", keep: int = 1_000_000):
        import zenoh

        conf = zenoh_config({"mode": "peer", "listen": listen, "connect": connect, "multicast_scouting": False}, client_auth(), client_tls())
        self.session = zenoh.open(conf)
        self._keep(keep)
        self._sub = self.session.declare_subscriber(f"gspd/{rig}/{keys}", self._on)

    def _keep(self, keep: int) -> None:
        self.samples: collections.deque = collections.deque(maxlen=keep)
        self._kinds: collections.defaultdict = collections.defaultdict(lambda: collections.deque(maxlen=keep))
        self.heard: dict[str, None] = {}  # the rigs samples came from, in the order first heard

    def _on(self, sample) -> None:  # zenoh thread: copy and return, never block
        item = (time.monotonic(), str(sample.key_expr), sample.payload.to_bytes())
        self.samples.append(item)
        self._kinds[item[1].rsplit("/", 1)[-1]].append(item)
        self.heard.setdefault(item[1].split("/", 2)[1] if item[1].count("/") >= 2 else "", None)

    def decoded(self, suffix: str) -> list[dict]:
        """Every kept sample whose key ends in `suffix`, decoded, oldest first."""
        if "/" not in suffix:  # one kind: its own deque, without scanning the others
            return [json.loads(p) for _, _, p in list(self._kinds.get(suffix, ()))]
        return [json.loads(p) for _, k, p in list(self.samples) if k.endswith("/" + suffix)]

    def latest(self, kind: str, n: int = 1, rig: str | None = None) -> list[dict]:
        """The last `n` samples of one kind (the key's last part), of one rig if given, decoded,
        oldest first; the others are not decoded."""
        kept = self._kinds.get(kind)
        if not kept:
            return []
        if rig is None:
            raw = list(itertools.islice(reversed(kept), n))  # one C call under the GIL: the zenoh thread cannot interleave
        else:
            prefix = f"gspd/{rig}/"
            raw = list(itertools.islice((it for it in reversed(list(kept)) if it[1].startswith(prefix)), n))
        return [json.loads(p) for _, _, p in reversed(raw)]

    def age(self, kind: str, rig: str | None = None) -> float | None:
        """Seconds since the newest sample of one kind (of one rig if given) arrived; None if none has."""
        kept = self._kinds.get(kind)
        if not kept:
            return None
        prefix = None if rig is None else f"gspd/{rig}/"
        newest = next((it[0] for it in reversed(list(kept)) if prefix is None or it[1].startswith(prefix)), None)
        return None if newest is None else time.monotonic() - newest

    def alive(self, rig: str) -> bool:
        return any(True for _ in self.session.liveliness().get(f"gspd/{rig}/alive"))

    def alive_rigs(self, timeout: float = 1.0) -> list[str]:
        """The rigs whose daemons hold a liveliness token now, by name."""
        names = set()
        for reply in self.session.liveliness().get("gspd/*/alive", timeout=timeout):
            try:
                names.add(str(reply.ok.key_expr).split("/")[1])
            except Exception:  # noqa: BLE001 - an error reply names no rig
                pass
        return sorted(names)

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()
