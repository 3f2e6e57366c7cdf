"""Segment search (issue 16): windows stored at ingestion, searched through /v1/search.

A take is chained from known synthetic motions (one skeleton, written as one BVH); the same
motions are also stored as clips of their own. Searching segments with one of them must return
its own range of the take as the best hit, under the Euclidean metric and under a model.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from kinemetric import synth
from service.api.app import create_app
from service.api.services.segments import NMS_IOU
from service.core.db.base import utcnow
from service.core.db.migrate import upgrade
from service.core.db.models import Clip, ClipWindow, ClipWindowSet
from service.core.db.repositories import CatalogRepository
from service.core.settings import Settings
from service.core.windows import WINDOW_SPEC
from tests.service.helpers import ADMIN_TOKEN, install_model, upload
from worker.jobs import ingest, reindex
from worker.loop import Worker

KINDS = ("walk", "squat", "wave", "jump", "kick")
PIECE_S = 4.0  # each motion's length in the take: a multiple of every window stride
FPS = 30.0


def _pieces() -> list[synth.SyntheticMotion]:
    n = int(PIECE_S * FPS)
    return [synth.generate(k, seed=5, n_frames=n, proportion_jitter=0.0) for k in KINDS]


def _take(pieces: list[synth.SyntheticMotion]) -> bytes:
    take = synth.SyntheticMotion(
        kind="take",
        skeleton=pieces[0].skeleton,
        rotations=np.concatenate([p.rotations for p in pieces]),
        root_position=np.concatenate([p.root_position for p in pieces]),
        fps=FPS,
    )
    return take.to_bvh().encode()


@pytest.fixture
def settings(database_url: str, tmp_path: Path) -> Settings:
    upgrade(database_url)
    return Settings(
        database_url=database_url,
        data_dir=tmp_path / "data",
        admin_token=ADMIN_TOKEN,
        embedded_worker=False,
        env="test",
        max_upload_bytes=8 << 20,
    )


@pytest.fixture
def app(settings: Settings):
    return create_app(settings)


@pytest.fixture
def client(app) -> Iterator[TestClient]:
    with TestClient(app) as c:
        yield c


def _work(app, handlers=None) -> None:
    worker = Worker(
        app.state.settings,
        app.state.session_factory,
        "w1",
        handlers=handlers or {"ingest": ingest.HANDLER},
    )
    while worker.run_once():
        pass


def _store(client, app, pieces: list[synth.SyntheticMotion], prefix: str = "") -> tuple:
    """Store the take of ``pieces`` and each piece as a clip; return (take id, piece ids)."""
    take = upload(client, _take(pieces), filename=f"{prefix}take.bvh").json()["id"]
    ids = [
        upload(client, p.to_bvh().encode(), filename=f"{prefix}{k}.bvh", label=k).json()["id"]
        for k, p in zip(KINDS, pieces, strict=True)
    ]
    _work(app)
    return take, ids


@pytest.fixture
def library(client, app):
    """The take and its five pieces stored as clips; returns (take id, piece ids)."""
    take, ids = _store(client, app, _pieces())
    for cid in (take, *ids):
        assert client.get(f"/v1/clips/{cid}").json()["status"] == "ready"
    return take, ids


def _segments(client, **body):
    r = client.post("/v1/search", json={"target": "segments", **body})
    assert r.status_code == 200, r.text
    return r.json()


def test_ingestion_stores_windows_that_stay_inside_their_clip(app, library):
    take, ids = library
    with app.state.session_factory() as session:
        sets = session.query(ClipWindowSet).all()
        rows = session.query(ClipWindow).all()
        durations = {c.id: c.duration_s for c in session.query(Clip).all()}
    by_clip = {s.clip_id for s in sets}
    assert len(by_clip) == 6  # every clip, the take and the pieces
    for s in sets:
        assert s.sha256 is not None and app.state.blobs.exists(s.sha256)
        assert s.n_windows == sum(1 for r in rows if r.clip_id == s.clip_id)
    for r in rows:  # a window never spans two clips: it lies inside its own
        assert 0.0 <= r.start_s < r.end_s <= durations[r.clip_id] + 1e-9
    take_windows = [r for r in rows if durations[r.clip_id] == pytest.approx(PIECE_S * 5)]
    assert {r.scale_s for r in take_windows} == set(WINDOW_SPEC.scales_s)  # all fit in 20 s


@pytest.mark.parametrize("metric", ["euclidean", "learned"])
def test_each_piece_finds_its_own_range_of_the_take(client, app, library, metric):
    take, ids = library
    if metric == "learned":
        # the Euclidean scale and a random projection that keeps distances (64 dims)
        scale = app.state.index.current().feature_scale
        w = np.random.default_rng(0).standard_normal((64, scale.shape[0])) / 8.0
        install_model(app, w, scale, descriptor="motion@1")
    for i, cid in enumerate(ids):
        body = _segments(client, clip_id=cid, k=5, metric=metric)
        assert body["target"] == "segments" and body["metric"] == metric
        assert body["query"] == {"clip_id": cid}
        assert body["clips_without_windows"] == 0 and body["windows"] > 0
        best = body["results"][0]
        assert best["clip_id"] == take, (KINDS[i], body["results"][:3])
        assert best["start_s"] == pytest.approx(i * PIECE_S, abs=0.05)
        assert best["end_s"] == pytest.approx((i + 1) * PIECE_S, abs=0.05)
        assert best["distance"] < body["results"][1]["distance"]
        assert cid not in {h["clip_id"] for h in body["results"]}  # exclude_self
        if metric == "learned":
            assert body["model_version"] == 1


def test_hits_of_one_take_do_not_overlap_much(client, library):
    take, ids = library
    from kinemetric.features.windows import temporal_iou

    body = _segments(client, clip_id=ids[1], k=20, label=None, exclude_self=True, refine=False)
    hits = body["results"]
    # a 4 s query meets the windows of a near scale only (4 s), one per moment: fewer than k
    assert 5 <= len(hits) < 20
    assert all(h["end_s"] - h["start_s"] == pytest.approx(PIECE_S) for h in hits)
    d = [h["distance"] for h in hits]
    assert d == sorted(d)
    for i, a in enumerate(hits):
        for b in hits[:i]:
            if a["clip_id"] == b["clip_id"]:
                iou = temporal_iou(a["start_s"], a["end_s"], b["start_s"], b["end_s"])
                assert float(iou) <= NMS_IOU


def test_a_range_of_the_take_finds_itself_and_its_clip(client, library):
    take, ids = library
    start, end = 2 * PIECE_S, 3 * PIECE_S  # the wave
    body = _segments(client, clip_id=take, start_s=start, end_s=end, k=3, exclude_self=False)
    assert body["query"] == {"clip_id": take, "start_s": start, "end_s": end}
    # the range's own window, computed as the stored ones were
    best = body["results"][0]
    assert (best["clip_id"], best["start_s"], best["end_s"]) == (take, start, end)
    assert best["distance"] == pytest.approx(0.0, abs=1e-4)
    body = _segments(client, clip_id=take, start_s=start, end_s=end, k=3)  # exclude_self
    assert body["results"][0]["clip_id"] == ids[2]
    for h in body["results"]:
        if h["clip_id"] == take:
            assert h["end_s"] <= start or h["start_s"] >= end


def test_range_queries_parse_a_take_once_and_compute_only_their_frames(
    client, library, monkeypatch
):
    import kinemetric.features.windows as library_windows
    import service.api.services.segments as segments
    import service.core.windows as windows
    from service.core.refine import FramesCache

    take, _ = library
    parsed, computed = [], []
    real_parse, real_compute = windows.take_frames, library_windows.range_vectors

    def parse(*args, **kwargs):
        parsed.append(kwargs["name"])
        return real_parse(*args, **kwargs)

    def compute(positions, *args, **kwargs):
        computed.append(positions.shape[0])
        return real_compute(positions, *args, **kwargs)

    monkeypatch.setattr(segments, "_FRAMES", FramesCache())
    monkeypatch.setattr(windows, "take_frames", parse)
    monkeypatch.setattr(library_windows, "range_vectors", compute)
    first = _segments(client, clip_id=take, start_s=16.0, end_s=20.0, k=3)
    second = _segments(client, clip_id=take, start_s=4.0, end_s=8.0, k=3)
    assert parsed == ["take"]  # the second range reads the parsed frames kept from the first
    assert computed == [int(4 * FPS)] * 2  # the range's frames, not the take's up to its end
    assert first["results"] and second["results"]


def test_label_filter_and_upload_query(client, library):
    take, ids = library
    body = _segments(client, clip_id=ids[0], label="squat", k=3)
    assert {h["clip_id"] for h in body["results"]} == {ids[1]}
    piece = _pieces()[3].to_bvh().encode()
    r = client.post(
        "/v1/search/upload",
        files={"file": ("jump.bvh", piece, "application/octet-stream")},
        data={"target": "segments", "k": "2", "metric": "euclidean"},
    )
    assert r.status_code == 200, r.text
    hits = r.json()["results"]
    assert r.json()["query"] == {"name": "jump"}
    assert {hits[0]["clip_id"], hits[1]["clip_id"]} == {take, ids[3]}
    take_hit = next(h for h in hits if h["clip_id"] == take)
    assert take_hit["start_s"] == pytest.approx(3 * PIECE_S, abs=0.05)


def test_deleting_a_clip_removes_its_windows_from_answers_and_its_blob(client, app, library):
    take, ids = library
    with app.state.session_factory() as session:
        clip = session.query(Clip).filter_by(public_id=take).one()
        sha = session.get(ClipWindowSet, (clip.id, "motion@1")).sha256
    assert app.state.blobs.exists(sha)
    admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    r = client.post("/v1/admin/blobs/gc?grace_s=0", headers=admin)
    assert r.status_code == 200 and r.json()["deleted"] == 0, r.text  # a live clip's windows
    assert app.state.blobs.exists(sha)
    assert client.delete(f"/v1/clips/{take}").status_code == 204
    body = _segments(client, clip_id=ids[0], k=10)
    assert take not in {h["clip_id"] for h in body["results"]}
    assert not app.state.blobs.exists(sha)


def test_clips_without_windows_are_counted_and_a_reindex_computes_them(client, app, library):
    take, ids = library
    with app.state.session_factory() as session, session.begin():
        session.query(ClipWindow).delete()
        session.query(ClipWindowSet).delete()  # as a database upgraded from before issue 16
        CatalogRepository(session).bump(now=utcnow())
    body = _segments(client, clip_id=ids[0])
    assert body["results"] == [] and body["clips_without_windows"] == 6
    assert client.post("/v1/search", json={"clip_id": ids[0]}).status_code == 200  # clips ok
    admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    r = client.post("/v1/admin/reindex", headers=admin)
    assert r.status_code == 202, r.text
    assert r.json()["clips"] == 0 and r.json()["windows"] == 6
    _work(app, {"reindex": reindex.HANDLER, "ingest": ingest.HANDLER})
    job = client.get(f"/v1/jobs/{r.json()['job_id']}").json()
    assert job["status"] == "done", job
    assert job["message"].startswith("6/6 ready clips have motion@1 vectors and windows")
    body = _segments(client, clip_id=ids[0])
    assert body["clips_without_windows"] == 0 and body["results"][0]["clip_id"] == take


BAD_RANGES = [
    ({"start_s": 1.0}, "start_s and end_s go together"),
    ({"start_s": 3.0, "end_s": 2.0}, "end_s: must be after start_s"),
    ({"start_s": 2.0, "end_s": 2.0}, "end_s: must be after start_s"),
    ({"start_s": -1.0, "end_s": 2.0}, "start_s: must be >= 0"),
    ({"start_s": 0.0, "end_s": 500.0}, "past the end of clip"),
    ({"start_s": 30.0, "end_s": 31.0}, "not inside clip"),
    ({"start_s": 0.0, "end_s": 1e300}, "past the end of clip"),
    ({"start_s": 1e300, "end_s": 1e301}, "not inside clip"),
    ({"start_s": 1.0, "end_s": 1.01}, "needs at least 2"),
    ({"start_s": 0.0, "end_s": "soon"}, "end_s"),
]


def test_bad_ranges_non_finite_values_and_unknown_targets_are_422(client, library):
    take, _ = library
    for extra, needle in BAD_RANGES:
        r = client.post("/v1/search", json={"clip_id": take, "target": "segments", **extra})
        assert r.status_code == 422, (extra, r.text)
        assert needle in r.json()["detail"], (extra, r.json()["detail"])
    for raw in (
        b'{"clip_id": "%s", "target": "segments", "start_s": NaN, "end_s": 2}',
        b'{"clip_id": "%s", "target": "segments", "start_s": 0, "end_s": Infinity}',
        b'{"clip_id": "%s", "target": "segments", "start_s": 0, "end_s": 1e999}',
        b'{"clip_id": "%s", "target": "moments"}',
        b'{"clip_id": "%s", "start_s": 0, "end_s": 2}',
    ):
        body = raw % take.encode()
        r = client.post("/v1/search", content=body, headers={"Content-Type": "application/json"})
        assert r.status_code == 422, (body, r.text)
        assert isinstance(r.json()["detail"], str)
    r = client.post(
        "/v1/search/upload",
        files={"file": ("a.bvh", _pieces()[0].to_bvh().encode(), "application/octet-stream")},
        data={"target": "everything"},
    )
    assert r.status_code == 422 and "target" in r.json()["detail"]


def test_skeleton_frames_of_a_segment(client, library):
    take, _ = library
    whole = client.get(f"/v1/clips/{take}/skeleton").json()
    assert whole["start_s"] == 0.0 and whole["clip_duration_s"] == pytest.approx(5 * PIECE_S)
    r = client.get(f"/v1/clips/{take}/skeleton", params={"start_s": 4, "end_s": 8})
    assert r.status_code == 200, r.text
    seg = r.json()
    assert seg["start_s"] == 4.0 and seg["duration_s"] == pytest.approx(PIECE_S)
    assert seg["clip_duration_s"] == pytest.approx(5 * PIECE_S)
    assert len(seg["frames"]) == int(PIECE_S * FPS)
    assert seg["frames"][0] == whole["frames"][int(4 * FPS)]  # the take's frame at 4 s
    for params, needle in (
        ({"start_s": 4}, "go together"),
        ({"start_s": 8, "end_s": 4}, "start_s < end_s"),
        ({"start_s": 0, "end_s": 50}, "not inside the clip"),
        ({"start_s": 0, "end_s": "inf"}, "end_s"),
        ({"start_s": 1, "end_s": 1.02}, "at least 2"),
    ):
        r = client.get(f"/v1/clips/{take}/skeleton", params=params)
        assert r.status_code == 422 and needle in r.json()["detail"], (params, r.text)


def test_clip_search_features_segment_search_does_not_take_are_422(client, library):
    take, ids = library
    for extra in (
        {"positive": [ids[0]]},
        {"clip_id": take, "filter": {"labels": ["walk"]}},
        {"clip_id": take, "offset": 10},
        {"clip_id": take, "explain": True},
    ):
        r = client.post("/v1/search", json={"target": "segments", **extra})
        assert r.status_code == 422, (extra, r.text)
        assert "segments" in r.json()["detail"] or "clip_id" in r.json()["detail"], r.text
    r = client.post("/v1/search/batch", json={"queries": [{"clip_id": take, "target": "segments"}]})
    assert r.status_code == 422 and "queries[0]" in r.json()["detail"], r.text


def test_a_segment_search_takes_the_query_clip_by_name(client, library):
    take, _ = library
    body = {"target": "segments", "start_s": 4, "end_s": 8, "metric": "euclidean"}
    by_id = client.post("/v1/search", json={**body, "clip_id": take})
    by_name = client.post("/v1/search", json={**body, "clip_name": "take"})
    assert by_name.status_code == 200, by_name.text
    assert by_name.json()["results"] == by_id.json()["results"]
    query = {"clip_id": take, "clip_name": "take", "start_s": 4.0, "end_s": 8.0}
    assert by_name.json()["query"] == query
    r = client.post("/v1/search", json={"target": "segments", "clip_name": "no such take"})
    assert r.status_code == 404 and "no live clip is named" in r.json()["detail"], r.text


def test_a_filter_or_exclude_self_meets_the_nearest_scale_the_other_windows_have(
    client, app, library
):
    """The scale nearest to the query is chosen among the windows the filters leave.

    A 20 s take meets the 16 s windows, which only the take has: with ``label`` keeping the 4 s
    walk, the answer must be the walk's nearest scale, not nothing. Likewise a clip shorter than
    every scale is the only clip of its own scale: ``exclude_self`` must not leave it empty.
    """
    take, ids = library
    body = _segments(client, clip_id=take, label="walk", k=3)
    assert [h["clip_id"] for h in body["results"]] == [ids[0]], body
    hit = body["results"][0]
    assert (hit["start_s"], hit["end_s"]) == (0.0, PIECE_S)  # its longest window, the whole
    short = synth.generate("wave", seed=7, n_frames=10, proportion_jitter=0.0).to_bvh().encode()
    r = client.post(
        "/v1/search/upload",
        files={"file": ("wave.bvh", short, "application/octet-stream")},
        data={"target": "segments", "k": "3", "metric": "euclidean", "label": "kick"},
    )
    assert r.status_code == 200, r.text
    assert {h["clip_id"] for h in r.json()["results"]} == {ids[4]}, r.text
    short_id = upload(client, short, filename="wave_short.bvh").json()["id"]
    _work(app)
    body = _segments(client, clip_id=short_id, k=3)  # 0.33 s: one window, of its own length
    assert len(body["results"]) == 3, body
    assert short_id not in {h["clip_id"] for h in body["results"]}
    assert all(h["end_s"] - h["start_s"] == pytest.approx(1.0) for h in body["results"])


def test_a_segment_hit_whose_file_is_gone_is_404_not_500(client, app, library):
    """The player's request for a hit's frames, when the clip's file is missing (or the clip is
    being deleted between reading its row and its file), is a 404 naming the clip."""
    take, ids = library
    with app.state.session_factory() as session:
        sha = session.query(Clip).filter_by(public_id=take).one().sha256
    app.state.blobs.delete(sha)
    for params in ({"start_s": 4, "end_s": 8}, {}):
        r = client.get(f"/v1/clips/{take}/skeleton", params=params)
        assert r.status_code == 404, r.text
        assert take in r.json()["detail"] and "missing" in r.json()["detail"], r.text
    r = client.post(
        "/v1/search", json={"clip_id": take, "target": "segments", "start_s": 4, "end_s": 8}
    )
    assert r.status_code == 404 and "missing" in r.json()["detail"], r.text
    assert _segments(client, clip_id=ids[0])["results"]  # the stored windows still answer


def test_a_range_query_that_runs_out_of_memory_is_413(client, library, monkeypatch):
    take, _ = library
    import kinemetric.features.windows as windows

    def too_big(*args, **kwargs):
        raise MemoryError

    monkeypatch.setattr(windows, "range_vectors", too_big)  # what range_vector_of calls
    r = client.post(
        "/v1/search", json={"clip_id": take, "target": "segments", "start_s": 0, "end_s": 16}
    )
    assert r.status_code == 413, r.text
    assert "memory" in r.json()["detail"] and "shorter range" in r.json()["detail"], r.text


def test_a_reindex_computes_again_the_windows_whose_blob_is_lost(client, app, settings, library):
    """A window blob lost from the store (a disk restored without it) leaves its clip out of
    segment answers, counted in ``clips_without_windows``; the reindex, which that count names as
    the remedy, computes those windows again from the clip's file."""
    take, ids = library
    with app.state.session_factory() as session:
        clip = session.query(Clip).filter_by(public_id=take).one()
        sha = session.get(ClipWindowSet, (clip.id, "motion@1")).sha256
    assert app.state.blobs.delete(sha)
    with TestClient(create_app(settings)) as fresh:  # a restarted replica reads the blobs again
        body = _segments(fresh, clip_id=ids[0])
        assert body["clips_without_windows"] == 1 and take not in {
            h["clip_id"] for h in body["results"]
        }
    admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    r = client.post("/v1/admin/reindex", headers=admin)
    assert r.status_code == 202, r.text
    _work(app, {"reindex": reindex.HANDLER, "ingest": ingest.HANDLER})
    job = client.get(f"/v1/jobs/{r.json()['job_id']}").json()
    assert job["status"] == "done", job
    assert app.state.blobs.exists(sha)  # the same vectors, so the same content address
    with TestClient(create_app(settings)) as fresh:
        body = _segments(fresh, clip_id=ids[0])
        assert body["clips_without_windows"] == 0 and body["results"][0]["clip_id"] == take


