"""Poisoned clips of issue 10 item 1, built at test time (nothing stored in the repo).

:func:`poison_bvh` takes a real or synthetic BVH and sets one root coordinate of one frame to an
absurd but finite value (``1e25``: the VGPD is finite in float64 and overflows float32; ``1e160``
and above: the VGPD is ``inf``). The memory bombs of item 2 are in :mod:`bench.memory`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from sqlalchemy import update
from sqlalchemy.orm import Session

from kinemetric import synth
from service.core.db.models import ClipVector
from service.core.db.repositories import VGPD_KEY

DEV_BVH = "bandai_namco/bow/dataset-1_bow_active_001.bvh"
"""The dev clip the poisoned copies are made from (128 frames at 30 fps, 6 root channels)."""


def synth_bvh(seed: int = 1, kind: str = "walk", n_frames: int = 60) -> str:
    """A procedural BVH (24 joints, root with 6 channels)."""
    return synth.generate(kind, seed=seed, n_frames=n_frames).to_bvh()


def dev_bvh(mocap_dev: Path) -> str:
    """The text of a real dev BVH, read at run time from the shared data folder."""
    return (mocap_dev / DEV_BVH).read_text()


def poison_bvh(text: str, value: float | str, *, frame: int = 5, channel: str = "Yposition") -> str:
    """Set ``channel`` of the ROOT joint in frame ``frame`` (0-based) to ``value``.

    Parameters
    ----------
    text : str
        A BVH whose ROOT has ``channel``.
    value : float or str
        The value written (``1e25``, ``1e160``, ``1e300``: every one a finite float64).
    frame : int
        The frame changed.
    channel : str
        The root channel changed.

    Returns
    -------
    str
        The BVH with exactly one number changed.
    """
    lines = text.splitlines()
    root = next(i for i, line in enumerate(lines) if line.strip().startswith("ROOT"))
    channels = next(line.split() for line in lines[root:] if line.strip().startswith("CHANNELS"))
    column = channels[2:].index(channel)  # the root's channels come first in a frame line
    time_line = next(i for i, line in enumerate(lines) if line.strip().startswith("Frame Time"))
    row = time_line + 1 + frame
    values = lines[row].split()
    values[column] = str(value)
    lines[row] = " ".join(values)
    return "\n".join(lines) + "\n"


def write_old_vector(
    session: Session, clip_id: int, vector: np.ndarray, descriptor: str = VGPD_KEY
) -> None:
    """Overwrite a stored clip vector's bytes, as a version without the finite checks wrote them.

    ``ClipRepository.upsert_vector`` refuses a vector that is not finite; the rows of an older
    version (before the checks of issue 10) may hold one, so the tests write its bytes directly.

    Parameters
    ----------
    session : Session
        In the caller's transaction; the clip already has a row of ``descriptor``.
    clip_id : int
        Internal id of the clip.
    vector : ndarray of shape (n_features,)
        Written as little-endian float64, whatever its values.
    descriptor : str
        Key of the row overwritten.
    """
    blob = np.ascontiguousarray(vector, dtype="<f8").tobytes()
    stmt = (
        update(ClipVector)
        .where(ClipVector.clip_id == clip_id, ClipVector.descriptor == descriptor)
        .values(vector=blob, n_features=int(np.asarray(vector).size))
        .execution_options(synchronize_session=False)
    )
    result = session.execute(stmt)
    assert getattr(result, "rowcount", None) == 1
