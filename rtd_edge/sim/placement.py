"""Putting objects on surfaces without overlaps, and setting the goal state of the room."""

from __future__ import annotations

import math

import numpy as np

from rtd_edge.sim.bodies import Builder
from rtd_edge.sim.furniture import Surface, hinge_state
from rtd_edge.sim.objects import Item, kinds_for, make_item
from rtd_edge.sim.scene import Scene

GAP = 0.015  # between footprints, m


def fits(surface: Surface, item: Item) -> bool:
    return item.height < surface.clearance and item.radius < min(surface.hx, surface.hy)


def find_spot(rng: np.random.Generator, scene: Scene, index: int, item: Item, accept=None,
              tries: int = 25) -> tuple[float, float] | None:
    """A free (u, v) on surface ``index`` for ``item`` (other items keep their places).

    ``accept(u, v)`` may add a condition, e.g. a displacement range.
    """
    surface = scene.surfaces[index]
    if not fits(surface, item):
        return None
    others = [(o.u, o.v, o.radius) for o in scene.items if o.surface == index and o is not item]
    r = item.radius
    for _ in range(tries):
        u = rng.uniform(-surface.hx + r, surface.hx - r)
        v = rng.uniform(-surface.hy + r, surface.hy - r)
        if all(math.hypot(u - ou, v - ov) > r + orad + GAP for ou, ov, orad in others) and \
                (accept is None or accept(u, v)):
            return u, v
    return None


def put(b: Builder, scene: Scene, item: Item, index: int, u: float, v: float, yaw: float) -> None:
    item.surface, item.u, item.v, item.yaw = index, u, v, yaw
    b.move(item.uid, scene.surfaces[index].point(u, v), yaw)


def item_position(scene: Scene, item: Item) -> np.ndarray:
    return np.asarray(scene.surfaces[item.surface].point(item.u, item.v))


def populate(b: Builder, rng: np.random.Generator, scene: Scene, split: str) -> None:
    """The goal state: 6 to 16 objects on the surfaces; drawers and doors mostly closed."""
    named, random_shapes = kinds_for(split)
    areas = np.array([s.hx * s.hy for s in scene.surfaces])
    weights = areas / areas.sum()
    for _ in range(int(rng.integers(6, 17))):
        pool = named if rng.random() < 0.75 else random_shapes
        item = make_item(b, rng, split, pool[rng.integers(len(pool))])
        for _ in range(4):
            index = int(rng.choice(len(scene.surfaces), p=weights))
            spot = find_spot(rng, scene, index, item)
            if spot is not None:
                put(b, scene, item, index, *spot, rng.uniform(-math.pi, math.pi))
                scene.items.append(item)
                break
        else:  # nowhere to stand
            b.remove(item.uid)
    for hinge in scene.hinges:
        r = rng.random()
        hinge_state(b, hinge, 0.0 if r < 0.65 else rng.uniform(0.7, 1.0) if r < 0.85 else rng.uniform(0.1, 0.5))
