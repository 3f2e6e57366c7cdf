"""Every reader bounds what it accepts (kinemetric.io.limits): one test per class of bad input.

Each class is parametrised over crafted values (huge, tiny, non-finite, NUL, deep, repeated) and
over the readers, and every refusal must be the reader's own ``MotionParseError`` subclass with
the file name and a place (line, or frame where a file has no lines), never a bare Python
exception, an ``inf`` duration or a stored control character.
"""

from __future__ import annotations

import io
import json
import struct
import time
import tracemalloc
import zlib

import numpy as np
import pytest

from kinemetric.errors import (
    AMCParseError,
    ASFParseError,
    BVHParseError,
    C3DParseError,
    FormatError,
    JointArrayParseError,
)
from kinemetric.io import load_motion, sniff_format
from kinemetric.io.asfamc import read_amc, read_asf
from kinemetric.io.bvh import read_bvh
from kinemetric.io.c3d import read_c3d
from kinemetric.io.joints import read_joint_array
from kinemetric.io.limits import MAX_ABS_POSITION_M, MAX_FPS, MAX_JOINTS, MIN_FPS

from .helpers import TINY_AMC, TINY_ASF, TINY_BVH
from .synth_files import STANDING_PIG, moving, write_c3d

pytestmark = pytest.mark.timeout(60)

BVH = TINY_BVH.decode()
ASF = TINY_ASF.decode("latin-1")
AMC = TINY_AMC.decode("latin-1")
SKELETON = read_asf(TINY_ASF, path="tiny.asf")


def _line_of(text: str, fragment: str) -> int:
    return text[: text.index(fragment)].count("\n") + 1


def _raises(error, fn, *, path: str, place: str = "line"):
    """Run ``fn``; it must raise ``error`` (only) with ``path`` and the place set."""
    with pytest.raises(error) as info:
        fn()
    err = info.value
    assert err.path == path, err
    if place == "line":
        assert err.line is not None, err
    elif place == "frame":
        assert err.frame is not None, err
    elif place == "line or frame":
        assert err.line is not None or err.frame is not None, err
    assert str(err).startswith(path), err
    return err


def _json(positions="[[[0,0,0],[0,1,0]],[[0,0,0],[0,1,1]]]", names='["a","b"]',
          parents="[-1,0]", fps="30") -> bytes:  # fmt: skip
    return (
        f'{{"positions": {positions}, "joint_names": {names}, "parents": {parents}, "fps": {fps}}}'
    ).encode()


def _npz(positions=None, names=("a", "b"), parents=(-1, 0), fps=30.0) -> bytes:
    if positions is None:
        positions = np.array([[[0, 0, 0], [0, 1, 0]], [[0, 0, 0], [0, 1, 1]]], dtype=float)
    buf = io.BytesIO()
    np.savez(buf, positions=positions, joint_names=np.asarray(names, dtype=str),
             parents=np.asarray(parents, dtype=np.int64), fps=np.float64(fps))  # fmt: skip
    return buf.getvalue()


# ------------------------------------------------------------- numbers: the strict grammar

BAD_NUMBERS = [
    "1_0",  # Python's float() takes underscores: 'Frame Time: 0.0_3' was 33.3 fps
    "0.0_3",
    "inf",
    "-inf",
    "nan",
    "NaN",
    "Infinity",
    "0x1p3",  # hex float
    "\u0663",  # Arabic-Indic digit three: float() reads 3.0
    "\uff11\uff12",  # full-width 12
    "1e999",  # overflows to inf
    "1e200",  # finite, but beyond any file value
    "-2e9",
    "1" * 65,  # longer than any number a file writes
    "1.2.3",
    "--1",
]


