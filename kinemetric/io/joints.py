"""The project's own joint-array format, for clients that already have joint positions.

Two encodings carry the same keys:

- **NPZ** (``numpy.savez``): arrays ``positions`` (n_frames, n_joints, 3) float, ``joint_names``
  (str, n_joints), ``parents`` (int, n_joints; ``-1`` marks a root), ``fps`` (scalar), and the
  optional 0-d string arrays ``units`` (``"m"`` default, ``"cm"``, ``"mm"``) and ``up_axis``
  (``"y"`` default, ``"z"``).
- **JSON**: ``{"positions": [[[x, y, z], ...], ...], "joint_names": [...], "parents": [...],
  "fps": 30, "units": "m", "up_axis": "y"}``.

Reading never unpickles (``allow_pickle=False``), and every NPZ member's ``.npy`` header is
checked against the member's byte size and the reader's bounds before any array is allocated, so
a crafted header cannot make the reader allocate more memory than the file justifies.

Bounds (:mod:`kinemetric.io.limits`): 0.1-10,000 fps; positions at most 1e6 m after unit
conversion; at most 2,048 joints, 1,000,000 frames and 10,000,000 joint positions; names
without control characters; JSON without ``NaN``/``Infinity``, with integers of at most 4,300
digits and at most :data:`MAX_JSON_VALUES` numbers; ``parents`` in ``[-1, n_joints)``.

Examples
--------
>>> import numpy as np
>>> from kinemetric.io.motion import Motion
>>> m = Motion(np.zeros((2, 2, 3)), ("a", "b"), (-1, 0), 30.0, "joints")
>>> read_joint_array(write_joint_array_json(m)).parents
(-1, 0)
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import sys
import zipfile
import zlib

import numpy as np

from kinemetric.errors import JointArrayParseError
from kinemetric.io.limits import (
    MAX_FRAMES,
    MAX_JOINT_FRAMES,
    MAX_JOINTS,
    check_positions,
    fps_problem,
    name_problem,
    position_problem,
)
from kinemetric.io.motion import Motion

__all__ = [
    "MAX_JSON_VALUES",
    "MAX_MEMBER_BYTES",
    "npz_frame_count",
    "read_joint_array",
    "write_joint_array_json",
    "write_joint_array_npz",
]

#: Largest uncompressed size accepted for one NPZ member (bytes).
MAX_MEMBER_BYTES = 1 << 30

#: Most numbers a JSON joint array may hold (a million joint positions); NPZ carries more.
MAX_JSON_VALUES = 3_000_000

#: Deflate cannot expand more than about 1032:1; a member claiming more is lying.
_MAX_DEFLATE_RATIO = 1100

_UNIT_TO_M = {"m": 1.0, "cm": 0.01, "mm": 0.001}
_UP_AXES = ("y", "z")
_REQUIRED = ("positions", "joint_names", "parents", "fps")
_OPTIONAL = ("units", "up_axis")
_ZIP_MAGIC = b"PK\x03\x04"
# What zipfile and numpy's .npy header parser raise on corrupt input.
_ZIP_ERRORS = (
    zipfile.BadZipFile,
    zlib.error,
    OSError,
    EOFError,
    ValueError,
    NotImplementedError,
    RuntimeError,
    KeyError,
    OverflowError,
    SyntaxError,
)
_EMPTY_ZIP_MAGIC = b"PK\x05\x06"
_LONG_INT = re.compile(  # an integer longer than int() converts
    r"(?<![0-9.eE+-])-?[0-9]{" + str(sys.get_int_max_str_digits() + 1) + r",}(?![0-9.eE])"
)
# Most items of each NPZ array other than 'positions' (whose shape is checked as a clip's).
_MAX_ITEMS = {"joint_names": MAX_JOINTS, "parents": MAX_JOINTS, "fps": 1, "units": 1, "up_axis": 1}


def read_joint_array(data: bytes, *, path: str | None = None) -> Motion:
    """Read a joint-array file (NPZ or JSON, sniffed from the bytes).

    Parameters
    ----------
    data : bytes
        The whole file.
    path : str, optional
        File name used in error messages and for ``Motion.name``.

    Returns
    -------
    Motion
        ``positions`` of shape (n_frames, n_joints, 3) in metres, Y-up, right-handed;
        ``format == "joints"``; ``source_units`` and ``up_axis`` as the file declared them.

    Raises
    ------
    JointArrayParseError
        If the bytes are neither NPZ nor JSON, a key is missing, or any value is invalid
        (shapes, lengths, a cyclic ``parents``, non-finite positions, ``fps <= 0``, no frames).
    """
    where = path if path is not None else "<bytes>"
    if not isinstance(data, bytes | bytearray | memoryview):
        raise JointArrayParseError(f"expected bytes, got {type(data).__name__}", path=where)
    data = bytes(data)
    if data.startswith((_ZIP_MAGIC, _EMPTY_ZIP_MAGIC)):
        fields = _read_npz_fields(data, where)
    elif data.lstrip(b"\xef\xbb\xbf \t\r\n").startswith(b"{"):
        fields = _read_json_fields(data, where)
    else:
        raise JointArrayParseError(
            "not a joint-array file: expected an NPZ (zip) archive or a JSON object", path=where
        )
    return _build_motion(fields, where, path)


def write_joint_array_npz(motion: Motion) -> bytes:
    """Encode a motion as a joint-array NPZ (metres, Y-up).

    Parameters
    ----------
    motion : Motion
        Any parsed motion; its positions are written as float64.

    Returns
    -------
    bytes
        A compressed NPZ archive that :func:`read_joint_array` reads back exactly.
    """
    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        positions=np.asarray(motion.positions, dtype=np.float64),
        joint_names=np.asarray(motion.joint_names, dtype=str),
        parents=np.asarray(motion.parents, dtype=np.int64),
        fps=np.float64(motion.fps),
        units=np.asarray("m"),
        up_axis=np.asarray("y"),
    )
    return buf.getvalue()


def write_joint_array_json(motion: Motion) -> bytes:
    """Encode a motion as joint-array JSON (metres, Y-up, UTF-8).

    Parameters
    ----------
    motion : Motion
        Any parsed motion.

    Returns
    -------
    bytes
        A JSON object; floats are written with Python's shortest round-trip repr, so
        :func:`read_joint_array` reads the positions back exactly.
    """
    doc = {
        "positions": np.asarray(motion.positions, dtype=np.float64).tolist(),
        "joint_names": [str(n) for n in motion.joint_names],
        "parents": [int(p) for p in motion.parents],
        "fps": float(motion.fps),
        "units": "m",
        "up_axis": "y",
    }
    return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")


# --------------------------------------------------------------------------------------------
# NPZ


def npz_frame_count(data: bytes) -> int | None:
    """Frames of an NPZ joint array, read from its ``positions`` header without loading it.

    Returns None when ``data`` is not a readable NPZ with a ``positions`` array of at least
    one dimension (the reader then says what is wrong).
    """
    if not data.startswith(_ZIP_MAGIC):
        return None
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            info = next(
                (i for i in archive.infolist() if i.filename in ("positions", "positions.npy")),
                None,
            )
            if info is None:
                return None
            with archive.open(info) as fh:  # inflates the header's bytes only
                version = np.lib.format.read_magic(fh)
                read = (
                    np.lib.format.read_array_header_1_0
                    if version == (1, 0)
                    else np.lib.format.read_array_header_2_0
                )
                shape = read(fh)[0]
    except _ZIP_ERRORS:
        return None
    return int(shape[0]) if len(shape) >= 1 else None


def _read_npz_fields(data: bytes, where: str) -> dict[str, object]:
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except _ZIP_ERRORS as exc:
        raise JointArrayParseError(f"corrupt NPZ archive: {exc}", path=where) from exc
    fields: dict[str, object] = {}
    with archive:
        members = {}
        for info in archive.infolist():
            key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            members[key] = info
        missing = [k for k in _REQUIRED if k not in members]
        if missing:
            raise JointArrayParseError(
                f"NPZ lacks required array(s) {', '.join(missing)} "
                f"(has: {', '.join(sorted(members)) or 'nothing'})",
                path=where,
            )
        for key in (*_REQUIRED, *_OPTIONAL):
            if key in members:
                fields[key] = _read_npy_member(archive, members[key], key, where)
    return fields


def _read_npy_member(
    archive: zipfile.ZipFile, info: zipfile.ZipInfo, key: str, where: str
) -> np.ndarray:
    """Read one ``.npy`` member after checking its header against its size."""
    size = info.file_size
    if size > MAX_MEMBER_BYTES:
        raise JointArrayParseError(
            f"NPZ member {info.filename!r} claims {size} bytes, over the limit of "
            f"{MAX_MEMBER_BYTES}",
            path=where,
        )
    if info.compress_type != zipfile.ZIP_STORED and size > _MAX_DEFLATE_RATIO * max(
        info.compress_size, 1
    ):
        raise JointArrayParseError(
            f"NPZ member {info.filename!r} claims {size} bytes from {info.compress_size} "
            "compressed bytes, more than compression allows",
            path=where,
        )
    try:
        with archive.open(info) as fh:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
            elif version in ((2, 0), (3, 0)):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
            else:
                raise ValueError(f"unsupported .npy version {version}")
            header_bytes = fh.tell()
            if dtype.hasobject:
                raise JointArrayParseError(
                    f"NPZ array {key!r} has object dtype {dtype}; pickled data is never loaded",
                    path=where,
                )
            n_items = 1
            for dim in shape:
                n_items *= int(dim)
            need = n_items * dtype.itemsize
            if need > size - header_bytes:
                raise JointArrayParseError(
                    f"NPZ array {key!r}: header declares shape {shape} of {dtype} "
                    f"({need} bytes) but the member holds only {size - header_bytes} bytes",
                    path=where,
                )
            if key == "positions" and len(shape) == 3 and shape[2] == 3:
                _check_shape(shape, where)
            elif n_items > _MAX_ITEMS.get(key, 3 * MAX_JOINT_FRAMES):
                raise JointArrayParseError(
                    f"NPZ array {key!r} has shape {shape}: at most "
                    f"{_MAX_ITEMS.get(key, 3 * MAX_JOINT_FRAMES)} items",
                    path=where,
                )
            raw = fh.read(need)
    except JointArrayParseError:
        raise
    except _ZIP_ERRORS as exc:
        raise JointArrayParseError(
            f"NPZ array {key!r} is not a valid .npy member: {exc}", path=where
        ) from exc
    if len(raw) != need:
        raise JointArrayParseError(
            f"NPZ array {key!r} is truncated: {len(raw)} of {need} bytes", path=where
        )
    order = "F" if fortran else "C"
    return np.frombuffer(raw, dtype=dtype, count=n_items).reshape(shape, order=order)  # type: ignore[call-overload]  # numpy stubs: order is a Literal.copy()


# --------------------------------------------------------------------------------------------
# JSON


# complexity: one check per JSON field, each with its message
def _read_json_fields(data: bytes, where: str) -> dict[str, object]:  # noqa: C901
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise JointArrayParseError(f"JSON is not UTF-8: {exc}", path=where) from exc
    n_commas = text.count(",")
    if n_commas > MAX_JSON_VALUES:
        raise JointArrayParseError(
            f"JSON holds more than {MAX_JSON_VALUES} values ({n_commas} commas): a JSON joint "
            f"array has at most {MAX_JSON_VALUES // 3} joint positions; send an NPZ for more",
            path=where,
        )
    try:
        doc = json.loads(text, parse_constant=_json_constant)  # no per-number hook: C speed
    except _JSONNumberError as exc:
        line, column = _locate(text, exc.token)
        raise JointArrayParseError(
            f"JSON number {exc.token[:30]!r}{'...' if len(exc.token) > 30 else ''} {exc.problem}",
            path=where,
            line=line,
            column=column,
        ) from None
    except json.JSONDecodeError as exc:
        raise JointArrayParseError(
            f"invalid JSON: {exc.msg}", path=where, line=exc.lineno, column=exc.colno
        ) from exc
    except RecursionError as exc:
        raise JointArrayParseError("JSON is nested too deeply", path=where) from exc
    except ValueError as exc:  # int() refuses more than sys.get_int_max_str_digits() digits
        match = _LONG_INT.search(text)
        if match is None:
            raise JointArrayParseError(f"invalid JSON number: {exc}", path=where) from exc
        line = text.count("\n", 0, match.start()) + 1
        column = match.start() - (text.rfind("\n", 0, match.start()) + 1) + 1
        raise JointArrayParseError(
            f"JSON number {match.group()[:30]!r}... has {len(match.group())} digits, more than "
            f"the {sys.get_int_max_str_digits()} an integer may have",
            path=where,
            line=line,
            column=column,
        ) from None
    if not isinstance(doc, dict):
        raise JointArrayParseError(
            f"JSON top level must be an object, got {type(doc).__name__}", path=where
        )
    missing = [k for k in _REQUIRED if k not in doc]
    if missing:
        raise JointArrayParseError(f"JSON lacks required key(s) {', '.join(missing)}", path=where)
    fields: dict[str, object] = {}
    positions = doc["positions"]
    if not isinstance(positions, list):
        raise JointArrayParseError("'positions' must be a nested list", path=where)
    try:
        fields["positions"] = np.array(positions, dtype=np.float64)
    except OverflowError as exc:  # an integer beyond float64
        frame = next((f for f, rows in enumerate(positions) if _overflows(rows)), None)
        raise JointArrayParseError(
            "'positions' holds an integer beyond the float64 range",
            path=where,
            frame=frame,
        ) from exc
    except (ValueError, TypeError) as exc:
        raise JointArrayParseError(
            "'positions' must be a rectangular list of [x, y, z] numbers per joint per frame: "
            f"{exc}",
            path=where,
        ) from exc
    names = doc["joint_names"]
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise JointArrayParseError("'joint_names' must be a list of strings", path=where)
    fields["joint_names"] = np.array(names, dtype=str) if names else np.zeros(0, dtype="<U1")
    parents = doc["parents"]
    if not isinstance(parents, list) or not all(
        isinstance(p, int) and not isinstance(p, bool) for p in parents
    ):
        raise JointArrayParseError("'parents' must be a list of integers", path=where)
    if len(parents) > MAX_JOINTS:
        raise JointArrayParseError(
            f"'parents' has {len(parents)} entries; a skeleton has at most {MAX_JOINTS} joints",
            path=where,
        )
    for j, p in enumerate(parents):
        if not -1 <= p < MAX_JOINTS:  # before int64: 2**63 would overflow it
            raise JointArrayParseError(
                f"parent of joint {j} is {p}: must be -1 or a joint index below {MAX_JOINTS}",
                path=where,
            )
    fields["parents"] = np.array(parents, dtype=np.int64)
    fps = doc["fps"]
    if isinstance(fps, bool) or not isinstance(fps, int | float):
        raise JointArrayParseError(f"'fps' must be a number, got {str(fps)[:40]!r}", path=where)
    try:
        problem = fps_problem(float(fps))
    except OverflowError:  # an int over 1e308
        problem = fps_problem(math.inf)
    if problem is not None:
        raise JointArrayParseError(f"'fps' is {str(fps)[:40]}: {problem}", path=where)
    fields["fps"] = np.float64(fps)
    for key in _OPTIONAL:
        if key in doc:
            if not isinstance(doc[key], str):
                raise JointArrayParseError(f"{key!r} must be a string", path=where)
            fields[key] = np.asarray(doc[key])
    return fields


class _JSONNumberError(ValueError):
    """A JSON number or constant the reader refuses (raised from inside ``json.loads``)."""

    def __init__(self, token: str, problem: str) -> None:
        super().__init__(token)
        self.token, self.problem = token, problem


def _overflows(rows: object) -> bool:
    """Whether converting one frame of JSON positions to float64 overflows."""
    try:
        np.array(rows, dtype=np.float64)
    except OverflowError:
        return True
    except (ValueError, TypeError):
        return False
    return False


def _json_constant(token: str) -> float:
    raise _JSONNumberError(token, "is not finite: NaN and Infinity are not JSON numbers")


def _locate(text: str, token: str) -> tuple[int | None, int | None]:
    """1-based line and column of ``token`` used as a JSON value, or ``(None, None)``."""
    match = re.search(r"(?<![\w.+-])" + re.escape(token) + r"(?![\w.+-])", text)
    if match is None:
        return None, None
    start = match.start()
    line = text.count("\n", 0, start) + 1
    return line, start - (text.rfind("\n", 0, start) + 1) + 1


# --------------------------------------------------------------------------------------------
# Validation shared by both encodings


def _scalar_str(value: object, key: str, default: str, where: str) -> str:
    if value is None:
        return default
    arr = np.asarray(value)
    if arr.ndim != 0 or arr.dtype.kind not in "US":
        raise JointArrayParseError(f"{key!r} must be a single string", path=where)
    item = arr.item()
    text = item.decode("ascii", "replace") if isinstance(item, bytes) else str(item)
    return text.strip().lower()


# complexity: one check per field of the joint arrays, each with its message
def _build_motion(fields: dict[str, object], where: str, path: str | None) -> Motion:  # noqa: C901
    positions = np.asarray(fields["positions"])
    if positions.dtype.kind not in "fiu":
        raise JointArrayParseError(
            f"'positions' must be real numbers, got dtype {positions.dtype}", path=where
        )
    if positions.ndim != 3 or positions.shape[2] != 3:
        raise JointArrayParseError(
            f"'positions' must have shape (n_frames, n_joints, 3), got {positions.shape}",
            path=where,
        )
    n_frames, n_joints = positions.shape[:2]
    if n_frames < 1:
        raise JointArrayParseError("'positions' has no frames", path=where)
    if n_joints < 1:
        raise JointArrayParseError("'positions' has no joints", path=where)
    _check_shape(positions.shape, where)
    positions = positions.astype(np.float64)
    bad = ~np.isfinite(positions)
    if bad.any():
        frame, joint, _ = (int(i) for i in np.argwhere(bad)[0])
        raise JointArrayParseError(
            f"'positions' has {int(bad.sum())} non-finite value(s), first at frame {frame}, "
            f"joint {joint}",
            path=where,
            frame=frame,
        )

    names_arr = np.asarray(fields["joint_names"])
    if names_arr.ndim != 1 or (names_arr.dtype.kind not in "US" and names_arr.size):
        raise JointArrayParseError(
            f"'joint_names' must be a 1-D string array, got shape {names_arr.shape} of "
            f"{names_arr.dtype}",
            path=where,
        )
    names = tuple(
        n.decode("utf-8", "replace") if isinstance(n, bytes) else str(n) for n in names_arr
    )
    if len(names) != n_joints:
        raise JointArrayParseError(
            f"'joint_names' has {len(names)} names for {n_joints} joints in 'positions'",
            path=where,
        )
    if any(not n.strip() for n in names):
        raise JointArrayParseError("'joint_names' has an empty name", path=where)
    for j, n in enumerate(names):
        problem = name_problem(n)
        if problem is not None:
            raise JointArrayParseError(f"'joint_names': name {j} {n[:40]!r} {problem}", path=where)
    seen: set[str] = set()
    for n in names:
        if n in seen:
            raise JointArrayParseError(f"joint name {n!r} appears twice", path=where)
        seen.add(n)

    parents_arr = np.asarray(fields["parents"])
    if parents_arr.ndim != 1 or parents_arr.dtype.kind not in "iu":
        raise JointArrayParseError(
            f"'parents' must be a 1-D integer array, got shape {parents_arr.shape} of "
            f"{parents_arr.dtype}",
            path=where,
        )
    if len(parents_arr) != n_joints:
        raise JointArrayParseError(
            f"'parents' has {len(parents_arr)} entries for {n_joints} joints", path=where
        )
    parents = tuple(int(p) for p in parents_arr)
    for j, p in enumerate(parents):
        if p < -1 or p >= n_joints or p == j:
            raise JointArrayParseError(
                f"parent of joint {j} ({names[j]!r}) is {p}: must be -1 or another joint index "
                f"in [0, {n_joints})",
                path=where,
            )
    order = _topological_order(parents, names, where)

    fps_arr = np.asarray(fields["fps"])
    if fps_arr.size != 1 or fps_arr.dtype.kind not in "fiu":
        raise JointArrayParseError("'fps' must be a single number", path=where)
    fps = float(fps_arr.reshape(()))
    problem = fps_problem(fps)
    if problem is not None:
        raise JointArrayParseError(f"'fps' is {fps}: {problem}", path=where)

    units = _scalar_str(fields.get("units"), "units", "m", where)
    if units not in _UNIT_TO_M:
        raise JointArrayParseError(
            f"'units' must be one of {', '.join(_UNIT_TO_M)}, got {units!r}", path=where
        )
    up_axis = _scalar_str(fields.get("up_axis"), "up_axis", "y", where)
    if up_axis not in _UP_AXES:
        raise JointArrayParseError(f"'up_axis' must be 'y' or 'z', got {up_axis!r}", path=where)

    diagnostics: list[str] = []
    if order != list(range(n_joints)):
        new_index = {old: new for new, old in enumerate(order)}
        positions = positions[:, order]
        names = tuple(names[i] for i in order)
        parents = tuple(-1 if parents[i] < 0 else new_index[parents[i]] for i in order)
        diagnostics.append("joints reordered so that every parent precedes its children")
    positions = positions * _UNIT_TO_M[units]
    bad = check_positions(positions)
    if bad is not None:
        frame, joint, value = bad
        raise JointArrayParseError(
            f"'positions' at frame {frame}, joint {joint} ({names[joint]!r}): "
            f"{position_problem(value)}",
            path=where,
            frame=frame,
        )
    if up_axis == "z":
        positions = _z_up_to_y_up(positions)
    return Motion(
        positions=np.ascontiguousarray(positions),
        joint_names=names,
        parents=parents,
        fps=fps,
        format="joints",
        source_units=units,
        up_axis=up_axis,
        diagnostics=tuple(diagnostics),
        name=os.path.basename(path) if path else None,
    )


def _check_shape(shape: tuple[int, ...], where: str) -> None:
    """Refuse a ``positions`` shape (n_frames, n_joints, 3) beyond the reader's counts."""
    n_frames, n_joints = int(shape[0]), int(shape[1])
    for count, limit, what in (
        (n_frames, MAX_FRAMES, "frames"),
        (n_joints, MAX_JOINTS, "joints"),
        (n_frames * n_joints, MAX_JOINT_FRAMES, "joint positions"),
    ):
        if count > limit:
            raise JointArrayParseError(
                f"'positions' of shape {tuple(shape)} has {count} {what}; a clip has at most "
                f"{limit}",
                path=where,
            )


def _topological_order(parents: tuple[int, ...], names: tuple[str, ...], where: str) -> list[int]:
    """Return joint indices with parents first (stable), or raise on a cycle."""
    children: list[list[int]] = [[] for _ in parents]
    roots: list[int] = []
    for j, p in enumerate(parents):
        (roots if p < 0 else children[p]).append(j)
    order: list[int] = []
    stack = list(reversed(roots))
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children[j]))
    if len(order) != len(parents):
        cyclic = sorted(set(range(len(parents))) - set(order))
        raise JointArrayParseError(
            "'parents' has a cycle through joint(s) "
            + ", ".join(f"{j} ({names[j]!r})" for j in cyclic[:5]),
            path=where,
        )
    if all(p < j for j, p in enumerate(parents)):
        return list(range(len(parents)))
    return order


def _z_up_to_y_up(positions: np.ndarray) -> np.ndarray:
    """Rotate Z-up right-handed coordinates to Y-up right-handed: (x, y, z) -> (x, z, -y)."""
    return np.stack([positions[..., 0], positions[..., 2], -positions[..., 1]], axis=-1)
