"""The bad-input corpus: hostile uploads built from synthetic clips and (when present) real ones.

Each :class:`BadUpload` is one multipart request that the service must turn into a 4xx at upload
(``reject``) or into a clip that ends ``failed`` once the worker has run (``fail``). Both carry a
regular expression that the ``detail`` or the clip's ``error`` must match, so "what and where" is
checked, not only the status. ``either`` allows both outcomes, with one pattern per outcome.
"""

from __future__ import annotations

import io
import math
import re
import struct
import zipfile
import zlib
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import numpy as np

from kinemetric import synth
from kinemetric.io.c3d import write_c3d

TINY_ASF = (Path(__file__).resolve().parents[1] / "data" / "tiny.asf").read_bytes()


@dataclass(frozen=True)
class BadUpload:
    """One hostile request to ``POST /v1/clips``.

    ``files`` maps a part name to ``(filename, bytes)``; ``data`` holds text fields. ``status`` is
    the expected 4xx for a rejected upload; ``reject`` and ``fail`` are the patterns the detail
    or the clip error must match (``None``: that outcome is not allowed).
    """

    name: str
    files: dict[str, tuple[str, bytes]]
    data: dict[str, str] = field(default_factory=dict)
    status: tuple[int, ...] = ()
    reject: str | None = None
    fail: str | None = None
    raw_body: bytes | None = None  # sent as-is with a hand-made multipart Content-Type

    def check_rejected(self, status: int, detail: str) -> None:
        assert self.reject is not None, f"{self.name}: expected a failed clip: {status} {detail}"
        assert status in self.status, f"{self.name}: status {status} not in {self.status}: {detail}"
        assert re.search(self.reject, detail), f"{self.name}: {detail!r} !~ {self.reject!r}"

    def check_failed(self, error: str) -> None:
        assert self.fail is not None, f"{self.name}: expected a 4xx, the clip failed with {error}"
        assert re.search(self.fail, error), f"{self.name}: {error!r} !~ {self.fail!r}"


@cache
def walk_bvh() -> bytes:
    return synth.generate("walk", seed=3, n_frames=40).to_bvh().encode()


@cache
def kick_asf_amc() -> tuple[bytes, bytes]:
    asf, amc = synth.generate("kick", seed=4, n_frames=30, fps=120.0).to_asf_amc()
    return asf.encode(), amc.encode()


@cache
def squat_c3d() -> bytes:
    return synth.generate("squat", seed=5, n_frames=30).to_c3d()


def _lines(data: bytes) -> list[bytes]:
    return data.split(b"\n")


def _motion_start(lines: list[bytes]) -> int:
    """0-based index of the first frame line of a BVH."""
    for i, line in enumerate(lines):
        if line.startswith(b"Frame Time"):
            return i + 1
    raise ValueError("no Frame Time line")


def replace_frame_value(bvh: bytes, frame: int, value: bytes) -> tuple[bytes, int]:
    """Replace the 4th value of ``frame`` with ``value``; return the bytes and the 1-based line."""
    lines = _lines(bvh)
    k = _motion_start(lines) + frame
    tokens = lines[k].split()
    tokens[3] = value
    lines[k] = b" ".join(tokens)
    return b"\n".join(lines), k + 1


def set_frames_header(bvh: bytes, frames: int) -> bytes:
    return re.sub(rb"Frames:\s*\d+", b"Frames: %d" % frames, bvh)


def keep_frames(bvh: bytes, n: int) -> bytes:
    lines = _lines(bvh)
    start = _motion_start(lines)
    frames = [ln for ln in lines[start:] if ln.strip()]
    out = set_frames_header(b"\n".join(lines[:start]), n)
    return out + b"\n" + b"".join(f + b"\n" for f in frames[:n])


