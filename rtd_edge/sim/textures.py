"""Procedural surface textures (wood, tiles, carpet noise, stripes, checks, dots) and bundled images.

A texture is named by a ``TextureSpec`` (family, seed, tint); its image is a pure function
of that name, so a worker can rebuild any texture another worker used.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

SIZE = 256


@dataclass(frozen=True)
class TextureSpec:
    family: str
    seed: int
    # A bundled image is named by its file, relative to pybullet_data.
    image: str = ""

    @property
    def key(self) -> str:
        stem = Path(self.image).stem if self.image else ""
        return f"{self.family}-{stem}-{self.seed}"


def random_colour(rng: np.random.Generator, sat=(0.1, 0.7), val=(0.3, 0.95)) -> tuple[float, float, float]:
    """An RGB colour in [0, 1], drawn in HSV so saturation and brightness stay household-like."""
    return colorsys.hsv_to_rgb(rng.random(), rng.uniform(*sat), rng.uniform(*val))


def _smooth_noise(rng: np.random.Generator, octaves=(4, 8, 16, 32)) -> np.ndarray:
    """Value noise in [0, 1]: random grids upsampled and summed, coarse octaves weighing most."""
    total = np.zeros((SIZE, SIZE), np.float32)
    weight = 1.0
    for cells in octaves:
        grid = rng.random((cells, cells)).astype(np.float32)
        total += weight * cv2.resize(grid, (SIZE, SIZE), interpolation=cv2.INTER_CUBIC)
        weight *= 0.5
    total -= total.min()
    return total / max(float(total.max()), 1e-6)


def _mix(a, b, t: np.ndarray) -> np.ndarray:
    """Blend colours a and b (RGB in [0, 1]) by t in [0, 1]; returns BGR uint8."""
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    rgb = a[None, None] * (1 - t[..., None]) + b[None, None] * t[..., None]
    return np.clip(rgb[..., ::-1] * 255, 0, 255).astype(np.uint8)


def _darker(colour, factor):
    return tuple(c * factor for c in colour)


def wood(rng):
    base = colorsys.hsv_to_rgb(rng.uniform(0.05, 0.11), rng.uniform(0.35, 0.7), rng.uniform(0.35, 0.85))
    y = np.linspace(0, 1, SIZE, dtype=np.float32)[:, None]
    warp = _smooth_noise(rng, (2, 4, 8)) * rng.uniform(0.5, 1.5)
    grain = 0.5 + 0.5 * np.sin((y * rng.uniform(20, 60) + warp * 6) * np.pi)
    fine = _smooth_noise(rng, (64, 128)) * 0.3
    t = np.clip(grain * 0.7 + fine, 0, 1)
    img = _mix(base, _darker(base, 0.6), t)
    # Planks: dark seams every few rows, so floors read as boards.
    planks = int(rng.integers(2, 6))
    for k in range(1, planks):
        img[k * SIZE // planks - 1: k * SIZE // planks + 1] //= 2
    return img


def tiles(rng):
    n = int(rng.integers(2, 9))
    a = random_colour(rng, (0.0, 0.5), (0.5, 0.95))
    b = random_colour(rng, (0.0, 0.5), (0.3, 0.95)) if rng.random() < 0.4 else a
    idx = np.arange(SIZE) * n // SIZE
    board = ((idx[:, None] + idx[None, :]) % 2).astype(np.float32)
    img = _mix(a, b, board)
    jitter = rng.uniform(-18, 18, (n, n)).astype(np.float32)
    img = np.clip(img + jitter[idx][:, idx][..., None], 0, 255).astype(np.uint8)
    grout = np.asarray(random_colour(rng, (0.0, 0.2), (0.5, 0.9))[::-1]) * 255
    line = max(1, SIZE // (n * 20))
    edge = (np.arange(SIZE) % (SIZE // n)) < line
    img[edge] = grout
    img[:, edge] = grout
    return img


def carpet(rng):
    a = random_colour(rng, (0.1, 0.6), (0.2, 0.8))
    return _mix(a, _darker(a, 0.7), _smooth_noise(rng, (8, 32, 64, 128)))


def plaster(rng):
    a = random_colour(rng, (0.02, 0.35), (0.6, 0.97))
    return _mix(a, _darker(a, 0.88), _smooth_noise(rng, (4, 16, 64)))


def stripes(rng):
    a = random_colour(rng, (0.05, 0.6), (0.5, 0.95))
    b = random_colour(rng, (0.05, 0.6), (0.3, 0.95))
    period = rng.uniform(8, 64)
    x = np.arange(SIZE, dtype=np.float32)
    t = ((x / period) % 1.0 < rng.uniform(0.3, 0.7)).astype(np.float32)
    return _mix(a, b, np.broadcast_to(t[None, :], (SIZE, SIZE)))


def checks(rng):
    a, b = random_colour(rng), random_colour(rng)
    n = int(rng.integers(4, 16))
    idx = np.arange(SIZE) * n // SIZE
    return _mix(a, b, ((idx[:, None] + idx[None, :]) % 2).astype(np.float32))


def dots(rng):
    a, b = random_colour(rng, (0.0, 0.4), (0.7, 0.95)), random_colour(rng, (0.4, 0.9))
    n = int(rng.integers(4, 12))
    cell = SIZE / n
    y, x = np.mgrid[0:SIZE, 0:SIZE].astype(np.float32)
    d = np.hypot((x % cell) - cell / 2, (y % cell) - cell / 2)
    return _mix(a, b, (d < cell * rng.uniform(0.15, 0.4)).astype(np.float32))


@lru_cache(maxsize=None)
def _bundled_image(image_path: Path) -> np.ndarray:
    img = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    return cv2.resize(img, (SIZE, SIZE), interpolation=cv2.INTER_AREA)


def bundled(rng, image_path: Path):
    img = _bundled_image(image_path)
    # A mild colour cast, so one bundled image gives many looks.
    gain = rng.uniform(0.75, 1.15, 3).astype(np.float32)
    return np.clip(img.astype(np.float32) * gain, 0, 255).astype(np.uint8)


GENERATORS = {"wood": wood, "tiles": tiles, "carpet": carpet, "plaster": plaster,
              "stripes": stripes, "checks": checks, "dots": dots}


def render_texture(spec: TextureSpec, data_root: Path) -> np.ndarray:
    """The BGR uint8 image a spec names."""
    rng = np.random.default_rng(spec.seed)
    if spec.family == "bundled":
        return bundled(rng, data_root / spec.image)
    return GENERATORS[spec.family](rng)
