"""Atomic writes: a reader sees the old file or the new one, and a failed write leaves the old one."""

import json

import pytest

from ppo_nerf.files import atomic_write, atomic_write_bytes, temporary_path, write_json


def test_write_json_replaces_the_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "results.json"
    write_json(path, {"a": 1})
    write_json(path, {"a": 2, "b": [1, 2]})
    assert json.loads(path.read_text()) == {"a": 2, "b": [1, 2]}
    assert path.read_text().endswith("\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]


def test_a_failed_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "weights.bin"
    atomic_write_bytes(path, b"old")

    def half_then_fail(f):
        f.write(b"ne")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="No space"):
        atomic_write(path, half_then_fail)
    assert path.read_bytes() == b"old"
    assert not temporary_path(path).exists()


def test_the_temporary_is_hidden_beside_the_file(tmp_path):
    tmp = temporary_path(tmp_path / "manifest.json")
    assert tmp.parent == tmp_path and tmp.name.startswith(".") and tmp.name != "manifest.json"
