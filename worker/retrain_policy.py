"""The auto-retrain policy: queue a training when labels changed or the library grew.

With ``KINEMETRIC_AUTO_RETRAIN=on``, an idle worker that claims ``train`` jobs looks at the policy
every ``auto_retrain_check_s`` seconds (:meth:`worker.loop.Worker.check_retrain_policy`). A look
is a handful of counts and maxima over indexed columns; it queues a train job (``activate:
auto``, the default grid, ``trigger: auto`` and the reason in the payload, both shown by
``GET /v1/jobs``) when all of these hold:

1. no train job and no reindex job is queued or running (a reindex queues its own training);
2. every live ready clip has a vector of the configured descriptor (else a reindex is due first);
3. there are enough labels to train (``train_min_classes`` and ``auto_retrain_min_labeled``);
4. since the snapshot of the newest *trained* model (``ready`` or ``failed``, activated or not),
   at least ``auto_retrain_min_label_changes`` clips changed label (``clip.label_changed_at``),
   or as many feedback pairs were judged (``feedback_pair.updated_at``: created, or replaced by
   the opposite judgement), or the live ready clips grew by ``auto_retrain_growth`` of those it
   saw, or it was trained on another descriptor; with no model at all, enough labels suffice;
5. the library has been quiet for ``auto_retrain_debounce_s``: no label change, no feedback
   judgement and no write to a ready clip (an ingest finishing, a rename) more recent than that.

Measuring from the newest trained model rather than the active one is what stops a loop: a
model that was not activated (it lost to the active one) or failed has seen the same changes,
so the next training waits for new ones. A failed training is therefore not retried by the
policy; ``POST /v1/admin/retrain`` retries it.

The decision is taken twice: once in a read-only transaction, and, when a training is due, again
in the write transaction that queues it (under SQLite's write lock). Two workers, or a worker and
an admin's retrain, racing on Postgres meet the partial unique index of pending train jobs: the
loser's insert fails and the look ends ``"race"``, changing nothing.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Literal

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from service.core.db.enums import JobKind
from service.core.db.feedback import FeedbackRepository
from service.core.db.queue import JobRepository, begin_write, enqueue_training, training_shortfall
from service.core.db.repositories import ClipRepository, ModelRepository
from service.core.settings import Settings

__all__ = ["SNAPSHOT_MARGIN_S", "Outcome", "PolicyDecision", "check_retrain_policy"]

log = logging.getLogger(__name__)

SNAPSHOT_MARGIN_S = 5.0
"""Label changes this many seconds before a model's snapshot still count as after it.

