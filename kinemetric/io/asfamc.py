"""Acclaim ASF skeletons and AMC motions (HDM05, CMU), with forward kinematics, and a writer.

:func:`write_asf_amc` writes a bone hierarchy with local rotations in these conventions, as
:mod:`kinemetric.synth` exports its motions; the reader reads it back to the same positions.

Conventions (the ASF-CMU ones)
------------------------------
- A bone's ``direction`` (a unit vector) times its ``length`` is the bone in global coordinates at
  rest. Its ``axis ax ay az ORDER`` gives the matrix ``C`` of the bone's local frame; an axis order
  ``XYZ`` means "rotate about X first", so ``C = Rz(az) @ Ry(ay) @ Rx(ax)`` (column vectors).
- The local rotation of a bone in a frame is ``L = C @ E(dofs) @ C^-1`` where ``E`` composes
  the bone's ``rx ry rz`` values in the same axis order (a dof missing from ``dof`` counts as 0),
  and the global rotation is ``M = M_parent @ L``. The root uses its ``orientation`` and ``axis``
  for ``C`` and the ``RX RY RZ`` values of ``order`` for ``E``; its ``TX TY TZ`` values are its
  world position.
  The ``:root position`` line is the rest placement only and is not added to the AMC translation.
- A bone starts where its parent bone ends (the root's children start at the root position) and
  ends at ``start + M @ (length * direction + C @ t)``, where ``l`` adds to the length and
  ``tx ty tz`` form ``t``.

What :func:`read_amc` returns
-----------------------------
Joint 0 is ``root`` (the root position); joint ``i > 0`` is named after bone ``i`` and sits at the
bone's **start** (so ``lfemur`` is the hip, ``lwrist`` the wrist), with the bone's parent as its
parent joint. The end points of leaf bones are not joints, as BVH End Sites are not. Lengths are
metres: ``value / length_unit * 0.0254`` (``:units length 0.45`` for HDM05). AMC has no frame rate:
120 fps unless ``fps=`` is given (a diagnostic). Angles are in the unit of the AMC's
``:DEGREES``/``:RADIANS`` line, else of the ASF's ``:units angle``.

Both files are read as Latin-1 (HDM05 AMC headers hold a Latin-1 byte), with CRLF, LF and CR line
endings mixed freely.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import PurePath

import numpy as np

from kinemetric.errors import AMCParseError, ASFParseError
from kinemetric.io.limits import (
    MAX_FRAMES,
    MAX_JOINT_FRAMES,
    MAX_JOINTS,
    MAX_VALUES,
    bulk_numbers_ok,
    check_fps,
    check_positions,
    name_problem,
    number_problem,
    position_problem,
    values_within_bounds,
)
from kinemetric.io.motion import Motion
from kinemetric.io.rotations import euler_angles, euler_matrices

__all__ = ["ASFBone", "ASFSkeleton", "DEFAULT_AMC_FPS", "read_amc", "read_asf", "write_asf_amc"]

DEFAULT_AMC_FPS = 120.0
"""Frame rate assumed for an AMC when none is given (the HDM05 and CMU rate)."""

_INCH_M = 0.0254
_ROTATION_DOFS = ("rx", "ry", "rz")
_BONE_DOFS = ("rx", "ry", "rz", "tx", "ty", "tz", "l")
_ROOT_CHANNELS = ("TX", "TY", "TZ", "RX", "RY", "RZ")
_MIN_LENGTH_UNIT = 1e-6  # ':units length': file lengths are inches times this
_MAX_LENGTH_UNIT = 1e6
_BATCH_FRAMES = 4096  # AMC frames whose values are converted at a time
_FK_BATCH = 1 << 18  # joint positions (frames x joints) of one forward-kinematics batch


@dataclass(frozen=True, eq=False)
class ASFBone:
    """One bone of an ASF skeleton.

    Parameters
    ----------
    name : str
        The bone name as the ASF spells it.
    parent : str
        Name of the parent bone, or ``"root"``.
    direction : ndarray of shape (3,)
        Unit direction of the bone at rest, global coordinates.
    length : float
        Length in the file's length unit.
    axis_rad : ndarray of shape (3,)
        The ``axis`` angles (about X, Y, Z), radians.
    axis_order : str
        Order of the axis rotations, e.g. ``"XYZ"`` (X applied first).
    dofs : tuple of str
        Channels of the bone in AMC column order, from ``rx ry rz tx ty tz l``.
    """

    name: str
    parent: str
    direction: np.ndarray
    length: float
    axis_rad: np.ndarray
    axis_order: str
    dofs: tuple[str, ...]


@dataclass(frozen=True, eq=False)
class ASFSkeleton:
    """A parsed ASF skeleton.

    Parameters
    ----------
    name : str
        The ``:name`` of the skeleton.
    length_unit : float
        The ``:units length`` value: file lengths are inches times this (metres = value /
        length_unit * 0.0254).
    angle_unit : {"deg", "rad"}
        The ``:units angle`` value.
    root_order : tuple of str
        The root's AMC channels in column order, from ``TX TY TZ RX RY RZ``.
    root_axis_order : str
        Order of the root's rotations, e.g. ``"XYZ"``.
    root_orientation_rad : ndarray of shape (3,)
        The root's ``orientation`` angles (its ``C``), radians.
    bones : tuple of ASFBone
        Bones with parents before children.
    diagnostics : tuple of str
        Defaults the reader assumed.
    path : str
        Where the skeleton was read from, for messages.
    """

    name: str
    length_unit: float
    angle_unit: str
    root_order: tuple[str, ...]
    root_axis_order: str
    root_orientation_rad: np.ndarray
    bones: tuple[ASFBone, ...]
    diagnostics: tuple[str, ...] = ()
    path: str = "<bytes>"
    _index: dict[str, int] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_index", {b.name: i for i, b in enumerate(self.bones)})

    def bone(self, name: str) -> ASFBone:
        """Return the bone called ``name``; ``KeyError`` when there is none."""
        return self.bones[self._index[name]]


def _axis_order(token: str) -> str | None:
    order = token.upper()
    return order if sorted(order) == ["X", "Y", "Z"] else None


def _orientation_matrix(angles_rad: np.ndarray, order: str) -> np.ndarray:
    """``C`` for angles about X, Y, Z applied in ``order`` (first letter first): shape (3, 3)."""
    by_axis = dict(zip("XYZ", angles_rad, strict=True))
    applied_last_first = order[::-1]
    angles = np.array([[by_axis[a] for a in applied_last_first]])
    return euler_matrices(angles, applied_last_first)[0]


# ----------------------------------------------------------------------------------------- ASF


def read_asf(data: bytes | str, *, path: str | None = None) -> ASFSkeleton:
    """Read an ASF skeleton.

    Parameters
    ----------
    data : bytes or str
        The whole file (bytes are decoded as Latin-1).
    path : str, optional
        File name for error messages; ``"<bytes>"`` when not given.

    Returns
    -------
    ASFSkeleton
        The skeleton, bones ordered parents first.

    Raises
    ------
    ASFParseError
        For malformed input, with ``path`` and ``line``.
    """
    where = path if path is not None else "<bytes>"
    parser = _ASFParser(_iter_lines(data), where)
    return parser.parse()


class _ASFParser:
    def __init__(self, lines: Iterator[str], where: str) -> None:
        self.lines = lines
        self.where = where
        self.units: dict[str, str] = {}
        self.name = ""
        self.root_order: tuple[str, ...] | None = None
        self.root_axis = "XYZ"
        self.root_orientation = (0.0, 0.0, 0.0)
        self.bones: dict[str, dict] = {}
        self.bone_lines: dict[str, int] = {}
        self.children: dict[str, list[str]] = {}
        self.parent_of: dict[str, str] = {}
        self.diagnostics: list[str] = []
        self.sections: set[str] = set()

    def fail(self, message: str, line: int) -> ASFParseError:
        return ASFParseError(message, path=self.where, line=line)

    def number(self, token: str, what: str, line: int) -> float:
        problem = number_problem(token)
        if problem is not None:
            raise self.fail(f"{what}: expected a number, got {token[:30]!r}, which {problem}", line)
        return float(token)

    def vector(self, tokens: list[str], what: str, line: int) -> tuple[float, float, float]:
        if len(tokens) < 3:
            raise self.fail(f"{what}: expected 3 numbers, got {len(tokens)}", line)
        x, y, z = (self.number(t, what, line) for t in tokens[:3])
        return x, y, z

    def parse(self) -> ASFSkeleton:
        section = None
        bone: dict | None = None
        in_hierarchy_block = False
        lineno = 0
        for lineno, raw in enumerate(self.lines, start=1):  # noqa: B007 (used after the loop)
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            tokens = line.split()
            key = tokens[0].lower()
            if key.startswith(":"):
                if bone is not None:
                    raise self.fail(f"bone {bone.get('name', '?')!r}: 'end' expected", lineno)
                section = key
                self.sections.add(section)
                if section == ":name" and len(tokens) > 1:
                    self.name = " ".join(tokens[1:])
                elif section == ":units" and len(tokens) > 1:
                    self.unit_line(tokens[1:], lineno)
                continue
            if section == ":units":
                self.unit_line(tokens, lineno)
            elif section == ":root":
                self.root_line(key, tokens, lineno)
            elif section == ":bonedata":
                bone = self.bonedata_line(bone, key, tokens, lineno)
            elif section == ":hierarchy":
                if key == "begin":
                    in_hierarchy_block = True
                elif key == "end":
                    in_hierarchy_block = False
                elif not in_hierarchy_block:
                    raise self.fail("hierarchy line outside begin ... end", lineno)
                else:
                    self.hierarchy_line(tokens, lineno)
            elif section is None:
                raise self.fail(
                    f"expected an ASF keyword line (':version', ':units' ...), got {line[:40]!r}",
                    lineno,
                )
            # other sections (:documentation, :skin, :version ...) carry nothing we need
        last = lineno
        if bone is not None:
            raise self.fail(f"bone {bone.get('name', '?')!r}: 'end' expected", last)
        for required in (":root", ":bonedata", ":hierarchy"):
            if required not in self.sections:
                raise self.fail(f"no {required} section", last)
        return self.build(last)

    def unit_line(self, tokens: list[str], lineno: int) -> None:
        if len(tokens) < 2:
            raise self.fail(f"units line {' '.join(tokens)!r}: expected a name and a value", lineno)
        key, value = tokens[0].lower(), tokens[1].lower()
        if key == "length":
            length = self.number(value, "units length", lineno)
            if not _MIN_LENGTH_UNIT <= length <= _MAX_LENGTH_UNIT:
                raise self.fail(
                    f"units length must be positive, between {_MIN_LENGTH_UNIT:g} and "
                    f"{_MAX_LENGTH_UNIT:g} (file lengths are inches times it), got {value!r}",
                    lineno,
                )
        elif key == "angle" and value not in ("deg", "rad"):
            raise self.fail(f"units angle: expected 'deg' or 'rad', got {value!r}", lineno)
        elif key == "mass":
            self.number(value, "units mass", lineno)
        self.units[key] = value

    def root_line(self, key: str, tokens: list[str], lineno: int) -> None:
        if key == "order":
            order = tuple(t.upper() for t in tokens[1:])
            bad = [t for t in order if t not in _ROOT_CHANNELS]
            if bad or len(set(order)) != len(order):
                raise self.fail(
                    f"root order: expected distinct channels among {' '.join(_ROOT_CHANNELS)}, "
                    f"got {' '.join(tokens[1:])!r}",
                    lineno,
                )
            self.root_order = order
        elif key == "axis":
            axis = _axis_order(tokens[1]) if len(tokens) > 1 else None
            if axis is None:
                raise self.fail(
                    f"root axis: expected an order such as XYZ, got {_quoted(tokens)}", lineno
                )
            self.root_axis = axis
        elif key == "orientation":
            self.root_orientation = self.vector(tokens[1:], "root orientation", lineno)
        elif key == "position":
            position = self.vector(tokens[1:], "root position", lineno)
            if any(position):
                self.diagnostics.append(
                    "the ASF root position is not zero; it is the rest placement and is not added "
                    "to the AMC root translation"
                )
        else:
            raise self.fail(f"unexpected root keyword {tokens[0]!r}", lineno)

    def bonedata_line(self, bone: dict | None, key: str, tokens: list[str], lineno: int):
        if key == "begin":
            if bone is not None:
                raise self.fail("'begin' inside a bone: 'end' expected first", lineno)
            return {"line": lineno}
        if bone is None:
            raise self.fail(f"bonedata line {tokens[0]!r} outside begin ... end", lineno)
        if key == "end":
            self.finish_bone(bone, lineno)
            return None
        if key == "name":
            if len(tokens) < 2:
                raise self.fail("bone name missing", lineno)
            problem = name_problem(tokens[1])
            if problem is not None:
                raise self.fail(f"bone name {tokens[1][:40]!r} {problem}", lineno)
            bone["name"] = tokens[1]
        elif key == "direction":
            bone["direction"] = self.vector(tokens[1:], "bone direction", lineno)
        elif key == "length":
            if len(tokens) < 2:
                raise self.fail("bone length: expected a number", lineno)
            length = self.number(tokens[1], "bone length", lineno)
            if length < 0:
                raise self.fail(f"bone length must not be negative, got {tokens[1]!r}", lineno)
            bone["length"] = length
        elif key == "axis":
            angles = self.vector(tokens[1:], "bone axis", lineno)
            order = _axis_order(tokens[4]) if len(tokens) > 4 else None
            if order is None:
                raise self.fail("bone axis: expected 3 angles and an order such as XYZ", lineno)
            bone["axis"] = angles
            bone["axis_order"] = order
        elif key == "dof":
            dofs = tuple(t.lower() for t in tokens[1:])
            bad = [t for t in dofs if t not in _BONE_DOFS]
            if bad or len(set(dofs)) != len(dofs):
                raise self.fail(
                    f"dof: expected distinct channels among {' '.join(_BONE_DOFS)}, "
                    f"got {' '.join(tokens[1:])!r}",
                    lineno,
                )
            bone["dofs"] = dofs
        # id, limits (and their continuation lines), bodymass, cofmass: not needed for FK
        return bone

    def finish_bone(self, bone: dict, lineno: int) -> None:
        for needed in ("name", "direction", "length", "axis"):
            if needed not in bone:
                label = bone.get("name", f"begun at line {bone['line']}")
                raise self.fail(f"bone {label!r} has no {needed}", lineno)
        name = bone["name"]
        if name in self.bones or name == "root":
            raise self.fail(f"bone name {name!r} is used twice", lineno)
        if len(self.bones) >= MAX_JOINTS - 1:  # the root is a joint too
            raise self.fail(f"the skeleton has more than {MAX_JOINTS - 1} bones", lineno)
        self.bones[name] = bone
        self.bone_lines[name] = bone["line"]

    def hierarchy_line(self, tokens: list[str], lineno: int) -> None:
        parent, kids = tokens[0], tokens[1:]
        if parent != "root" and parent not in self.bones:
            raise self.fail(f"hierarchy names unknown bone {parent!r}", lineno)
        for kid in kids:
            if kid not in self.bones:
                raise self.fail(f"hierarchy names unknown bone {kid!r}", lineno)
            if kid in self.parent_of:
                raise self.fail(f"bone {kid!r} is given two parents", lineno)
            self.parent_of[kid] = parent
            self.children.setdefault(parent, []).append(kid)

    def build(self, last: int) -> ASFSkeleton:
        order: list[str] = []
        frontier = ["root"]
        while frontier:  # breadth first: parents before children, no recursion
            nxt: list[str] = []
            for node in frontier:
                for kid in self.children.get(node, []):
                    order.append(kid)
                    nxt.append(kid)
            frontier = nxt
        reached = set(order)
        unreached = [b for b in self.bones if b not in reached]
        if unreached:
            raise self.fail(
                f"bones not connected to the root in :hierarchy: {', '.join(unreached[:10])}",
                self.bone_lines[unreached[0]],
            )
        if "length" not in self.units:
            self.diagnostics.append("no ':units length': lengths assumed to be inches")
        if "angle" not in self.units:
            self.diagnostics.append("no ':units angle': angles assumed to be degrees")
        angle_unit = self.units.get("angle", "deg")
        to_rad = np.pi / 180.0 if angle_unit == "deg" else 1.0
        root_order = self.root_order if self.root_order is not None else _ROOT_CHANNELS
        if self.root_order is None:
            self.diagnostics.append("no root 'order': assumed TX TY TZ RX RY RZ")
        bones = []
        for name in order:
            raw = self.bones[name]
            direction = np.asarray(raw["direction"], dtype=np.float64)
            norm = float(np.linalg.norm(direction))
            if norm > 0:
                direction = direction / norm
            bones.append(
                ASFBone(
                    name=name,
                    parent=self.parent_of[name],
                    direction=direction,
                    length=float(raw["length"]),
                    axis_rad=np.asarray(raw["axis"], dtype=np.float64) * to_rad,
                    axis_order=raw["axis_order"],
                    dofs=raw.get("dofs", ()),
                )
            )
        return ASFSkeleton(
            name=self.name,
            length_unit=float(self.units.get("length", "1.0")),
            angle_unit=angle_unit,
            root_order=root_order,
            root_axis_order=self.root_axis,
            root_orientation_rad=np.asarray(self.root_orientation, dtype=np.float64) * to_rad,
            bones=tuple(bones),
            diagnostics=tuple(self.diagnostics),
            path=self.where,
        )


def _quoted(tokens: list[str]) -> str:
    """Join the tokens of a line joined again, quoted, for a message."""
    return repr(" ".join(tokens))


# ----------------------------------------------------------------------------------------- AMC


def read_amc(
    data: bytes | str,
    skeleton: ASFSkeleton,
    *,
    path: str | None = None,
    fps: float | None = None,
    name: str | None = None,
) -> Motion:
    """Read an AMC motion against its ASF skeleton and run forward kinematics.

    Parameters
    ----------
    data : bytes or str
        The whole AMC file (bytes are decoded as Latin-1).
    skeleton : ASFSkeleton
        The skeleton from :func:`read_asf`.
    path : str, optional
        File name for error messages; ``"<bytes>"`` when not given.
    fps : float, optional
        Frame rate; :data:`DEFAULT_AMC_FPS` (a diagnostic) when not given.
    name : str, optional
        Clip name; the file name of ``path`` when not given.

    Returns
    -------
    Motion
        ``positions`` of shape (n_frames, 1 + n_bones, 3): the root, then each bone's start point,
        in metres, Y-up.

    Raises
    ------
    AMCParseError
        For malformed input or input that does not fit the skeleton, with ``path``, ``line`` and
        ``frame`` (the AMC's own frame number).
    ValueError
        When ``fps`` is not a number between 0.1 and 10,000.
    """
    where = path if path is not None else "<bytes>"
    diagnostics = list(skeleton.diagnostics)
    if fps is None:
        fps = DEFAULT_AMC_FPS
        diagnostics.append(f"AMC has no frame rate: {DEFAULT_AMC_FPS:g} fps assumed; pass fps=")
    else:
        fps = check_fps(fps)
    channels, angle_unit, frame_numbers, frame_lines = _parse_amc(data, skeleton, where)
    n_frames, n_joints = len(frame_numbers), 1 + len(skeleton.bones)
    positions = np.empty((n_frames, n_joints, 3))
    step = max(1, _FK_BATCH // n_joints)  # batches of frames keep the rotation matrices small
    with np.errstate(over="ignore", invalid="ignore"):  # a tiny length unit may overflow
        for first in range(0, n_frames, step):
            batch = {bone: values[first : first + step] for bone, values in channels.items()}
            positions[first : first + step] = _amc_forward_kinematics(skeleton, batch, angle_unit)
        positions *= _INCH_M / skeleton.length_unit
    names = ("root", *(b.name for b in skeleton.bones))
    bad = check_positions(positions)
    if bad is not None:
        row, joint, value = bad
        raise AMCParseError(
            f"frame {frame_numbers[row]}: joint {names[joint]!r}: {position_problem(value)}",
            path=where,
            line=frame_lines[row],
            frame=frame_numbers[row],
        )
    if name is None and path is not None and not path.startswith("<"):
        name = PurePath(path).name  # "<bytes>" is a placeholder, not a file name
    index = {n: i for i, n in enumerate(names)}
    parents = (-1, *(index[b.parent] for b in skeleton.bones))
    orders = {"root": skeleton.root_axis_order} | {
        b.name: "".join(a for a in b.axis_order if f"r{a.lower()}" in b.dofs)
        for b in skeleton.bones
    }
    return Motion(
        positions=positions,
        joint_names=names,
        parents=parents,
        fps=float(fps),
        format="amc",
        source_units=f"inch*{skeleton.length_unit:g}",
        up_axis="y",
        channel_orders=orders,
        diagnostics=tuple(diagnostics),
        name=name,
    )


def _iter_lines(data: bytes | str):
    """Yield the lines of a file (decoded as Latin-1) one at a time, any line ending."""
    text = data if isinstance(data, str) else bytes(data).decode("latin-1")
    text = text.replace("\r\n", "\n").replace("\r", "\n")
    n = len(text)
    pos = 0
    while pos <= n:
        stop = text.find("\n", pos)
        if stop < 0:
            stop = n
        yield text[pos:stop]
        pos = stop + 1


# complexity: the AMC frame grammar in one loop: a branch per line kind and its error
def _parse_amc(  # noqa: C901
    data: bytes | str, skeleton: ASFSkeleton, where: str
) -> tuple[dict[str, np.ndarray], str, list[int], list[int]]:
    """Parse an AMC's frames against its skeleton.

    Returns the channel values per bone (shape (n_frames, n_dofs) each), the angle unit, the
    frame numbers and the line of each frame number. Lines are read one at a time and the
    values converted every few thousand frames, and every count is checked against its bound
    (:mod:`kinemetric.io.limits`) as it grows.
    """
    width = {"root": len(skeleton.root_order)} | {b.name: len(b.dofs) for b in skeleton.bones}
    required = ["root", *(b.name for b in skeleton.bones if b.dofs)]
    values_per_frame = sum(width[b] for b in required)
    n_joints = 1 + len(skeleton.bones)
    max_frames = min(
        MAX_FRAMES, MAX_VALUES // max(values_per_frame, 1), MAX_JOINT_FRAMES // n_joints
    )
    pending: dict[str, list[str]] = {n: [] for n in width}  # tokens not yet converted
    converted: dict[str, list[np.ndarray]] = {n: [] for n in required}
    value_lines: dict[str, list[int]] = {n: [] for n in width}  # lines of the pending tokens
    angle_unit = skeleton.angle_unit
    frame: int | None = None
    frame_numbers: list[int] = []
    frame_lines: list[int] = []
    flushed = 0  # frames converted so far
    seen: set[str] = set()

    def check_complete(lineno: int) -> None:
        if frame is None:
            return
        for bone_name in required:
            if bone_name not in seen:
                raise AMCParseError(
                    f"frame {frame}: bone {bone_name!r} is missing (every frame must give every "
                    "bone with dofs)",
                    path=where,
                    line=lineno,
                    frame=frame,
                )

    def flush() -> None:
        nonlocal flushed
        numbers = frame_numbers[flushed:]
        for bone_name in required:
            tokens = pending[bone_name]
            array = _amc_values(tokens, bone_name, width[bone_name], value_lines[bone_name],
                                numbers, where)  # fmt: skip
            converted[bone_name].append(array.reshape(len(numbers), width[bone_name]))
            tokens.clear()
            value_lines[bone_name].clear()
        flushed = len(frame_numbers)

    lineno = 0
    for raw in _iter_lines(data):
        lineno += 1
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith(":"):
            if frame is not None:
                raise AMCParseError(
                    f"keyword {line[:30]!r} after the first frame", path=where, line=lineno
                )
            keyword = line.split()[0].upper()
            if keyword == ":DEGREES":
                angle_unit = "deg"
            elif keyword == ":RADIANS":
                angle_unit = "rad"
            continue
        if line.isascii() and line.isdigit():
            if len(line) > 18:
                raise AMCParseError(
                    f"frame number {line[:20]}... is too large", path=where, line=lineno
                )
            number = int(line)
            check_complete(lineno)
            if frame is not None and number != frame + 1:
                kind = "repeats" if number <= frame else "skips ahead"
                raise AMCParseError(
                    f"frame number {number} {kind} after frame {frame}: expected {frame + 1}",
                    path=where,
                    line=lineno,
                    frame=number,
                )
            if len(frame_numbers) >= max_frames:
                raise AMCParseError(
                    f"frame {number}: more than {max_frames} frames; a clip may have at most "
                    f"{MAX_FRAMES} frames, {MAX_VALUES} values and {MAX_JOINT_FRAMES} joint "
                    f"positions ({values_per_frame} values and {n_joints} joints per frame here)",
                    path=where,
                    line=lineno,
                    frame=number,
                )
            if len(frame_numbers) - flushed >= _BATCH_FRAMES:
                flush()
            frame = number
            frame_numbers.append(number)
            frame_lines.append(lineno)
            seen = set()
            continue
        parts = line.split()
        bone_name = parts[0]
        if frame is None:
            raise AMCParseError(
                f"expected a frame number before bone line {bone_name[:30]!r}",
                path=where,
                line=lineno,
            )
        if bone_name not in width:
            raise AMCParseError(
                f"frame {frame}: unknown bone {bone_name[:30]!r} (not in the ASF skeleton)",
                path=where,
                line=lineno,
                frame=frame,
            )
        if bone_name in seen:
            raise AMCParseError(
                f"frame {frame}: bone {bone_name!r} given twice",
                path=where,
                line=lineno,
                frame=frame,
            )
        seen.add(bone_name)
        if len(parts) - 1 != width[bone_name]:
            raise AMCParseError(
                f"frame {frame}: bone {bone_name!r} expects {width[bone_name]} values, "
                f"got {len(parts) - 1}",
                path=where,
                line=lineno,
                frame=frame,
            )
        pending[bone_name].extend(parts[1:])
        value_lines[bone_name].append(lineno)
    check_complete(lineno)
    if frame is None:
        raise AMCParseError("no frames: expected a frame number line", path=where, line=lineno)
    flush()
    arrays = {
        bone_name: np.concatenate(parts) if len(parts) > 1 else parts[0]
        for bone_name, parts in converted.items()
    }
    return arrays, angle_unit, frame_numbers, frame_lines


def _amc_values(
    tokens: list[str],
    bone_name: str,
    n_dofs: int,
    lines: list[int],
    frame_numbers: list[int],
    where: str,
) -> np.ndarray:
    """Convert one bone's tokens of a batch of frames, or raise at the first bad one."""
    if bulk_numbers_ok(tokens):
        try:
            array = np.array(tokens, dtype=np.float64)
        except ValueError:
            pass
        else:
            if values_within_bounds(array):
                return array
    for k, tok in enumerate(tokens):
        problem = number_problem(tok, max_chars=None)
        if problem is None:
            continue
        row = k // n_dofs
        raise AMCParseError(
            f"frame {frame_numbers[row]}: bone {bone_name!r} value {k % n_dofs + 1} "
            f"{tok[:30]!r} {problem}",
            path=where,
            line=lines[row],
            frame=frame_numbers[row],
        )
    raise AMCParseError(f"bone {bone_name!r}: a value is not a number", path=where)


def _rotation_from_dofs(
    columns: dict[str, np.ndarray], order: str, n_frames: int, to_rad: float
) -> np.ndarray | None:
    """``E`` for the rotation dofs in ``columns`` (keys ``rx``...), order first-applied first."""
    if not any(f"r{a.lower()}" in columns for a in "XYZ"):
        return None
    applied_last_first = order[::-1]
    angles = np.zeros((n_frames, 3))
    for k, axis in enumerate(applied_last_first):
        column = columns.get(f"r{axis.lower()}")
        if column is not None:
            angles[:, k] = column * to_rad
    return euler_matrices(angles, applied_last_first)


def _amc_forward_kinematics(
    skeleton: ASFSkeleton, channels: dict[str, np.ndarray], angle_unit: str
) -> np.ndarray:
    to_rad = np.pi / 180.0 if angle_unit == "deg" else 1.0
    root_values = channels["root"]
    n_frames = root_values.shape[0]
    n_joints = 1 + len(skeleton.bones)
    starts = np.empty((n_frames, n_joints, 3))
    root_cols = {c.lower(): root_values[:, k] for k, c in enumerate(skeleton.root_order)}
    root_position = np.zeros((n_frames, 3))
    for k, axis in enumerate("xyz"):
        if f"t{axis}" in root_cols:
            root_position[:, k] = root_cols[f"t{axis}"]
    starts[:, 0] = root_position

    c_root = _orientation_matrix(skeleton.root_orientation_rad, skeleton.root_axis_order)
    e_root = _rotation_from_dofs(root_cols, skeleton.root_axis_order, n_frames, to_rad)
    identity = np.broadcast_to(np.eye(3), (n_frames, 3, 3))
    global_rot: dict[str, np.ndarray] = {
        "root": identity if e_root is None else c_root @ e_root @ c_root.T
    }
    ends: dict[str, np.ndarray] = {"root": root_position}
    for j, bone in enumerate(skeleton.bones, start=1):
        starts[:, j] = ends[bone.parent]
        parent_rot = global_rot[bone.parent]
        c = _orientation_matrix(bone.axis_rad, bone.axis_order)
        cols = {}
        if bone.dofs:
            bone_values = channels[bone.name]
            cols = {d: bone_values[:, k] for k, d in enumerate(bone.dofs)}
        e = _rotation_from_dofs(cols, bone.axis_order, n_frames, to_rad)
        rot = parent_rot if e is None else parent_rot @ (c @ e @ c.T)
        global_rot[bone.name] = rot
        length = bone.length + cols["l"] if "l" in cols else np.full(n_frames, bone.length)
        local = length[:, None] * bone.direction  # (n_frames, 3), rest bone in the parent frame
        if any(t in cols for t in ("tx", "ty", "tz")):
            t = np.stack([cols.get(a, np.zeros(n_frames)) for a in ("tx", "ty", "tz")], axis=1)
            local = local + t @ c.T
        ends[bone.name] = starts[:, j] + (rot @ local[..., None])[..., 0]
    return starts


def write_asf_amc(
    bones: Mapping[str, tuple[str, np.ndarray]],
    root_position: np.ndarray,
    root_rotation: np.ndarray,
    bone_rotations: Mapping[str, np.ndarray],
    *,
    axes_rad: Mapping[str, np.ndarray] | None = None,
    length_unit: float = 0.45,
    name: str = "motion",
    documentation: str = "",
    comment: str = "ASF written by kinemetric",
    asf_reference: str = "skeleton.asf",
) -> tuple[str, str]:
    """Write a bone hierarchy and its rotations as an ASF skeleton and an AMC motion.

    Parameters
    ----------
    bones : mapping of str to (str, ndarray of shape (3,))
        Bone name -> (parent bone or ``"root"``, the bone's rest vector in metres, global
        coordinates), parents before children: the ASF ``direction`` and ``length``.
    root_position : ndarray of shape (n_frames, 3)
        World position of the root in metres (the AMC ``TX TY TZ``).
    root_rotation : ndarray of shape (n_frames, 3, 3)
        World orientation of the root (the AMC ``RX RY RZ``, axis order ``XYZ``).
    bone_rotations : mapping of str to ndarray of shape (n_frames, 3, 3)
        Local rotation ``L`` of each bone that rotates (``dof rx ry rz``), in global axes at
        rest; a bone not listed has no dofs (its parent carries it).
    axes_rad : mapping of str to ndarray of shape (3,), optional
        The ``axis`` angles (about X, Y, Z, order ``XYZ``) of each bone's local frame ``C``,
        radians; zero for a bone not listed. The AMC angles are those of ``C^-1 L C``.
    length_unit : float, default 0.45
        The ``:units length`` value: file lengths are inches times it (0.45 as HDM05).
    name : str, default "motion"
        The skeleton's ``:name``.
    documentation : str, default ""
        The ``:documentation`` line.
    comment : str, default "ASF written by kinemetric"
        The ASF's first line, after ``#``.
    asf_reference : str, default "skeleton.asf"
        The skeleton the AMC's ``#!OML:ASF`` line names.

    Returns
    -------
    asf_text, amc_text : str
        ``:units angle deg``, every dof limited to (-180, 180); AMC ``:FULLY-SPECIFIED`` and
        ``:DEGREES``, frames from 1, nine decimals.

    Raises
    ------
    ValueError
        For ``length_unit <= 0``, or a bone of zero length.
    """
    from scipy.spatial.transform import Rotation  # lazy: the readers never need it

    if not length_unit > 0:
        raise ValueError(f"length_unit={length_unit} must be > 0")
    to_file = length_unit / _INCH_M  # metres -> file length units
    axes = axes_rad or {}
    asf = [
        f"# {comment}",
        ":version 1.10",
        f":name {name}",
        ":units",
        "  mass 1.0",
        f"  length {length_unit:.10g}",
        "  angle deg",
        ":documentation",
        f"  {documentation}",
        ":root",
        "   order TX TY TZ RX RY RZ",
        "   axis XYZ",
        "   position 0 0 0",
        "   orientation 0 0 0",
        ":bonedata",
    ]
    for i, (bone, (_, vector)) in enumerate(bones.items(), start=1):
        length = float(np.linalg.norm(vector))
        if not length > 0:
            raise ValueError(f"bone {bone!r} has zero length")
        direction = vector / length
        ax = np.rad2deg(axes.get(bone, np.zeros(3)))
        asf += [
            "  begin",
            f"     id {i}",
            f"     name {bone}",
            f"     direction {direction[0]:.12f} {direction[1]:.12f} {direction[2]:.12f}",
            f"     length {length * to_file:.12f}",
            f"     axis {ax[0]:.12f} {ax[1]:.12f} {ax[2]:.12f} XYZ",
        ]
        if bone in bone_rotations:
            asf += ["     dof rx ry rz", "     limits (-180.0 180.0)", "     (-180.0 180.0)"]
            asf += ["     (-180.0 180.0)"]
        asf.append("  end")
    asf.append(":hierarchy")
    asf.append("  begin")
    kids: dict[str, list[str]] = {"root": []}
    for bone, (parent, _) in bones.items():
        kids.setdefault(parent, []).append(bone)
    for parent in ["root", *bones]:
        if kids.get(parent):
            asf.append(f"    {parent} {' '.join(kids[parent])}")
    asf.append("  end")

    root_t = root_position * to_file
    root_r = np.rad2deg(euler_angles(root_rotation, "xyz"))
    per_bone = {}
    for bone in bones:
        if bone not in bone_rotations:
            continue
        c = Rotation.from_euler("xyz", axes.get(bone, np.zeros(3))).as_matrix()
        local = np.swapaxes(c, 0, 1)[None] @ bone_rotations[bone] @ c[None]  # C^-1 L C
        per_bone[bone] = np.rad2deg(euler_angles(local, "xyz"))
    amc = [f"#!OML:ASF {asf_reference}", ":FULLY-SPECIFIED", ":DEGREES"]
    for f in range(len(root_position)):
        amc.append(str(f + 1))
        values = (*root_t[f], *root_r[f])
        amc.append("root " + " ".join(f"{v:.9f}" for v in values))
        for bone, angles in per_bone.items():
            amc.append(f"{bone} " + " ".join(f"{v:.9f}" for v in angles[f]))
    return "\n".join(asf) + "\n", "\n".join(amc) + "\n"
