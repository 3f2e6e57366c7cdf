"""Bounds every reader applies: numbers, frame rates, counts and names.

A motion file is text or bytes from anyone, so each reader refuses, with its own
:class:`~kinemetric.errors.MotionParseError` subclass and the place in the file, anything outside
these bounds before it can overflow later arithmetic (a body size of ``inf``, a duration of
``inf``), make the reader allocate more than the file justifies, or end up stored (a NUL in a
joint name).

Numbers in text
---------------
Python's ``float`` accepts far more than a motion file should hold: ``1_000``, ``inf``,
``nan``, ``Infinity``, Arabic-Indic or full-width digits (``'٣'`` is 3.0). Every reader of text
(BVH, ASF, AMC, JSON joint arrays) accepts only the decimal grammar :data:`NUMBER_PATTERN`
(``[+-]`` digits, an optional fraction, an optional exponent; ASCII only), at most
:data:`MAX_NUMBER_CHARS` characters long, whose value is at most :data:`MAX_ABS_FILE_VALUE` in
magnitude.

Magnitudes
----------
- A number in a file (an offset, a length, a channel value, a coordinate, in the file's unit, or
  an angle) is at most :data:`MAX_ABS_FILE_VALUE` in magnitude: ``1e9`` is 1,000 km in
  millimetres or 2.8 million turns in degrees, so no real file comes near it, and squares and
  sums of such numbers stay far from overflow.
- A joint position after unit conversion is at most :data:`MAX_ABS_POSITION_M` metres from the
  origin on each axis (1,000 km).

Frame rates
-----------
Between :data:`MIN_FPS` and :data:`MAX_FPS` frames per second (a BVH ``Frame Time`` between
``1 / MAX_FPS`` and ``1 / MIN_FPS`` seconds), so that ``n_frames / fps`` is always finite.

Counts
------
At most :data:`MAX_JOINTS` joints (bones), :data:`MAX_FRAMES` frames, :data:`MAX_VALUES` numbers
in the motion data and :data:`MAX_JOINT_FRAMES` joint positions (frames times joints) per clip;
each is checked as soon as the count is known, before arrays of that size are built.

Names
-----
A joint, bone or marker name holds no control or format character (Unicode category ``Cc``,
``Cf``, ``Cs`` or ``Co``: NUL, ESC, DEL, the C1 controls, bidirectional overrides, zero-width
characters) and is at most :data:`MAX_NAME_CHARS` characters long.
"""

from __future__ import annotations

import math
import re
import unicodedata

import numpy as np

__all__ = [
    "MAX_ABS_FILE_VALUE",
    "MAX_ABS_POSITION_M",
    "MAX_FPS",
    "MAX_FRAMES",
    "MAX_JOINTS",
    "MAX_JOINT_FRAMES",
    "MAX_NAME_CHARS",
    "MAX_NUMBER_CHARS",
    "MAX_VALUES",
    "MIN_FPS",
    "NUMBER_PATTERN",
    "bulk_numbers_ok",
    "check_fps",
    "check_positions",
    "fps_problem",
    "name_problem",
    "number_problem",
    "parse_number",
    "position_problem",
    "sanitize_name",
    "values_within_bounds",
]

MIN_FPS = 0.1
"""Lowest frame rate a clip may have (one frame every 10 s)."""

MAX_FPS = 10_000.0
"""Highest frame rate a clip may have."""

MAX_ABS_FILE_VALUE = 1e9
"""Largest magnitude of any number in a motion file, in the file's own unit."""

MAX_ABS_POSITION_M = 1e6
"""Largest magnitude of a joint coordinate after conversion to metres."""

MAX_JOINTS = 2048
"""Most joints (BVH joints, ASF bones, joint-array joints) a skeleton may have."""

MAX_FRAMES = 1_000_000
"""Most frames a clip may have (2.3 hours at 120 fps)."""

MAX_VALUES = 20_000_000
"""Most numbers the motion data of one clip may hold (BVH channel values, AMC dof values)."""

MAX_JOINT_FRAMES = 10_000_000
"""Most joint positions (frames times joints) one clip may have: 240 MB of float64."""

MAX_NAME_CHARS = 256
"""Longest joint, bone or marker name."""

