"""omiga.fileio.write_atomic: whole files or none, with the permissions of any new file."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from omiga.fileio import write_atomic


@pytest.mark.parametrize("umask", [0o022, 0o077], ids=["umask-022", "umask-077"])
def test_written_files_get_the_umask_permissions_not_owner_only(tmp_path: Path, umask: int) -> None:
    """A record written under umask 022 is readable by the group and others (0o644), as any new file is;
    mkstemp's temporary files are 0o600 whatever the umask. A stricter umask is still honoured."""
    previous = os.umask(umask)
    try:
        write_atomic(tmp_path / "sub" / "record.json", b"{}")
        write_atomic(tmp_path / "sub" / "record.json", b'{"a": 1}')  # replacing keeps the same rule
    finally:
        os.umask(previous)
    path = tmp_path / "sub" / "record.json"
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask
    assert path.read_bytes() == b'{"a": 1}'


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "record.json"
    write_atomic(path, b"old")
    with pytest.raises(TypeError):
        write_atomic(path, "not bytes")  # type: ignore[arg-type]
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["record.json"]
