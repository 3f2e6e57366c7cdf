"""``kinemetric inspect``: what the library reads from one motion file.

::

    kinemetric inspect walk.bvh
    kinemetric inspect HDM_bd_squat1Reps_001_120.amc --skeleton HDM_bd.asf --json

Prints the format, the joints (count and names), units, up axis, frame rate, frames, duration, a
summary of the rotation orders, the reader's diagnostics and the 15-joint canonical mapping (or
why there is none). An ASF skeleton alone is described as a skeleton (units, bones and their
dofs). A file that cannot be read prints its error on stderr and exits with 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any

from kinemetric.errors import MotionParseError, SkeletonMappingError

if TYPE_CHECKING:
    from kinemetric.io.motion import Motion

__all__ = ["describe", "describe_skeleton", "register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``inspect`` subcommand.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        The ``kinemetric`` command's subparsers.
    """
    p = subparsers.add_parser(
        "inspect",
        help="describe a motion file: format, joints, units, fps, frames, canonical mapping",
        description="Read one motion file and describe what the library makes of it.",
    )
    p.add_argument(
        "file", type=Path, metavar="FILE", help="BVH, AMC, C3D, NPZ or JSON clip, or an ASF"
    )
    p.add_argument("--skeleton", type=Path, metavar="ASF", help="the ASF skeleton of an AMC")
    p.add_argument(
        "--format",
        choices=("bvh", "amc", "c3d", "joints"),
        help="the format, when it should not be told from the content",
    )
    p.add_argument("--fps", type=float, help="frame rate (AMC files have none; 120 assumed)")
    p.add_argument("--units", choices=("m", "cm", "mm", "inch"), help="BVH length unit")
    p.add_argument("--up-axis", choices=("y", "z"), help="BVH up axis")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.set_defaults(func=run)


def describe(motion: Motion) -> dict[str, Any]:
    """Summarise a motion, with its canonical mapping, as plain JSON-ready values.

    Parameters
    ----------
    motion : Motion
        A parsed motion.

    Returns
    -------
    dict
        ``format``, ``name``, ``joints``, ``n_joints``, ``units``, ``up_axis``, ``fps``,
        ``frames``, ``duration_s``, ``channel_orders`` (order -> number of joints),
        ``diagnostics``, and ``mapping`` (canonical -> source joint, or ``None`` with
        ``mapping_error`` and ``mapping_missing``).
    """
    from kinemetric.io.skeleton import find_mapping

    orders = Counter(order or "-" for order in motion.channel_orders.values())
    info: dict[str, Any] = {
        "format": motion.format,
        "name": motion.name,
        "n_joints": motion.n_joints,
        "joints": list(motion.joint_names),
        "units": motion.source_units,
        "up_axis": motion.up_axis,
        "fps": motion.fps,
        "frames": motion.n_frames,
        "duration_s": motion.duration_s,
        "channel_orders": dict(orders.most_common()),
        "diagnostics": list(motion.diagnostics),
    }
    try:
        info["mapping"] = find_mapping(motion)
    except SkeletonMappingError as err:
        info["mapping"] = None
        info["mapping_error"] = err.message
        info["mapping_missing"] = list(err.missing)
    return info


