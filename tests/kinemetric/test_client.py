"""``kinemetric.client.Client``: retries, backoff, timeouts, credentials and typed errors.

The transport is an ``httpx.MockTransport`` here (no server); the calls against the real
service are in ``tests/service/test_client_api.py``.
"""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest

from kinemetric.client import (
    Client,
    ClientError,
    ImportItem,
    ServerUnreachable,
    collect_items,
)


def _client(handler, **kw) -> Client:
    http = httpx.Client(base_url="http://km.test", transport=httpx.MockTransport(handler))
    client = Client("http://km.test", http=http, **kw)
    client._sleep = lambda s: client.slept.append(s)  # type: ignore[attr-defined]
    client.slept = []  # type: ignore[attr-defined]
    return client


def test_connection_errors_are_retried_with_backoff_then_raise_server_unreachable():
    calls = []

    def refuse(request):
        calls.append(request.url.path)
        raise httpx.ConnectError("Connection refused", request=request)

    client = _client(refuse, retries=3, backoff_s=0.5)
    with pytest.raises(ServerUnreachable) as info:
        client.health()
    assert len(calls) == 4
    assert client.slept == [0.5, 1.0, 2.0]
    assert info.value.status is None
    assert "cannot reach the Kinemetric server at http://km.test" in str(info.value)
    assert "Connection refused" in str(info.value)


def test_503_is_retried_and_retry_after_is_honoured():
    answers = [httpx.Response(503, headers={"Retry-After": "3"}, json={"detail": "busy"})] * 2
    answers.append(httpx.Response(200, json={"items": []}))

    def handler(request):
        return answers.pop(0)

    client = _client(handler, backoff_s=0.1)
    assert client.models() == []
    assert client.slept == [3.0, 3.0]


def test_a_503_that_lasts_raises_client_error_with_the_detail():
    client = _client(lambda r: httpx.Response(503, json={"detail": "schema behind"}), retries=1)
    with pytest.raises(ClientError) as info:
        client.ready()
    assert (info.value.status, info.value.detail) == (503, "schema behind")
    assert str(info.value) == "HTTP 503 on GET /readyz: schema behind"


def test_timeouts_are_retried_as_connection_errors():
    seen = []

    def slow(request):
        seen.append(request.extensions["timeout"])
        raise httpx.ReadTimeout("timed out", request=request)

    client = Client(
        "http://km.test",
        timeout_s=1.5,
        retries=1,
        http=None,
    )
    client._http = httpx.Client(
        base_url="http://km.test", timeout=1.5, transport=httpx.MockTransport(slow)
    )
    client._sleep = lambda s: None
    with pytest.raises(ServerUnreachable, match="timed out"):
        client.job("j_x")
    assert len(seen) == 2 and seen[0]["read"] == 1.5


def test_4xx_is_not_retried_and_carries_status_and_detail():
    calls = []

    def handler(request):
        calls.append(1)
        return httpx.Response(404, json={"detail": "no clip 'c_x'"})

    client = _client(handler)
    with pytest.raises(ClientError) as info:
        client.search("c_x")
    assert len(calls) == 1
    assert (info.value.status, info.value.detail, info.value.path) == (
        404,
        "no clip 'c_x'",
        "/v1/search",
    )


def test_api_key_goes_everywhere_and_the_admin_token_only_to_admin_calls():
    seen = {}

    def handler(request):
        seen[request.url.path] = dict(request.headers)
        if request.url.path == "/v1/admin/retrain":
            return httpx.Response(202, json={"job_id": "j_1", "model_version": 1})
        return httpx.Response(200, json={"items": []})

    client = _client(handler, api_key="key-1", admin_token="tok-1")
    client.models()
    client.retrain()
    assert seen["/v1/models"]["x-api-key"] == "key-1"
    assert "authorization" not in seen["/v1/models"]
    assert seen["/v1/admin/retrain"]["authorization"] == "Bearer tok-1"
    assert seen["/v1/admin/retrain"]["x-api-key"] == "key-1"


def test_health_on_a_wrong_url_says_it_is_not_a_kinemetric_server():
    client = _client(lambda r: httpx.Response(404, text="<html>Not Found</html>"))
    with pytest.raises(ClientError) as info:
        client.health()
    assert info.value.status == 404
    assert "not a Kinemetric server, or not its base URL" in info.value.detail