@pytest.mark.parametrize("token", BAD_NUMBERS)
@pytest.mark.parametrize(
    ("where", "old", "new"),
    [
        ("bvh channel value", "10 92 -4", "10 {} -4"),
        ("bvh offset", "OFFSET 0 20 0", "OFFSET 0 {} 0"),
        ("bvh frame time", "Frame Time: 0.04", "Frame Time: {}"),
    ],
)
def test_bvh_numbers_follow_the_strict_grammar(where, old, new, token):
    text = BVH.replace(old, new.format(token))
    err = _raises(BVHParseError, lambda: read_bvh(text.encode(), path="t.bvh"), path="t.bvh")
    assert err.line == _line_of(text, new.format(token)), err


@pytest.mark.parametrize("token", BAD_NUMBERS)
@pytest.mark.parametrize(
    ("old", "new"),
    [
        ("length 9", "length {}"),
        ("direction 0 1 0", "direction 0 {} 0"),
        ("length 0.45", "length {}"),
    ],  # fmt: skip
)
def test_asf_numbers_follow_the_strict_grammar(old, new, token):
    text = ASF.replace(old, new.format(token), 1)
    data = text.encode("utf-8")
    err = _raises(ASFParseError, lambda: read_asf(data, path="t.asf"), path="t.asf")
    assert err.line == _line_of(text, new.format(token)), err


@pytest.mark.parametrize("token", BAD_NUMBERS)
def test_amc_numbers_follow_the_strict_grammar(token):
    text = AMC.replace("head 20", f"head {token}")
    data = text.encode("utf-8")
    err = _raises(AMCParseError, lambda: read_amc(data, SKELETON, path="t.amc"), path="t.amc")
    assert err.line == _line_of(text, f"head {token}") and err.frame == 2, err


@pytest.mark.parametrize(
    ("token", "place"),
    [
        ("NaN", "line"),
        ("Infinity", "line"),
        ("-Infinity", "line"),
        ("1_0", "line"),
        ("0x10", "line"),
        ("1" * 5000, "line"),  # int() raised a bare ValueError past 4300 digits
        ("1e999", "frame"),
        ("1" * 400, "frame"),
        ("1e200", "frame"),
    ],  # fmt: skip
)
def test_json_numbers_follow_the_strict_grammar(token, place):
    data = _json(positions=f"[[[0,0,0],[0,1,0]],[[0,0,0],[0,{token},1]]]")
    err = _raises(
        JointArrayParseError, lambda: read_joint_array(data, path="t.json"), path="t.json",
        place=place,
    )  # fmt: skip
    assert err.line == 1 and err.column is not None if place == "line" else err.frame == 1, err


@pytest.mark.parametrize("token", ["+5", "1.", ".5", "-.5e-3", "1E+2", "007"])
def test_plain_decimal_numbers_are_accepted(token):
    text = BVH.replace("10 92 -4", f"10 {token} -4")
    motion = read_bvh(text.encode(), units="cm")
    assert motion.n_frames == 3 and np.isfinite(motion.positions).all()


# ------------------------------------------------------------------------- frame rates


@pytest.mark.parametrize("frame_time", ["1e-310", "5e-324", "1e308", "0.00001", "11", "0", "-0.04"])
def test_bvh_frame_time_outside_the_range_is_refused(frame_time):
    text = BVH.replace("Frame Time: 0.04", f"Frame Time: {frame_time}")
    err = _raises(BVHParseError, lambda: read_bvh(text.encode(), path="t.bvh"), path="t.bvh")
    assert err.line == _line_of(text, "Frame Time:") and "fps" in err.message, err


@pytest.mark.parametrize(("frame_time", "fps"), [("0.0001", MAX_FPS), ("10", MIN_FPS)])
def test_bvh_frame_rate_at_the_bounds_is_accepted_with_a_finite_duration(frame_time, fps):
    motion = read_bvh(BVH.replace("Frame Time: 0.04", f"Frame Time: {frame_time}").encode())
    assert motion.fps == pytest.approx(fps) and np.isfinite(motion.duration_s)


BAD_FPS = [5e-324, 1e-310, 0.05, 0.0, -30.0, 20_000.0, 1e308, float("inf"), float("nan")]


