"""Filters, pages and batches of /v1/search, and the same filters on GET /v1/clips."""

from __future__ import annotations

import json
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

from kinemetric.synth import generate
from service.core.db.base import utcnow
from service.core.db.repositories import CatalogRepository, ClipRepository
from tests.service.helpers import N_FEATURES, bvh_bytes, install_model, make_ready, upload

T0 = datetime(2026, 3, 1, 12, 0, tzinfo=UTC)
#        label    name          format  fps    duration joints
ROWS = [
    ("walk", "Walk_slow", "bvh", 30.0, 2.0, 22),
    ("walk", "walk_fast", "bvh", 30.0, 4.0, 22),
    ("walk", "WALK_back", "amc", 120.0, 6.0, 31),
    ("run", "run_a", "amc", 120.0, 1.0, 31),
    ("run", "Run_b", "c3d", 100.0, 3.0, 40),
    ("kick", "kick_front", "amc", 120.0, 2.5, 31),
    ("kick", "kick_side", "bvh", 30.0, 8.0, 22),
    (None, "idle_1", "joints", 60.0, 5.0, 15),
    (None, "idle_2", "bvh", 30.0, 0.5, 22),
    ("jump", "jump_up", "c3d", 100.0, 1.5, 40),
]


@pytest.fixture
def library(client, app):
    """Ten ready clips with known metadata; returns (ids, rows)."""
    rng = np.random.default_rng(11)
    vgpd = rng.random((len(ROWS), N_FEATURES))
    ids = []
    for i, (label, name, *_rest) in enumerate(ROWS):
        fields = {"label": label} if label else {}
        clip = upload(client, bvh_bytes(200 + i), filename=f"{name}.bvh", **fields).json()
        make_ready(app, clip["id"], vgpd[i])
        ids.append(clip["id"])
    with app.state.session_factory() as session, session.begin():
        repo = ClipRepository(session)
        for i, (_label, _name, fmt, fps, dur, joints) in enumerate(ROWS):
            clip = repo.get_by_public_id(ids[i])
            clip.format, clip.fps, clip.duration_s = fmt, fps, dur
            clip.skeleton = {"source_joints": joints, "mapped": {"root": "Hips"}}
            clip.created_at = T0 + timedelta(hours=i)
        CatalogRepository(session).bump(now=utcnow())
    return ids, ROWS


def _matches(row, i, flt) -> bool:
    label, name, fmt, fps, dur, joints = row
    created = T0 + timedelta(hours=i)
    checks = {
        "labels": lambda v: label in v,
        "unlabeled": lambda v: (label is None) == v,
        "formats": lambda v: fmt in v,
        "source_joints": lambda v: joints in v,
        "min_duration_s": lambda v: dur >= v,
        "max_duration_s": lambda v: dur <= v,
        "min_fps": lambda v: fps >= v,
        "max_fps": lambda v: fps <= v,
        "name_contains": lambda v: v.lower() in name.lower(),
        "created_after": lambda v: created > datetime.fromisoformat(v),
        "created_before": lambda v: created < datetime.fromisoformat(v),
    }
    return all(checks[key](value) for key, value in flt.items())


FILTERS = [
    {"labels": ["walk", "kick"]},
    {"unlabeled": True},
    {"unlabeled": False},
    {"formats": ["amc", "c3d"]},
    {"source_joints": [31]},
    {"min_duration_s": 2.0, "max_duration_s": 5.0},
    {"min_fps": 100.0},
    {"max_fps": 60.0},
    {"name_contains": "WALK"},
    {"created_after": (T0 + timedelta(hours=4)).isoformat()},
    {"created_before": (T0 + timedelta(hours=3)).isoformat()},
    {"labels": ["walk", "run", "kick"], "formats": ["bvh", "amc"], "max_duration_s": 4.5},
]


def _ranking(client, clip_id, **body):
    r = client.post("/v1/search", json={"clip_id": clip_id, "k": 1000, **body})
    assert r.status_code == 200, r.text
    return [h["clip_id"] for h in r.json()["results"]]


