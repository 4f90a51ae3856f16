"""One sample: build a room, render its goal state, rearrange it, render the current state."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np

from rtd_edge.errors import RuntimeFailure
from rtd_edge.sim import GENERATOR_VERSION
from rtd_edge.sim.bodies import Builder
from rtd_edge.sim.placement import populate
from rtd_edge.sim.rearrange import rearrange
from rtd_edge.sim.render import Light, area_of, body_areas, label_counts, pixels_of, render
from rtd_edge.sim.scene import ENVIRONMENTS, build, environment
from rtd_edge.sim.seeding import TAG_SAMPLE, rng_for
from rtd_edge.sim.viewpoint import choose_camera

YAW_NOISE_DEG = 2.0  # the paper's delta
ATTEMPTS = 20


@dataclass
class Sample:
    goal: np.ndarray  # BGR uint8
    current: np.ndarray
    mask_goal: np.ndarray  # bool
    mask_current: np.ndarray
    meta: dict


@lru_cache(maxsize=64)
def _environment(seed: int, split: str, index: int):
    return environment(seed, split, index)


def sample_name(index: int) -> str:
    return f"{index:06d}"


def make_sample(b: Builder, seed: int, split: str, index: int) -> Sample:
    """The sample (seed, split, index); a function of those three alone."""
    env_index = index % ENVIRONMENTS[split]
    for attempt in range(ATTEMPTS):
        rng = rng_for(seed, split, TAG_SAMPLE, index, attempt)
        sample = _attempt(b, rng, seed, split, index, env_index, attempt)
        if sample is not None:
            return sample
    raise RuntimeFailure(f"{split}/{sample_name(index)}: no visible target after {ATTEMPTS} attempts")


def _areas(seg: np.ndarray, scene) -> dict:
    """Visible pixels per object body and per hinge (keyed (uid, links)), for picking targets."""
    counts = label_counts(seg)
    areas = body_areas(counts)
    for h in scene.hinges:
        areas[(h.uid, h.links)] = area_of(counts, h.uid, h.links)
    return areas


def _attempt(b: Builder, rng, seed, split, index, env_index, attempt) -> Sample | None:
    b.reset()
    env = _environment(seed, split, env_index)
    scene = build(b, env)
    populate(b, rng, scene, split)
    camera = choose_camera(rng, scene)
    light = Light.sample(rng)
    turn = YAW_NOISE_DEG if rng.random() < 0.5 else -YAW_NOISE_DEG
    current_camera = camera.turned(turn)
    goal, goal_seg = render(b.client, camera, light)
    changes = rearrange(b, rng, scene, _areas(goal_seg, scene), current_camera)
    targets = [c for c in changes if c.role == "target"]
    if not targets:
        return None
    current, current_seg = render(b.client, current_camera, light)
    h, w = goal_seg.shape
    mask_goal, mask_current = np.zeros((h, w), bool), np.zeros((h, w), bool)
    records = []
    for c in changes:
        in_goal, in_current = pixels_of(goal_seg, c.uid, c.links), pixels_of(current_seg, c.uid, c.links)
        if c.role == "target":
            mask_goal |= in_goal
            mask_current |= in_current
        record = {k: v for k, v in asdict(c).items() if v is not None and k not in ("uid", "links")}
        record.update(area_goal_px=int(in_goal.sum()), area_current_px=int(in_current.sum()))
        # Out of view: seen in one state only (moved out of or into the picture, or hidden).
        record["out_of_view"] = record["area_current_px"] == 0 or record["area_goal_px"] == 0
        records.append(record)
    meta = {
        "generator_version": GENERATOR_VERSION, "seed": seed, "split": split, "index": index,
        "name": sample_name(index), "environment": env_index, "attempt": attempt,
        "camera_goal": camera.as_dict(), "camera_current": current_camera.as_dict(), "yaw_perturbation_deg": turn,
        "light": light.as_dict(), "objects_in_room": len(scene.items),
        "mask_cover": round(float((mask_goal | mask_current).mean()), 6),
        "targets": [r for r in records if r["role"] == "target"],
        "distractors": [r for r in records if r["role"] == "distractor"],
    }
    for r in records:
        del r["role"]
    return Sample(goal, current, mask_goal, mask_current, meta)
