"""Width, height and channel layout of a PNG or JPEG from its header bytes (pure parsing).

Only the header is read; nothing is decoded. ``compressedDepth`` payloads of
image_transport (a 12-byte config header before the PNG) are recognised too.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_COMPRESSED_DEPTH_HEADER = 12
HEAD_BYTES = 256 * 1024  # enough for the APPn segments (EXIF, ICC) before a JPEG SOF

# PNG colour type -> channels.
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
# JPEG start-of-frame markers (baseline, extended, progressive, lossless, arithmetic...).
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


@dataclass(frozen=True, slots=True)
class ImageInfo:
    format: str  # "png" or "jpeg"
    width: int
    height: int
    channels: int
    bit_depth: int  # bits per channel sample

    @property
    def encoding(self) -> str:
        """The ROS encoding a decoder (cv_bridge / image_transport) would give."""
        if self.channels == 1:
            return "mono16" if self.bit_depth == 16 else "mono8"
        if self.channels == 3:
            if self.format == "jpeg":
                return "bgr8"
            return "rgb16" if self.bit_depth == 16 else "rgb8"
        if self.channels == 4:
            return "rgba16" if self.bit_depth == 16 else "rgba8"
        return ""

    @property
    def step(self) -> int:
        """Bytes per row of the decoded image."""
        return self.width * self.channels * max(1, self.bit_depth // 8)


def _png(data: bytes) -> ImageInfo | None:
    # Signature, IHDR length (4), "IHDR", width, height, bit depth, colour type.
    if len(data) < 26 or data[:8] != PNG_SIGNATURE or data[12:16] != b"IHDR":
        return None
    width, height, depth, colour = struct.unpack(">IIBB", data[16:26])
    channels = _PNG_CHANNELS.get(colour)
    if channels is None or width == 0 or height == 0:
        return None
    if colour == 3:  # palette: decoders expand to RGB
        channels, depth = 3, 8
    return ImageInfo("png", width, height, channels, depth)


def _jpeg(buf: bytes) -> ImageInfo | None:
    if len(buf) < 4 or buf[0] != 0xFF or buf[1] != 0xD8:
        return None
    pos = 2
    n = len(buf)
    while pos + 4 <= n:
        if buf[pos] != 0xFF:
            return None
        marker = buf[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0x01,) or 0xD0 <= marker <= 0xD9:  # markers without a length
            pos += 2
            continue
        (length,) = struct.unpack(">H", buf[pos + 2 : pos + 4])
        if length < 2:
            return None
        if marker in _JPEG_SOF:
            if pos + 10 > n:
                return None
            depth, height, width, channels = struct.unpack(">BHHB", buf[pos + 4 : pos + 10])
            if width == 0 or height == 0 or channels == 0:
                return None
            return ImageInfo("jpeg", width, height, channels, depth)
        pos += 2 + length
    return None


def image_info(data: bytes | memoryview | np.ndarray) -> ImageInfo | None:
    """Size and layout of a PNG / JPEG (or compressedDepth PNG); None when not recognised.

    Only the first :data:`HEAD_BYTES` bytes are looked at.
    """
    if isinstance(data, np.ndarray):
        head = np.ascontiguousarray(data.reshape(-1)[:HEAD_BYTES]).view(np.uint8).tobytes()
    else:
        head = bytes(data[:HEAD_BYTES])
    info = _png(head) or _jpeg(head)
    if info is None and len(head) > _COMPRESSED_DEPTH_HEADER:
        info = _png(head[_COMPRESSED_DEPTH_HEADER:])
    return info


def image_size(data: bytes | memoryview | np.ndarray) -> tuple[int, int] | None:
    """``(width, height)`` of a PNG / JPEG, None when the format is not recognised."""
    info = image_info(data)
    return None if info is None else (info.width, info.height)