@pytest.mark.parametrize("metric", ["euclidean", "learned"])
def test_every_filter_kind_keeps_the_k_best_matching_clips(client, app, library, metric):
    ids, rows = library
    if metric == "learned":
        rng = np.random.default_rng(3)
        install_model(app, rng.standard_normal((5, N_FEATURES)), rng.random(N_FEATURES))
    full = _ranking(client, ids[0], metric=metric)  # every other clip, nearest first
    for flt in FILTERS:
        matching = {ids[i] for i, row in enumerate(rows) if _matches(row, i, flt)}
        assert 0 < len(matching - {ids[0]}) < len(ids) - 1, flt  # the case tests something
        want = [c for c in full if c in matching]
        for k in (1, 2, 1000):
            got = client.post(
                "/v1/search", json={"clip_id": ids[0], "k": k, "metric": metric, "filter": flt}
            ).json()
            assert [h["clip_id"] for h in got["results"]] == want[:k], flt


def test_unknown_label_is_422_with_the_closest_labels(client, library):
    ids, _ = library
    r = client.post("/v1/search", json={"clip_id": ids[0], "filter": {"labels": ["wlak"]}})
    assert r.status_code == 422
    assert r.json()["detail"] == "filter.labels: no clip is labeled 'wlak'; closest labels: 'walk'"
    r = client.post("/v1/search", json={"clip_id": ids[0], "filter": {"labels": ["run", "zzz"]}})
    assert r.status_code == 422 and "'zzz'; closest labels: '" in r.json()["detail"]
    # the v1 label keeps its meaning: an unknown one matches nothing
    r = client.post("/v1/search", json={"clip_id": ids[0], "label": "wlak"})
    assert r.status_code == 200 and r.json()["results"] == []


def test_filters_matching_nothing_answer_empty_results(client, library):
    ids, _ = library
    for flt in (
        {"labels": ["jump"], "formats": ["bvh"]},
        {"min_duration_s": 100.0},
        {"name_contains": "no such name"},
    ):
        r = client.post("/v1/search", json={"clip_id": ids[0], "filter": flt})
        assert r.status_code == 200 and r.json()["results"] == [], flt
    r = client.post(
        "/v1/search", json={"clip_id": ids[0], "label": "run", "filter": {"labels": ["walk"]}}
    )
    assert r.status_code == 200 and r.json()["results"] == []


@pytest.mark.parametrize(
    ("flt", "words"),
    [
        ({"colour": "red"}, "filter.colour: Extra inputs are not permitted"),
        ({"min_fps": 60, "max_fps": 30}, "min_fps=60.0 > max_fps=30.0: the range is reversed"),
        ({"min_duration_s": 5, "max_duration_s": 1}, "the range is reversed"),
        (
            {"created_after": "2026-03-02T00:00:00Z", "created_before": "2026-03-01T00:00:00Z"},
            "the range is reversed",
        ),
        ({"min_fps": -1}, "filter.min_fps"),
        ({"labels": []}, "filter.labels"),
        ({"labels": ["walk"] * 257}, "filter.labels"),
        ({"labels": ["wa\x00lk"]}, "control characters"),
        ({"name_contains": "a\x00"}, "control characters"),
        ({"labels": ["walk"], "unlabeled": True}, "exclude each other"),
        ({"formats": ["mp4"]}, "filter.formats.0"),
        ({"source_joints": [0]}, "filter.source_joints.0"),
        ({"created_after": "yesterday"}, "filter.created_after"),
        ("walk", "filter"),
    ],
)
def test_bad_filters_are_422_naming_the_problem(client, library, flt, words):
    ids, _ = library
    r = client.post("/v1/search", json={"clip_id": ids[0], "filter": flt})
    assert r.status_code == 422, r.text
    assert words in r.json()["detail"]


def test_nan_and_inf_in_a_filter_are_422(client, library):
    ids, _ = library
    for value in ("NaN", "Infinity", "-Infinity"):
        body = f'{{"clip_id": "{ids[0]}", "filter": {{"max_duration_s": {value}}}}}'
        r = client.post("/v1/search", content=body, headers={"Content-Type": "application/json"})
        assert r.status_code == 422 and "max_duration_s" in r.json()["detail"], value


