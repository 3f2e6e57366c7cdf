"""BVH reader (hierarchy, channels, motion block and forward kinematics) and writer.

:func:`write_bvh` writes a skeleton with local joint rotations, as :mod:`kinemetric.synth` exports
its motions; what it writes, the reader reads back to the same joint positions.

What this reader decides
------------------------
- **Joints.** Every ``ROOT`` and ``JOINT`` becomes a joint of :class:`~kinemetric.io.motion.Motion`;
  ``End Site`` blocks are kept out of the joint list (their offsets only enter the unit heuristic).
  A file may hold several ``ROOT`` trees: each root gets parent ``-1``.
- **Channels.** Any subset of ``Xposition Yposition Zposition Xrotation Yrotation Zrotation`` in any
  order, per joint. Rotations compose in the listed order, ``R = R(c1) @ R(c2) @ R(c3)`` (column
  vectors). Position channels are honoured on every joint, not only the root: a position channel
  *replaces* that component of the joint's ``OFFSET`` (the Bandai Namco files repeat the offset in
  their position channels; the root's position channels are its world translation).
- **Forward kinematics** start at each file root and chain through every joint, vectorised over
  frames: ``R_j = R_parent @ R_local`` and ``p_j = p_parent + R_parent @ t_local``.
- **Units.** Output is metres. Without ``units=``, the unit is guessed from the span of the
  skeleton (the longest path through its rigid bones, End Sites included), which is about
  1.5-2.5 for a person in metres, 40-100 in inches, 100-300 in centimetres; the guess is a
  diagnostic on the motion.
- **Axes.** Output is Y-up. Without ``up_axis=``, a file whose rigid bones span more than twice as
  much along Z as along Y (median over frames) is taken as Z-up (a diagnostic) and turned into
  Y-up by the right-handed map ``(x, y, z) -> (x, z, -y)``.
- **Frame rate.** ``fps = 1 / Frame Time``, snapped to the nearest whole number when within
  0.05 % of it (``0.0333333`` is 30 fps, ``0.008333`` is 120 fps).
- **Memory.** Nothing is allocated from the header's frame count: arrays are sized by the data
  lines present, and a count that disagrees with them is an error. Frame lines are read one at
  a time and converted in batches, and forward kinematics runs over batches of frames, so the
  cost is about the text plus the float64 values and positions.
- **Bounds** (:mod:`kinemetric.io.limits`). Numbers follow a strict decimal grammar (no ``_``,
  ``inf``, ``nan``, hex or non-ASCII digits) and are at most ``1e9`` in magnitude; joint
  positions are at most ``1e6`` m after unit conversion; ``Frame Time`` is 0.0001-10 s
  (0.1-10,000 fps); at most 2,048 joints, 1,000,000 frames, 20,000,000 channel values and
  10,000,000 joint positions; a joint name holds no control character. Anything else is a
  :class:`~kinemetric.errors.BVHParseError` with its line.
"""

from __future__ import annotations

import io
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import PurePath

import numpy as np

from kinemetric.errors import BVHParseError
from kinemetric.io.limits import (
    MAX_FPS,
    MAX_FRAMES,
    MAX_JOINT_FRAMES,
    MAX_JOINTS,
    MAX_VALUES,
    MIN_FPS,
    bulk_numbers_ok,
    check_positions,
    fps_problem,
    name_problem,
    number_problem,
    position_problem,
    values_within_bounds,
)
from kinemetric.io.motion import Motion
from kinemetric.io.rotations import euler_angles, euler_matrices

__all__ = ["CHANNEL_ORDERS", "UNIT_SCALES_M", "read_bvh", "read_bvh_text", "write_bvh"]

UNIT_SCALES_M: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254}
"""Metres per file unit for each accepted ``units=`` value."""

CHANNEL_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
"""The rotation channel orders :func:`write_bvh` writes (the reader takes any subset and order)."""
_WRITE_SCALES = {"cm": 100.0, "m": 1.0}  # file units per metre of the writer's ``units=``

