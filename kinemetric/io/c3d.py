"""C3D reader: labelled marker trajectories to the 15 canonical joints.

Library choice: ``c3d`` (py-c3d, MIT, EmbodiedCognition/py-c3d) rather than ``ezc3d``.
py-c3d is pure Python over numpy, so it installs the same everywhere with no compiled wheel to
match; it reads from any seekable file object, so the bytes of an upload are parsed from an
``io.BytesIO`` without a temporary file (``ezc3d.c3d`` takes only a path); it writes C3D too,
which the tests use to build their files; and it is maintained (0.6.0 supports Python
3.9-3.13). Its reader is a Python loop per frame, fast enough for clips of a few thousand
frames; ezc3d would be faster but needs a file on disk.

What the reader does, in order:

1. Parse header and parameters with ``c3d.Reader``; any exception the library raises on
   malformed bytes becomes :class:`~kinemetric.errors.C3DParseError`.
2. Check that the frame count the header claims fits in the bytes that follow the data start,
   before anything is allocated, so a header claiming 10^9 frames costs nothing.
3. Pick the first marker set of :data:`kinemetric.io.markersets.MARKER_SETS` whose markers are
   all labelled (case-insensitive, subject prefixes dropped); none: an error naming the closest
   set and its missing markers.
4. Read only those markers' trajectories. A sample is missing when the library flags it
   (residual < 0), or its coordinates are all zero or not finite. Gaps of at most
   ``max_gap_frames`` are filled: linearly inside the clip, by holding the nearest sample at
   its start or end; a longer gap is an error naming the marker and the frames.
5. Scale by ``POINT:UNITS`` to metres (a marker or joint farther than 1e6 m from the origin is
   an error naming it and the frame; ``POINT:RATE`` must be 0.1-10,000 fps; labels have
   padding NULs stripped and other control characters replaced by U+FFFD, see
   :mod:`kinemetric.io.limits`), compute joint centres (see
   :mod:`kinemetric.io.markersets`), and rotate so that the up axis guessed from the data
   (ankles to head) becomes +Y, right-handed, recorded as a diagnostic.
"""

from __future__ import annotations

import io
import os
import struct
import warnings
from collections.abc import Mapping

import numpy as np

from kinemetric.errors import C3DParseError
from kinemetric.io.limits import (
    MAX_FRAMES,
    check_positions,
    fps_problem,
    position_problem,
    sanitize_name,
)
from kinemetric.io.markersets import closest_marker_set, match_marker_set
from kinemetric.io.motion import Motion
from kinemetric.io.skeleton import CANONICAL_JOINTS, CANONICAL_PARENTS

__all__ = ["marker_set_mapping", "read_c3d", "write_c3d"]


_UNIT_TO_M = {"mm": 0.001, "cm": 0.01, "dm": 0.1, "m": 1.0, "in": 0.0254, "inch": 0.0254}

# What py-c3d and struct raise on malformed bytes (it has no error class of its own).
_LIBRARY_ERRORS = (
    struct.error,
    ValueError,
    IndexError,
    KeyError,
    TypeError,
    AttributeError,
    OverflowError,
    ZeroDivisionError,
    UnicodeError,
    EOFError,
    OSError,
    RuntimeError,
    AssertionError,
    NameError,  # py-c3d 0.6 reads an unset local on some processor bytes
)


