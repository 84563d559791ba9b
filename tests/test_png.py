"""The pure PNG encoder, checked with an independent decoder written here (all five filter
types, chunk CRCs, 8/16-bit), for every ROS encoding it maps."""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.export import png


def decode_png(blob: bytes) -> tuple[np.ndarray, int, int]:
    """(pixels (h, w, c), bit depth, colour type) of a non-interlaced PNG."""
    assert blob[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, ihdr, ended = 8, b"", None, False
    while pos < len(blob):
        (length,) = struct.unpack(">I", blob[pos : pos + 4])
        kind = blob[pos + 4 : pos + 8]
        data = blob[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack(">I", blob[pos + 8 + length : pos + 12 + length])
        assert crc == zlib.crc32(kind + data) & 0xFFFFFFFF, f"bad CRC in {kind!r}"
        if kind == b"IHDR":
            ihdr = struct.unpack(">IIBBBBB", data)
        elif kind == b"IDAT":
            idat += data
        elif kind == b"IEND":
            ended = True
        pos += 12 + length
    assert ihdr is not None and ended and pos == len(blob)
    width, height, depth, ctype, comp, filt, interlace = ihdr
    assert (comp, filt, interlace) == (0, 0, 0)
    channels = {0: 1, 2: 3, 4: 2, 6: 4}[ctype]
    bpp = channels * depth // 8
    raw = zlib.decompress(idat)
    stride = width * bpp
    assert len(raw) == height * (stride + 1)
    out = bytearray()
    prev = bytearray(stride)
    for r in range(height):
        ftype = raw[r * (stride + 1)]
        line = bytearray(raw[r * (stride + 1) + 1 : (r + 1) * (stride + 1)])
        for i in range(stride):
            a = line[i - bpp] if i >= bpp else 0
            b = prev[i]
            c = prev[i - bpp] if i >= bpp else 0
            if ftype == 1:
                line[i] = (line[i] + a) & 0xFF
            elif ftype == 2:
                line[i] = (line[i] + b) & 0xFF
            elif ftype == 3:
                line[i] = (line[i] + (a + b) // 2) & 0xFF
            elif ftype == 4:
                p = a + b - c
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                line[i] = (line[i] + pred) & 0xFF
            else:
                assert ftype == 0, f"unknown filter {ftype}"
        out += line
        prev = line
    dtype = np.dtype(">u2") if depth == 16 else np.dtype(np.uint8)
    pixels = np.frombuffer(bytes(out), dtype=dtype).reshape(height, width, channels)
    return pixels, depth, ctype


def _image(h: int, w: int, c: int, seed: int, dtype: type = np.uint8) -> np.ndarray:
    rng = np.random.default_rng(seed)
    hi = 65536 if dtype is np.uint16 else 256
    return rng.integers(0, hi, size=(h, w, c), dtype=np.int64).astype(dtype)


@pytest.mark.parametrize(
    ("encoding", "channels", "order", "ctype"),
    [
        ("rgb8", 3, [0, 1, 2], 2),
        ("bgr8", 3, [2, 1, 0], 2),
        ("8UC3", 3, [2, 1, 0], 2),
        ("mono8", 1, [0], 0),
        ("8UC1", 1, [0], 0),
        ("rgba8", 4, [0, 1, 2, 3], 6),
        ("bgra8", 4, [2, 1, 0, 3], 6),
    ],
)
def test_8bit_encodings_decode_to_the_pixels(
    encoding: str, channels: int, order: list[int], ctype: int
) -> None:
    h, w = 70, 9  # more rows than one compression block
    img = _image(h, w, channels, seed=len(encoding))
    blob = io.BytesIO()
    n = png.write_ros_png(
        blob, img.tobytes(), encoding=encoding, height=h, width=w, step=w * channels
    )
    assert n == len(blob.getvalue())
    pixels, depth, got_type = decode_png(blob.getvalue())
    assert (depth, got_type) == (8, ctype)
    np.testing.assert_array_equal(pixels, img[:, :, order])


@pytest.mark.parametrize("encoding", ["mono16", "16UC1"])
@pytest.mark.parametrize("bigendian", [False, True])
def test_16bit_depth_is_big_endian_in_the_png(encoding: str, bigendian: bool) -> None:
    h, w = 5, 7
    values = _image(h, w, 1, seed=3, dtype=np.uint16)[:, :, 0]
    values[0, 0] = 0x0102
    raw = values.astype(">u2" if bigendian else "<u2").tobytes()
    blob = png.encode_png(
        *png.ros_pixels(raw, encoding=encoding, height=h, width=w, step=2 * w,
                        is_bigendian=bigendian)
    )
    pixels, depth, ctype = decode_png(blob)
    assert (depth, ctype) == (16, 0)
    np.testing.assert_array_equal(pixels[:, :, 0].astype(np.uint16), values)
    # the first stored sample after the filter byte is 0x01 0x02 (big-endian)
    start = blob.index(b"IDAT") + 4
    first_row = zlib.decompressobj().decompress(blob[start:])[: 1 + 2 * w]
    assert first_row[:3] == b"\x00\x01\x02"


def test_row_padding_in_step_is_dropped() -> None:
    h, w, step = 4, 3, 16  # 9 bytes of pixels + 7 bytes padding per row
    img = _image(h, w, 3, seed=5)
    buf = np.full((h, step), 0xEE, dtype=np.uint8)
    buf[:, : w * 3] = img.reshape(h, -1)
    pixels, _, _ = decode_png(
        png.encode_png(
            *png.ros_pixels(buf.tobytes(), encoding="rgb8", height=h, width=w, step=step,
                            is_bigendian=False)
        )
    )
    np.testing.assert_array_equal(pixels, img)


@settings(max_examples=25, deadline=None)
@given(
    h=st.integers(1, 40),
    w=st.integers(1, 40),
    ctype=st.sampled_from([0, 2, 4, 6]),
    sixteen=st.booleans(),
    seed=st.integers(0, 1000),
)
def test_any_size_and_colour_type_round_trips(
    h: int, w: int, ctype: int, sixteen: bool, seed: int
) -> None:
    channels = {0: 1, 2: 3, 4: 2, 6: 4}[ctype]
    img = _image(h, w, channels, seed, np.uint16 if sixteen else np.uint8)
    pixels, depth, got = decode_png(png.encode_png(img, ctype, level=1))
    assert (depth, got) == (16 if sixteen else 8, ctype)
    np.testing.assert_array_equal(pixels.astype(img.dtype), img)


def test_bad_inputs_raise_png_error() -> None:
    with pytest.raises(png.PngError, match="no PNG mapping"):
        png.ros_pixels(b"\0" * 16, encoding="32FC1", height=2, width=2, step=8,
                       is_bigendian=False)
    with pytest.raises(png.PngError, match="needs"):
        png.ros_pixels(b"\0" * 5, encoding="rgb8", height=2, width=2, step=6,
                       is_bigendian=False)
    with pytest.raises(png.PngError, match="step"):
        png.ros_pixels(b"\0" * 64, encoding="rgb8", height=2, width=4, step=6,
                       is_bigendian=False)
    with pytest.raises(png.PngError, match="channels"):
        png.encode_png(np.zeros((2, 2, 3), np.uint8), png.GREY)
    with pytest.raises(png.PngError, match="dtype"):
        png.encode_png(np.zeros((2, 2), np.float32), png.GREY)
    assert png.supported("BGR8") and not png.supported("yuv422")
