"""Why a hit is near: each hit's distance split exactly among named feature groups.

Under the answer's metric the squared distance is a quadratic form of the scaled difference
``delta = feature_scale * (x_query - x_hit)``: ``d^2 = delta^T M delta`` with ``M = W W^T`` (the
model's ``components`` are ``W^T``) for ``learned`` and ``M = I`` for ``euclidean``. Its exact
split ``c_g = delta_g^T M delta`` over the groups of
:func:`kinemetric.features.groups.descriptor_groups` sums to ``d^2``; a hit lists the groups of
largest share ``c_g / d^2``.

The index holds embedded vectors only, so the raw vectors of the query (a stored clip) and of
the k hits are read from the database in one query (:meth:`IndexSnapshot.raw_vectors`), and the
contributions of all hits are computed together (docs/BENCHMARKS.md, "Explain").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from service.api.errors import Conflict
from service.api.schemas import ExplainShare
from service.core.index import IndexSnapshot

__all__ = ["explain_hits"]


def explain_hits(
    snapshot: IndexSnapshot,
    metric: str,
    hit_ids: Sequence[str],
    *,
    top: int,
    query_vector: np.ndarray | None = None,
    query_clip: str | None = None,
) -> list[list[ExplainShare]]:
    """Return the ``top`` groups of largest share of each hit's squared distance.

    Parameters
    ----------
    snapshot : IndexSnapshot
        The snapshot that answered.
    metric : {"learned", "euclidean"}
        The metric actually used (``learned`` needs the snapshot's model).
    hit_ids : sequence of str
        The hits, in answer order.
    top : int
        Groups per hit (all of them when the descriptor has fewer).
    query_vector : ndarray of shape (n_features,), optional
        The raw query vector (an uploaded file's); else ``query_clip``'s is read.
    query_clip : str, optional
        The stored query clip.

    Returns
    -------
    list of list of ExplainShare
        One list per hit, largest share first (ties by group order); empty for a hit at
        distance 0 (nothing to explain), or whose vector is gone since the snapshot.

    Raises
    ------
    Conflict
        When the snapshot's descriptor has no feature groups in this version of the library.
    """
    from kinemetric.features.groups import descriptor_groups, distance_shares

    if not hit_ids:
        return []
    try:
        groups = descriptor_groups(snapshot.descriptor)
    except ValueError as exc:
        raise Conflict(
            f"search uses descriptor {snapshot.descriptor}, which this version cannot explain "
            f"({exc}); reindex and retrain"
        ) from exc
    wanted = list(hit_ids) + ([query_clip] if query_vector is None and query_clip else [])
    raw = snapshot.raw_vectors(wanted)
    query = query_vector if query_vector is not None else raw.get(query_clip or "")
    present = [i for i, clip_id in enumerate(hit_ids) if clip_id in raw]
    out: list[list[ExplainShare]] = [[] for _ in hit_ids]
    if query is None or not present:
        return out
    hits = np.stack([raw[hit_ids[i]] for i in present])  # (n_present, n_features)
    delta = (np.asarray(query, dtype=np.float64) - hits) * snapshot.feature_scale
    components = None
    if metric == "learned":
        if snapshot.model is None:  # pragma: no cover - effective_metric falls back first
            raise ValueError("no model: the learned metric is not available")
        components = snapshot.model.components
    shares = distance_shares(groups.contributions(delta, components))  # (n_present, n_groups)
    order = np.argsort(-shares, axis=1, kind="stable")[:, :top]
    for row, i in enumerate(present):
        if not shares[row].any():
            continue
        out[i] = [
            ExplainShare(
                group=groups.groups[g].name,
                share=float(shares[row, g]),
                block=groups.groups[g].block,
                key=groups.groups[g].key,
            )
            for g in order[row].tolist()
        ]
    return out
