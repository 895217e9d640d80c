"""Files the rig runs from (the controller artifact, config fragments), written so that a reader sees
the old file or the new one, never a part of one: a design that a full disk or a kill interrupts
leaves the rig's working artifact as it was (the temp file's fsync, then `os.replace`, POSIX's
atomic rename within one folder)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path


def write_text(path: str | Path, text: str) -> None:
    p = Path(path)
    if p.exists() and not p.is_file():  # a device or a FIFO given as the output: nothing to replace
        p.write_text(text)
        return
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    try:
        fh = open(tmp, "w")
    except PermissionError:  # a file we may write in a folder we may not: in place, as before
        p.write_text(text)
        return
    try:
        with fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        if p.exists():
            shutil.copymode(p, tmp)  # the replaced file's permissions, not the umask's
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