_CHANNEL_NAMES = {
    "xposition": "Xposition",
    "yposition": "Yposition",
    "zposition": "Zposition",
    "xrotation": "Xrotation",
    "yrotation": "Yrotation",
    "zrotation": "Zrotation",
}
_TOKEN = re.compile(r"[{}]|[^ \t\n\r\f\v{}]+")
_MOTION = re.compile(r"^[ \t]*MOTION\b", re.MULTILINE)
_Z_UP_RATIO = 2.0
_HEURISTIC_FRAMES = 256  # frames sampled evenly for the unit and up-axis guesses
_FPS_SNAP = 5e-4  # 'Frame Time: 0.0333333' is 30 fps, not 30.00003
_MAX_HEADER_TOKENS = 64 * MAX_JOINTS  # a joint and its End Site take about 30 words
_BATCH_VALUES = 1 << 16  # channel values converted at a time
_FK_BATCH = 1 << 18  # joint positions (frames x joints) of one forward-kinematics batch


def read_bvh(
    data: bytes,
    *,
    path: str | None = None,
    units: str | None = None,
    up_axis: str | None = None,
    name: str | None = None,
) -> Motion:
    """Read a BVH file from its bytes.

    Parameters
    ----------
    data : bytes
        The whole file. UTF-8 (with or without BOM) or, failing that, Latin-1.
    path : str, optional
        File name for error messages; ``"<bytes>"`` when not given.
    units : {"m", "cm", "mm", "inch"}, optional
        The file's length unit. Guessed from the skeleton size when not given (a diagnostic).
    up_axis : {"y", "z"}, optional
        The file's up axis. Guessed from the motion when not given.
    name : str, optional
        Clip name; the file name of ``path`` when not given.

    Returns
    -------
    Motion
        ``positions`` of shape (n_frames, n_joints, 3): world joint origins in metres, Y-up.

    Raises
    ------
    BVHParseError
        For any malformed input, with ``path``, ``line`` and what was expected.
    ValueError
        When ``units`` or ``up_axis`` is not one of the accepted values.
    """
    if not isinstance(data, bytes | bytearray | memoryview):
        raise TypeError(f"read_bvh expects bytes, got {type(data).__name__}")
    raw = bytes(data)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return read_bvh_text(text, path=path, units=units, up_axis=up_axis, name=name)