def test_pages_by_offset_and_cursor_concatenate_to_one_big_k(client, library):
    ids, _ = library
    flt = {"unlabeled": False}
    big = client.post("/v1/search", json={"clip_id": ids[1], "k": 1000, "filter": flt}).json()
    want = [h["clip_id"] for h in big["results"]]
    assert len(want) == 7 and big["offset"] == 0 and big["next_cursor"] is None
    by_offset = []
    for offset in range(0, 9, 3):
        page = client.post(
            "/v1/search", json={"clip_id": ids[1], "k": 3, "filter": flt, "offset": offset}
        ).json()
        assert page["offset"] == offset
        by_offset += [h["clip_id"] for h in page["results"]]
    assert by_offset == want
    by_cursor, cursor, pages = [], None, 0
    while True:
        body = {"clip_id": ids[1], "k": 3, "filter": flt}
        if cursor:
            body["cursor"] = cursor
        page = client.post("/v1/search", json=body).json()
        by_cursor += [(h["clip_id"], h["distance"]) for h in page["results"]]
        pages += 1
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert [c for c, _ in by_cursor] == want and pages == 3
    assert [d for _, d in by_cursor] == [h["distance"] for h in big["results"]]


def test_a_cursor_refuses_another_model_and_another_query(client, app, library):
    ids, _ = library
    first = client.post("/v1/search", json={"clip_id": ids[0], "k": 2}).json()
    assert first["model_version"] is None and first["next_cursor"]
    cursor = first["next_cursor"]
    r = client.post("/v1/search", json={"clip_id": ids[1], "k": 2, "cursor": cursor})
    assert r.status_code == 422 and "another query" in r.json()["detail"]
    r = client.post(
        "/v1/search", json={"clip_id": ids[0], "k": 2, "cursor": cursor, "filter": {"max_fps": 60}}
    )
    assert r.status_code == 422 and "another query" in r.json()["detail"]
    r = client.post("/v1/search", json={"clip_id": ids[0], "k": 2, "cursor": cursor, "offset": 2})
    assert r.status_code == 422 and "offset or cursor" in r.json()["detail"]
    r = client.post("/v1/search", json={"clip_id": ids[0], "k": 2, "cursor": "bm90IGEgY3Vyc29y"})
    assert r.status_code == 422 and "cursor is not valid" in r.json()["detail"]
    second = client.post("/v1/search", json={"clip_id": ids[0], "k": 2, "cursor": cursor})
    assert second.status_code == 200 and second.json()["offset"] == 2
    rng = np.random.default_rng(4)
    version = install_model(app, rng.standard_normal((3, N_FEATURES)), rng.random(N_FEATURES))
    r = client.post("/v1/search", json={"clip_id": ids[0], "k": 2, "cursor": cursor})
    assert r.status_code == 409
    assert f"model None, now {version}" in r.json()["detail"]


def test_the_paging_window_is_10000(client, library):
    ids, _ = library
    r = client.post("/v1/search", json={"clip_id": ids[0], "k": 1000, "offset": 9001})
    assert r.status_code == 422 and "offset + k must be at most 10,000" in r.json()["detail"]
    r = client.post("/v1/search", json={"clip_id": ids[0], "k": 1000, "offset": 9000})
    assert r.status_code == 200 and r.json()["results"] == []
    r = client.post("/v1/search", json={"clip_id": ids[0], "offset": 10_000})
    assert r.status_code == 422 and "offset" in r.json()["detail"]
    assert client.post("/v1/search", json={"clip_id": ids[0], "offset": -1}).status_code == 422


def test_a_batch_answers_exactly_what_single_searches_answer(client, app, library):
    ids, _ = library
    rng = np.random.default_rng(5)
    install_model(app, rng.standard_normal((4, N_FEATURES)), rng.random(N_FEATURES))
    queries = [
        {"clip_id": ids[0], "k": 3},
        {"clip_id": ids[1], "k": 4, "filter": {"labels": ["walk", "run"]}},
        {"clip_id": ids[2], "k": 4, "filter": {"labels": ["run", "walk"]}, "offset": 2},
        {"clip_id": ids[3], "metric": "euclidean", "filter": {"max_fps": 60.0}},
        {"clip_id": ids[4], "exclude_self": False, "label": "run"},
        {"clip_id": ids[5], "filter": {"min_duration_s": 99.0}},
        {"clip_id": ids[0], "k": 3},  # a repeated query
    ]
    r = client.post("/v1/search/batch", json={"queries": queries})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["model_version"] is not None and body["descriptor"] == "vgpd@1"
    assert len(body["answers"]) == len(queries)
    for query, answer in zip(queries, body["answers"], strict=True):
        single = client.post("/v1/search", json=query).json()
        assert answer == single  # the same ids, distances (bit for bit), cursor, everything
    assert body["answers"][5]["results"] == []


