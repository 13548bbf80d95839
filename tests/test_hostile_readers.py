"""Hostile input to every file reader in stbtools.io.clouds and stbtools.io.images.

Each named case reproduces a real failure (a traceback, a hang, a MemoryError, a misleading message)
and pins the one line it must now give. The property tests then feed the readers random bytes,
every truncation and bit flips of valid files, and random ``.npy`` headers, and require either a
valid result or an :class:`InputError`, fast and without allocating what a header merely claims.
All files are built here; none is committed.
"""

from __future__ import annotations

import gzip
import io
import os
import re
import signal
import struct
import subprocess
import sys
import tracemalloc
import zipfile
import zlib
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import stbtools
from stbtools.errors import InputError
from stbtools.io.clouds import CompletionPair, read_cloud, read_pair, write_pair, write_ply
from stbtools.io.images import read_image, write_png
from stbtools.types import Cloud

# A warning from a reader (a numpy cast, loadtxt on no rows) is output the library must not make.
pytestmark = pytest.mark.filterwarnings("error")

FAST = settings(
    max_examples=60,
    deadline=1000,  # ms per example; a reader that parses a declared size instead of checking it blows it
    database=None,
    derandomize=True,  # the same examples on every run, so that CI is repeatable
    suppress_health_check=[HealthCheck.too_slow],
)

# --- valid files, built here ---------------------------------------------------------------------

POINTS = np.array([[0.0, 0.01, 0.4], [0.02, -0.01, 0.41], [0.01, 0.0, 0.39]])


def ply_text(*header: str, body: str = "0 0 0.25\n1 1 0.5\n") -> bytes:
    """An ASCII PLY with vertex x, y, z (two points) unless ``header`` says otherwise."""
    lines = header or ("element vertex 2", "property float x", "property float y", "property float z")
    return ("ply\nformat ascii 1.0\n" + "\n".join(lines) + "\nend_header\n" + body).encode()


def ply_binary(tmp_path: Path) -> bytes:
    write_ply(tmp_path / "valid.ply", Cloud(POINTS, np.full((3, 3), 200)))
    return (tmp_path / "valid.ply").read_bytes()


def pcd(replace: dict[str, str] | None = None, data: str = "ascii", body: bytes | None = None) -> bytes:
    """An ASCII (or binary) PCD of two x, y, z points, with header lines replaced (None drops one)."""
    header = {
        "VERSION": "0.7",
        "FIELDS": "x y z",
        "SIZE": "4 4 4",
        "TYPE": "F F F",
        "COUNT": "1 1 1",
        "WIDTH": "2",
        "HEIGHT": "1",
        "VIEWPOINT": "0 0 0 1 0 0 0",
        "POINTS": "2",
        "DATA": data,
    }
    header.update(replace or {})
    text = "# .PCD v0.7\n" + "".join(f"{k} {v}\n" for k, v in header.items() if v is not None)
    if body is None:
        body = b"0 0 0.4\n1 1 0.5\n" if data == "ascii" else np.zeros((2, 3), "<f4").tobytes()
    return text.encode() + body


def npy(
    descr: str = "<f8",
    shape: str = "(3, 3)",
    fortran: str = "False",
    payload: bytes | None = None,
    header: str | None = None,
    version: int = 1,
) -> bytes:
    """A ``.npy`` array with a header written by hand, so that it can lie."""
    text = header if header is not None else f"{{'descr': {descr!r}, 'fortran_order': {fortran}, 'shape': {shape}, }}"
    text = text.encode("latin-1") + b"\n"
    length = len(text).to_bytes(2 if version == 1 else 4, "little")
    data = payload if payload is not None else np.zeros(9).tobytes()
    return b"\x93NUMPY" + bytes([version, 0]) + length + text + data


def npz(members: dict[str, bytes], method: int = zipfile.ZIP_STORED) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", method) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return buffer.getvalue()


def npz_patched(flags: int = 0, method: int | None = None) -> bytes:
    """A one-member ``.npz`` whose local and central headers claim other flags or another method."""
    data = bytearray(npz({"src_pcd.npy": npy()}))
    central = data.find(b"PK\x01\x02")
    for flag_at in (6, central + 8):
        data[flag_at] |= flags
    if method is not None:
        for method_at in (8, central + 10):
            data[method_at : method_at + 2] = method.to_bytes(2, "little")
    return bytes(data)


def pair_bytes(tmp_path: Path) -> bytes:
    write_pair(tmp_path / "valid.npz", CompletionPair(POINTS, POINTS * 2, np.eye(4)))
    return (tmp_path / "valid.npz").read_bytes()


def chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_claiming(width: int, height: int, depth: int = 8, colour: int = 2, raw: bytes = b"\0" * 64) -> bytes:
    """A PNG whose chunks are well formed (right CRCs) but whose IHDR claims any size."""
    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")


def png_bytes(tmp_path: Path, image: np.ndarray) -> bytes:
    write_png(tmp_path / "valid.png", image)
    return (tmp_path / "valid.png").read_bytes()