def read_c3d(data: bytes, *, path: str | None = None, max_gap_frames: int = 10) -> Motion:
    """Read a C3D file into a motion of the 15 canonical joints.

    Parameters
    ----------
    data : bytes
        The whole C3D file.
    path : str, optional
        File name for error messages and ``Motion.name``.
    max_gap_frames : int, default 10
        Longest run of missing samples of one marker that is filled in; longer runs are errors.

    Returns
    -------
    Motion
        ``positions`` of shape (n_frames, 15, 3): canonical joint centres in metres, Y-up,
        right-handed; ``joint_names`` the canonical names, ``parents`` the canonical parents,
        ``format == "c3d"``; ``diagnostics`` record the marker set, the guessed up axis and every
        filled gap; ``marker_groups`` name the marker group of each joint (the set's ``groups``).

    Raises
    ------
    C3DParseError
        If the bytes are not a readable C3D file, the markers fit no known marker set (the
        message names the closest set's missing markers), a gap is too long, or the unit or
        frame rate is unusable.
    """
    where = path if path is not None else "<bytes>"
    if max_gap_frames < 0:
        raise ValueError(f"max_gap_frames={max_gap_frames} must be >= 0")
    if not isinstance(data, bytes | bytearray | memoryview):
        raise C3DParseError(f"expected bytes, got {type(data).__name__}", path=where)
    data = bytes(data)
    diagnostics: list[str] = []

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reader, labels, n_frames, fps, units = _open(data, where)
        match = match_marker_set(labels)
        if match is None:
            closest, missing = closest_marker_set(labels)
            named = [label for label in labels if label]
            shown = ", ".join(named[:40]) + (
                f" and {len(named) - 40} more" if len(named) > 40 else ""
            )
            raise C3DParseError(
                f"markers fit no supported marker set; closest is {closest.name!r}, which "
                f"lacks {', '.join(missing)} (labels in file: {shown or 'none'})",
                path=where,
            )
        marker_set, columns = match
        raw = _read_columns(reader, columns, n_frames, where)
    for warning in caught:
        if "end of file" in str(warning.message).lower():
            raise C3DParseError(f"truncated frame data: {warning.message}", path=where)

    diagnostics.append(f"marker set {marker_set.name!r}")
    if units is None:
        units = "mm"
        diagnostics.append("POINT:UNITS missing; assumed mm")
    markers = {}
    for key, col in columns.items():
        label = labels[col]
        try:
            trajectory = _fill_gaps(raw[:, col], label, max_gap_frames, where, diagnostics)
        except C3DParseError as err:
            if key in marker_set.required:
                raise
            diagnostics.append(f"optional marker {label!r} ignored: {err.message}")
            continue
        if trajectory is None:
            if key in marker_set.required:
                raise C3DParseError(f"marker {label!r} is never visible", path=where)
            diagnostics.append(f"optional marker {label!r} never visible; ignored")
            continue
        trajectory = trajectory * _UNIT_TO_M[units]
        bad = check_positions(trajectory[:, None, :])
        if bad is not None:
            frame, _, value = bad
            raise C3DParseError(
                f"marker {label!r} at frame {frame}: {position_problem(value)}",
                path=where,
                frame=frame,
            )
        markers[key] = trajectory
    with np.errstate(over="ignore", invalid="ignore"):
        joints = marker_set.compute(markers)
    positions = np.stack([joints[j] for j in CANONICAL_JOINTS], axis=1)  # (n_frames, 15, 3)
    bad = check_positions(positions)
    if bad is not None:  # markers within bounds, joint centres far out: degenerate geometry
        frame, joint, value = bad
        raise C3DParseError(
            f"joint {CANONICAL_JOINTS[joint]!r} at frame {frame}: {position_problem(value)}",
            path=where,
            frame=frame,
        )
    positions, up_axis, note = _to_y_up(positions)
    diagnostics.append(note)
    return Motion(
        positions=np.ascontiguousarray(positions, dtype=np.float64),
        joint_names=CANONICAL_JOINTS,
        parents=CANONICAL_PARENTS,
        fps=fps,
        format="c3d",
        source_units=units,
        up_axis=up_axis,
        diagnostics=tuple(diagnostics),
        name=os.path.basename(path) if path else None,
        marker_groups=dict(marker_set.groups),
    )


def write_c3d(
    trajectories: Mapping[str, np.ndarray],
    *,
    fps: float,
    units: str = "mm",
    up_axis: str = "z",
    missing: Mapping[str, np.ndarray] | None = None,
    point_scale: float = -1.0,
    analog_channels: int = 0,
) -> bytes:
    """Encode labelled marker trajectories as a C3D file (through py-c3d's writer).

    Parameters
    ----------
    trajectories : mapping of str to ndarray of shape (n_frames, 3)
        Marker label -> positions in metres, Y-up, right-handed; every array has the same
        ``n_frames``.
    fps : float
        Frame rate, written to ``POINT:RATE``.
    units : {"mm", "cm", "m"}, default "mm"
        The unit of the stored coordinates (``POINT:UNITS``).
    up_axis : {"z", "y"}, default "z"
        Store Z-up (``(x, y, z) -> (x, -z, y)``, the inverse of the reader's rotation) or Y-up.
    missing : mapping of str to ndarray of shape (n_frames,) of bool, optional
        Samples to write as invalid (residual -1, coordinates 0), as a gap in the capture.
    point_scale : float, default -1.0
        ``POINT:SCALE``: negative stores floats, positive stores int16 steps of that size.
    analog_channels : int, default 0
        Analog channels per frame, filled with zeros, at the point rate.

    Returns
    -------
    bytes
        An Intel-format C3D file that :func:`read_c3d` reads back.
    """
    import c3d

    if units not in ("mm", "cm", "m"):
        raise ValueError(f"units={units!r}: expected 'mm', 'cm' or 'm'")
    if up_axis not in ("z", "y"):
        raise ValueError(f"up_axis={up_axis!r}: expected 'z' or 'y'")
    if not trajectories:
        raise ValueError("trajectories is empty: a C3D file needs at least one marker")
    labels = list(trajectories)
    xyz = np.stack([np.asarray(trajectories[k], dtype=np.float64) for k in labels], axis=1)
    if xyz.ndim != 3 or xyz.shape[2] != 3 or xyz.shape[0] < 1:
        raise ValueError(f"trajectories must be (n_frames, 3) arrays, got stacked {xyz.shape}")
    xyz = xyz / _UNIT_TO_M[units]
    if up_axis == "z":
        xyz = np.stack([xyz[..., 0], -xyz[..., 2], xyz[..., 1]], axis=-1)
    invalid = np.zeros(xyz.shape[:2], dtype=bool)  # (n_frames, n_markers)
    for label, mask in (missing or {}).items():
        invalid[:, labels.index(label)] = np.asarray(mask, dtype=bool)
    invalid |= ~np.isfinite(xyz).all(axis=2)
    if point_scale > 0:
        largest = float(np.abs(np.where(invalid[..., None], 0.0, xyz)).max())
        if largest / point_scale > 32767:
            raise ValueError(
                f"point_scale={point_scale}: a coordinate of {largest:.6g} {units} does not fit "
                "in int16 steps; use a larger scale or float storage (point_scale < 0)"
            )
    elif point_scale == 0:
        raise ValueError("point_scale=0: use a negative value (floats) or a positive step")
    writer = c3d.Writer(
        point_rate=float(fps),
        analog_rate=float(fps) if analog_channels else 0.0,
        point_scale=float(point_scale),
        point_units=units.ljust(4),
    )
    writer.set_point_labels(labels)
    if analog_channels:
        writer.set_analog_labels([f"A{i}" for i in range(analog_channels)])
    frames = []
    analog = np.zeros((analog_channels, 1), dtype=np.float32)
    for f in range(xyz.shape[0]):
        points = np.zeros((len(labels), 5), dtype=np.float32)  # x, y, z, residual, cameras
        points[:, :3] = np.where(invalid[f, :, None], 0.0, xyz[f])
        points[invalid[f], 3] = -1.0
        frames.append((points, analog))
    writer.add_frames(frames)
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # py-c3d warns about optional parameters it fills in
        writer.write(buf)
    return buf.getvalue()


