"""Model selection for the training job: pick the learner's configuration on held-back labels.

METHOD.md sec 5.4: the paper's residual terms help only at small weights, and by a few points; so
the training job fits a small grid of configurations (``beta_g`` in {0, 0.03, 0.3} and ``beta_sr``
in {0, 0.03, 0.1, 0.3}, 0 meaning that term is off; the dev-set favourite ``beta_g = 0.03,
beta_sr = 0.1`` first), scores each by validation R-precision on labeled clips it held back, and
reports the Euclidean baseline on the same clips beside it, so that the caller never activates a
model that loses to Euclidean without knowing it.

Validation protocol:

- per labeled class with ``n_c >= 2`` clips, ``min(n_c - 1, max(1, round(f n_c)))`` clips are held
  back (``f = validation_fraction``); classes with one clip keep it for fitting; if no class would
  keep two clips (the learner needs a same-class pair), the largest class keeps two;
- every configuration is fitted on the other clips (labeled and unlabeled) and embeds them; the
  normalisation scale is fitted once on every clip (it uses no label) and the work that does not
  depend on the β weights (span, pair scatters, group lasso, sparse coding) once for the grid
  (:class:`kinemetric.learn.trace_ratio.SharedTerms`), then once more for the refit;
- each held-back clip queries the fitted clips. The unlabeled clips are ranked too, but their
  relevance is unknown, so they are dropped from the ranked list before scoring (a condensed list):
  counting an unlabeled clip of the right class as a miss would penalise exactly the methods that
  pull unlabeled clips towards their class;
- the chosen configuration is refitted on all clips: the first (preferred) grid entry unless the
  best one (highest R-precision, then mAP, then earliest) beats it by more than one standard error
  of the per-query differences (``rule="one_se"``), or simply the best (``rule="best"``);
- the chosen configuration is compared, query by query on the same held-back clips, with the
  Euclidean baseline and (``compare``: the active model's parameters) with another configuration
  fitted on the same clips; each comparison gives the mean of the paired differences and its
  standard error ``std(d, ddof=1) / sqrt(n)`` (:func:`paired_difference`), so the caller can tell
  a difference from noise.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from sklearn.utils import check_random_state

from kinemetric.errors import KinemetricError
from kinemetric.evaluate._prescale import ScaleCache
from kinemetric.evaluate.metrics import RetrievalScores, evaluate_retrieval
from kinemetric.features.descriptor import get_descriptor
from kinemetric.learn import SemiSupervisedTraceRatio, make_learner
from kinemetric.learn.terms import FeedbackPairs
from kinemetric.learn.trace_ratio import SharedTerms

__all__ = [
    "DEFAULT_GRID",
    "DEFAULT_LEARNER",
    "PREFERRED",
    "TIE_SE",
    "InsufficientLabelsError",
    "SelectionResult",
    "fit_with_validation",
    "is_unlabeled",
    "paired_difference",
    "validation_split",
]

log = logging.getLogger(__name__)

DEFAULT_LEARNER = "semi_supervised"
PREFERRED: dict[str, float] = {"beta_g": 0.03, "beta_sr": 0.1}  # best on the dev set (RESULTS.md)
_BETAS_G = (0.0, 0.03, 0.3)
_BETAS_SR = (0.0, 0.03, 0.1, 0.3)
DEFAULT_GRID: tuple[dict[str, float], ...] = (
    PREFERRED,
    *(
        {"beta_g": bg, "beta_sr": bs}
        for bg in _BETAS_G
        for bs in _BETAS_SR
        if {"beta_g": bg, "beta_sr": bs} != PREFERRED
    ),
)
SELECTION_RULES = ("one_se", "best")
_CAPS = ("max_rank", "max_unlabeled")  # learner parameters recorded in metrics["fitted"]
MIN_LABELED_CLASSES = 2
MIN_CLIPS_PER_CLASS = 2
TIE_SE = 2.0
"""A paired difference whose mean is within this many standard errors of 0 is a tie (about a
95 % two-sided band under the normal approximation; METHOD.md sec 5.4)."""

Progress = Callable[[float, str], None]


class InsufficientLabelsError(KinemetricError, ValueError):
    """Too few labeled clips to fit and validate a learned distance.

    Parameters
    ----------
    message : str
        What is missing, for a person.
    n_labeled : int
        Labeled clips given.
    n_more_needed : int
        The fewest further labeled clips that would make selection possible.
    """

    def __init__(self, message: str, *, n_labeled: int, n_more_needed: int) -> None:
        super().__init__(message)
        self.message = message
        self.n_labeled = n_labeled
        self.n_more_needed = n_more_needed


@dataclass(frozen=True, eq=False)
class SelectionResult:
    """What :func:`fit_with_validation` returns.

    Attributes
    ----------
    estimator : estimator
        The chosen configuration refitted on every clip; ``transform`` embeds raw descriptor
        vectors (its ``feature_scale_`` includes the descriptor's normalisation).
    params : dict
        The parameters the estimator was built with (grid entry, then user overrides).
    metrics : dict
        ``validation`` (scores of the chosen configuration), ``euclidean_baseline`` (Euclidean on
        the same normalised vectors), ``grid`` (one entry per configuration), ``beats_euclidean``
        (bool: the chosen configuration's validation R-precision is above the baseline's),
        ``loses_to_euclidean`` (below it: do not activate), ``margin_over_euclidean``, the
        selection ``rule`` with ``chosen_index``/``best_index`` and the best configuration's gain
        over the preferred one with its standard error, and ``n_labeled``/``n_validation``/
        ``n_fit`` counts, the ``descriptor`` key, and ``fitted``: the refitted model's ``rank``
        and ``n_components``, the caps it was fitted with (``max_rank``, ``max_unlabeled``) and,
        for a learner that records it, the configuration it actually applied
        (``fitted_config_``: effective β weights, ``semi_supervised``, ``fallback``).
        ``classes``: per labeled class ``{"n_clips", "n_fit", "n_validation"}``; ``left_out``:
        ``[{"label", "n_clips", "reason"}]`` for classes that give no validation query.
        ``paired``: ``{"euclidean": ..., "compare": ... or None}``, each the
        :func:`paired_difference` of the chosen configuration minus the other on the same
        queries; ``compare`` (when asked) also holds the other configuration's ``params``, scores
        and ``grid_index`` (the grid row it equals, which is then not fitted again).
        Plain Python values, JSON-ready.
    descriptor : str or None
        Key (``"name@version"``) of the descriptor the estimator embeds (None: other features).
    """

    estimator: Any
    params: dict[str, Any]
    metrics: dict[str, Any] = field(default_factory=dict)
    descriptor: str | None = None

    @property
    def beats_euclidean(self) -> bool:
        """Whether the chosen model's validation R-precision is above Euclidean's."""
        return bool(self.metrics.get("beats_euclidean", False))

    @property
    def loses_to_euclidean(self) -> bool:
        """Whether the chosen model's validation R-precision is below Euclidean's.

        The condition under which a model should not be activated. A tie is not a loss: on a
        validation set of a few dozen clips ties are common, and the learned model is then still
        the better bet on unseen clips (RESULTS.md, "Model selection").
        """
        return bool(self.metrics.get("loses_to_euclidean", False))


def is_unlabeled(y: ArrayLike) -> NDArray[np.bool_]:
    """Mark the unlabeled entries of a target vector (``-1`` or ``"-1"``).

    Parameters
    ----------
    y : array-like, shape (n_clips,)
        Labels, integers or strings.

    Returns
    -------
    ndarray of bool, shape (n_clips,)
    """
    y = np.asarray(y)
    if y.dtype.kind in "iuf":
        return y == -1
    return np.array([str(v) == "-1" for v in y.tolist()], dtype=bool)


def validation_split(
    y: ArrayLike, *, validation_fraction: float = 0.25, random_state: Any = 0
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Hold back a stratified part of the labeled clips.

    Parameters
    ----------
    y : array-like, shape (n_clips,)
        Labels with ``-1`` (or ``"-1"``) for unlabeled clips.
    validation_fraction : float, default=0.25
        Share of each labeled class held back.
    random_state : int, RandomState or None, default=0
        Seed of the draw.

    Returns
    -------
    fit_index : ndarray of int
        Sorted indices of the clips the candidates are fitted on (all unlabeled clips included).
    validation_index : ndarray of int
        Sorted indices of the held-back labeled clips.

    Raises
    ------
    InsufficientLabelsError
        With fewer than 2 labeled classes of at least 2 clips each.
    """
    if not 0.0 < validation_fraction < 1.0:
        raise ValueError(f"validation_fraction={validation_fraction} must be in (0, 1)")
    y = np.asarray(y)
    unlabeled = is_unlabeled(y)
    _check_enough_labels(y[~unlabeled])
    rng = check_random_state(random_state)
    labeled_index = np.flatnonzero(~unlabeled)
    keys = y[labeled_index].astype(str)
    classes = np.unique(keys)
    members = [rng.permutation(labeled_index[keys == cls]) for cls in classes]
    sizes = np.array([m.size for m in members])
    share = np.floor(validation_fraction * sizes + 0.5)  # rounded half up
    n_hold = np.where(
        sizes >= MIN_CLIPS_PER_CLASS, np.minimum(sizes - 1, np.maximum(1, share)), 0
    ).astype(int)
    if not np.any(sizes - n_hold >= 2):
        # The fit needs one same-class pair: the largest class keeps two clips (with 2 classes
        # of 2 clips each, one class keeps both and the other gives the only query).
        big = int(np.argmax(sizes))
        n_hold[big] = max(0, sizes[big] - 2)
    held = [m[:k] for m, k in zip(members, n_hold, strict=True)]
    validation_index = np.sort(np.concatenate(held))
    fit_index = np.setdiff1d(np.arange(y.size), validation_index)
    return fit_index, validation_index


def fit_with_validation(
    X: ArrayLike,
    y: ArrayLike,
    frame_sketches: ArrayLike | None = None,
    frame_counts: ArrayLike | None = None,
    *,
    params: Mapping[str, Any] | None = None,
    grid: Sequence[Mapping[str, Any]] = DEFAULT_GRID,
    validation_fraction: float = 0.25,
    random_state: Any = 0,
    progress: Progress | None = None,
    learner: str = DEFAULT_LEARNER,
    rule: str = "one_se",
    descriptor: str | None = None,
    compare: Mapping[str, Any] | None = None,
    must_link: ArrayLike | None = None,
    cannot_link: ArrayLike | None = None,
) -> SelectionResult:
    """Fit each configuration of ``grid``, pick the best on held-back labels, refit it on all.

    Parameters
    ----------
    X : array-like of shape (n_clips, n_features)
        Raw descriptor vectors of every training clip.
    y : array-like, shape (n_clips,)
        Labels, ``-1`` (or ``"-1"``) for unlabeled clips.
    frame_sketches : array-like of shape (n_clips, n_levels, 1683), optional
        Per-clip GPD quantile sketches; when given, the normalisation scale
        (``global_robust``) is fitted once on every clip (it uses no label) and serves the
        validation fits and the refit; when None, the GPD blocks of ``X`` are taken as
        normalised.
    frame_counts : array-like of shape (n_clips,), optional
        Frames behind each sketch (weights of the merged percentiles).
    params : mapping, optional
        User parameters; they override the grid's values for every configuration.
    grid : sequence of mappings, default=DEFAULT_GRID
        Candidate parameter sets for the learner, in order of preference on ties.
    validation_fraction : float, default=0.25
        Share of each labeled class held back for validation.
    random_state : int, RandomState or None, default=0
        Seed of the hold-out draw.
    progress : callable, optional
        ``progress(fraction, message)`` with ``fraction`` in [0, 1], called as work advances.
    learner : str, default="semi_supervised"
        Name for :func:`kinemetric.learn.make_learner`.
    rule : {"one_se", "best"}, default="one_se"
        ``"best"`` takes the highest validation R-precision. ``"one_se"`` keeps the grid's first
        (preferred) configuration unless the best one beats it by more than one standard error of
        their per-query differences: with a few dozen validation queries, the plain maximum mostly
        picks noise (RESULTS.md, "Model selection").
    descriptor : str, optional
        Name or key of the clip descriptor of ``X``
        (:func:`kinemetric.features.descriptor.fit_descriptor_scale` gives the scale); None for
        other features, which the learner's own ``norm`` scales (VGPD-sized ``X`` with sketches,
        or features taken as normalised).
    compare : mapping, optional
        Parameters of another configuration of ``learner`` (the active model's) to fit on the
        same clips and compare with the chosen one on the same queries (``metrics["paired"]
        ["compare"]``); a grid row with the same parameters is reused, not fitted again.
        Parameters the learner refuses are recorded as ``error`` instead of failing the
        selection.
    must_link, cannot_link : array-like of shape (n_pairs, 2), optional
        Feedback pairs, row indices into ``X`` (see
        :meth:`~kinemetric.learn.SemiSupervisedTraceRatio.fit`), given to every fit of a
        learner that takes them. The validation fits get only the pairs whose two clips are
        both fitted (a pair touching a held-back query would tell the fit that query's
        neighbours, and inflate its score); the refit gets them all. ``metrics["feedback"]``
        counts both.

    Returns
    -------
    SelectionResult
        The refitted estimator, its parameters and the validation metrics.

    Raises
    ------
    InsufficientLabelsError
        With fewer than 2 labeled classes of at least 2 clips each; the message says how many more
        labeled clips are needed.
    """
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y)
    if X.ndim != 2 or X.shape[0] != y.shape[0]:
        raise ValueError(f"X has shape {X.shape} but y has {y.shape[0]} labels")
    sketches = None if frame_sketches is None else np.asarray(frame_sketches)
    counts = None if frame_counts is None else np.asarray(frame_counts)
    if not grid:
        raise ValueError("grid is empty: give at least one configuration")
    report = _monotone(progress)
    user = dict(params or {})
    fit_idx, val_idx = validation_split(
        y, validation_fraction=validation_fraction, random_state=random_state
    )
    links = FeedbackPairs.of(must_link, cannot_link, X.shape[0])
    fit_links = {
        "must_link": _pairs_within(links.must_link, fit_idx),
        "cannot_link": _pairs_within(links.cannot_link, fit_idx),
    }
    codes = _codes(y)
    fit_known = fit_idx[codes[fit_idx] >= 0]  # labeled fitted clips: the condensed database
    cfgs = [_jsonable({**dict(entry), **user}) for entry in grid]
    compare_cfg = None if compare is None else _jsonable(dict(compare))
    compare_row = None if compare_cfg is None else _index(cfgs, compare_cfg)
    extra_fit = compare_cfg is not None and compare_row is None
    n_steps = len(grid) + 2 + extra_fit  # baseline, every configuration, [compare], the refit
    report(0.0, f"model selection: {len(grid)} configurations, {val_idx.size} validation clips")

    # One normalisation scale, fitted on every clip (it uses no label), serves the candidates
    # and the refit, as the evaluation's `selected` does (see _prescale): the merge of the
    # sketches runs once, and the fit clips' sketches (2.2 GB at 10,000 clips) are not copied.
    final_scales = ScaleCache(X, sketches, counts, descriptor)
    scales = final_scales.subset(fit_idx)

    # What does not depend on the beta weights (span, pair scatters, reconstructions) is
    # computed once for the grid's fits on the same clips (issue 13 item 1).
    shared = SharedTerms()

    def _fit_and_score(
        name: str, cfg: dict[str, Any], step: int, what: str
    ) -> tuple[RetrievalScores, float, dict[str, Any] | None]:
        start = time.perf_counter()
        fit_in = scales.fit_inputs(name, cfg)
        est_params = _with_progress(
            name, fit_in.params, report, step / n_steps, 1 / n_steps, prefix=what
        )
        est = make_learner(name, **est_params)
        extra = {"shared": shared, **fit_links} if isinstance(est, SemiSupervisedTraceRatio) else {}
        est.fit(
            fit_in.X,
            y[fit_idx],
            frame_sketches=fit_in.frame_sketches,
            frame_counts=fit_in.frame_counts,
            **extra,
        )
        scores = evaluate_retrieval(
            est.transform(fit_in.prepare(X[val_idx])),
            codes[val_idx],
            est.transform(fit_in.prepare(X[fit_known])),
            codes[fit_known],
        )
        return scores, time.perf_counter() - start, _fitted_config(est)

    baseline_cfg = {"norm": user["norm"]} if "norm" in user else {}
    baseline, base_s, _ = _fit_and_score("euclidean", baseline_cfg, 0, "euclidean baseline")
    report(1 / n_steps, f"euclidean baseline: R-precision {baseline.r_precision:.3f}")
    if rule not in SELECTION_RULES:
        raise ValueError(f"rule={rule!r} must be one of {SELECTION_RULES}")
    rows: list[dict[str, Any]] = []
    per_query: list[NDArray[np.float64]] = []
    for i, cfg in enumerate(cfgs):
        scores, seconds, fitted_cfg = _fit_and_score(
            learner, cfg, i + 1, f"configuration {i + 1} of {len(grid)}"
        )
        per_query.append(scores.query_r_precision)
        row = {"params": cfg, **_scores_json(scores), "fit_seconds": seconds}
        if fitted_cfg is not None:  # what the fit applied (a fallback shows here)
            row["fitted"] = fitted_cfg
        rows.append(row)
        report(
            (i + 2) / n_steps,
            f"configuration {i + 1}/{len(grid)} {_describe(cfg)}: "
            f"R-precision {scores.r_precision:.3f}",
        )
    top = max(range(len(rows)), key=lambda i: (rows[i]["r_precision"], rows[i]["map"], -i))
    best, gain, se = top, 0.0, 0.0
    if rule == "one_se" and top != 0:
        diff = per_query[top] - per_query[0]
        diff = diff[np.isfinite(diff)]
        gain = float(diff.mean()) if diff.size else 0.0
        se = float(diff.std(ddof=1) / np.sqrt(diff.size)) if diff.size > 1 else float("inf")
        if gain <= se:
            best = 0
    chosen = {**dict(grid[best]), **user}
    compared = None
    if compare_cfg is not None:
        compared, compare_scores = _compare(
            compare_cfg, compare_row, rows, per_query, n_steps, _fit_and_score, learner
        )
        if compare_scores is not None:
            compared.update(paired_difference(per_query[best], compare_scores))
    # The grid's copies of the fit clips (their raw and scaled rows, the shared terms' scaled X
    # and span: about 0.8 GB at 10,000 clips) are not needed by the refit: free them before it.
    shared.clear()
    scales.clear()
    start = time.perf_counter()
    report((n_steps - 1) / n_steps, f"refit of {_describe(chosen)} on all {y.size} clips")
    refit_params = _with_progress(
        learner, chosen, report, (n_steps - 1) / n_steps, 1 / n_steps, prefix="refit"
    )
    # The refit on every clip: the same pre-scaling, then the scale moves into the model.
    final = final_scales.fit_inputs(learner, refit_params)
    estimator = make_learner(learner, **final.params)
    if isinstance(estimator, SemiSupervisedTraceRatio):
        estimator.fit(final.X, y, must_link=links.must_link, cannot_link=links.cannot_link)
    else:
        estimator.fit(final.X, y)
    final.adopt(estimator, refit_params.get("norm", make_learner(learner).get_params()["norm"]))
    if "progress" in refit_params:
        estimator.set_params(progress=None)  # the stored model keeps no callback
    refit_s = time.perf_counter() - start
    margin = rows[best]["r_precision"] - baseline.r_precision
    beats = bool(margin > 0)
    if margin < 0:
        log.warning(
            "the chosen configuration %s loses to Euclidean on validation "
            "(R-precision %.4f vs %.4f)",
            _describe(chosen),
            rows[best]["r_precision"],
            baseline.r_precision,
        )
    report(1.0, f"chosen {_describe(chosen)}; margin over Euclidean {margin:+.3f}")
    metrics = {
        "validation": {**_scores_json_row(rows[best]), "params": _jsonable(chosen)},
        "euclidean_baseline": {**_scores_json(baseline), "fit_seconds": base_s},
        "grid": rows,
        "chosen_index": int(best),
        "rule": rule,
        "best_index": int(top),
        "best_gain_over_preferred": gain,
        "best_gain_standard_error": se,
        "beats_euclidean": beats,
        "loses_to_euclidean": bool(margin < 0),
        "margin_over_euclidean": float(margin),
        "learner": learner,
        "n_labeled": int(np.count_nonzero(codes >= 0)),
        "n_validation": int(val_idx.size),
        "n_fit": int(fit_idx.size),
        "refit_seconds": refit_s,
        "feedback": {
            "n_must_link": int(len(links.must_link)),
            "n_cannot_link": int(len(links.cannot_link)),
            "n_must_link_validation_fits": int(len(fit_links["must_link"])),
            "n_cannot_link_validation_fits": int(len(fit_links["cannot_link"])),
        },
        **_class_counts(y, codes, fit_idx, val_idx),
        "paired": {
            "euclidean": paired_difference(per_query[best], baseline.query_r_precision),
            "compare": compared,
        },
    }
    # What the stored model is: its span and caps (transform needs only components_ and scale).
    fitted = {
        k: getattr(estimator, k + "_")
        for k in ("rank", "n_components")
        if hasattr(estimator, k + "_")
    }
    fitted.update({k: v for k, v in estimator.get_params().items() if k in _CAPS})
    fitted.update(_fitted_config(estimator) or {})
    metrics["fitted"] = _jsonable(
        {k: (int(v) if isinstance(v, np.integer) else v) for k, v in fitted.items()}
    )
    key = None if descriptor is None else get_descriptor(descriptor).key
    metrics["descriptor"] = key
    return SelectionResult(
        estimator=estimator, params=_jsonable(chosen), metrics=metrics, descriptor=key
    )


