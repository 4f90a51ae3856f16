"""Rendering with pybullet's CPU TinyRenderer: BGR image and per-link segmentation."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from rtd_edge.model.contract import INPUT_SIZE
from rtd_edge.sim.camera import Camera

LINK_SHIFT = 24  # pybullet packs a pixel's segmentation as uid + ((link + 1) << 24)


@dataclass(frozen=True)
class Light:
    direction: tuple[float, float, float]
    colour: tuple[float, float, float]
    ambient: float
    diffuse: float
    specular: float

    @staticmethod
    def sample(rng: np.random.Generator) -> "Light":
        azimuth, elevation = rng.uniform(0, 2 * math.pi), rng.uniform(math.radians(35), math.radians(75))
        direction = (math.cos(azimuth) * math.cos(elevation), math.sin(azimuth) * math.cos(elevation),
                     math.sin(elevation))
        warmth = rng.uniform(-0.12, 0.12)
        colour = (1.0, 1.0 - abs(warmth) * 0.3, 1.0 - warmth) if warmth > 0 else (1.0 + warmth, 1.0 + warmth * 0.3, 1.0)
        return Light(direction, colour, rng.uniform(0.35, 0.65), rng.uniform(0.35, 0.7), rng.uniform(0.02, 0.2))

    def as_dict(self) -> dict:
        return {"direction": [round(c, 4) for c in self.direction], "colour": [round(c, 4) for c in self.colour],
                "ambient": round(self.ambient, 4), "diffuse": round(self.diffuse, 4), "specular": round(self.specular, 4)}


def render(client: int, camera: Camera, light: Light) -> tuple[np.ndarray, np.ndarray]:
    """(BGR uint8 HxWx3, segmentation int32 HxW) seen by ``camera`` under ``light``, with shadows."""
    h, w = INPUT_SIZE
    _, _, rgba, _, seg = p.getCameraImage(
        w, h, camera.view_matrix(), camera.projection_matrix(), renderer=p.ER_TINY_RENDERER,
        shadow=1, lightDirection=list(light.direction), lightColor=list(light.colour),
        lightAmbientCoeff=light.ambient, lightDiffuseCoeff=light.diffuse, lightSpecularCoeff=light.specular,
        flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX, physicsClientId=client)
    rgba = np.asarray(rgba, np.uint8).reshape(h, w, 4)
    return np.ascontiguousarray(rgba[:, :, 2::-1]), np.asarray(seg, np.int32).reshape(h, w)


def label_counts(seg: np.ndarray) -> dict[int, int]:
    """Visible pixels per packed (body, link) label, counted in one pass over the render."""
    labels, counts = np.unique(seg[seg >= 0], return_counts=True)
    return dict(zip(labels.tolist(), counts.tolist()))


def _labels(uid: int, links: tuple[int, ...]) -> list[int]:
    return [uid + ((link + 1) << LINK_SHIFT) for link in links]


def body_areas(counts: dict[int, int]) -> dict[int, int]:
    """Visible pixels per body id, from ``label_counts``."""
    areas: dict[int, int] = {}
    for label, n in counts.items():
        uid = label & ((1 << LINK_SHIFT) - 1)
        areas[uid] = areas.get(uid, 0) + n
    return areas


def area_of(counts: dict[int, int], uid: int, links: tuple[int, ...]) -> int:
    """Visible pixels of some of a body's links (-1 is the base), from ``label_counts``."""
    return sum(counts.get(label, 0) for label in _labels(uid, links))


def pixels_of(seg: np.ndarray, uid: int, links: tuple[int, ...] | None = None) -> np.ndarray:
    """Boolean mask of a body's pixels, or of some of its links (-1 is the base)."""
    if links is not None:
        return np.isin(seg, _labels(uid, links))
    return (seg >= 0) & ((seg & ((1 << LINK_SHIFT) - 1)) == uid)