def marker_set_mapping(motion: Motion) -> dict[str, str] | None:
    """Return the canonical joint -> marker group description of a motion read by this module.

    Parameters
    ----------
    motion : Motion
        A motion returned by :func:`read_c3d`.

    Returns
    -------
    dict of str to str or None
        The motion's ``marker_groups`` (the ``groups`` of its marker set), or ``None`` when the
        motion did not come from :func:`read_c3d`.
    """
    return dict(motion.marker_groups) if motion.marker_groups else None


def _open(data: bytes, where: str):
    """Parse header and parameters; return reader, labels, frame count, fps and unit."""
    import c3d

    if len(data) < 512:
        raise C3DParseError(f"file is {len(data)} bytes, shorter than a C3D header", path=where)
    try:
        reader = c3d.Reader(io.BytesIO(data))
        n_points = int(reader.point_used)
        n_frames = int(reader.frame_count)
        scale = float(reader.point_scale)
        analog_words = int(reader.analog_used) * int(reader.analog_per_frame)
        data_start = (int(reader.header.data_block) - 1) * 512
        fps = float(reader.point_rate)
        labels = _labels(reader, n_points)
        units_param = reader.get("POINT:UNITS")
        units_text = units_param.string_value if units_param is not None else None
    except C3DParseError:
        raise
    except _LIBRARY_ERRORS as exc:
        raise C3DParseError(f"malformed C3D header or parameters: {exc}", path=where) from exc

    if n_points < 1:
        raise C3DParseError("file has no 3D points (POINT:USED is 0)", path=where)
    if n_frames < 1:
        raise C3DParseError(f"file has no frames (frame count {n_frames})", path=where)
    if not np.isfinite(scale) or scale == 0:
        raise C3DParseError(f"POINT:SCALE is {scale}, which is unusable", path=where)
    problem = fps_problem(fps)
    if problem is not None:
        raise C3DParseError(f"POINT:RATE is {fps}: {problem}", path=where)
    if n_frames > MAX_FRAMES:
        raise C3DParseError(
            f"header claims {n_frames} frames; a clip has at most {MAX_FRAMES}", path=where
        )
    word = 4 if scale < 0 else 2
    frame_bytes = (4 * n_points + analog_words) * word
    available = len(data) - data_start
    if data_start < 512 or n_frames * frame_bytes > available:
        raise C3DParseError(
            f"header claims {n_frames} frames of {frame_bytes} bytes from byte {data_start}, "
            f"but the file holds only {max(available, 0)} bytes of frame data",
            path=where,
        )
    units = None
    if units_text is not None and units_text.strip():
        units = units_text.strip().lower()
        if units not in _UNIT_TO_M:
            raise C3DParseError(
                f"POINT:UNITS {units_text.strip()!r} is not a length unit "
                f"I know ({', '.join(_UNIT_TO_M)})",
                path=where,
            )
    return reader, labels, n_frames, fps, units


