"""Metadata filters of search and listings: which clips a request may return.

A :class:`ClipFilter` is a conjunction of simple conditions on a clip's metadata (label in a
list, label missing, format, skeleton, duration and fps ranges, a name substring, creation time).
Search applies it inside the index (:class:`service.core.index.ExactIndex` ranks only the
matching rows, so the ``k`` best among them are exact); the clip listing turns the same filter
into SQL (:meth:`service.core.db.repositories.ClipRepository.page`).

:class:`ClipMetadata` holds the metadata of the indexed clips as numpy arrays aligned with the
index rows, and :func:`filter_mask` turns a filter into the boolean mask of the rows that match:
a handful of vectorised comparisons on integer codes and floats (the name substring is the one
test that looks at every name).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime

import numpy as np

__all__ = ["ClipFilter", "ClipMetadata", "filter_mask", "to_epoch_us"]


def to_epoch_us(when: datetime) -> int:
    """Return ``when`` as integer microseconds since the Unix epoch (naive means UTC)."""
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    delta = when - datetime(1970, 1, 1, tzinfo=UTC)
    return (delta.days * 86_400 + delta.seconds) * 1_000_000 + delta.microseconds


@dataclass(frozen=True)
class ClipFilter:
    """Conditions a clip must all meet; a field left ``None`` does not filter.

    Parameters
    ----------
    labels : tuple of str, optional
        The clip's label is one of these.
    unlabeled : bool, optional
        True: the clip has no label; False: it has one.
    formats : tuple of str, optional
        The clip's format (``bvh``, ``amc``, ``c3d``, ``joints``) is one of these.
    source_joints : tuple of int, optional
        The clip's own skeleton has one of these numbers of joints (``skeleton.source_joints``:
        31 for an HDM05 ASF, 22 for a Bandai-Namco BVH, ...).
    min_duration_s, max_duration_s : float, optional
        Inclusive bounds of the clip's duration in seconds.
    min_fps, max_fps : float, optional
        Inclusive bounds of the clip's frame rate (frames per second).
    name_contains : str, optional
        The clip's name contains this text, ignoring case (``str.casefold``).
    created_after, created_before : datetime, optional
        Strict bounds of the clip's upload time (naive means UTC).

    A clip whose value is unknown (no skeleton, fps or duration recorded) matches no condition
    on that value.
    """

    labels: tuple[str, ...] | None = None
    unlabeled: bool | None = None
    formats: tuple[str, ...] | None = None
    source_joints: tuple[int, ...] | None = None
    min_duration_s: float | None = None
    max_duration_s: float | None = None
    min_fps: float | None = None
    max_fps: float | None = None
    name_contains: str | None = None
    created_after: datetime | None = None
    created_before: datetime | None = None

    @property
    def is_empty(self) -> bool:
        """Whether no condition is set (every clip matches)."""
        return all(getattr(self, name) is None for name in self.__dataclass_fields__)

    def with_label(self, label: str | None) -> ClipFilter:
        """Return the filter ANDed with the single ``label`` of the v1 API (``None``: as is)."""
        if label is None:
            return self
        labels = (label,) if self.labels is None else tuple(x for x in self.labels if x == label)
        return ClipFilter(**{**self.__dict__, "labels": labels})


def _epoch_s(when: datetime | None) -> float:
    """Return seconds since the Unix epoch (naive means UTC), nan for None."""
    if when is None:
        return float("nan")
    return (when if when.tzinfo is not None else when.replace(tzinfo=UTC)).timestamp()


_FEW_ROWS = 2048
"""Below this many candidate rows ``name_contains`` tests each name; above, it scans them all."""
_SEPARATOR = "\x00"
"""Between the names of :meth:`ClipMetadata.joined_names` (no name holds a control character)."""
_UNKNOWN_TIME = int(np.iinfo(np.int64).min)
"""``created_us`` of a clip whose upload time is unknown: it matches no time bound."""


def _codes(values: Sequence[str | None]) -> tuple[np.ndarray, tuple[str, ...]]:
    """Integer codes of ``values`` (``-1`` for None) and the sorted vocabulary they index."""
    vocab = tuple(sorted({v for v in values if v is not None}))
    where: dict[str | None, int] = {v: i for i, v in enumerate(vocab)}
    codes = np.fromiter((where.get(v, -1) for v in values), dtype=np.int32, count=len(values))
    return codes, vocab


@dataclass(frozen=True, eq=False)
class ClipMetadata:
    """Per-clip metadata as arrays aligned with rows (of an index, or of a row list).

    Parameters
    ----------
    label_codes : ndarray of shape (n_clips,)
        int32 index into ``label_vocab``, -1 when unlabeled.
    label_vocab : tuple of str
        The distinct labels, sorted.
    format_codes : ndarray of shape (n_clips,)
        int32 index into ``format_vocab``, -1 when unknown.
    format_vocab : tuple of str
        The distinct formats, sorted.
    source_joints : ndarray of shape (n_clips,)
        int32 joints of the clip's own skeleton, -1 when unknown.
    duration_s : ndarray of shape (n_clips,)
        float64 duration in seconds, nan when unknown.
    fps : ndarray of shape (n_clips,)
        float64 frames per second, nan when unknown.
    created_us : ndarray of shape (n_clips,)
        int64 upload time, microseconds since the Unix epoch (UTC).
    names_folded : tuple of str
        ``name.casefold()`` of each clip, for ``name_contains``.
    """

    label_codes: np.ndarray
    label_vocab: tuple[str, ...]
    format_codes: np.ndarray
    format_vocab: tuple[str, ...]
    source_joints: np.ndarray
    duration_s: np.ndarray
    fps: np.ndarray
    created_us: np.ndarray
    names_folded: tuple[str, ...] = field(default=())

    @property
    def size(self) -> int:
        """Number of clips described."""
        return int(self.label_codes.shape[0])

    def joined_names(self) -> tuple[str, np.ndarray]:
        """Return every folded name followed by a NUL, as one string, and where each starts.

        Built on first use and kept (the metadata never changes): ``starts`` is int64 of shape
        (n_clips,), the offset of each row's name in the string.
        """
        cached = self.__dict__.get("_joined")
        if cached is None:
            lengths = np.fromiter(
                (len(x) + 1 for x in self.names_folded), dtype=np.int64, count=self.size
            )
            starts = np.zeros(self.size, dtype=np.int64)
            np.cumsum(lengths[:-1], out=starts[1:])
            cached = (_SEPARATOR.join(self.names_folded) + _SEPARATOR, starts)
            object.__setattr__(self, "_joined", cached)
        return cached

    @classmethod
    def build(
        cls,
        *,
        labels: Sequence[str | None],
        names: Sequence[str] | None = None,
        formats: Sequence[str | None] | None = None,
        source_joints: Iterable[int | None] | None = None,
        duration_s: Iterable[float | None] | None = None,
        fps: Iterable[float | None] | None = None,
        created_at: Iterable[datetime | None] | None = None,
    ) -> ClipMetadata:
        """Build from per-clip values in row order; a sequence left out is all unknown.

        Parameters
        ----------
        labels : sequence of str or None
            One per clip; sets the number of clips.
        names, formats, source_joints, duration_s, fps, created_at : sequences, optional
            One value per clip (None when unknown).

        Returns
        -------
        ClipMetadata
            The arrays.

        Raises
        ------
        ValueError
            When a sequence has another length than ``labels``.
        """
        n = len(labels)

        def column(values: Iterable[object] | None, what: str) -> list[object]:
            out: list[object] = [None] * n if values is None else list(values)
            if len(out) != n:
                raise ValueError(f"{what} has {len(out)} values for {n} clips")
            return out

        label_codes, label_vocab = _codes(labels)
        format_codes, format_vocab = _codes(column(formats, "formats"))  # type: ignore[arg-type]
        joints = np.asarray(
            [-1 if j is None else int(j) for j in column(source_joints, "source_joints")],  # type: ignore[call-overload]
            dtype=np.int32,
        ).reshape(n)
        dur = np.asarray(
            [np.nan if d is None else float(d) for d in column(duration_s, "duration_s")],  # type: ignore[arg-type]
            dtype=np.float64,
        ).reshape(n)
        rate = np.asarray(
            [np.nan if f is None else float(f) for f in column(fps, "fps")],  # type: ignore[arg-type]
            dtype=np.float64,
        ).reshape(n)
        times = np.fromiter(  # float s since the epoch: exact to 0.25 us until 2106
            (_epoch_s(c) for c in column(created_at, "created_at")),  # type: ignore[arg-type]
            dtype=np.float64,
            count=n,
        )
        with np.errstate(invalid="ignore"):  # nan (unknown) becomes INT64_MIN below
            created = np.rint(times * 1e6).astype(np.int64)
        created[np.isnan(times)] = _UNKNOWN_TIME
        folded = tuple("" if x is None else str(x).casefold() for x in column(names, "names"))
        return cls(
            label_codes=label_codes,
            label_vocab=label_vocab,
            format_codes=format_codes,
            format_vocab=format_vocab,
            source_joints=joints,
            duration_s=dur,
            fps=rate,
            created_us=created,
            names_folded=folded,
        )

    def take(self, rows: np.ndarray) -> ClipMetadata:
        """Return the metadata of ``rows`` (int array of row positions), in that order."""
        idx = np.asarray(rows, dtype=np.intp)
        return ClipMetadata(
            label_codes=self.label_codes[idx],
            label_vocab=self.label_vocab,
            format_codes=self.format_codes[idx],
            format_vocab=self.format_vocab,
            source_joints=self.source_joints[idx],
            duration_s=self.duration_s[idx],
            fps=self.fps[idx],
            created_us=self.created_us[idx],
            names_folded=tuple(self.names_folded[i] for i in idx.tolist()),
        )


def _in_vocab(codes: np.ndarray, vocab: tuple[str, ...], wanted: Iterable[str]) -> np.ndarray:
    """Rows whose code is that of one of ``wanted`` (a lookup table: 5x faster than isin)."""
    where = {v: i for i, v in enumerate(vocab)}
    keys = [where[w] for w in wanted if w in where]
    if not keys:
        return np.zeros(codes.shape[0], dtype=bool)
    if len(keys) == 1:
        return codes == keys[0]
    table = np.zeros(len(vocab) + 1, dtype=bool)  # slot 0 is code -1, "none"
    table[np.asarray(keys, dtype=np.intp) + 1] = True
    return table[codes + 1]


def filter_mask(meta: ClipMetadata, where: ClipFilter) -> np.ndarray:
    """Tell which rows of ``meta`` meet every condition of ``where``.

    Parameters
    ----------
    meta : ClipMetadata
        The clips' metadata, ``n_clips`` rows.
    where : ClipFilter
        The conditions (all must hold).

    Returns
    -------
    ndarray of shape (n_clips,)
        bool, True for a matching row.
    """
    mask = np.ones(meta.size, dtype=bool)
    if where.labels is not None:
        mask &= _in_vocab(meta.label_codes, meta.label_vocab, where.labels)
    if where.unlabeled is not None:
        mask &= (meta.label_codes < 0) if where.unlabeled else (meta.label_codes >= 0)
    if where.formats is not None:
        mask &= _in_vocab(meta.format_codes, meta.format_vocab, where.formats)
    if where.source_joints is not None:
        joints = np.asarray(sorted(set(where.source_joints)), dtype=np.int32)
        mask &= np.isin(meta.source_joints, joints)
    for values, low, high in (
        (meta.duration_s, where.min_duration_s, where.max_duration_s),
        (meta.fps, where.min_fps, where.max_fps),
    ):
        if low is not None:
            mask &= values >= low  # nan (unknown) compares False
        if high is not None:
            mask &= values <= high
    if where.created_after is not None:
        mask &= meta.created_us > to_epoch_us(where.created_after)
    if where.created_before is not None:
        mask &= (meta.created_us < to_epoch_us(where.created_before)) & (
            meta.created_us != _UNKNOWN_TIME
        )
    if where.name_contains is not None:
        mask &= _name_mask(meta, where.name_contains.casefold(), mask)
    return mask


def _name_mask(meta: ClipMetadata, needle: str, mask: np.ndarray) -> np.ndarray:
    """Rows whose folded name contains ``needle``, among the True rows of ``mask``."""
    rows = np.flatnonzero(mask)
    out = np.zeros(meta.size, dtype=bool)
    if rows.size <= _FEW_ROWS or _SEPARATOR in needle:  # few rows left: test each
        hits = np.fromiter(
            (needle in meta.names_folded[i] for i in rows.tolist()), dtype=bool, count=rows.size
        )
        out[rows[hits]] = True
        return out
    text, starts = meta.joined_names()  # every name once, SEPARATOR after each
    # One C-level scan; a match runs on to the end of its name, so a name matches once and
    # Python touches each matching name only (about 2 ms for 1 % of 100k names).
    pattern = re.compile(re.escape(needle) + f"[^{_SEPARATOR}]*")
    at = np.fromiter((m.start() for m in pattern.finditer(text)), dtype=np.int64)
    out[np.searchsorted(starts, at, side="right") - 1] = True
    return out & mask
