"""Atomic replacement of a file or directory (pipeline.atomic), on the real file system."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from pipeline.atomic import replace_atomically, staging_directory


def _tree(root: Path, **files: str) -> Path:
    root.mkdir()
    for name, text in files.items():
        (root / name).write_text(text)
    return root


def test_a_staged_directory_replaces_a_full_one_and_leaves_nothing_behind(tmp_path):
    dest = _tree(tmp_path / "result", **{"a.json": "old", "stale.json": "old"})
    with staging_directory(dest) as tmp:
        assert tmp.parent == dest.parent and tmp.name.startswith(".result.") and not any(tmp.iterdir())
        assert stat.S_IMODE(tmp.stat().st_mode) == 0o755  # it may become the published directory
        new = _tree(tmp / "new", **{"a.json": "new"})
        replace_atomically(new, dest)
    assert sorted(p.name for p in dest.iterdir()) == ["a.json"] and (dest / "a.json").read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["result"]  # no staging or .old leftovers


def test_a_file_replaces_a_file_and_creates_a_missing_one(tmp_path):
    staged, dest = tmp_path / "staged.zip", tmp_path / "capture.zip"
    staged.write_bytes(b"one")
    replace_atomically(staged, dest)
    staged.write_bytes(b"two")
    replace_atomically(staged, dest)
    assert dest.read_bytes() == b"two" and sorted(os.listdir(tmp_path)) == ["capture.zip"]


def test_a_failed_move_puts_the_old_destination_back(tmp_path):
    """The copy in RegistrationResult.save lost the old result here (it stayed in ``.result.old-*``)."""
    dest = _tree(tmp_path / "result", **{"a.json": "old"})
    with pytest.raises(FileNotFoundError):
        replace_atomically(tmp_path / "never-staged", dest)
    assert (dest / "a.json").read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["result"]


def test_the_staging_directory_is_removed_when_the_build_fails(tmp_path):
    dest = _tree(tmp_path / "result", **{"a.json": "old"})
    with pytest.raises(RuntimeError), staging_directory(dest) as tmp:
        (tmp / "half.json").write_text("{")
        raise RuntimeError("the mesh export failed")
    assert [p.name for p in tmp_path.iterdir()] == ["result"] and (dest / "a.json").read_text() == "old"


def test_no_staging_directory_where_none_can_be_made(tmp_path):
    with pytest.raises(OSError), staging_directory(tmp_path / "missing" / "result"):
        pass