@pytest.mark.parametrize("fps", BAD_FPS)
def test_caller_frame_rate_outside_the_range_is_a_value_error(fps):
    with pytest.raises(ValueError, match="between 0.1 and 10000 fps"):
        read_amc(TINY_AMC, SKELETON, fps=fps)
    with pytest.raises(ValueError, match="between 0.1 and 10000 fps"):
        load_motion(TINY_BVH, fps=fps)


@pytest.mark.parametrize("fps", [*(repr(v) for v in BAD_FPS[:7]), "10" + "0" * 30])
def test_joint_array_frame_rate_outside_the_range_is_refused(fps):
    data = _json(fps=fps)
    err = _raises(
        JointArrayParseError, lambda: read_joint_array(data, path="t.json"), path="t.json",
        place="none",
    )  # fmt: skip
    assert "between 0.1 and 10000 fps" in err.message, err
    value = float(fps)
    err = _raises(
        JointArrayParseError, lambda: read_joint_array(_npz(fps=value), path="t.npz"),
        path="t.npz", place="none",
    )  # fmt: skip
    assert "between 0.1 and 10000 fps" in err.message, err


@pytest.mark.parametrize("fps", [0.05, 20_000.0])
def test_c3d_frame_rate_outside_the_range_is_refused(fps):
    data = write_c3d(moving(STANDING_PIG, 3), fps=fps)
    err = _raises(C3DParseError, lambda: read_c3d(data, path="t.c3d"), path="t.c3d", place="none")
    assert "between 0.1 and 10000 fps" in err.message, err


# -------------------------------------------------------------------------- magnitudes


@pytest.mark.parametrize(
    ("old", "new", "units"),
    [
        ("10 92 -4", "9e8 92 -4", "m"),  # a root 900,000 km away in one frame
        ("10 92 -4", "9e8 92 -4", None),  # whatever unit is guessed
        ("OFFSET 0 20 0", "OFFSET 0 9e8 0", "cm"),
        ("OFFSET 10 0 0", "OFFSET -1e9 0 0", "m"),
    ],
)
def test_bvh_positions_beyond_a_million_metres_are_refused(old, new, units):
    text = BVH.replace(old, new)
    err = _raises(
        BVHParseError, lambda: read_bvh(text.encode(), path="t.bvh", units=units),
        path="t.bvh", place="line",
    )  # fmt: skip
    assert err.frame is not None and f"{MAX_ABS_POSITION_M:g} m" in err.message, err


@pytest.mark.parametrize(
    ("asf_old", "asf_new", "amc_old", "amc_new"),
    [
        ("length 9", "length 9e8", "", ""),
        ("length 0.45", "length 1e-6", "root 1 17.5 2", "root 1 9e8 2"),
        ("", "", "root 1 17.5 2", "root 1 -9e8 2"),
    ],
)
def test_amc_positions_beyond_a_million_metres_are_refused(asf_old, asf_new, amc_old, amc_new):
    skeleton = read_asf(ASF.replace(asf_old, asf_new, 1).encode() if asf_old else TINY_ASF)
    amc = AMC.replace(amc_old, amc_new).encode() if amc_old else TINY_AMC
    err = _raises(AMCParseError, lambda: read_amc(amc, skeleton, path="t.amc"), path="t.amc")
    assert err.frame is not None and f"{MAX_ABS_POSITION_M:g} m" in err.message, err


@pytest.mark.parametrize("length_unit", ["1e-7", "1e-300", "2e6", "0"])
def test_asf_length_unit_outside_its_range_is_refused(length_unit):
    data = ASF.replace("length 0.45", f"length {length_unit}", 1).encode()
    err = _raises(ASFParseError, lambda: read_asf(data, path="t.asf"), path="t.asf")
    assert err.line == _line_of(ASF, "length 0.45"), err


