"""Strict image reading and atomic image writing.

OpenCV decodes a truncated PNG without complaint (or returns ``None`` with only a log line), so
readers here check the file's structure first and fail with the file's name.
"""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np

from stbtools.errors import InputError
from stbtools.io.atomic import write_bytes

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"


def read_image(path: str | Path, *, color: bool) -> np.ndarray:
    """Read a PNG or JPEG.

    Returns (h, w, 3) uint8 RGB when ``color``, else the stored single-channel array unchanged
    (uint8 or uint16). Raises :class:`InputError` naming the file when it is missing, truncated,
    corrupt, or has the wrong number of channels.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read image: {exc.strerror or exc}", path) from None
    is_png = data.startswith(_PNG_SIGNATURE) and data[12:16] == b"IHDR"
    if path.suffix.lower() == ".png" and not is_png:
        raise InputError("not a PNG file", path)
    if is_png and _PNG_END not in data[-64:]:
        raise InputError("truncated PNG (no IEND chunk)", path)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError("not a readable PNG or JPEG image", path)
    if is_png:
        width, height = struct.unpack(">II", data[16:24])
        if image.shape[:2] != (height, width):
            raise InputError(f"the PNG header says {width}x{height} but it decodes to {image.shape[1]}x{image.shape[0]}", path)
    if color:
        if image.ndim == 2:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        elif image.shape[2] == 4:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
        if image.dtype != np.uint8:
            raise InputError(f"colour image must be 8-bit, got {image.dtype}", path)
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if image.ndim != 2:
        raise InputError(f"expected a single-channel image, got {image.shape[2]} channels", path)
    return image


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Write (h, w, 3) uint8 RGB, or (h, w) uint8/uint16, losslessly and atomically."""
    params = []
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
        # Camera noise leaves LZ77 little to match in colour images: Huffman coding alone gives
        # files within 1 % of the default's in about 80 % of the time.
        params = [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
    ok, buf = cv2.imencode(".png", image, params)
    if not ok:
        raise InputError(f"cannot encode a {image.dtype} image of shape {image.shape} as PNG", path)
    write_bytes(path, buf.tobytes())
