"""``rtd-edge eval``: the paper's metrics, its pixel-difference baseline and its error analysis.

Works with any detector (ONNX in the torch-free base install, or a checkpoint), on any split
in the dataset layout. Metrics are the paper's (``rtd_edge.evaluation.metrics``), in percent.

Pixel difference: a pixel is changed where the mean over channels of |goal - current| exceeds
a threshold in grey levels. The threshold is the one with the best mIoU on the valid split
when the dataset has one (searched over PIXEL_THRESHOLDS), else DEFAULT_PIXEL_THRESHOLD.

Error analysis (the paper's Table 3, from the dataset's metadata) over the samples whose IoU
is below 10 %; one sample can count in several rows:
- too_small: a target smaller than 1 % of the image in both views;
- out_of_view: a target wholly out of one view, or cut by the image border;
- below_threshold: a distractor (moved < 30 cm, or a door/drawer < 60 %) predicted as changed
  (at least 10 % of its pixels; needs the dataset's mask_distractor/ folder);
- door_drawer / moved_object: the kinds of the targets in those samples.
No-change pairs (an empty truth mask) are left out of it: they score IoU 0 whatever is predicted.

False alarms (``rtd_edge.evaluation.false_alarms``), for the model and for pixel difference: on no-change pairs the
share with a region of at least ``min_area`` pixels and the mean changed fraction, on changed pairs the
regions that touch no target. ``evaluate_identical``: each sample's goal against itself and its current
against itself, where any region is a false alarm.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from rtd_edge.data.layout import load_meta, load_sample, sample_names
from rtd_edge.errors import InputError
from rtd_edge.evaluation.false_alarms import DEFAULT_MIN_AREA, FalseAlarms, IdenticalPairs
from rtd_edge.files.outputs import make_output_folder, save_image, write_text_atomic
from rtd_edge.evaluation.metrics import Metrics, sample_iou
from rtd_edge.runtime.images import read_image
from rtd_edge.runtime.regions import MIN_DIFFERENCE

IOU_FAILURE = 10.0                 # percent, as the paper's analysis
SMALL_TARGET = 0.01                # fraction of the image
DISTRACTOR_HIT = 0.10              # fraction of a distractor's pixels predicted as changed
PIXEL_THRESHOLDS = tuple(range(5, 125, 5))
DEFAULT_PIXEL_THRESHOLD = 30
DOOR_KINDS = ("door", "drawer", "room_door")
TILE_EDGE_BGR = (96, 96, 96)


def pixel_difference(goal: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Mean absolute difference over channels, float32 H x W, in grey levels."""
    return np.abs(goal.astype(np.int16) - current.astype(np.int16)).mean(axis=2, dtype=np.float32)


def bar_disabled(progress: bool) -> bool | None:
    """tqdm's disable: None draws the bar on a terminal only, never into a log or a pipe."""
    return None if progress else True


def choose_pixel_threshold(split_dir: Path, progress: bool = True) -> int:
    """The pixel-difference threshold with the best mIoU on ``split_dir``."""
    from tqdm import tqdm

    metrics = {t: Metrics() for t in PIXEL_THRESHOLDS}
    for name in tqdm(sample_names(split_dir), desc="pixel-difference threshold (valid)",
                     disable=bar_disabled(progress)):
        goal, current, mask = load_sample(split_dir, name)
        diff = pixel_difference(goal, current)
        for t, m in metrics.items():
            m.update((diff > t)[None], mask[None])
    return max(PIXEL_THRESHOLDS, key=lambda t: metrics[t].result()["miou"])


@dataclass
class SampleRecord:
    name: str
    iou: float
    errors: list[str] = field(default_factory=list)
    no_change: bool = False          # an empty truth mask


