"""Reading any image a user has and turning it into the model's input tensor.

Accepted: a file path or a numpy array in OpenCV's layout (H x W grayscale, H x W x 1, BGR or
BGRA), 8-bit or 16-bit, of any size up to MAX_PIXELS. Float images are refused: their range
(0..1? 0..255? HDR?) cannot be guessed, so the caller converts them. Alpha is dropped and 16-bit
is scaled to 8-bit as round(x / 257). EXIF orientation is not applied (``IMREAD_UNCHANGED``
keeps the stored pixels), so the mask lines up with the file's pixels.

A file is read only in a format whose header gives its size (PNG, JPEG, WebP, BMP, TIFF and
BigTIFF, PBM/PGM/PPM, Sun raster), and only after that size is checked: OpenCV picks its decoder
from the content, not the name, and has no flag that caps what a decoder allocates. Files in
other formats, and files whose size cannot be read with certainty, are refused undecoded.
"""

from __future__ import annotations

import contextlib
import os
import struct
from pathlib import Path
from typing import BinaryIO, Iterator, Union

import cv2
import numpy as np

from rtd_edge.contract import normalize_pixels
from rtd_edge.errors import InputError, first_line
from rtd_edge.inputs import NotARegularFile, open_regular_file
from rtd_edge.runtime.model_info import ModelInfo

# Larger images are refused before decoding, so a malicious or mistaken file cannot exhaust the
# robot's memory. 100 MP is a 12k x 8k photo.
MAX_PIXELS = 100_000_000
# The file is read whole before decoding; this bounds that read. An uncompressed 100 MP image of
# 16-bit RGBA (the largest the limit allows) is 800 MB.
MAX_FILE_BYTES = 1 << 30

# What a folder of images may hold; other files are not images and are left alone.
IMAGE_SUFFIXES = frozenset({
    ".png", ".jpg", ".jpeg", ".jpe", ".bmp", ".dib", ".tif", ".tiff", ".webp",
    ".pbm", ".pgm", ".ppm", ".pnm", ".pxm", ".sr", ".ras",
})

ImageSource = Union[str, os.PathLike, np.ndarray]

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG markers as libjpeg reads them before the frame: start-of-frame (C4, C8 and CC share the
# range but are not frames), the other segments with a length, and those without one.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_JPEG_SEGMENTS = _JPEG_SOF | {0xC4, 0xCC, 0xDB, 0xDC, 0xDD, 0xFE, *range(0xE0, 0xF0)}
_JPEG_STANDALONE = frozenset({0x01, *range(0xD0, 0xD8)})
_TIFF_WIDTH, _TIFF_HEIGHT = 256, 257
_TIFF_INTEGERS = {3: "H", 4: "I", 16: "Q"}  # SHORT, LONG, LONG8 (BigTIFF)
_SUN_RASTER_SIGNATURE = b"\x59\xa6\x6a\x95"


class _Unreadable(Exception):
    """The header does not give the image's size with certainty."""


def load_image(source: ImageSource, name: str | None = None) -> np.ndarray:
    """Return ``source`` as a contiguous BGR uint8 array of shape H x W x 3.

    ``name`` is what error messages call an array (a path names itself).
    """
    if isinstance(source, np.ndarray):
        return to_bgr8(source, name or "image")
    if isinstance(source, (str, os.PathLike)):
        if not os.fspath(source):   # Path("") is ".": the folder, which would be the wrong complaint
            raise InputError(f"{name or 'image'}: an empty path")
        return to_bgr8(read_image(source), str(source))
    raise InputError(f"{name or 'image'}: expected an image path or a numpy array, got {type(source).__name__}")


def read_image(path: str | os.PathLike, flags: int = cv2.IMREAD_UNCHANGED,
               size: tuple[int, int] | None = None) -> np.ndarray:
    """Decode ``path`` with ``flags`` (default ``IMREAD_UNCHANGED``: bit depth and alpha kept).

    ``size`` (height, width), where given, is the size the image must have; like the pixel
    limit it is checked on the header, before decoding.
    """
    path = Path(path)

    def fail(reason: str) -> InputError:
        return InputError(f"{path}: cannot read image ({reason})")

    return _decode(_read_file(path, fail), str(path), flags, size, fail)


def read_image_stream(stream: BinaryIO, name: str, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """Decode the image a binary stream holds (``rtd-edge infer goal.png -`` reads stdin), with a file's limits."""

    def fail(reason: str) -> InputError:
        return InputError(f"{name}: cannot read image ({reason})")

    data = stream.read(MAX_FILE_BYTES + 1)
    if not data:
        raise fail("empty input")
    if len(data) > MAX_FILE_BYTES:
        raise fail(f"more than the limit of {MAX_FILE_BYTES} bytes")
    return _decode(data, name, flags, None, fail)


def _decode(data: bytes, name: str, flags: int, size: tuple[int, int] | None, fail) -> np.ndarray:
    """The header is checked (pixel limit, ``size``) before the decoder sees a byte."""
    try:
        width, height = _header_size(data)
    except _Unreadable:
        raise fail("not an image, or corrupt") from None
    check_pixels(width, height, name)
    if size is not None and (height, width) != tuple(size):
        raise InputError(f"{name}: is {width}x{height}, expected {size[1]}x{size[0]}")
    with _quiet_opencv():
        try:
            image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
        except cv2.error as err:  # a decoder's own limits and asserts
            raise fail(f"the decoder refused it: {_opencv_reason(err)}") from None
    if image is None:
        raise fail("not an image, or corrupt")
    return image


def _read_file(path: Path, fail) -> bytes:
    """The whole file, read once: the bytes whose header is checked are the bytes decoded."""
    try:
        with open_regular_file(path) as f:
            size = os.fstat(f.fileno()).st_size
            if size == 0:
                raise fail("empty file")
            if size > MAX_FILE_BYTES:
                raise fail(f"file of {size} bytes, more than the limit of {MAX_FILE_BYTES} bytes")
            return f.read()
    except NotARegularFile as err:
        raise fail(err.problem) from None
    except OSError as err:
        raise fail(err.strerror or str(err)) from None


def to_bgr8(image: np.ndarray, name: str) -> np.ndarray:
    """Convert an OpenCV-layout array (gray, BGR, BGRA; 8- or 16-bit) to BGR uint8."""
    if image.size == 0:
        raise InputError(f"{name}: image has zero size (shape {image.shape})")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (3, 4))):
        raise InputError(f"{name}: expected a grayscale, BGR or BGRA image, got shape {image.shape}")
    check_pixels(image.shape[1], image.shape[0], name)
    if image.dtype == np.uint16:
        # round(x / 257) in integers: 65535 -> 255, and a remainder of 128.5 never occurs.
        quotient, remainder = np.divmod(image, np.uint16(257))
        image = (quotient + (remainder > 128)).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise InputError(f"{name}: {image.dtype} images are not supported; convert to 8-bit or 16-bit integers")
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    elif image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return np.ascontiguousarray(image)