@pytest.mark.parametrize("value", ["1e200", "2e6", "-1.5e7", "1e300"])
def test_joint_array_positions_beyond_a_million_metres_are_refused(value):
    data = _json(positions=f"[[[0,0,0],[0,1,0]],[[0,0,0],[0,{value},1]]]")
    err = _raises(
        JointArrayParseError, lambda: read_joint_array(data, path="t.json"), path="t.json",
        place="frame",
    )  # fmt: skip
    assert err.frame == 1 and f"{MAX_ABS_POSITION_M:g} m" in err.message, err
    positions = np.zeros((2, 2, 3))
    positions[1, 1, 1] = float(value)
    err = _raises(
        JointArrayParseError, lambda: read_joint_array(_npz(positions), path="t.npz"),
        path="t.npz", place="frame",
    )  # fmt: skip
    assert err.frame == 1, err


@pytest.mark.parametrize("value_m", [2e6, 1e30])
def test_c3d_markers_beyond_a_million_metres_are_refused(value_m):
    trajectories = moving(STANDING_PIG, 5)
    trajectories["LFHD"] = trajectories["LFHD"].copy()
    trajectories["LFHD"][3, 0] = value_m
    data = write_c3d(trajectories)
    err = _raises(C3DParseError, lambda: read_c3d(data, path="t.c3d"), path="t.c3d", place="frame")
    assert err.frame == 3 and "LFHD" in err.message, err


# ------------------------------------------------------------------------------- names

BAD_NAMES = ["Sp\x00ine", "Spine\x1b[31m", "Sp\x7fine", "Spine\u202e", "Sp\u200bine", "S" * 300]


@pytest.mark.parametrize("name", BAD_NAMES)
def test_bvh_joint_names_with_control_characters_are_refused(name):
    text = BVH.replace("JOINT Spine", f"JOINT {name}")
    err = _raises(BVHParseError, lambda: read_bvh(text.encode(), path="t.bvh"), path="t.bvh")
    assert err.line == _line_of(BVH, "JOINT Spine"), err
    assert "\x00" not in str(err) and "\x1b" not in str(err)


@pytest.mark.parametrize("name", BAD_NAMES)
def test_asf_bone_names_with_control_characters_are_refused(name):
    data = ASF.replace("name head", f"name {name}").encode("utf-8")
    err = _raises(ASFParseError, lambda: read_asf(data, path="t.asf"), path="t.asf")
    assert err.line == _line_of(ASF, "name head"), err


@pytest.mark.parametrize("name", BAD_NAMES)
def test_joint_array_names_with_control_characters_are_refused(name):
    data = _json(names=json.dumps(["a", name]))
    err = _raises(
        JointArrayParseError, lambda: read_joint_array(data, path="t.json"), path="t.json",
        place="none",
    )  # fmt: skip
    assert "name 1" in err.message, err
    with pytest.raises(JointArrayParseError, match="name 1"):
        read_joint_array(_npz(names=("a", name)), path="t.npz")


@pytest.mark.parametrize("bad", ["EX\x00TRA", "EX\x1bTRA", "EX\x7fTRA"])
def test_c3d_labels_with_control_characters_are_replaced(bad):
    trajectories = moving(STANDING_PIG, 3)
    del trajectories["LFHD"]  # so that the error lists the labels
    trajectories[bad] = trajectories["RFHD"]
    data = write_c3d(trajectories)
    err = _raises(C3DParseError, lambda: read_c3d(data, path="t.c3d"), path="t.c3d", place="none")
    assert "EX\ufffdTRA" in err.message and bad not in err.message, err


def test_c3d_labels_padded_with_nul_still_match():
    trajectories = moving(STANDING_PIG, 3)
    trajectories["LFHD\x00\x00"] = trajectories.pop("LFHD")
    motion = read_c3d(write_c3d(trajectories))
    assert motion.n_frames == 3 and all(note.isprintable() for note in motion.diagnostics)


# ------------------------------------------------------------------- counts and nesting


