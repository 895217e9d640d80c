"""gspd.atomicfile: the files the rig runs from are replaced whole or not at all."""

import pytest


def test_an_artifact_rewritten_on_a_full_disk_keeps_the_old_one(tmp_path, monkeypatch):
    """The rig's working controller survives a design whose write fails part way."""
    import os

    from gspd import atomicfile

    art = tmp_path / "controller.json"
    art.write_text('{"old": true}')
    art.chmod(0o640)
    real_fsync = os.fsync

    def full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match="No space"):
        atomicfile.write_text(art, '{"new": true}' * 1000)
    assert art.read_text() == '{"old": true}' and [p.name for p in tmp_path.iterdir()] == ["controller.json"]
    monkeypatch.setattr(os, "fsync", real_fsync)
    atomicfile.write_text(art, '{"new": true}')
    assert art.read_text() == '{"new": true}' and (art.stat().st_mode & 0o777) == 0o640
