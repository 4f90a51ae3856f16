"""Rearranging the goal room into the current one, by the paper's definitions.

A target is an object moved more than 30 cm or a drawer/door whose opening changed by more
than 60 % of its range. A distractor changes less than that and is not in the mask.
Margins keep every change clear of the thresholds, so no label sits on a boundary.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rtd_edge.sim.bodies import Builder
from rtd_edge.sim.camera import Camera
from rtd_edge.sim.furniture import Hinge, hinge_state
from rtd_edge.sim.objects import Item
from rtd_edge.sim.placement import find_spot, item_position, put
from rtd_edge.sim.scene import Scene

MOVE_THRESHOLD_M = 0.30
OPENING_THRESHOLD = 0.60
TARGET_MIN_MOVE = 0.35
TARGET_MIN_OPENING = 0.65
DISTRACTOR_MOVE = (0.05, 0.22)
DISTRACTOR_OPENING = (0.10, 0.40)
HINGE_TARGET_CHANCE = 0.35
MIN_VISIBLE_PX = 20  # what changes must show in the goal view; fewer pixels are not a fair label
DISTRACTOR_CHANCE = 0.4


@dataclass
class Change:
    role: str  # "target" | "distractor"
    kind: str  # "object" | "drawer" | "door" | "room_door"
    name: str
    uid: int
    links: tuple[int, ...] | None  # the links whose pixels are its pixels; None: the whole body
    mode: str  # objects: other_surface | same_surface | out_of_view | nudge; hinges: open | close
    displacement_m: float | None = None
    opening_change: float | None = None  # fraction of the range
    opening_goal: float | None = None
    opening_current: float | None = None


def _move_item(b: Builder, rng, scene: Scene, item: Item, role: str, current_camera: Camera) -> Change | None:
    start = item_position(scene, item)
    own = item.surface

    def dist(index, u, v):
        return float(np.linalg.norm(np.asarray(scene.surfaces[index].point(u, v)) - start))

    if role == "distractor":
        lo, hi = DISTRACTOR_MOVE
        spot = find_spot(rng, scene, own, item, lambda u, v: lo <= dist(own, u, v) <= hi, tries=40)
        if spot is None:
            return None
        put(b, scene, item, own, *spot, item.yaw + rng.uniform(-0.5, 0.5))
        return Change(role, "object", item.name, item.uid, None, "nudge", round(dist(own, *spot), 4))

    others = [i for i in range(len(scene.surfaces)) if i != own]
    modes = ["other_surface", "same_surface", "out_of_view"]
    first = rng.choice(3, p=[0.45, 0.3, 0.25])
    for mode in modes[first:] + modes[:first]:
        if mode == "same_surface":
            candidates = [own]
        else:
            candidates = [others[i] for i in rng.permutation(len(others))][:6]
        for index in candidates:
            def accept(u, v, index=index):
                if dist(index, u, v) < TARGET_MIN_MOVE:
                    return False
                if mode != "out_of_view":
                    return True
                base = np.asarray(scene.surfaces[index].point(u, v))
                top = base + [0, 0, item.height]
                return not (current_camera.sees(base, 1.2) or current_camera.sees(top, 1.2))

            spot = find_spot(rng, scene, index, item, accept)
            if spot is not None:
                d = dist(index, *spot)
                put(b, scene, item, index, *spot, rng.uniform(-math.pi, math.pi))
                return Change(role, "object", item.name, item.uid, None, mode, round(d, 4))
    return None


def _move_hinge(b: Builder, rng, hinge: Hinge, role: str) -> Change | None:
    f = hinge.opening
    if role == "target":
        if f <= 1 - TARGET_MIN_OPENING:
            g = rng.uniform(f + TARGET_MIN_OPENING, 1.0)
        elif f >= TARGET_MIN_OPENING:
            g = rng.uniform(0.0, f - TARGET_MIN_OPENING)
        else:
            return None
    else:
        delta = rng.uniform(*DISTRACTOR_OPENING)
        g = f + delta if f + delta <= 1.0 else f - delta
    hinge_state(b, hinge, g)
    return Change(role, hinge.kind, hinge.name, hinge.uid, hinge.links, "open" if g > f else "close",
                  opening_change=round(abs(g - f), 4), opening_goal=round(f, 4), opening_current=round(g, 4))


def rearrange(b: Builder, rng: np.random.Generator, scene: Scene, goal_areas: dict, current_camera: Camera,
              targets: bool = True) -> list[Change]:
    """Apply 1 to 4 targets (none where ``targets`` is False: a no-change pair) and maybe distractors
    to the scene; ``goal_areas`` maps body or (body, links) to its visible pixels in the goal view:
    only what shows at least MIN_VISIBLE_PX pixels there is changed, so every target is visible in
    the goal view."""
    items = [i for i in scene.items if goal_areas.get(i.uid, 0) >= MIN_VISIBLE_PX]
    hinges = [h for h in scene.hinges if goal_areas.get((h.uid, h.links), 0) >= MIN_VISIBLE_PX]
    rng.shuffle(items)
    rng.shuffle(hinges)
    changes: list[Change] = []
    n_targets = int(rng.choice([1, 2, 3, 4], p=[0.35, 0.3, 0.2, 0.15])) if targets else 0
    for _ in range(n_targets):
        change = None
        # With no object in view a door or drawer is the only possible target: try each
        # visible one rather than throw away a built room (a retry costs a whole new room).
        if hinges and (not items or rng.random() < HINGE_TARGET_CHANCE):
            change = _move_hinge(b, rng, hinges.pop(), "target")
            while change is None and hinges and not items:
                change = _move_hinge(b, rng, hinges.pop(), "target")
        while change is None and items:
            change = _move_item(b, rng, scene, items.pop(), "target", current_camera)
        if change is not None:
            changes.append(change)
    if rng.random() < DISTRACTOR_CHANCE:
        for _ in range(int(rng.integers(1, 3))):
            pick_hinge = hinges and (not items or rng.random() < 0.4)
            change = _move_hinge(b, rng, hinges.pop(), "distractor") if pick_hinge else \
                _move_item(b, rng, scene, items.pop(), "distractor", current_camera) if items else None
            if change is not None:
                changes.append(change)
    return changes
