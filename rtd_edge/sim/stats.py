"""The statistics recorded in dataset.json, computed from the samples' meta files."""

from __future__ import annotations

from collections import Counter

import numpy as np

from rtd_edge.model.contract import INPUT_SIZE

KINDS = ("object", "drawer", "door", "room_door")
SMALL_FRACTION = 0.01  # "small target": under 1 % of the image


def split_statistics(metas: list[dict]) -> dict:
    image_px = INPUT_SIZE[0] * INPUT_SIZE[1]
    targets = [t for m in metas for t in m["targets"]]
    distractors = [d for m in metas for d in m["distractors"]]
    n = max(len(metas), 1)
    covers = np.array([m["mask_cover"] for m in metas]) if metas else np.zeros(1)
    visible = [max(t["area_goal_px"], t["area_current_px"]) for t in targets]
    return {
        "samples": len(metas),
        "targets": len(targets),
        "targets_per_kind": {k: sum(t["kind"] == k for t in targets) for k in KINDS},
        "distractors_per_kind": {k: sum(d["kind"] == k for d in distractors) for k in KINDS},
        "targets_per_sample": {str(k): v for k, v in sorted(Counter(len(m["targets"]) for m in metas).items())},
        "object_moves_per_mode": dict(sorted(Counter(t["mode"] for t in targets if t["kind"] == "object").items())),
        "share_samples_with_door_or_drawer_target": round(
            sum(any(t["kind"] != "object" for t in m["targets"]) for m in metas) / n, 4),
        "share_samples_with_distractor": round(sum(bool(m["distractors"]) for m in metas) / n, 4),
        "mask_cover": {"mean": round(float(covers.mean()), 6), "min": round(float(covers.min()), 6),
                       "max": round(float(covers.max()), 6)},
        "share_targets_under_1pct_of_image": round(
            sum(v < SMALL_FRACTION * image_px for v in visible) / max(len(targets), 1), 4),
        "out_of_view_targets": sum(t["out_of_view"] for t in targets),
    }
