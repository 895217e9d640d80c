"""MCAP files as gspd writes and reads them (`gspd record`, `gspd identify`, `gspd report`).

A recorder that is killed, loses power or fills the disk leaves a file without its summary, often
ending inside a chunk. The writers close a chunk every `FLUSH_S` seconds, so such a file holds all
but its last second; `messages` reads it as far as it is whole, where mcap's seeking reader (which
starts from the summary at the end) refuses the whole file."""

from __future__ import annotations

import fcntl
import os
import stat
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

FLUSH_S = 1.0  # a chunk is closed at least this often: what a killed recorder can lose


class _Consumer(Exception):
    """An error raised by the caller's `on`, carried past the handlers meant for the file's damage."""


class NotMcap(ValueError):
    """The file is not MCAP at all (wrong magic), or nothing in it could be read."""


@dataclass(frozen=True)
class Cut:
    """Where a damaged file stopped being readable."""

    at_byte: int
    size: int
    reason: str
    live: bool = False  # a recorder still writes the file (being_written): its end is not written yet, not lost

    @property
    def until(self) -> str:
        """How a report names the part it covers."""
        return "so far" if self.live else "before it"

    def __str__(self) -> str:
        if self.live:
            return (f"the file is still being recorded (a gspd record holds it): read up to byte {self.at_byte} of "
                    f"{self.size}, the last {FLUSH_S:g} s at most not yet written")
        return (f"the file is cut off or damaged at byte {self.at_byte} of {self.size} ({self.reason}; a recorder "
                "killed, out of disk or without power leaves such a file)")


class Busy(OSError):
    """Another recorder is writing the file."""


def open_for_recording(path: str | Path):
    """The file opened for writing from its start, under the advisory lock (flock) a recorder holds
    while it writes: a second recorder on the same path is refused (Busy) before anything is
    truncated, and a reader knows the file is still growing (`being_written`)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise Busy(f"{path}: another gspd record is writing it now") from None
    if stat.S_ISREG(os.fstat(fd).st_mode):  # not a device (/dev/null, a FIFO) one cannot truncate
        os.ftruncate(fd, 0)
    return os.fdopen(fd, "wb")


def being_written(path: str | Path) -> bool:
    """Whether a recorder holds the file's lock (`open_for_recording`) now."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


@dataclass(frozen=True)
class Read:
    """What a file held besides its messages: every topic in it, and where it was cut (None for a
    whole file)."""

    topics: set[str]
    cut: Cut | None


def messages(path: str | Path, on: Callable[[str, int, bytes], None], want: Callable[[str], bool] = lambda topic: True) -> Read:
    """Hands `on(topic, log_time ns, data)` each message of the topics `want` keeps, in log-time
    order, as it reads them (nothing is held: a report of an hour at 200 Hz holds no raw record).
    A file without its summary is read from its start, in file order (gspd's writers write in
    log-time order), as far as it is whole; one with a damaged chunk up to that chunk. Raises
    NotMcap for a file that is not MCAP or has no readable message."""
    from mcap.exceptions import InvalidMagic
    from mcap.reader import NonSeekingReader, make_reader

    path = Path(path)
    size = path.stat().st_size
    topics: set[str] = set()
    count = good = 0  # messages handed on; the end of the last chunk one came from

    def each(reader, log_time_order: bool, fh) -> None:
        nonlocal count, good
        for _, ch, m in reader.iter_messages(log_time_order=log_time_order):
            topics.add(ch.topic)
            if want(ch.topic):
                try:
                    on(ch.topic, m.log_time, m.data)
                except Exception as exc:  # the reader's own error, not the file's: passed on as it is
                    raise _Consumer(exc) from exc
            count, good = count + 1, fh.tell()

    with path.open("rb") as fh:
        whole = None  # why the end of the file is not a whole footer
        try:
            reader = make_reader(fh, validate_crcs=True)
            summary = reader.get_summary()
        except InvalidMagic as exc:
            raise NotMcap(f"not an MCAP file ({exc})") from None
        except Exception as exc:  # noqa: BLE001 - mcap's, struct's and the decompressors' own errors alike
            summary, whole = None, f"{type(exc).__name__}: {exc}"
        if summary is not None and summary.chunk_indexes:
            try:
                each(reader, True, fh)
                return Read(topics, None)
            except _Consumer as exc:
                raise exc.__cause__ from None
            except Exception as exc:  # noqa: BLE001 - a damaged chunk: what came before it was handed on
                if not count:
                    raise NotMcap(f"a corrupt MCAP file ({type(exc).__name__}: {exc}); no message before the damage") from None
                return Read(topics, Cut(min(good, size), size, f"{type(exc).__name__}: {exc}".rstrip(": ")))
        fh.seek(0)
        try:  # from the start, record by record, with the chunks' CRCs checked
            each(NonSeekingReader(fh, validate_crcs=True), False, fh)
        except InvalidMagic as exc:
            raise NotMcap(f"not an MCAP file ({exc})") from None
        except _Consumer as exc:
            raise exc.__cause__ from None
        except Exception as exc:  # noqa: BLE001 - a damaged chunk raises its decompressor's or struct's own errors
            reason = f"{type(exc).__name__}: {exc}".rstrip(": ")
        else:
            if whole is None:  # a whole file written without a summary or chunks: nothing was lost
                return Read(topics, None)
            reason = f"its summary is unreadable ({whole})"
        live = being_written(path)
        if not count:
            if live:
                raise NotMcap(f"still being recorded, and no message written yet (a chunk is written every {FLUSH_S:g} s "
                              "once messages come)")
            raise NotMcap(f"a truncated or corrupt MCAP file ({whole}); no message before the damage")
        return Read(topics, Cut(min(good, size), size, reason, live))


def holds_messages(path: str | Path) -> bool:
    """Whether a file there is more than an empty recording (one that got nothing, or an empty
    file): a cut or foreign file counts, since it may be all that is left of a run."""
    path = Path(path)
    if not path.is_file() or path.stat().st_size == 0:
        return False
    try:
        from mcap.reader import make_reader

        with path.open("rb") as fh:
            summary = make_reader(fh).get_summary()
        return summary is None or summary.statistics is None or summary.statistics.message_count > 0
    except Exception:  # noqa: BLE001 - not MCAP, or cut off: kept, as a recording may be
        return True
