"""fsutil: atomic writes leave the old file or the whole new one; hashing by chunks."""

from __future__ import annotations

import hashlib
import os

import pytest

from service.core.fsutil import AtomicFile, sha256_file


def test_commit_replaces_the_final_file_whole_and_leaves_no_temporary(tmp_path):
    final = tmp_path / "model.npz"
    final.write_bytes(b"old")
    with AtomicFile(tmp_path, prefix=".m-", suffix=".npz") as out:
        out.file.write(b"new content")
        assert final.read_bytes() == b"old"  # nothing visible before the commit
        out.commit(final, mode=0o640)
    assert final.read_bytes() == b"new content"
    assert final.stat().st_mode & 0o777 == 0o640
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.npz"]


def test_an_error_before_the_commit_keeps_the_old_file_and_removes_the_temporary(tmp_path):
    final = tmp_path / "blob"
    final.write_bytes(b"old")
    with pytest.raises(RuntimeError), AtomicFile(tmp_path) as out:
        out.file.write(b"half")
        raise RuntimeError("disk went away")
    assert final.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blob"]


def test_leaving_without_commit_discards_the_content(tmp_path):
    with AtomicFile(tmp_path) as out:
        out.file.write(b"not kept")
    assert list(tmp_path.iterdir()) == []


def test_commit_without_replace_keeps_an_existing_file(tmp_path):
    final = tmp_path / "admin_token"
    final.write_text("first\n")
    with pytest.raises(FileExistsError), AtomicFile(tmp_path) as out:
        out.file.write(b"second\n")
        out.commit(final, mode=0o600, replace=False)
    assert final.read_text() == "first\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["admin_token"]


def test_sha256_file_matches_hashlib_on_more_than_one_chunk(tmp_path):
    data = os.urandom(3 * (1 << 20) + 17)
    path = tmp_path / "big"
    path.write_bytes(data)
    assert sha256_file(path) == (hashlib.sha256(data).hexdigest(), len(data))
