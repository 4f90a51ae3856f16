"""The size of an image, read from its file's header before any decoder sees the file.

OpenCV picks its decoder from a file's content, not its name, and has no flag that caps what a
decoder allocates: a small file can declare a picture of gigapixels. So ``rtd_edge.runtime.images``
reads a file only in a format whose header gives its size (PNG, JPEG, WebP, BMP, TIFF and BigTIFF,
PBM/PGM/PPM, Sun raster), and only after that size is checked against its pixel limit. Each parser
here reads the size the way OpenCV's decoder for that format would; a file in another format, or
one whose size cannot be read with certainty, raises ``UnreadableHeader`` and is refused undecoded.

``image_notes`` reads from the same headers what a file holds beyond the stored pixels of its first
image, which is all OpenCV reads: an EXIF orientation, more frames or pages.
"""

from __future__ import annotations

import contextlib
import struct
from itertools import islice
from typing import Iterator, NamedTuple

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG markers as libjpeg reads them before the frame: start-of-frame (C4, C8 and CC share the
# range but are not frames), the other segments with a length, and those without one.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_JPEG_SEGMENTS = _JPEG_SOF | {0xC4, 0xCC, 0xDB, 0xDC, 0xDD, 0xFE, *range(0xE0, 0xF0)}
_JPEG_STANDALONE = frozenset({0x01, *range(0xD0, 0xD8)})
_JPEG_APP1, _EXIF_PREFIX = 0xE1, b"Exif\0\0"  # EXIF: a TIFF structure in the first APP1 segment so marked
_TIFF_SIGNATURES = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")
_TIFF_WIDTH, _TIFF_HEIGHT, _TIFF_ORIENTATION = 256, 257, 274
_TIFF_INTEGERS = {3: "H", 4: "I", 16: "Q"}  # SHORT, LONG, LONG8 (BigTIFF)
_SUN_RASTER_SIGNATURE = b"\x59\xa6\x6a\x95"
_WEBP_ANIMATION = 0x02  # in VP8X's flags: the frames follow in ANMF chunks
# What a viewer does to the stored pixels to show an image of each EXIF orientation but 1 (as stored).
_ORIENTATIONS = {
    2: "mirror left to right to view",
    3: "rotate 180 degrees to view",
    4: "mirror top to bottom to view",
    5: "mirror left to right, then rotate 90 degrees counter-clockwise, to view",
    6: "rotate 90 degrees clockwise to view",
    7: "mirror left to right, then rotate 90 degrees clockwise, to view",
    8: "rotate 90 degrees counter-clockwise to view",
}
# Segments or chunks a note looks at: a crafted file of millions costs no more than a real one.
_NOTE_WALK_LIMIT = 1000


class UnreadableHeader(Exception):
    """The header does not give the image's size with certainty."""


def _format(data: bytes) -> str | None:
    """The format the header's first bytes name (the decoder OpenCV would pick), None for any other."""
    if data.startswith(_PNG_SIGNATURE):
        return "png"
    if data.startswith(b"\xff\xd8"):
        return "jpeg"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    if data.startswith(b"BM"):
        return "bmp"
    if data[:4] in _TIFF_SIGNATURES:
        return "tiff"
    if data[:1] == b"P" and data[1:2] in (b"1", b"2", b"3", b"4", b"5", b"6"):
        return "pnm"
    if data.startswith(_SUN_RASTER_SIGNATURE):
        return "sun"
    return None


def header_size(data: bytes) -> tuple[int, int]:
    """(width, height) from the header of any format this module reads, without decoding.

    Raises ``UnreadableHeader`` for any other format, or where the header does not give the size
    with certainty.
    """
    size_of = _SIZES.get(_format(data))
    if size_of is None:
        raise UnreadableHeader
    return size_of(data)


def image_notes(data: bytes) -> list[str]:
    """What the file holds beyond the stored pixels of its first image, as phrases for a warning.

    An EXIF orientation in a JPEG, PNG or WebP (OpenCV applies none under ``IMREAD_UNCHANGED``), an APNG's or
    animated WebP's frames, a TIFF's pages. A TIFF's own Orientation tag is not noted: OpenCV's TIFF
    decoder applies it whatever the flags. Only headers are read; a header that cannot be read gives no note.
    """
    notes_of = _NOTES.get(_format(data))
    try:
        return notes_of(data) if notes_of else []
    except UnreadableHeader:
        return []


def _unpack(fmt: str, data: bytes, offset: int) -> tuple:
    try:
        return struct.unpack_from(fmt, data, offset)
    except struct.error:
        raise UnreadableHeader from None  # the header ends early


def _positive(width: int, height: int) -> tuple[int, int]:
    if width <= 0 or height <= 0:
        raise UnreadableHeader
    return width, height


def _png_size(data: bytes) -> tuple[int, int]:
    if data[12:16] != b"IHDR":  # IHDR must come first
        raise UnreadableHeader
    return _positive(*_unpack(">II", data, 16))


def _jpeg_size(data: bytes) -> tuple[int, int]:
    frame = next(start for code, start, _ in _jpeg_segments(data) if code in _JPEG_SOF)
    # A height of 0 is defined later by a DNL marker, after the first scan.
    _, height, width = _unpack(">BHH", data, frame)
    return _positive(width, height)


def _jpeg_segments(data: bytes) -> Iterator[tuple[int, int, int]]:
    """(marker, start, end) of each segment's payload, walking the markers as libjpeg does; the walk ends
    with the first frame header.

    libjpeg skips junk between markers, so a parser that stopped there would leave the size
    unread; here anything libjpeg would not read as a marker before the frame is refused.
    """
    pos = 2
    while True:
        if data[pos:pos + 1] != b"\xff":
            raise UnreadableHeader  # junk, or the end of the file before any frame header
        while data[pos:pos + 1] == b"\xff":  # fill bytes
            pos += 1
        code = data[pos] if pos < len(data) else None
        pos += 1
        if code in _JPEG_STANDALONE:
            continue
        if code not in _JPEG_SEGMENTS:
            raise UnreadableHeader  # a second SOI, a scan or the end before any frame, or no marker at all
        (length,) = _unpack(">H", data, pos)
        yield code, pos + 2, pos + length
        if code in _JPEG_SOF:
            return
        if length < 2:
            raise UnreadableHeader
        pos += length


def _webp_size(data: bytes) -> tuple[int, int]:
    chunk = data[12:16]
    if chunk == b"VP8 ":  # lossy: 14-bit sizes after the key frame's start code
        if data[23:26] != b"\x9d\x01\x2a":
            raise UnreadableHeader
        width, height = _unpack("<HH", data, 26)
        return _positive(width & 0x3FFF, height & 0x3FFF)
    if chunk == b"VP8L":  # lossless: 14-bit sizes minus one, after the signature byte
        if data[20:21] != b"\x2f":
            raise UnreadableHeader
        (bits,) = _unpack("<I", data, 21)
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8X":  # extended: the canvas, 24-bit sizes minus one
        low_w, high_w, low_h, high_h = _unpack("<HBHB", data, 24)
        return (low_w | high_w << 16) + 1, (low_h | high_h << 16) + 1
    raise UnreadableHeader


def _bmp_size(data: bytes) -> tuple[int, int]:
    (header,) = _unpack("<I", data, 14)
    if header == 12:  # OS/2 1.x: unsigned 16-bit sizes
        return _positive(*_unpack("<HH", data, 18))
    if header < 36:  # what OpenCV's reader rejects as well
        raise UnreadableHeader
    width, height = _unpack("<ii", data, 18)
    return _positive(width, abs(height))  # a negative height stores the rows top-down


class _Ifd(NamedTuple):
    """A TIFF structure's first IFD: the page OpenCV reads, or an EXIF's main image."""

    order: str  # struct's byte order
    entries: Iterator[tuple[int, int, int, bytes]]  # (tag, type, count, value field), read as iterated
    next_offset: int  # of the next IFD; 0: none, or the file ends before saying


def _tiff_ifd(data: bytes) -> _Ifd:
    """The first IFD of a TIFF structure in either byte order, classic or BigTIFF."""
    order = "<" if data[:2] == b"II" else ">"
    if data[2:4] in (b"+\x00", b"\x00+"):  # BigTIFF: 8-byte offsets and counts
        offset_size, zero, offset = _unpack(order + "HHQ", data, 4)
        if (offset_size, zero) != (8, 0):
            raise UnreadableHeader
        count_format, entry_format, offset_format = "Q", "HHQ8s", "Q"
    else:
        (offset,) = _unpack(order + "I", data, 4)
        count_format, entry_format, offset_format = "H", "HHI4s", "I"
    (count,) = _unpack(order + count_format, data, offset)
    first, entry_size = offset + struct.calcsize(count_format), struct.calcsize(order + entry_format)
    end = first + count * entry_size
    if end > len(data):
        raise UnreadableHeader
    entries = (_unpack(order + entry_format, data, first + i * entry_size) for i in range(count))
    next_offset = 0
    with contextlib.suppress(UnreadableHeader):
        (next_offset,) = _unpack(order + offset_format, data, end)
    return _Ifd(order, entries, next_offset)


def _tiff_integer(ifd: _Ifd, kind: int, values: int, value: bytes) -> int:
    """An entry's value where it is one integer, as libtiff reads a size or an orientation."""
    if values != 1 or kind not in _TIFF_INTEGERS:
        raise UnreadableHeader
    return _unpack(ifd.order + _TIFF_INTEGERS[kind], value, 0)[0]


def _tiff_size(data: bytes) -> tuple[int, int]:
    """ImageWidth and ImageLength from the first IFD (the page OpenCV reads)."""
    ifd = _tiff_ifd(data)
    sizes: dict[int, int] = {}
    for tag, kind, values, value in ifd.entries:
        if tag not in (_TIFF_WIDTH, _TIFF_HEIGHT):
            continue
        if tag in sizes:
            raise UnreadableHeader  # which of two sizes libtiff would take is not ours to guess
        sizes[tag] = _tiff_integer(ifd, kind, values, value)
    if len(sizes) != 2:
        raise UnreadableHeader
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
            raise UnreadableHeader
        numbers.append(int(data[start:pos]))
    return _positive(*numbers)


def _png_notes(data: bytes) -> list[str]:
    notes = []
    for kind, chunk in islice(_png_chunks(data), _NOTE_WALK_LIMIT):
        if kind == b"acTL":  # APNG: the frame count, then the loop count
            (frames,) = _unpack(">I", chunk, 0)
            notes += [f"APNG of {frames} frames; the first is read"] if frames > 1 else []
        elif kind == b"eXIf":  # the TIFF structure itself, without JPEG's prefix
            notes += _exif_notes(chunk)
    return notes


def _png_chunks(data: bytes) -> Iterator[tuple[bytes, bytes]]:
    """(type, data) of each chunk before the image data, where acTL and eXIf must be."""
    pos = len(_PNG_SIGNATURE)
    while pos + 8 <= len(data):
        length, kind = _unpack(">I4s", data, pos)
        if kind == b"IDAT":
            return
        yield kind, data[pos + 8:pos + 8 + length]
        pos += 12 + length  # length, type, data, CRC


def _jpeg_notes(data: bytes) -> list[str]:
    for code, start, end in islice(_jpeg_segments(data), _NOTE_WALK_LIMIT):
        if code == _JPEG_APP1 and data[start:start + len(_EXIF_PREFIX)] == _EXIF_PREFIX:
            return _exif_notes(data[start + len(_EXIF_PREFIX):end])
    return []


def _webp_notes(data: bytes) -> list[str]:
    if data[12:16] == b"VP8X" and data[20:21] and data[20] & _WEBP_ANIMATION:
        return ["animated; the first frame is read"]
    for kind, chunk in islice(_riff_chunks(data), _NOTE_WALK_LIMIT):
        if kind == b"EXIF":   # the TIFF structure, some writers putting JPEG's "Exif\0\0" before it
            return _exif_notes(chunk[len(_EXIF_PREFIX):] if chunk.startswith(_EXIF_PREFIX) else chunk)
    return []


def _riff_chunks(data: bytes) -> Iterator[tuple[bytes, bytes]]:
    """(fourcc, data) of each chunk of a WebP's RIFF container (libwebp applies no EXIF orientation)."""
    pos = 12   # RIFF, its size, WEBP
    while pos + 8 <= len(data):
        kind, length = _unpack("<4sI", data, pos)
        yield kind, data[pos + 8:pos + 8 + length]
        pos += 8 + length + (length & 1)   # chunks are padded to an even length


def _tiff_notes(data: bytes) -> list[str]:
    # An offset past the end names no page (and libtiff reads the first one all the same).
    return ["more than one page; the first is read"] if 0 < _tiff_ifd(data).next_offset < len(data) else []


def _exif_notes(tiff: bytes) -> list[str]:
    """The note on the Orientation of an EXIF's main image (its IFD0), if it is not 1 (as stored)."""
    if tiff[:4] not in _TIFF_SIGNATURES:
        return []
    ifd = _tiff_ifd(tiff)
    for tag, kind, values, value in ifd.entries:
        if tag == _TIFF_ORIENTATION:
            orientation = _tiff_integer(ifd, kind, values, value)
            meaning = _ORIENTATIONS.get(orientation)  # 1, or a value no viewer knows: nothing to say
            return [f"EXIF orientation {orientation} ({meaning}) is not applied"] if meaning else []
    return []


def _sun_size(data: bytes) -> tuple[int, int]:
    return _positive(*_unpack(">II", data, 4))


# Each format's reader, by _format's name: its size, and what it holds beyond its first image's pixels.
_SIZES = {"png": _png_size, "jpeg": _jpeg_size, "webp": _webp_size, "bmp": _bmp_size, "tiff": _tiff_size,
          "pnm": _pnm_size, "sun": _sun_size}
_NOTES = {"png": _png_notes, "jpeg": _jpeg_notes, "webp": _webp_notes, "tiff": _tiff_notes}
