"""The real-photo check's pairs: photographs that a package installs, and deterministic edits of them.

Photos (no download: the files ship inside the packages): scikit-learn's ``china`` and ``flower``
(``sklearn.datasets.load_sample_image``) and, where scikit-image is installed (the [dev] extra), its
``coffee``, ``chelsea``, ``astronaut`` and ``rocket`` (``skimage.data``). Each is resized to WIDTH pixels
wide, BGR uint8; the detector resizes to its input itself.

Each case makes (goal, current, truth) from one photo; the truth mask is in the current's frame, None
where nothing was moved. Every parameter is a constant here and is recorded by ``describe``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from rtd_edge.errors import InputError

WIDTH = 640

BRIGHTNESS = 0.30                 # +-30 % of every pixel value
WARM_GAINS_BGR = (0.85, 1.0, 1.15)  # a warmer white balance: blue down, red up
NOISE_SIGMA = 8.0                 # Gaussian noise, grey levels
NOISE_SEED = 0
JPEG_QUALITY = 60
ROTATION_DEG = 2.0                # camera motion about the image centre, nothing moved
SCALE = 1.02
SHIFT_PX = (5, -3)                # x, y
PATCH_SIDE = WIDTH // 8           # an object-sized square, 80 px at 640 wide
INPAINT_RADIUS = 7                # the vacated place filled from its surroundings (cv2.INPAINT_TELEA)


def _sklearn(file: str) -> Callable[[], np.ndarray]:
    def load() -> np.ndarray:
        from sklearn.datasets import load_sample_image
        return load_sample_image(file)
    return load


def _skimage(name: str) -> Callable[[], np.ndarray]:
    def load() -> np.ndarray:
        import skimage.data
        return getattr(skimage.data, name)()
    return load


# name -> (package, where in it, RGB loader)
PHOTOS = {
    "china": ("scikit-learn", "china.jpg", _sklearn("china.jpg")),
    "flower": ("scikit-learn", "flower.jpg", _sklearn("flower.jpg")),
    "coffee": ("scikit-image", "skimage.data.coffee", _skimage("coffee")),
    "chelsea": ("scikit-image", "skimage.data.chelsea", _skimage("chelsea")),
    "astronaut": ("scikit-image", "skimage.data.astronaut", _skimage("astronaut")),
    "rocket": ("scikit-image", "skimage.data.rocket", _skimage("rocket")),
}


def available_photos() -> list[str]:
    """The photos whose package is installed, in PHOTOS' order."""
    import importlib.util

    modules = {"scikit-learn": "sklearn", "scikit-image": "skimage"}
    return [name for name, (package, _, _) in PHOTOS.items() if importlib.util.find_spec(modules[package])]


def load_photo(name: str) -> np.ndarray:
    """Photo ``name``, BGR uint8, WIDTH pixels wide (its aspect kept)."""
    if name not in PHOTOS:
        raise InputError(f"{name}: no such photo (one of {', '.join(PHOTOS)})")
    package, _, load = PHOTOS[name]
    try:
        rgb = load()
    except ImportError:
        raise InputError(f"photo {name} needs {package} (pip install '.[dev]')") from None
    h, w = rgb.shape[:2]
    size = (WIDTH, round(h * WIDTH / w))
    shrink = w > WIDTH
    resized = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return cv2.cvtColor(resized, cv2.COLOR_RGB2BGR)


@dataclass(frozen=True)
class Move:
    """A PATCH_SIDE square cut at ``source`` and pasted at ``target`` (top-left corners, x, y)."""

    source: tuple[int, int]
    target: tuple[int, int]


def choose_move(image: np.ndarray) -> Move:
    """The most textured square (an object rather than a wall) to the place where it differs most from
    what is there (so the move shows), on a grid of half-patch steps away from the border (so the camera
    motion keeps both in view); the first such place wins a tie."""
    side, h, w = PATCH_SIDE, *image.shape[:2]
    step = side // 2
    corners = [(x, y) for y in range(step, h - side - step + 1, step) for x in range(step, w - side - step + 1, step)]
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)
    source = max(corners, key=lambda c: float(grey[c[1]:c[1] + side, c[0]:c[0] + side].std()))
    patch = image[source[1]:source[1] + side, source[0]:source[0] + side].astype(np.int16)
    apart = [c for c in corners if abs(c[0] - source[0]) > side or abs(c[1] - source[1]) > side]
    target = max(apart, key=lambda c: float(np.abs(image[c[1]:c[1] + side, c[0]:c[0] + side] - patch).mean()))
    return Move(source, target)


def _square(shape: tuple[int, ...], corner: tuple[int, int]) -> np.ndarray:
    mask = np.zeros(shape[:2], bool)
    mask[corner[1]:corner[1] + PATCH_SIDE, corner[0]:corner[0] + PATCH_SIDE] = True
    return mask


def move_patch(image: np.ndarray, move: Move) -> tuple[np.ndarray, np.ndarray]:
    """(the image with the patch moved, the truth: both places)."""
    vacated, placed = _square(image.shape, move.source), _square(image.shape, move.target)
    (sx, sy), (tx, ty), side = move.source, move.target, PATCH_SIDE
    moved = cv2.inpaint(image, vacated.view(np.uint8), INPAINT_RADIUS, cv2.INPAINT_TELEA)
    moved[ty:ty + side, tx:tx + side] = image[sy:sy + side, sx:sx + side]
    return moved, vacated | placed