def _labels(reader, n_points: int) -> list[str]:
    """Point labels from ``POINT:LABELS``, ``LABELS2``… (files with more than 255 points)."""
    labels: list[str] = []
    for name in ("POINT:LABELS", *(f"POINT:LABELS{k}" for k in range(2, 100))):
        param = reader.get(name)
        if param is None or len(labels) >= n_points:
            break
        labels.extend(sanitize_name(str(v)) for v in np.ravel(param.string_array))
    labels = labels[:n_points]
    labels.extend("" for _ in range(n_points - len(labels)))  # unlabelled points match nothing
    return labels


def _read_columns(reader, columns: dict[str, int], n_frames: int, where: str) -> np.ndarray:
    """Read the xyz of the used points: (n_frames, n_points, 3), NaN where a sample is missing.

    Only the columns named in ``columns`` are filled; the others stay NaN and are never read.
    """
    keep = np.array(sorted(set(columns.values())))
    out = np.full((n_frames, int(keep.max()) + 1, 3), np.nan)  # at most 3x the frame bytes
    count = 0
    try:
        frames = reader.read_frames(copy=False, analog_transform=False, check_nan=True)
        for count, (_, points, _) in enumerate(frames, start=1):
            if count > n_frames:
                break
            sel = points[keep]
            xyz = sel[:, :3].astype(np.float64)
            missing = (sel[:, 3] < 0) | np.all(xyz == 0, axis=1) | ~np.isfinite(xyz).all(axis=1)
            xyz[missing] = np.nan
            out[count - 1, keep] = xyz
    except _LIBRARY_ERRORS as exc:
        raise C3DParseError(
            f"malformed frame data at frame {count}: {exc}", path=where, frame=count
        ) from exc
    if count < n_frames:
        raise C3DParseError(
            f"frame data ends after {count} of {n_frames} frames", path=where, frame=count
        )
    return out


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Start (inclusive) and stop (exclusive) of each run of True in a 1-D mask."""
    padded = np.concatenate([[False], mask, [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return list(zip(edges[0::2].tolist(), edges[1::2].tolist(), strict=True))


def _fill_gaps(
    xyz: np.ndarray, label: str, max_gap: int, where: str, diagnostics: list[str]
) -> np.ndarray | None:
    """Fill missing samples (NaN rows) of one trajectory of shape (n_frames, 3)."""
    missing = np.isnan(xyz).any(axis=1)
    if not missing.any():
        return xyz
    n = len(xyz)
    if missing.all():
        return None
    out = xyz.copy()
    valid = np.flatnonzero(~missing)
    filled = []
    for start, stop in _runs(missing):
        length = stop - start
        edge = "leading " if start == 0 else "trailing " if stop == n else ""
        if length > max_gap:
            raise C3DParseError(
                f"marker {label!r} is missing in frames {start}-{stop - 1} ({length} frames), "
                f"a {edge}gap longer than max_gap_frames={max_gap}",
                path=where,
                frame=start,
            )
        filled.append(f"{start}-{stop - 1}" + (f" ({edge.strip()})" if edge else ""))
    shown = ", ".join(filled[:5]) + (f" and {len(filled) - 5} more" if len(filled) > 5 else "")
    diagnostics.append(
        f"filled {len(filled)} gap(s) of {label!r} ({int(missing.sum())} frames): {shown}"
    )
    frames = np.arange(n)
    for axis in range(3):  # np.interp holds the end values beyond the first/last valid sample
        out[:, axis] = np.interp(frames, valid, xyz[valid, axis])
    return out


def _to_y_up(positions: np.ndarray) -> tuple[np.ndarray, str, str]:
    """Rotate so that the data's up axis (ankles -> head) becomes +Y, keeping right-handedness."""
    index = {name: i for i, name in enumerate(CANONICAL_JOINTS)}
    ankles = 0.5 * (positions[:, index["lank"]] + positions[:, index["rank"]])
    up = np.mean(positions[:, index["head"]] - ankles, axis=0)
    axis = int(np.argmax(np.abs(up)))
    sign = 1.0 if up[axis] >= 0 else -1.0
    name = ("x", "y", "z")[axis]
    label = name if sign > 0 else f"-{name}"
    new_y = np.zeros(3)
    new_y[axis] = sign
    new_x = np.zeros(3)
    new_x[0 if axis != 0 else 1] = 1.0  # the file's x (or y when x is up) stays horizontal
    new_z = np.cross(new_x, new_y)
    rotation = np.stack([new_x, new_y, new_z])  # rows: new axes in file coordinates
    note = (
        f"up axis guessed from the data: {'+' if sign > 0 else '-'}{name.upper()} "
        f"(head {abs(up[axis]):.2f} m above the ankles on average)"
    )
    return positions @ rotation.T, label, note