def read_bvh_text(
    text: str,
    *,
    path: str | None = None,
    units: str | None = None,
    up_axis: str | None = None,
    name: str | None = None,
) -> Motion:
    """Read a BVH file from its decoded text; see :func:`read_bvh` for the parameters."""
    where = path if path is not None else "<bytes>"
    if units is not None and units not in UNIT_SCALES_M:
        raise ValueError(f"units={units!r}: expected one of {sorted(UNIT_SCALES_M)}")
    if up_axis is not None and up_axis not in ("y", "z"):
        raise ValueError(f"up_axis={up_axis!r}: expected 'y' or 'z'")
    text = text.replace("\r\n", "\n").replace("\r", "\n")
    match = _MOTION.search(text)
    if match is None:
        n_lines = text.count("\n") + 1
        raise BVHParseError("no MOTION section: expected a line 'MOTION'", path=where, line=n_lines)
    header = text[: match.start()]
    motion_line = header.count("\n") + 1
    skeleton = _parse_hierarchy(header, where)
    values, fps, frame_lines = _parse_motion(text, match.end(), motion_line, skeleton, where)

    diagnostics: list[str] = []
    # Values and offsets are bounded (kinemetric.io.limits), so these sums cannot overflow.
    # Batches of frames keep the rotation matrices of forward kinematics small.
    n_frames, n_joints = values.shape[0], len(skeleton.names)
    positions = np.empty((n_frames, n_joints, 3))  # file units
    step = max(1, _FK_BATCH // n_joints)
    for first in range(0, n_frames, step):
        positions[first : first + step] = _forward_kinematics(
            skeleton, values[first : first + step]
        )
    # Frames sampled evenly are enough for the unit and up-axis guesses.
    sample = positions[:: max(1, len(positions) // _HEURISTIC_FRAMES)].copy()
    scale, unit_name = _length_scale(skeleton, sample, units, diagnostics)
    positions *= scale
    sample *= scale
    bad = check_positions(positions)
    if bad is not None:
        frame, joint, value = bad
        raise BVHParseError(
            f"joint {skeleton.names[joint]!r}: {position_problem(value)} "
            f"(after converting {unit_name} to metres)",
            path=where,
            line=frame_lines[frame],
            frame=frame,
        )
    up = up_axis or _guess_up_axis(sample, skeleton.parents, diagnostics)
    if up == "z":
        positions = np.stack([positions[..., 0], positions[..., 2], -positions[..., 1]], axis=-1)
    if name is None and path is not None and not path.startswith("<"):
        name = PurePath(path).name  # "<bytes>" is a placeholder, not a file name
    orders = {
        joint: "".join(ch[0] for ch in chans if ch.endswith("rotation"))
        for joint, chans in zip(skeleton.names, skeleton.channels, strict=True)
    }
    return Motion(
        positions=np.ascontiguousarray(positions),
        joint_names=tuple(skeleton.names),
        parents=tuple(skeleton.parents),
        fps=fps,
        format="bvh",
        source_units=unit_name,
        up_axis=up,
        channel_orders=orders,
        diagnostics=tuple(diagnostics),
        name=name,
    )


class _Skeleton:
    """The parsed HIERARCHY: joints in file order (parents before children)."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.parents: list[int] = []
        self.offsets: list[tuple[float, float, float]] = []
        self.channels: list[tuple[str, ...]] = []
        self.end_sites: list[tuple[int, tuple[float, float, float]]] = []

    @property
    def n_channels(self) -> int:
        return sum(len(c) for c in self.channels)


def _tokenize(header: str, where: str) -> tuple[list[str], list[int]]:
    """Tokens of the HIERARCHY and the character offset of each, at most ``_MAX_HEADER_TOKENS``.

    Only ASCII whitespace separates tokens, so a control character stays inside its token (and
    is refused there). The scan stops one token past the limit: a header of millions of tokens
    costs nothing beyond its text.
    """
    tokens: list[str] = []
    offsets: list[int] = []
    for match in _TOKEN.finditer(header):
        if len(tokens) >= _MAX_HEADER_TOKENS:
            line = header.count("\n", 0, match.start()) + 1
            raise BVHParseError(
                f"HIERARCHY holds more than {_MAX_HEADER_TOKENS} words: more than a skeleton of "
                f"{MAX_JOINTS} joints needs",
                path=where,
                line=line,
            )
        tokens.append(match.group())
        offsets.append(match.start())
    return tokens, offsets


# complexity: one pass over the HIERARCHY grammar: a branch per keyword, each with its error
def _parse_hierarchy(header: str, where: str) -> _Skeleton:  # noqa: C901
    tokens, offsets = _tokenize(header, where)
    n_tokens = len(tokens)
    last_line = header.count("\n") + 1

    def line_at(i: int) -> int:
        return header.count("\n", 0, offsets[i]) + 1 if i < n_tokens else last_line

    def same_line(i: int, j: int) -> bool:
        return "\n" not in header[offsets[i] : offsets[j]]

    def fail(message: str, i: int) -> BVHParseError:
        return BVHParseError(message, path=where, line=line_at(i))

    def expect(i: int, word: str, context: str) -> int:
        if i >= n_tokens or tokens[i] != word:
            got = repr(tokens[i][:40]) if i < n_tokens else "the MOTION line"
            raise fail(f"expected '{word}' {context}, got {got}", i)
        return i + 1

    def read_offset(i: int, owner: str) -> tuple[tuple[float, float, float], int]:
        values = []
        for k in range(3):
            if i + k >= n_tokens:
                raise fail(f"OFFSET of {owner}: expected 3 numbers, the header ended", i + k)
            problem = number_problem(tokens[i + k])
            if problem is not None:
                raise fail(
                    f"OFFSET of {owner}: expected a number, got {tokens[i + k][:30]!r}, which "
                    f"{problem}",
                    i + k,
                )
            values.append(float(tokens[i + k]))
        return (values[0], values[1], values[2]), i + 3

    skel = _Skeleton()
    i = expect(0, "HIERARCHY", "as the first word of a BVH file")
    # Stack entries: joint index, or -1 for an open End Site block.
    stack: list[int] = []
    has_offset: dict[int, bool] = {}
    seen_names: set[str] = set()
    while i < n_tokens:
        tok = tokens[i]
        if tok in ("ROOT", "JOINT"):
            if tok == "ROOT" and stack:
                raise fail("ROOT inside another joint's block: expected JOINT or '}'", i)
            if tok == "JOINT" and (not stack or stack[-1] < 0):
                where_ = "outside any ROOT" if not stack else "inside an End Site"
                raise fail(f"JOINT {where_}: expected ROOT", i)
            if len(skel.names) >= MAX_JOINTS:
                raise fail(f"the skeleton has more than {MAX_JOINTS} joints", i)
            j = i + 1
            name_parts: list[str] = []
            while j < n_tokens and same_line(i, j) and tokens[j] != "{":
                name_parts.append(tokens[j])
                j += 1
            if not name_parts:
                raise fail(f"expected a joint name after {tok}", i)
            joint_name = " ".join(name_parts)
            problem = name_problem(joint_name)
            if problem is not None:
                raise fail(f"joint name {joint_name[:40]!r} {problem}", i)
            if joint_name in seen_names:
                raise fail(f"joint name {joint_name!r} is used twice", i)
            j = expect(j, "{", f"after {tok} {joint_name}")
            index = len(skel.names)
            seen_names.add(joint_name)
            skel.names.append(joint_name)
            skel.parents.append(stack[-1] if stack else -1)
            skel.offsets.append((0.0, 0.0, 0.0))
            skel.channels.append(())
            has_offset[index] = False
            stack.append(index)
            i = j
        elif tok == "End":
            if not stack or stack[-1] < 0:
                raise fail("End Site outside a joint block", i)
            if len(skel.end_sites) >= MAX_JOINTS:
                raise fail(f"the skeleton has more than {MAX_JOINTS} End Sites", i)
            owner = skel.names[stack[-1]]
            j = expect(i + 1, "Site", "after 'End'")
            j = expect(j, "{", f"after End Site of {owner}")
            j = expect(j, "OFFSET", f"in the End Site of {owner}")
            offset, j = read_offset(j, f"the End Site of {owner}")
            j = expect(j, "}", f"to close the End Site of {owner}")
            skel.end_sites.append((stack[-1], offset))
            i = j
        elif tok == "OFFSET":
            if not stack:
                raise fail("OFFSET outside a joint block", i)
            index = stack[-1]
            if has_offset[index]:
                raise fail(f"second OFFSET for joint {skel.names[index]!r}", i)
            skel.offsets[index], i = read_offset(i + 1, skel.names[index])
            has_offset[index] = True
        elif tok == "CHANNELS":
            if not stack:
                raise fail("CHANNELS outside a joint block", i)
            index = stack[-1]
            owner = skel.names[index]
            if skel.channels[index]:
                raise fail(f"second CHANNELS line for joint {owner!r}", i)
            if i + 1 >= n_tokens:
                raise fail(f"CHANNELS of {owner}: expected a channel count", i + 1)
            count_tok = tokens[i + 1]
            if not (count_tok.isascii() and count_tok.isdigit()) or int(count_tok[-3:]) > 6:
                raise fail(
                    f"CHANNELS of {owner}: expected a count 0-6, got {count_tok[:20]!r}", i + 1
                )
            count = int(count_tok[-3:])
            if len(count_tok.lstrip("0")) > 1:
                raise fail(
                    f"CHANNELS of {owner}: expected a count 0-6, got {count_tok[:20]!r}", i + 1
                )
            names: list[str] = []
            for k in range(count):
                t = i + 2 + k
                got = tokens[t] if t < n_tokens else None
                canonical = _CHANNEL_NAMES.get(got.lower()) if got is not None else None
                if canonical is None:
                    shown = repr(got[:40]) if got is not None else "the end of the header"
                    raise fail(
                        f"CHANNELS of {owner}: expected {count} channel names "
                        f"(Xposition ... Zrotation), got {shown} as name {k + 1}",
                        t,
                    )
                if canonical in names:
                    raise fail(f"CHANNELS of {owner}: {canonical} listed twice", t)
                names.append(canonical)
            skel.channels[index] = tuple(names)
            i += 2 + count
        elif tok == "}":
            if not stack:
                raise fail("'}' without an open joint block", i)
            index = stack.pop()
            if not has_offset[index]:
                raise fail(f"joint {skel.names[index]!r} has no OFFSET", i)
            i += 1
        else:
            raise fail(
                f"unexpected {tok[:40]!r}: expected ROOT, JOINT, End Site, OFFSET, CHANNELS or "
                "'}'",
                i,
            )
    if stack:
        open_name = skel.names[stack[-1]]
        raise fail(f"block of joint {open_name!r} is not closed: expected '}}' before MOTION", i)
    if not skel.names:
        raise fail("HIERARCHY holds no ROOT joint", i)
    return skel


def _lines_from(text: str, start: int):
    """Yield each line of ``text`` from offset ``start``, lazily."""
    n = len(text)
    pos = start
    while pos <= n:
        stop = text.find("\n", pos)
        if stop < 0:
            stop = n
        yield text[pos:stop]
        pos = stop + 1


def _parse_motion(
    text: str, body_start: int, motion_line: int, skel: _Skeleton, where: str
) -> tuple[np.ndarray, float, list[int]]:
    """Read ``Frames:``, ``Frame Time:`` and the frame lines after the MOTION keyword.

    Lines are read one at a time and converted in batches, so the cost is the text plus the
    array of values; every count is checked against its bound before the data is read.
    """
    n_channels = skel.n_channels
    lines = _lines_from(text, body_start)  # the first line is the rest of the MOTION line
    lineno = motion_line - 1
    header_values: dict[str, tuple[str, int]] = {}
    for label in ("Frames", "Frame Time"):
        line = ""
        for line in lines:
            lineno += 1
            if line.strip():
                break
        else:
            raise BVHParseError(f"expected '{label}:' after MOTION", path=where, line=lineno)
        key, sep, value = line.partition(":")
        if not sep or " ".join(key.split()).lower() != label.lower():
            raise BVHParseError(
                f"expected '{label}: ...', got {line.strip()[:40]!r}", path=where, line=lineno
            )
        header_values[label] = (value.strip(), lineno)

    frames_text, frames_line = header_values["Frames"]
    if not (frames_text.isascii() and frames_text.isdigit()) or len(frames_text) > 18:
        raise BVHParseError(
            f"Frames: expected a whole number, got {frames_text[:40]!r}",
            path=where,
            line=frames_line,
        )
    n_frames = int(frames_text)
    if n_frames == 0:
        raise BVHParseError(
            "Frames: 0: a clip needs at least one frame", path=where, line=frames_line
        )
    n_joints = len(skel.names)
    for count, limit, what in (
        (n_frames, MAX_FRAMES, "frames"),
        (n_frames * n_channels, MAX_VALUES, "channel values"),
        (n_frames * n_joints, MAX_JOINT_FRAMES, "joint positions"),
    ):
        if count > limit:
            raise BVHParseError(
                f"Frames: {n_frames} frames of {n_channels} channels and {n_joints} joints make "
                f"{count} {what}, more than the {limit} a clip may have",
                path=where,
                line=frames_line,
            )
    time_text, time_line = header_values["Frame Time"]
    problem = number_problem(time_text, max_abs=math.inf)  # the range is checked below
    if problem is not None:
        raise BVHParseError(
            f"Frame Time: expected seconds per frame, but {time_text[:40]!r} {problem}",
            path=where,
            line=time_line,
        )
    frame_time_s = float(time_text)
    if not (1.0 / MAX_FPS <= frame_time_s <= 1.0 / MIN_FPS):
        raise BVHParseError(
            f"Frame Time: {time_text} s per frame is outside {1.0 / MAX_FPS:g}-"
            f"{1.0 / MIN_FPS:g} s: {fps_problem(0.0)}",
            path=where,
            line=time_line,
        )

    frame_lines: list[int] = []
    batches: list[np.ndarray] = []
    batch: list[str] = []
    batch_start = 0  # index in frame_lines of the batch's first frame
    for line in lines:
        lineno += 1
        row = line.split()
        if not row:
            continue
        count = len(frame_lines)
        if count >= n_frames:
            raise BVHParseError(
                f"more frame lines than the {n_frames} given by 'Frames:'",
                path=where,
                line=lineno,
                frame=count,
            )
        if len(row) != n_channels:
            raise BVHParseError(
                f"expected {n_channels} channel values, got {len(row)}",
                path=where,
                line=lineno,
                frame=count,
            )
        frame_lines.append(lineno)
        batch.extend(row)
        if len(batch) >= _BATCH_VALUES:
            batches.append(_convert(batch, frame_lines, batch_start, n_channels, where))
            batch, batch_start = [], len(frame_lines)
    if len(frame_lines) < n_frames:
        raise BVHParseError(
            f"'Frames:' gives {n_frames} frames but the data has {len(frame_lines)} lines "
            "(file truncated?)",
            path=where,
            line=lineno,
        )
    batches.append(_convert(batch, frame_lines, batch_start, n_channels, where))
    values = np.concatenate(batches) if len(batches) > 1 else batches[0]
    return values.reshape(n_frames, n_channels), _fps_from_frame_time(frame_time_s), frame_lines


def _convert(
    tokens: list[str], frame_lines: list[int], first_frame: int, n_channels: int, where: str
) -> np.ndarray:
    """Convert a batch of whole frames' tokens to float64, or raise at the first bad token."""
    if bulk_numbers_ok(tokens):
        try:
            values = np.array(tokens, dtype=np.float64)
        except ValueError:
            pass
        else:
            if values_within_bounds(values):
                return values
    for k, tok in enumerate(tokens):
        problem = number_problem(tok, max_chars=None)
        if problem is not None:
            frame = first_frame + k // n_channels
            raise BVHParseError(
                f"channel value {k % n_channels + 1} {tok[:30]!r} {problem}",
                path=where,
                line=frame_lines[frame],
                frame=frame,
            )
    raise BVHParseError("motion data holds a value that is not a number", path=where)


def _fps_from_frame_time(frame_time_s: float) -> float:
    """Frames per second; snapped to a whole number when the printed frame time was rounded."""
    fps = 1.0 / frame_time_s
    nearest = round(fps)
    if nearest > 0 and abs(fps - nearest) <= _FPS_SNAP * fps:
        return float(nearest)
    return fps


def _length_scale(
    skel: _Skeleton, positions: np.ndarray, units: str | None, diagnostics: list[str]
) -> tuple[float, str]:
    if units is not None:
        return UNIT_SCALES_M[units], units
    span = _skeleton_span(skel, positions)
    if span <= 0:
        diagnostics.append("skeleton has zero size: length unit assumed to be metres")
        return 1.0, "m"
    if span <= 8.0:
        unit = "m"
    elif span <= 100.0:
        unit = "inch"
    elif span <= 800.0:
        unit = "cm"
    else:
        unit = "mm"
    names = {"m": "metres", "inch": "inches", "cm": "centimetres", "mm": "millimetres"}
    diagnostics.append(
        f"length unit guessed as {names[unit]} from the skeleton span of {span:.4g} file units; "
        "pass units= to override"
    )
    return UNIT_SCALES_M[unit], unit


def _skeleton_span(skel: _Skeleton, positions: np.ndarray) -> float:
    """Longest path through the skeleton's rigid bones, End Sites included (file units).

    A bone is a joint's segment from its parent in the FK positions; one whose length varies
    by more than 1 % over the clip is a translation (a root moving away from a ``joint_Root``
    at the origin), not a bone, and does not count.
    """
    parents = list(skel.parents)
    lengths = [0.0] * len(parents)
    children = [j for j, p in enumerate(parents) if p >= 0]
    if children:
        segment = positions[:, children] - positions[:, [parents[j] for j in children]]
        seg_len = np.linalg.norm(segment, axis=2)  # (n_frames, n_children)
        mean = seg_len.mean(axis=0)
        rigid = np.ptp(seg_len, axis=0) <= 0.01 * np.maximum(mean, 1e-12)
        for j, length, keep in zip(children, mean, rigid, strict=True):
            lengths[j] = float(length) if keep else 0.0
    for parent, offset in skel.end_sites:
        parents.append(parent)
        lengths.append(float(np.linalg.norm(offset)))
    total = len(parents)
    children_best = [[0.0, 0.0] for _ in range(total)]  # two longest downward paths per node
    best = 0.0
    for node in range(total - 1, -1, -1):  # children come after parents (end sites after all)
        down = max(children_best[node])
        a, b = children_best[node]
        best = max(best, a + b)
        parent = parents[node]
        if parent >= 0:
            length = lengths[node] + down
            pb = children_best[parent]
            if length > pb[0]:
                pb[0], pb[1] = length, pb[0]
            elif length > pb[1]:
                pb[1] = length
    return best


def _forward_kinematics(skel: _Skeleton, values: np.ndarray) -> np.ndarray:
    """World joint positions, shape (n_frames, n_joints, 3), in file units.

    Vectorised over frames and, within one depth of the tree, over joints: local rotations are
    built per group of joints sharing a rotation-channel order, then composed level by level.
    Arrays are joint-major inside (``(n_joints, n_frames, ...)``) so that taking the parents of
    a level copies whole blocks.
    """
    n_frames = values.shape[0]
    n_joints = len(skel.names)
    translation = np.empty((n_joints, n_frames, 3))
    translation[:] = np.asarray(skel.offsets, dtype=np.float64)[:, None, :]
    local = np.empty((n_joints, n_frames, 3, 3))
    column = 0
    groups: dict[str, tuple[list[int], list[list[int]]]] = {}
    for j, channels in enumerate(skel.channels):
        axes, cols = "", []
        for channel in channels:
            if channel.endswith("position"):
                translation[j, :, "XYZ".index(channel[0])] = values[:, column]
            else:
                axes += channel[0]
                cols.append(column)
            column += 1
        if axes:
            members, member_cols = groups.setdefault(axes, ([], []))
            members.append(j)
            member_cols.append(cols)
        else:
            local[j] = np.eye(3)
    values_t = np.deg2rad(values.T)  # (n_channels, n_frames)
    for axes, (members, member_cols) in groups.items():
        angles = values_t[np.asarray(member_cols)]  # (n_members, n_axes, n_frames)
        local[members] = euler_matrices(np.moveaxis(angles, 1, 2), axes)

    depth = [0] * n_joints
    for j, parent in enumerate(skel.parents):
        depth[j] = depth[parent] + 1 if parent >= 0 else 0
    levels: dict[int, list[int]] = {}
    for j, d in enumerate(depth):
        levels.setdefault(d, []).append(j)
    positions = np.empty((n_joints, n_frames, 3))
    world = np.empty((n_joints, n_frames, 3, 3))
    roots = levels[0]
    positions[roots] = translation[roots]
    world[roots] = local[roots]
    for d in range(1, len(levels)):
        joints = levels[d]
        parents = [skel.parents[j] for j in joints]
        parent_world = world[parents]  # (n_level, n_frames, 3, 3)
        positions[joints] = positions[parents] + np.einsum(
            "kfij,kfj->kfi", parent_world, translation[joints]
        )
        world[joints] = parent_world @ local[joints]
    return np.ascontiguousarray(positions.transpose(1, 0, 2))


def _guess_up_axis(positions: np.ndarray, parents: list[int], diagnostics: list[str]) -> str:
    """``"z"`` when the rigid bones of the skeleton mostly span Z rather than Y, else ``"y"``.

    Per frame, the absolute Y and Z extents of every rigid bone (one whose length varies by at
    most 1 % over the clip; a root translation is not one) are summed; a person standing or
    walking has legs and spine along the up axis. Z-up is guessed when the median Z sum exceeds
    twice the median Y sum.
    """
    children = [j for j, p in enumerate(parents) if p >= 0]
    if not children:
        return "y"
    parent_index = [parents[j] for j in children]
    bones = positions[:, children] - positions[:, parent_index]  # (n_frames, n_bones, 3)
    lengths = np.linalg.norm(bones, axis=2)
    spread = lengths.max(axis=0) - lengths.min(axis=0)
    rigid = spread <= 0.01 * np.maximum(lengths.mean(axis=0), 1e-12)
    if not rigid.any():
        return "y"
    sums = np.abs(bones[:, rigid]).sum(axis=1)  # (n_frames, 3)
    median = np.median(sums, axis=0)
    if median[2] > _Z_UP_RATIO * median[1]:
        diagnostics.append(
            f"up axis guessed as Z (bones span {median[2]:.3g} m along z, {median[1]:.3g} m "
            "along y); converted to Y-up; pass up_axis='y' to keep the file's axes"
        )
        return "z"
    return "y"


def write_bvh(
    joint_names: Sequence[str],
    parents: Sequence[int],
    offsets: np.ndarray,
    rotations: np.ndarray,
    root_position: np.ndarray,
    fps: float,
    *,
    channel_orders: Mapping[str, str] | None = None,
    end_sites: Mapping[str, np.ndarray] | None = None,
    units: str = "cm",
) -> str:
    """Write a skeleton and its local joint rotations as BVH text.

    Parameters
    ----------
    joint_names : sequence of str
        Names of the ``n_joints`` joints, parents before children.
    parents : sequence of int
        Parent index of each joint; joint 0 is the root (``-1``), the only one.
    offsets : ndarray of shape (n_joints, 3)
        Rest offset of each joint from its parent, metres. A root's ``OFFSET`` is written as zero:
        ``root_position`` places it.
    rotations : ndarray of shape (n_frames, n_joints, 3, 3)
        Local rotation of each joint relative to its parent (a root's is its world orientation).
    root_position : ndarray of shape (n_frames, 3)
        World position of the root in metres; the ``Xposition Yposition Zposition`` channels.
    fps : float
        Frames per second; ``Frame Time`` is ``1 / fps``.
    channel_orders : mapping of str to str, optional
        Rotation channel order per joint name, one of :data:`CHANNEL_ORDERS`; ``"ZXY"`` for a
        joint not listed.
    end_sites : mapping of str to ndarray of shape (3,), optional
        Joint name -> offset of its ``End Site`` in metres, for the leaves that have one.
    units : {"cm", "m"}, default "cm"
        Length unit of the offsets and root positions in the file.

    Returns
    -------
    str
        The BVH file: one ``ROOT``/``JOINT`` per joint, angles in degrees, nine decimals.

    Raises
    ------
    ValueError
        For an unknown ``units`` or channel order, or a skeleton whose one root is not joint 0.
    """
    scale = _WRITE_SCALES.get(units)
    if scale is None:
        raise ValueError(f"units={units!r}: expected 'cm' or 'm'")
    given = channel_orders or {}
    orders = {name: given.get(name, "ZXY") for name in joint_names}
    for name, order in orders.items():
        if order not in CHANNEL_ORDERS:
            raise ValueError(f"channel order {order!r} of {name}: expected one of {CHANNEL_ORDERS}")
    roots = [j for j, p in enumerate(parents) if p < 0]
    if roots != [0]:
        raise ValueError(f"joint 0 must be the one root (parent -1), got roots at {roots}")
    sites = end_sites or {}
    lines = ["HIERARCHY"]
    children: dict[int, list[int]] = {j: [] for j in range(len(joint_names))}
    for j, p in enumerate(parents):
        if p >= 0:
            children[p].append(j)

    def fmt(v: np.ndarray) -> str:
        return " ".join(f"{x * scale:.9f}" for x in v)

    def emit(j: int, depth: int) -> None:
        pad = "  " * depth
        name = joint_names[j]
        rot = " ".join(f"{a}rotation" for a in orders[name])
        if parents[j] < 0:
            lines.append(f"{pad}ROOT {name}")
            lines.append(f"{pad}{{")
            lines.append(f"{pad}  OFFSET {fmt(np.zeros(3))}")
            lines.append(f"{pad}  CHANNELS 6 Xposition Yposition Zposition {rot}")
        else:
            lines.append(f"{pad}JOINT {name}")
            lines.append(f"{pad}{{")
            lines.append(f"{pad}  OFFSET {fmt(offsets[j])}")
            lines.append(f"{pad}  CHANNELS 3 {rot}")
        for c in children[j]:
            emit(c, depth + 1)
        if name in sites:
            lines.append(f"{pad}  End Site")
            lines.append(f"{pad}  {{")
            lines.append(f"{pad}    OFFSET {fmt(sites[name])}")
            lines.append(f"{pad}  }}")
        lines.append(f"{pad}}}")

    emit(0, 0)
    angles = [
        np.rad2deg(euler_angles(rotations[:, j], orders[n])) for j, n in enumerate(joint_names)
    ]  # per joint (n_frames, 3), degrees, in channel order
    table = np.concatenate([root_position * scale, *angles], axis=1)
    lines.append("MOTION")
    lines.append(f"Frames: {len(rotations)}")
    lines.append(f"Frame Time: {1.0 / fps:.10f}")
    buf = io.StringIO()
    np.savetxt(buf, table, fmt="%.9f")
    return "\n".join(lines) + "\n" + buf.getvalue()
