"""A file that holds more than the pixels read (an EXIF orientation not applied, more frames or pages) says so:
``image_notes`` from its header, an ``ImageNote`` warning where it is decoded, one line from the CLI."""

from __future__ import annotations

import struct
import warnings
import zlib

import cv2
import numpy as np
import pytest

import rtd_edge.cli
from rtd_edge.runtime.image_headers import image_notes
from rtd_edge.runtime.images import ImageNote, decode_image, read_image

ROTATE_90 = "EXIF orientation 6 (rotate 90 degrees clockwise to view) is not applied"
PNG_HEADER_END = 33  # the signature and the IHDR chunk


def picture(height: int = 24, width: int = 32) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 255, (height, width, 3), dtype=np.uint8)


def exif(orientation: int, order: str = "<") -> bytes:
    """A TIFF structure as EXIF holds it: IFD0 of one entry, Orientation (SHORT), and no IFD1."""
    magic = b"II*\0" if order == "<" else b"MM\0*"
    return magic + struct.pack(order + "IHHHIHHI", 8, 1, 274, 3, 1, orientation, 0, 0)


def jpeg_with_exif(tiff: bytes) -> bytes:
    """A JPEG whose first segment is an APP1 holding ``tiff`` as EXIF."""
    jpeg = cv2.imencode(".jpg", picture())[1].tobytes()
    payload = b"Exif\0\0" + tiff
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + jpeg[2:]


def png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_with(kind: bytes, data: bytes, image: np.ndarray | None = None) -> bytes:
    """A PNG with the chunk ``kind`` right after IHDR."""
    png = cv2.imencode(".png", picture() if image is None else image)[1].tobytes()
    return png[:PNG_HEADER_END] + png_chunk(kind, data) + png[PNG_HEADER_END:]


def gray_tiff(pixels: np.ndarray, orientation: int) -> bytes:
    """An uncompressed 8-bit grayscale TIFF of one strip with an Orientation tag."""
    height, width = pixels.shape
    tags = [(256, width), (257, height), (258, 8), (259, 1), (262, 1), (273, 0), (274, orientation),
            (277, 1), (278, height), (279, width * height)]
    strip = 8 + 2 + 12 * len(tags) + 4   # the header, the IFD, then the pixels
    entries = b"".join(struct.pack("<HHII", tag, 4, 1, strip if tag == 273 else value) for tag, value in tags)
    return b"II*\0" + struct.pack("<IH", 8, len(tags)) + entries + struct.pack("<I", 0) + pixels.tobytes()


@pytest.mark.parametrize("order", ["<", ">"])
def test_a_jpeg_exif_orientation_is_noted(order):
    assert image_notes(jpeg_with_exif(exif(6, order))) == [ROTATE_90]


def test_a_jpeg_exif_orientation_1_is_no_note():
    assert image_notes(jpeg_with_exif(exif(1))) == []


def test_a_png_exif_chunk_orientation_is_noted():
    assert image_notes(png_with(b"eXIf", exif(6, ">"))) == [ROTATE_90]


@pytest.mark.parametrize("orientation, meaning, view", [
    (2, "mirror left to right to view", lambda a: a[:, ::-1]),
    (3, "rotate 180 degrees to view", lambda a: a[::-1, ::-1]),
    (4, "mirror top to bottom to view", lambda a: a[::-1]),
    (5, "mirror left to right, then rotate 90 degrees counter-clockwise, to view", lambda a: np.rot90(a[:, ::-1])),
    (6, "rotate 90 degrees clockwise to view", lambda a: np.rot90(a, -1)),
    (7, "mirror left to right, then rotate 90 degrees clockwise, to view", lambda a: np.rot90(a[:, ::-1], -1)),
    (8, "rotate 90 degrees counter-clockwise to view", lambda a: np.rot90(a)),
])
def test_each_orientation_says_what_a_viewer_does(orientation, meaning, view):
    """The words are checked against OpenCV's IMREAD_COLOR, which applies the orientation (losslessly, in a PNG)."""
    stored = picture()
    png = png_with(b"eXIf", exif(orientation), stored)
    assert image_notes(png) == [f"EXIF orientation {orientation} ({meaning}) is not applied"]
    assert np.array_equal(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), view(stored))


def test_an_apng_is_noted():
    assert image_notes(png_with(b"acTL", struct.pack(">II", 3, 0))) == ["APNG of 3 frames; the first is read"]


def test_an_animated_webp_is_noted():
    # The header alone: RIFF, then VP8X with the animation flag and a 32 x 24 canvas.
    vp8x = b"VP8X" + struct.pack("<I", 10) + b"\x02\0\0\0" + (31).to_bytes(3, "little") + (23).to_bytes(3, "little")
    assert image_notes(b"RIFF" + struct.pack("<I", 4 + len(vp8x)) + b"WEBP" + vp8x) == \
        ["animated; the first frame is read"]


def webp_with_exif(tiff: bytes, prefix: bytes = b"") -> bytes:
    """An extended WebP (VP8X with the EXIF flag) of the picture, its EXIF chunk after the image data."""
    simple = cv2.imencode(".webp", picture())[1].tobytes()   # RIFF, size, WEBP, then the VP8 chunk
    vp8x = b"VP8X" + struct.pack("<I", 10) + b"\x08\0\0\0" + (31).to_bytes(3, "little") + (23).to_bytes(3, "little")
    payload = prefix + tiff
    chunk = b"EXIF" + struct.pack("<I", len(payload)) + payload + b"\0" * (len(payload) & 1)
    body = b"WEBP" + vp8x + simple[12:] + chunk
    return b"RIFF" + struct.pack("<I", len(body)) + body


