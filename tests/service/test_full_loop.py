"""The whole loop on real clips: upload, ingest, retrain through the API, search.

Half of every class's clips are uploaded with their label, the other half without. After the
worker ingests them and the admin endpoint trains a model, every unlabeled clip queries the
library through ``POST /v1/search`` under both metrics, and the R-precision of the answers (its
true class against all other clips) must be higher with ``learned`` than ``euclidean``.
"""

from __future__ import annotations

import collections
import logging
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.core.db.migrate import upgrade
from service.core.settings import Settings
from worker.loop import Worker

pytestmark = [pytest.mark.realdata, pytest.mark.slow]

ADMIN = "full-loop-admin-token-0123456789"
CLIPS_PER_CLASS = 4  # 29 classes: 116 clips, half of them labeled


def _subset(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    by_class: dict[str, list[dict[str, str]]] = collections.defaultdict(list)
    for row in rows:
        by_class[row["label"]].append(row)
    chosen = []
    for label in sorted(by_class):
        members = sorted(by_class[label], key=lambda r: r["path"])
        step = max(1, len(members) // CLIPS_PER_CLASS)
        chosen += members[::step][:CLIPS_PER_CLASS]
    return chosen


def _drain(worker: Worker, deadline_s: float) -> int:
    done, start = 0, time.monotonic()
    while worker.run_once():
        done += 1
        assert time.monotonic() - start < deadline_s, "the worker did not drain the queue in time"
    return done


def _r_precision(client: TestClient, queries, truth, metric: str) -> tuple[float, set]:
    counts = collections.Counter(truth.values())
    scores, versions = [], set()
    for clip_id in queries:
        relevant = counts[truth[clip_id]] - 1
        body = client.post(
            "/v1/search", json={"clip_id": clip_id, "k": relevant, "metric": metric}
        ).json()
        versions.add((body["metric"], body["model_version"]))
        assert body["descriptor"] == "motion@1"  # the default, from the first clip on
        hits = [h["clip_id"] for h in body["results"]]
        assert clip_id not in hits and len(hits) == relevant
        scores.append(sum(truth[h] == truth[clip_id] for h in hits) / relevant)
    return float(np.mean(scores)), versions


def test_learned_metric_beats_euclidean_through_the_api(tmp_path: Path, dev_manifest):
    rows = _subset(dev_manifest)
    url = f"sqlite:///{tmp_path / 'loop.db'}"
    upgrade(url)
    settings = Settings(
        database_url=url, data_dir=tmp_path / "data", admin_token=ADMIN, embedded_worker=False
    )
    app = create_app(settings)
    truth: dict[str, str] = {}
    unlabeled: list[str] = []
    seen_per_class: collections.Counter[str] = collections.Counter()
    started = time.perf_counter()
    with TestClient(app) as client:
        for row in rows:
            label = row["label"]
            give_label = seen_per_class[label] % 2 == 0  # every other clip of each class
            seen_per_class[label] += 1
            path = Path(row["path"])
            files = {"file": (path.name, path.read_bytes(), "application/octet-stream")}
            if row.get("skeleton"):
                skel = Path(row["skeleton"])
                files["skeleton"] = (skel.name, skel.read_bytes(), "application/octet-stream")
            r = client.post("/v1/clips", files=files, data={"label": label} if give_label else {})
            assert r.status_code == 202, r.text
            truth[r.json()["id"]] = label
            if not give_label:
                unlabeled.append(r.json()["id"])

        t_upload = time.perf_counter() - started
        worker = Worker(settings, session_factory=app.state.session_factory, worker_id="test")
        assert _drain(worker, 120) == len(rows)
        statuses = collections.Counter(
            c["status"] for c in client.get("/v1/clips", params={"limit": 1000}).json()["items"]
        )
        assert statuses == {"ready": len(rows)}, statuses

        t_ingest = time.perf_counter() - started
        euclid_before, versions = _r_precision(client, unlabeled, truth, "learned")
        assert versions == {("euclidean", None)}  # no model yet: learned falls back

        r = client.post(
            "/v1/admin/retrain",
            json={"activate": "always"},
            headers={"Authorization": f"Bearer {ADMIN}"},
        )
        assert r.status_code == 202, r.text
        job_id, version = r.json()["job_id"], r.json()["model_version"]
        t_train0 = time.perf_counter()
        _drain(worker, 150)
        t_train = time.perf_counter() - t_train0
        job = client.get(f"/v1/jobs/{job_id}").json()
        assert job["status"] == "done" and job["progress"] == 1.0, job
        model = client.get("/v1/models/active").json()
        assert model["version"] == version
        # a new install trains and searches on the default descriptor from its first clip
        assert model["descriptor"] == settings.descriptor == "motion@1"
        assert model["n_labeled"] + model["n_unlabeled"] == len(rows)

        learned, versions_l = _r_precision(client, unlabeled, truth, "learned")
        euclid, versions_e = _r_precision(client, unlabeled, truth, "euclidean")
    elapsed = time.perf_counter() - started
    assert versions_l == {("learned", version)} and versions_e == {("euclidean", version)}
    logging.getLogger(__name__).warning(
        f"full loop: {len(rows)} clips, {len(unlabeled)} unlabeled queries, {elapsed:.1f} s; "
        f"R-precision learned {learned:.3f}, euclidean {euclid:.3f} "
        f"(before training, fitted scale: {euclid_before:.3f}); validation "
        f"{model['metrics']['validation'].get('r_precision')}; upload {t_upload:.1f} s, "
        f"ingested at {t_ingest:.1f} s, training {t_train:.1f} s"
    )
    # measured on motion@1: 0.730 vs 0.621 (on vgpd@1, before issue 9: 0.603 vs 0.477)
    assert learned > euclid + 0.03, (learned, euclid)
