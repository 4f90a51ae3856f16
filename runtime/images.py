"""Reading any image a user has and turning it into the model's input tensor.

Accepted: a file path (anything ``cv2.imread`` decodes) or a numpy array in OpenCV's layout
(H x W grayscale, H x W x 1, BGR or BGRA), 8-bit or 16-bit, of any size. Float images are
refused: their range (0..1? 0..255? HDR?) cannot be guessed, so the caller converts them.
Alpha is dropped and 16-bit is scaled to 8-bit as round(x / 257). EXIF orientation is not
applied (``IMREAD_UNCHANGED`` keeps the stored pixels), so the mask lines up with the file's pixels.
"""

from __future__ import annotations

import contextlib
import os
import struct
from pathlib import Path
from typing import BinaryIO, Iterator, Union

import cv2
import numpy as np

from rtd_edge.errors import InputError
from rtd_edge.runtime.model_info import ModelInfo

# Larger images are refused before decoding where the header tells the size (PNG, JPEG), so a
# malicious or mistaken file cannot exhaust the robot's memory. 100 MP is a 12k x 8k photo.
MAX_PIXELS = 100_000_000

# What a folder of images may hold; other files are not images and are left alone.
IMAGE_SUFFIXES = frozenset({
    ".png", ".jpg", ".jpeg", ".jpe", ".bmp", ".dib", ".tif", ".tiff", ".webp",
    ".jp2", ".pbm", ".pgm", ".ppm", ".pnm", ".pxm", ".sr", ".ras",
})

ImageSource = Union[str, os.PathLike, np.ndarray]

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers carry the size; C4, C8 and CC share the range but are not frames.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_JPEG_NO_LENGTH = frozenset({0x01, 0xD8, *range(0xD0, 0xD8)})


def load_image(source: ImageSource, name: str | None = None) -> np.ndarray:
    """Return ``source`` as a contiguous BGR uint8 array of shape H x W x 3.

    ``name`` is what error messages call an array (a path names itself).
    """
    if isinstance(source, np.ndarray):
        return to_bgr8(source, name or "image")
    if isinstance(source, (str, os.PathLike)):
        return to_bgr8(read_image(source), str(source))
    raise InputError(f"{name or 'image'}: expected an image path or a numpy array, got {type(source).__name__}")


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Decode ``path`` as stored (``IMREAD_UNCHANGED``: bit depth and alpha kept)."""
    path = Path(path)

    def fail(reason: str) -> InputError:
        return InputError(f"{path}: cannot read image ({reason})")

    if path.is_dir():
        raise fail("is a folder")
    try:
        with open(path, "rb") as f:
            if os.fstat(f.fileno()).st_size == 0:
                raise fail("empty file")
            size = _header_size(f)
    except FileNotFoundError:
        raise fail("no such file") from None
    except OSError as err:
        raise fail(err.strerror or str(err)) from None
    if size is not None:
        check_pixels(size[0], size[1], str(path))
    with _quiet_opencv():
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise fail("not an image, or corrupt")
    return image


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
    # float32 arithmetic throughout, so scale 1/128 and offset -1 equal the reference's x / 128 - 1 bit for bit.
    x = bgr.astype(np.float32) * np.float32(info.scale) + np.float32(info.offset)
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def resize_nearest(array: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Resize a mask or map to ``shape`` (H, W) by pixel-centre nearest neighbour; same size: as is.

    The mask and the probabilities it is summarised with go through this one mapping.
    """
    if array.shape[:2] == tuple(shape):
        return array
    return cv2.resize(array, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST_EXACT)


def _header_size(f: BinaryIO) -> tuple[int, int] | None:
    """(width, height) from a PNG or JPEG header without decoding; None for other formats."""
    head = f.read(24)
    if head.startswith(_PNG_SIGNATURE) and head[12:16] == b"IHDR":
        return struct.unpack(">II", head[16:24])
    if not head.startswith(b"\xff\xd8"):
        return None
    f.seek(2)
    while True:
        byte = f.read(1)
        if byte != b"\xff":
            return None  # end of file or not a marker: let the decoder judge
        marker = f.read(1)
        while marker == b"\xff":  # fill bytes
            marker = f.read(1)
        if not marker:
            return None
        code = marker[0]
        if code in _JPEG_NO_LENGTH:
            continue
        length_bytes = f.read(2)
        if len(length_bytes) < 2:
            return None
        length = struct.unpack(">H", length_bytes)[0]
        if code in _JPEG_SOF:
            frame = f.read(5)
            if len(frame) < 5:
                return None
            height, width = struct.unpack(">HH", frame[1:5])
            return width, height
        if code in (0xD9, 0xDA) or length < 2:
            return None  # end of image or start of scan before any frame header
        f.seek(length - 2, os.SEEK_CUR)


@contextlib.contextmanager
def _quiet_opencv() -> Iterator[None]:
    """OpenCV logs its own warnings on a bad file; the caller reports the failure in one line."""
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(level)
