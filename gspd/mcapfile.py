"""MCAP files as gspd writes and reads them (`gspd record`, `gspd identify`, `gspd report`).

A recorder that is killed, loses power or fills the disk leaves a file without its summary, often
ending inside a chunk. The writers close a chunk every `FLUSH_S` seconds, so such a file holds all
but its last second; `messages` reads it as far as it is whole, where mcap's seeking reader (which
starts from the summary at the end) refuses the whole file."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

FLUSH_S = 1.0  # a chunk is closed at least this often: what a killed recorder can lose


class NotMcap(ValueError):
    """The file is not MCAP at all (wrong magic), or nothing in it could be read."""


@dataclass(frozen=True)
class Cut:
    """Where a damaged file stopped being readable."""

    at_byte: int
    size: int
    reason: str

    def __str__(self) -> str:
        return (f"the file is cut off or damaged at byte {self.at_byte} of {self.size} ({self.reason}; a recorder "
                "killed, out of disk or without power leaves such a file)")


def messages(path: str | Path) -> tuple[list, Cut | None]:
    """Every message of the file as (channel, message) in log-time order, and where the file was cut
    (None for a whole file). Raises NotMcap for a file that is not MCAP or has no readable record."""
    from mcap.exceptions import InvalidMagic
    from mcap.reader import NonSeekingReader, make_reader

    path = Path(path)
    with path.open("rb") as fh:
        try:
            return [(ch, m) for _, ch, m in make_reader(fh, validate_crcs=True).iter_messages(log_time_order=True)], None
        except InvalidMagic as exc:
            raise NotMcap(f"not an MCAP file ({exc})") from None
        except Exception as exc:  # noqa: BLE001 - mcap's, struct's and the decompressors' own errors alike
            whole = f"{type(exc).__name__}: {exc}"
        size = path.stat().st_size
        fh.seek(0)
        out: list = []
        good = 0  # the end of the last chunk a message came from
        try:  # from the start, record by record, with the chunks' CRCs checked: what is whole is kept
            for _, ch, m in NonSeekingReader(fh, validate_crcs=True).iter_messages(log_time_order=False):
                out.append((ch, m))
                good = fh.tell()
        except InvalidMagic as exc:
            raise NotMcap(f"not an MCAP file ({exc})") from None
        except Exception as exc:  # noqa: BLE001 - a damaged chunk raises its decompressor's or struct's own errors
            reason = f"{type(exc).__name__}: {exc}".rstrip(": ")
        else:
            reason = f"its summary is unreadable ({whole})"
        if not out:
            raise NotMcap(f"a truncated or corrupt MCAP file ({whole}); no message before the damage")
        out.sort(key=lambda cm: cm[1].log_time)
        return out, Cut(min(good, size), size, reason)
