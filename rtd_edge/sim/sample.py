"""One sample: build a room, render its goal state, rearrange it, render the current state."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np

from rtd_edge.errors import RuntimeFailure
from rtd_edge.sim.version import GENERATOR_VERSION, NO_CHANGE_SHARE
from rtd_edge.sim.bodies import Builder
from rtd_edge.sim.placement import populate
from rtd_edge.sim.rearrange import MIN_VISIBLE_PX, rearrange
from rtd_edge.sim.render import Light, area_of, body_areas, label_counts, pixels_of, render
from rtd_edge.sim.robot import PairNuisance, draw_nuisance
from rtd_edge.sim.scene import ENVIRONMENTS, build, environment
from rtd_edge.sim.seeding import TAG_NUISANCE, TAG_SAMPLE, rng_for
from rtd_edge.sim.viewpoint import choose_camera

YAW_NOISE_DEG = 2.0  # the paper's delta
ATTEMPTS = 20


@dataclass
class Sample:
    goal: np.ndarray  # BGR uint8
    current: np.ndarray
    mask_goal: np.ndarray  # bool: the targets' pixels in the goal photo (goal state)
    mask_current: np.ndarray  # bool: the targets' pixels in the current photo (current state)
    mask: np.ndarray  # bool, the label: both places of every target, in the current photo's frame
    meta: dict


@lru_cache(maxsize=64)
def _environment(seed: int, split: str, index: int):
    return environment(seed, split, index)


def sample_name(index: int) -> str:
    return f"{index:06d}"


def make_sample(b: Builder, seed: int, split: str, index: int, profile: str = "paper",
                no_change_share: float = NO_CHANGE_SHARE) -> Sample:
    """The sample (seed, split, index) of a profile (the robot profile's with its share of pairs
    where nothing moved); a function of those alone."""
    env_index = index % ENVIRONMENTS[split]
    for attempt in range(ATTEMPTS):
        rng = rng_for(seed, split, TAG_SAMPLE, index, attempt)
        # The robot profile's nuisances come from a stream of their own: the room, the targets and
        # the goal view are drawn as in the paper profile.
        nuisance_rng = rng_for(seed, split, TAG_NUISANCE, index, attempt) if profile == "robot" else None
        sample = _attempt(b, rng, nuisance_rng, seed, split, index, env_index, attempt, no_change_share)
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


def _attempt(b: Builder, rng, nuisance_rng, seed, split, index, env_index, attempt,
             no_change_share) -> Sample | None:
    b.reset()
    env = _environment(seed, split, env_index)
    scene = build(b, env)
    populate(b, rng, scene, split)
    camera = choose_camera(rng, scene)
    light = Light.sample(rng)
    if nuisance_rng is None:   # the paper profile: a +-2 degree yaw, nothing else
        turn = YAW_NOISE_DEG if rng.random() < 0.5 else -YAW_NOISE_DEG
        nuisance = PairNuisance("change", camera.turned(turn), light, None, None)
    else:
        nuisance = draw_nuisance(nuisance_rng, camera, light, no_change_share)
    goal, goal_seg = render(b.client, camera, light)
    # The label lives in the current photo's frame: where the targets stood, seen by the current
    # camera before they moved (the paper profile's cameras differ by 2 degrees, and its label
    # keeps the goal photo's pixels, as the authors' data does).
    before_seg = goal_seg
    if nuisance_rng is not None and nuisance.moves_targets:
        before_seg = render(b.client, nuisance.current_camera, nuisance.current_light)[1]
    if nuisance.kind == "identical":
        changes = []
    else:
        changes = rearrange(b, rng, scene, _areas(goal_seg, scene), nuisance.current_camera,
                            targets=nuisance.moves_targets)
    targets = [c for c in changes if c.role == "target"]
    if nuisance.moves_targets and not targets:
        return None
    if nuisance.kind == "identical":
        current, current_seg = goal, goal_seg
    else:
        current, current_seg = render(b.client, nuisance.current_camera, nuisance.current_light)
    h, w = goal_seg.shape
    mask_goal, mask_current, before = np.zeros((h, w), bool), np.zeros((h, w), bool), np.zeros((h, w), bool)
    records = []
    for c in changes:
        in_goal, in_current = pixels_of(goal_seg, c.uid, c.links), pixels_of(current_seg, c.uid, c.links)
        if c.role == "target":
            mask_goal |= in_goal
            mask_current |= in_current
            before |= in_goal if before_seg is goal_seg else pixels_of(before_seg, c.uid, c.links)
        record = {k: v for k, v in asdict(c).items() if v is not None and k not in ("uid", "links")}
        record.update(area_goal_px=int(in_goal.sum()), area_current_px=int(in_current.sum()))
        # Out of view: seen in one state only (moved out of or into the picture, or hidden).
        record["out_of_view"] = record["area_current_px"] == 0 or record["area_goal_px"] == 0
        records.append(record)
    mask = before | mask_current
    if nuisance_rng is not None and nuisance.moves_targets and mask.sum() < MIN_VISIBLE_PX:
        return None   # the return pose turned every target out of the current view: no fair label
    meta = {
        "generator_version": GENERATOR_VERSION, "profile": "paper" if nuisance_rng is None else "robot",
        "seed": seed, "split": split, "index": index,
        "name": sample_name(index), "environment": env_index, "attempt": attempt,
        "camera_goal": camera.as_dict(), "camera_current": nuisance.current_camera.as_dict(),
        "light": light.as_dict(), "objects_in_room": len(scene.items),
        "mask_cover": round(float(mask.mean()), 6),
        "targets": [r for r in records if r["role"] == "target"],
        "distractors": [r for r in records if r["role"] == "distractor"],
    }
    if nuisance_rng is None:
        meta["yaw_perturbation_deg"] = turn
    else:
        goal = nuisance.goal_effects.apply(nuisance_rng, goal)
        current = goal if nuisance.kind == "identical" else nuisance.current_effects.apply(nuisance_rng, current)
        meta.update(pair=nuisance.as_dict(), light_current=nuisance.current_light.as_dict())
        if no_change_share != NO_CHANGE_SHARE:   # recorded where it is not the default: a default sample's bytes
            meta["no_change_share"] = no_change_share   # are those from before the option
    for r in records:
        del r["role"]
    return Sample(goal, current, mask_goal, mask_current, mask, meta)
