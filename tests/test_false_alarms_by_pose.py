"""Where the no-change false alarms come from (python -m rtd_edge.benchmarks.false_alarms_by_pose): its rows."""

from __future__ import annotations

import json

import cv2
import numpy as np

from rtd_edge.benchmarks import false_alarms_by_pose


def _sample(split, name, goal, current, mask, kind, eye_current, distractors=(), light_current=(0.0, 0.0, 1.0)):
    for folder, image in (("goal", goal), ("current", current), ("mask", mask)):
        (split / folder).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(split / folder / f"{name}.png"), image)
    (split / "meta").mkdir(exist_ok=True)
    meta = {"pair": {"kind": kind}, "distractors": list(distractors),
            "camera_goal": {"eye": [1.0, 2.0, 1.0]}, "camera_current": {"eye": eye_current},
            "light": {"direction": [0.0, 0.0, 1.0]}, "light_current": {"direction": list(light_current)}}
    (split / "meta" / f"{name}.json").write_text(json.dumps(meta))


def test_no_change_pairs_are_counted_by_the_return_pose(tiny_model, tmp_path, capsys):
    split = tmp_path / "robot" / "test"
    room = np.random.default_rng(0).integers(0, 256, (256, 256, 3), np.uint8)
    moved = room.copy()
    moved[100:160, 100:160] = 255 - moved[100:160, 100:160]   # what the diff model marks: a region
    empty, target = np.zeros((256, 256), np.uint8), np.zeros((256, 256), np.uint8)
    target[100:160, 100:160] = 255
    _sample(split, "a", room, room, empty, "identical", [1.0, 2.0, 1.0])
    _sample(split, "b", room, room, empty, "nuisance", [1.01, 2.0, 1.0])                 # 1 cm: nothing marked
    _sample(split, "c", room, moved, empty, "nuisance", [1.08, 2.0, 1.0], (), (0.0, 0.6, 0.8))   # 8 cm: a region
    _sample(split, "d", room, moved, empty, "nuisance", [1.0, 2.04, 1.0], [{"kind": "object"}])
    _sample(split, "e", room, moved, target, "change", [1.0, 2.0, 1.0])                  # a change: not counted
    out = tmp_path / "rows.json"
    false_alarms_by_pose.main(["--data", str(tmp_path / "robot"), "--model", str(tiny_model),
                               "--backend", "onnxruntime", "--json", str(out)])
    rows = json.loads(out.read_text())["rows"]
    assert list(rows) == ["identical renders", "return pose 0-3 cm", "return pose 3-6 cm, a distractor moved",
                          "return pose 6 cm and more", "no distractor moved, the light as it was",
                          "no distractor moved, the light turned 30 degrees or more"]   # c's: 36.9 degrees
    assert [(r["pairs"], r["with_region"]) for r in rows.values()] == [(1, 0), (1, 0), (1, 1), (1, 1), (1, 0), (1, 1)]
    printed = capsys.readouterr().out
    assert "| return pose 6 cm and more | 1 | 1 (100 %) |" in printed
    assert "| nuisance pairs, by the light |" in printed
    assert "| no distractor moved, the light turned 30 degrees or more | 1 | 1 (100 %) |" in printed
