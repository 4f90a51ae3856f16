"""Where the robot stands: a pose in the room looking at a piece of furniture."""

from __future__ import annotations

import math

import numpy as np

from rtd_edge.sim.camera import Camera
from rtd_edge.sim.scene import Scene, footprint_contains

HEIGHT = (0.8, 1.5)
HFOV = (60.0, 90.0)
WALL_MARGIN = 0.3


def _clearance(piece) -> float:
    """How far the eye keeps from a piece: beyond the swing of its doors, which would otherwise
    sweep over the lens and fill the whole picture."""
    if piece.name.startswith("room_door"):
        return 0.3 + piece.footprint[0]
    return 0.3 + (0.5 if piece.hinges else 0.0)


def choose_camera(rng: np.random.Generator, scene: Scene) -> Camera:
    """An egocentric camera 0.8-1.5 m high, 1.2-2.8 m from a piece with surfaces or hinges."""
    env = scene.env
    focus_pieces = [f for f in scene.furniture if f.surfaces or f.hinges]
    for _ in range(60):
        piece = focus_pieces[rng.integers(len(focus_pieces))]
        px, py, yaw = piece.pose
        # Look at its front (tables: from any side), from a little off its axis.
        heading = yaw - math.pi / 2 if piece.hinges or "shelf" in piece.name else rng.uniform(-math.pi, math.pi)
        heading += rng.uniform(-0.6, 0.6)
        # A room door is tall: from closer than 2 m it fills the view.
        dist = rng.uniform(2.0 if piece.name.startswith("room_door") else 1.2, 2.8)
        ex, ey = px + dist * math.cos(heading), py + dist * math.sin(heading)
        if not (WALL_MARGIN < ex < env.width - WALL_MARGIN and WALL_MARGIN < ey < env.depth - WALL_MARGIN):
            continue
        if any(footprint_contains(f, ex, ey, _clearance(f)) for f in scene.furniture):
            continue
        ez = rng.uniform(*HEIGHT)
        tz = rng.uniform(0.3, min(max(piece.height, 0.6), 1.2))
        look_yaw = math.atan2(py - ey, px - ex) + rng.uniform(-0.15, 0.15)
        pitch = math.atan2(tz - ez, math.hypot(px - ex, py - ey)) + rng.uniform(-0.08, 0.08)
        return Camera((ex, ey, ez), look_yaw, pitch, rng.uniform(*HFOV))
    # A room too cramped for the rule above: stand in its middle and look at the first piece.
    px, py, _ = focus_pieces[0].pose
    ex, ey = env.width / 2, env.depth / 2
    return Camera((ex, ey, 1.2), math.atan2(py - ey, px - ex), -0.3, 75.0)
