"""What ``--align`` costs per pair: registration alone, the goal's side of it, and detect with and without it.

    python -m rtd_edge.benchmarks.align_cost [--model small] [--threads 2] [--runs 30] [--json cost.json]

The pair is the reference fixture's (rtd_edge/reference/, a simulated room), the current seen again 3 degrees
off, zoomed 2 %, shifted and tilted (a robot's return error), at 256 x 256 and resized to 640 x 480.
OpenCV runs on ``--threads`` threads (``cv2.setNumThreads``), the model on the same number. Calls are
timed side by side (``rtd_edge.runtime.timing``); the table gives medians in ms:

- register: ``align.register`` with the goal's keypoints made once (what goal caching keeps);
- goal view: ``align.goal_view``, the goal's keypoints (once per goal);
- detect, detect --align: the goal encoded once; their difference is all that --align adds (registration,
  the warp into the goal's frame, the mask and probability mapped back, the known pixels).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from rtd_edge.model.contract import reference_pair
from rtd_edge.runtime import align, open_detector
from rtd_edge.runtime.cpu import cpu_features, cpu_model
from rtd_edge.runtime.timing import time_interleaved

SIZES = ((256, 256), (480, 640))   # height, width


def return_pose(shape: tuple[int, int], degrees: float = 3.0, scale: float = 1.02, shift=(4.0, -3.0),
                perspective=(2e-5, -1.5e-5)) -> np.ndarray:
    """A robot's return error as a homography from the current's pixels to the goal's (``shape``: height,
    width): a rotation and zoom about the centre, a shift and a slight perspective (tests/test_align.py too)."""
    height, width = shape
    c, s = scale * np.cos(np.deg2rad(degrees)), scale * np.sin(np.deg2rad(degrees))
    centre = np.array([[1, 0, -width / 2], [0, 1, -height / 2], [0, 0, 1]])
    back = np.array([[1, 0, width / 2 + shift[0]], [0, 1, height / 2 + shift[1]], [0, 0, 1]])
    tilt = np.array([[1, 0, 0], [0, 1, 0], [*perspective, 1]])
    return back @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ tilt @ centre


def pair(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The reference goal and its current off by the return error, both at ``shape`` (height, width)."""
    goal, current = (cv2.imread(str(path)) for path in reference_pair())
    moved = cv2.warpPerspective(current, return_pose(goal.shape[:2]), goal.shape[1::-1],
                                flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)
    return tuple(cv2.resize(image, shape[::-1], interpolation=cv2.INTER_LINEAR) for image in (goal, moved))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="small")
    parser.add_argument("--backend", default="onnxruntime")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=30)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    cv2.setNumThreads(args.threads)
    detector = open_detector(args.model, args.threads, args.backend)
    print(f"CPU: {cpu_model()}; features: {' '.join(cpu_features())}; OpenCV {cv2.__version__}, "
          f"{args.threads} threads; {args.model} on {detector.runs_on}; median of {args.runs} runs, ms")
    print("| image | register | goal view | detect | detect --align | --align adds | inliers |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    rows = []
    for shape in SIZES:
        goal, current = pair(shape)
        view = align.goal_view(goal)
        plain, aligned = detector.encode_goal(goal), detector.encode_goal(goal, align=True)
        alignment = align.register(view, current)
        register, view_cost, detect, detect_aligned = time_interleaved([
            lambda: align.register(view, current), lambda: align.goal_view(goal),
            lambda: detector.detect(plain, current), lambda: detector.detect(aligned, current, align=True)],
            args.runs)
        row = {"image": f"{shape[1]}x{shape[0]}", "register_ms": register.p50_ms, "goal_view_ms": view_cost.p50_ms,
               "detect_ms": detect.p50_ms, "detect_align_ms": detect_aligned.p50_ms,
               "align_adds_ms": detect_aligned.p50_ms - detect.p50_ms, "aligned": alignment.aligned,
               "inliers": alignment.inliers}
        rows.append(row)
        print(f"| {row['image']} | {register.p50_ms:.1f} | {view_cost.p50_ms:.1f} | {detect.p50_ms:.1f} | "
              f"{detect_aligned.p50_ms:.1f} | {row['align_adds_ms']:.1f} | "
              f"{alignment.inliers if alignment.aligned else 'not aligned: ' + alignment.reason} |")
    if args.json:
        args.json.write_text(json.dumps({"cpu": cpu_model(), "features": cpu_features(), "threads": args.threads,
                                         "model": args.model, "ran_on": detector.runs_on, "runs": args.runs,
                                         "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
