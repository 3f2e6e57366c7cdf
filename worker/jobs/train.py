"""Train job: fit a learned metric on the ready clips, store it, and maybe make it active.

Payload: ``{"model_version": int, "params": {...}, "activate": "auto" | "always" | "never"}``;
the ``training`` model row of that version exists already (see
:func:`service.core.db.queue.enqueue_training`) and names the descriptor to train on. The handler

1. snapshots every live ready clip, labeled and unlabeled, that has a vector of that descriptor
   (raw vectors, sketches, frame counts); ready clips without one are left out and counted in the
   job's message, and so are (named) those whose features are not finite or beyond float32, and
   the unlabeled clips longer than 2.5 x the longest labeled one (long takes, searched by their
   segments: as training atoms they become hubs of clip search; METHOD.md sec 5.9), named in the
   report's ``long_takes``; and
   the stored feedback pairs, mapped onto the snapshot's rows (a pair with a clip outside it is
   skipped and counted in the report's ``feedback``; METHOD.md sec 5.7);
2. runs :func:`kinemetric.evaluate.selection.fit_with_validation`, reporting its progress into
   the job (which also stops the work when the worker is stopping or lost its lease), with the
   active model's configuration (same descriptor) as the one to compare with on the same
   held-back queries;
3. writes ``models/<version>.npz`` (components, feature scale, descriptor, params) atomically;
4. returns the write that the worker runs with the job's completion: the model row ``ready``
   with params, metrics, counts and ``report`` (:func:`build_report`: what was fitted, label
   counts, the paired validation comparison), then the activation decision
   (:func:`decide_activation`), recorded in ``activation_note``, and a catalog version bump
   when the active model changed.

The previously active model keeps serving until that transaction commits. When the job fails,
the model row ends ``failed`` with the error and never becomes active.
"""

from __future__ import annotations

import hashlib
import logging
import warnings
from collections.abc import Mapping, Sequence
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from kinemetric.evaluate.selection import (
    DEFAULT_GRID,
    InsufficientLabelsError,
    SelectionResult,
    fit_with_validation,
)
from kinemetric.evaluate.snapshot import long_unlabeled
from service.core.db.enums import ModelStatus
from service.core.db.feedback import FeedbackRepository, pair_indices
from service.core.db.models import Model
from service.core.db.queue import ACTIVATE_RULES, Apply, ClaimedJob, begin_write
from service.core.db.repositories import (
    CatalogRepository,
    ClipRepository,
    ModelRepository,
    ReadyClip,
)
from service.core.index import finite_rows
from worker.jobs import FatalJobError, JobContext

__all__ = ["HANDLER", "TrainHandler", "build_report", "decide_activation"]

log = logging.getLogger(__name__)

FALLBACK_WARNING = r".* need unlabeled clips, but y has "
"""The start of the supervised-only fallback's warning (``re.match``), kept out of the log.

A fit without unlabeled clips falls back to the supervised-only metric with a UserWarning; a
training job's grid meets it in every validation fit of a library with no unlabeled clip, which
filled the server's log. The model's report records it (``fitted.fallback``, shown on the Models
page), so the job ignores it while it fits."""

UNLABELED = "-1"
_MAX_NAMED = 20  # clips named in the report's long_takes
# Share of the job's progress bar: snapshot, model selection, writing the file.
_SNAPSHOT, _FIT_END = 0.05, 0.9


