"""Suggested labels of unlabeled clips and the "to label" queue, computed from an index snapshot.

Where they are computed (METHOD.md, "Label suggestions"): lazily, by the process that answers,
from the search index's :class:`~service.core.index.IndexSnapshot`, cached per snapshot. A
snapshot already holds every ready clip's embedding under the active model (or its scaled vector
without one) and its label, at one catalog version, and the catalog version moves on every label
change, deletion, ingestion and model activation: a new snapshot means exactly "suggestions may
have changed". Computing them in the worker would need a job per label change, a write of every
unlabeled clip's row, and a window in which the stored suggestions describe an older catalog;
here they are never older than the snapshot a search uses, and every replica derives the same
ones from the same rows. The cost is paid once per catalog version, in a background thread
(:class:`Suggester`; BENCHMARKS.md, "Label suggestions": about 5 s at 10,000 clips and 28
dimensions on the shared, loaded host); a request waits for it at most :data:`WAIT_S`.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

from kinemetric.labeling import (
    EUCLIDEAN_CALIBRATION,
    LEARNED_CALIBRATION,
    labeling_priority,
    suggest_labels,
)
from service.core.index import IndexSnapshot

__all__ = ["MAX_QUEUE", "WAIT_S", "Suggester", "Suggestion", "SuggestionSet", "compute_suggestions"]

log = logging.getLogger(__name__)

MAX_QUEUE = 200
"""Longest "to label" queue computed (``GET /v1/clips/to-label?n=`` is capped by it)."""


@dataclass(frozen=True)
class Suggestion:
    """The suggested label of one unlabeled ready clip.

    Attributes
    ----------
    label : str
        The suggested class.
    confidence : float
        Calibrated probability that it is right, in [0, 1].
    model_version : int or None
        The model whose metric made it (None: Euclidean, no active model).
    """

    label: str
    confidence: float
    model_version: int | None


@dataclass(frozen=True, eq=False)
class SuggestionSet:
    """Every suggestion of one snapshot, and its "to label" queue.

    Attributes
    ----------
    catalog_version : int
        The snapshot's catalog version.
    model_version : int or None
        The snapshot's model (None: Euclidean).
    by_id : dict of str to Suggestion
        By public clip id; only unlabeled indexed clips have one.
    queue : tuple of str
        Public ids of unlabeled indexed clips, the most useful to label first (at most
        :data:`MAX_QUEUE`).
    n_unlabeled : int
        Unlabeled indexed clips.
    seconds : float
        Time the computation took.
    """

    catalog_version: int
    model_version: int | None
    by_id: dict[str, Suggestion]
    queue: tuple[str, ...]
    n_unlabeled: int
    seconds: float

    def get(self, clip_id: str) -> Suggestion | None:
        """Return the suggestion of ``clip_id``, or None."""
        return self.by_id.get(clip_id)


def compute_suggestions(snapshot: IndexSnapshot) -> SuggestionSet:
    """Suggest a label for every unlabeled clip of ``snapshot`` and order the queue.

    Parameters
    ----------
    snapshot : IndexSnapshot
        The search index's snapshot; its learned index when it has a model, else its Euclidean.

    Returns
    -------
    SuggestionSet
        With no suggestion when nothing (or everything) is labeled; the queue then orders
        the unlabeled clips by density alone.
    """
    start = time.perf_counter()
    metric = "learned" if snapshot.model is not None else "euclidean"
    index = snapshot.index_for(metric)
    ids = [str(i) for i in index.ids.tolist()]
    labels = [snapshot.labels.get(i) for i in ids]
    classes = sorted({lab for lab in labels if lab is not None})
    code_of = {lab: c for c, lab in enumerate(classes)}
    codes = np.array([-1 if lab is None else code_of[lab] for lab in labels], dtype=np.int64)
    vectors = index.matrix()  # (n_clips, dim) float32
    calibration = LEARNED_CALIBRATION if metric == "learned" else EUCLIDEAN_CALIBRATION
    by_id: dict[str, Suggestion] = {}
    n_unlabeled = int(np.count_nonzero(codes < 0))
    conf = np.zeros(n_unlabeled)
    suggested = np.zeros(n_unlabeled, dtype=np.int64)
    if classes and n_unlabeled:
        s = suggest_labels(vectors, codes, n_classes=len(classes))
        conf = calibration(s.score)
        suggested = s.code
        for row, code, c in zip(s.index.tolist(), s.code.tolist(), conf.tolist(), strict=True):
            by_id[ids[row]] = Suggestion(classes[code], float(c), snapshot.model_version)
    order = labeling_priority(vectors, codes, conf, suggested, n=MAX_QUEUE)
    seconds = time.perf_counter() - start
    log.info(
        "label suggestions at catalog version %d: %d unlabeled clips, %d classes, %.2f s",
        snapshot.catalog_version,
        n_unlabeled,
        len(classes),
        seconds,
    )
    return SuggestionSet(
        catalog_version=snapshot.catalog_version,
        model_version=snapshot.model_version,
        by_id=by_id,
        queue=tuple(ids[i] for i in order.tolist()),
        n_unlabeled=n_unlabeled,
        seconds=seconds,
    )


WAIT_S = 2.0
"""How long a request waits for the suggestions of a new snapshot before it answers with the
previous ones (the computation goes on in the background; a labeled clip never shows a stale
suggestion, since a suggestion is only shown on a clip that is still unlabeled)."""


class Suggester:
    """Keeps the suggestions of the newest snapshot computed, and computes the next one.

    One computation runs at a time, in a background thread, for the newest snapshot asked about;
    a request waits for it at most ``wait_s`` seconds, then takes the newest finished set (which
    may describe an older catalog version), so a large library never holds a listing for the
    whole computation. Concurrent requests for one snapshot share one computation.

    Parameters
    ----------
    wait_s : float, default=WAIT_S
        Longest wait of a request for a computation in progress.
    """

    def __init__(self, wait_s: float = WAIT_S) -> None:
        self.wait_s = wait_s
        self._lock = threading.Lock()
        self._snapshot: IndexSnapshot | None = None  # what self._set was computed from
        self._set: SuggestionSet | None = None
        self._wanted: IndexSnapshot | None = None  # the newest snapshot asked about
        self._running = False
        self._changed = threading.Condition(self._lock)

    def for_snapshot(self, snapshot: IndexSnapshot) -> SuggestionSet | None:
        """Return the suggestions of ``snapshot``, or the newest older ones after ``wait_s``.

        Parameters
        ----------
        snapshot : IndexSnapshot
            A snapshot of :meth:`service.core.index.SearchIndex.current`.

        Returns
        -------
        SuggestionSet or None
            None only when nothing was ever computed and the first computation is still
            running after ``wait_s``.
        """
        with self._changed:
            if self._snapshot is snapshot:
                return self._set
            self._wanted = snapshot
            if not self._running:
                self._running = True
                threading.Thread(target=self._work, name="suggestions", daemon=True).start()
            self._changed.wait_for(lambda: self._snapshot is snapshot, timeout=self.wait_s)
            return self._set

    def _work(self) -> None:
        while True:
            with self._changed:
                target = self._wanted
                if target is None or target is self._snapshot:
                    self._running = False
                    return
            try:
                result = compute_suggestions(target)
            except Exception:  # an aid only: log, keep the previous set, stop for now
                log.exception("label suggestions could not be computed")
                with self._changed:
                    self._running = False
                    if self._wanted is target:
                        self._wanted = None
                    self._changed.notify_all()
                return
            with self._changed:
                self._snapshot, self._set = target, result
                self._changed.notify_all()
