"""Tests of tuning.io: atomic writes leave the whole file, with the usual mode, or nothing."""

import os

import pytest

from tuning import io


def test_atomic_write_gives_the_umask_mode(tmp_path):
    old = os.umask(0o022)
    try:
        p = io.write_text_atomic(tmp_path / "a.json", "{}\n")
    finally:
        os.umask(old)
    assert p.read_text() == "{}\n"
    assert (p.stat().st_mode & 0o777) == 0o644
    assert [q.name for q in tmp_path.iterdir()] == ["a.json"]


def test_a_failed_write_leaves_nothing(tmp_path):
    with pytest.raises(TypeError):
        io.write_bytes_atomic(tmp_path / "b.bin", "not bytes")
    assert list(tmp_path.iterdir()) == []