@pytest.mark.parametrize("prefix", [b"", b"Exif\0\0"], ids=["bare", "jpeg-prefix"])
def test_a_webp_exif_orientation_is_noted_as_opencv_does_not_apply_it(prefix):
    webp = webp_with_exif(exif(6), prefix)
    decoded = cv2.imdecode(np.frombuffer(webp, np.uint8), cv2.IMREAD_UNCHANGED)
    assert decoded.shape[:2] == (24, 32)          # as stored: not turned
    assert image_notes(webp) == [ROTATE_90]
    assert image_notes(webp_with_exif(exif(1))) == []


def test_a_two_page_tiff_is_noted(tmp_path):
    assert cv2.imwritemulti(str(tmp_path / "two.tif"), [picture(), picture()])
    assert image_notes((tmp_path / "two.tif").read_bytes()) == ["more than one page; the first is read"]


def test_a_tiff_orientation_is_no_note_as_opencv_applies_it():
    stored = picture()[:, :, 0]
    tiff = gray_tiff(stored, 6)
    assert np.array_equal(cv2.imdecode(np.frombuffer(tiff, np.uint8), cv2.IMREAD_UNCHANGED), np.rot90(stored, -1))
    assert image_notes(tiff) == []


def test_a_size_is_checked_on_the_image_as_decoded_for_a_turned_tiff(tmp_path):
    from rtd_edge.errors import InputError

    path = tmp_path / "turned.tif"
    path.write_bytes(gray_tiff(picture()[:, :, 0], 6))     # stored 32 wide, 24 tall: decoded 24 wide, 32 tall
    assert read_image(path, size=(32, 24)).shape == (32, 24)
    with pytest.raises(InputError, match=r"is 24x32 as decoded, expected 32x24"):
        read_image(path, size=(24, 32))


@pytest.mark.parametrize("suffix", [".png", ".jpg", ".tif", ".webp"])
def test_a_plain_file_is_no_note(suffix):
    assert image_notes(cv2.imencode(suffix, picture())[1].tobytes()) == []


@pytest.mark.parametrize("tiff", [
    exif(6)[:14],                                      # truncated inside the IFD
    b"II*\0" + struct.pack("<I", 4000) + exif(6)[8:],  # the IFD's offset past the end
    exif(6).replace(struct.pack("<HHI", 274, 3, 1), struct.pack("<HHI", 274, 3, 2)),  # two values
    b"II*\0",
    b"",
    b"junk" * 10,
], ids=["truncated", "offset-past-end", "two-values", "header-only", "empty", "junk"])
def test_junk_exif_is_no_note(tiff):
    assert image_notes(jpeg_with_exif(tiff)) == []
    assert image_notes(png_with(b"eXIf", tiff)) == []


def test_no_damage_to_a_file_raises(tmp_path):
    """Every truncation, and bytes changed at random, of each kind of noted file: notes or none, never an error."""
    assert cv2.imwritemulti(str(tmp_path / "two.tif"), [picture(), picture()])
    files = [jpeg_with_exif(exif(6)), png_with(b"eXIf", exif(6)), png_with(b"acTL", struct.pack(">II", 3, 0)),
             (tmp_path / "two.tif").read_bytes(), gray_tiff(picture()[:, :, 0], 6)]
    rng = np.random.default_rng(1)
    for data in files:
        for end in range(len(data)):
            assert isinstance(image_notes(data[:end]), list)
        for _ in range(300):
            damaged = bytearray(data)
            damaged[rng.integers(0, min(len(data), 200))] = rng.integers(0, 256)  # in the header
            assert isinstance(image_notes(bytes(damaged)), list)


def test_a_file_decoded_warns_with_its_name(tmp_path):
    path = tmp_path / "cur.jpg"
    path.write_bytes(jpeg_with_exif(exif(6)))
    with pytest.warns(ImageNote) as caught:
        read_image(path)
    assert [str(w.message) for w in caught] == [f"{path}: {ROTATE_90}"]


def test_bytes_decoded_warn_with_their_name():
    """Stdin's bytes and a ROS CompressedImage's are decoded alike."""
    with pytest.warns(ImageNote, match=r"^/camera/image: APNG of 3 frames; the first is read$"):
        decode_image(png_with(b"acTL", struct.pack(">II", 3, 0)), "/camera/image")


def test_a_plain_file_decoded_does_not_warn(tmp_path):
    path = tmp_path / "plain.jpg"
    path.write_bytes(cv2.imencode(".jpg", picture())[1].tobytes())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_image(path)


def infer(capsys, *args) -> tuple[int, str]:
    code = rtd_edge.cli.main(["infer", *map(str, args), "--model", "small", "--backend", "onnxruntime"])
    return code, capsys.readouterr().err


def test_infer_says_it_in_one_line(tmp_path, capsys):
    goal, current = tmp_path / "goal.jpg", tmp_path / "cur.jpg"
    goal.write_bytes(cv2.imencode(".jpg", picture())[1].tobytes())
    current.write_bytes(jpeg_with_exif(exif(6)))
    code, err = infer(capsys, goal, current)
    assert code == 0, err
    assert [line for line in err.splitlines() if "warning" in line.lower() or "ImageNote" in line] == \
        [f"rtd-edge infer: warning: {current}: {ROTATE_90}"]


def test_infer_says_it_once_for_a_file_read_twice(tmp_path, capsys):
    current = tmp_path / "cur.jpg"
    current.write_bytes(jpeg_with_exif(exif(6)))
    with warnings.catch_warnings():
        warnings.simplefilter("always")   # a user's -W always: still one line
        code, err = infer(capsys, current, current)
    assert code == 0, err
    assert err.count(ROTATE_90) == 1, err
