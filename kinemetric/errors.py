"""The one error family the library raises on purpose."""

from __future__ import annotations

__all__ = [
    "AMCParseError",
    "ASFParseError",
    "BVHParseError",
    "C3DParseError",
    "ClipTooLongError",
    "FormatError",
    "JointArrayParseError",
    "KinemetricError",
    "MotionParseError",
    "SkeletonMappingError",
]


class KinemetricError(Exception):
    """Root of every error the library raises on purpose."""


class MotionParseError(KinemetricError, ValueError):
    """A motion file could not be read.

    Parameters
    ----------
    message : str
        What was wrong and what was expected, for a person.
    path : str, optional
        The file name (or ``"<bytes>"``) the error is about.
    line, column : int, optional
        1-based line and column in a text file.
    frame : int, optional
        The frame number as the file counts it (AMC) or the 0-based frame index (others).
    """

    format_name = "motion"

    def __init__(
        self,
        message: str,
        *,
        path: str | None = None,
        line: int | None = None,
        column: int | None = None,
        frame: int | None = None,
    ) -> None:
        super().__init__(message)
        self.message = message
        self.path = path
        self.line = line
        self.column = column
        self.frame = frame

    def __str__(self) -> str:  # "walk.bvh:212:5: expected 69 channel values, got 66"
        where = ":".join(str(p) for p in (self.path, self.line, self.column) if p is not None)
        text = self.message
        if self.frame is not None and "frame" not in text:
            text = f"frame {self.frame}: {text}"
        return f"{where}: {text}" if where else text

    def __reduce__(self):  # keep keyword attributes across pickling (multiprocessing)
        kwargs = {"path": self.path, "line": self.line, "column": self.column, "frame": self.frame}
        return (_rebuild, (type(self), self.message, kwargs))


def _rebuild(cls, message, kwargs):
    return cls(message, **kwargs)


class FormatError(MotionParseError):
    """The bytes are not any motion format the library knows (sniffing failed)."""

    format_name = "unknown"


class BVHParseError(MotionParseError):
    """A BVH file is malformed."""

    format_name = "bvh"


class ASFParseError(MotionParseError):
    """An ASF skeleton file is malformed."""

    format_name = "asf"


class AMCParseError(MotionParseError):
    """An AMC motion file is malformed or does not fit its skeleton."""

    format_name = "amc"


class C3DParseError(MotionParseError):
    """A C3D file is malformed, or its markers do not give the 15 joints."""

    format_name = "c3d"


class JointArrayParseError(MotionParseError):
    """A joint-array file (NPZ or JSON) is malformed."""

    format_name = "joints"


class ClipTooLongError(MotionParseError):
    """A clip has more frames than the caller allows (``FeatureConfig.max_frames``).

    Its features would need memory in proportion to its frames, so it is refused before they are
    computed; the message names the limit and the clip's frame count.
    """

    format_name = "motion"


class SkeletonMappingError(MotionParseError):
    """The skeleton cannot be mapped onto the 15 canonical joints.

    Parameters
    ----------
    missing : tuple of str
        Canonical joint names that could not be found.
    """

    format_name = "skeleton"

    def __init__(self, message: str, *, missing: tuple[str, ...] = (), **kwargs) -> None:
        super().__init__(message, **kwargs)
        self.missing = tuple(missing)

    def __reduce__(self):
        kwargs = {"path": self.path, "line": self.line, "column": self.column, "frame": self.frame}
        return (_rebuild_mapping, (type(self), self.message, self.missing, kwargs))


def _rebuild_mapping(cls, message, missing, kwargs):
    return cls(message, missing=missing, **kwargs)