def _fast_and_small(fn, error, *, seconds=5.0, peak_bytes=64 << 20):
    """``fn`` raises ``error`` within ``seconds``, and under ``peak_bytes`` traced memory.

    The inputs are at most 20 MB of text; before the bounds, the 100k-joint BVH and the
    2000-bone AMC built arrays of hundreds of MB, and the JSON and NPZ cases raised bare
    ``ValueError``/``OverflowError`` or allocated the claimed shape.
    """
    start = time.perf_counter()
    with pytest.raises(error) as info:
        fn()
    assert time.perf_counter() - start < seconds
    tracemalloc.start()  # tracing slows allocation down several times: measured on its own
    try:
        with pytest.raises(error):
            fn()
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < peak_bytes, peak
    return info.value


def _nested_bvh(depth: int) -> bytes:
    joints = "".join(f"JOINT j{k}\n{{\nOFFSET 0 1 0\nCHANNELS 1 Zrotation\n" for k in range(depth))
    text = "HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\nCHANNELS 1 Zrotation\n" + joints
    text += "}\n" * (depth + 1) + "MOTION\nFrames: 1\nFrame Time: 0.1\n" + "0 " * (depth + 1)
    return text.encode()


def _many_end_sites(n: int) -> bytes:
    sites = "End Site\n{\nOFFSET 0 1 0\n}\n" * n
    text = f"HIERARCHY\nROOT r\n{{\nOFFSET 0 0 0\nCHANNELS 1 Zrotation\n{sites}}}\n"
    return (text + "MOTION\nFrames: 1\nFrame Time: 0.1\n0\n").encode()


def _asf_chain(n_bones: int, *, dof: str = "dof rx") -> str:
    bones = "".join(
        f"begin\nname b{k}\ndirection 0 1 0\nlength 1\naxis 0 0 0 XYZ\n{dof}\nend\n"
        for k in range(n_bones)
    )
    links = "root b0\n" + "".join(f"b{k} b{k + 1}\n" for k in range(n_bones - 1))
    return (
        ":units\nlength 1\nangle deg\n:root\norder TX TY TZ RX RY RZ\naxis XYZ\n:bonedata\n"
        f"{bones}:hierarchy\nbegin\n{links}end\n"
    )


def _read(reader, data, **kwargs):
    return lambda: reader(data, path="p", **kwargs)


# name, error, build: build() makes the input (not timed) and returns the call to time.
HUGE = [
    ("bvh 100k nested joints", BVHParseError, lambda: _read(read_bvh, _nested_bvh(100_000))),
    ("bvh 5000 End Sites", BVHParseError, lambda: _read(read_bvh, _many_end_sites(5000))),
    (
        "bvh Frames: 10**12",
        BVHParseError,
        lambda: _read(read_bvh, TINY_BVH.replace(b"Frames: 3", b"Frames: 1000000000000")),
    ),
    (
        "bvh 10 million words of hierarchy",
        BVHParseError,
        lambda: _read(
            read_bvh, b"HIERARCHY\nROOT r\n{\n" + b"{ " * 10_000_000 + b"\nMOTION\nFrames: 1\n"
        ),
    ),
    ("asf 3000 bones", ASFParseError, lambda: _read(read_asf, _asf_chain(3000).encode())),
    (
        "amc 2000 bones x 6000 frames",
        AMCParseError,
        lambda: _read(
            read_amc,
            "".join(f"{k}\nroot 0 0 0 0 0 0\n" for k in range(1, 6001)).encode(),
            skeleton=read_asf(_asf_chain(2000, dof="").encode()),
        ),
    ),
    (
        "json nested 10k deep",
        JointArrayParseError,
        lambda: _read(read_joint_array, _json(positions="[" * 10_000 + "]" * 10_000)),
    ),
    (
        "json nested 500 deep",
        JointArrayParseError,
        lambda: _read(read_joint_array, _json(positions="[" * 500 + "0" + "]" * 500)),
    ),
    (
        "json 5000-digit parent",
        JointArrayParseError,
        lambda: _read(read_joint_array, _json(parents="[-1," + "1" * 5000 + "]")),
    ),
    (
        "json parent 2**63",
        JointArrayParseError,
        lambda: _read(read_joint_array, _json(parents=f"[-1,{2**63}]")),
    ),
    (
        "json parent -2**63-1",
        JointArrayParseError,
        lambda: _read(read_joint_array, _json(parents=f"[{-(2**63) - 1},0]")),
    ),
    (
        "json 3 million values",
        JointArrayParseError,
        lambda: _read(read_joint_array, _json(positions="[" + "0," * 3_000_001 + "0]")),
    ),
    (
        "npz 2 million frames",
        JointArrayParseError,
        lambda: _read(read_joint_array, _npz(np.zeros((2_000_000, 2, 3), dtype=np.float16))),
    ),
    (
        "npz 3000 joints",
        JointArrayParseError,
        lambda: _read(
            read_joint_array,
            _npz(np.zeros((1, 3000, 3)), [f"j{k}" for k in range(3000)], [-1] * 3000),
        ),
    ),
]