MAX_NUMBER_CHARS = 64
"""Longest number token read from text."""

NUMBER_PATTERN = r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?"
"""The decimal number grammar of every text reader (no ``_``, ``inf``, ``nan``, hex or non-ASCII
digits)."""

_NUMBER = re.compile(NUMBER_PATTERN, re.ASCII)
_NON_FINITE = re.compile(r"[+-]?(?:nan|inf|infinity)", re.IGNORECASE)
_NUMBER_ALPHABET = b"0123456789.eE+-"  # every character a number token may hold
_BAD_NAME_CATEGORIES = frozenset({"Cc", "Cf", "Cs", "Co"})


def number_problem(
    token: str, max_abs: float = MAX_ABS_FILE_VALUE, max_chars: int | None = MAX_NUMBER_CHARS
) -> str | None:
    """Say why ``token`` is not an accepted number, or return ``None`` when it is.

    Parameters
    ----------
    token : str
        One whitespace-free token of a text file.
    max_abs : float, default MAX_ABS_FILE_VALUE
        Largest magnitude accepted; a caller with a narrower range of its own (a frame time)
        passes ``inf`` and checks the range itself.
    max_chars : int or None, default MAX_NUMBER_CHARS
        Longest token accepted; ``None`` for frame data, whose tokens :func:`bulk_numbers_ok`
        does not measure.

    Returns
    -------
    str or None
        A phrase such as ``"is not a decimal number"`` that follows the quoted token in a
        message, or ``None``.

    Examples
    --------
    >>> number_problem("0.0_3")
    'is not a number (expected decimal digits, an optional fraction and exponent)'
    >>> number_problem("-1.5e3") is None
    True
    """
    if max_chars is not None and len(token) > max_chars:
        return f"is {len(token)} characters long; a number has at most {max_chars}"
    if _NUMBER.fullmatch(token) is None:
        if _NON_FINITE.fullmatch(token):
            return "is not finite"
        return "is not a number (expected decimal digits, an optional fraction and exponent)"
    if math.isinf(max_abs):
        return None
    value = float(token)
    if not abs(value) <= max_abs:  # also catches 1e999, which float() makes inf
        return f"is larger in magnitude than {max_abs:g}"
    return None


def parse_number(token: str) -> float | None:
    """Return the value of a number token, or ``None`` when :func:`number_problem` refuses it.

    Parameters
    ----------
    token : str
        One whitespace-free token of a text file.

    Returns
    -------
    float or None
        The value, finite and at most :data:`MAX_ABS_FILE_VALUE` in magnitude.
    """
    return None if number_problem(token) is not None else float(token)


def bulk_numbers_ok(tokens: list[str]) -> bool:
    """Whether a batch of tokens may be handed to numpy's float conversion as they are.

    True when every character is in the number grammar's alphabet (ASCII digits, ``.``, ``e``,
    ``E``, ``+``, ``-``). numpy then refuses exactly the malformed tokens (``1e``, ``--1``), like
    :func:`number_problem`, and the magnitude is checked on the array afterwards. The length of
    each token is not checked here: a long run of digits is only slow to convert, and its value
    is bounded like any other.
    """
    joined = "".join(tokens)
    if not joined.isascii():
        return False
    return not joined.encode("ascii").translate(None, _NUMBER_ALPHABET)


def values_within_bounds(values: np.ndarray) -> bool:
    """Whether every value is finite and at most :data:`MAX_ABS_FILE_VALUE` in magnitude."""
    if values.size == 0:
        return True
    return bool(np.abs(values).max() <= MAX_ABS_FILE_VALUE)  # NaN compares False


def name_problem(name: str) -> str | None:
    r"""Say why ``name`` cannot be a joint, bone or marker name, or return ``None``.

    Parameters
    ----------
    name : str
        The name as the file spells it.

    Returns
    -------
    str or None
        A phrase such as ``"holds the control character U+0000"``, or ``None``.

    Examples
    --------
    >>> name_problem("Hips\x00")
    'holds the control character U+0000'
    >>> name_problem("LeftUpLeg") is None
    True
    """
    if len(name) > MAX_NAME_CHARS:
        return f"is {len(name)} characters long; a name has at most {MAX_NAME_CHARS}"
    if name.isprintable():  # fast path: no C* character (and no separator other than space)
        return None
    for char in name:
        category = unicodedata.category(char)
        if category in _BAD_NAME_CATEGORIES:
            kind = "control" if category == "Cc" else "format or private-use"
            return f"holds the {kind} character U+{ord(char):04X}"
    return None


