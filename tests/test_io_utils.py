"""Atomic writes and digests (`cbp_prio.io_utils`): content, permissions, and no trace on failure."""

from __future__ import annotations

import hashlib
import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cbp_prio.io_utils import (
    LOCK_NAME,
    TEMP_PREFIX,
    FolderLockedError,
    atomic_directory,
    atomic_path,
    folder_lock,
    lock_holder,
    open_atomic,
    read_jsonl,
    remove_leftovers,
    resolve_inside,
    sha256_bytes,
    sha256_file,
    write_bytes_atomic,
    write_json_atomic,
    write_text_atomic,
)
from tests.sources.processes import held_lock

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


def test_a_held_folder_lock_refuses_a_second_holder_naming_the_first(tmp_path: Path) -> None:
    with held_lock(tmp_path, "cbp-prio convert") as pid:
        fields = lock_holder(tmp_path)
        assert fields is not None and fields["pid"] == pid and fields["command"] == "cbp-prio convert"
        message = rf"in use by pid {pid} \(cbp-prio convert on host .*since "
        with pytest.raises(FolderLockedError, match=message), folder_lock(tmp_path, "cbp-prio convert"):
            pass
    assert lock_holder(tmp_path) is None and not (tmp_path / LOCK_NAME).exists()  # released: file removed


def test_a_lock_file_whose_owner_died_is_taken_over(tmp_path: Path) -> None:
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (tmp_path / LOCK_NAME).write_text(json.dumps({"pid": int(dead.stdout), "command": "killed run"}))
    assert lock_holder(tmp_path) is None
    with folder_lock(tmp_path, "rerun") as path:
        assert json.loads(path.read_text())["pid"] == os.getpid()
        with pytest.raises(FolderLockedError, match=rf"pid {os.getpid()} \(rerun"), folder_lock(tmp_path, "again"):
            pass  # also refused within one process
    assert not path.exists()


def test_read_jsonl_drops_a_torn_last_line_only(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "metrics.jsonl"
    assert read_jsonl(log) == []
    log.write_text('{"step": 1}\n{"step": 2}\n')
    assert read_jsonl(log) == [{"step": 1}, {"step": 2}]
    for torn in ('{"step": 3, "lo', '{"step": 3}'):  # cut inside the row, or before its newline
        log.write_text('{"step": 1}\n{"step": 2}\n' + torn)
        assert read_jsonl(log) == [{"step": 1}, {"step": 2}]
        assert f"{log}: line 3" in capsys.readouterr().err
    log.write_text('{"step": 1}\n{"st\n{"step": 3}\n')
    with pytest.raises(ValueError, match=r"metrics.jsonl: line 2 is not a JSON object"):
        read_jsonl(log)


def test_remove_leftovers_removes_temp_files_and_folders_only(tmp_path: Path) -> None:
    (tmp_path / ".tmp-a.npz").write_bytes(b"x")
    (tmp_path / ".tmp-b").mkdir()
    (tmp_path / ".tmp-b" / "part.npy").write_bytes(b"x")
    (tmp_path / ".build-c").mkdir()
    (tmp_path / "shard-00000.npz").write_bytes(b"keep")
    (tmp_path / LOCK_NAME).write_text("{}")
    removed = remove_leftovers(tmp_path)
    assert sorted(p.name for p in removed) == [".build-c", ".tmp-a.npz", ".tmp-b"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [LOCK_NAME, "shard-00000.npz"]
    assert remove_leftovers(tmp_path / "missing") == []


def test_resolve_inside_follows_symlinks(tmp_path: Path) -> None:
    root = tmp_path / "models"
    root.mkdir()
    (root / "a.onnx").write_bytes(b"x")
    (tmp_path / "outside.onnx").write_bytes(b"x")
    (root / "link.onnx").symlink_to(root / "a.onnx")
    (root / "escape.onnx").symlink_to(tmp_path / "outside.onnx")
    assert resolve_inside(root, "a.onnx") == (root / "a.onnx").resolve()
    assert resolve_inside(root, "link.onnx") == (root / "a.onnx").resolve()
    for name in ("escape.onnx", "../outside.onnx", "/tmp/x.onnx", "sub/a.onnx", "..", ".", ""):
        assert resolve_inside(root, name) is None, name
