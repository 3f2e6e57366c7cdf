"""The value object every parser returns."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Motion"]


@dataclass(frozen=True, eq=False)
class Motion:
    """A parsed motion: world joint positions of the file's own skeleton.

    Parameters
    ----------
    positions : ndarray of shape (n_frames, n_joints, 3)
        World joint positions in metres, Y-up, right-handed, float64.
    joint_names : tuple of str
        Names of the ``n_joints`` joints as the file spells them.
    parents : tuple of int
        Parent index of each joint, ``-1`` for a root. Parents come before children.
    fps : float
        Frames per second.
    format : str
        ``"bvh"``, ``"amc"``, ``"c3d"`` or ``"joints"``.
    source_units : str
        The length unit read from the file (``"cm"``, ``"inch*0.45"``, ``"m"``, ``"mm"``…).
    up_axis : str
        The up axis of the file before conversion (``"y"`` or ``"z"``).
    channel_orders : dict of str to str
        Rotation order per joint as the file gives it (``"ZXY"``), where the format has one.
    diagnostics : tuple of str
        Guesses the parser made (a default fps, an assumed unit) for a person to check.
    name : str, optional
        The file name without its directory, when known.
    marker_groups : dict of str to str
        Joint name -> the marker group its position is computed from (``"Harrington hip
        centre from LASI RASI LPSI RPSI"``), for a motion whose joints are marker-set joint
        centres (C3D); empty when the file stores the joints themselves.
    """

    positions: np.ndarray
    joint_names: tuple[str, ...]
    parents: tuple[int, ...]
    fps: float
    format: str
    source_units: str = "m"
    up_axis: str = "y"
    channel_orders: dict[str, str] = field(default_factory=dict)
    diagnostics: tuple[str, ...] = ()
    name: str | None = None
    marker_groups: dict[str, str] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        """Number of frames."""
        return int(self.positions.shape[0])

    @property
    def n_joints(self) -> int:
        """Number of joints of the file's skeleton."""
        return int(self.positions.shape[1])

    @property
    def duration_s(self) -> float:
        """Duration in seconds (``n_frames / fps``)."""
        return self.n_frames / self.fps if self.fps > 0 else 0.0
