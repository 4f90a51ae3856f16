"""A real-photo check: what the models mark on photographs under edits that move nothing, and where a patch
was moved. A check of behaviour, not a training set; the pairs and their edits: benchmarks/photo_edits.py.

    python -m rtd_edge.benchmarks.real_photos [--models small paper] [--photos china flower ...]
        [--min-area 100] [--align] [--threads N] [--backend B] [--precision P] [--json FILE] [--out FOLDER]

For each photo, case and method (each model through ``open_detector``; pixel difference, eval's baseline, at
its default threshold): the regions of at least ``--min-area`` pixels of the 640-wide current (as
``infer --min-area`` keeps them), the changed fraction of the whole mask and, where something was moved, the
IoU against the truth (the paper's, ``rtd_edge.evaluation.metrics``) and the share of each of its two places
marked (where the square was cut out and inpainted, where it was pasted). ``--align`` passes ``align=True`` to each model's
``detect``; pixel difference is never aligned. ``--out`` writes a contact sheet per photo, PHOTO.png: a row per
case, goal | current | truth | each method's mask. Prints a summary over the photos, the moved square's two
places, then each photo's rows.
"""

from __future__ import annotations

import argparse
import datetime
import inspect
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from rtd_edge.benchmarks.photo_edits import (CASES, MOVED_CASES, available_photos, describe, load_photo, make_pair,
                                             moved_places)
from rtd_edge.errors import InputError, RTDError
from rtd_edge.evaluation.report import DEFAULT_PIXEL_THRESHOLD, contact_row, pixel_difference
from rtd_edge.evaluation.false_alarms import DEFAULT_MIN_AREA
from rtd_edge.evaluation.metrics import sample_iou
from rtd_edge.runtime.regions import region_areas

PIXEL_DIFFERENCE = "pixel difference"
SHEET_TILE_WIDTH = 320           # pixels: a contact sheet's tile, half the photos' width

MaskOf = Callable[[np.ndarray, np.ndarray], np.ndarray]   # (goal, current) -> bool mask at the current's size


@dataclass(frozen=True)
class Row:
    photo: str
    case: str
    method: str
    regions: int                 # of at least min_area pixels
    largest_region_px: int       # of any size; 0: nothing marked
    changed_percent: float
    iou: float | None            # against the truth, 0 to 1; None where nothing was moved
    # the share of each of the truth's two places marked: where the square was cut out (and inpainted), where
    # it was pasted
    found_where_cut: float | None
    found_where_pasted: float | None


def model_masks(detector, align: bool) -> MaskOf:
    """The detector's masks; with ``align``, registered first, where this detector's ``detect`` can."""
    if align and "align" not in inspect.signature(detector.detect).parameters:
        raise InputError(f"{detector.name}: this detector's detect() takes no align")
    options = {"align": True} if align else {}
    return lambda goal, current: detector.detect(goal, current, **options).mask


def pixel_difference_mask(goal: np.ndarray, current: np.ndarray) -> np.ndarray:
    return pixel_difference(goal, current) > DEFAULT_PIXEL_THRESHOLD


def measure(mask: np.ndarray, truth: np.ndarray | None, places: tuple[np.ndarray, np.ndarray] | None,
            min_area: int, photo: str, case: str, method: str) -> Row:
    areas = region_areas(mask)[1][1:]    # the background's left out
    iou = None if truth is None else round(float(sample_iou(mask, truth)[0]), 3)
    cut, pasted = (None, None) if places is None else (round(float(mask[place].mean()), 3) for place in places)
    return Row(photo, case, method, int((areas >= min_area).sum()), int(areas.max(initial=0)),
               round(100.0 * float(mask.mean()), 3), iou, cut, pasted)