# A take whose pieces are off the window grid: 3.7 s and 3.4 s long, so the second piece starts
# at frame 111 (the 2.83 s windows start every 21 frames, the 4 s ones every 30).
OFF_S = (3.7, 3.4, 3.7, 3.4, 3.7)


def _off_grid_pieces() -> list[synth.SyntheticMotion]:
    return [
        synth.generate(k, seed=7, n_frames=int(round(s * FPS)), proportion_jitter=0.0)
        for k, s in zip(KINDS, OFF_S, strict=True)
    ]


@pytest.fixture
def off_grid(client, app):
    """The off-grid take and its pieces as clips of their own; returns (take id, piece ids)."""
    return _store(client, app, _off_grid_pieces(), prefix="off_")


def test_refined_hits_are_closer_to_the_true_range_than_the_grid(client, off_grid):
    from kinemetric.features.windows import temporal_iou

    take, ids = off_grid
    bounds = np.concatenate([[0.0], np.cumsum(OFF_S)])

    def best_iou(hits: list[dict], true: tuple[float, float]) -> float:
        ious = [float(temporal_iou(h["start_s"], h["end_s"], *true))
                for h in hits if h["clip_id"] == take]  # fmt: skip
        return max(ious, default=0.0)

    grid_iou, fine_iou = [], []
    for i, cid in enumerate(ids):
        grid = _segments(client, clip_id=cid, k=5, refine=False)
        fine = _segments(client, clip_id=cid, k=5, refine=True, refine_candidates=5)
        assert grid["refined"] == 0 and 1 <= fine["refined"] <= 5
        true = (bounds[i], bounds[i + 1])
        grid_iou.append(best_iou(grid["results"], true))
        fine_iou.append(best_iou(fine["results"], true))
        assert fine_iou[-1] >= grid_iou[-1] - 1e-9, (KINDS[i], grid["results"], fine["results"])
        assert fine["results"][0]["distance"] <= grid["results"][0]["distance"] + 1e-6
        d = [h["distance"] for h in fine["results"]]
        assert d == sorted(d)
    # Off the grid, the refined ranges are clearly closer (measured: mean best IoU 0.64 -> 0.74).
    assert np.mean(fine_iou) > np.mean(grid_iou) + 0.05, (grid_iou, fine_iou)
    assert sum(f > g + 0.1 for f, g in zip(fine_iou, grid_iou, strict=True)) >= 2