def camera_motion(image: np.ndarray, nearest: bool = False) -> np.ndarray:
    """The view after the camera turned ROTATION_DEG, zoomed SCALE and shifted SHIFT_PX. New content at the
    border is mirrored from the image (a real camera would see more room); a mask is warped nearest."""
    h, w = image.shape[:2]
    matrix = cv2.getRotationMatrix2D((w / 2, h / 2), ROTATION_DEG, SCALE)
    matrix[:, 2] += SHIFT_PX
    if nearest:
        return cv2.warpAffine(image.view(np.uint8), matrix, (w, h), flags=cv2.INTER_NEAREST,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0).view(bool)
    return cv2.warpAffine(image, matrix, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)


def _scaled(image: np.ndarray, gains) -> np.ndarray:
    return np.clip(image.astype(np.float32) * np.asarray(gains, np.float32), 0, 255).round().astype(np.uint8)


def noisy_jpeg(image: np.ndarray) -> np.ndarray:
    noise = np.random.default_rng(NOISE_SEED).normal(0.0, NOISE_SIGMA, image.shape)
    noisy = np.clip(image + noise, 0, 255).round().astype(np.uint8)
    ok, data = cv2.imencode(".jpg", noisy, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError("OpenCV could not encode JPEG")
    return cv2.imdecode(data, cv2.IMREAD_COLOR)


Pair = tuple[np.ndarray, np.ndarray, "np.ndarray | None"]   # goal, current, truth (None: nothing moved)


def _moved(photo: np.ndarray) -> Pair:
    moved, truth = move_patch(photo, choose_move(photo))
    return photo, moved, truth


def _moved_with_camera(photo: np.ndarray) -> Pair:
    _, moved, truth = _moved(photo)
    return photo, camera_motion(moved), camera_motion(truth, nearest=True)


def _swapped(photo: np.ndarray) -> Pair:
    _, moved, truth = _moved(photo)   # no camera motion: the truth is in both images' frame
    return moved, photo, truth


# name -> (what it does, photo -> (goal, current, truth))
CASES: dict[str, tuple[str, Callable[[np.ndarray], Pair]]] = {
    "identical": ("the photo against itself", lambda p: (p, p.copy(), None)),
    "brighter": (f"every value x{1 + BRIGHTNESS:.2f}", lambda p: (p, _scaled(p, 1 + BRIGHTNESS), None)),
    "darker": (f"every value x{1 - BRIGHTNESS:.2f}", lambda p: (p, _scaled(p, 1 - BRIGHTNESS), None)),
    "warmer": ("white balance: B, G, R x" + ", ".join(f"{g:.2f}" for g in WARM_GAINS_BGR),
               lambda p: (p, _scaled(p, WARM_GAINS_BGR), None)),
    "noise_jpeg": (f"Gaussian noise sigma {NOISE_SIGMA:g} (seed {NOISE_SEED}), then JPEG quality {JPEG_QUALITY}",
                   lambda p: (p, noisy_jpeg(p), None)),
    "camera_motion": (f"rotated {ROTATION_DEG:g} deg, x{SCALE:g}, shifted {SHIFT_PX} px, nothing moved",
                      lambda p: (p, camera_motion(p), None)),
    "moved_patch": (f"a {PATCH_SIDE} px square moved (its place inpainted); truth: both places", _moved),
    "moved_patch_camera": ("the moved square, then the camera motion; truth warped alike", _moved_with_camera),
    "swapped": ("the moved square with goal and current swapped", _swapped),
}


MOVED_CASES = ("moved_patch", "moved_patch_camera", "swapped")   # the cases with a truth


def make_pair(photo: np.ndarray, case: str) -> Pair:
    return CASES[case][1](photo)


def moved_places(photo: np.ndarray, case: str) -> tuple[np.ndarray, np.ndarray] | None:
    """A moved case's two places in the current's frame, (where the square was cut out and inpainted, where it
    was pasted), whichever image holds which (swapped: the goal); their union is the truth. None where nothing
    was moved."""
    if case not in MOVED_CASES:
        return None
    move = choose_move(photo)
    cut, pasted = _square(photo.shape, move.source), _square(photo.shape, move.target)
    if case == "moved_patch_camera":
        return camera_motion(cut, nearest=True), camera_motion(pasted, nearest=True)
    return cut, pasted


def describe(photos: dict[str, np.ndarray]) -> dict:
    """What the pairs were made of (loaded photos by name), for the check's JSON."""
    def photo(name: str, image: np.ndarray) -> dict:
        move = choose_move(image)
        return {"source": f"{PHOTOS[name][0]}: {PHOTOS[name][1]}", "size": [image.shape[1], image.shape[0]],
                "move": {"side": PATCH_SIDE, "from": list(move.source), "to": list(move.target)}}
    return {"width": WIDTH, "photos": {name: photo(name, image) for name, image in photos.items()},
            "cases": {name: what for name, (what, _) in CASES.items()}}
