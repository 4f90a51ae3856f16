"""Reading any image a user has and turning it into the model's input tensor.

Accepted: a file path or a numpy array in OpenCV's layout (H x W grayscale, H x W x 1, BGR or
BGRA), 8-bit or 16-bit, of any size up to MAX_PIXELS. Float images are refused: their range
(0..1? 0..255? HDR?) cannot be guessed, so the caller converts them. Alpha is dropped and 16-bit
is scaled to 8-bit as round(x / 257). EXIF orientation is not applied (``IMREAD_UNCHANGED``
keeps the stored pixels; only a TIFF's own Orientation tag is, by OpenCV's TIFF decoder), so the
mask lines up with the pixels read, and a file read by path or from bytes warns (``ImageNote``) where
it holds an orientation so ignored, or frames or pages past the first.

A file is read only in a format whose header gives its size (PNG, JPEG, WebP, BMP, TIFF and
BigTIFF, PBM/PGM/PPM, Sun raster), and only after that size is checked: OpenCV picks its decoder
from the content, not the name, and has no flag that caps what a decoder allocates. Files in
other formats, and files whose size cannot be read with certainty, are refused undecoded. The
header parsers live in ``rtd_edge.runtime.image_headers``.
"""

from __future__ import annotations

import contextlib
import os
import warnings
from pathlib import Path
from typing import BinaryIO, Iterator, Union

import cv2
import numpy as np

from rtd_edge.model.contract import normalize_pixels
from rtd_edge.errors import InputError, first_line
from rtd_edge.files.inputs import NotARegularFile, open_regular_file
from rtd_edge.runtime.image_headers import UnreadableHeader, header_size, image_notes
from rtd_edge.model.contract import ModelInfo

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


class ImageNote(UserWarning):
    """A file holds more than the pixels read (an EXIF orientation not applied, more frames or pages): a
    changed-looking mask may come from that, so the user is told."""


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
    return decode_image(stream.read(MAX_FILE_BYTES + 1), name, flags)


def decode_image(data: bytes, name: str, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """Decode an image held in memory (a stream's bytes, a ROS CompressedImage's), with a file's limits."""

    def fail(reason: str) -> InputError:
        return InputError(f"{name}: cannot read image ({reason})")

    if not data:
        raise fail("empty input")
    if len(data) > MAX_FILE_BYTES:
        raise fail(f"more than the limit of {MAX_FILE_BYTES} bytes")
    return _decode(data, name, flags, None, fail)


def _decode(data: bytes, name: str, flags: int, size: tuple[int, int] | None, fail) -> np.ndarray:
    """The header is checked (pixel limit, ``size``) before the decoder sees a byte."""
    try:
        width, height = header_size(data)
    except UnreadableHeader:
        raise fail("not an image, or corrupt") from None
    check_pixels(width, height, name)
    # Either way round on the header: a TIFF's Orientation 5-8, which OpenCV applies, turns the stored size.
    if size is not None and tuple(size) not in ((height, width), (width, height)):
        raise InputError(f"{name}: is {width}x{height}, expected {size[1]}x{size[0]}")
    with _quiet_opencv():
        try:
            image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
        except cv2.error as err:  # a decoder's own limits and asserts
            raise fail(f"the decoder refused it: {opencv_reason(err)}") from None
    if image is None:
        raise fail("not an image, or corrupt")
    if size is not None and image.shape[:2] != tuple(size):
        raise InputError(f"{name}: is {image.shape[1]}x{image.shape[0]} as decoded, expected {size[1]}x{size[0]}")
    for note in image_notes(data):
        warnings.warn(f"{name}: {note}", ImageNote)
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


def pixels(bgr: np.ndarray, info: ModelInfo) -> np.ndarray:
    """BGR uint8 H x W x 3 -> uint8 [1, h, w, 3] at the model's input size, in its colour order: what the
    runtime feeds a backend, which normalizes them as the contract says (OpenVINO inside its graphs)."""
    height, width = info.input_size
    if bgr.shape[:2] != (height, width):
        # Area averaging does not alias when shrinking; it is no better than linear when enlarging.
        shrinking = bgr.shape[0] > height or bgr.shape[1] > width
        bgr = cv2.resize(bgr, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)
    if info.color_order == "RGB":
        bgr = bgr[:, :, ::-1]
    return np.ascontiguousarray(bgr)[None]


def normalized(pixels: np.ndarray, info: ModelInfo) -> np.ndarray:
    """uint8 [1, h, w, 3] pixels -> the ONNX contract's float32 [1, 3, h, w] input, normalized as it says."""
    # channels first while the pixels are bytes (a quarter of the float32 copy's), then normalized
    return normalize_pixels(np.ascontiguousarray(pixels.transpose(0, 3, 1, 2)), info.scale, info.offset)


def preprocess(bgr: np.ndarray, info: ModelInfo) -> np.ndarray:
    """BGR uint8 H x W x 3 -> the ONNX contract's float32 [1, 3, h, w] input (for a graph run as exported)."""
    return normalized(pixels(bgr, info), info)


def resize_nearest(array: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Resize a mask or map to ``shape`` (H, W) by pixel-centre nearest neighbour; same size: as is.

    The mask and the probabilities it is summarised with go through this one mapping.
    """
    if array.shape[:2] == tuple(shape):
        return array
    return cv2.resize(array, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST_EXACT)


def opencv_reason(err: cv2.error) -> str:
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
