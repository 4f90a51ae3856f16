"""Furniture: tables, shelves and cabinets (drawers on prismatic joints, doors on hinges), room doors.

Every piece is built in its own frame: origin on the floor at the centre of its footprint,
width along x, depth along y, front facing -y. ``pose`` = (x, y, yaw) puts it in the room.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from rtd_edge.sim.bodies import Builder, Look, Part, Shape, local_to_world, yaw_quat

BOARD = 0.018  # panel thickness, m


@dataclass
class Surface:
    """A horizontal rectangle objects can stand on, in room coordinates."""

    name: str
    x: float
    y: float
    z: float
    yaw: float
    hx: float
    hy: float
    clearance: float  # tallest object that fits above it

    def point(self, u: float, v: float) -> tuple[float, float, float]:
        """Room coordinates of the surface point (u, v) in its own frame."""
        return (*local_to_world(u, v, (self.x, self.y, self.yaw)), self.z)


@dataclass
class Hinge:
    """An articulated part: a drawer, a cabinet door or a room door; opening q in [0, limit]."""

    kind: str  # "drawer" | "door" | "room_door"
    name: str
    uid: int
    joint: int
    limit: float
    links: tuple[int, ...]  # links whose pixels belong to it (the panel and its handle)
    anchor: tuple[float, float, float]  # centre of its front when closed, for visibility tests
    opening: float = 0.0  # current fraction of limit


@dataclass
class Furniture:
    name: str
    uid: int
    pose: tuple[float, float, float]
    footprint: tuple[float, float]  # width, depth
    height: float
    surfaces: list[Surface] = field(default_factory=list)
    hinges: list[Hinge] = field(default_factory=list)


@dataclass
class Style:
    carcass: Look
    front: Look
    handle: Look
    top: Look


def _box(hx, hy, hz, x=0.0, y=0.0, z=0.0) -> Shape:
    return Shape("box", (hx, hy, hz), (x, y, z))


def _surface(name, pose, u, v, z, hx, hy, clearance) -> Surface:
    x, y = local_to_world(u, v, pose)
    return Surface(name, x, y, z, pose[2], hx, hy, clearance)


def _world(pose, u, v, z) -> tuple[float, float, float]:
    return (*local_to_world(u, v, pose), z)


def table(b: Builder, rng, pose, w, d, style: Style, name: str) -> Furniture:
    h = rng.uniform(0.7, 0.78)
    top_t = rng.uniform(0.025, 0.05)
    leg = rng.uniform(0.025, 0.045)
    inset = leg + rng.uniform(0.0, 0.08)
    legs = [_box(leg, leg, (h - top_t) / 2, sx * (w / 2 - inset), sy * (d / 2 - inset), (h - top_t) / 2)
            for sx in (-1, 1) for sy in (-1, 1)]
    parts = [Part([_box(w / 2, d / 2, top_t / 2, z=h - top_t / 2)], style.top),
             Part(legs, style.carcass)]
    uid = b.body(parts, (pose[0], pose[1], 0.0), yaw_quat(pose[2]))
    return Furniture(name, uid, pose, (w, d), h,
                     [_surface(f"{name}/top", pose, 0, 0, h, w / 2 - 0.05, d / 2 - 0.05, 1.0)])


def bundled_table(b: Builder, rng, pose, style: Style, name: str) -> Furniture:
    """pybullet_data's wooden table (1.5 x 1 m, top at 0.625 m), scaled a little."""
    from rtd_edge.sim.assets import data_root

    g = rng.uniform(1.0, 1.15)
    uid = p.loadURDF(str(data_root() / "table" / "table.urdf"), [pose[0], pose[1], 0.0], yaw_quat(pose[2]),
                     useFixedBase=True, globalScaling=g, physicsClientId=b.client)
    h = 0.625 * g
    return Furniture(name, uid, pose, (1.5 * g, 1.0 * g), h,
                     [_surface(f"{name}/top", pose, 0, 0, h, 0.7 * g, 0.45 * g, 1.0)])


