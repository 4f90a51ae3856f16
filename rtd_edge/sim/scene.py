"""Rooms: an environment (room size, surface styles, furniture layout) and building it in pybullet.

An environment is a pure function of (seed, split, environment index); the streams of
different splits never meet, so train, valid and test rooms, their layouts, furniture
and textures are disjoint. Objects are placed per sample, on the furniture's surfaces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rtd_edge.sim import furniture as fu
from rtd_edge.sim.bodies import Builder, Look, Part, Shape, yaw_quat
from rtd_edge.sim.objects import Item
from rtd_edge.sim.seeding import TAG_ENVIRONMENT, rng_for
from rtd_edge.sim.textures import TextureSpec, random_colour

# Rooms per split: samples cycle through them, so each room is seen from many viewpoints.
ENVIRONMENTS = {"train": 500, "valid": 50, "test": 50}

# Bundled room images, one set per split so that no split shares another's room style.
ROOM_IMAGES = {"train": ["table/table.png"], "valid": ["checker_grid.jpg"], "test": ["checker_blue.png"]}
FLOOR_FAMILIES = ["wood", "wood", "tiles", "carpet"]
WALL_FAMILIES = ["plaster", "plaster", "stripes", "tiles", "carpet"]

# Walls: 0 back (y = depth), 1 left (x = 0), 2 right (x = width), 3 front (y = 0). Furniture
# against a wall takes that wall's yaw, which turns its front (-y) toward the room.
WALL_YAWS = (0.0, math.pi / 2, -math.pi / 2, math.pi)


@dataclass
class Plan:
    """One piece of furniture to build: kind, pose, dimensions, style and a seed for its details."""

    kind: str
    pose: tuple[float, float, float]
    dims: tuple[float, float, float]
    style: fu.Style
    seed: int
    modules: list = field(default_factory=list)


@dataclass
class Environment:
    split: str
    index: int
    width: float
    depth: float
    height: float
    floor: Look
    floor_tile: float
    walls: list[Look]
    wall_tile: float
    ceiling: tuple
    skirting: tuple
    plans: list[Plan]
    door: Plan | None


@dataclass
class Scene:
    env: Environment
    furniture: list[fu.Furniture]
    surfaces: list[fu.Surface]
    hinges: list[fu.Hinge]
    items: list[Item] = field(default_factory=list)


def _texture(rng, split, families) -> TextureSpec:
    seed = int(rng.integers(2**31))
    if rng.random() < 0.15:
        return TextureSpec("bundled", seed, ROOM_IMAGES[split][rng.integers(len(ROOM_IMAGES[split]))])
    return TextureSpec(families[rng.integers(len(families))], seed)


def _style(rng) -> fu.Style:
    if rng.random() < 0.6:
        wood = Look(tuple(rng.uniform(0.8, 1.0, 3)), TextureSpec("wood", int(rng.integers(2**31))))
        front = wood if rng.random() < 0.6 else Look(random_colour(rng, (0.0, 0.5), (0.4, 0.95)))
        carcass = wood
    else:
        carcass = Look(random_colour(rng, (0.0, 0.5), (0.3, 0.95)))
        front = carcass if rng.random() < 0.5 else Look(random_colour(rng, (0.0, 0.6), (0.3, 0.95)))
    handle = Look([(0.75, 0.75, 0.78), (0.08, 0.08, 0.08), (0.72, 0.58, 0.25)][rng.integers(3)])
    top = carcass if rng.random() < 0.5 else Look(random_colour(rng, (0.0, 0.2), (0.2, 0.95)),
                                                  TextureSpec("carpet", int(rng.integers(2**31))))
    return fu.Style(carcass, front, handle, top)


def wall_point(env_w: float, env_d: float, wall: int, s: float) -> tuple[float, float]:
    """The point at distance s along a wall, measured along the local x of furniture against it."""
    return [(s, env_d), (0.0, s), (env_w, env_d - s), (env_w - s, 0.0)][wall]


def _against_wall(w, d, wall, s, depth) -> tuple[float, float, float]:
    x, y = wall_point(w, d, wall, s)
    yaw = WALL_YAWS[wall]
    fx, fy = math.sin(yaw), -math.cos(yaw)  # the front direction (-y turned by yaw)
    return (x + fx * (depth / 2 + 0.01), y + fy * (depth / 2 + 0.01), yaw)


def _wall_piece(rng) -> tuple[str, tuple[float, float, float], list]:
    u = rng.uniform
    kind = ["drawer_cabinet", "door_cabinet", "counter", "sideboard", "shelf", "desk"][
        rng.choice(6, p=[0.22, 0.2, 0.16, 0.16, 0.16, 0.1])]
    if kind == "drawer_cabinet":
        cols = 1 if rng.random() < 0.7 else 2
        return kind, (u(0.45, 0.8) * cols, u(0.4, 0.55), u(0.6, 1.1)), [("drawers", int(rng.integers(2, 5)))] * cols
    if kind == "door_cabinet":
        return kind, (u(0.5, 1.0), u(0.35, 0.55), u(0.75, 1.3)), [("doors", int(rng.integers(1, 3)))]
    if kind in ("counter", "sideboard"):
        n = int(rng.integers(2, 5))
        mods = [("drawers", 3) if rng.random() < 0.45 else ("doors", int(rng.integers(1, 3))) for _ in range(n)]
        dims = (u(0.45, 0.6) * n, u(0.55, 0.62), u(0.86, 0.92)) if kind == "counter" else \
            (u(0.4, 0.55) * n, u(0.4, 0.5), u(0.7, 0.85))
        return kind, dims, mods
    if kind == "shelf":
        return kind, (u(0.6, 1.2), u(0.28, 0.4), u(1.2, 2.0)), []
    return kind, (u(0.8, 1.4), u(0.5, 0.7), 0.0), []


def environment(seed: int, split: str, index: int) -> Environment:
    rng = rng_for(seed, split, TAG_ENVIRONMENT, index)
    w, d, h = rng.uniform(3.5, 6.5), rng.uniform(3.5, 6.0), rng.uniform(2.5, 3.0)
    wall_look = Look(tuple(rng.uniform(0.85, 1.0, 3)), _texture(rng, split, WALL_FAMILIES))
    accent = Look(tuple(rng.uniform(0.85, 1.0, 3)), _texture(rng, split, WALL_FAMILIES))
    walls = [accent if rng.random() < 0.3 else wall_look for _ in range(4)]
    floor = Look(tuple(rng.uniform(0.8, 1.0, 3)), _texture(rng, split, FLOOR_FAMILIES))
    styles = [_style(rng) for _ in range(2)]
    door_plan, reserved = None, {}
    if rng.random() < 0.75:
        wall = int(rng.integers(4))
        length = w if wall in (0, 3) else d
        dw = rng.uniform(0.75, 0.95)
        s = rng.uniform(0.8 + dw / 2, length - 0.8 - dw / 2)
        reserved[wall] = (s - dw / 2 - 0.25, s + dw / 2 + 0.25)
        x, y = wall_point(w, d, wall, s)
        door_plan = Plan("room_door", (x, y, WALL_YAWS[wall]), (dw, 0.12, rng.uniform(2.0, 2.15)),
                         styles[int(rng.integers(2))], int(rng.integers(2**31)))
    plans: list[Plan] = []
    for wall in range(4):
        length = w if wall in (0, 3) else d
        # Side walls keep their corners free for the pieces standing against back and front.
        s, end = (0.05, length - 0.05) if wall in (0, 3) else (0.7, length - 0.7)
        while True:
            s += rng.uniform(0.0, 0.6) if rng.random() < 0.5 else 0.02
            kind, dims, mods = _wall_piece(rng)
            lo, hi = reserved.get(wall, (1e9, 1e9))
            if s < hi and s + dims[0] > lo:
                s = hi
            if s + dims[0] > end:
                break
            plans.append(Plan(kind, _against_wall(w, d, wall, s + dims[0] / 2, dims[1]), dims,
                              styles[int(rng.integers(2))], int(rng.integers(2**31)), mods))
            s += dims[0]
    # Tables in the middle, clear of the wall pieces and of the door's swing.
    for _ in range(int(rng.integers(1, 3))):
        for _try in range(20):
            tw, td = rng.uniform(0.8, 1.6), rng.uniform(0.6, 0.9)
            r = math.hypot(tw, td) / 2 + 0.75  # the wall pieces are at most 0.62 m deep
            if 2 * r > min(w, d):
                continue
            x, y = rng.uniform(r, w - r), rng.uniform(r, d - r)
            clear = all(math.hypot(x - q.pose[0], y - q.pose[1]) > 0.8 + tw for q in plans if q.kind.endswith("table"))
            if door_plan is not None:
                clear &= math.hypot(x - door_plan.pose[0], y - door_plan.pose[1]) > 1.2 + tw / 2
            if clear:
                kind = "bundled_table" if split != "test" and rng.random() < 0.3 else "table"
                plans.append(Plan(kind, (x, y, float(rng.uniform(-0.3, 0.3) + rng.integers(2) * math.pi / 2)),
                                  (tw, td, 0.0), styles[int(rng.integers(2))], int(rng.integers(2**31))))
                break
    return Environment(split, index, w, d, h, floor, rng.uniform(0.4, 1.2), walls, rng.uniform(0.8, 2.5),
                       random_colour(rng, (0.0, 0.1), (0.85, 1.0)), random_colour(rng, (0.0, 0.3), (0.3, 1.0)),
                       plans, door_plan)


def _quad(b: Builder, look: Look, centre, size, euler, tile: float) -> int:
    import pybullet as p

    path = b.assets.quad_file(round(size[0] / tile, 2), round(size[1] / tile, 2))
    shape = Shape("mesh", (size[0], size[1], 1.0), (0, 0, 0), p.getQuaternionFromEuler(euler), str(path))
    return b.body([Part([shape], look)], centre)


def _build_shell(b: Builder, env: Environment) -> None:
    """Floor, ceiling, walls (with an opening for the door) and skirting boards."""
    w, d, h = env.width, env.depth, env.height
    _quad(b, env.floor, (w / 2, d / 2, 0.0), (w, d), (0, 0, 0), env.floor_tile)
    _quad(b, Look(env.ceiling), (w / 2, d / 2, h), (w, d), (math.pi, 0, 0), 10.0)
    for wall in range(4):
        length = w if wall in (0, 3) else d
        spans = [(0.0, length, 0.0, h)]
        door = env.door
        if door is not None and abs(door.pose[2] - WALL_YAWS[wall]) < 1e-9:
            s = _along(env, wall, door.pose[0], door.pose[1])
            half, dh = door.dims[0] / 2 + 0.08, door.dims[2] + 0.08
            spans = [(0.0, s - half, 0.0, h), (s + half, length, 0.0, h), (s - half, s + half, dh, h)]
        for s0, s1, z0, z1 in spans:
            x, y = wall_point(w, d, wall, (s0 + s1) / 2)
            _quad(b, env.walls[wall], (x, y, (z0 + z1) / 2), (s1 - s0, z1 - z0),
                  (math.pi / 2, 0, WALL_YAWS[wall]), env.wall_tile)
            if z0 == 0.0:
                board = Shape("box", ((s1 - s0) / 2, 0.008, 0.04), (0, -0.008, 0.04))
                b.body([Part([board], Look(env.skirting))], (x, y, 0.0), yaw_quat(WALL_YAWS[wall]))


def _along(env: Environment, wall: int, x: float, y: float) -> float:
    return [x, y, env.depth - y, env.width - x][wall]


def build(b: Builder, env: Environment) -> Scene:
    """Create the room and its furniture in the builder's (freshly reset) client."""
    _build_shell(b, env)
    pieces = []
    for k, plan in enumerate(env.plans + ([env.door] if env.door else [])):
        rng = np.random.default_rng(plan.seed)
        name = f"{plan.kind}{k}"
        w, dep, h = plan.dims
        if plan.kind in ("table", "desk"):
            pieces.append(fu.table(b, rng, plan.pose, w, dep, plan.style, name))
        elif plan.kind == "bundled_table":
            pieces.append(fu.bundled_table(b, rng, plan.pose, plan.style, name))
        elif plan.kind == "shelf":
            pieces.append(fu.shelf(b, rng, plan.pose, w, dep, h, plan.style, name))
        elif plan.kind == "room_door":
            corridor = Look(random_colour(rng, (0.0, 0.3), (0.3, 0.8)))
            pieces.append(fu.room_door(b, rng, plan.pose, w, h, plan.style, corridor, name))
        else:
            pieces.append(fu.cabinet(b, rng, plan.pose, w, dep, h, plan.modules, plan.style, name))
    return Scene(env, pieces, [s for f in pieces for s in f.surfaces], [g for f in pieces for g in f.hinges])


def footprint_contains(piece: fu.Furniture, x: float, y: float, margin: float) -> bool:
    """Whether (x, y) is inside a piece's footprint grown by ``margin``."""
    px, py, yaw = piece.pose
    c, s = math.cos(yaw), math.sin(yaw)
    u, v = c * (x - px) + s * (y - py), -s * (x - px) + c * (y - py)
    return abs(u) < piece.footprint[0] / 2 + margin and abs(v) < piece.footprint[1] / 2 + margin

