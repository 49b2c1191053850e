"""Decoding of sensor_msgs/Image and CompressedImage payloads to numpy (on demand only).

Raw encodings: mono8, mono16, rgb8, bgr8, rgba8, bgra8 (and their OpenCV aliases 8UC1, 8UC3,
8UC4, 16UC1). Rows may be padded (``step`` > width * bytes per pixel) and 16-bit data may be
big-endian (``is_bigendian``). mono16 becomes 8-bit gray by keeping the high byte (``>> 8``).
Compressed: JPEG and PNG through ``cv2.imdecode``; the format is taken from the magic bytes,
falling back to the message's ``format`` string.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from tagloc_cli.errors import LogError

U8 = NDArray[np.uint8]

# encoding -> (channels, bytes per channel, channel order for colour)
RAW_ENCODINGS: dict[str, tuple[int, int, str]] = {
    "mono8": (1, 1, "gray"),
    "8uc1": (1, 1, "gray"),
    "mono16": (1, 2, "gray"),
    "16uc1": (1, 2, "gray"),
    "rgb8": (3, 1, "rgb"),
    "bgr8": (3, 1, "bgr"),
    "8uc3": (3, 1, "bgr"),
    "rgba8": (4, 1, "rgba"),
    "bgra8": (4, 1, "bgra"),
    "8uc4": (4, 1, "bgra"),
}

_JPEG_MAGIC = b"\xff\xd8"
_PNG_MAGIC = b"\x89PNG"


def compressed_encoding(data: U8, fmt: str) -> str:
    """``"jpeg"`` or ``"png"`` from the first bytes of ``data``, else from the format string."""
    head = bytes(data[:4])
    if head.startswith(_JPEG_MAGIC):
        return "jpeg"
    if head.startswith(_PNG_MAGIC):
        return "png"
    low = fmt.lower()
    if "png" in low:
        return "png"
    if "jpeg" in low or "jpg" in low:
        return "jpeg"
    return low.strip() or "unknown"


def raw_array(
    data: U8, encoding: str, width: int, height: int, step: int, is_bigendian: bool, where: str
) -> NDArray[np.generic]:
    """The pixels of a raw Image as (H, W) or (H, W, C), native dtype, padding removed."""
    spec = RAW_ENCODINGS.get(encoding.lower())
    if spec is None:
        raise LogError(
            f"{where}: image encoding {encoding!r} not supported; "
            f"expected one of {sorted(k for k in RAW_ENCODINGS if not k[0].isdigit())}"
        )
    channels, depth, _order = spec
    row_bytes = width * channels * depth
    if width <= 0 or height <= 0 or step < row_bytes or data.size < step * height:
        raise LogError(
            f"{where}: corrupt image: {width}x{height} {encoding} needs step >= {row_bytes} and "
            f">= {row_bytes * height} bytes, got step {step} and {data.size} bytes"
        )
    rows = np.asarray(data[: step * height], dtype=np.uint8).reshape(height, step)[:, :row_bytes]
    pix: NDArray[np.generic]
    if depth == 2:
        dtype = np.dtype(">u2" if is_bigendian else "<u2")
        pix = np.ascontiguousarray(rows).view(dtype).astype(np.uint16)
    else:
        pix = rows
    if channels == 1:
        return pix.reshape(height, width)
    return pix.reshape(height, width, channels)


def raw_gray(
    data: U8, encoding: str, width: int, height: int, step: int, is_bigendian: bool, where: str
) -> U8:
    a = raw_array(data, encoding, width, height, step, is_bigendian, where)
    order = RAW_ENCODINGS[encoding.lower()][2]
    if a.dtype == np.uint16:
        # DEPARTURE: no auto-exposure scaling of 16-bit images; the high byte is kept.
        return np.right_shift(a.astype(np.uint16), 8).astype(np.uint8)
    if order == "gray":
        return np.ascontiguousarray(a, dtype=np.uint8)
    code = {
        "rgb": cv2.COLOR_RGB2GRAY,
        "bgr": cv2.COLOR_BGR2GRAY,
        "rgba": cv2.COLOR_RGBA2GRAY,
        "bgra": cv2.COLOR_BGRA2GRAY,
    }[order]
    return np.asarray(cv2.cvtColor(np.ascontiguousarray(a), code), dtype=np.uint8)


def raw_bgr(
    data: U8, encoding: str, width: int, height: int, step: int, is_bigendian: bool, where: str
) -> U8:
    order = RAW_ENCODINGS.get(encoding.lower(), (0, 0, ""))[2]
    if order == "gray":
        g = raw_gray(data, encoding, width, height, step, is_bigendian, where)
        return np.asarray(cv2.cvtColor(g, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
    a = np.ascontiguousarray(raw_array(data, encoding, width, height, step, is_bigendian, where))
    if order == "bgr":
        return a
    code = {"rgb": cv2.COLOR_RGB2BGR, "rgba": cv2.COLOR_RGBA2BGR, "bgra": cv2.COLOR_BGRA2BGR}[order]
    return np.asarray(cv2.cvtColor(a, code), dtype=np.uint8)


def decode_compressed(data: U8, color: bool, where: str) -> U8:
    """JPEG/PNG bytes to uint8 gray (H, W) or BGR (H, W, 3); corrupt data -> LogError."""
    buf = np.ascontiguousarray(data, dtype=np.uint8).reshape(-1)
    flag = cv2.IMREAD_COLOR if color else cv2.IMREAD_GRAYSCALE
    try:
        img = cv2.imdecode(buf, flag) if buf.size else None
    except cv2.error:
        img = None
    if img is None:
        raise LogError(f"{where}: corrupt compressed image ({buf.size} bytes cannot be decoded)")
    if img.dtype != np.uint8:  # a 16-bit PNG: keep the high byte, as for mono16
        img = np.right_shift(np.asarray(img, dtype=np.uint16), 8).astype(np.uint8)
    return np.asarray(img, dtype=np.uint8)
