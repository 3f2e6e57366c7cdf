"""Hypothesis at the HTTP level: mutated clips and mutated multipart bodies through the API.

The parser engineer's ``tests/kinemetric/io/test_fuzz_parsers.py`` fuzzes the readers directly;
this adds what only the service can get wrong: the sniffing and multipart layers in front of
the parsers, the worker that turns an exception into a clip status, and the answer codes. Every
example ends as a 4xx with a ``detail``, or as a clip ``ready`` or ``failed`` with an error that
names the clip; never a 5xx, never a job left to retry (an escaped exception would be retried).
"""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.reliability.corpus import (
    BOUNDARY,
    kick_asf_amc,
    multipart,
    squat_c3d,
    walk_bvh,
)

pytestmark = pytest.mark.timeout(180)

HTTP_FUZZ = settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


@st.composite
def mutated(draw, data: bytes) -> bytes:
    """A truncation, or up to 4 replaced, inserted or deleted byte runs."""
    if draw(st.booleans()):
        return data[: draw(st.integers(0, len(data)))]
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        pos = draw(st.integers(0, max(len(out) - 1, 0)))
        chunk = draw(st.binary(min_size=1, max_size=8))
        kind = draw(st.sampled_from(["replace", "insert", "delete"]))
        if kind == "replace":
            out[pos : pos + len(chunk)] = chunk
        elif kind == "insert":
            out[pos:pos] = chunk
        else:
            del out[pos : pos + draw(st.integers(1, 64))]
    return bytes(out)


def _outcome(svc, response, stem: str) -> str:
    assert response.status_code < 500, response.text
    body = response.json()
    if response.status_code >= 400:
        assert isinstance(body["detail"], str) and body["detail"], body
        return "refused"
    svc.drain()
    clip = svc.client.get(f"/v1/clips/{body['id']}").json()
    assert clip["status"] in ("ready", "failed"), clip  # not left queued for a retry
    if clip["status"] == "failed":
        assert clip["error"].startswith((stem, f"skeleton of {stem}")), clip["error"]
    return clip["status"]


@HTTP_FUZZ
@given(data=mutated(walk_bvh()))
def test_mutated_bvh_upload(sqlite_service, data):
    r = sqlite_service.client.post("/v1/clips", files={"file": ("fz.bvh", data)})
    _outcome(sqlite_service, r, "fz")


@HTTP_FUZZ
@given(amc=mutated(kick_asf_amc()[1]), asf=st.one_of(st.none(), mutated(kick_asf_amc()[0])))
def test_mutated_amc_and_asf_upload(sqlite_service, amc, asf):
    files = {"file": ("fz.amc", amc), "skeleton": ("fz.asf", asf or kick_asf_amc()[0])}
    r = sqlite_service.client.post("/v1/clips", files=files)
    _outcome(sqlite_service, r, "fz")


@HTTP_FUZZ
@given(data=mutated(squat_c3d()))
def test_mutated_c3d_upload(sqlite_service, data):
    r = sqlite_service.client.post("/v1/clips", files={"file": ("fz.c3d", data)})
    _outcome(sqlite_service, r, "fz")


VALID_BODY = multipart([("file", "a.bvh", b"HIERARCHY\nROOT x\n"), ("label", None, b"walk")])


@HTTP_FUZZ
@given(body=mutated(VALID_BODY), ctype=st.sampled_from([
    f"multipart/form-data; boundary={BOUNDARY}", "multipart/form-data", "multipart/form-data; "
    "boundary=", f'multipart/form-data; boundary="{BOUNDARY}"', "text/plain", "",
]))  # fmt: skip
def test_mutated_multipart_body(sqlite_service, body, ctype):
    for path in ("/v1/clips", "/v1/search/upload", "/v1/skeleton"):
        r = sqlite_service.client.post(path, content=body, headers={"Content-Type": ctype})
        assert r.status_code < 500, (path, r.status_code, r.text)
        if r.status_code >= 400:
            assert isinstance(r.json()["detail"], str)


def test_the_service_still_ingests_after_the_fuzzing(sqlite_service):
    assert sqlite_service.client.get("/readyz").status_code == 200
    sqlite_service.good_upload(4242)