def meta_problem(meta) -> str | None:
    """What in a meta record failure_causes cannot read, or None."""
    if not isinstance(meta, dict):
        return f"a JSON {type(meta).__name__}, expected an object"
    for role in ("targets", "distractors"):
        records = meta.get(role, [])
        if not isinstance(records, list) or not all(isinstance(r, dict) for r in records):
            return f"{role!r} is not a list of objects"
    for target in meta.get("targets", []):
        for key in ("area_goal_px", "area_current_px"):
            area = target.get(key, 0)
            if isinstance(area, bool) or not isinstance(area, (int, float)):
                return f"a target's {key!r} is a {type(area).__name__}, expected a number"
        if not isinstance(target.get("kind", ""), str):
            return f"a target's 'kind' is a {type(target['kind']).__name__}, expected a string"
    return None


def checked_meta(split_dir: Path, name: str) -> dict:
    """The sample's meta record ({} where the layout has none), refused in one line if malformed."""
    meta = load_meta(split_dir, name)
    if meta is None:
        return {}
    problem = meta_problem(meta)
    if problem:
        raise InputError(f"{split_dir / 'meta' / f'{name}.json'}: malformed meta ({problem})")
    return meta


def failure_causes(meta: dict, pred: np.ndarray, split_dir: Path, name: str) -> list[str]:
    image_px = pred.size
    causes = []
    targets = meta.get("targets", [])
    areas = [(t.get("area_goal_px", 0), t.get("area_current_px", 0)) for t in targets]
    if any(max(a) < SMALL_TARGET * image_px for a in areas):
        causes.append("too_small")
    if any(t.get("out_of_view") or t.get("truncated") or min(a) == 0 for t, a in zip(targets, areas)):
        causes.append("out_of_view")
    distractor_mask = split_dir / "mask_distractor" / f"{name}.png"
    if meta.get("distractors") and distractor_mask.is_file():
        d = read_image(distractor_mask, cv2.IMREAD_GRAYSCALE, size=pred.shape) > 128
        if d.any() and (pred & d).sum() >= DISTRACTOR_HIT * d.sum():
            causes.append("below_threshold")
    kinds = {t.get("kind") for t in targets}
    if kinds & set(DOOR_KINDS):
        causes.append("door_drawer")
    if "object" in kinds:
        causes.append("moved_object")
    return causes


@dataclass
class Evaluation:
    split: str
    model: dict
    pixel_difference: dict
    records: list[SampleRecord]
    false_alarms: dict               # {"model": ..., "pixel_difference": ...}: FalseAlarms.result()
    identical: dict | None = None    # IdenticalPairs.result(), where evaluate_identical ran

    def errors(self) -> dict:
        failed = [r for r in self.records if r.iou < IOU_FAILURE and not r.no_change]
        counts = {k: 0 for k in ("too_small", "out_of_view", "below_threshold", "door_drawer", "moved_object")}
        for r in failed:
            for cause in r.errors:
                counts[cause] += 1
        return {"iou_below_percent": IOU_FAILURE, "failed_samples": len(failed), **counts}

    def to_dict(self) -> dict:
        identical = {"identical": self.identical} if self.identical is not None else {}
        return {"split": self.split, "samples": len(self.records), "model": self.model,
                "pixel_difference": self.pixel_difference, "errors": self.errors(),
                "false_alarms": self.false_alarms, **identical}


def summarise(metrics: Metrics) -> dict:
    result = metrics.result()
    return {k: round(result[k], 3) for k in ("miou", "f1", "precision", "recall", "change_f1")}