def _text(info: dict[str, Any]) -> str:
    orders = ", ".join(f"{order} x{count}" for order, count in info["channel_orders"].items())
    lines = [
        f"format:      {info['format']}",
        f"name:        {info['name']}",
        f"joints:      {info['n_joints']}: {' '.join(info['joints'])}",
        f"units:       {info['units']} (output in metres)",
        f"up axis:     {info['up_axis']} (output Y-up)",
        f"fps:         {info['fps']:g}",
        f"frames:      {info['frames']}",
        f"duration:    {info['duration_s']:.3f} s",
        f"rotations:   {orders or 'none'}",
    ]
    if info["diagnostics"]:
        lines.append("diagnostics:")
        lines.extend(f"  - {d}" for d in info["diagnostics"])
    else:
        lines.append("diagnostics: none")
    if info["mapping"] is None:
        lines.append(f"mapping:     none: {info['mapping_error']}")
    else:
        lines.append("mapping (canonical <- source):")
        lines.extend(f"  {c:<6} <- {s}" for c, s in info["mapping"].items())
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    """Run ``kinemetric inspect``; return the exit code.

    Parameters
    ----------
    args : argparse.Namespace
        ``file``, ``skeleton``, ``format``, ``fps``, ``units``, ``up_axis`` and ``json`` from
        :func:`register`.

    Returns
    -------
    int
        0 when the file was read, 1 when it could not be.
    """
    from kinemetric.commands.common import as_flags, nearby_skeleton
    from kinemetric.io import load_motion, sniff_format

    try:
        data = args.file.read_bytes()
        sniffed = args.format or sniff_format(data, path=str(args.file))
        if args.format is None and sniffed == "asf":
            return _show(describe_skeleton(args.file), args.json)
        skeleton = args.skeleton
        if skeleton is None and sniffed == "amc":
            skeleton = nearby_skeleton(args.file)
            if skeleton is not None:
                sys.stderr.write(
                    f"skeleton: {skeleton} (found beside the AMC; --skeleton to choose)\n"
                )
        motion = load_motion(
            args.file,
            args.format,
            skeleton,
            fps=args.fps,
            units=args.units,
            up_axis=args.up_axis,
        )
    except MotionParseError as err:
        sys.stderr.write(f"kinemetric inspect: {as_flags(str(err))}\n")
        return 1
    except ValueError as err:  # options that do not fit the file (--units on an AMC)
        sys.stderr.write(f"kinemetric inspect: {as_flags(str(err))}\n")
        return 1
    except OSError as err:
        sys.stderr.write(f"kinemetric inspect: cannot read {err.filename}: {err.strerror}\n")
        return 1
    return _show(describe(motion), args.json)


def _show(info: dict[str, Any], as_json: bool) -> int:
    if as_json:
        sys.stdout.write(json.dumps(info, indent=2) + "\n")
    elif info["format"] == "asf":
        sys.stdout.write(_skeleton_text(info))
    else:
        sys.stdout.write(_text(info))
    return 0


def describe_skeleton(path: Path) -> dict[str, Any]:
    """Summarise an ASF skeleton file (a skeleton alone is not a clip).

    Parameters
    ----------
    path : Path
        The ``.asf`` file.

    Returns
    -------
    dict
        ``format`` (``"asf"``), ``name``, ``units`` (length unit as in a motion's
        ``source_units``), ``angle_unit``, ``root_order``, ``n_bones``, ``bones`` (name -> dofs),
        and ``diagnostics``.

    Raises
    ------
    ASFParseError
        When the file is malformed.
    """
    from kinemetric.io.asfamc import read_asf

    skeleton = read_asf(path.read_bytes(), path=str(path))
    return {
        "format": "asf",
        "name": skeleton.name,
        "units": f"inch*{skeleton.length_unit:g}",
        "angle_unit": skeleton.angle_unit,
        "root_order": " ".join(skeleton.root_order),
        "n_bones": len(skeleton.bones),
        "bones": {b.name: " ".join(b.dofs) for b in skeleton.bones},
        "diagnostics": list(skeleton.diagnostics),
    }


def _skeleton_text(info: dict[str, Any]) -> str:
    lines = [
        "format:      asf (a skeleton: pass it as --skeleton with its AMC clips)",
        f"name:        {info['name']}",
        f"units:       {info['units']}, angles {info['angle_unit']}",
        f"root order:  {info['root_order']}",
        f"bones:       {info['n_bones']}",
    ]
    lines.extend(f"  {name:<12} {dofs or '-'}" for name, dofs in info["bones"].items())
    lines.append("diagnostics: " + ("; ".join(info["diagnostics"]) or "none"))
    return "\n".join(lines) + "\n"