def decide_activation(
    rule: str,
    metrics: Mapping[str, Any],
    active: Model | None,
    report: Mapping[str, Any] | None = None,
) -> tuple[bool, str]:
    """Decide whether a freshly trained model becomes active, and say why.

    Parameters
    ----------
    rule : {"auto", "always", "never"}
        The retrain request's ``activate``. ``"auto"`` (METHOD.md sec 5.4): never when the
        validation R-precision is below the Euclidean baseline on the same clips; otherwise, with
        an active model, by the paired comparison with the active model's configuration on the
        same held-back queries (``report["validation"]["new_minus_active"]``): activated when
        better by more than ``TIE_SE`` standard errors, not when worse by as much; a difference
        within that band is a tie, which keeps the active model when it was fitted on the same
        clips (nothing was learned that it lacks) and activates the new one when the library
        changed since (the same-scoring configuration, fitted on the current clips). Without a
        paired comparison (another descriptor, a configuration that no longer fits), the recorded
        validation R-precision of the active model decides, and the note says it was measured on
        other clips.
    metrics : mapping
        The new model's metrics (``validation`` and ``euclidean_baseline`` with
        ``r_precision``).
    active : Model or None
        The model active now.
    report : mapping, optional
        The new model's report (:func:`build_report`).

    Returns
    -------
    activate : bool
        Whether to activate it.
    note : str
        The reason, for the model's ``activation_note``.
    """
    if rule == "never":
        return False, "not activated: the retrain asked for activate='never'"
    if rule == "always":
        return True, "activated: the retrain asked for activate='always'"
    if rule != "auto":
        raise ValueError(f"activate={rule!r}: use one of {', '.join(ACTIVATE_RULES)}")
    val = float(metrics["validation"]["r_precision"])
    base = float(metrics["euclidean_baseline"]["r_precision"])
    validation = dict((report or {}).get("validation") or {})
    if val < base:
        paired = validation.get("new_minus_euclidean")
        return False, (
            f"not activated: validation R-precision {val:.4f} is below the Euclidean baseline "
            f"{base:.4f} on the same clips{_pm(paired)}, so the learned metric would make "
            "search worse"
        )
    if active is None:
        return True, f"activated: validation R-precision {val:.4f} (Euclidean {base:.4f})"
    paired = validation.get("new_minus_active")
    if paired is not None and validation.get("active_version") == active.version:
        other = float(validation["active"])
        text = (
            f"new {val:.3f} vs {other:.3f} for the configuration of active model "
            f"{active.version} refitted on the same clips{_pm(paired)}"
        )
        if paired["verdict"] == "better":
            return True, f"activated: {text}"
        if paired["verdict"] == "worse":
            return False, (
                f"not activated: {text}; retrain with model {active.version}'s params to refit "
                "it on the current clips"
            )
        if _same_training_set(report, active):
            return False, (
                f"tie: {text}; model {active.version} was fitted on the same clips, so kept "
                "the active model"
            )
        return True, (
            f"tie: {text}; activated: the clips changed since model {active.version} was fitted "
            f"({_counts(active)} then), and on a tie the model fitted on the current clips is "
            "the better bet"
        )
    current = ((active.metrics or {}).get("validation") or {}).get("r_precision")
    why = validation.get("active_basis") or "no comparison on the same queries"
    if current is not None and val < float(current):
        return False, (
            f"not activated: validation R-precision {val:.4f} is below that of the active "
            f"model {active.version} ({float(current):.4f}, recorded on its own validation "
            f"clips: {why})"
        )
    return True, (
        f"activated: validation R-precision {val:.4f} (Euclidean {base:.4f}; "
        f"model {active.version} had "
        f"{'none' if current is None else format(float(current), '.4f')}, recorded on its own "
        f"validation clips: {why})"
    )


def _pm(paired: Mapping[str, Any] | None) -> str:
    """``", difference -0.003 ± 0.011 (2 se) on 72 queries"``, or nothing without a comparison."""
    if not paired:
        return ""
    se = paired.get("se")
    band = "" if se is None else f" ± {paired['tie_se'] * se:.3f} ({paired['tie_se']:g} se)"
    return f", difference {paired['mean']:+.3f}{band} on {paired['n_queries']} queries"


def _counts(model: Model) -> str:
    return (
        f"{model.n_labeled} labeled clips in {model.n_classes} classes, "
        f"{model.n_unlabeled} unlabeled"
    )


def _same_training_set(report: Mapping[str, Any] | None, active: Model) -> bool:
    """Whether ``active`` was fitted on the clips (and labels) the new model was fitted on.

    By the fingerprint of both reports; for an active model trained before reports, by its
    counts (equal counts of labeled, unlabeled clips and classes are taken as the same clips).
    """
    new = (report or {}).get("training_set") or {}
    old = (active.report or {}).get("training_set") or {}
    if old.get("sha256") and new.get("sha256"):
        return bool(old["sha256"] == new["sha256"])
    if active.n_labeled is None or not new:
        return False
    return (active.n_labeled, active.n_unlabeled, active.n_classes) == (
        new.get("n_labeled"),
        new.get("n_unlabeled"),
        new.get("n_classes"),
    )


def training_fingerprint(
    clips: Sequence[ReadyClip], feedback: Sequence[tuple[int, int, bool]] = ()
) -> str:
    """SHA-256 of the sorted ``(clip id, label)`` pairs of a training snapshot (hex).

    The feedback pairs used (``(clip id, clip id, relevant)``), when there are any, are hashed
    too: a model fitted on other feedback was not fitted on the same training set. Without
    feedback the fingerprint is the one of the clips alone, as before feedback existed.
    """
    pairs = sorted((c.id, c.label or "") for c in clips)
    text = repr(pairs) if not feedback else repr((pairs, sorted(feedback)))
    return hashlib.sha256(text.encode()).hexdigest()