def test_refine_works_for_ranges_and_uploads_and_keeps_out_of_the_query_range(client, off_grid):
    take, ids = off_grid
    start, end = 3.7, 7.1  # the squat's range of the take
    body = _segments(client, clip_id=take, start_s=start, end_s=end, k=5, refine=True)
    assert body["refined"] >= 1
    for h in body["results"]:  # exclude_self: no refined range reaches into the query range
        if h["clip_id"] == take:
            assert h["end_s"] <= start + 1e-9 or h["start_s"] >= end - 1e-9, h
    piece = _off_grid_pieces()[1].to_bvh().encode()
    r = client.post(
        "/v1/search/upload",
        files={"file": ("squat.bvh", piece, "application/octet-stream")},
        data={"target": "segments", "k": "3", "metric": "euclidean", "refine": "true",
              "refine_candidates": "4"},
    )  # fmt: skip
    assert r.status_code == 200, r.text
    assert 1 <= r.json()["refined"] <= 4
    hit = next(h for h in r.json()["results"] if h["clip_id"] == take)
    assert hit["start_s"] == pytest.approx(start, abs=0.15)
    assert hit["end_s"] == pytest.approx(end, abs=0.15)


def test_bad_refine_values_are_422(client, off_grid):
    take, _ = off_grid
    for extra, needle in (
        ({"refine": "maybe"}, "refine"),
        ({"refine_candidates": 0}, "refine_candidates"),
        ({"refine_candidates": 51}, "refine_candidates"),
        ({"refine_candidates": 2.5}, "refine_candidates"),
        ({"refine": True, "target": "clips"}, "needs target 'segments'"),
        ({"refine_candidates": 5, "target": "clips"}, "needs target 'segments'"),
    ):
        r = client.post("/v1/search", json={"clip_id": take, "target": "segments", **extra})
        assert r.status_code == 422, (extra, r.text)
        assert needle in r.json()["detail"], (extra, r.json()["detail"])
    for data, needle in (
        ({"target": "segments", "refine_candidates": "99"}, "refine_candidates"),
        ({"target": "clips", "refine": "true"}, "needs target 'segments'"),
    ):
        r = client.post(
            "/v1/search/upload",
            files={"file": ("a.bvh", _pieces()[0].to_bvh().encode(), "application/octet-stream")},
            data=data,
        )
        assert r.status_code == 422 and needle in r.json()["detail"], (data, r.text)