@pytest.mark.parametrize(("name", "error", "build"), HUGE, ids=[case[0] for case in HUGE])
def test_huge_counts_and_deep_nesting_fail_fast_with_a_parse_error(name, error, build):
    err = _fast_and_small(build(), error)
    assert err.path == "p", err


def test_asf_hierarchy_loop_is_refused():
    text = ASF.replace("root lowerback lfemur", "root lfemur").replace(
        "lowerback head", "lowerback head\n    head lowerback"
    )
    err = _raises(ASFParseError, lambda: read_asf(text.encode(), path="t.asf"), path="t.asf")
    assert "not connected to the root" in err.message, err


def test_the_joint_limit_is_what_the_bvh_reader_allows():
    assert read_bvh(_nested_bvh(MAX_JOINTS - 1), units="m").n_joints == MAX_JOINTS
    with pytest.raises(BVHParseError, match=f"more than {MAX_JOINTS} joints"):
        read_bvh(_nested_bvh(MAX_JOINTS))


# ------------------------------------------------------------------- sniffing binaries


def _png(width: int = 300, height: int = 300, seed: int = 0) -> bytes:
    """A real PNG of random pixels (its byte 1 is 'P', 0x50)."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        crc = zlib.crc32(kind + body) & 0xFFFFFFFF
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", crc)

    rng = np.random.default_rng(seed)
    rows = b"".join(b"\x00" + rng.bytes(width * 3) for _ in range(height))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(rows))
            + chunk(b"IEND", b""))  # fmt: skip


def _gzip() -> bytes:
    import gzip

    return gzip.compress(np.random.default_rng(1).bytes(100_000))


BINARIES = {
    "small png": _png(8, 8),
    "large png": _png(),  # large enough that its byte 0 (0x89) points inside the file
    "jpeg": b"\xff\xd8\xff\xe0\x00\x10JFIF\x00" + np.random.default_rng(2).bytes(90_000),
    "pdf": b"%PDF-1.4\n%\xe2\xe3\xcf\xd3\n" + np.random.default_rng(3).bytes(90_000),
    "elf": b"\x7fELF\x02\x01\x01" + bytes(9) + np.random.default_rng(4).bytes(90_000),
    "gzip": _gzip(),
    "zip": b"PK\x03\x04" + np.random.default_rng(5).bytes(4000),
    **{
        f"random with 0x50 at byte 1, seed {seed}": bytes([2 + seed % 7, 0x50])
        + np.random.default_rng(seed).bytes(8190)
        for seed in range(40)
    },
}


@pytest.mark.parametrize("name", list(BINARIES))
def test_arbitrary_binaries_are_an_unknown_format(name):
    with pytest.raises(FormatError):
        sniff_format(BINARIES[name], path=name)


def test_a_c3d_whose_parameter_header_is_broken_is_not_sniffed_as_c3d():
    data = bytearray(write_c3d(moving(STANDING_PIG, 3)))
    assert sniff_format(bytes(data)) == "c3d"
    start = (data[0] - 1) * 512
    for offset, value in ((3, 0x00), (2, 0x00)):  # processor type, then parameter block count
        broken = bytearray(data)
        broken[start + offset] = value
        with pytest.raises(FormatError):
            sniff_format(bytes(broken))
