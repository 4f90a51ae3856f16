"""Where the no-change false alarms come from: the robot profile's no-change pairs by how far the camera came back.

    python -m rtd_edge.benchmarks.false_alarms_by_pose --data ~/rtd-work/robot [--split test] [--model small]
        [--align] [--json out.json]

A no-change pair of the robot profile (its mask empty) is either one render twice, each with its own camera
effects ("identical"), or the room seen again from the robot's return pose under another light, perhaps with
a distractor moved ("nuisance"; ``rtd_edge/sim/robot.py``). Each is run through ``detect`` as ``rtd-edge eval``
runs it, and counted as ``eval`` counts false alarms (``rtd_edge.evaluation.false_alarms``: a region of 100
pixels or more), in rows by the camera's translation between the two visits (from each sample's meta), and
by whether a distractor moved; then the nuisance pairs with no distractor moved again, by how far the light
turned. A translation moves near things against far ones (parallax), which no homography registers away, and
a turned light moves shading and shadows.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from rtd_edge.data.layout import load_sample, sample_names
from rtd_edge.evaluation.false_alarms import DEFAULT_MIN_AREA, FalseAlarms
from rtd_edge.runtime import open_detector

TRANSLATION_BINS_CM = (0.0, 3.0, 6.0, math.inf)   # the profile's return pose: up to 10 cm each way
LIGHT_BINS_DEG = (0.0, 1.0, 30.0, math.inf)        # the profile turns the light by up to 60 degrees, or not at all


def translation_cm(meta: dict) -> float:
    goal, current = meta["camera_goal"]["eye"], meta["camera_current"]["eye"]
    return 100.0 * math.dist(goal, current)


def light_turn_deg(meta: dict) -> float:
    """The angle between the light's directions at the two visits."""
    cosine = sum(a * b for a, b in zip(meta["light"]["direction"], meta["light_current"]["direction"]))
    return math.degrees(math.acos(max(-1.0, min(1.0, cosine))))


def _bin(value: float, bins: tuple[float, ...]) -> tuple[float, float]:
    return next((low, high) for low, high in zip(bins, bins[1:]) if value < high)


def rows_of(meta: dict) -> list[tuple[tuple, str]]:
    """(the row's place in the tables, the row) of each row a no-change pair counts in."""
    if meta["pair"]["kind"] == "identical":
        return [((0, 0.0, False), "identical renders")]
    low, high = _bin(translation_cm(meta), TRANSLATION_BINS_CM)
    moved = bool(meta["distractors"])
    pose = f"return pose {low:g}-{high:g} cm" if high != math.inf else f"return pose {low:g} cm and more"
    rows = [((1, low, moved), pose + (", a distractor moved" if moved else ""))]
    if not moved:
        low, high = _bin(light_turn_deg(meta), LIGHT_BINS_DEG)
        light = ("the light as it was" if low == 0 else f"the light turned {low:g}-{high:g} degrees"
                 if high != math.inf else f"the light turned {low:g} degrees or more")
        rows.append(((2, low, False), f"no distractor moved, {light}"))
    return rows


def count(detector, split_dir: Path, align: bool) -> dict[str, dict]:
    alarms: dict[tuple, tuple[str, FalseAlarms]] = {}
    for name in sample_names(split_dir):
        goal, current, mask = load_sample(split_dir, name)
        if mask.any():
            continue
        meta = json.loads((split_dir / "meta" / f"{name}.json").read_text())
        pred = detector.detect(goal, current, align=align).mask
        for place, row in rows_of(meta):
            alarms.setdefault(place, (row, FalseAlarms(DEFAULT_MIN_AREA)))[1].update(pred, mask)
    return {row: a.result()["no_change"] for _, (row, a) in sorted(alarms.items())}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="a dataset of the robot profile")
    parser.add_argument("--split", default="test")
    parser.add_argument("--model", default="small")
    parser.add_argument("--backend", default="auto")
    parser.add_argument("--align", action="store_true", help="register each current to its goal first")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    detector = open_detector(args.model, backend=args.backend)
    rows = count(detector, args.data / args.split, args.align)
    print(f"\n{args.data} ({args.split}{', --align' if args.align else ''}), {args.model} on {detector.runs_on}: "
          f"no-change pairs with a region of {DEFAULT_MIN_AREA} px or more\n")
    for title, light in (("no-change pairs", False), ("nuisance pairs, by the light", True)):
        print(f"\n| {title} | pairs | with a region | mean changed fraction |\n|---|---:|---:|---:|")
        for row, r in rows.items():
            if row.startswith("no distractor moved, ") == light:
                print(f"| {row} | {r['pairs']} | {r['with_region']} ({r['with_region_percent']:.0f} %) | "
                      f"{r['mean_changed_percent']:.2f} % |")
    if args.json:
        args.json.write_text(json.dumps({"model": args.model, "split": args.split, "align": args.align,
                                         "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
