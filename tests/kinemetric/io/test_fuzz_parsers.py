"""Hostile input: truncated and mutated files raise only parse errors, never hang or balloon."""

from __future__ import annotations

import contextlib
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kinemetric.errors import (
    AMCParseError,
    ASFParseError,
    BVHParseError,
    FormatError,
    MotionParseError,
)
from kinemetric.io import load_motion
from kinemetric.io.asfamc import read_amc, read_asf
from kinemetric.io.bvh import read_bvh
from kinemetric.io.sniff import sniff_format

from .helpers import BANDAI_DASH, HDM05_SQUAT, HDM05_SQUAT_ASF, TINY_AMC, TINY_ASF, TINY_BVH

pytestmark = pytest.mark.timeout(120)  # a hang is a failure, not a stuck run

FUZZ = settings(
    max_examples=150,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
TINY_SKELETON = read_asf(TINY_ASF)

# Tokens that parsers tend to trip on.
NASTY = ["", "nan", "inf", "-inf", "1e999", "-", "+", "{", "}", "JOINT", "End", "Site", "ROOT",
         "OFFSET", "CHANNELS", "MOTION", "Frames:", "999999999999999999999", "0", "-0", "1_0",
         "\u00b2", "\x00", "\xff", "root", "begin", "end", ":DEGREES", "\n", "\r",
         "7" * 5000]  # fmt: skip


@st.composite
def byte_mutations(draw, data: bytes) -> bytes:
    """Up to 6 replacements, insertions or deletions of a few bytes anywhere."""
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 6))):
        pos = draw(st.integers(0, max(len(out) - 1, 0)))
        kind = draw(st.sampled_from(["replace", "insert", "delete"]))
        chunk = draw(st.binary(min_size=1, max_size=4))
        if kind == "replace":
            out[pos : pos + len(chunk)] = chunk
        elif kind == "insert":
            out[pos:pos] = chunk
        else:
            del out[pos : pos + draw(st.integers(1, 16))]
    return bytes(out)


@st.composite
def token_mutations(draw, data: bytes) -> bytes:
    """Replace up to 4 whitespace-separated tokens with parser-hostile ones."""
    tokens = data.split(b" ")
    for _ in range(draw(st.integers(1, 4))):
        k = draw(st.integers(0, len(tokens) - 1))
        tokens[k] = draw(st.sampled_from(NASTY)).encode("utf-8")
    return b" ".join(tokens)


def check_bvh(data: bytes, path: str = "fuzz.bvh") -> None:
    try:
        read_bvh(data, path=path)
    except BVHParseError as err:
        assert err.path == path and err.line is not None, err


def check_asf(data: bytes, path: str = "fuzz.asf") -> None:
    try:
        read_asf(data, path=path)
    except ASFParseError as err:
        assert err.path == path and err.line is not None, err


def check_amc(data: bytes, skeleton, path: str = "fuzz.amc") -> None:
    try:
        read_amc(data, skeleton, path=path)
    except AMCParseError as err:
        assert err.path == path and (err.line is not None or err.frame is not None), err


# ---------------------------------------------------------------------------- tiny files


@FUZZ
@given(cut=st.integers(0, len(TINY_BVH)))
def test_truncated_tiny_bvh(cut):
    check_bvh(TINY_BVH[:cut])


@FUZZ
@given(data=byte_mutations(TINY_BVH))
def test_mutated_tiny_bvh(data):
    check_bvh(data)


@FUZZ
@given(data=token_mutations(TINY_BVH))
def test_token_mutated_tiny_bvh(data):
    check_bvh(data)


@FUZZ
@given(cut=st.integers(0, len(TINY_ASF)))
def test_truncated_tiny_asf(cut):
    check_asf(TINY_ASF[:cut])


@FUZZ
@given(data=st.one_of(byte_mutations(TINY_ASF), token_mutations(TINY_ASF)))
def test_mutated_tiny_asf(data):
    check_asf(data)


@FUZZ
@given(cut=st.integers(0, len(TINY_AMC)))
def test_truncated_tiny_amc(cut):
    check_amc(TINY_AMC[:cut], TINY_SKELETON)


@FUZZ
@given(data=st.one_of(byte_mutations(TINY_AMC), token_mutations(TINY_AMC)))
def test_mutated_tiny_amc(data):
    check_amc(data, TINY_SKELETON)


@FUZZ
@given(data=st.one_of(st.binary(max_size=64), byte_mutations(TINY_BVH), byte_mutations(TINY_AMC)))
def test_sniff_and_load_raise_only_parse_errors(data):
    try:
        fmt = sniff_format(data, path="x")
    except FormatError as err:
        assert err.path == "x"
        return
    assert fmt in ("bvh", "amc", "asf", "c3d", "joints")
    skeleton = TINY_ASF if fmt == "amc" else None
    with contextlib.suppress(MotionParseError):  # anything else fails the property
        load_motion(data, skeleton=skeleton)


# ---------------------------------------------------------------------------- real files


@pytest.fixture(scope="module")
def real_bvh(mocap_dev: Path) -> bytes:
    return (mocap_dev / BANDAI_DASH).read_bytes()


@pytest.fixture(scope="module")
def real_asf(mocap_dev: Path) -> bytes:
    return (mocap_dev / HDM05_SQUAT_ASF).read_bytes()


@pytest.fixture(scope="module")
def real_amc(mocap_dev: Path) -> bytes:
    # The first 12 frames keep each example fast; mutations land anywhere in them.
    data = (mocap_dev / HDM05_SQUAT).read_bytes()
    return data[: data.index(b"\n13\n") + 1]


REAL = settings(FUZZ, max_examples=60)


