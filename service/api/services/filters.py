"""Checks shared by the filters of search and of the clip listing."""

from __future__ import annotations

import difflib
from collections.abc import Sequence

from service.api.errors import UnprocessableEntity
from service.api.inputs import shown

__all__ = ["check_known_labels"]

_MAX_SUGGESTIONS = 3


def check_known_labels(labels: Sequence[str], known: Sequence[str], where: str) -> None:
    """Refuse with 422 any of ``labels`` not in ``known``, naming the closest known labels.

    Raises
    ------
    UnprocessableEntity
        ``"filter.labels: no searchable clip is labeled 'wlak'; closest labels: 'walk', …"``.
    """
    have = set(known)
    for label in labels:
        if label in have:
            continue
        if not known:
            raise UnprocessableEntity(
                f"{where}: no clip is labeled {shown(label)}: no clip has a label yet"
            )
        close = difflib.get_close_matches(label, list(known), n=_MAX_SUGGESTIONS, cutoff=0.6)
        if not close:  # never an empty suggestion: the most similar ones, however far
            close = difflib.get_close_matches(label, list(known), n=_MAX_SUGGESTIONS, cutoff=0)
        raise UnprocessableEntity(
            f"{where}: no clip is labeled {shown(label)}; closest labels: "
            + ", ".join(shown(c) for c in close)
        )
