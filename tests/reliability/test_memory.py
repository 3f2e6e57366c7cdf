"""Issue 10 item 2: peak memory of ingest and search-by-upload stays <= 512 MB for any upload.

Per-frame features used to be one float64 array of 1683 x frames, so a few hundred KB of a
one-channel skeleton (2 bytes a frame) asked for gigabytes. Each case of :mod:`bench.memory` runs
in a subprocess (the figure is that process's own peak resident set, ``ru_maxrss``, interpreter
and libraries included) with its address space capped at 1.25 GiB, so a regression is a quick
``MemoryError`` rather than a machine swapping. Every input is within the default upload limit.
"""

from __future__ import annotations

import pytest

from bench.memory import CASES, LIMIT_MB, measure

# every case runs in a child process; the search cases start an API server there
pytestmark = pytest.mark.server


@pytest.mark.timeout(600)
@pytest.mark.parametrize("case", list(CASES))
def test_feature_extraction_of_a_crafted_clip_peaks_under_512_mb(case, tmp_path):
    build, expected = CASES[case]
    data = build()
    assert len(data) <= 64 * 2**20  # within the default KINEMETRIC_MAX_UPLOAD_BYTES
    result = measure("extract", data, tmp_path)
    assert str(result["outcome"]).startswith(expected), result
    if expected == "refused":
        assert "frames" in str(result["outcome"])  # the message names the limit
    assert float(result["peak_mb"]) <= LIMIT_MB, result


@pytest.mark.timeout(600)
@pytest.mark.parametrize(
    ("case", "statuses"), [("bomb_2m", ("413", "422")), ("bomb_cap", ("200",))]
)
def test_search_by_upload_of_a_crafted_clip_peaks_under_512_mb(case, statuses, tmp_path):
    result = measure("search", CASES[case][0](), tmp_path)
    assert str(result["outcome"]).split(":", 1)[0] in statuses, result
    if statuses != ("200",):
        assert "frames" in str(result["outcome"])  # the limit is named
    assert float(result["peak_mb"]) <= LIMIT_MB, result


@pytest.mark.timeout(600)
def test_the_figure_is_the_child_s_own_peak_not_its_parent_s(tmp_path):
    # Linux carries ru_maxrss over fork + exec: under a long pytest run (548 MB in CI) every
    # case "peaked" at the parent's size. The child's own high-water mark must not see this.
    import numpy as np

    ballast = np.ones(700 * 2**20 // 8)  # 700 MB resident in this (the parent) process
    result = measure("extract", CASES["bomb_cap"][0](), tmp_path)
    assert float(ballast[-1]) == 1.0
    assert float(result["base_mb"]) < 400, result