def evaluate(detector, data: Path, split: str = "test", threshold: float | None = None,
             progress: bool = True, min_area: int = DEFAULT_MIN_AREA, align: bool = False,
             min_difference: float = MIN_DIFFERENCE) -> Evaluation:
    """Run ``detector`` over ``data/split``; false alarms count regions of at least ``min_area`` pixels;
    ``align`` and ``min_difference`` as ``Detector.detect``'s (align: each current registered to its goal first)."""
    from tqdm import tqdm

    split_dir = data / split
    names = sample_names(split_dir)
    valid = data / "valid"
    if split != "valid" and valid.is_dir():
        pixel_threshold, source = choose_pixel_threshold(valid, progress), "valid split"
    else:
        pixel_threshold, source = DEFAULT_PIXEL_THRESHOLD, "default"
    model_metrics, diff_metrics, records = Metrics(), Metrics(), []
    # mIoU over the pairs where something moved: a no-change pair scores IoU 0 whatever is predicted
    # (the paper's rule), so the robot profile's 10 % of them are judged by the false alarms instead.
    changed_metrics = Metrics()
    model_alarms, diff_alarms = FalseAlarms(min_area), FalseAlarms(min_area)
    for name in tqdm(names, desc=f"evaluating {split}", disable=bar_disabled(progress)):
        goal, current, mask = load_sample(split_dir, name)
        pred = detector.detect(goal, current, threshold, align=align, min_difference=min_difference).mask
        diff_pred = pixel_difference(goal, current) > pixel_threshold
        no_change = not mask.any()
        model_metrics.update(pred[None], mask[None])
        diff_metrics.update(diff_pred[None], mask[None])
        if not no_change:
            changed_metrics.update(pred[None], mask[None])
        model_alarms.update(pred, mask)
        diff_alarms.update(diff_pred, mask)
        iou = 100.0 * float(sample_iou(pred[None], mask[None])[0])
        meta = checked_meta(split_dir, name)
        causes = failure_causes(meta, pred, split_dir, name) if iou < IOU_FAILURE and not no_change else []
        records.append(SampleRecord(name, iou, causes, no_change))
    diff = {**summarise(diff_metrics), "threshold": pixel_threshold, "threshold_from": source}
    alarms = {"model": model_alarms.result(), "pixel_difference": diff_alarms.result()}
    model = {**summarise(model_metrics), "changed_pairs": summarise(changed_metrics) if changed_metrics.count else None}
    return Evaluation(split, model, diff, records, alarms)


def evaluate_identical(detector, split_dir: Path, threshold: float | None = None, progress: bool = True,
                       min_area: int = DEFAULT_MIN_AREA, align: bool = False,
                       min_difference: float = MIN_DIFFERENCE) -> dict:
    """``IdenticalPairs.result()`` over each sample's goal against itself and current against itself
    (``align`` and ``min_difference`` as ``evaluate``'s)."""
    from tqdm import tqdm

    pairs = IdenticalPairs(min_area)
    for name in tqdm(sample_names(split_dir), desc="identical pairs", disable=bar_disabled(progress)):
        goal, current, _ = load_sample(split_dir, name)
        for role, image in (("goal", goal), ("current", current)):
            pairs.update(detector.detect(image, image, threshold, align=align, min_difference=min_difference).mask,
                         f"{name} {role}")
    return pairs.result()


def markdown(ev: Evaluation, model_name: str) -> str:
    rows = [("rtd-edge: " + model_name, ev.model), (f"pixel difference (> {ev.pixel_difference['threshold']}, "
                                                   f"from {ev.pixel_difference['threshold_from']})", ev.pixel_difference)]
    lines = [f"# Evaluation on the {ev.split} split ({len(ev.records)} samples)", "",
             "| method | mIoU | F1 (macro, per sample) | precision | recall | change F1 |",
             "|---|---:|---:|---:|---:|---:|"]
    lines += [f"| {label} | {m['miou']:.1f} | {m['f1']:.1f} | {m['precision']:.1f} | {m['recall']:.1f} | "
              f"{m['change_f1']:.1f} |" for label, m in rows]
    changed = ev.model["changed_pairs"]
    if changed is not None and any(r.no_change for r in ev.records):
        lines += ["", f"On the pairs where something moved alone (no-change pairs score IoU 0 whatever is "
                      f"predicted): mIoU {changed['miou']:.1f}, F1 {changed['f1']:.1f}."]
    errors = ev.errors()
    lines += ["", f"## Error analysis: {errors['failed_samples']} samples with IoU below {IOU_FAILURE:.0f} %", "",
              "| cause | samples |", "|---|---:|"]
    lines += [f"| {k.replace('_', ' ')} | {v} |" for k, v in errors.items()
              if k not in ("iou_below_percent", "failed_samples")]
    lines += false_alarm_lines(ev.false_alarms, [label for label, _ in rows])
    if ev.identical is not None:
        lines += identical_lines(ev.identical)
    return "\n".join(lines) + "\n"


