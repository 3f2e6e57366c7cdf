"""Crafted hostile clips of issue 10 items 1 and 2, built at test time (nothing stored in the repo).

- :func:`poison_bvh`: a real or synthetic BVH with one root coordinate of one frame set to an
  absurd but finite value (``1e25``: the VGPD is finite in float64 and overflows float32;
  ``1e160`` and above: the VGPD is ``inf``).
- :func:`frame_bomb_bvh`: a BVH whose skeleton is the 15 canonical joints with one channel in
  all, and ``n_frames`` frames of two bytes each (``"0\\n"``): a few MB asking for millions of
  frames of per-frame features.
"""

from __future__ import annotations

from pathlib import Path

from kinemetric import synth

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


_CANONICAL_TREE = (
    # (name, parent, offset in cm): the 15 canonical joints under their usual BVH names
    ("Hips", None, (0, 0, 0)),
    ("Neck", "Hips", (0, 50, 0)),
    ("Head", "Neck", (0, 15, 0)),
    ("LeftArm", "Neck", (18, -5, 0)),
    ("LeftForeArm", "LeftArm", (28, 0, 0)),
    ("LeftHand", "LeftForeArm", (25, 0, 0)),
    ("RightArm", "Neck", (-18, -5, 0)),
    ("RightForeArm", "RightArm", (-28, 0, 0)),
    ("RightHand", "RightForeArm", (-25, 0, 0)),
    ("LeftUpLeg", "Hips", (10, -5, 0)),
    ("LeftLeg", "LeftUpLeg", (0, -42, 0)),
    ("LeftFoot", "LeftLeg", (0, -40, 0)),
    ("RightUpLeg", "Hips", (-10, -5, 0)),
    ("RightLeg", "RightUpLeg", (0, -42, 0)),
    ("RightFoot", "RightLeg", (0, -40, 0)),
)


def frame_bomb_bvh(n_frames: int, *, frame_time_s: float = 1 / 30, varied: bool = False) -> bytes:
    """A BVH of the 15 canonical joints with one channel (the root's Xposition) per frame.

    Parameters
    ----------
    n_frames : int
        Frames; each is one line ``"0"`` (2 bytes with its newline), or, when ``varied``, a
        digit that changes every frame (still 2 bytes) so the motion is not constant.
    frame_time_s : float
        Seconds per frame (1/30: no resampling, every frame is kept).
    varied : bool
        Alternate the digits 0-9.

    Returns
    -------
    bytes
        The file, about ``2 * n_frames`` bytes plus a 1.5 KB header.
    """
    children: dict[str | None, list[str]] = {}
    for name, parent, _ in _CANONICAL_TREE:
        children.setdefault(parent, []).append(name)
    offsets = {name: off for name, _, off in _CANONICAL_TREE}
    out = ["HIERARCHY"]

    def emit(name: str, depth: int) -> None:
        pad = "  " * depth
        out.append(f"{pad}{'ROOT' if depth == 0 else 'JOINT'} {name}")
        out.append(f"{pad}{{")
        out.append(f"{pad}  OFFSET {' '.join(str(v) for v in offsets[name])}")
        out.append(f"{pad}  CHANNELS {'1 Xposition' if depth == 0 else '0'}")
        kids = children.get(name, [])
        for kid in kids:
            emit(kid, depth + 1)
        if not kids:
            out.append(f"{pad}  End Site")
            out.append(f"{pad}  {{")
            out.append(f"{pad}    OFFSET 0 5 0")
            out.append(f"{pad}  }}")
        out.append(f"{pad}}}")

    emit("Hips", 0)
    out += ["MOTION", f"Frames: {n_frames}", f"Frame Time: {frame_time_s:.10f}"]
    header = ("\n".join(out) + "\n").encode()
    if varied:
        body = (b"0\n1\n2\n3\n4\n5\n6\n7\n8\n9\n" * (n_frames // 10 + 1))[: 2 * n_frames]
    else:
        body = b"0\n" * n_frames
    return header + body