def deep_bvh(depth: int) -> bytes:
    """A BVH chain of ``depth`` nested joints with two frames."""
    head = ["HIERARCHY", "ROOT Hips", "{", "OFFSET 0 0 0",
            "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]  # fmt: skip
    body = []
    for i in range(depth):
        body += [f"JOINT J{i}", "{", "OFFSET 0 1 0", "CHANNELS 3 Zrotation Xrotation Yrotation"]
    tail = ["End Site", "{", "OFFSET 0 1 0", "}"] + ["}"] * (depth + 1)
    n_channels = 6 + 3 * depth
    frame = " ".join(["0"] * n_channels)
    motion = ["MOTION", "Frames: 2", "Frame Time: 0.033333", frame, frame]
    return ("\n".join(head + body + tail + motion) + "\n").encode()


def c3d_without(markers: tuple[str, ...], *, all_frames: bool = True) -> bytes:
    """The squat C3D with ``markers`` left out (or, ``all_frames=False``, invalid everywhere)."""
    motion = synth.generate("squat", seed=5, n_frames=30)
    traj = motion.marker_trajectories()
    if all_frames:
        traj = {k: v for k, v in traj.items() if k not in markers}
        return write_c3d(traj, fps=motion.fps)
    missing = {k: np.ones(len(v), dtype=bool) for k, v in traj.items() if k in markers}
    return write_c3d(traj, fps=motion.fps, missing=missing)


def zip_bytes(members: dict[str, bytes], *, level: int = 9) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=level) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def zip_bomb(uncompressed: int) -> bytes:
    """A zip of a valid ASF and one ``.amc`` member of ``uncompressed`` bytes of spaces."""
    asf, _ = kick_asf_amc()
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        zf.writestr("skel.asf", asf)
        with zf.open("bomb.amc", "w", force_zip64=True) as member:
            block = b" " * (1 << 20)
            for _ in range(math.ceil(uncompressed / len(block))):
                member.write(block)
    return buf.getvalue()


def lying_zip_bomb(uncompressed: int) -> bytes:
    """A zip whose ``liar.amc`` announces 100 bytes in both headers but inflates to more."""
    asf, _ = kick_asf_amc()
    data = bytearray(zip_bytes({"skel.asf": asf, "liar.amc": b" " * uncompressed}))
    real = uncompressed.to_bytes(4, "little")
    for sig, offset in ((b"PK\x03\x04", 22), (b"PK\x01\x02", 24)):  # local, central
        start = 0
        while (start := data.find(sig, start)) >= 0:
            if data[start + offset : start + offset + 4] == real:
                data[start + offset : start + offset + 4] = (100).to_bytes(4, "little")
            start += 4
    return bytes(data)


def wide_zip_bomb(n_members: int, member_bytes: int) -> bytes:
    asf, _ = kick_asf_amc()
    members = {f"w{i}.amc": b" " * member_bytes for i in range(n_members)}
    return zip_bytes({"skel.asf": asf} | members)


def many_entries(n: int) -> bytes:
    asf, amc = kick_asf_amc()
    members = {"skel.asf": asf} | {f"m{i:05d}.amc": b"" for i in range(n)}
    return zip_bytes(members, level=1)


def multipart(parts: list[tuple[str, str | None, bytes]], boundary: str = "XbndX") -> bytes:
    """A hand-made multipart body: ``(field, filename or None, content)`` per part."""
    out = bytearray()
    for name, filename, content in parts:
        disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
        out += f"--{boundary}\r\nContent-Disposition: {disp}\r\n\r\n".encode()
        out += content + b"\r\n"
    out += f"--{boundary}--\r\n".encode()
    return bytes(out)


BOUNDARY = "XbndX"
LINE = r"(line \d+|:\d+:)"  # a line number, as the parsers put it