def paired_difference(a: ArrayLike, b: ArrayLike) -> dict[str, Any]:
    """Compare two methods query by query: the mean difference, its standard error, a verdict.

    Parameters
    ----------
    a, b : array-like of shape (n_queries,)
        Per-query scores (R-precision) of two methods on the same queries, NaN where a query
        was not scored; only queries scored by both count.

    Returns
    -------
    dict
        ``mean`` (mean of ``a - b``), ``se`` (``std(a - b, ddof=1) / sqrt(n)``, None below two
        queries), ``n_queries`` (n), ``tie_se`` (:data:`TIE_SE`) and ``verdict``: ``"better"``
        when ``mean > TIE_SE * se``, ``"worse"`` when ``mean < -TIE_SE * se``, otherwise (and
        below two queries, where noise cannot be measured) ``"tie"``.

    Examples
    --------
    >>> out = paired_difference([0.5, 0.7, 0.6], [0.5, 0.6, 0.7])
    >>> out["verdict"], out["n_queries"], round(out["mean"], 3), round(out["se"], 3)
    ('tie', 3, 0.0, 0.058)
    """
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)  # (n_queries,)
    d = d[np.isfinite(d)]
    n = int(d.size)
    mean = float(d.mean()) if n else 0.0
    se = float(d.std(ddof=1) / np.sqrt(n)) if n > 1 else None
    verdict = "tie"
    if se is not None and mean > TIE_SE * se:
        verdict = "better"
    elif se is not None and mean < -TIE_SE * se:
        verdict = "worse"
    return {"mean": mean, "se": se, "n_queries": n, "tie_se": TIE_SE, "verdict": verdict}


