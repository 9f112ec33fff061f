"""Images that arrive over the wire: their size read from the header before anything is decoded,
so a 20,000 x 20,000 JPEG is refused in microseconds instead of costing seconds and gigabytes."""
from __future__ import annotations

import struct

import cv2
import numpy as np

from .errors import BadRequest

_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}  # frame headers
_PNG = b"\x89PNG\r\n\x1a\n"


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    at = 2
    while at + 9 <= len(data):
        if data[at] != 0xFF:
            return None
        marker = data[at + 1]
        if marker == 0xFF:  # fill byte
            at += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # no length field
            at += 2
            continue
        length = struct.unpack(">H", data[at + 2:at + 4])[0]
        if marker in _SOF:
            h, w = struct.unpack(">HH", data[at + 5:at + 9])
            return w, h
        at += 2 + length
    return None


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header or a PNG's IHDR; None for other formats."""
    if data[:2] == b"\xff\xd8":
        return _jpeg_size(data)
    if data[:8] == _PNG and len(data) >= 24:
        return struct.unpack(">II", data[16:24])
    return None


def decode_image(data: bytes, max_pixels: int) -> np.ndarray:
    """A BGR image from encoded bytes; larger than ``max_pixels`` or undecodable is a BadRequest."""
    size = image_size(data)
    if size and size[0] * size[1] > max_pixels:
        raise BadRequest(f"an image of {size[0]} x {size[1]} pixels is larger than the {max_pixels:,} pixels "
                         f"this service takes")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise BadRequest(f"payload of {len(data)} bytes is not a decodable image")
    if image.shape[0] * image.shape[1] > max_pixels:
        raise BadRequest(f"an image of {image.shape[1]} x {image.shape[0]} pixels is larger than the "
                         f"{max_pixels:,} pixels this service takes")
    return image