def build_corpus(max_upload_bytes: int) -> list[BadUpload]:
    """Every hostile upload of the corpus, for a server whose limit is ``max_upload_bytes``."""
    bvh = walk_bvh()
    asf, amc = kick_asf_amc()
    c3d = squat_c3d()
    lines = _lines(bvh)
    motion_at = _motion_start(lines)
    nan_bvh, nan_line = replace_frame_value(bvh, 5, b"nan")
    inf_bvh, inf_line = replace_frame_value(bvh, 7, b"inf")
    flip_bvh, flip_line = replace_frame_value(bvh, 9, b"1.2\xff3")
    nan2_bvh, nan2_line = replace_frame_value(bvh, 20, b"NaN")
    latin_bvh, latin_line = replace_frame_value(bvh, 11, b"\xe9\xe8")
    hier_cut = bvh.index(b"JOINT", bvh.index(b"JOINT") + 1)  # inside the hierarchy
    return [
        BadUpload(
            "truncated-bvh-mid-frame",
            {"file": ("walk.bvh", bvh[: bvh.index(b"\n", len(bvh) * 2 // 3) - 3])},
            fail=r"^walk:\d+(:\d+)?: .*(frame|value)",
        ),
        BadUpload(
            "truncated-bvh-in-hierarchy",
            {"file": ("walk.bvh", bvh[:hier_cut])},
            status=(415, 422),
            reject=r"walk\.bvh|file",
            fail=r"^walk:\d+",
        ),
        BadUpload(
            "flipped-byte-bvh",
            {"file": ("walk.bvh", flip_bvh)},
            fail=rf"^walk:{flip_line}(:\d+)?: ",
        ),
        BadUpload(
            "non-utf8-bvh",
            {"file": ("walk.bvh", latin_bvh)},
            status=(415,),
            reject=r"UTF-8|text|recognised",
            fail=rf"^walk:{latin_line}(:\d+)?: ",
        ),
        BadUpload(
            "nan-bvh",
            {"file": ("walk.bvh", nan_bvh)},
            fail=rf"^walk:{nan_line}(:\d+)?: .*(finite|nan|NaN)",
        ),
        BadUpload(
            "inf-bvh",
            {"file": ("walk.bvh", inf_bvh)},
            fail=rf"^walk:{inf_line}(:\d+)?: .*(finite|inf)",
        ),
        BadUpload(
            "huge-frame-count-bvh",
            {"file": ("walk.bvh", set_frames_header(bvh, 10**12))},
            fail=r"^walk:\d+(:\d+)?: .*[Ff]rames",
        ),
        BadUpload(
            "zero-frame-bvh",
            {"file": ("walk.bvh", keep_frames(bvh, 0))},
            fail=r"^walk(:\d+)*: .*frame",
        ),
        BadUpload(
            "one-frame-bvh",
            {"file": ("walk.bvh", keep_frames(bvh, 1))},
            fail=r"^walk(:\d+)*: the clip has 1 frame\(s\).*at least 2",
        ),
        BadUpload(
            "very-long-line-bvh",
            {"file": ("walk.bvh", b"\n".join(lines[:motion_at] + [b"0 " * 200_000]))},
            fail=rf"^walk:{motion_at + 1}(:\d+)?: ",
        ),
        BadUpload(
            "deep-bvh-10000-joints",
            {"file": ("deep.bvh", deep_bvh(10_000))},
            status=(413, 422),
            reject=r"deep|joint|nest",
            fail=r"^deep(:\d+)*: .*(joint|nest|depth|skeleton|map)",
        ),
        BadUpload(
            "binary-garbage",
            {"file": ("walk.bvh", np.random.default_rng(0).bytes(4096))},
            status=(415,),
            reject=r"not a recognised motion format",
        ),
        BadUpload(
            "text-named-bvh",
            {"file": ("notes.bvh", b"Meeting notes\nnothing to see here\n" * 20)},
            status=(415,),
            reject=r"not a recognised motion format",
        ),
        BadUpload(
            "bvh-named-c3d-with-nan",  # the extension is ignored: the BVH parser reports
            {"file": ("walk.c3d", nan2_bvh)},
            fail=rf"^walk:{nan2_line}(:\d+)?: .*not finite",
        ),
        BadUpload(
            "truncated-c3d",
            {"file": ("squat.c3d", c3d[: len(c3d) // 2])},
            status=(415, 422),
            reject=r"c3d|C3D",
            fail=r"^squat: .*(frame|block|truncat|short|end)",
        ),
        BadUpload(
            "c3d-header-huge-point-count",
            {"file": ("squat.c3d", c3d[:2] + (60000).to_bytes(2, "little") + c3d[4:])},
            status=(415, 422),
            reject=r"c3d|C3D",
            fail=r"^squat: .*(point|marker|frame|block|short)",
        ),
        BadUpload(
            "c3d-without-head-markers",
            {"file": ("squat.c3d", c3d_without(("LFHD", "RFHD", "LBHD", "RBHD")))},
            fail=r"^squat: .*(head|HD)",
        ),
        BadUpload(
            "c3d-markers-invalid-in-every-frame",
            {"file": ("squat.c3d", c3d_without(("LANK", "RANK"), all_frames=False))},
            fail=r"^squat: .*(ank|ANK|HEE|marker)",
        ),
        BadUpload(
            "amc-without-asf",
            {"file": ("kick.amc", amc)},
            status=(422,),
            reject=r"AMC motion needs its skeleton",
        ),
        BadUpload(
            "amc-with-bvh-as-skeleton",
            {"file": ("kick.amc", amc), "skeleton": ("walk.asf", bvh)},
            status=(422,),
            reject=r"'skeleton' part must be an ASF",
        ),
        BadUpload(
            "amc-with-wrong-asf",
            {"file": ("kick.amc", amc), "skeleton": ("other.asf", TINY_ASF)},
            fail=r"^kick:\d+(:\d+)?: .*(bone|segment|skeleton)",
        ),
        BadUpload(
            "amc-with-broken-asf",
            {"file": ("kick2.amc", amc + b"\n"), "skeleton": ("kick.asf", _renamed_asf(asf))},
            fail=r"^skeleton of kick2:\d+(:\d+)?: .*unknown bone",
        ),
        BadUpload(
            "asf-alone",
            {"file": ("kick.asf", asf)},
            status=(422,),
            reject=r"ASF file is a skeleton",
        ),
        BadUpload(
            "zip-bomb-ratio",
            {"file": ("bomb.zip", zip_bomb(16 * max_upload_bytes))},
            status=(413,),
            reject=r"bomb\.amc.*unpacks to more than",
        ),
        BadUpload(
            "zip-bomb-lying-header",  # the central directory says 100 bytes; it inflates to more
            {"file": ("liar.zip", lying_zip_bomb(2 * max_upload_bytes))},
            status=(413, 422),
            reject=r"liar\.amc.*(unpacks to more than|cannot be read)",
        ),
        BadUpload(
            "zip-bomb-total-size",  # each member under the member cap, the sum over 4x the limit
            {"file": ("wide.zip", wide_zip_bomb(5, max_upload_bytes - 1))},
            status=(413,),
            reject=r"the zip unpacks to more than \d+ bytes",
        ),
        BadUpload(
            "zip-many-entries",
            {"file": ("many.zip", many_entries(2500))},
            status=(413,),
            reject=r"holds 2501 members; at most",
        ),
        BadUpload(
            "zip-dotdot-name",
            {"file": ("evil.zip", zip_bytes({"skel.asf": asf, "../../etc/evil.amc": amc}))},
            status=(422,),
            reject=r"'\.\./\.\./etc/evil\.amc' points outside the archive",
        ),
        BadUpload(
            "zip-absolute-name",
            {"file": ("evil.zip", zip_bytes({"skel.asf": asf, "/tmp/evil.amc": amc}))},
            status=(422,),
            reject=r"'/tmp/evil\.amc' has an absolute path",
        ),
        BadUpload(
            "zip-truncated",
            {"file": ("cut.zip", zip_bytes({"skel.asf": asf, "kick.amc": amc})[:300])},
            status=(415, 422),
            reject=r"zip|recognised",
        ),
        BadUpload(
            "empty-file-part",
            {"file": ("empty.bvh", b"")},
            status=(422,),
            reject=r"the file is empty",
        ),
        BadUpload(
            "missing-file-part",
            {},
            raw_body=multipart([("label", None, b"walk")]),
            status=(422,),
            reject=r"needs a 'file' file part",
        ),
        BadUpload(
            "file-sent-as-text-field",
            {},
            raw_body=multipart([("file", None, bvh[:200])]),
            status=(422,),
            reject=r"'file' must be a file part",
        ),
        BadUpload(
            "not-multipart",
            {},
            data={"label": "walk"},
            status=(422,),
            reject=r"send the upload as multipart/form-data with a 'file' part",
        ),
        BadUpload(
            "unknown-part",
            {"file": ("walk.bvh", bvh), "skeletn": ("x.asf", asf)},
            status=(422,),
            reject=r"unknown form field\(s\) 'skeletn'",
        ),
        BadUpload(
            "empty-multipart-body",
            {},
            raw_body=f"--{BOUNDARY}--\r\n".encode(),
            status=(422,),
            reject=r"needs a 'file' file part",
        ),
        BadUpload(
            "empty-parts",
            {},
            raw_body=multipart([("file", "a.bvh", b""), ("label", None, b"")]),
            status=(422,),
            reject=r"the file is empty",
        ),
        BadUpload(
            "broken-multipart",
            {},
            raw_body=b"--XbndX\r\nContent-Disposition: form-data\r\n\r\nabc",
            status=(400, 422),
            reject=r"multipart|file",
        ),
        BadUpload(
            "control-chars-in-label",
            {"file": ("walk.bvh", bvh)},
            data={"label": "walk\x00\x1b[31m"},
            status=(422,),
            reject=r"label must not contain control characters",
        ),
        BadUpload(
            "over-the-size-limit",
            {"file": ("big.bvh", bvh + b" " * (max_upload_bytes + 1))},
            status=(413,),
            reject=r"larger than the limit of \d+ bytes",
        ),
        *bounded_number_cases(),
    ]


def png(width: int = 16, height: int = 16) -> bytes:
    """A real PNG of random pixels: its byte 1 is ``P`` (0x50), like a C3D's key byte."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        crc = zlib.crc32(kind + body) & 0xFFFFFFFF
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", crc)

    rng = np.random.default_rng(6)
    rows = b"".join(b"\x00" + rng.bytes(width * 3) for _ in range(height))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(rows))
            + chunk(b"IEND", b""))  # fmt: skip


def joints_json(
    positions: str | None = None, names: str = '["root", "tip"]', parents: str = "[-1, 0]",
    fps: str = "30",
) -> bytes:  # fmt: skip
    """A two-joint JSON joint array (three frames) with any of its fields replaced as text."""
    if positions is None:
        positions = "[[[0,1,0],[0,2,0]],[[0,1,0.1],[0,2,0.1]],[[0,1,0.2],[0,2,0.2]]]"
    return (
        f'{{"positions": {positions}, "joint_names": {names}, "parents": {parents}, "fps": {fps}}}'
    ).encode()


def set_frame_time(bvh: bytes, value: bytes) -> tuple[bytes, int]:
    """Replace the BVH's frame time; return the bytes and the 1-based line of ``Frame Time``."""
    lines = _lines(bvh)
    k = _motion_start(lines) - 1
    lines[k] = b"Frame Time: " + value
    return b"\n".join(lines), k + 1


def replace_first(data: bytes, pattern: bytes, repl: bytes) -> tuple[bytes, int]:
    """Replace the first match of ``pattern``; return the bytes and the match's 1-based line."""
    match = re.search(pattern, data, re.MULTILINE)
    assert match is not None, pattern
    line = data[: match.start()].count(b"\n") + 1
    return data[: match.start()] + repl + data[match.end() :], line


def bounded_number_cases() -> list[BadUpload]:
    """Hostile values for the readers' bounds (kinemetric.io.limits), each failing with a place.

    Frame rates that made ``duration_s`` infinite or raised ``OverflowError``, numbers Python's
    ``float`` accepts but no motion file holds, magnitudes that overflowed the body size, a NUL
    in a joint name, JSON numbers that raised bare exceptions, and a PNG read as a C3D.
    """
    bvh = walk_bvh()
    asf, amc = kick_asf_amc()
    tiny_ft, ft_line = set_frame_time(bvh, b"1e-310")
    huge_ft, _ = set_frame_time(bvh, b"1e308")
    under_ft, _ = set_frame_time(bvh, b"0.0_3")
    big_offset, offset_line = replace_first(bvh, rb"OFFSET [-0-9.e]+", b"OFFSET 1e200")
    far_root, far_line = replace_frame_value(bvh, 6, b"1e25")
    nul_name, nul_line = replace_first(bvh, rb"(?<=JOINT )\w+", b"Sp\x00ine")
    bonedata = re.search(rb":bonedata[^:]*?\blength [0-9.]+", asf, re.MULTILINE)
    assert bonedata is not None
    long_asf = asf[: bonedata.end()] + b"e200" + asf[bonedata.end() :]  # the first bone's length
    length_line = asf[: bonedata.end()].count(b"\n") + 1
    return [
        BadUpload(
            "bvh-frame-time-1e-310",  # 1 / 1e-310 overflowed: OverflowError, a 500 on search
            {"file": ("walk.bvh", tiny_ft)},
            fail=rf"^walk:{ft_line}: Frame Time: .*between 0\.1 and 10000 fps",
        ),
        BadUpload(
            "bvh-frame-time-1e308",  # ingested with duration_s = inf
            {"file": ("walk.bvh", huge_ft)},
            fail=rf"^walk:{ft_line}: Frame Time: .*between 0\.1 and 10000 fps",
        ),
        BadUpload(
            "bvh-frame-time-underscore",  # float('0.0_3') is 0.03: read as 33.3 fps
            {"file": ("walk.bvh", under_ft)},
            fail=rf"^walk:{ft_line}: Frame Time: .*'0\.0_3' is not a number",
        ),
        BadUpload(
            "bvh-offset-1e200",  # the body size overflowed to inf
            {"file": ("walk.bvh", big_offset)},
            fail=rf"^walk:{offset_line}: OFFSET of .*larger in magnitude than 1e\+09",
        ),
        BadUpload(
            "bvh-root-at-1e25",  # finite in float64, inf in float32 once indexed
            {"file": ("walk.bvh", far_root)},
            fail=rf"^walk:{far_line}: frame 6: channel value 4 '1e25' is larger in magnitude",
        ),
        BadUpload(
            "bvh-nul-in-joint-name",
            {"file": ("walk.bvh", nul_name)},
            fail=rf"^walk:{nul_line}: joint name 'Sp\\x00ine' holds the control character U\+0000",
        ),
        BadUpload(
            "asf-bone-length-1e200",
            {"file": ("kick3.amc", amc + b"\n\n"), "skeleton": ("kick.asf", long_asf)},
            fail=rf"^skeleton of kick3:{length_line}: bone length: .*larger in magnitude",
        ),
        BadUpload(
            "json-fps-5e-324",  # ingested with duration_s = inf
            {"file": ("arm.json", joints_json(fps="5e-324"))},
            fail=r"^arm: 'fps' is 5e-324: the frame rate must be between 0\.1 and 10000 fps",
        ),
        BadUpload(
            "json-5000-digit-number",  # int() refused it with a bare ValueError
            {"file": ("arm.json", joints_json(positions="[[[0,1," + "7" * 5000 + "]]]"))},
            fail=r"^arm:1:\d+: JSON number '7+'\.\.\. has 5000 digits",
        ),
        BadUpload(
            "json-parent-beyond-int64",  # OverflowError building the int64 array
            {"file": ("arm.json", joints_json(parents=f"[-1, {2**63}]"))},
            fail=r"^arm: parent of joint 1 is 9223372036854775808",
        ),
        BadUpload(
            "json-positions-1e200",  # the body size overflowed to inf
            {"file": ("arm.json", joints_json(positions="[[[0,1,0],[0,1e200,0]]]"))},
            fail=r"^arm(:\d+)*: 'positions' at frame 0, joint 1 .*beyond the 1e\+06 m",
        ),
        BadUpload(
            "json-nested-10k-deep",
            {"file": ("arm.json", joints_json(positions="[" * 10_000 + "]" * 10_000))},
            fail=r"^arm: JSON is nested too deeply",
        ),
        BadUpload(
            "png-named-c3d",  # byte 1 of a PNG is 0x50: it was read as a C3D, then failed
            {"file": ("photo.c3d", png())},
            status=(415,),
            reject=r"not a recognised motion format",
        ),
    ]


def _renamed_asf(asf: bytes) -> bytes:
    """The ASF with every bone renamed, so the AMC's bone names do not match it."""
    return re.sub(rb"(\bname\s+)(\w+)", rb"\1other_\2", asf)