def _compare(
    cfg: dict[str, Any],
    row: int | None,
    rows: Sequence[Mapping[str, Any]],
    per_query: Sequence[NDArray[np.float64]],
    n_steps: int,
    fit_and_score: Callable[..., tuple[RetrievalScores, float, Any]],
    learner: str,
) -> tuple[dict[str, Any], NDArray[np.float64] | None]:
    """Scores of the ``compare`` configuration: its grid row, or a fit of its own."""
    if row is not None:
        scores = {k: rows[row][k] for k in ("r_precision", "map", "nn1", "n_queries")}
        return {"params": cfg, "grid_index": row, **scores}, per_query[row]
    try:
        fitted, seconds, _ = fit_and_score(
            learner, cfg, n_steps - 2, "active model's configuration"
        )
    except (ValueError, TypeError) as exc:  # e.g. a parameter this learner no longer takes
        log.warning("the configuration %s to compare with cannot be fitted: %s", cfg, exc)
        return {"params": cfg, "grid_index": None, "error": str(exc)}, None
    out = {"params": cfg, "grid_index": None, **_scores_json(fitted), "fit_seconds": seconds}
    return out, fitted.query_r_precision


def _pairs_within(pairs: NDArray, subset: NDArray) -> NDArray[np.int64]:
    """Keep the pairs with both clips in the sorted ``subset``, as row indices into it."""
    pos = np.searchsorted(subset, pairs)  # (n_pairs, 2)
    inside = (pos < subset.size) & (subset[np.minimum(pos, subset.size - 1)] == pairs)
    return pos[inside.all(axis=1)].astype(np.int64)


