"""Atomic output writes (vsmatch.files)."""
from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from vsmatch.errors import VsmatchError
from vsmatch.files import check_output_file, check_output_folder, current_umask, write_bytes_atomic


def test_umask_is_read_without_changing_it() -> None:
    before = os.umask(0o027)
    try:
        assert current_umask() == 0o027
        assert current_umask() == 0o027  # unchanged by reading it
    finally:
        os.umask(before)


def test_written_file_has_open_permissions_and_no_temp_left(tmp_path: Path) -> None:
    before = os.umask(0o022)
    try:
        write_bytes_atomic(tmp_path / "out.json", b"{}\n")
    finally:
        os.umask(before)
    assert (tmp_path / "out.json").read_bytes() == b"{}\n"
    assert stat.S_IMODE((tmp_path / "out.json").stat().st_mode) == 0o644
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_unwritable_destination_is_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(VsmatchError, match="cannot write .*missing"):
        write_bytes_atomic(tmp_path / "missing" / "out.json", b"x")
    target = tmp_path / "dir"
    target.mkdir()
    (target / "keep").write_text("x")
    with pytest.raises(VsmatchError, match="cannot write"):
        write_bytes_atomic(target, b"x")  # replacing a non-empty folder fails; nothing is left over
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir"]


def test_output_checks_create_nothing(tmp_path: Path) -> None:
    assert check_output_file(tmp_path / "a.json") == tmp_path / "a.json"
    assert check_output_folder(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    assert list(tmp_path.iterdir()) == []  # the probes are gone, no folder was made
    with pytest.raises(VsmatchError, match="output folder does not exist"):
        check_output_file(tmp_path / "missing" / "a.json")
    assert check_output_file(tmp_path / "missing" / "a.db", make_parents=True).name == "a.db"
    (tmp_path / "f").write_text("x")
    with pytest.raises(VsmatchError, match="exists and is not a folder"):
        check_output_folder(tmp_path / "f")
    with pytest.raises(VsmatchError, match="f is not a folder"):
        check_output_folder(tmp_path / "f" / "sub")
    with pytest.raises(VsmatchError, match="f is not a folder"):
        check_output_file(tmp_path / "f" / "sub" / "a.db", make_parents=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]
