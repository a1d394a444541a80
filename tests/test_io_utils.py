"""Atomic writes and digests (`cbp_prio.io_utils`): content, permissions, and no trace on failure."""

from __future__ import annotations

import hashlib
import json
import stat
from pathlib import Path

import numpy as np
import pytest

from cbp_prio.io_utils import (
    TEMP_PREFIX,
    atomic_directory,
    atomic_path,
    open_atomic,
    sha256_bytes,
    sha256_file,
    write_bytes_atomic,
    write_json_atomic,
    write_text_atomic,
)

pytestmark = pytest.mark.runtime  # numpy only: also runs in `make test-runtime`


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(TEMP_PREFIX))


def test_write_bytes_text_json_replace_content_and_share(tmp_path: Path) -> None:
    out = tmp_path / "sub" / "a.bin"
    write_bytes_atomic(out, b"old")
    assert write_bytes_atomic(out, b"new content") == out
    assert out.read_bytes() == b"new content"
    assert stat.S_IMODE(out.stat().st_mode) == 0o644
    write_text_atomic(tmp_path / "t.txt", "héllo")
    assert (tmp_path / "t.txt").read_bytes() == "héllo".encode()
    write_json_atomic(tmp_path / "j.json", {"a": [1, 2]})
    text = (tmp_path / "j.json").read_text()
    assert text.endswith("\n") and json.loads(text) == {"a": [1, 2]}
    assert _leftovers(tmp_path) == [] and _leftovers(out.parent) == []


def test_failed_write_keeps_old_file_and_leaves_no_temp(tmp_path: Path) -> None:
    out = tmp_path / "a.npz"
    write_bytes_atomic(out, b"old")
    with pytest.raises(RuntimeError, match="boom"), open_atomic(out) as fh:
        fh.write(b"partial")
        raise RuntimeError("boom")
    assert out.read_bytes() == b"old"
    assert _leftovers(tmp_path) == []


def test_atomic_path_keeps_suffix_for_format_picking_writers(tmp_path: Path) -> None:
    out = tmp_path / "arrays.npz"
    with atomic_path(out) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".npz" and not tmp.exists()
        np.savez(tmp, x=np.arange(3))  # np.savez appends .npz to other suffixes
    with np.load(out) as data:
        np.testing.assert_array_equal(data["x"], [0, 1, 2])
    assert _leftovers(tmp_path) == []


def test_atomic_path_writer_that_writes_nothing_is_an_error(tmp_path: Path) -> None:
    out = tmp_path / "net.xml"
    with pytest.raises(FileNotFoundError, match="produced no file"), atomic_path(out):
        pass  # e.g. an external tool that exited without writing its output
    assert not out.exists()


def test_atomic_directory_replaces_whole_folder_or_nothing(tmp_path: Path) -> None:
    out = tmp_path / "merged"
    with atomic_directory(out) as tmp:
        (tmp / "a.npy").write_bytes(b"1")
    with atomic_directory(out) as tmp:
        (tmp / "b.npy").write_bytes(b"2")
    assert sorted(p.name for p in out.iterdir()) == ["b.npy"]
    with pytest.raises(KeyError), atomic_directory(out) as tmp:
        (tmp / "c.npy").write_bytes(b"3")
        raise KeyError("x")
    assert sorted(p.name for p in out.iterdir()) == ["b.npy"]
    assert _leftovers(tmp_path) == []


def test_sha256_helpers_match_hashlib_and_agree(tmp_path: Path) -> None:
    data = bytes(range(256)) * 5000  # > one 1 MiB read block
    path = write_bytes_atomic(tmp_path / "blob", data)
    expected = hashlib.sha256(data).hexdigest()
    assert sha256_bytes(data) == expected
    assert sha256_file(path) == expected
    assert sha256_bytes(b"") == "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855"
    with pytest.raises(FileNotFoundError):
        sha256_file(tmp_path / "missing")
