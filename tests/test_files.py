"""Atomic writes: the new text replaces the old whole, and a failed write leaves the old file and no debris."""

import os

import pytest

from unisplat.files import write_text_atomic


def test_write_replaces_the_file_and_creates_its_folder(tmp_path):
    path = tmp_path / "new" / "results.json"
    assert write_text_atomic(path, "first\n") == path and path.read_text() == "first\n"
    write_text_atomic(str(path), "second ✓\n")
    assert path.read_text(encoding="utf-8") == "second ✓\n"
    assert os.listdir(path.parent) == ["results.json"]  # no temporary file left behind


def test_a_failed_write_keeps_the_old_file_and_removes_the_temporary(tmp_path, monkeypatch):
    path = tmp_path / "index.json"
    path.write_text("old")

    def fail(*args):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        write_text_atomic(path, "new")
    assert path.read_text() == "old" and os.listdir(tmp_path) == ["index.json"]


def test_bytes_are_written_whole_and_unchanged(tmp_path):
    from unisplat.files import write_bytes_atomic

    data = bytes(range(256)) * 3
    path = write_bytes_atomic(tmp_path / "sub" / "blob.bin", data)
    assert path.read_bytes() == data and os.listdir(path.parent) == ["blob.bin"]