def test_a_bad_query_fails_the_batch_naming_its_position(client, library):
    ids, _ = library
    good = {"clip_id": ids[0]}

    def batch(bad):
        return client.post("/v1/search/batch", json={"queries": [good, good, bad]})

    r = batch({"clip_id": "c_0000000000000000"})
    assert r.status_code == 404 and r.json()["detail"].startswith("queries[2]: no clip")
    queued = upload(client, bvh_bytes(999)).json()["id"]
    r = batch({"clip_id": queued})
    assert r.status_code == 409 and r.json()["detail"].startswith("queries[2]: clip")
    r = batch({"clip_id": ids[0], "filter": {"labels": ["wlak"]}})
    assert r.status_code == 422
    assert r.json()["detail"].startswith("queries[2]: filter.labels: no clip is labeled 'wlak'")
    r = batch({"clip_id": ids[0], "k": 0})
    assert r.status_code == 422 and "queries.2.k" in r.json()["detail"]
    r = batch({"clip_id": ids[0], "filter": {"colour": 1}})
    assert r.status_code == 422 and "queries.2.filter.colour" in r.json()["detail"]
    r = client.post("/v1/search/batch", json={"queries": [good] * 101})
    assert r.status_code == 422 and "at most 100" in r.json()["detail"]
    r = client.post("/v1/search/batch", json={"queries": []})
    assert r.status_code == 422 and "queries" in r.json()["detail"]
    r = client.post("/v1/search/batch", json={"queries": [good], "extra": 1})
    assert r.status_code == 422 and "extra" in r.json()["detail"]
    assert client.post("/v1/search/batch", json={"queries": [good] * 100}).status_code == 200


def test_a_batch_honours_the_k_settings(client, app, library, settings):
    ids, _ = library
    app.state.settings.search_max_k = 2  # type: ignore[misc]
    try:
        r = client.post("/v1/search/batch", json={"queries": [{"clip_id": ids[0], "k": 3}]})
        assert r.status_code == 422 and r.json()["detail"].startswith("queries[0]: k must be")
    finally:
        app.state.settings.search_max_k = settings.search_max_k  # type: ignore[misc]


def test_search_upload_takes_the_filter_and_pages(client, library):
    ids, rows = library
    query = generate("walk", seed=3).to_bvh().encode()

    def post(**fields):
        files = {"file": ("query.bvh", query, "application/octet-stream")}
        return client.post("/v1/search/upload", files=files, data=fields)

    full = [h["clip_id"] for h in post(k="100").json()["results"]]
    flt = {"formats": ["bvh", "joints"], "max_duration_s": 5.0}
    matching = {ids[i] for i, row in enumerate(rows) if _matches(row, i, flt)}
    want = [c for c in full if c in matching]
    first = post(k="2", filter=json.dumps(flt))
    assert first.status_code == 200, first.text
    assert [h["clip_id"] for h in first.json()["results"]] == want[:2]
    second = post(k="2", filter=json.dumps(flt), cursor=first.json()["next_cursor"])
    assert second.status_code == 200 and second.json()["offset"] == 2
    assert [h["clip_id"] for h in second.json()["results"]] == want[2:4]
    third = post(k="2", filter=json.dumps(flt), offset="4")
    assert [h["clip_id"] for h in third.json()["results"]] == want[4:6]
    r = post(k="2", cursor=first.json()["next_cursor"])  # the same file, another filter
    assert r.status_code == 422 and "another query" in r.json()["detail"]
    for bad, words in (
        ("{not json", "filter"),
        ('{"colour": 1}', "filter.colour"),
        ('{"min_fps": 9, "max_fps": 1}', "reversed"),
        ('{"labels": ["wlak"]}', "closest labels: 'walk'"),
    ):
        r = post(filter=bad)
        assert r.status_code == 422 and words in r.json()["detail"], bad
    assert post(offset="x").status_code == 422