def _index(cfgs: Sequence[Mapping[str, Any]], cfg: Mapping[str, Any]) -> int | None:
    return next((i for i, c in enumerate(cfgs) if dict(c) == dict(cfg)), None)


def _fitted_config(estimator: Any) -> dict[str, Any] | None:
    """Return the learner's ``fitted_config_`` (what the fit applied), JSON-ready, or None."""
    cfg = getattr(estimator, "fitted_config_", None)
    return None if cfg is None else _jsonable(dict(cfg))


def _class_counts(
    y: NDArray, codes: NDArray[np.int64], fit_idx: NDArray[np.intp], val_idx: NDArray[np.intp]
) -> dict[str, Any]:
    """Per labeled class: clips, fitted and held back; and the classes with no query, and why."""
    labels = np.unique(y[codes >= 0].astype(str))  # code k names labels[k]
    n_fit = np.bincount(codes[fit_idx][codes[fit_idx] >= 0], minlength=labels.size)
    n_val = np.bincount(codes[val_idx], minlength=labels.size)
    classes, left_out = {}, []
    for k, label in enumerate(labels.tolist()):
        n = int(n_fit[k] + n_val[k])
        classes[label] = {"n_clips": n, "n_fit": int(n_fit[k]), "n_validation": int(n_val[k])}
        if n_val[k] == 0:
            reason = (
                "1 labeled clip: it is fitted (as a different-class example) but gives no "
                "same-class pair and no validation query"
                if n == 1
                else f"{n} labeled clips, all kept for fitting (the fit needs a same-class "
                "pair): no validation query"
            )
            left_out.append({"label": label, "n_clips": n, "reason": reason})
    return {"classes": classes, "left_out": left_out}