def sanitize_name(name: str) -> str:
    r"""Return a name with padding NULs and blanks stripped and other bad characters replaced.

    For labels that are only matched, never stored as joint names (C3D marker labels): a label
    with a control character then matches no marker set and cannot corrupt a message.

    Parameters
    ----------
    name : str
        The label as the file spells it.

    Returns
    -------
    str
        The label without leading or trailing NULs and blanks, every remaining control, format or
        private-use character replaced by U+FFFD, cut to :data:`MAX_NAME_CHARS` characters.

    Examples
    --------
    >>> sanitize_name("LASI\x00\x00")
    'LASI'
    >>> sanitize_name("L\x1bASI")
    'L�ASI'
    """
    name = name.strip(" \t\r\n\x00")[:MAX_NAME_CHARS]
    if name.isprintable():
        return name
    return "".join("\ufffd" if unicodedata.category(c) in _BAD_NAME_CATEGORIES else c for c in name)


def fps_problem(fps: float) -> str | None:
    """Say why ``fps`` is not an accepted frame rate, or return ``None``.

    Parameters
    ----------
    fps : float
        Frames per second.

    Returns
    -------
    str or None
        A phrase naming the accepted range, or ``None``.
    """
    if not (math.isfinite(fps) and MIN_FPS <= fps <= MAX_FPS):
        return f"the frame rate must be between {MIN_FPS:g} and {MAX_FPS:g} fps"
    return None


def check_fps(fps: object, what: str = "fps") -> float:
    """Return a caller's frame rate as a float, or raise ``ValueError`` naming the range.

    Parameters
    ----------
    fps : object
        The value given (a number, or anything ``float`` converts).
    what : str, default "fps"
        The parameter's name, for the message.

    Returns
    -------
    float
        ``fps``, between :data:`MIN_FPS` and :data:`MAX_FPS`.

    Raises
    ------
    ValueError
        When ``fps`` is not a number in that range.
    """
    try:
        value = float(fps)  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValueError(f"{what}={fps!r}: expected a number of frames per second") from exc
    problem = fps_problem(value)
    if problem is not None:
        raise ValueError(f"{what}={fps!r}: {problem}")
    return value


def check_positions(positions: np.ndarray) -> tuple[int, int, float] | None:
    """Find the first joint position that is not finite or is physically absurd.

    Parameters
    ----------
    positions : ndarray of shape (n_frames, n_joints, 3)
        Joint positions in metres.

    Returns
    -------
    tuple of (int, int, float) or None
        ``(frame, joint, value)`` of the first coordinate (frame-major) that is not finite or
        exceeds :data:`MAX_ABS_POSITION_M` in magnitude, or ``None`` when there is none.
    """
    if positions.size == 0:
        return None
    with np.errstate(invalid="ignore"):
        per_frame = np.abs(positions).max(axis=(1, 2))  # (n_frames,), NaN where a NaN is
    good = per_frame <= MAX_ABS_POSITION_M
    if good.all():
        return None
    frame = int(np.argmin(good))
    row = np.abs(positions[frame])  # (n_joints, 3)
    with np.errstate(invalid="ignore"):
        bad_joint = ~(row <= MAX_ABS_POSITION_M).all(axis=1)
    joint = int(np.argmax(bad_joint))
    coords = positions[frame, joint]
    value = float(coords[int(np.argmax(~(np.abs(coords) <= MAX_ABS_POSITION_M)))])
    return frame, joint, value


def position_problem(value: float) -> str:
    """Return the message phrase for a coordinate :func:`check_positions` reported."""
    if not math.isfinite(value):
        return f"a coordinate is {value} (the values overflow)"
    return (
        f"a coordinate is {value:.3g} m, beyond the {MAX_ABS_POSITION_M:g} m a position may reach"
    )