def test_a_new_snapshot_warms_the_window_index_its_predecessor_had(
    client, app, library, monkeypatch
):
    import service.core.index as index_module

    take, ids = library
    monkeypatch.setattr(index_module, "WARM_MIN_WINDOWS", 1)  # the library's windows count
    index = app.state.index
    _segments(client, clip_id=ids[0], metric="euclidean")  # builds this snapshot's windows
    before = index.peek()
    assert "euclidean" in before.built_windows()
    r = client.patch(f"/v1/clips/{ids[1]}", json={"label": "squat2"})  # a new catalog version
    assert r.status_code == 200, r.text
    client.post("/v1/search", json={"clip_id": ids[0], "metric": "euclidean"})  # clip search
    after = index.peek()
    assert after is not before and index.warming is not None
    index.warming.join(timeout=60)
    assert "euclidean" in after.built_windows()  # built without a segment search asking
    assert _segments(client, clip_id=ids[0], metric="euclidean")["results"]
    monkeypatch.setattr(index_module, "WARM_MIN_WINDOWS", 10**9)  # small indexes: on demand
    client.patch(f"/v1/clips/{ids[1]}", json={"label": "squat"})
    index.warming = None
    client.post("/v1/search", json={"clip_id": ids[0], "metric": "euclidean"})
    assert index.warming is None and "euclidean" not in index.peek().built_windows()