def _monotone(progress: Progress | None) -> Progress:
    """Wrap ``progress`` so the fractions it sees never go down (sub-steps may round back)."""
    last = 0.0

    def report(fraction: float, message: str) -> None:
        nonlocal last
        last = max(last, min(float(fraction), 1.0))
        if progress is not None:
            progress(last, message)

    return report


def _with_progress(
    name: str,
    params: Mapping[str, Any],
    report: Progress,
    start: float,
    width: float,
    *,
    prefix: str = "",
) -> dict[str, Any]:
    """Pass a sub-range of the progress to learners that report their own fit's progress.

    The learner's messages are prefixed with ``prefix`` (the step: "configuration 3 of 12",
    "refit"), so a job's progress says where in the selection it is.
    """
    params = dict(params)
    if "progress" in make_learner(name).get_params() and params.get("progress") is None:

        def forward(fraction: float, message: str) -> None:
            text = f"{prefix}: {message}" if prefix else message
            report(start + width * min(max(fraction, 0.0), 1.0), text)

        params["progress"] = forward
    return params


def _check_enough_labels(labeled_y: NDArray) -> None:
    keys, counts = np.unique(labeled_y.astype(str), return_counts=True)
    top = np.sort(counts)[::-1][:MIN_LABELED_CLASSES].tolist()
    top += [0] * (MIN_LABELED_CLASSES - len(top))
    n_more = sum(max(0, MIN_CLIPS_PER_CLASS - c) for c in top)
    if n_more == 0:
        return
    n_ok = int(np.count_nonzero(counts >= MIN_CLIPS_PER_CLASS))
    raise InsufficientLabelsError(
        f"training needs at least {MIN_LABELED_CLASSES} labeled classes with at least "
        f"{MIN_CLIPS_PER_CLASS} labeled clips each (at least "
        f"{MIN_LABELED_CLASSES * MIN_CLIPS_PER_CLASS} labeled clips); got {labeled_y.size} "
        f"labeled clips in {keys.size} classes, {n_ok} of them with {MIN_CLIPS_PER_CLASS} or "
        f"more: label at least {n_more} more clip{'s' if n_more != 1 else ''}",
        n_labeled=int(labeled_y.size),
        n_more_needed=int(n_more),
    )


def _codes(y: NDArray) -> NDArray[np.int64]:
    """Integer class codes, -1 for unlabeled clips."""
    unlabeled = is_unlabeled(y)
    codes = np.full(y.shape[0], -1, dtype=np.int64)
    _, inverse = np.unique(y[~unlabeled].astype(str), return_inverse=True)
    codes[~unlabeled] = inverse
    return codes


def _scores_json(scores: RetrievalScores) -> dict[str, float]:
    return {
        "r_precision": float(scores.r_precision),
        "map": float(scores.map),
        "nn1": float(scores.nn1),
        "n_queries": scores.n_scored,
    }


def _scores_json_row(row: Mapping[str, Any]) -> dict[str, Any]:
    return {k: row[k] for k in ("r_precision", "map", "nn1", "n_queries", "fit_seconds")}


def _jsonable(cfg: Mapping[str, Any]) -> dict[str, Any]:
    return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in cfg.items()}


def _describe(cfg: Mapping[str, Any]) -> str:
    return "(" + ", ".join(f"{k}={v}" for k, v in cfg.items()) + ")" if cfg else "(defaults)"