def check_pixels(width: int, height: int, name: str) -> None:
    if width * height > MAX_PIXELS:
        raise InputError(
            f"{name}: image is {width}x{height} pixels, more than the limit of {MAX_PIXELS / 1e6:g} megapixels"
        )


def preprocess(bgr: np.ndarray, info: ModelInfo) -> np.ndarray:
    """BGR uint8 H x W x 3 -> float32 [1, 3, h, w] at the model's input size, normalised as it says."""
    height, width = info.input_size
    if bgr.shape[:2] != (height, width):
        # Area averaging does not alias when shrinking; it is no better than linear when enlarging.
        shrinking = bgr.shape[0] > height or bgr.shape[1] > width
        bgr = cv2.resize(bgr, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)
    if info.color_order == "RGB":
        bgr = bgr[:, :, ::-1]
    x = normalize_pixels(bgr, info.scale, info.offset)
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def resize_nearest(array: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Resize a mask or map to ``shape`` (H, W) by pixel-centre nearest neighbour; same size: as is.

    The mask and the probabilities it is summarised with go through this one mapping.
    """
    if array.shape[:2] == tuple(shape):
        return array
    return cv2.resize(array, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST_EXACT)


def _header_size(data: bytes) -> tuple[int, int]:
    """(width, height) from the header of any format read here, without decoding."""
    if data.startswith(_PNG_SIGNATURE):
        return _png_size(data)
    if data.startswith(b"\xff\xd8"):
        return _jpeg_size(data)
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return _webp_size(data)
    if data.startswith(b"BM"):
        return _bmp_size(data)
    if data[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return _tiff_size(data)
    if data[:1] == b"P" and data[1:2] in (b"1", b"2", b"3", b"4", b"5", b"6"):
        return _pnm_size(data)
    if data.startswith(_SUN_RASTER_SIGNATURE):
        return _positive(*_unpack(">II", data, 4))
    raise _Unreadable


def _unpack(fmt: str, data: bytes, offset: int) -> tuple:
    try:
        return struct.unpack_from(fmt, data, offset)
    except struct.error:
        raise _Unreadable from None  # the header ends early


def _positive(width: int, height: int) -> tuple[int, int]:
    if width <= 0 or height <= 0:
        raise _Unreadable
    return width, height


def _png_size(data: bytes) -> tuple[int, int]:
    if data[12:16] != b"IHDR":  # IHDR must come first
        raise _Unreadable
    return _positive(*_unpack(">II", data, 16))


def _jpeg_size(data: bytes) -> tuple[int, int]:
    """Walk the markers as libjpeg does up to the first frame header.

    libjpeg skips junk between markers, so a parser that stopped there would leave the size
    unread; here anything libjpeg would not read as a marker before the frame is refused.
    """
    pos = 2
    while True:
        if data[pos:pos + 1] != b"\xff":
            raise _Unreadable  # junk, or the end of the file before any frame header
        while data[pos:pos + 1] == b"\xff":  # fill bytes
            pos += 1
        code = data[pos] if pos < len(data) else None
        pos += 1
        if code in _JPEG_STANDALONE:
            continue
        if code not in _JPEG_SEGMENTS:
            raise _Unreadable  # a second SOI, a scan or the end before any frame, or no marker at all
        (length,) = _unpack(">H", data, pos)
        if code in _JPEG_SOF:
            # A height of 0 is defined later by a DNL marker, after the first scan.
            _, height, width = _unpack(">BHH", data, pos + 2)
            return _positive(width, height)
        if length < 2:
            raise _Unreadable
        pos += length


def _webp_size(data: bytes) -> tuple[int, int]:
    chunk = data[12:16]
    if chunk == b"VP8 ":  # lossy: 14-bit sizes after the key frame's start code
        if data[23:26] != b"\x9d\x01\x2a":
            raise _Unreadable
        width, height = _unpack("<HH", data, 26)
        return _positive(width & 0x3FFF, height & 0x3FFF)
    if chunk == b"VP8L":  # lossless: 14-bit sizes minus one, after the signature byte
        if data[20:21] != b"\x2f":
            raise _Unreadable
        (bits,) = _unpack("<I", data, 21)
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8X":  # extended: the canvas, 24-bit sizes minus one
        low_w, high_w, low_h, high_h = _unpack("<HBHB", data, 24)
        return (low_w | high_w << 16) + 1, (low_h | high_h << 16) + 1
    raise _Unreadable


def _bmp_size(data: bytes) -> tuple[int, int]:
    (header,) = _unpack("<I", data, 14)
    if header == 12:  # OS/2 1.x: unsigned 16-bit sizes
        return _positive(*_unpack("<HH", data, 18))
    if header < 36:  # what OpenCV's reader rejects as well
        raise _Unreadable
    width, height = _unpack("<ii", data, 18)
    return _positive(width, abs(height))  # a negative height stores the rows top-down


def _tiff_size(data: bytes) -> tuple[int, int]:
    """ImageWidth and ImageLength from the first IFD (the page OpenCV reads), either byte order."""
    order = "<" if data[:2] == b"II" else ">"
    if data[2:4] in (b"+\x00", b"\x00+"):  # BigTIFF: 8-byte offsets and counts
        offset_size, zero, offset = _unpack(order + "HHQ", data, 4)
        if (offset_size, zero) != (8, 0):
            raise _Unreadable
        count_format, entry_format = "Q", "HHQ8s"
    else:
        (offset,) = _unpack(order + "I", data, 4)
        count_format, entry_format = "H", "HHI4s"
    (count,) = _unpack(order + count_format, data, offset)
    first, entry_size = offset + struct.calcsize(count_format), struct.calcsize(order + entry_format)
    if first + count * entry_size > len(data):
        raise _Unreadable
    sizes: dict[int, int] = {}
    for i in range(count):
        tag, kind, values, value = _unpack(order + entry_format, data, first + i * entry_size)
        if tag not in (_TIFF_WIDTH, _TIFF_HEIGHT):
            continue
        if tag in sizes or values != 1 or kind not in _TIFF_INTEGERS:
            raise _Unreadable  # which of two sizes libtiff would take is not ours to guess
        (sizes[tag],) = _unpack(order + _TIFF_INTEGERS[kind], value, 0)
    if len(sizes) != 2:
        raise _Unreadable
    return _positive(sizes[_TIFF_WIDTH], sizes[_TIFF_HEIGHT])


def _pnm_size(data: bytes) -> tuple[int, int]:
    """Width and height: the first two decimal numbers after the magic, between blanks and # comments."""
    numbers: list[int] = []
    pos = 2
    while len(numbers) < 2:
        while pos < len(data) and (data[pos:pos + 1].isspace() or data[pos:pos + 1] == b"#"):
            if data[pos:pos + 1] == b"#":
                end = data.find(b"\n", pos)
                pos = len(data) if end < 0 else end
            pos += 1
        start = pos
        while data[pos:pos + 1].isdigit():
            pos += 1
        if not 0 < pos - start <= 9:  # no number, or one beyond any size the pixel limit allows
            raise _Unreadable
        numbers.append(int(data[start:pos]))
    return _positive(*numbers)


def _opencv_reason(err: cv2.error) -> str:
    """OpenCV's message without its file, line and function ('... error: (-215:Assertion failed) X in function Y').

    That is the error's ``err`` attribute; an error without one (or with a blank one) gives its own first line.
    """
    return first_line(getattr(err, "err", None) or "") or first_line(err)


@contextlib.contextmanager
def _quiet_opencv() -> Iterator[None]:
    """OpenCV logs its own warnings on a bad file; the caller reports the failure in one line."""
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(level)