def build_report(
    result: SelectionResult,
    *,
    training_set: Mapping[str, Any],
    left_out: Sequence[Mapping[str, Any]] = (),
    active: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Build the model's ``report`` (API.md ``ModelReport``), JSON-ready.

    Parameters
    ----------
    result : SelectionResult
        The model selection, run with ``compare`` set to the active model's params when there
        was an active model on the same descriptor.
    training_set : mapping
        ``sha256`` (:func:`training_fingerprint`), ``n_labeled``, ``n_unlabeled``, ``n_classes``.
    left_out : sequence of mappings
        Classes the snapshot left out before the selection (``label``, ``n_clips``, ``reason``).
    active : mapping, optional
        ``version`` and ``basis`` (how it was compared, or why not) of the model active at the
        snapshot; None when there was none.
    """
    metrics = result.metrics
    fitted = dict(metrics.get("fitted") or {})
    classes = [{"label": k, **v} for k, v in sorted((metrics.get("classes") or {}).items())]
    paired = metrics.get("paired") or {}
    compared = paired.get("compare")
    validation: dict[str, Any] = {
        "n_queries": int(metrics["validation"]["n_queries"]),
        "new": float(metrics["validation"]["r_precision"]),
        "euclidean": float(metrics["euclidean_baseline"]["r_precision"]),
        "new_minus_euclidean": paired.get("euclidean"),
        "active": None,
        "active_version": None if active is None else int(active["version"]),
        "active_basis": None if active is None else str(active["basis"]),
        "new_minus_active": None,
    }
    if compared is not None and "verdict" in compared:
        validation["active"] = float(compared["r_precision"])
        validation["new_minus_active"] = {
            k: compared[k] for k in ("mean", "se", "n_queries", "tie_se", "verdict")
        }
    elif compared is not None and active is not None:
        validation["active_basis"] = (
            f"not compared: model {active['version']}'s configuration cannot be fitted now "
            f"({compared.get('error')})"
        )
    return {
        "fitted": {
            "params": dict(result.params),
            "applied": fitted,
            "semi_supervised": fitted.get("semi_supervised"),
            "fallback": fitted.get("fallback"),
        },
        "classes": classes,
        "left_out": [*left_out, *(metrics.get("left_out") or [])],
        "validation": validation,
        "training_set": dict(training_set),
    }


class TrainHandler:
    """Fits, stores and activates models.

    Parameters
    ----------
    grid : sequence of mappings, optional
        Configurations tried by model selection; the library's ``DEFAULT_GRID`` by default.
    validation_fraction : float
        Share of each labeled class held back for validation.
    random_state : int
        Seed of the hold-out draw.
    """

    def __init__(
        self,
        grid: Sequence[Mapping[str, Any]] = DEFAULT_GRID,
        *,
        validation_fraction: float = 0.25,
        random_state: int = 0,
    ) -> None:
        self.grid = tuple(dict(g) for g in grid)
        self.validation_fraction = validation_fraction
        self.random_state = random_state

    def run(self, ctx: JobContext) -> Apply | None:
        """Snapshot, fit and store the model; return the write of its row and activation."""
        payload = ctx.job.payload
        try:
            version = int(payload["model_version"])
        except (KeyError, TypeError, ValueError):
            raise FatalJobError(f"train job payload names no model_version: {payload}") from None
        params = dict(payload.get("params") or {})
        rule = payload.get("activate", "auto")
        if rule not in ACTIVATE_RULES:
            raise FatalJobError(f"activate={rule!r}: use one of {', '.join(ACTIVATE_RULES)}")

        taken_at = ctx.clock()  # before any read: what commits later counts as a change after
        with ctx.session_factory() as session:
            model = ModelRepository(session).get(version)
            if model is None:
                raise FatalJobError(f"model {version} does not exist")
            if model.status != ModelStatus.TRAINING:
                log.info("model %d is already %s; nothing to train", version, model.status)
                return None
            descriptor = model.descriptor
            repo = ClipRepository(session)
            clips = repo.ready_clips(descriptor=descriptor)
            n_without = repo.count_ready_without(descriptor)
            all_labels = repo.label_counts()
            stored_pairs = FeedbackRepository(session).for_training()
            compare, active = _active_to_compare(ModelRepository(session).active(), descriptor)
        _record_snapshot(ctx, version, taken_at, n_clips=len(clips) + n_without)
        with_vector = _label_counts(clips)
        clips, dropped = _trainable(clips)
        clips, takes = _without_long_takes(clips)
        left_out = _left_out_classes(all_labels, with_vector, _label_counts(clips), descriptor)
        if not clips:
            raise FatalJobError(
                f"no ready clips with a {descriptor} vector to train on ({n_without} ready clips "
                "lack one: run POST /v1/admin/reindex first); upload and label clips first"
            )
        shapes = {c.sketch.shape for c in clips}
        if len(shapes) != 1:
            raise FatalJobError(f"ready clips have sketches of different shapes {sorted(shapes)}")
        lengths = {c.vector.shape for c in clips}
        if len(lengths) != 1:
            raise FatalJobError(
                f"ready clips have {descriptor} vectors of different lengths {sorted(lengths)}"
            )
        row_of = {c.id: row for row, c in enumerate(clips)}
        must_link, cannot_link, n_skipped = pair_indices(stored_pairs, row_of)
        weight = float(params.get("feedback_weight", ctx.settings.feedback_weight))
        if must_link or cannot_link:
            params.setdefault("feedback_weight", weight)
        used = [
            (p.clip_lo_id, p.clip_hi_id, p.relevant)
            for p in stored_pairs
            if p.clip_lo_id in row_of and p.clip_hi_id in row_of
        ]
        fingerprint = training_fingerprint(
            clips, used if (must_link or cannot_link) and weight > 0 else ()
        )
        feedback_report = {
            "n_must_link": len(must_link),
            "n_cannot_link": len(cannot_link),
            "n_skipped": n_skipped,
            "weight": weight if (must_link or cannot_link) else 0.0,
        }
        X, sketches, counts, y = _snapshot_arrays(clips)  # empties clips: one copy in memory
        labeled = y[y != UNLABELED]
        n_labeled, n_classes = int(labeled.size), int(np.unique(labeled).size)
        n_unlabeled = int(y.size) - n_labeled
        note = (
            f"; {n_without} ready clips left out (no {descriptor} vector yet)" if n_without else ""
        )
        if must_link or cannot_link or n_skipped:
            note += (
                f"; feedback: {len(must_link)} must-link and {len(cannot_link)} cannot-link "
                f"pairs (weight {weight:g}), {n_skipped} skipped (a clip not in the snapshot)"
            )
        if takes["n_clips"]:
            note += f"; {takes['note']}"
        if dropped:
            shown = ", ".join(dropped[:5]) + (" …" if len(dropped) > 5 else "")
            note += (
                f"; left out {len(dropped)} clip(s) whose stored features are not finite or "
                f"beyond float32: {shown}"
            )
        ctx.progress(
            _SNAPSHOT,
            f"snapshot: {n_labeled} labeled clips in {n_classes} classes, {n_unlabeled} "
            f"unlabeled, on {descriptor}{note}",
        )

        def report(fraction: float, message: str) -> None:
            ctx.progress(_SNAPSHOT + (_FIT_END - _SNAPSHOT) * float(fraction), message)

        try:
            with warnings.catch_warnings():  # the fit's scope only (the filters are per process)
                warnings.filterwarnings("ignore", message=FALLBACK_WARNING, category=UserWarning)
                result = fit_with_validation(
                    X,
                    y,
                    sketches,
                    counts,
                    descriptor=descriptor,
                    params=params,
                    grid=self.grid,
                    validation_fraction=self.validation_fraction,
                    random_state=self.random_state,
                    progress=report,
                    compare=compare,
                    must_link=np.array(must_link, dtype=np.int64).reshape(-1, 2),
                    cannot_link=np.array(cannot_link, dtype=np.int64).reshape(-1, 2),
                )
        except InsufficientLabelsError as exc:
            raise FatalJobError(str(exc)) from exc
        except (ValueError, TypeError) as exc:  # bad params: the same data fails the same way
            raise FatalJobError(f"training failed with params {params}: {exc}") from exc
        ctx.check_interrupted()

        estimator = result.estimator
        components = np.asarray(estimator.components_, dtype=np.float64)
        scale = np.asarray(
            getattr(estimator, "feature_scale_", np.ones(X.shape[1])), dtype=np.float64
        )
        ctx.progress(_FIT_END, f"writing model {version}")
        path = ctx.models.save(
            version,
            components=components,
            feature_scale=scale,
            descriptor=descriptor,
            params=result.params,
        )
        ctx.progress(
            0.95,
            f"model {version} written on {descriptor} ({components.shape[0]} components){note}",
        )
        counts_by_kind = {
            "n_labeled": n_labeled,
            "n_unlabeled": n_unlabeled,
            "n_classes": n_classes,
        }
        model_report = build_report(
            result,
            training_set={"sha256": fingerprint, **counts_by_kind},
            left_out=left_out,
            active=active,
        )
        model_report["feedback"] = feedback_report
        model_report["long_takes"] = takes
        # Recorded relative to the data folder (as the API and restore read it), so a relative
        # KINEMETRIC_DATA_DIR (the default ./var) is not applied twice.
        recorded = path.relative_to(ctx.settings.data_dir).as_posix()
        return _writer(version, rule, result, recorded, counts_by_kind, model_report)

    def on_failed(self, session: Session, job: ClaimedJob, error: str, now: datetime) -> None:
        """Mark the model ``failed`` with the error (it never becomes active)."""
        version = job.payload.get("model_version")
        if version is None:
            return
        models = ModelRepository(session)
        model = models.get(int(version))
        if model is not None and model.status == ModelStatus.TRAINING:
            models.mark_failed(model, error, now=now)


def _snapshot_arrays(
    clips: list[ReadyClip],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Stack the snapshot into the training arrays, emptying ``clips`` as it goes.

    Returns
    -------
    X : ndarray of shape (n_clips, n_features)
        Raw descriptor vectors, float64.
    sketches : ndarray of shape (n_clips, n_levels, 1683)
        float32 frame sketches.
    counts : ndarray of shape (n_clips,)
        Frames behind each sketch.
    y : ndarray of str, shape (n_clips,)
        Labels, :data:`UNLABELED` for unlabeled clips.

    Notes
    -----
    At 10,000 clips the sketches take 2.2 GB: stacking them beside the clips' own arrays held two
    copies at the job's peak (and two of X), so each clip is dropped once its row is copied.
    """
    n = len(clips)
    X = np.empty((n, clips[0].vector.size))
    sketches = np.empty((n, *clips[0].sketch.shape), dtype=np.float32)
    counts = np.empty(n, dtype=np.int64)
    labels = [UNLABELED] * n
    for i in range(n - 1, -1, -1):
        clip = clips.pop()
        X[i], sketches[i], counts[i] = clip.vector, clip.sketch, clip.n_frames_used
        if clip.label is not None:
            labels[i] = clip.label
    return X, sketches, counts, np.array(labels, dtype=str)


def _record_snapshot(ctx: JobContext, version: int, at: datetime, *, n_clips: int) -> None:
    """Record when the snapshot was read and how many ready clips it saw.

    The auto-retrain policy measures changes from there; until now the model held the time it
    was queued.
    """
    with ctx.session_factory() as session, begin_write(session):
        ModelRepository(session).record_snapshot(version, at=at, n_clips=n_clips)


def _trainable(clips: Sequence[ReadyClip]) -> tuple[list[ReadyClip], list[str]]:
    """Split the snapshot into clips fit to train on and the public ids of the others.

    A clip is left out when its descriptor vector is not finite or beyond float32 (see
    :func:`service.core.index.finite_rows`) or its sketch is not finite: one such row makes the
    training data rank-deficient ("the training data span has rank r=1") and the fit fails.
    Written by an older version, such a clip is marked ``failed`` by the search index build.
    """
    if not clips:
        return [], []
    ok = finite_rows(np.stack([c.vector for c in clips]))  # (n_clips,)
    with np.errstate(over="ignore", invalid="ignore"):
        ok &= np.array([bool(np.isfinite(c.sketch).all()) for c in clips])
    kept = [c for c, good in zip(clips, ok, strict=True) if good]
    dropped = [c.public_id for c, good in zip(clips, ok, strict=True) if not good]
    if dropped:
        log.warning(
            "training leaves out %d clip(s) with unusable features: %s", len(dropped), dropped
        )
    return kept, dropped


def _without_long_takes(clips: list[ReadyClip]) -> tuple[list[ReadyClip], dict[str, Any]]:
    """Leave out the unlabeled clips much longer than every labeled one (long takes).

    The rule is :func:`kinemetric.evaluate.snapshot.long_unlabeled` (METHOD.md sec 5.9): an
    unlabeled clip longer than ``LONG_TAKE_FACTOR`` times the longest labeled clip would serve
    the semi-supervised terms as an atom that rebuilds every class, and become a hub of clip
    search; a take is searched by its segments. When no clip qualifies, the snapshot is
    unchanged (the same list), so the fit is too.

    Returns
    -------
    kept : list of ReadyClip
        The snapshot without them.
    report : dict
        The model report's ``long_takes``: ``n_clips``, ``clips`` (public ids, at most
        :data:`_MAX_NAMED`), ``threshold_s``, ``longest_labeled_s``, ``factor`` and ``note``
        (None when none was left out).
    """
    durations = [np.nan if c.duration_s is None else float(c.duration_s) for c in clips]
    labels = [UNLABELED if c.label is None else c.label for c in clips]
    rule = long_unlabeled(np.array(durations), np.array(labels, dtype=str))
    report: dict[str, Any] = {
        "n_clips": rule.n_left_out,
        "clips": [],
        "threshold_s": rule.threshold_s,
        "longest_labeled_s": rule.longest_labeled_s,
        "factor": rule.factor,
        "note": None,
    }
    if not rule.n_left_out:
        return clips, report
    out = [c for c, long in zip(clips, rule.mask, strict=True) if long]
    report["clips"] = [c.public_id for c in out[:_MAX_NAMED]]
    report["note"] = (
        f"left out of training: {len(out)} unlabeled clip(s) longer than {rule.threshold_s:.1f} s "
        f"({rule.factor:g} x the longest labeled clip, {rule.longest_labeled_s:.1f} s): long "
        "takes are searched by their segments"
    )
    log.info("training %s: %s", report["note"], report["clips"])
    return [c for c, long in zip(clips, rule.mask, strict=True) if not long], report


def _active_to_compare(
    active: Model | None, descriptor: str
) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
    """Return the params to compare with (the active model's, same descriptor) and its record.

    The stored active model is not scored itself: it was refitted on every clip, the new
    validation queries included, so its scores on them would be training-set figures. Its
    configuration refitted on the same clips as the new candidates is scored instead.
    """
    if active is None:
        return None, None
    if active.descriptor != descriptor:
        basis = f"not compared: model {active.version} is on {active.descriptor}, not {descriptor}"
        return None, {"version": active.version, "basis": basis}
    basis = (
        f"the configuration of model {active.version} refitted on the same clips and scored on "
        "the same queries (the stored model was fitted on every clip, these queries included, "
        "so its own scores on them would be training-set figures)"
    )
    return dict(active.params or {}), {"version": active.version, "basis": basis}


def _label_counts(clips: Sequence[ReadyClip]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for c in clips:
        if c.label is not None:
            counts[c.label] = counts.get(c.label, 0) + 1
    return counts


def _left_out_classes(
    ready: Mapping[str, int],
    with_vector: Mapping[str, int],
    kept: Mapping[str, int],
    descriptor: str,
) -> list[dict[str, Any]]:
    """Labeled classes of the library with no clip in the training snapshot, and why."""
    out = []
    for label in sorted(set(ready) - set(kept)):
        n = int(ready[label])
        if with_vector.get(label):
            reason = (
                f"its {n} labeled clip(s) have stored features that are not finite or beyond "
                "float32: ingest them again"
            )
        else:
            reason = (
                f"its {n} labeled clip(s) have no {descriptor} vector yet: run POST "
                "/v1/admin/reindex"
            )
        out.append({"label": label, "n_clips": n, "reason": reason})
    return out


def _writer(
    version: int,
    rule: str,
    result: SelectionResult,
    path: str,
    counts: Mapping[str, int],
    report: Mapping[str, Any],
) -> Apply:
    def apply(session: Session, now: datetime) -> None:
        models = ModelRepository(session)
        model = models.get(version)
        if model is None or model.status != ModelStatus.TRAINING:
            log.warning("model %d vanished or was settled meanwhile; result dropped", version)
            return
        models.mark_ready(
            model,
            params=result.params,
            metrics=result.metrics,
            file_path=path,
            now=now,
            **counts,
        )
        model.report = dict(report)
        activate, note = decide_activation(rule, result.metrics, models.active(), report)
        model.activation_note = note
        log.info("model %d: %s", version, note)
        if activate and models.activate(model, now=now):
            CatalogRepository(session).bump(now=now)

    return apply


HANDLER = TrainHandler()