def _listed(client, **params):
    items, cursor = [], None
    while True:
        r = client.get("/v1/clips", params={**params, **({"cursor": cursor} if cursor else {})})
        assert r.status_code == 200, r.text
        body = r.json()
        assert len(body["items"]) == params.get("limit", 100) or body["next_cursor"] is None
        items += [c["id"] for c in body["items"]]
        cursor = body["next_cursor"]
        if cursor is None:
            return items


def test_listing_takes_the_same_filters_in_sql_with_paging(client, library):
    ids, rows = library
    for flt in FILTERS:
        want = [ids[i] for i, row in enumerate(rows) if _matches(row, i, flt)]
        params = {key: value for key, value in flt.items()}
        for key in ("unlabeled",):
            if key in params:
                params[key] = str(params[key]).lower()
        assert _listed(client, limit=2, **params) == want, flt
    both = _listed(client, label="walk", formats=["bvh"])
    assert both == [ids[0], ids[1]]
    r = client.get("/v1/clips", params={"sha256": "0" * 64, "labels": ["walk"]})
    assert r.status_code == 200 and r.json()["items"] == []


def test_listing_filter_errors_are_422(client, library):
    for params, words in (
        ({"labels": "wlak"}, "labels: no clip is labeled 'wlak'; closest labels: 'walk'"),
        ({"min_fps": "60", "max_fps": "30"}, "the range is reversed"),
        ({"min_fps": "nan"}, "min_fps"),
        ({"max_duration_s": "inf"}, "max_duration_s"),
        ({"formats": "mp4"}, "formats.0"),
        ({"source_joints": "many"}, "source_joints"),
        ({"created_after": "soon"}, "created_after"),
        ({"name_contains": "a\x00b"}, "control characters"),
        ({"labels": ["walk"] * 257}, "labels"),
        ({"labels": "walk", "unlabeled": "true"}, "exclude each other"),
    ):
        r = client.get("/v1/clips", params=params)
        assert r.status_code == 422, (params, r.text)
        assert words in r.json()["detail"], (params, r.json())


def test_renames_relabels_and_deletes_show_in_filters_at_once(client, library):
    ids, _ = library
    assert client.patch(f"/v1/clips/{ids[7]}", json={"name": "Cartwheel"}).status_code == 200
    hits = client.post(
        "/v1/search", json={"clip_id": ids[0], "filter": {"name_contains": "cartWHEEL"}}
    ).json()["results"]
    assert [h["clip_id"] for h in hits] == [ids[7]]
    client.patch(f"/v1/clips/{ids[8]}", json={"label": "cartwheel"})
    body = {"clip_id": ids[0], "filter": {"labels": ["cartwheel"]}}
    assert [h["clip_id"] for h in client.post("/v1/search", json=body).json()["results"]] == [
        ids[8]
    ]
    assert client.delete(f"/v1/clips/{ids[8]}").status_code == 204
    r = client.post("/v1/search", json=body)  # the label left with its only clip
    assert r.status_code == 422 and "closest labels" in r.json()["detail"]
    assert _listed(client, name_contains="WHEEL") == [ids[7]]


def test_label_suggestions_are_never_empty():
    from service.api.errors import UnprocessableEntity
    from service.api.services.filters import check_known_labels

    check_known_labels(["walk"], ["run", "walk"], "labels")  # known: nothing raised
    with pytest.raises(UnprocessableEntity, match="'walks'; closest labels: 'walk'$"):
        check_known_labels(["walks"], ["run", "walk"], "filter.labels")
    with pytest.raises(UnprocessableEntity, match=r"'qqqq'; closest labels: '\w+'"):
        check_known_labels(["qqqq"], ["run", "walk"], "filter.labels")  # far from every label
    with pytest.raises(UnprocessableEntity, match="no clip has a label yet"):
        check_known_labels(["walk"], [], "filter.labels")
