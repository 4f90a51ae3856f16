"""Procedural surface textures (wood, tiles, carpet noise, stripes, checks, dots) and bundled images.

A texture is named by a ``TextureSpec`` (family, seed, tint); its image is a pure function
of that name, so a worker can rebuild any texture another worker used.

The robot profile draws from six more families (``VARIED_FAMILIES``: dead leaves, marble, brick,
weave, stone, fractal noise), chosen per texture by ``with_variety``: the paper profile's few regular
patterns are a look a network can learn, and a real room is none of them.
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


def _bgr(rgb: np.ndarray) -> np.ndarray:
    """RGB in [0, 1] (last axis) to BGR in [0, 255], still float."""
    return np.clip(rgb[..., ::-1] * 255, 0, 255)


def _mix(a, b, t: np.ndarray) -> np.ndarray:
    """Blend colours a and b (RGB in [0, 1]) by t in [0, 1]; returns BGR uint8."""
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    rgb = a[None, None] * (1 - t[..., None]) + b[None, None] * t[..., None]
    return _bgr(rgb).astype(np.uint8)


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


def _palette(rng, n: int, sat=(0.05, 0.7), val=(0.2, 0.95)) -> np.ndarray:
    return np.asarray([random_colour(rng, sat, val) for _ in range(n)], np.float32)


def _ramp(t: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """t in [0, 1] through a piecewise-linear ramp of RGB colours; returns BGR uint8."""
    stops = np.linspace(0, 1, len(colours), dtype=np.float32)
    rgb = np.stack([np.interp(t, stops, colours[:, c]) for c in range(3)], axis=-1)
    return _bgr(rgb).astype(np.uint8)


def _grain(rng, img: np.ndarray, amount: float) -> np.ndarray:
    """Multiplicative fine noise, so no surface is flat between its pattern's edges."""
    shade = 1 + amount * (_smooth_noise(rng, (32, 64, 128)) - 0.5)
    return np.clip(img * shade[..., None], 0, 255).astype(np.uint8)


def dead_leaves(rng):
    # Discs and squares of power-law sizes (p(r) ~ r^-3) laid over each other: the occlusion model
    # whose edge and size statistics are those of natural photographs.
    colours = _palette(rng, int(rng.integers(3, 7)))
    img = np.empty((SIZE, SIZE, 3), np.uint8)
    img[:] = _bgr(colours[0])
    r_min, r_max = 2.0, rng.uniform(25, 70)
    for _ in range(int(rng.integers(600, 1500))):
        u = rng.random()
        r = (r_min ** -2 - u * (r_min ** -2 - r_max ** -2)) ** -0.5
        rgb = colours[rng.integers(len(colours))] * rng.uniform(0.8, 1.2, 3)
        colour = tuple(float(c) for c in _bgr(rgb))
        x, y = (int(v) for v in rng.integers(0, SIZE, 2))
        if rng.random() < 0.6:
            cv2.circle(img, (x, y), int(r), colour, -1, cv2.LINE_AA)
        else:
            cv2.rectangle(img, (int(x - r), int(y - r)), (int(x + r), int(y + r)), colour, -1)
    return img


def marble(rng):
    y, x = np.mgrid[0:SIZE, 0:SIZE].astype(np.float32) / SIZE
    angle = rng.uniform(0, np.pi)
    phase = (x * np.cos(angle) + y * np.sin(angle)) * rng.uniform(2, 8) * 2 * np.pi
    veins = np.abs(np.sin(phase + _smooth_noise(rng, (2, 4, 8, 16)) * rng.uniform(4, 10)))
    t = (1 - veins) ** rng.uniform(3, 12)   # thin dark veins on a light ground
    ground = random_colour(rng, (0.0, 0.25), (0.7, 0.97))
    vein = random_colour(rng, (0.0, 0.5), (0.1, 0.5))
    return _grain(rng, _mix(ground, vein, t), 0.15)