A change's time is taken when its transaction starts, and the clocks of the API and worker hosts
differ a little, so a change stamped just before a snapshot may have committed after the
training read its clips. Counting it costs at most one redundant training (after a training
queued by an admin: one queued by the policy starts at least the debounce after the last
change, which is why the margin never exceeds ``auto_retrain_debounce_s``); missing it would
leave the change untrained until the next one."""

#: What a look at the policy ended with (``due`` only inside :func:`check_retrain_policy`).
Outcome = Literal[
    "off",
    "queued",
    "pending",
    "missing_vectors",
    "too_few_labels",
    "up_to_date",
    "debounce",
    "race",
    "due",
]


@dataclass(frozen=True)
class PolicyDecision:
    """What one look at the auto-retrain policy found, and did.

    Attributes
    ----------
    outcome : str
        ``"queued"`` (a train job was queued), or why not: ``"off"``, ``"pending"`` (a train or
        reindex job is queued or running), ``"missing_vectors"``, ``"too_few_labels"``,
        ``"up_to_date"`` (too little changed), ``"debounce"`` (enough changed, but the library
        changed too recently) or ``"race"`` (another process queued a train job meanwhile).
    reason : str
        The same in words; for ``"queued"`` the job's reason
        (``"auto: 12 labels changed since model 3"``).
    job_id : str or None
        The queued job's public id.
    model_version : int or None
        The version the queued job trains.
    """

    outcome: Outcome
    reason: str
    job_id: str | None = None
    model_version: int | None = None


def check_retrain_policy(
    session_factory: sessionmaker[Session], settings: Settings, *, now: datetime
) -> PolicyDecision:
    """Look at the policy once and queue a training when it is due.

    Parameters
    ----------
    session_factory : sessionmaker
        Sessions on the service database.
    settings : Settings
        ``auto_retrain*``, ``train_min_*`` and ``descriptor``.
    now : datetime
        The current time (aware): the debounce compares it with the newest change.

    Returns
    -------
    PolicyDecision
        What was found, and the queued job if any.
    """
    if not settings.auto_retrain:
        return PolicyDecision("off", "auto-retrain is off (KINEMETRIC_AUTO_RETRAIN=off)")
    with session_factory() as session, session.begin():
        decision = _evaluate(session, settings, now)
    if decision.outcome != "due":
        return decision
    try:
        with session_factory() as session, begin_write(session):
            decision = _evaluate(session, settings, now)  # again, holding the write lock
            if decision.outcome != "due":
                return decision
            job, model = enqueue_training(
                session,
                now=now,
                descriptor=settings.descriptor,
                activate="auto",
                max_attempts=1,
                trigger="auto",
                reason=decision.reason,
            )
            queued = PolicyDecision("queued", decision.reason, job.public_id, model.version)
    except IntegrityError:  # an admin's retrain or another worker queued one just now
        return PolicyDecision("race", "another train job was queued meanwhile; nothing queued")
    return queued


def _evaluate(session: Session, settings: Settings, now: datetime) -> PolicyDecision:
    """Decide, inside the caller's transaction; ``"due"`` carries the job's reason."""
    jobs = JobRepository(session)
    for kind in (JobKind.TRAIN, JobKind.REINDEX):
        pending = jobs.pending(kind)
        if pending is not None:
            also = ": it queues a training when it ends" if kind == JobKind.REINDEX else ""
            return PolicyDecision(
                "pending", f"{kind} job {pending.public_id} is {pending.status}{also}"
            )
    key = settings.descriptor
    clips = ClipRepository(session)
    n_without = clips.count_ready_without(key)
    if n_without:
        return PolicyDecision(
            "missing_vectors",
            f"{n_without} ready clips have no {key} vector yet: run POST /v1/admin/reindex "
            "(it queues a training when it ends)",
        )
    counts = clips.label_counts(descriptor=key)
    shortfall = training_shortfall(
        counts, min_labeled=settings.auto_retrain_labeled, min_classes=settings.train_min_classes
    )
    if shortfall is not None:
        return PolicyDecision("too_few_labels", shortfall)

    base = ModelRepository(session).latest_trained()
    n_ready = clips.count_ready()
    if base is None:
        _, last_label = clips.label_changes(since=None)
        last_judged = None
        reason = f"auto: no model yet; {sum(counts.values())} labeled clips in {len(counts)} labels"
    else:
        # Never more than the debounce: an automatic training starts at least that long after
        # the last change, so the changes it saw never count again (no loop).
        margin_s = min(SNAPSHOT_MARGIN_S, settings.auto_retrain_debounce_s)
        since = (base.snapshot_at or base.created_at) - timedelta(seconds=margin_s)
        n_changed, last_label = clips.label_changes(since=since)
        n_judged, last_judged = FeedbackRepository(session).changes(since=since)
        seen = base.snapshot_clips
        if seen is None:  # a model from before revision 0006 that failed: growth unknown
            seen = n_ready
        growth = (n_ready - seen) / seen if seen > 0 else (math.inf if n_ready else 0.0)
        found = []
        if base.descriptor != key:
            found.append(f"it was trained on {base.descriptor}, the descriptor is {key}")
        if n_changed >= settings.auto_retrain_min_label_changes:
            found.append(f"{n_changed} labels changed")
        if n_judged >= settings.auto_retrain_min_label_changes:
            found.append(f"{n_judged} feedback pairs judged")
        if growth >= settings.auto_retrain_growth:
            found.append(f"the library grew {_percent(growth)} ({seen} -> {n_ready} ready clips)")
        if not found:
            return PolicyDecision(
                "up_to_date",
                f"since model {base.version}: {n_changed} labels changed (a training needs "
                f"{settings.auto_retrain_min_label_changes}) and the ready clips went {seen} -> "
                f"{n_ready} ({_percent(growth)}; a training needs "
                f"{_percent(settings.auto_retrain_growth)})",
            )
        reason = f"auto: {' and '.join(found)} since model {base.version}"

    changes = [t for t in (last_label, last_judged, clips.last_ready_at()) if t is not None]
    if changes:
        quiet_s = (now - max(changes)).total_seconds()
        if quiet_s < settings.auto_retrain_debounce_s:
            return PolicyDecision(
                "debounce",
                f"{reason}; waiting: the library last changed {max(quiet_s, 0.0):.0f} s ago, "
                f"less than KINEMETRIC_AUTO_RETRAIN_DEBOUNCE_S="
                f"{settings.auto_retrain_debounce_s:g}",
            )
    return PolicyDecision("due", reason)


def _percent(fraction: float) -> str:
    """Format a growth: ``"+12 %"``, ``"-3 %"``, ``"from none"`` when nothing was seen."""
    return "from none" if math.isinf(fraction) else f"{100 * fraction:+.0f} %"