def jpeg_bytes() -> bytes:
    image = (np.indices((16, 16)).sum(axis=0) * 8 % 256).astype(np.uint8)
    return cv2.imencode(".jpg", np.dstack([image, image // 2, 255 - image]))[1].tobytes()


def jpeg_with_thumbnail() -> bytes:
    """A JPEG carrying a whole JPEG thumbnail, with its own scan and end marker, in an APP1 segment."""
    thumbnail = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes()
    app1 = b"\xff\xe1" + (8 + len(thumbnail)).to_bytes(2, "big") + b"Exif\0\0" + thumbnail
    return jpeg_bytes()[:2] + app1 + jpeg_bytes()[2:]


RGB = np.dstack([np.arange(64, dtype=np.uint8).reshape(8, 8)] * 3)
DEPTH = np.arange(64, dtype=np.uint16).reshape(8, 8) * 1000


def read_rgb(path: Path) -> np.ndarray:
    return read_image(path, color=True)


def read_depth(path: Path) -> np.ndarray:
    return read_image(path, color=False)


# --- the named cases -----------------------------------------------------------------------------

# (id, file name, content, reader, the message it must give)
NAMED = [
    # .npz, read as a cloud and as a pair
    ("npz-empty", "a.npz", b"", read_pair, "malformed .npz: an empty file, not an .npz \\(zip\\) archive"),
    ("npz-empty-cloud", "A.NPZ", b"", read_cloud, "malformed .npz: an empty file, not an .npz"),
    ("npz-plain-npy", "a.npz", npy(), read_pair, "malformed .npz: a plain .npy array, not an .npz \\(zip\\) archive"),
    ("npz-plain-npy-cloud", "a.npz", npy(), read_cloud, "a plain .npy array"),
    ("npz-text", "a.npz", b"src_pcd 0 0 0\n", read_pair, "malformed .npz: not an .npz \\(zip\\) archive$"),
    ("npz-gzip", "a.npz", gzip.compress(npy()), read_cloud, "malformed .npz: not an .npz \\(zip\\) archive$"),
    ("npz-pk-garbage", "a.npz", b"PK\x03\x04garbage", read_pair, "malformed .npz: File is not a zip file"),
    ("npz-cut-zip", "a.npz", npz({"src_pcd.npy": npy()})[:-30], read_pair, "malformed .npz: "),
    (
        "npz-huge-shape",
        "a.npz",
        npz({"src_pcd.npy": npy(shape="(100000000000, 3)")}),
        read_pair,
        r"'src_pcd' declares shape \(100000000000, 3\) of float64 \(2400000000000 bytes\) but holds 72 bytes",
    ),
    (
        "npz-huge-shape-cloud",
        "a.npz",
        npz({"points.npy": npy(shape=f"({2**62}, {2**62})")}),
        read_cloud,
        "'points' declares shape",
    ),
    (
        "npz-huge-shape-deflated",
        "a.npz",
        npz({"src_pcd.npy": npy(shape=f"({10**12}, 3)")}, zipfile.ZIP_DEFLATED),
        read_pair,
        "declares shape",
    ),
    (
        "npz-negative-shape",
        "a.npz",
        npz({"src_pcd.npy": npy(shape="(-3, 3)")}),
        read_pair,
        r"the shape \(-3, 3\) is not a tuple of non-negative integers",
    ),
    (
        "npz-header-names",
        "a.npz",
        npz({"src_pcd.npy": npy(shape="(foo, 3)")}),
        read_pair,
        "'src_pcd': the header is not a dict literal of descr, fortran_order and shape",
    ),
    (
        "npz-header-recursion",
        "a.npz",
        npz({"src_pcd.npy": npy(header="-" * 5000 + "1")}),
        read_pair,
        "the header is not a dict literal",
    ),
    (
        "npz-header-memory",
        "a.npz",
        npz({"src_pcd.npy": npy(header="+" * 9000 + "1")}),
        read_pair,
        "the header is not a dict literal",
    ),
    (
        "npz-header-too-long",
        "a.npz",
        npz({"src_pcd.npy": npy(header=" " * 20000, version=2)}),
        read_pair,
        r"a header of 20001 bytes \(numpy reads at most 10000\)",
    ),
    (
        "npz-object",
        "a.npz",
        npz({"src_pcd.npy": npy(descr="|O")}),
        read_pair,
        "'src_pcd': holds values of type '|O'; only numbers are read \\(never pickled objects\\)",
    ),
    ("npz-unicode", "a.npz", npz({"points.npy": npy(descr="<U8")}), read_cloud, "holds values of type '<U8'"),
    (
        "npz-structured",
        "a.npz",
        npz({"src_pcd.npy": npy(header="{'descr': [('a', '<f8')], 'fortran_order': False, 'shape': (3,), }")}),
        read_pair,
        r"holds values of type \"\[\('a', '<f8'\)\]\"",
    ),
    (
        "npz-bad-crc",
        "a.npz",
        npz({"src_pcd.npy": npy(payload=b"\x01" * 72)}).replace(b"\x01" * 8, b"\x02" * 8, 1),
        read_pair,
        "malformed .npz: Bad CRC-32 for file 'src_pcd.npy'",
    ),
    ("npz-encrypted", "a.npz", npz_patched(flags=1), read_pair, "'src_pcd' is encrypted"),
    (
        "npz-deflate64",
        "a.npz",
        npz_patched(method=9),
        read_pair,
        "'src_pcd' uses zip compression method 9; numpy stores or deflates",
    ),
    ("npz-bzip2", "a.npz", npz_patched(method=zipfile.ZIP_BZIP2), read_cloud, "zip compression method 12"),
    (
        "npz-no-points",
        "a.npz",
        npz({"other.npy": npy()}),
        read_cloud,
        r"no point array \(expected 'points' or 'src_pcd'; has \['other'\]\)",
    ),
    (
        "npz-wrong-shape",
        "a.npz",
        npz({"src_pcd.npy": npy(shape="(9,)")}),
        read_pair,
        r"'src_pcd' has shape \(9,\), expected \(n, 3\)",
    ),
    (
        "npz-long-double-overflow",
        "a.npz",
        npz(
            {
                "src_pcd.npy": npy(
                    descr="<f16", shape="(1, 3)", payload=np.full(3, np.finfo(np.longdouble).max).tobytes()
                )
            }
        ),
        read_pair,
        "'src_pcd' holds NaN or infinite values",
    ),
    (
        "npz-nan-transform",
        "a.npz",
        npz({"src_pcd.npy": npy(), "transform_gt.npy": npy(shape="(4, 4)", payload=np.full(16, np.nan).tobytes())}),
        read_pair,
        "'transform_gt' holds NaN or infinite",
    ),
    # PLY
    (
        "ply-negative-count",
        "a.ply",
        ply_text("element vertex -5", "property float x"),
        read_cloud,
        "PLY header line 3 'element vertex -5': expected 'element NAME COUNT' with a non-negative integer COUNT",
    ),
    (
        "ply-negative-count-binary",
        "a.ply",
        ply_text("element vertex -5").replace(b"ascii", b"binary_little_endian"),
        read_cloud,
        "PLY header line 3 'element vertex -5'",
    ),
    (
        "ply-huge-count-binary",
        "a.ply",
        ply_text("element vertex 100000000000", "property float x", "property float y", "property float z").replace(
            b"ascii", b"binary_little_endian"
        ),
        read_cloud,
        r"truncated PLY: \d+ bytes, the header promises at least 1200000000",
    ),
    (
        "ply-huge-count-ascii",
        "a.ply",
        ply_text("element vertex 100000000000", "property float x", "property float y", "property float z"),
        read_cloud,
        "truncated PLY: fewer than the 100000000000 vertices the header promises",
    ),
    (
        "ply-float128",
        "a.ply",
        ply_text("element vertex 2", "property float128 x"),
        read_cloud,
        "PLY header line 4 'property float128 x': unknown property type 'float128' \\(known: char, int8, uchar",
    ),
    (
        "ply-short-property",
        "a.ply",
        ply_text("element vertex 2", "property float"),
        read_cloud,
        "PLY header line 4 'property float': expected 'property TYPE NAME' or 'property list COUNT_TYPE TYPE NAME'",
    ),
    (
        "ply-format-word-missing",
        "a.ply",
        b"ply\nformat\nelement vertex 0\nend_header\n",
        read_cloud,
        "PLY header line 2 'format': expected 'format ascii|binary_little_endian|binary_big_endian 1.0'",
    ),
    (
        "ply-element-word-missing",
        "a.ply",
        ply_text("element vertex"),
        read_cloud,
        "PLY header line 3 'element vertex': expected 'element NAME COUNT'",
    ),
    (
        "ply-face-abc",
        "a.ply",
        ply_text("element vertex 0", "property float x", "element face abc"),
        read_cloud,
        "PLY header line 5 'element face abc': expected 'element NAME COUNT' with a non-negative integer COUNT",
    ),
    (
        "ply-list-float-count",
        "a.ply",
        ply_text("element face 1", "property list float int vertex_indices"),
        read_cloud,
        "PLY header line 4 'property list float int vertex_indices': a list's count type must be an "
        "integer type, not 'float'",
    ),
    (
        "ply-list-unknown-item",
        "a.ply",
        ply_text("element face 1", "property list uchar quad vertex_indices"),
        read_cloud,
        "unknown property type 'quad'",
    ),
    (
        "ply-property-first",
        "a.ply",
        ply_text("property float x", "element vertex 0"),
        read_cloud,
        "PLY header line 3 'property float x': a property before any element",
    ),
    (
        "ply-garbage-line",
        "a.ply",
        ply_text("element vertex 0", "\x00\x01 garbage"),
        read_cloud,
        r"PLY header line 4 '\\x00\\x01 garbage': unknown header keyword",
    ),
    (
        "ply-second-property",
        "a.ply",
        ply_text("element vertex 0", "property float x", "property double x"),
        read_cloud,
        "PLY header line 5 'property double x': a second property 'x'",
    ),
    (
        "ply-no-end-header",
        "a.ply",
        b"ply\nformat ascii 1.0\nelement vertex 1\n",
        read_cloud,
        r"not a PLY file \(no end_header line\)",
    ),
    ("ply-no-format", "a.ply", b"ply\nelement vertex 0\nend_header\n", read_cloud, "PLY header has no format line"),
    (
        "ply-no-xyz",
        "a.ply",
        ply_text("element vertex 1", "property float x"),
        read_cloud,
        "PLY vertex element has no x, y, z properties",
    ),
    (
        "ply-not-ascii-body",
        "a.ply",
        ply_text(body="") + b"\xff\xfe 0 0\n1 1 1\n",
        read_cloud,
        "malformed .ply: 'ascii' codec can't decode byte 0xff",
    ),
    (
        "ply-row-too-long",
        "a.ply",
        ply_text(body="0 0 0 7\n1 1 1\n"),
        read_cloud,
        "PLY vertex 0 has 4 values, the header declares 3",
    ),
    (
        "ply-uchar-300",
        "a.ply",
        ply_text(
            "element vertex 1",
            "property float x",
            "property float y",
            "property float z",
            "property uchar red",
            "property uchar green",
            "property uchar blue",
            body="0 0 0 300 0 0\n",
        ),
        read_cloud,
        "field 'red' holds values that a uint8 cannot hold",
    ),
    (
        "ply-nan-colour",
        "a.ply",
        ply_text(
            "element vertex 1",
            "property float x",
            "property float y",
            "property float z",
            "property float red",
            "property float green",
            "property float blue",
            body="0 0 0 nan 0 0\n",
        ),
        read_cloud,
        "colours hold NaN or infinite values",
    ),
    (
        "ply-float32-overflow",
        "a.ply",
        ply_text(body="1e300 0 0\n0 0 0\n"),
        read_cloud,
        "1 of 2 points are infinite",
    ),
    # PCD
    (
        "pcd-negative-points",
        "a.pcd",
        pcd({"POINTS": "-3"}),
        read_cloud,
        "PCD header line 10 'POINTS -3': expected one non-negative integer",
    ),
    (
        "pcd-huge-points-ascii",
        "a.pcd",
        pcd({"POINTS": "100000000000"}),
        read_cloud,
        "truncated PCD: fewer lines than the 100000000000 points the header promises",
    ),
    (
        "pcd-huge-points-binary",
        "a.pcd",
        pcd({"POINTS": "100000000000"}, data="binary"),
        read_cloud,
        "truncated PCD: the header promises 100000000000 points",
    ),
    (
        "pcd-huge-width-height",
        "a.pcd",
        pcd({"POINTS": None, "WIDTH": "100000000", "HEIGHT": "100000000"}, data="binary"),
        read_cloud,
        "the header promises 10000000000000000 points",
    ),
    (
        "pcd-type-x",
        "a.pcd",
        pcd({"TYPE": "X F F"}),
        read_cloud,
        "PCD header line 5 'TYPE X F F': field 'x' has TYPE 'X'; the types are F, I and U",
    ),
    (
        "pcd-size-3",
        "a.pcd",
        pcd({"SIZE": "3 4 4"}),
        read_cloud,
        "PCD header line 4 'SIZE 3 4 4': field 'x' of TYPE F has SIZE 3; F takes 4 or 8, I and U 1, 2, 4 or 8",
    ),
    ("pcd-no-fields", "a.pcd", pcd({"FIELDS": None}), read_cloud, "PCD header has no FIELDS line"),
    ("pcd-unknown-fields", "a.pcd", pcd({"FIELDS": "a b c"}), read_cloud, "cloud has no x, y, z fields"),
    (
        "pcd-size-count-mismatch",
        "a.pcd",
        pcd({"SIZE": "4 4"}),
        read_cloud,
        "PCD header line 4 'SIZE 4 4': 2 values for the 3 FIELDS",
    ),
    (
        "pcd-count-zero",
        "a.pcd",
        pcd({"COUNT": "1 0 1"}),
        read_cloud,
        "PCD header line 6 'COUNT 1 0 1': expected positive integers",
    ),
    (
        "pcd-x-count-3",
        "a.pcd",
        pcd({"COUNT": "3 1 1"}, body=b"0 0 0 0 0\n0 0 0 0 0\n"),
        read_cloud,
        "field 'x' holds several values per point, expected one",
    ),
    (
        "pcd-rows-too-wide",
        "a.pcd",
        pcd(body=b"0 0 0 0\n0 0 0 0\n"),
        read_cloud,
        "PCD rows hold 4 values, the header declares 3",
    ),
    (
        "pcd-rgb-one-byte",
        "a.pcd",
        pcd(
            {"FIELDS": "x y z rgb", "SIZE": "4 4 4 1", "TYPE": "F F F U", "COUNT": "1 1 1 1"},
            body=b"0 0 0 1\n0 0 0 2\n",
        ),
        read_cloud,
        "PCD field 'rgb' must be one 4-byte value",
    ),
    (
        "pcd-compressed",
        "a.pcd",
        pcd(data="binary_compressed", body=b""),
        read_cloud,
        "truncated PCD: a binary_compressed body without its two sizes",
    ),
    (
        "pcd-garbage-line",
        "a.pcd",
        b"VERSION 0.7\n\x89garbage\nDATA ascii\n",
        read_cloud,
        r"PCD header line 2 '\\x89garbage': unknown header keyword",
    ),
    (
        "pcd-second-fields",
        "a.pcd",
        b"FIELDS x y z\nFIELDS x\nDATA ascii\n",
        read_cloud,
        "PCD header line 2 'FIELDS x': a second FIELDS line",
    ),
    (
        "pcd-no-points",
        "a.pcd",
        pcd({"POINTS": None, "WIDTH": None, "HEIGHT": None}),
        read_cloud,
        "PCD header has neither POINTS nor WIDTH",
    ),
    # XYZ and unknown suffixes
    ("xyz-not-utf8", "a.xyz", b"0 0 0.4\n\xff 0 0\n", read_cloud, "malformed .xyz: 'utf-8' codec can't decode"),
    ("xyz-words", "a.xyz", b"0 0 zero\n", read_cloud, "malformed .xyz: could not convert string 'zero'"),
    (
        "stl-truncated",
        "a.stl",
        b"solid x\nfacet",
        read_cloud,
        r"unknown point-cloud format '.stl' \(known: .ply, .pcd, .xyz, .xyzn, .xyzrgb, .pts, .npz\)",
    ),
    # images
    (
        "png-huge-ihdr",
        "a.png",
        png_claiming(100000, 100000),
        read_rgb,
        r"the PNG header claims 100000x100000 pixels \(OpenCV decodes 1 to 2\^30\)",
    ),
    (
        "png-ihdr-beyond-data",
        "a.png",
        png_claiming(30000, 30000),
        read_rgb,
        "the PNG header claims 30000x30000 pixels, more than its 12 bytes of image data hold",
    ),
    ("png-zero-width", "a.png", png_claiming(0, 8), read_depth, "the PNG header claims 0x8 pixels"),
    (
        "png-bad-depth",
        "a.png",
        png_claiming(8, 8, depth=3),
        read_depth,
        "the PNG header's bit depth 3 and colour type 2 do not go together",
    ),
    ("png-not-png", "a.png", b"GIF89a....", read_rgb, "not a PNG file$"),
    (
        "png-no-ihdr",
        "a.png",
        b"\x89PNG\r\n\x1a\n" + chunk(b"IEND", b""),
        read_rgb,
        r"not a PNG file \(it does not start with an IHDR chunk\)",
    ),
    ("png-not-a-bmp", "a.jpg", cv2.imencode(".bmp", RGB)[1].tobytes(), read_rgb, "not a PNG or JPEG image"),
    (
        "png-rgb-as-depth",
        "a.png",
        cv2.imencode(".png", RGB)[1].tobytes(),
        read_depth,
        "expected a single-channel image, got 3 channels",
    ),
    (
        "png-16-bit-colour",
        "a.png",
        cv2.imencode(".png", DEPTH)[1].tobytes(),
        read_rgb,
        "colour image must be 8-bit, got uint16",
    ),
    (
        "jpeg-truncated",
        "a.jpg",
        jpeg_bytes()[:-200],
        read_rgb,
        r"truncated JPEG \(no end-of-image marker after its first scan\)",
    ),
    ("jpeg-headers-only", "a.jpg", jpeg_bytes()[:20], read_rgb, "truncated JPEG"),
    ("jpeg-truncated-after-thumbnail", "a.jpg", jpeg_with_thumbnail()[:-200], read_rgb, "truncated JPEG"),
]


def assert_refused(reader, path: Path, message: str) -> InputError:
    with pytest.raises(InputError) as err:
        reader(path)
    text = str(err.value)
    assert err.value.path == path and text.startswith(f"{path}: ")
    assert "\n" not in text and "object at 0x" not in text and len(text) < len(str(path)) + 260, text
    assert re.search(message, err.value.message), text
    return err.value


@pytest.mark.parametrize("name,content,reader,message", [c[1:] for c in NAMED], ids=[c[0] for c in NAMED])
def test_named_hostile_file(tmp_path, capfd, name, content, reader, message):
    (tmp_path / name).write_bytes(content)
    assert_refused(reader, tmp_path / name, message)
    assert capfd.readouterr().err == ""  # nor did libpng, libjpeg or OpenCV print anything


def test_png_bit_flip_is_refused_by_its_crc(tmp_path, capfd):
    data = bytearray(png_bytes(tmp_path, RGB))
    data[60] ^= 0x10
    (tmp_path / "a.png").write_bytes(data)
    assert_refused(read_rgb, tmp_path / "a.png", r"corrupt PNG: chunk b'IDAT' at byte \d+ fails its CRC check")
    assert capfd.readouterr().err == ""


@pytest.mark.parametrize("cut", [1, 12, 100])
def test_truncated_png_keeps_its_message(tmp_path, cut):
    data = png_bytes(tmp_path, RGB)
    (tmp_path / "a.png").write_bytes(data[:-cut])
    assert_refused(read_rgb, tmp_path / "a.png", r"^truncated PNG \(no IEND chunk\)$")


@contextmanager
def within(seconds: float):
    """Fail instead of hanging when the body blocks (a reader opening a FIFO)."""

    def expire(*_):
        raise AssertionError(f"blocked for {seconds} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


@pytest.mark.parametrize(
    "name,reader",
    [
        ("x.npz", read_pair),
        ("x.npz", read_cloud),
        ("x.ply", read_cloud),
        ("x.PCD", read_cloud),
        ("x.png", read_rgb),
        ("x.jpg", read_depth),
    ],
)
def test_fifo_device_and_folder_are_refused_without_blocking(tmp_path, name, reader):
    os.mkfifo(tmp_path / name)
    with within(5):
        assert_refused(reader, tmp_path / name, r"^not a regular file \(a folder, FIFO or device\)$")
    (tmp_path / "dev").mkdir()
    (tmp_path / "dev" / name).symlink_to("/dev/zero")
    with within(5):
        assert_refused(reader, tmp_path / "dev" / name, "^not a regular file")
    (tmp_path / "dir" / name).mkdir(parents=True)
    assert_refused(reader, tmp_path / "dir" / name, "^not a regular file")
    assert_refused(reader, tmp_path / "missing" / name, "^no such file$")


def test_comment_naming_end_header_is_a_comment(tmp_path):
    (tmp_path / "a.ply").write_bytes(
        ply_text(
            "comment end_header is only a word here",
            "element vertex 2",
            "property float x",
            "property float y",
            "property float z",
        )
    )
    np.testing.assert_array_equal(read_cloud(tmp_path / "a.ply").points, [[0, 0, 0.25], [1, 1, 0.5]])


def test_faces_before_the_vertices_with_no_faces_are_skipped(tmp_path):
    data = ply_text(
        "element face 0",
        "property list uchar int vertex_indices",
        "element vertex 1",
        "property float x",
        "property float y",
        "property float z",
    ).replace(b"ascii", b"binary_little_endian")
    (tmp_path / "a.ply").write_bytes(data.split(b"end_header\n")[0] + b"end_header\n" + np.ones(3, "<f4").tobytes())
    np.testing.assert_array_equal(read_cloud(tmp_path / "a.ply").points, [[1, 1, 1]])


def test_suffixes_match_in_any_case(tmp_path):
    write_ply(tmp_path / "B.PLY", Cloud(POINTS))
    write_pair(tmp_path / "A.NPZ", CompletionPair(POINTS))
    (tmp_path / "C.Pcd").write_bytes(pcd())
    (tmp_path / "D.XYZ").write_bytes(b"0 0 0.4\n")
    write_png(tmp_path / "E.PNG", RGB)
    assert len(read_cloud(tmp_path / "B.PLY")) == len(read_cloud(tmp_path / "A.NPZ")) == 3
    assert len(read_cloud(tmp_path / "C.Pcd")) == 2 and len(read_cloud(tmp_path / "D.XYZ")) == 1
    np.testing.assert_array_equal(read_pair(tmp_path / "A.NPZ").partial, POINTS)
    np.testing.assert_array_equal(read_rgb(tmp_path / "E.PNG"), RGB)


def test_empty_clouds_are_valid(tmp_path):
    (tmp_path / "a.xyz").write_bytes(b"# nothing measured\n\n")
    (tmp_path / "a.pcd").write_bytes(pcd({"WIDTH": "0", "POINTS": "0"}, body=b""))
    (tmp_path / "a.ply").write_bytes(
        ply_text("element vertex 0", "property float x", "property float y", "property float z", body="")
    )
    for suffix in (".xyz", ".pcd", ".ply"):
        assert read_cloud(tmp_path / f"a{suffix}").points.shape == (0, 3)


HUGE_IN_A_SMALL_ADDRESS_SPACE = """
import resource, sys
from pathlib import Path
from stbtools.errors import InputError
from stbtools.io.clouds import read_cloud, read_pair
from stbtools.io.images import read_image
# Room for what the interpreter holds now and 256 MiB more: far less than any declared size.
size = int(open("/proc/self/statm").read().split()[0]) * resource.getpagesize()
resource.setrlimit(resource.RLIMIT_AS, (size + (256 << 20), resource.RLIM_INFINITY))
for name in sys.argv[1:]:
    path = Path(name)
    try:
        reader = {".png": lambda p: read_image(p, color=True), ".npz": read_pair}.get(path.suffix, read_cloud)
        reader(path)
        print("read", name)
    except InputError as exc:
        print("refused", exc.message)
"""


def test_huge_declared_sizes_are_refused_within_a_small_address_space(tmp_path):
    """Each file declares gigabytes to terabytes; a reader that allocated before checking would get a
    MemoryError from the limit (a traceback here), however much memory the machine has."""
    files = {
        "a.npz": npz({"src_pcd.npy": npy(shape=f"({2**30}, 3)")}),  # 24 GiB
        "b.npz": npz({"src_pcd.npy": npy(shape=f"({2**26}, 3)", descr="|u1")}, zipfile.ZIP_DEFLATED),  # 192 MiB
        "c.ply": ply_text(
            f"element vertex {2**31}", "property double x", "property double y", "property double z"
        ).replace(b"ascii", b"binary_little_endian"),
        "d.pcd": pcd({"POINTS": str(2**31)}, data="binary"),
        "e.pcd": pcd({"POINTS": str(2**31)}),
        "f.png": png_claiming(32768, 32768),  # 3 GiB decoded, under OpenCV's pixel limit
    }
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    result = subprocess.run(
        [sys.executable, "-c", HUGE_IN_A_SMALL_ADDRESS_SPACE, *(str(tmp_path / n) for n in files)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=Path(stbtools.__file__).parents[1],  # the stbtools under test
    )
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert len(lines) == len(files) and all(line.startswith("refused ") for line in lines), result.stdout


# --- properties ----------------------------------------------------------------------------------


def outcome(reader, path: Path):
    """The reader's result or its InputError (anything else fails the test), after checking that it
    allocated at most a small multiple of the file's size, whatever the file declared."""
    size = path.stat().st_size if path.is_file() else 0
    tracemalloc.start()
    try:
        return reader(path)
    except InputError as exc:
        assert "\n" not in str(exc) and "object at 0x" not in str(exc), str(exc)
        return exc
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert peak <= 64 * size + (1 << 20), f"{peak} bytes allocated reading {size} bytes"


READERS = {
    ".ply": read_cloud,
    ".pcd": read_cloud,
    ".xyz": read_cloud,
    ".npz": read_cloud,
    "pair.npz": read_pair,
    ".png": read_rgb,
    "depth.png": read_depth,
    ".jpg": read_rgb,
}


@pytest.fixture(scope="module")
def valid_files(tmp_path_factory) -> dict[str, tuple[str, bytes]]:
    """One small valid file of each kind: name -> (suffix key of READERS, bytes)."""
    folder = tmp_path_factory.mktemp("valid")
    return {
        "ply-ascii": (".ply", ply_text()),
        "ply-binary": (".ply", ply_binary(folder)),
        "ply-big-endian": (
            ".ply",
            ply_text(
                "element vertex 1", "property double x", "property double y", "property double z", body=""
            ).replace(b"ascii", b"binary_big_endian")
            + np.ones(3, ">f8").tobytes(),
        ),
        "pcd-ascii": (".pcd", pcd()),
        "pcd-binary": (".pcd", pcd(data="binary")),
        "xyz": (".xyz", b"# x y z\n0 0 0.4\n1 1 0.5\n"),
        "npz-cloud": (".npz", npz({"points.npy": npy()})),
        "npz-pair": ("pair.npz", pair_bytes(folder)),
        "npz-deflated": ("pair.npz", npz({"src_pcd.npy": npy()}, zipfile.ZIP_DEFLATED)),
        "png-rgb": (".png", png_bytes(folder, RGB)),
        "png-depth": ("depth.png", png_bytes(folder, DEPTH)),
        "jpeg": (".jpg", jpeg_bytes()),
        "jpeg-thumbnail": (".jpg", jpeg_with_thumbnail()),
    }


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("hostile")


def assert_read_or_refused(workdir: Path, key: str, data: bytes):
    path = workdir / ("sample" + key if key.startswith(".") else key)
    path.write_bytes(data)
    return outcome(READERS[key], path)


def test_valid_files_are_read(valid_files, workdir):
    for name, (key, data) in valid_files.items():
        assert not isinstance(assert_read_or_refused(workdir, key, data), InputError), name


def test_every_truncation_of_a_valid_file(valid_files, workdir):
    """Every length from 0 to the whole file, for each kind: read or refused, nothing else."""
    for name, (key, data) in valid_files.items():
        for length in range(len(data)):
            try:
                assert_read_or_refused(workdir, key, data[:length])
            except AssertionError as exc:
                raise AssertionError(f"{name} cut to {length} bytes: {exc}") from None


MAGIC = [
    b"",
    b"ply\n",
    b"ply\nformat ascii 1.0\nelement vertex 3\n",
    b"ply\nformat binary_little_endian 1.0\n",
    b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 2\n",
    b"PK\x03\x04",
    b"\x93NUMPY\x01\x00",
    b"\x89PNG\r\n\x1a\n",
    b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR",
    b"\xff\xd8\xff",
]


@FAST
@given(key=st.sampled_from(sorted(READERS)), prefix=st.sampled_from(MAGIC), data=st.binary(max_size=600))
def test_random_bytes(workdir, key, prefix, data):
    assert_read_or_refused(workdir, key, prefix + data)


@FAST
@given(
    name=st.sampled_from(
        [
            "ply-ascii",
            "ply-binary",
            "pcd-ascii",
            "pcd-binary",
            "xyz",
            "npz-cloud",
            "npz-pair",
            "npz-deflated",
            "png-rgb",
            "png-depth",
            "jpeg",
        ]
    ),
    flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 7)), min_size=1, max_size=4),
)
def test_bit_flips_of_valid_files(valid_files, workdir, name, flips):
    key, data = valid_files[name]
    data = bytearray(data)
    for where, bit in flips:
        data[int(where * len(data))] ^= 1 << bit
    assert_read_or_refused(workdir, key, bytes(data))


SHAPES = st.lists(st.one_of(st.integers(0, 4), st.integers(0, 2**64), st.integers(-(2**40), -1)), max_size=4)
DESCRS = st.sampled_from(
    ["<f8", ">f4", "|u1", "<i2", "|b1", "<f2", "<f16", "|O", "<U4", "|S3", "|V8", "<c16", "<M8[s]", "<f3", "", "<f8 "]
)


@FAST
@given(
    shape=SHAPES,
    descr=DESCRS,
    fortran=st.sampled_from(["False", "True", "0", "None"]),
    payload=st.binary(max_size=300),
    deflate=st.booleans(),
    key=st.sampled_from(["src_pcd", "points"]),
)
def test_random_npy_headers(workdir, shape, descr, fortran, payload, deflate, key):
    member = npy(descr=descr, shape=repr(tuple(shape)), fortran=fortran, payload=payload)
    data = npz({f"{key}.npy": member}, zipfile.ZIP_DEFLATED if deflate else zipfile.ZIP_STORED)
    assert_read_or_refused(workdir, "pair.npz" if key == "src_pcd" else ".npz", data)


@FAST
@given(
    rows=st.integers(0, 20),
    dtype=st.sampled_from(["<f8", ">f8", "<f4", ">f2", "<i4", ">u2", "|u1", "|b1", "<f16"]),
    fortran=st.booleans(),
    deflate=st.booleans(),
    seed=st.integers(0, 2**32 - 1),
)
def test_numeric_members_read_as_numpy_reads_them(workdir, rows, dtype, fortran, deflate, seed):
    """The hand-written .npy parser against numpy's own, on what numpy writes."""
    array = np.random.default_rng(seed).normal(0, 10, (rows, 3)).astype(dtype)
    array = np.asfortranarray(array) if fortran else array
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, array)
    path = workdir / "round.npz"
    path.write_bytes(npz({"src_pcd.npy": buffer.getvalue()}, zipfile.ZIP_DEFLATED if deflate else zipfile.ZIP_STORED))
    with np.load(path) as archive:
        expected = archive["src_pcd"].astype(np.float64)
    pair = outcome(read_pair, path)
    if np.isfinite(expected).all():
        np.testing.assert_array_equal(pair.partial, expected)
    else:
        assert isinstance(pair, InputError) and "NaN or infinite" in pair.message


WORD = st.one_of(
    st.sampled_from(
        [
            "x",
            "y",
            "z",
            "red",
            "vertex",
            "face",
            "list",
            "float",
            "uchar",
            "int",
            "double",
            "float128",
            "ascii",
            "binary_little_endian",
            "1.0",
            "rgb",
            "F",
            "U",
            "I",
            "4",
            "1",
        ]
    ),
    st.integers(-(2**40), 2**70).map(str),
    st.text("ab\x00é\t", max_size=3),
)


@FAST
@given(
    lines=st.lists(
        st.tuples(
            st.sampled_from(
                ["element", "property", "property list", "format", "comment", "obj_info", "end_header", "", "bogus"]
            ),
            st.lists(WORD, max_size=4),
        ),
        max_size=8,
    ),
    binary=st.booleans(),
    body=st.binary(max_size=200),
)
def test_random_ply_headers(workdir, lines, binary, body):
    header = [" ".join([keyword, *words]).strip() for keyword, words in lines]
    fmt = "binary_little_endian" if binary else "ascii"
    data = ("\n".join(["ply", f"format {fmt} 1.0", *header, "end_header", ""])).encode("utf-8") + body
    assert_read_or_refused(workdir, ".ply", data)


@FAST
@given(
    replace=st.dictionaries(
        st.sampled_from(["FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "POINTS", "DATA"]),
        st.none() | st.lists(WORD, max_size=4).map(" ".join),
    ),
    binary=st.booleans(),
    body=st.binary(max_size=200),
)
def test_random_pcd_headers(workdir, replace, binary, body):
    assert_read_or_refused(workdir, ".pcd", pcd(replace, data="binary" if binary else "ascii", body=body))


SIDES = st.one_of(st.integers(0, 64), st.sampled_from([2**15, 10**5, 2**31 - 1, 2**31, 2**32 - 1]))


@FAST
@given(
    width=SIDES,
    height=SIDES,
    depth=st.sampled_from([1, 2, 4, 8, 16, 3, 0]),
    colour=st.sampled_from([0, 2, 3, 4, 6, 1, 7]),
    raw=st.binary(max_size=400),
    color=st.booleans(),
)
def test_random_png_headers(workdir, width, height, depth, colour, raw, color):
    """Any IHDR with right CRCs: decoded, or refused before OpenCV sizes its buffer from it."""
    result = assert_read_or_refused(
        workdir, ".png" if color else "depth.png", png_claiming(width, height, depth, colour, raw)
    )
    if not isinstance(result, InputError):
        assert result.shape[:2] == (height, width)


@pytest.mark.slow
@settings(max_examples=3000, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(key=st.sampled_from(sorted(READERS)), prefix=st.sampled_from(MAGIC), data=st.binary(max_size=4000))
def test_random_bytes_at_length(workdir, key, prefix, data):
    """The random-bytes property at length, with fresh examples on each run."""
    assert_read_or_refused(workdir, key, prefix + data)
