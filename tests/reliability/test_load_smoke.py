"""A small run of the load test (bench/load.py) in CI: the same code and invariants, fewer clips.

Real processes on SQLite: one uvicorn, one ``python -m worker``, 4 uploaders x 6 distinct
synthetic clips, 3 searchers for 12 s and one retrain in the middle. ``run_load`` returns every
broken invariant in ``violations``; the counts are checked here as well, so a run that measured
nothing cannot pass.
"""

from __future__ import annotations

import pytest

from bench.load import LoadConfig, run_load

pytestmark = pytest.mark.slow


def test_load_smoke_no_5xx_no_lost_upload_one_monotone_version_per_answer(deployments, tmp_path):
    config = LoadConfig(
        uploaders=4,
        clips_per_uploader=6,
        searchers=3,
        duration_s=12.0,
        retrains=1,
        workers=1,
        seed_clips=16,
        settle_timeout_s=120.0,
    )
    d = deployments(f"sqlite:///{tmp_path / 'load.db'}", lease_s=30.0, poll_s=0.05)
    report = run_load(d, config)
    assert report.violations == []
    assert report.uploads == report.accepted == 24
    assert report.status_5xx == report.errors == report.lost_uploads == 0
    assert report.searches > 50 and report.searches_during_retrain > 0
    assert report.failed_queries_during_retrain == 0
    assert [r["job_status"] for r in report.retrains] == ["done"]
    assert report.versions_seen == [None, report.retrains[0]["version"]]
    assert report.search_p50_ms > 0 and report.upload_p99_ms >= report.upload_p50_ms
    assert all(not p.alive for p in d.processes)