def shelf(b: Builder, rng, pose, w, d, h, style: Style, name: str) -> Furniture:
    """An open bookcase: sides, back and 3 to 5 boards, every board a surface."""
    levels = int(rng.integers(3, 6))
    t = BOARD
    shapes = [_box(t / 2, d / 2, h / 2, -w / 2 + t / 2, 0, h / 2), _box(t / 2, d / 2, h / 2, w / 2 - t / 2, 0, h / 2),
              _box(w / 2, t / 2, h / 2, 0, d / 2 - t / 2, h / 2), _box(w / 2, d / 2, t / 2, 0, 0, h - t / 2)]
    base = 0.06
    gap = (h - base - t) / levels
    surfaces = []
    for k in range(levels):
        z = base + k * gap
        shapes.append(_box(w / 2 - t, d / 2 - t / 2, t / 2, 0, -t / 2, z + t / 2))
        surfaces.append(_surface(f"{name}/board{k}", pose, 0, -t / 2, z + t, w / 2 - t - 0.03, d / 2 - t - 0.03,
                                 gap - t - 0.03))
    uid = b.body([Part(shapes, style.carcass)], (pose[0], pose[1], 0.0), yaw_quat(pose[2]))
    return Furniture(name, uid, pose, (w, d), h, surfaces)


def cabinet(b: Builder, rng, pose, w, d, h, modules: list[tuple[str, int]], style: Style, name: str) -> Furniture:
    """A carcass split into side-by-side modules, each ("drawers", n) or ("doors", 1 or 2); a top surface.

    Drawer and door panels overlay the carcass front; each one is a jointed link with its
    handle as a fixed child link, so its pixels are its own in the segmentation.
    """
    t, plinth = BOARD, 0.07
    carcass = [_box(t / 2, d / 2, h / 2, -w / 2 + t / 2, 0, h / 2), _box(t / 2, d / 2, h / 2, w / 2 - t / 2, 0, h / 2),
               _box(w / 2, t / 2, h / 2, 0, d / 2 - t / 2, h / 2), _box(w / 2, d / 2, t / 2, 0, 0, plinth + t / 2),
               _box(w / 2 - t, t / 2, plinth / 2, 0, -d / 2 + 0.03, plinth / 2)]
    top_t = rng.uniform(0.02, 0.04)
    parts = [Part(carcass, style.carcass)]  # dividers and inner shelves join ``carcass`` below
    hinges_spec = []  # (kind, part index of the panel, limit, anchor in local coords)
    mw = (w - 2 * t) / len(modules)
    z0, z1 = plinth + t, h
    for m, (kind, count) in enumerate(modules):
        x0 = -w / 2 + t + m * mw
        if m:
            carcass.append(_box(t / 2, d / 2 - t, (z1 - z0) / 2, x0, 0, (z0 + z1) / 2))
        if kind == "drawers":
            dh = (z1 - z0) / count
            for k in range(count):
                zc = z0 + (k + 0.5) * dh
                hw, hh, depth = mw / 2 - 0.004, dh / 2 - 0.004, d * 0.8
                box = [_box(hw, t / 2, hh, 0, -t / 2, 0), _box(hw - t, depth / 2, t / 2, 0, depth / 2, -hh + 0.02),
                       _box(t / 2, depth / 2, hh * 0.7, -hw + t, depth / 2, -hh * 0.3),
                       _box(t / 2, depth / 2, hh * 0.7, hw - t, depth / 2, -hh * 0.3),
                       _box(hw - t, t / 2, hh * 0.7, 0, depth, -hh * 0.3)]
                parts.append(Part(box, style.front, 0, (x0 + mw / 2, -d / 2, zc), joint=p.JOINT_PRISMATIC,
                                  axis=(0, -1, 0)))
                panel = len(parts) - 1
                parts.append(Part([_box(min(0.06, hw * 0.4), 0.008, 0.008)], style.handle, panel,
                                  (0, -t - 0.012, hh * 0.45)))
                hinges_spec.append(("drawer", panel, depth * 0.85, (x0 + mw / 2, -d / 2, zc)))
        else:
            dw = mw / count
            zc, hh = (z0 + z1) / 2, (z1 - z0) / 2 - 0.004
            carcass.append(_box(mw / 2 - t / 2, d / 2 - t, t / 2, x0 + mw / 2, 0, zc))  # inner shelf
            for k in range(count):
                left = k == 0  # the first door of a pair hinges on the left, the second on the right
                hx = x0 + (0 if left else mw)
                sign = 1 if left else -1
                panel_shape = _box(dw / 2 - 0.004, t / 2, hh, sign * dw / 2, t / 2, 0)
                parts.append(Part([panel_shape], style.front, 0, (hx, -d / 2 - t, zc), joint=p.JOINT_REVOLUTE,
                                  axis=(0, 0, -sign)))
                panel = len(parts) - 1
                parts.append(Part([_box(0.008, 0.008, min(0.06, hh * 0.3))], style.handle, panel,
                                  (sign * (dw - 0.04), -0.012, 0)))
                hinges_spec.append(("door", panel, rng.uniform(1.5, 1.9), (hx + sign * dw / 2, -d / 2, zc)))
    parts.append(Part([_box(w / 2 + 0.01, d / 2 + 0.015, top_t / 2)], style.top, 0, (0, -0.01, h + top_t / 2)))
    uid = b.body(parts, (pose[0], pose[1], 0.0), yaw_quat(pose[2]))
    hinges = [Hinge(kind, f"{name}/{kind}{i}", uid, panel - 1, limit, (panel - 1, panel), _world(pose, *anchor))
              for i, (kind, panel, limit, anchor) in enumerate(hinges_spec)]
    top = h + top_t
    return Furniture(name, uid, pose, (w, d), top,
                     [_surface(f"{name}/top", pose, 0, -0.01, top, w / 2 - 0.04, d / 2 - 0.04, 1.0)], hinges)


