"""A small pure PNG encoder (zlib + struct) for ROS image encodings.

:func:`encode_png` writes a PNG (RFC 2083) of 8-bit grey, grey+alpha, RGB or RGBA pixels, or
16-bit grey (stored big-endian, as PNG requires). :func:`ros_image_to_png` maps the ROS raw
encodings: ``mono8``/``8UC1`` (grey), ``mono16``/``16UC1`` (16-bit grey, e.g. depth in mm),
``rgb8``, ``bgr8``/``8UC3`` (to RGB), ``rgba8``, ``bgra8`` (to RGBA). Rows are taken from the
image's ``step`` (padding dropped) and its ``is_bigendian`` flag. Scanlines use filter 0
(none); zlib compresses them row block by row block, so memory stays around one image.

Pure: bytes in, bytes out (or chunks to a binary stream).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from typing import BinaryIO, Final

import numpy as np

SIGNATURE: Final = b"\x89PNG\r\n\x1a\n"

# PNG colour types
GREY: Final = 0
RGB: Final = 2
GREY_ALPHA: Final = 4
RGBA: Final = 6
_CHANNELS: Final = {GREY: 1, RGB: 3, GREY_ALPHA: 2, RGBA: 4}

# ROS encoding -> (channels, bytes per channel, PNG colour type, channel order to apply)
_ROS: Final[dict[str, tuple[int, int, int, tuple[int, ...] | None]]] = {
    "mono8": (1, 1, GREY, None),
    "8uc1": (1, 1, GREY, None),
    "mono16": (1, 2, GREY, None),
    "16uc1": (1, 2, GREY, None),
    "rgb8": (3, 1, RGB, None),
    "bgr8": (3, 1, RGB, (2, 1, 0)),
    "8uc3": (3, 1, RGB, (2, 1, 0)),
    "rgba8": (4, 1, RGBA, None),
    "bgra8": (4, 1, RGBA, (2, 1, 0, 3)),
    "8uc4": (4, 1, RGBA, (2, 1, 0, 3)),
}
_ROWS_PER_BLOCK: Final = 64


class PngError(ValueError):
    """The pixels cannot be written as PNG (bad shape, unsupported encoding)."""


def supported(encoding: str) -> bool:
    """Whether :func:`ros_image_to_png` handles this ROS encoding."""
    return encoding.strip().lower() in _ROS


def _chunk(kind: bytes, data: bytes) -> bytes:
    return (
        struct.pack(">I", len(data))
        + kind
        + data
        + struct.pack(">I", zlib.crc32(data, zlib.crc32(kind)) & 0xFFFFFFFF)
    )


def iter_png(
    pixels: np.ndarray, color_type: int, *, level: int = 6
) -> Iterator[bytes]:
    """The PNG of ``pixels`` as a few byte strings.

    ``pixels``: (height, width) or (height, width, channels) of uint8, or of uint16 for
    16-bit grey (any byte order: values are written big-endian).
    """
    if color_type not in _CHANNELS:
        raise PngError(f"unknown PNG colour type {color_type}")
    arr = np.asarray(pixels)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3 or arr.shape[2] != _CHANNELS[color_type]:
        raise PngError(
            f"pixels of shape {np.asarray(pixels).shape} do not fit colour type {color_type} "
            f"({_CHANNELS[color_type]} channels)"
        )
    height, width, _ = arr.shape
    if height < 1 or width < 1 or height > 0x7FFFFFFF or width > 0x7FFFFFFF:
        raise PngError(f"image size {width}x{height} cannot be a PNG")
    if arr.dtype == np.uint8:
        depth = 8
    elif arr.dtype.kind == "u" and arr.dtype.itemsize == 2:
        if color_type not in (GREY, GREY_ALPHA, RGB, RGBA):
            raise PngError("16-bit pixels need a grey, RGB or RGBA colour type")
        depth = 16
        arr = arr.astype(">u2", copy=False)
    else:
        raise PngError(f"pixels of dtype {arr.dtype} (need uint8 or uint16)")
    yield SIGNATURE
    yield _chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, depth, color_type, 0, 0, 0))
    comp = zlib.compressobj(level)
    out: list[bytes] = []
    for r0 in range(0, height, _ROWS_PER_BLOCK):
        block = arr[r0 : r0 + _ROWS_PER_BLOCK]
        rows = np.ascontiguousarray(block).view(np.uint8).reshape(block.shape[0], -1)
        lines = np.zeros((rows.shape[0], rows.shape[1] + 1), dtype=np.uint8)  # filter 0
        lines[:, 1:] = rows
        piece = comp.compress(lines.tobytes())
        if piece:
            out.append(piece)
        if sum(len(p) for p in out) >= 1 << 20:
            yield _chunk(b"IDAT", b"".join(out))
            out = []
    out.append(comp.flush())
    yield _chunk(b"IDAT", b"".join(out))
    yield _chunk(b"IEND", b"")


def encode_png(pixels: np.ndarray, color_type: int, *, level: int = 6) -> bytes:
    """The whole PNG of ``pixels`` (see :func:`iter_png`)."""
    return b"".join(iter_png(pixels, color_type, level=level))


def ros_pixels(
    data: np.ndarray | bytes | memoryview,
    *,
    encoding: str,
    height: int,
    width: int,
    step: int,
    is_bigendian: bool,
) -> tuple[np.ndarray, int]:
    """Pixels (height, width, channels) ready for :func:`iter_png`, and the colour type."""
    key = encoding.strip().lower()
    spec = _ROS.get(key)
    if spec is None:
        raise PngError(f"image encoding {encoding!r} has no PNG mapping")
    channels, nbytes, color_type, order = spec
    row_bytes = width * channels * nbytes
    if step < row_bytes:
        raise PngError(f"step {step} < width {width} * {channels * nbytes} bytes per pixel")
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data
    buf = buf.reshape(-1).view(np.uint8)
    need = (height - 1) * step + row_bytes if height else 0
    if buf.size < need:
        raise PngError(f"image data is {buf.size} bytes, {width}x{height} {encoding} needs {need}")
    rows = np.lib.stride_tricks.as_strided(
        buf, shape=(height, row_bytes), strides=(step, 1), writeable=False
    )
    if nbytes == 2:
        dtype = np.dtype(">u2" if is_bigendian else "<u2")
        pixels = np.ascontiguousarray(rows).view(dtype).reshape(height, width, channels)
    else:
        pixels = rows.reshape(height, width, channels)
    if order is not None:
        pixels = pixels[:, :, list(order)]
    return pixels, color_type


def write_ros_png(
    out: BinaryIO,
    data: np.ndarray | bytes | memoryview,
    *,
    encoding: str,
    height: int,
    width: int,
    step: int,
    is_bigendian: bool = False,
    level: int = 6,
) -> int:
    """Write the PNG of a ROS raw image to ``out``; returns the bytes written."""
    pixels, color_type = ros_pixels(
        data, encoding=encoding, height=height, width=width, step=step, is_bigendian=is_bigendian
    )
    total = 0
    for piece in iter_png(pixels, color_type, level=level):
        out.write(piece)
        total += len(piece)
    return total
