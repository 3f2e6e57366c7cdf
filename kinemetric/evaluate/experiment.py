"""Run retrieval methods over the seeds of the protocol and collect their scores.

For each seed the stratified split of :mod:`kinemetric.evaluate.protocol` is drawn once and shared
by every method, so the methods see the same queries, database and training labels (METHOD.md sec
11). A method is fitted on the training clips only (plus the database clips, unlabeled, when
``transductive``); the normalisation scale comes from the clips it is fitted on. Each query then
ranks the whole database, and also (within-source figures) the database clips of its own source.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.distance import cdist

from kinemetric.evaluate._prescale import FitInputs, ScaleCache
from kinemetric.evaluate.metrics import (
    evaluate_retrieval,
    evaluate_within_groups,
    labeled_groups,
)
from kinemetric.evaluate.protocol import PAPER_SEEDS, Split, encode_labels, stratified_split
from kinemetric.evaluate.report import SeedResult
from kinemetric.evaluate.selection import DEFAULT_LEARNER, fit_with_validation
from kinemetric.features.normalize import per_clip_vgpd
from kinemetric.learn import LEARNERS, MahalanobisMixin, make_learner

__all__ = [
    "METHODS",
    "SELECTED",
    "FeatureSet",
    "MethodSpec",
    "SeedResult",
    "parse_method_specs",
    "run_evaluation",
    "run_method",
]

log = logging.getLogger(__name__)

METHODS: tuple[str, ...] = tuple(LEARNERS)  # the learner registry's names, in its order
SELECTED = "selected"  # the training job's choice: fit_with_validation, Euclidean if it loses
#: Baselines defined on GPD feature blocks: they always run on the VGPD.
VGPD_ONLY: frozenset[str] = frozenset({"b1_relational", "vjrd_afs"})


def _scale_cache(data: FeatureSet, idx: NDArray) -> ScaleCache:
    return ScaleCache(data.X[idx], data.sketch[idx], data.n_frames[idx], data.descriptor)


@dataclass(frozen=True, eq=False)
class FeatureSet:
    """Per-clip features of a labeled collection, as ``kinemetric features`` writes them.

    Attributes
    ----------
    vgpd : ndarray of shape (n_clips, 1683)
        Raw VGPD of every clip (what the VGPD-specific baselines ``b1_relational`` and
        ``vjrd_afs`` use, whatever the descriptor).
    sketch : ndarray of shape (n_clips, n_levels, n_features)
        Per-clip quantile sketches of the raw GPD (for the normalisation scale).
    n_frames : ndarray of shape (n_clips,)
        Frames behind each sketch, after resampling.
    labels : ndarray of str, shape (n_clips,)
        Class of every clip.
    sources : ndarray of str, shape (n_clips,)
        Collection each clip comes from (for per-source and within-source figures).
    paths : ndarray of str, shape (n_clips,)
        Where each clip was read from.
    vectors : ndarray of shape (n_clips, n_descriptor_features) or None
        Raw descriptor vectors of every clip; None means the VGPD itself (``descriptor`` vgpd).
    descriptor : str
        Key of the descriptor of ``vectors``.
    """

    vgpd: NDArray[np.float64]
    sketch: NDArray
    n_frames: NDArray[np.int64]
    labels: NDArray[np.str_]
    sources: NDArray[np.str_]
    paths: NDArray[np.str_]
    vectors: NDArray[np.float64] | None = None
    descriptor: str = "vgpd@1"

    @property
    def X(self) -> NDArray[np.float64]:
        """The descriptor vectors the learners are fitted on."""
        return self.vgpd if self.vectors is None else self.vectors

    @property
    def n_clips(self) -> int:
        """Number of clips."""
        return int(self.vgpd.shape[0])

    def per_clip(self) -> FeatureSet:
        """Return a copy whose VGPD is normalised per clip (METHOD.md sec 3, option ``per_clip``).

        Each clip's GPD is rescaled by its own min/max (sketch levels 0 and -1), so its variance
        describes only the shape of each feature's time course. The paper-literal ablation: fit
        the learners on it with ``norm="none"``. Defined for the ``vgpd`` descriptor only.

        Returns
        -------
        FeatureSet

        Raises
        ------
        ValueError
            For another descriptor.
        """
        if not self.descriptor.startswith("vgpd@"):
            raise ValueError(
                f"per-clip normalisation is defined for the vgpd descriptor, not {self.descriptor}"
            )
        return dataclasses.replace(self, vgpd=per_clip_vgpd(self.vgpd, self.sketch), vectors=None)


@dataclass(frozen=True)
class MethodSpec:
    """One method to evaluate: a learner name, a display name and its parameters.

    Attributes
    ----------
    name : str
        Display name, unique in a run: the learner name, optionally with a ``#variant`` suffix
        (``semi_supervised#no_g``) to compare several settings of one learner.
    learner : str
        Name for :func:`kinemetric.learn.make_learner`.
    params : dict
        Keyword arguments of the learner.
    """

    name: str
    learner: str
    params: dict[str, Any] = field(default_factory=dict)


def parse_method_specs(
    names: Iterable[str], params: Mapping[str, Mapping[str, Any]] | None = None
) -> list[MethodSpec]:
    """Build method specs from names (``learner`` or ``learner#variant``) and per-name params.

    Parameters
    ----------
    names : iterable of str
        Method display names, in report order.
    params : mapping, optional
        Display name -> learner keyword arguments. Parameters given for a plain learner name also
        apply to its variants unless the variant sets them itself.

    Returns
    -------
    list of MethodSpec

    Raises
    ------
    ValueError
        For an unknown learner, a repeated name, or parameters of a method not in ``names``.
    """
    params = {k: dict(v) for k, v in (params or {}).items()}
    names = list(names)
    if len(set(names)) != len(names):
        raise ValueError(f"methods repeat a name: {names}")
    unknown_params = set(params) - set(names) - {n.partition("#")[0] for n in names}
    if unknown_params:
        raise ValueError(
            f"--params name methods that are not evaluated: {sorted(unknown_params)}; "
            f"methods are {names}"
        )
    specs = []
    for name in names:
        learner = name.partition("#")[0]
        if learner not in (*METHODS, SELECTED):
            raise ValueError(
                f"unknown method {name!r}; known methods: {', '.join((*METHODS, SELECTED))}"
            )
        inherited = params.get(learner, {}) if "#" in name else {}
        specs.append(MethodSpec(name, learner, {**inherited, **params.get(name, {})}))
    return specs


def run_method(
    spec: MethodSpec,
    data: FeatureSet,
    split: Split,
    *,
    transductive: bool = False,
    scales: ScaleCache | None = None,
) -> SeedResult:
    """Fit one method on a split's training clips and score its queries against the database.

    Parameters
    ----------
    spec : MethodSpec
        The method.
    data : FeatureSet
        Features of every clip.
    split : Split
        The seed's split.
    transductive : bool, default=False
        Fit on the training clips plus the database clips (unlabeled).
    scales : ScaleCache, optional
        Normalisation scales of this split's fitted clips, shared between methods (built here
        when not given); ``fit_seconds`` then leaves out the shared normalisation.

    Returns
    -------
    SeedResult
    """
    classes, codes = encode_labels(data.labels)
    fit_idx = split.training_indices(transductive=transductive)
    y = split.training_targets(codes, transductive=transductive)
    X = data.vgpd if spec.learner in VGPD_ONLY else data.X
    if spec.learner in VGPD_ONLY:  # its feature blocks index the VGPD
        scales = ScaleCache(data.vgpd[fit_idx], data.sketch[fit_idx], data.n_frames[fit_idx])
    elif scales is None:
        scales = _scale_cache(data, fit_idx)
    details: dict[str, Any] = {}
    if spec.learner != SELECTED:
        fit_in = scales.fit_inputs(spec.learner, spec.params)  # shared scale: not timed
    start = time.perf_counter()
    if spec.learner == SELECTED:
        fit_in, estimator, details = _fit_selected(spec, scales, y)
    else:
        estimator = make_learner(spec.learner, **fit_in.params)
        estimator.fit(
            fit_in.X, y, frame_sketches=fit_in.frame_sketches, frame_counts=fit_in.frame_counts
        )
    fit_seconds = time.perf_counter() - start
    q_in = fit_in.prepare(X[split.query])
    d_in = fit_in.prepare(X[split.database])
    if isinstance(estimator, MahalanobisMixin):  # Euclidean after an embedding
        Q, D = estimator.transform(q_in), estimator.transform(d_in)
        distances = cdist(Q, D, "sqeuclidean")  # pairwise: identical rows tie exactly
        embed_dims = int(Q.shape[1])
    else:  # a query-dependent distance (vjrd_afs)
        distances = np.asarray(estimator.pairwise_distances(q_in, d_in), dtype=np.float64)
        embed_dims = None
    q_labels = codes[split.query]
    d_labels = codes[split.database]
    scores = evaluate_retrieval(None, q_labels, None, d_labels, distances=distances)
    within = evaluate_within_groups(
        None,
        q_labels,
        data.sources[split.query],
        None,
        d_labels,
        data.sources[split.database],
        distances=distances,
    )
    return SeedResult(
        method=spec.name,
        seed=split.seed,
        scores=scores,
        query_labels=classes[q_labels],
        query_groups=labeled_groups(classes[q_labels], split.labeled_classes),
        query_sources=data.sources[split.query],
        within_source=within,
        fit_seconds=fit_seconds,
        embed_dims=embed_dims,
        details=details,
    )


def _fit_selected(
    spec: MethodSpec, scales: ScaleCache, y: NDArray
) -> tuple[FitInputs, Any, dict[str, Any]]:
    """Fit what the training job would activate: the validated choice, or Euclidean if it loses.

    ``spec.params`` override every grid entry (as the job's user parameters do); the learner is
    ``semi_supervised``.
    """
    fit_in = scales.fit_inputs(DEFAULT_LEARNER, spec.params)
    result = fit_with_validation(fit_in.X, y, params=fit_in.params)  # pre-scaled: norm none
    details = {
        "chosen": result.params,
        "beats_euclidean": result.beats_euclidean,
        "loses_to_euclidean": result.loses_to_euclidean,
        "validation_r_precision": result.metrics["validation"]["r_precision"],
        "validation_euclidean": result.metrics["euclidean_baseline"]["r_precision"],
    }
    if not result.loses_to_euclidean:
        return fit_in, result.estimator, details
    base = scales.fit_inputs("euclidean", {})
    return base, make_learner("euclidean", **base.params).fit(base.X, y), details


def _run_seed(
    data: FeatureSet,
    specs: Sequence[MethodSpec],
    seed: int,
    transductive: bool,
    query_fraction: float,
) -> tuple[list[SeedResult], Split]:
    """Every method on one seed's split (a unit of work of :func:`run_evaluation`)."""
    split = stratified_split(data.labels, seed, query_fraction=query_fraction)
    log.info("seed %d: %s", seed, split.describe())
    fit_idx = split.training_indices(transductive=transductive)
    scales = _scale_cache(data, fit_idx)
    results = []
    for spec in specs:
        result = run_method(spec, data, split, transductive=transductive, scales=scales)
        log.info(
            "seed %d %s: R-precision %.4f (%.1f s)",
            seed,
            spec.name,
            result.scores.r_precision,
            result.fit_seconds,
        )
        results.append(result)
    return results, split


_WORKER_DATA: list[FeatureSet] = []  # the data of a worker process of run_evaluation


def _init_worker(data: FeatureSet) -> None:
    _WORKER_DATA[:] = [data]


def _limited_seed(args: tuple) -> tuple[list[SeedResult], Split]:
    from threadpoolctl import threadpool_limits

    *work, blas_threads = args
    with threadpool_limits(limits=blas_threads):
        return _run_seed(_WORKER_DATA[0], *work)


def run_evaluation(
    data: FeatureSet,
    specs: Sequence[MethodSpec],
    *,
    seeds: Sequence[int] = PAPER_SEEDS,
    transductive: bool = False,
    query_fraction: float = 0.1,
    on_result: Callable[[SeedResult], None] | None = None,
    jobs: int = 1,
    blas_threads: int | None = 1,
) -> tuple[list[SeedResult], list[Split]]:
    """Evaluate every method on every seed's split.

    Parameters
    ----------
    data : FeatureSet
        Features of every clip.
    specs : sequence of MethodSpec
        Methods, in report order.
    seeds : sequence of int, default=(0, 1, 2, 3, 4)
        Seeds of the splits.
    transductive : bool, default=False
        Fit on training plus database clips (METHOD.md sec 5.4, "trans").
    query_fraction : float, default=0.1
        Per-class share of queries.
    on_result : callable, optional
        Called with each :class:`SeedResult` as it is ready (progress bars).
    jobs : int, default=1
        Worker processes, one seed at a time each; the results do not depend on it.
    blas_threads : int or None, default=1
        BLAS threads inside each worker process (``jobs > 1`` only; None: the library default).

    Returns
    -------
    results : list of SeedResult
        Seed-major, methods in ``specs`` order.
    splits : list of Split
        The split of each seed.
    """
    if jobs < 1:
        raise ValueError(f"jobs={jobs!r} must be >= 1")
    per_seed: dict[int, tuple[list[SeedResult], Split]] = {}
    if jobs == 1:
        for seed in seeds:
            results, split = _run_seed(data, specs, seed, transductive, query_fraction)
            per_seed[seed] = (results, split)
            for result in results:
                if on_result is not None:
                    on_result(result)
    else:
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(
            max_workers=jobs, initializer=_init_worker, initargs=(data,)
        ) as pool:
            futures = {
                pool.submit(
                    _limited_seed, (specs, seed, transductive, query_fraction, blas_threads)
                ): seed
                for seed in seeds
            }
            for future in as_completed(futures):
                results, split = future.result()
                per_seed[futures[future]] = (results, split)
                for result in results:
                    if on_result is not None:
                        on_result(result)
    ordered = [per_seed[seed] for seed in seeds]
    return [r for results, _ in ordered for r in results], [split for _, split in ordered]
