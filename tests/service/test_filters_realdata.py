"""Search and listing filters on real dev clips (HDM05 ASF/AMC at 120 fps, Bandai-Namco BVH)."""

from __future__ import annotations

from pathlib import Path

import pytest

from worker.loop import Worker

pytestmark = [pytest.mark.realdata]


def test_format_skeleton_and_fps_filters_select_the_capture_source(
    client, app, settings, dev_manifest
):
    by_format: dict[str, list[dict[str, str]]] = {"amc": [], "bvh": []}
    for row in sorted(dev_manifest, key=lambda r: r["path"]):
        if len(by_format[row["format"]]) < 3:
            by_format[row["format"]].append(row)
    fmt_of: dict[str, str] = {}
    for fmt, rows in by_format.items():
        for row in rows:
            path = Path(row["path"])
            files = {"file": (path.name, path.read_bytes(), "application/octet-stream")}
            if row.get("skeleton"):
                skel = Path(row["skeleton"])
                files["skeleton"] = (skel.name, skel.read_bytes(), "application/octet-stream")
            r = client.post("/v1/clips", files=files, data={"label": row["label"]})
            assert r.status_code == 202, r.text
            fmt_of[r.json()["id"]] = fmt
    worker = Worker(settings, session_factory=app.state.session_factory, worker_id="test")
    while worker.run_once():
        pass
    clips = {cid: client.get(f"/v1/clips/{cid}").json() for cid in fmt_of}
    assert {c["status"] for c in clips.values()} == {"ready"}
    joints = {cid: c["skeleton"]["source_joints"] for cid, c in clips.items()}
    amc_joints = {joints[c] for c in fmt_of if fmt_of[c] == "amc"}
    bvh_joints = {joints[c] for c in fmt_of if fmt_of[c] == "bvh"}
    assert amc_joints.isdisjoint(bvh_joints), (amc_joints, bvh_joints)
    amc = {c for c in fmt_of if fmt_of[c] == "amc"}
    query = next(c for c in fmt_of if fmt_of[c] == "bvh")
    for flt in (
        {"formats": ["amc"]},
        {"source_joints": sorted(amc_joints)},
        {"min_fps": 100.0},  # HDM05 is 120 fps, the Bandai-Namco BVHs 30
    ):
        r = client.post("/v1/search", json={"clip_id": query, "k": 10, "filter": flt})
        assert r.status_code == 200, r.text
        assert {h["clip_id"] for h in r.json()["results"]} == amc, flt
        listed = client.get("/v1/clips", params={**flt, "limit": 2})
        assert listed.status_code == 200, listed.text
        first = [c["id"] for c in listed.json()["items"]]
        more = client.get(
            "/v1/clips", params={**flt, "limit": 2, "cursor": listed.json()["next_cursor"]}
        ).json()["items"]
        assert set(first + [c["id"] for c in more]) == amc, flt
    r = client.post(
        "/v1/search/batch",
        json={"queries": [{"clip_id": c, "filter": {"formats": ["bvh"]}} for c in fmt_of]},
    )
    assert r.status_code == 200, r.text
    for cid, answer in zip(fmt_of, r.json()["answers"], strict=True):
        assert {h["clip_id"] for h in answer["results"]} == {
            c for c in fmt_of if fmt_of[c] == "bvh" and c != cid
        }
