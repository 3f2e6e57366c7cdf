from __future__ import annotations

import hashlib
import io
import stat

import pytest

from service.core.blobstore import BlobNotFound, BlobStore, BlobTooLarge


def _files(root):
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())


def test_put_stream_names_the_blob_by_its_hash(tmp_path):
    store = BlobStore(tmp_path / "blobs")
    data = b"HIERARCHY\nROOT Hips\n" * 1000
    sha, size = store.put_stream(data[i : i + 333] for i in range(0, len(data), 333))
    assert sha == hashlib.sha256(data).hexdigest()
    assert size == len(data)
    assert store.path(sha) == tmp_path / "blobs" / sha[:2] / sha
    assert store.exists(sha)
    assert store.read_bytes(sha) == data
    with store.open(sha) as fh:
        assert fh.read(9) == b"HIERARCHY"
    assert _files(store.root) == [f"{sha[:2]}/{sha}"]  # no temporary left


def test_same_content_twice_keeps_one_blob(tmp_path):
    store = BlobStore(tmp_path)
    first = store.put_bytes(b"abc")
    second = store.put_file(io.BytesIO(b"abc"), chunk_bytes=1)
    assert first == second
    assert len(_files(tmp_path)) == 1


def test_stream_over_the_limit_raises_and_leaves_nothing(tmp_path):
    store = BlobStore(tmp_path)
    consumed = []

    def chunks():
        for i in range(10):
            consumed.append(i)
            yield b"x" * 100

    with pytest.raises(BlobTooLarge) as info:
        store.put_stream(chunks(), max_bytes=250)
    assert info.value.limit == 250 and info.value.received == 300
    assert "250 bytes" in str(info.value)
    assert consumed == [0, 1, 2]  # reading stopped at the chunk that crossed the limit
    assert _files(tmp_path) == []


def test_exactly_the_limit_is_accepted(tmp_path):
    store = BlobStore(tmp_path)
    sha, size = store.put_bytes(b"y" * 250, max_bytes=250)
    assert size == 250 and store.exists(sha)


def test_stream_failing_midway_leaves_no_partial_blob(tmp_path):
    store = BlobStore(tmp_path)
    data = b"z" * 200

    def broken():
        yield data[:100]
        raise ConnectionResetError("client went away")

    with pytest.raises(ConnectionResetError):
        store.put_stream(broken())
    assert _files(tmp_path) == []
    # neither the full content nor its first half got a final name
    assert not store.exists(hashlib.sha256(data).hexdigest())
    assert not store.exists(hashlib.sha256(data[:100]).hexdigest())


def test_blob_files_are_not_writable_by_others(tmp_path):
    store = BlobStore(tmp_path)
    sha, _ = store.put_bytes(b"content")
    mode = stat.S_IMODE(store.path(sha).stat().st_mode)
    assert mode & 0o022 == 0


def test_missing_blob_and_delete(tmp_path):
    store = BlobStore(tmp_path)
    sha, _ = store.put_bytes(b"to delete")
    assert store.delete(sha) is True
    assert store.delete(sha) is False
    assert not store.exists(sha)
    with pytest.raises(BlobNotFound):
        store.open(sha)


@pytest.mark.parametrize("bad", ["../../etc/passwd", "ABC", "a" * 63, "g" * 64, "A" * 64])
def test_path_refuses_anything_but_a_hex_digest(tmp_path, bad):
    with pytest.raises(ValueError, match="not a sha256"):
        BlobStore(tmp_path).path(bad)


def test_stale_temporaries_are_removed(tmp_path):
    store = BlobStore(tmp_path)
    (tmp_path / ".incoming-crashed").write_bytes(b"half")
    sha, _ = store.put_bytes(b"kept")
    assert store.remove_stale_temporaries() == 1
    assert _files(tmp_path) == [f"{sha[:2]}/{sha}"]


def test_blob_collection_deletes_nothing_while_a_backup_runs(tmp_path):
    """A backup copies the database, then the files it names: none may go in between."""
    import os
    import time

    from service.core.blobgc import BACKUP_MARKER_MAX_AGE_S, backup_running, collect_blobs

    store = BlobStore(tmp_path / "blobs")
    sha, _ = store.put_bytes(b"an unreferenced upload")

    class NoSession:  # the deferral happens before any database access
        def __getattr__(self, name):
            raise AssertionError(f"the collection touched the database ({name})")

    with backup_running(store) as marker:
        assert marker.exists()
        result = collect_blobs(NoSession(), store)
        assert (result.n_checked, result.n_deleted) == (0, 0)
        assert store.exists(sha)
        old = time.time() - BACKUP_MARKER_MAX_AGE_S - 1
        os.utime(marker, (old, old))  # a marker left by a backup that died no longer defers
        from service.core.blobgc import backups_running

        assert backups_running(store) == []
    assert not marker.exists()
