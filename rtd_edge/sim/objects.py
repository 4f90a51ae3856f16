"""The catalogue of household objects and which split may show each shape and texture.

Each entry makes an object standing upright with its body origin at the centre of its
base, so placing it is setting (x, y, surface height, yaw). Test draws from every shape;
train and valid never see the shapes, random shapes and bundled images marked for test.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from rtd_edge.sim.assets import data_root, mesh_vertices
from rtd_edge.sim.bodies import Builder, Look, Part, Shape
from rtd_edge.sim.seeding import SPLITS
from rtd_edge.sim.textures import TextureSpec, random_colour

UPRIGHT_Y = (math.pi / 2, 0.0, 0.0)  # meshes modelled with +y up


@dataclass(frozen=True)
class ObjectKind:
    name: str
    size: tuple[float, float]  # range of its largest dimension, m
    mesh: str = ""  # file under pybullet_data; empty for built-from-primitives kinds
    euler: tuple = (0.0, 0.0, 0.0)
    own_look: bool = False  # keep the mesh's own material instead of our colours
    test_only: bool = False


MESHES = [
    ObjectKind("mug", (0.09, 0.13), "objects/mug.obj"),
    ObjectKind("duck", (0.1, 0.2), "duck.obj", UPRIGHT_Y, own_look=True),
    ObjectKind("teddy", (0.18, 0.35), "teddy2_VHACD_CHs.obj", UPRIGHT_Y),
    ObjectKind("soccer_ball", (0.15, 0.22), "soccerball.obj", own_look=True),
    ObjectKind("toy_cube", (0.05, 0.09), "toys/cube.obj", own_look=True),
    ObjectKind("toy_cylinder", (0.06, 0.1), "toys/cylinder.obj", own_look=True),
    ObjectKind("toy_prism", (0.06, 0.1), "toys/prism.obj", own_look=True),
    ObjectKind("shape_sorter", (0.12, 0.2), "toys/shape_sorter.obj", own_look=True),
    ObjectKind("jenga_block", (0.08, 0.15), "jenga/jenga.obj", own_look=True),
    ObjectKind("domino", (0.05, 0.08), "domino/domino.obj", own_look=True),
    ObjectKind("dice_box", (0.06, 0.12), "cube.obj", own_look=True),
    ObjectKind("ball", (0.06, 0.12), "sphere_smooth.obj"),
    ObjectKind("beach_ball", (0.15, 0.25), "textured_sphere_smooth.obj", own_look=True),
    ObjectKind("tray", (0.25, 0.4), "tray/tray_textured.obj", own_look=True),
    ObjectKind("bunny", (0.12, 0.25), "bunny.obj", UPRIGHT_Y, test_only=True),
    ObjectKind("torus", (0.12, 0.22), "torus/torus_textured.obj", UPRIGHT_Y, own_look=True, test_only=True),
    ObjectKind("lego_brick", (0.06, 0.12), "lego/lego.obj", UPRIGHT_Y, test_only=True),
    ObjectKind("stone", (0.08, 0.15), "stone.obj", test_only=True),
]

# Kinds built from primitives, made by ``_primitive_parts``.
PRIMITIVE_NAMES = ["book", "book_flat", "cereal_box", "shoe_box", "can", "bottle", "jar", "cup", "bowl",
                   "plant", "candle", "lamp", "vase", "tissue_box", "speaker"]
PRIMITIVE_TEST_ONLY = {"lamp", "vase", "speaker"}
PRIMITIVES = [ObjectKind(n, (0, 0), test_only=n in PRIMITIVE_TEST_ONLY) for n in PRIMITIVE_NAMES]

# pybullet_data's thousand random shapes: every fifth is kept for test.
RANDOM_SHAPES = [ObjectKind(f"random_{i:03d}", (0.06, 0.18), f"random_urdfs/{i:03d}/{i:03d}.obj", test_only=i % 5 == 0)
                 for i in range(1000)]

OBJECT_IMAGES = {"trainval": ["cube.png", "jenga/jenga.png", "domino/domino.jpg", "tex256.png"],
                 "test": ["colors16.png", "uvmap.png", "tray/tray.jpg"]}
OBJECT_FAMILIES = {"trainval": ["stripes", "checks", "carpet", "wood"], "test": ["dots"]}


def kinds_for(split: str) -> tuple[list[ObjectKind], list[ObjectKind]]:
    """(named kinds, random shapes) a split may use."""
    allowed = (lambda k: True) if split == "test" else (lambda k: not k.test_only)
    return [k for k in MESHES + PRIMITIVES if allowed(k)], [k for k in RANDOM_SHAPES if allowed(k)]


# Object textures come from a bank per split (seeds never shared between splits), so the
# cache serves most of them instead of drawing a fresh image per object.
TEXTURE_BANK = 400


def object_texture(rng: np.random.Generator, split: str) -> TextureSpec:
    texture_seed = (SPLITS.index(split) + 1) * 1_000_000 + int(rng.integers(TEXTURE_BANK))
    groups = ["trainval", "test"] if split == "test" else ["trainval"]
    families = [f for g in groups for f in OBJECT_FAMILIES[g]]
    images = [i for g in groups for i in OBJECT_IMAGES[g]]
    if rng.random() < 0.3:
        return TextureSpec("bundled", texture_seed, str(images[rng.integers(len(images))]))
    return TextureSpec(str(families[rng.integers(len(families))]), texture_seed)


@dataclass
class Item:
    """An object in the scene: where it stands and how much room it needs."""

    name: str
    uid: int
    radius: float  # footprint circle
    height: float
    surface: int = -1  # index into the scene's surfaces
    u: float = 0.0  # position in that surface's frame
    v: float = 0.0
    yaw: float = 0.0


def _mesh_part(kind: ObjectKind, size: float, look: Look | None) -> tuple[Part, float, float]:
    verts = mesh_vertices(str(data_root() / kind.mesh))
    orn = p.getQuaternionFromEuler(kind.euler)
    rot = np.asarray(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
    v = verts @ rot.T
    lo, hi = v.min(0), v.max(0)
    scale = size / float((hi - lo).max())
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]]) * scale
    shape = Shape("mesh", (scale,) * 3, tuple(-centre), orn, str(data_root() / kind.mesh))
    radius = float(np.hypot(*(hi[:2] - lo[:2]) / 2) * scale)
    return Part([shape], look), radius, float((hi[2] - lo[2]) * scale)


def _cyl(r, h, z0=0.0) -> Shape:
    return Shape("cylinder", (r, h), (0, 0, z0 + h / 2))


def _box(w, d, h, z0=0.0) -> Shape:
    return Shape("box", (w / 2, d / 2, h / 2), (0, 0, z0 + h / 2))


def _primitive_parts(name: str, rng, main: Look, accent: Look) -> tuple[list[Part], float, float]:
    """Parts, footprint radius and height of a primitive kind, at a random household size."""
    u = rng.uniform
    if name in ("book", "book_flat"):
        w, d, h = u(0.12, 0.18), u(0.02, 0.05), u(0.18, 0.26)
        if name == "book_flat":
            w, d, h = h, w, d
        return [Part([_box(w, d, h)], main)], math.hypot(w, d) / 2, h
    if name in ("cereal_box", "shoe_box", "tissue_box", "speaker"):
        dims = {"cereal_box": (u(0.16, 0.22), u(0.05, 0.08), u(0.24, 0.32)),
                "shoe_box": (u(0.28, 0.34), u(0.16, 0.2), u(0.1, 0.13)),
                "tissue_box": (u(0.2, 0.25), u(0.11, 0.13), u(0.07, 0.1)),
                "speaker": (u(0.12, 0.18), u(0.12, 0.16), u(0.2, 0.3))}[name]
        w, d, h = dims
        parts = [Part([_box(w, d, h)], main)]
        if name == "speaker":
            parts.append(Part([Shape("cylinder", (w * 0.3, 0.01), (0, -d / 2 - 0.004, h * 0.6), p.getQuaternionFromEuler((math.pi / 2, 0, 0)))], accent))
        return parts, math.hypot(w, d) / 2, h
    if name == "can":
        r, h = u(0.03, 0.045), u(0.1, 0.14)
        return [Part([_cyl(r, h)], main)], r, h
    if name == "bottle":
        r, h = u(0.03, 0.045), u(0.18, 0.26)
        return [Part([_cyl(r, h * 0.65), Shape("sphere", (r,), (0, 0, h * 0.65))], main),
                Part([_cyl(r * 0.35, h * 0.3, h * 0.7)], accent)], r, h
    if name == "jar":
        r, h = u(0.04, 0.06), u(0.1, 0.16)
        return [Part([_cyl(r, h * 0.85)], main), Part([_cyl(r * 1.03, h * 0.15, h * 0.85)], accent)], r, h
    if name in ("cup", "bowl", "candle"):
        r, h = {"cup": (u(0.035, 0.05), u(0.08, 0.11)), "bowl": (u(0.07, 0.11), u(0.05, 0.08)),
                "candle": (u(0.02, 0.035), u(0.08, 0.2))}[name]
        return [Part([_cyl(r, h)], main)], r, h
    if name == "plant":
        r, h = u(0.05, 0.08), u(0.08, 0.12)
        leaves = Look(random_colour(rng, (0.5, 0.9), (0.25, 0.6)) if rng.random() < 0.2 else (0.15, u(0.35, 0.6), 0.12))
        fr = r * u(1.3, 1.9)
        return [Part([_cyl(r, h)], main), Part([Shape("sphere", (fr,), (0, 0, h + fr * 0.8))], leaves)], fr, h + fr * 1.8
    if name == "lamp":
        r, h = u(0.05, 0.07), u(0.3, 0.45)
        return [Part([_cyl(r, 0.03), _cyl(0.01, h * 0.7, 0.03)], accent), Part([_cyl(r * 1.6, h * 0.3, h * 0.7)], main)], r * 1.6, h
    if name == "vase":
        r, h = u(0.04, 0.07), u(0.2, 0.35)
        return [Part([_cyl(r, h * 0.7), Shape("sphere", (r * 1.2,), (0, 0, h * 0.35)), _cyl(r * 0.6, h * 0.3, h * 0.7)], main)], r * 1.2, h
    raise ValueError(name)


def make_item(b: Builder, rng: np.random.Generator, split: str, kind: ObjectKind) -> Item:
    """Create one object of ``kind`` with random size, colours and texture."""
    colour = random_colour(rng, (0.2, 0.9), (0.25, 0.95))
    main = Look(colour, object_texture(rng, split) if rng.random() < 0.4 else None)
    accent = Look(random_colour(rng, (0.0, 0.6), (0.1, 0.9)))
    if kind.mesh:
        # Our textures need UV coordinates, which these meshes lack: they get plain colours.
        look = None if kind.own_look else Look(colour)
        part, radius, height = _mesh_part(kind, rng.uniform(*kind.size), look)
        parts = [part]
    else:
        parts, radius, height = _primitive_parts(kind.name, rng, main, accent)
    uid = b.body(parts, (0.0, 0.0, -10.0))
    return Item(kind.name, uid, radius, height)