def test_refine_fetches_k_plus_candidates_and_survives_lost_or_scarce_frames(
    client, off_grid, monkeypatch, caplog
):
    import service.api.services.segments as segments
    import service.core.windows as windows
    from service.core.db.repositories import ClipRepository
    from service.core.refine import FramesCache
    from service.core.window_index import WindowIndex

    take, ids = off_grid
    asked: list[int] = []
    real_search = WindowIndex.search

    def search(self, vector, k, **kwargs):
        asked.append(k)
        return real_search(self, vector, k, **kwargs)

    monkeypatch.setattr(WindowIndex, "search", search)
    _segments(client, clip_id=ids[1], k=5, refine=True, refine_candidates=7)
    assert asked == [12]  # k + candidates: the second suppression still finds k

    def scarce(*args, **kwargs):
        raise MemoryError

    monkeypatch.setattr(segments, "_FRAMES", FramesCache())
    monkeypatch.setattr(windows, "take_frames", scarce)
    with caplog.at_level("WARNING", logger="service.api.services.segments"):
        body = _segments(client, clip_id=ids[1], k=5, refine=True)
    assert body["refined"] == 0 and len(body["results"]) == 5
    assert "out of memory" in caplog.text
    caplog.clear()
    monkeypatch.setattr(ClipRepository, "get_many_by_public_id", lambda self, ids: {})
    with caplog.at_level("WARNING", logger="service.api.services.segments"):
        body = _segments(client, clip_id=ids[1], k=5, refine=True)
    assert body["refined"] == 0 and "the clip was deleted" in caplog.text