def test_wait_for_job_reports_progress_until_the_job_ends():
    states = [
        {"id": "j_1", "status": "queued", "progress": 0.0, "message": None},
        {"id": "j_1", "status": "running", "progress": 0.4, "message": "fitting 2/5"},
        {"id": "j_1", "status": "done", "progress": 1.0, "message": "done"},
    ]
    client = _client(lambda r: httpx.Response(200, json=states.pop(0)))
    seen = []
    job = client.wait_for_job("j_1", progress=lambda j: seen.append(j["progress"]), poll_s=0.2)
    assert job["status"] == "done" and seen == [0.0, 0.4, 1.0]
    assert client.slept == [0.2, 0.2]


def test_wait_for_job_times_out_with_the_jobs_message():
    client = _client(
        lambda r: httpx.Response(200, json={"status": "running", "message": "grid 1/9"})
    )
    with pytest.raises(TimeoutError, match="grid 1/9"):
        client.wait_for_job("j_1", timeout_s=0.0)


def test_import_stops_after_three_files_in_a_row_find_the_server_gone(tmp_path: Path):
    files = []
    for i in range(12):
        path = tmp_path / f"c{i}.bvh"
        path.write_bytes(b"HIERARCHY %d" % i)
        files.append(ImportItem(path=path))
    calls = []

    def handler(request):
        calls.append(request.url.path)
        if len(calls) > 2:  # the server dies after the first clip
            raise httpx.ConnectError("Connection refused", request=request)
        if request.method == "GET":
            return httpx.Response(200, json={"items": [], "next_cursor": None})
        return httpx.Response(202, json={"id": "c_1", "duplicate": False})

    client = _client(handler, retries=0)
    summary = client.import_items(files, jobs=1, max_connection_errors=3)
    assert summary.uploaded == 1
    assert len(summary.failed) == 3  # one uploader: nothing starts after the third
    assert summary.not_tried == 8
    assert summary.aborted is not None and "3 files in a row" in summary.aborted
    assert not summary.ok
    assert summary.failure_counts() == {"server unreachable": len(summary.failed)}


def test_failure_counts_group_by_reason():
    from kinemetric.client import ImportSummary

    summary = ImportSummary(
        failed=[
            ("a", "HTTP 415: not a motion file"),
            ("b", "HTTP 415: not a motion file either"),
            ("c", "file not found"),
            ("d", "HTTP 422: bad label"),
        ]
    )
    assert summary.failure_counts() == {"HTTP 415": 2, "HTTP 422": 1, "file not found": 1}