def _tile(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    size = (SHEET_TILE_WIDTH, round(h * SHEET_TILE_WIDTH / w))
    if image.dtype == bool:
        return cv2.resize(image.view(np.uint8), size, interpolation=cv2.INTER_NEAREST).view(bool)
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def check_photo(name: str, photo: np.ndarray, methods: dict[str, MaskOf], min_area: int,
                sheet: bool) -> tuple[list[Row], np.ndarray | None]:
    """Every case of one photo: its rows, and its contact sheet where ``sheet``."""
    rows, sheet_rows = [], []
    for case in CASES:
        goal, current, truth = make_pair(photo, case)
        places = moved_places(photo, case)
        masks = {method: mask_of(goal, current) for method, mask_of in methods.items()}
        rows += [measure(mask, truth, places, min_area, name, case, method) for method, mask in masks.items()]
        if sheet:
            shown = truth if truth is not None else np.zeros(current.shape[:2], bool)
            tiles = [_tile(t) for t in (goal, current, shown, *masks.values())]
            sheet_rows.append(contact_row(tiles, f"{name} {case}: goal | current | truth | {' | '.join(masks)}"))
    return rows, np.concatenate(sheet_rows, axis=0) if sheet else None


def _mean(values: list[float]) -> float:
    return sum(values) / len(values)


def summary_table(rows: list[Row], methods: list[str], min_area: int) -> str:
    """A row per case over the photos: per method, the photos with a region (and the regions), the changed
    fraction's mean and maximum, the mean IoU where something was moved."""
    head = "| case |" + "".join(f" {m}: photos with a region >= {min_area} px (regions) | {m}: changed %, mean / max "
                                f"| {m}: IoU |" for m in methods)
    lines = [head, "|---|" + "---:|---:|---:|" * len(methods)]
    for case in CASES:
        cells = []
        for method in methods:
            of = [r for r in rows if r.case == case and r.method == method]
            marked = sum(r.regions > 0 for r in of)
            changed = [r.changed_percent for r in of]
            iou = f"{_mean([r.iou for r in of]):.2f}" if case in MOVED_CASES else ""
            cells += [f"{marked}/{len(of)} ({sum(r.regions for r in of)})",
                      f"{_mean(changed):.2f} / {max(changed):.2f}", iou]
        lines.append(f"| {case} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def places_table(rows: list[Row], methods: list[str]) -> str:
    """A row per moved case over the photos: per method, the mean share of each of the truth's two places
    marked (where the square was cut out and inpainted, where it was pasted), which the IoU alone does not tell
    apart."""
    lines = ["| moved square: share of each place marked |" + "".join(f" {m}: where cut / where pasted |" for m in methods),
             "|---|" + "---:|" * len(methods)]
    for case in MOVED_CASES:
        cells = []
        for method in methods:
            of = [r for r in rows if r.case == case and r.method == method]
            cells.append(f"{_mean([r.found_where_cut for r in of]):.2f} / {_mean([r.found_where_pasted for r in of]):.2f}")
        lines.append(f"| {case} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def detail_table(rows: list[Row], methods: list[str], min_area: int) -> str:
    """A row per photo and case: per method, regions >= min_area / changed % / IoU."""
    lines = ["| photo | case |" + "".join(f" {m}: regions / changed % / IoU |" for m in methods),
             "|---|---|" + "---:|" * len(methods)]
    by_key = {(r.photo, r.case, r.method): r for r in rows}
    for photo in dict.fromkeys(r.photo for r in rows):
        for case in CASES:
            cells = []
            for method in methods:
                r = by_key[photo, case, method]
                cells.append(f"{r.regions} / {r.changed_percent:.2f} / " + (f"{r.iou:.2f}" if r.iou is not None else "-"))
            lines.append(f"| {photo} | {case} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + f"\n\n(regions of at least {min_area} px)"


def main(argv=None) -> int:
    from rtd_edge.runtime.backends import add_arguments

    p = argparse.ArgumentParser(prog="python -m rtd_edge.benchmarks.real_photos", description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=["small", "paper"],
                   help="bundled models by name (small, paper) or model files")
    p.add_argument("--photos", nargs="+", help="photos by name (default: every one whose package is installed)")
    p.add_argument("--min-area", type=int, default=DEFAULT_MIN_AREA, help="pixels: smaller regions are specks")
    p.add_argument("--align", action="store_true", help="register each current to its goal before detecting")
    p.add_argument("--json", type=Path, help="write every figure, the edits and the machine as JSON")
    p.add_argument("--out", type=Path, help="folder for a contact sheet per photo (PHOTO.png)")
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        run(args)
    except RTDError as err:   # one line, as the CLI's commands say it
        print(f"real_photos: error: {err}", file=sys.stderr)
        return err.exit_code
    return 0


def run(args: argparse.Namespace) -> None:
    from rtd_edge.files.outputs import OutputSet, check_outputs, make_output_folder, save_image, write_text_atomic
    from rtd_edge.runtime.backends import open_detector
    from rtd_edge.runtime.cpu import cpu_features, cpu_model
    from rtd_edge.runtime.detector import check_min_area

    check_min_area(args.min_area)
    check_outputs([args.json] if args.json else [], folders=[args.out] if args.out else [])
    photos = {name: load_photo(name) for name in (args.photos or available_photos())}
    if not photos:
        raise InputError("no photos: install scikit-learn (pip install '.[dev]')")
    methods, ran_on = {}, {}
    for name in args.models:
        detector = open_detector(name, args.threads, args.backend, args.precision)
        methods[name], ran_on[name] = model_masks(detector, args.align), detector.runs_on
    methods[PIXEL_DIFFERENCE] = pixel_difference_mask
    rows, sheets = [], {}
    for name, photo in photos.items():
        print(f"real_photos: {name}", file=sys.stderr)
        photo_rows, sheets[name] = check_photo(name, photo, methods, args.min_area, args.out is not None)
        rows += photo_rows
    machine = {"cpu": cpu_model(), "features": cpu_features(), "date": datetime.date.today().isoformat()}
    print(f"Real-photo check, {machine['date']}, {machine['cpu']} ({' '.join(machine['features'])}); "
          f"models on {', '.join(f'{m}: {r}' for m, r in ran_on.items())}{', aligned' if args.align else ''}; "
          f"pixel difference > {DEFAULT_PIXEL_THRESHOLD} grey levels\n")
    print(summary_table(rows, list(methods), args.min_area) + "\n")
    print(places_table(rows, list(methods)) + "\n")
    print(detail_table(rows, list(methods), args.min_area))
    with OutputSet():   # the JSON and the sheets, all or none
        if args.json:
            payload = {**machine, "min_area": args.min_area, "align": args.align, "ran_on": ran_on,
                       "pixel_threshold": DEFAULT_PIXEL_THRESHOLD, **describe(photos),
                       "rows": [asdict(r) for r in rows]}
            write_text_atomic(args.json, json.dumps(payload, indent=2) + "\n")
        if args.out:
            make_output_folder(args.out)
            for name, sheet in sheets.items():
                save_image(args.out / f"{name}.png", sheet)


if __name__ == "__main__":
    raise SystemExit(main())