def test_refine_candidates_without_refine_is_422(client, off_grid):
    take, _ = off_grid
    for extra in ({"refine_candidates": 5}, {"refine": False, "refine_candidates": 5}):
        r = client.post("/v1/search", json={"clip_id": take, "target": "segments", **extra})
        assert r.status_code == 422, (extra, r.text)
        assert "refine_candidates" in r.json()["detail"] and "refine: true" in r.json()["detail"]
    r = client.post(
        "/v1/search/upload",
        files={"file": ("a.bvh", _pieces()[0].to_bvh().encode(), "application/octet-stream")},
        data={"target": "segments", "refine_candidates": "5"},
    )
    assert r.status_code == 422 and "refine_candidates" in r.json()["detail"], r.text


def test_a_lost_skeleton_file_is_found_before_kept_frames_hide_it() -> None:
    from service.api.services.segments import _QueryClip, _take_of
    from service.core.blobstore import BlobNotFound

    class Store:
        def exists(self, sha: str) -> bool:
            return sha != "asf"

    clip = _QueryClip("c_1", "walk", "amc", "amc", "asf", 1.0)
    with pytest.raises(BlobNotFound):
        _take_of(Store(), clip, "motion@1", None)  # type: ignore[arg-type]


def test_a_window_index_is_reused_across_snapshots_no_segment_search_used(client, app, library):
    # Two catalog changes between segment searches: the second new snapshot gets the first's
    # unused seed (before, it got nothing and embedded every window again).
    take, ids = library
    index = app.state.index
    _segments(client, clip_id=ids[0], metric="euclidean")
    built = index.peek().built_windows()["euclidean"]
    for label in ("squat2", "squat"):
        assert client.patch(f"/v1/clips/{ids[1]}", json={"label": label}).status_code == 200
        client.post("/v1/search", json={"clip_id": ids[0], "metric": "euclidean"})
        assert index.peek().unused_window_seed()["euclidean"] is built
    assert _segments(client, clip_id=ids[0], metric="euclidean")["results"]


def test_a_query_range_longer_than_four_longest_windows_is_422(client, library, monkeypatch):
    import service.api.services.segments as segments

    take, _ = library
    assert segments.MAX_RANGE_S == 4 * 16.0
    monkeypatch.setattr(segments, "MAX_RANGE_S", 6.0)  # the library's take lasts 20 s
    r = client.post("/v1/search", json={"target": "segments", "clip_id": take, "start_s": 0,
                                        "end_s": 8})  # fmt: skip
    assert r.status_code == 422, r.text
    assert "a query range lasts at most 6 s" in r.json()["detail"], r.text
    assert _segments(client, clip_id=take, start_s=0, end_s=6)["results"]
