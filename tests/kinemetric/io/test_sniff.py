"""Format sniffing by content."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest

from kinemetric.errors import FormatError
from kinemetric.io.joints import write_joint_array_json, write_joint_array_npz
from kinemetric.io.motion import Motion
from kinemetric.io.sniff import sniff_format

from .helpers import TINY_AMC, TINY_ASF, TINY_BVH
from .synth_files import STANDING_PIG, moving, write_c3d

MOTION = Motion(np.zeros((2, 2, 3)), ("a", "b"), (-1, 0), 30.0, "joints")


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        (TINY_BVH, "bvh"),
        (b"\xef\xbb\xbf  \r\nHIERARCHY\r\nROOT x", "bvh"),
        (TINY_ASF, "asf"),
        (TINY_AMC, "amc"),
        (b"1\nroot 0 0 0 0 0 0\nlfemur 1 2 3\n", "amc"),
        (b"# comment\n:RADIANS\n1\n", "amc"),
        (write_joint_array_json(MOTION), "joints"),
        (write_joint_array_npz(MOTION), "joints"),
    ],
)
def test_text_and_array_formats(data, expected):
    assert sniff_format(data) == expected


def test_c3d_by_parameter_signature():
    data = write_c3d(moving(STANDING_PIG, 3))
    assert data[1] == 0x50
    assert sniff_format(data) == "c3d"


def test_content_wins_over_what_a_name_suggests(tmp_path):
    path = tmp_path / "clip.amc"
    path.write_bytes(TINY_BVH)
    assert sniff_format(path.read_bytes(), path=str(path)) == "bvh"


@pytest.mark.parametrize(
    ("data", "fragment"),
    [
        (b"", "empty"),
        (b"just some words\n", "b'just some words"),
        (b"\x00\x01\x02\x03", "unknown motion format"),
        (json.dumps({"frames": []}).encode(), "unknown motion format"),
        (b"PK\x03\x04garbage", "cannot be read"),
    ],
)
def test_unknown_content_says_what_it_saw(data, fragment):
    with pytest.raises(FormatError) as info:
        sniff_format(data, path="x.dat")
    assert fragment in info.value.message and info.value.path == "x.dat"


def test_zip_without_positions_member():
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr("weights.npy", b"\x93NUMPY")
    with pytest.raises(FormatError) as info:
        sniff_format(buffer.getvalue())
    assert "weights.npy" in info.value.message


def test_text_starting_with_p_is_not_c3d():
    with pytest.raises(FormatError):
        sniff_format(b"APPLE")


def test_sniff_wants_bytes():
    with pytest.raises(TypeError):
        sniff_format("HIERARCHY")  # type: ignore[arg-type]