def brick(rng):
    rows, per_row = int(rng.integers(4, 13)), int(rng.integers(2, 7))
    height, length = SIZE / rows, SIZE / per_row
    y, x = np.mgrid[0:SIZE, 0:SIZE].astype(np.float32)
    row = (y // height).astype(int)
    shifted = x + (row % 2) * length / 2   # running bond: every other row half a brick along
    col = (shifted // length).astype(int) % per_row
    base = random_colour(rng, (0.2, 0.7), (0.25, 0.8))
    jitter = rng.uniform(0.75, 1.2, (rows, per_row, 3)).astype(np.float32)
    rgb = np.asarray(base, np.float32) * jitter[row, col]
    img = _bgr(rgb)
    mortar = max(1.0, height * rng.uniform(0.06, 0.15))
    joint = ((y % height) < mortar) | ((shifted % length) < mortar)
    img[joint] = np.asarray(random_colour(rng, (0.0, 0.15), (0.5, 0.9))[::-1], np.float32) * 255
    return _grain(rng, img, 0.3)


def weave(rng):
    period = int(rng.integers(3, 17))
    y, x = np.mgrid[0:SIZE, 0:SIZE]
    over = ((x // period) + (y // period)) % 2 == 0   # plain weave: warp over weft, then under
    across = np.where(over, x % period, y % period).astype(np.float32)
    shade = 0.65 + 0.35 * np.sin(np.pi * (across + 0.5) / period)   # each thread rounded
    warp, weft = _palette(rng, 2)
    rgb = np.where(over[..., None], warp, weft) * shade[..., None]
    return _grain(rng, _bgr(rgb), 0.2)


def stone(rng):
    # Cells around random points (flagstone, terrazzo, pebbles): each its own colour, dark joints.
    points = rng.uniform(0, SIZE, (int(rng.integers(12, 80)), 2)).astype(np.float32)
    y, x = np.mgrid[0:SIZE, 0:SIZE].astype(np.float32)
    d = np.hypot(x[..., None] - points[:, 0], y[..., None] - points[:, 1])
    nearest = np.argsort(d, axis=-1)[..., :2]
    d1 = np.take_along_axis(d, nearest[..., :1], -1)[..., 0]
    d2 = np.take_along_axis(d, nearest[..., 1:], -1)[..., 0]
    colours = _palette(rng, 4)[rng.integers(4, size=len(points))] * rng.uniform(0.8, 1.15, (len(points), 3))
    rgb = colours[nearest[..., 0]].astype(np.float32)
    rgb *= np.clip((d2 - d1) / rng.uniform(1.5, 5), 0.3, 1.0)[..., None]   # the joint between two cells
    return _grain(rng, _bgr(rgb), 0.25)


def fractal(rng):
    # Noise with a natural image's 1/f^beta spectrum through a random colour ramp: granite, foliage,
    # camouflage, stains.
    fy, fx = np.meshgrid(np.fft.fftfreq(SIZE), np.fft.fftfreq(SIZE), indexing="ij")
    f = np.hypot(fx, fy)
    f[0, 0] = 1.0
    spectrum = f ** -rng.uniform(1.0, 1.6) * np.exp(2j * np.pi * rng.random((SIZE, SIZE)))
    spectrum[0, 0] = 0
    t = np.real(np.fft.ifft2(spectrum)).astype(np.float32)
    t = (t - t.min()) / max(float(t.max() - t.min()), 1e-6)
    return _ramp(t, _palette(rng, int(rng.integers(2, 6))))


GENERATORS = {"wood": wood, "tiles": tiles, "carpet": carpet, "plaster": plaster,
              "stripes": stripes, "checks": checks, "dots": dots,
              "dead_leaves": dead_leaves, "marble": marble, "brick": brick, "weave": weave,
              "stone": stone, "fractal": fractal}

# The robot profile's extra families, and the share of its textures drawn from them.
VARIED_FAMILIES = ("dead_leaves", "marble", "brick", "weave", "stone", "fractal")
VARIETY_SHARE = 0.6
_VARIETY_STREAM = 0x7E57


def with_variety(spec: TextureSpec) -> TextureSpec:
    """The robot profile's texture in place of ``spec``: one of VARIED_FAMILIES for VARIETY_SHARE of
    specs, else ``spec`` itself. A pure function of the spec, from a stream of its own, so the room,
    its objects and every other draw stay those of the paper profile."""
    rng = np.random.default_rng([spec.seed, _VARIETY_STREAM])
    if rng.random() >= VARIETY_SHARE:
        return spec
    return TextureSpec(VARIED_FAMILIES[rng.integers(len(VARIED_FAMILIES))], spec.seed)


def render_texture(spec: TextureSpec, data_root: Path) -> np.ndarray:
    """The BGR uint8 image a spec names."""
    rng = np.random.default_rng(spec.seed)
    if spec.family == "bundled":
        return bundled(rng, data_root / spec.image)
    return GENERATORS[spec.family](rng)