def test_collect_items_says_when_the_source_does_not_exist(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        collect_items(tmp_path / "nowhere" / "manifest.csv")


def test_wait_until_up_polls_once_per_try_until_the_server_answers():
    answers: list[object] = ["refuse", "refuse", httpx.Response(200, json={"status": "ok"})]

    def handler(request):
        answer = answers.pop(0)
        if answer == "refuse":
            raise httpx.ConnectError("Connection refused", request=request)
        return answer

    client = _client(handler, retries=3, backoff_s=5.0)
    assert client.wait_until_up(poll_s=0.25) == {"status": "ok"}
    assert client.slept == [0.25, 0.25]  # the poll interval, never the client's backoff
    assert answers == []


def test_wait_until_up_ends_at_once_when_the_process_exits():
    def refuse(request):
        raise httpx.ConnectError("Connection refused", request=request)

    client = _client(refuse)
    with pytest.raises(ServerUnreachable, match="process ended before it answered GET /healthz"):
        client.wait_until_up(timeout_s=600, alive=lambda: False)
    assert client.slept == []


def test_wait_until_up_ready_waits_through_503_and_names_the_last_problem_at_the_deadline():
    def behind(request):
        assert request.url.path == "/readyz"
        return httpx.Response(503, json={"detail": "schema behind"})

    client = _client(behind)
    with pytest.raises(ServerUnreachable) as info:
        client.wait_until_up(ready=True, timeout_s=0.0)
    assert "did not answer GET /readyz within 0 s" in str(info.value)
    assert "schema behind" in str(info.value)


def test_wait_until_up_on_a_wrong_url_says_so_instead_of_waiting():
    client = _client(lambda request: httpx.Response(404, json={"detail": "Not Found"}))
    with pytest.raises(ClientError, match="not a Kinemetric server"):
        client.wait_until_up(timeout_s=600)
    assert client.slept == []


def test_download_returns_the_stored_bytes():
    def handler(request):
        assert request.url.path == "/v1/clips/c_1/file"
        return httpx.Response(200, content=b"HIERARCHY\n")

    assert _client(handler).download("c_1") == b"HIERARCHY\n"


@pytest.mark.parametrize(
    ("url", "why"),
    [
        ("127.0.0.1:8000", "not an http:// or https:// URL"),
        ("ftp://host", "not an http:// or https:// URL"),
        ("http://", "not an http:// or https:// URL"),
        ("http://host:99999", "bad port"),
        ("http://host/?a=1", "query or a fragment"),
        ("http://ho\x00st", "control characters"),
    ],
)
def test_a_url_that_cannot_be_a_server_is_refused_at_once(url, why):
    with pytest.raises(ValueError, match=why):
        Client(url)


@pytest.mark.parametrize("timeout", [0, -1, float("nan"), float("inf")])
def test_a_timeout_must_be_finite_and_positive(timeout):
    with pytest.raises(ValueError, match="finite number of seconds > 0"):
        Client("http://km.test", timeout_s=timeout)


@pytest.mark.parametrize("k", [0, -3, float("nan"), float("inf"), 2.5, True, "3"])
def test_k_is_checked_before_sending(k):
    client = _client(lambda request: pytest.fail("nothing may be sent"))
    with pytest.raises(ValueError, match="must be a whole number >= 1"):
        client.search("c_1", k=k)
    with pytest.raises(ValueError, match="must be a whole number >= 1"):
        client.search_by_file(("q.bvh", b"HIERARCHY"), k=k)


def test_ids_stay_one_path_segment():
    seen = []

    def handler(request):
        seen.append(request.url.raw_path)
        return httpx.Response(404, json={"detail": "no job"})

    client = _client(handler)
    with pytest.raises(ClientError):
        client.job("j_x?status=done#top")
    assert seen == [b"/v1/jobs/j_x%3Fstatus%3Ddone%23top"]  # no query, no fragment
    for bad in ("../../etc/passwd", "c_\x00", "..", ""):
        with pytest.raises(ValueError, match="is not an id"):
            client.clip(bad)
    assert len(seen) == 1


def test_a_404_of_no_route_says_the_url_may_not_be_the_base_url():
    client = _client(lambda request: httpx.Response(404, json={"detail": "Not Found"}))
    with pytest.raises(ClientError) as info:
        client.models()
    assert "is the URL the Kinemetric server's base URL, without /v1 or /ui" in str(info.value)
    own = _client(lambda request: httpx.Response(404, json={"detail": "no clip 'c_x'"}))
    with pytest.raises(ClientError) as info:
        own.clip("c_x")
    assert str(info.value) == "HTTP 404 on GET /v1/clips/c_x: no clip 'c_x'"  # the server's own


def test_a_url_naming_a_page_of_the_server_gets_the_hint_too():
    http = httpx.Client(
        base_url="http://km.test/ui",
        transport=httpx.MockTransport(lambda r: httpx.Response(404, json={"detail": "no file"})),
    )
    client = Client("http://km.test/ui", http=http)
    with pytest.raises(ClientError, match="without /v1 or /ui"):
        client.models()


def test_a_manifest_that_is_not_utf8_text_names_the_file(tmp_path):
    bad = tmp_path / "clips.csv"
    bad.write_bytes(b"path,label\n\xff\xfe.bvh,z\n")
    with pytest.raises(ValueError, match=r"clips.csv is not a UTF-8 text file \(byte 11"):
        collect_items(bad)


def test_a_manifest_saved_with_a_byte_order_mark_reads_its_path_column(tmp_path):
    # Spreadsheet programs write "\ufeffpath" as the first header: "needs a 'path' column".
    manifest = tmp_path / "clips.csv"
    manifest.write_bytes("path,label\nwalk.bvh,walk\n".encode("utf-8-sig"))
    (item,) = collect_items(manifest)
    assert item.path == tmp_path / "walk.bvh" and item.label == "walk"


def test_collect_blobs_is_an_admin_call_with_the_grace():
    seen = []

    def handler(request):
        seen.append(
            (request.url.path, dict(request.url.params), request.headers.get("authorization"))
        )
        return httpx.Response(
            200, json={"checked": 3, "deleted": 1, "bytes_freed": 9, "kept_young": 0}
        )

    assert _client(handler, admin_token="tok").collect_blobs(grace_s=0)["deleted"] == 1
    assert seen == [("/v1/admin/blobs/gc", {"grace_s": "0"}, "Bearer tok")]


def test_search_by_name_and_by_examples_send_their_fields():
    import json

    bodies = []

    def handler(request):
        if request.url.path == "/v1/labels":
            return httpx.Response(200, json={"items": [{"label": "a", "n_clips": 2, "n_ready": 1}]})
        bodies.append(json.loads(request.content))
        return httpx.Response(200, json={"results": []})

    client = _client(handler)
    client.search_by_name("walk 1", k=3)
    client.search_like(["c_1", "c_2"], k=4, label="run")
    client.search_like(["c_1"], ["c_3"], negative_weight=0.5, exclude_self=False)
    assert bodies == [
        {"clip_name": "walk 1", "k": 3, "metric": "learned"},
        {"positive": ["c_1", "c_2"], "k": 4, "metric": "learned", "label": "run"},
        {
            "positive": ["c_1"],
            "negative": ["c_3"],
            "negative_weight": 0.5,
            "k": 10,
            "metric": "learned",
            "exclude_self": False,
        },
    ]
    assert client.labels() == [{"label": "a", "n_clips": 2, "n_ready": 1}]


def test_segment_searches_send_the_target_and_the_range():
    import json

    sent = []

    def handler(request):
        if request.url.path == "/v1/search/upload":
            sent.append(request.content)
        else:
            sent.append(json.loads(request.content))
        return httpx.Response(200, json={"results": [], "target": "segments"})

    client = _client(handler)
    client.search_segments("c_1", k=3)
    client.search_segments("c_1", start_s=12, end_s=16.5, metric="euclidean")
    client.search_segments_by_file(("kick.bvh", b"HIERARCHY"), k=4, label="kick", refine=True,
                                   refine_candidates=7)  # fmt: skip
    client.search_segments("c_1", k=2, refine=False)
    client.search_segments("c_1", k=2, refine=True, refine_candidates=3)
    assert sent[:2] == [
        {"clip_id": "c_1", "target": "segments", "k": 3, "metric": "learned"},
        {"clip_id": "c_1", "target": "segments", "start_s": 12.0, "end_s": 16.5, "k": 10,
         "metric": "euclidean"},
    ]  # fmt: skip
    form = sent[2].decode()
    for name, value in (("target", "segments"), ("k", "4"), ("label", "kick"), ("refine", "true"),
                        ("refine_candidates", "7")):  # fmt: skip
        assert f'name="{name}"\r\n\r\n{value}\r\n' in form
    assert sent[3] == {"clip_id": "c_1", "target": "segments", "refine": False, "k": 2,
                       "metric": "learned"}  # fmt: skip
    assert sent[4] == {"clip_id": "c_1", "target": "segments", "refine": True,
                       "refine_candidates": 3, "k": 2, "metric": "learned"}  # fmt: skip
    with pytest.raises(ValueError, match="start_s and end_s go together"):
        client.search_segments("c_1", start_s=1.0)
    assert len(sent) == 5  # refused before sending


def test_one_motion_file_is_an_import_of_one_clip(tmp_path):
    walk = tmp_path / "walk" / "walk_01.bvh"
    walk.parent.mkdir()
    walk.write_text("HIERARCHY")
    (item,) = collect_items(walk, label_from_folder=True)
    assert (item.path, item.label, item.skeleton) == (walk, "walk", None)
    amc = tmp_path / "kick" / "HDM_bd_kick_01.amc"  # the HDM05 layout: the ASF in a sibling
    amc.parent.mkdir()
    amc.write_text(":FULLY-SPECIFIED")
    (tmp_path / "asf").mkdir()
    (tmp_path / "asf" / "HDM_bd.asf").write_text(":version 1.10")
    (item,) = collect_items(amc, label="kick")
    assert item.skeleton == (tmp_path / "asf" / "HDM_bd.asf").resolve() and item.label == "kick"


def test_an_amc_without_its_asf_fails_before_sending(tmp_path):
    amc = tmp_path / "HDM_xx_kick_01.amc"
    amc.write_text(":FULLY-SPECIFIED")
    sent = []

    def handler(request):
        sent.append(request.method)
        return httpx.Response(200, json={"items": [], "next_cursor": None})

    (item,) = collect_items(amc)
    assert item.skeleton is None
    summary = _client(handler).import_items([item])
    ((path, reason),) = summary.failed
    assert path == str(amc) and "an AMC needs its ASF and none was found" in reason
    assert "POST" not in sent  # the duplicate check only
