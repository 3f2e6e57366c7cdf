"""service.core.suggestions.Suggester: one background computation, a bounded wait, stale sets."""

from __future__ import annotations

import threading

import service.core.suggestions as suggestions
from service.core.suggestions import Suggester, SuggestionSet


def _set(version: int) -> SuggestionSet:
    return SuggestionSet(
        catalog_version=version,
        model_version=None,
        by_id={},
        queue=(),
        n_unlabeled=0,
        seconds=0.0,
    )


class _Snap:
    def __init__(self, version: int) -> None:
        self.catalog_version = version


def test_a_slow_computation_answers_the_previous_set_then_the_new_one(monkeypatch):
    gate = {1: threading.Event(), 2: threading.Event()}
    calls: list[int] = []

    def compute(snapshot):
        calls.append(snapshot.catalog_version)
        gate[snapshot.catalog_version].wait(10)
        return _set(snapshot.catalog_version)

    monkeypatch.setattr(suggestions, "compute_suggestions", compute)
    suggester = Suggester(wait_s=0.05)
    one, two = _Snap(1), _Snap(2)
    assert suggester.for_snapshot(one) is None  # nothing computed yet, still running
    gate[1].set()
    suggester.wait_s = 5.0
    assert suggester.for_snapshot(one).catalog_version == 1
    suggester.wait_s = 0.05
    assert suggester.for_snapshot(two).catalog_version == 1  # stale while 2 is computed
    assert suggester.for_snapshot(two).catalog_version == 1
    gate[2].set()
    suggester.wait_s = 5.0
    assert suggester.for_snapshot(two).catalog_version == 2
    assert suggester.for_snapshot(two).catalog_version == 2
    assert calls == [1, 2]  # each snapshot computed once, however often it was asked for


def test_a_failed_computation_keeps_the_previous_set(monkeypatch):
    def compute(snapshot):
        if snapshot.catalog_version == 2:
            raise RuntimeError("no model file")
        return _set(snapshot.catalog_version)

    monkeypatch.setattr(suggestions, "compute_suggestions", compute)
    suggester = Suggester(wait_s=5.0)
    assert suggester.for_snapshot(_Snap(1)).catalog_version == 1
    suggester.wait_s = 0.5
    assert suggester.for_snapshot(_Snap(2)).catalog_version == 1