@pytest.mark.realdata
@REAL
@given(fraction=st.floats(0, 1), mutate=st.booleans(), seed=st.randoms(use_true_random=False))
def test_truncated_and_mutated_real_bvh(real_bvh, fraction, mutate, seed):
    data = bytearray(real_bvh[: int(len(real_bvh) * fraction)])
    if mutate and data:
        for _ in range(seed.randint(1, 8)):
            data[seed.randrange(len(data))] = seed.randrange(256)
    check_bvh(bytes(data), path="dash.bvh")


@pytest.mark.realdata
@REAL
@given(fraction=st.floats(0, 1), mutate=st.booleans(), seed=st.randoms(use_true_random=False))
def test_truncated_and_mutated_real_asf_amc(real_asf, real_amc, fraction, mutate, seed):
    asf = bytearray(real_asf)
    amc = bytearray(real_amc[: int(len(real_amc) * fraction)])
    if mutate:
        for target in (asf, amc):
            for _ in range(seed.randint(0, 4)):
                if target:
                    target[seed.randrange(len(target))] = seed.choice(b" \n0.-9:#xe")
    try:
        skeleton = read_asf(bytes(asf), path="HDM_bd.asf")
    except ASFParseError as err:
        assert err.line is not None
        return
    check_amc(bytes(amc), skeleton, path="squat.amc")


# ------------------------------------------------------------------------- memory claims


def _peak_bytes(fn) -> int:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def _raises_parse_error(fn):
    def run():
        with pytest.raises(MotionParseError):
            fn()

    return run


def test_frame_count_claim_does_not_allocate():
    data = TINY_BVH.replace(b"Frames: 3", b"Frames: 1000000000")
    assert _peak_bytes(_raises_parse_error(lambda: read_bvh(data))) < 1_000_000


def test_channel_count_claim_does_not_allocate():
    data = TINY_BVH.replace(b"CHANNELS 3 Xrotation Yrotation Zrotation", b"CHANNELS 1000000")
    assert _peak_bytes(_raises_parse_error(lambda: read_bvh(data))) < 1_000_000


def test_amc_frame_number_claims_do_not_allocate():
    data = TINY_AMC.replace(b"\n1\n", b"\n1000000000\n").replace(b"\n2\n", b"\n1000000001\n")
    data = data.replace(b"\n3\n", b"\n1000000002\n")
    peak = _peak_bytes(lambda: read_amc(data, TINY_SKELETON))
    assert peak < 1_000_000


def test_many_nested_joints_cost_what_their_bytes_justify():
    n_joints = 1_500  # a chain this deep breaks any recursive parser; the cost per joint is fixed
    head = "HIERARCHY\n" + "".join(
        f"{'ROOT' if k == 0 else 'JOINT'} j{k}\n{{\nOFFSET 0 1 0\nCHANNELS 1 Zrotation\n"
        for k in range(n_joints)
    )
    text = head + "}\n" * n_joints + f"MOTION\nFrames: 1\nFrame Time: 0.1\n{' 0' * n_joints}\n"
    data = text.encode()
    result = {}

    def parse():
        result["motion"] = read_bvh(data, units="m", up_axis="y")

    peak = _peak_bytes(parse)
    assert result["motion"].n_joints == n_joints  # deep nesting: no recursion limit
    # About 21 bytes per input byte here (tokens, joint records, FK arrays), whatever the depth.
    assert peak < 40 * len(data), (peak, len(data))


@pytest.mark.realdata
def test_real_files_cost_a_small_multiple_of_their_size(mocap_dev, real_asf):
    bvh = (mocap_dev / "bandai_namco/walk/dataset-1_walk_not-confident_001.bvh").read_bytes()
    amc = (mocap_dev / HDM05_SQUAT).read_bytes()
    skeleton = read_asf(real_asf)
    # Measured: about 12x for this 0.6 MB BVH and 10x for the AMC.
    assert _peak_bytes(lambda: read_bvh(bvh)) < 25 * len(bvh) + 1_000_000
    assert _peak_bytes(lambda: read_amc(amc, skeleton)) < 25 * len(amc) + 1_000_000


def test_many_asf_bones_cost_what_their_bytes_justify():
    n_bones = 1_200  # deeper than the recursion limit: the reader must not recurse
    bones = "".join(
        f"begin\nid {k}\nname b{k}\ndirection 0 1 0\nlength 1\naxis 0 0 0 XYZ\ndof rx\nend\n"
        for k in range(n_bones)
    )
    links = "root b0\n" + "".join(f"b{k} b{k + 1}\n" for k in range(n_bones - 1))
    asf = (
        f":units\nlength 1\nangle deg\n:root\norder TX TY TZ RX RY RZ\naxis XYZ\n:bonedata\n{bones}"
    )
    asf += f":hierarchy\nbegin\n{links}end\n"
    frame = "1\nroot 0 0 0 0 0 0\n" + "".join(f"b{k} 1\n" for k in range(n_bones))
    result = {}

    def parse():
        result["motion"] = read_amc(frame.encode(), read_asf(asf.encode()), fps=30)

    peak = _peak_bytes(parse)
    motion = result["motion"]
    assert motion.n_joints == n_bones + 1
    # A chain of 1-inch bones, each bent 1 degree more about x: the last joint sits at
    # sum over m of 1 inch * (0, cos m deg, sin m deg), m = 1 .. n_bones - 1.
    m = np.deg2rad(np.arange(1, n_bones))
    expected = 0.0254 * np.array([0.0, np.cos(m).sum(), np.sin(m).sum()])
    np.testing.assert_allclose(motion.positions[0, -1], expected, atol=1e-9)
    assert peak < 60 * (len(asf) + len(frame)), peak