def room_door(b: Builder, rng, pose, w, h, style: Style, corridor: Look, name: str) -> Furniture:
    """A hinged door in a wall opening (the wall plane is local y = 0), with a corridor behind it."""
    t = 0.04
    frame = [_box(0.04, 0.06, h / 2 + 0.02, -w / 2 - 0.04, 0, h / 2), _box(0.04, 0.06, h / 2 + 0.02, w / 2 + 0.04, 0, h / 2),
             _box(w / 2 + 0.08, 0.06, 0.04, 0, 0, h + 0.04)]
    hall = [_box(w / 2 + 0.6, 0.02, h / 2 + 0.3, 0, 1.2, h / 2 + 0.3), _box(w / 2 + 0.6, 0.6, 0.005, 0, 0.6, 0.005),
            _box(0.02, 0.6, h / 2 + 0.3, -w / 2 - 0.1, 0.6, h / 2 + 0.3), _box(0.02, 0.6, h / 2 + 0.3, w / 2 + 0.1, 0.6, h / 2 + 0.3)]
    left = rng.random() < 0.5
    sign = 1 if left else -1
    hinge_x = -w / 2 if left else w / 2
    parts = [Part(frame, style.carcass), Part(hall, corridor),
             Part([_box(w / 2 - 0.005, t / 2, h / 2 - 0.005, sign * w / 2, 0, 0)], style.front, 0,
                  (hinge_x, -0.03, h / 2), joint=p.JOINT_REVOLUTE, axis=(0, 0, -sign))]
    parts.append(Part([_box(0.06, 0.015, 0.012)], style.handle, 2, (sign * (w - 0.08), -t / 2 - 0.02, -0.05)))
    uid = b.body(parts, (pose[0], pose[1], 0.0), yaw_quat(pose[2]))
    hinge = Hinge("room_door", f"{name}/door", uid, 1, math.radians(rng.uniform(80, 100)), (1, 2),
                  _world(pose, 0, 0, h / 2))
    return Furniture(name, uid, pose, (w + 0.16, 0.12), h, [], [hinge])


def hinge_state(b: Builder, hinge: Hinge, opening: float) -> None:
    hinge.opening = float(np.clip(opening, 0.0, 1.0))
    b.set_joint(hinge.uid, hinge.joint, hinge.opening * hinge.limit)