def false_alarm_lines(alarms: dict, labels: list[str]) -> list[str]:
    """The false-alarm table of ``markdown``: one row per method (labels: the model's, pixel difference's)."""
    min_area = alarms["model"]["min_area"]
    lines = ["", f"## False alarms: regions of at least {min_area} pixels", "",
             "| method | no-change pairs with a region | their mean changed fraction | regions off target, "
             "in changed pairs | per changed pair |", "|---|---:|---:|---:|---:|"]
    for label, key in zip(labels, ("model", "pixel_difference")):
        none, changed = alarms[key]["no_change"], alarms[key]["changed"]
        quiet = (f"{none['with_region']} of {none['pairs']} ({none['with_region_percent']:.1f} %)",
                 f"{none['mean_changed_percent']:.2f} %") if none["pairs"] else ("-", "-")
        per_pair = f"{changed['off_target_per_pair']:.2f}" if changed["pairs"] else "-"
        lines.append(f"| {label} | {quiet[0]} | {quiet[1]} | {changed['off_target_regions']} in "
                     f"{changed['pairs']} | {per_pair} |")
    if not alarms["model"]["no_change"]["pairs"]:
        lines += ["", "No no-change pairs in this split: every truth mask has a target."]
    return lines


def identical_lines(identical: dict) -> list[str]:
    """The identical-pair paragraph of ``markdown``."""
    where = f" ({identical['largest_region_in']})" if identical["largest_region_in"] else ""
    return ["", f"## Identical pairs: {identical['pairs']} (each goal and each current against itself)", "",
            f"{identical['with_region']} with a region of at least {identical['min_area']} pixels; the largest "
            f"region {identical['largest_region_px']} pixels{where}; mean changed fraction "
            f"{identical['mean_changed_percent']:.2f} %."]


def sample_grid(detector, split_dir: Path, records: list[SampleRecord], detect_options: dict) -> np.ndarray:
    """Rows goal | current | ground truth | prediction (``detector.detect(goal, current, **detect_options)``, as
    the figures were made), labelled with name and IoU."""
    rows = []
    for r in records:
        goal, current, mask = load_sample(split_dir, r.name)
        pred = detector.detect(goal, current, **detect_options).mask
        rows.append(contact_row([goal, current, mask, pred], f"{r.name}  IoU {r.iou:.1f}"))
    return np.concatenate(rows, axis=0)


def contact_row(tiles: list[np.ndarray], label: str) -> np.ndarray:
    """BGR images and bool masks (white where changed), all of one size, side by side, labelled top left;
    a grey line at each tile's left and top edge tells two black masks, and two rows, apart."""
    row = np.concatenate([np.repeat(t[:, :, None] * np.uint8(255), 3, 2) if t.dtype == bool else t
                          for t in tiles], axis=1)
    width = tiles[0].shape[1]
    for x in range(width, row.shape[1], width):
        row[:, x] = TILE_EDGE_BGR
    row[0] = TILE_EDGE_BGR
    cv2.putText(row, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 255, 255), 1)
    return row


def write_report(ev: Evaluation, detector, data: Path, out: Path, model_name: str, detect_options: dict,
                 per_end: int = 4) -> None:
    """OUT/report.md (tables), OUT/samples.png (best and worst samples), OUT/per_sample.csv."""
    make_output_folder(out)
    write_text_atomic(out / "report.md", markdown(ev, model_name))
    write_text_atomic(out / "per_sample.csv", "name,iou,errors\n" + "".join(
        f"{r.name},{r.iou:.3f},{' '.join(r.errors)}\n" for r in ev.records))
    ranked = sorted(ev.records, key=lambda r: r.iou, reverse=True)
    chosen = ranked[:per_end] + [r for r in ranked[-per_end:] if r not in ranked[:per_end]]
    grid = sample_grid(detector, data / ev.split, chosen, detect_options)
    save_image(out / "samples.png", grid)
