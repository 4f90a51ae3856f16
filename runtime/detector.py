"""Detecting what was moved between a goal image and a current image of a room: the pipeline every
backend shares (runtime/backends/ holds the backends)."""

from __future__ import annotations

import json
import numbers
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

import rtd_edge.runtime.align as registration
from rtd_edge.model import contract
from rtd_edge.errors import InputError, RuntimeFailure, is_whole_number
from rtd_edge.model.digest import verify_model
from rtd_edge.runtime.images import ImageSource, load_image, pixels, resize_nearest
from rtd_edge.model.contract import ModelInfo
from rtd_edge.runtime.regions import MIN_DIFFERENCE, Region, drop_alike_regions, drop_specks, find_regions


@dataclass
class DetectionResult:
    mask: np.ndarray  # bool, H x W of the current image: True where something was moved
    # float32 change probability at the model's resolution (e.g. 256 x 256); aligned: in the current image's
    # frame at that resolution, 0 where the goal does not see it
    probability: np.ndarray
    regions: list[Region]  # connected regions of the mask, largest first
    # ms: preprocess (read, resize), align (with align=True), inference, postprocess
    timings: dict[str, float] = field(default_factory=dict)
    ran_on: str = ""  # the backend and the precision that computed it, e.g. "openvino bfloat16"
    # align=True: bool as the mask, False where the goal does not see the current's pixel (unknown: the mask
    # is False there too); None without align
    valid: np.ndarray | None = None
    alignment: registration.Alignment | None = None   # align=True: how the current was registered, or why not

    @property
    def changed_fraction(self) -> float:
        return float(self.mask.mean())

    def to_dict(self) -> dict:
        return {
            "image_size": {"width": self.mask.shape[1], "height": self.mask.shape[0]},   # docs/infer-json.md
            "changed_fraction": self.changed_fraction,
            "regions": [region.to_dict() for region in self.regions],
            "timings_ms": dict(self.timings),
            "ran_on": self.ran_on,
            **({"alignment": {**self.alignment.to_dict(), "known_fraction": float(self.valid.mean())}}
               if self.alignment is not None else {}),
        }


@dataclass(frozen=True)
class GoalFeatures:
    """The goal lane's maps for one goal image (``encode_goal``): encode once, detect often."""

    maps: tuple[np.ndarray, ...]
    model: str                          # the model file that made them, for messages
    identity: str                       # the content digest of the goal-lane graph that made them
    pixels: np.ndarray                  # the goal's pixels at the model's input size: align fills with them
    view: registration.GoalView | None = None   # what align needs of the goal (encode_goal(align=True))


Logits = Callable[[np.ndarray, np.ndarray], np.ndarray]


Run = Callable[[dict[str, np.ndarray]], list[np.ndarray]]   # one graph: named inputs -> its outputs


@dataclass(frozen=True)
class GoalCache:
    """A backend's two goal-caching graphs (exported with --goal-cache), named as the contract says."""

    goal_lane: Run          # {goal input: x} -> the maps named ``features``
    detect_from_goal: Run   # {features..., current input: x} -> [logits]
    identity: str           # the goal-lane graph's content digest: features fit where it is the same
    features: tuple[str, ...]    # the maps' names, in order (contract.goal_features)
    precision: str = "float32"   # what the two compute in (the bundle's are float beside an int8 pair graph)

    def logits(self, maps: tuple[np.ndarray, ...], current_name: str, current: np.ndarray) -> np.ndarray:
        """Logits from the goal lane's maps and the current image's pixels (``Detector.prepare``)."""
        return self.detect_from_goal({**dict(zip(self.features, maps)), current_name: current})[0]


def open_goal_cache(path: Path, metadata: dict, output: str, read: Callable, compile_graph: Callable,
                    precision: str | None = None) -> GoalCache | None:
    """A backend's goal-caching graphs beside the pair model ``path``, where both are there.

    ``read(file) -> (graph, its metadata)`` opens one; ``compile_graph(graph, outputs, file) -> Run``
    makes it runnable, after the checks that it is undamaged, comes from the same checkpoint as the
    pair model (``metadata``) and takes the same input size. ``precision``: what the two compute in
    (None: what their metadata says).
    """
    goal_path, detect_path = contract.goal_cache_paths(path)
    if not (goal_path.is_file() and detect_path.is_file()):
        return None
    try:
        features = contract.goal_features(json.loads(metadata.get(contract.PREFIX + "config") or "{}"))
    except (ValueError, AttributeError, RecursionError):   # not JSON (or nested past the stack), or not an object
        raise InputError(f"{path}: its metadata's config is not a JSON object; re-export it") from None
    runs, digests = [], []
    for sibling, outputs in ((goal_path, list(features)), (detect_path, [output])):
        digests.append(verify_model(sibling))   # first: damage may make the metadata undecodable
        graph, sibling_metadata = read(sibling)
        for key, problem in (("source_sha256", "comes from another checkpoint than"),
                             ("input_size", "was exported at another input size than")):
            if sibling_metadata.get(contract.PREFIX + key) != metadata.get(contract.PREFIX + key):
                raise InputError(f"{sibling}: {problem} {path}; re-export both")
        runs.append(compile_graph(graph, outputs, sibling))
    return GoalCache(*runs, identity=digests[0], features=features,
                     precision=precision or sibling_metadata.get(contract.PREFIX + "precision", "float32"))


class Detector:
    """The pipeline every backend shares: read, preprocess, run the network, decide, find regions.

    ``pair_logits`` is the backend: goal and current pixels, uint8 [1, h, w, 3] (``prepare``), ->
    [1, 2, h', w'] logits, normalized its own way (``images.normalized``, or inside OpenVINO's graphs);
    ``goal_cache`` its goal-caching graphs, if it has them. ``name`` is what error
    messages call the model (its path); ``backend`` what runs it (onnxruntime, openvino, torch).
    A backend's ``open_model`` makes one; callers ask ``open_detector`` (runtime/backends).
    """

    def __init__(self, info: ModelInfo, name: str, pair_logits: Logits, goal_cache: GoalCache | None = None, *,
                 backend: str):
        self.info = info
        self.name = name
        self.backend = backend
        self._pair_logits = pair_logits
        self._goal_cache = goal_cache
        self.closed = False

    def close(self) -> None:
        """Release the backend's sessions; the detector answers no more pairs (idempotent)."""
        self._pair_logits = self._goal_cache = None
        self.closed = True

    def __enter__(self) -> "Detector":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def runs_on(self) -> str:
        """What answers a pair, in words: the backend and the precision it computes in."""
        return f"{self.backend} {self.info.precision}"

    @property
    def caches_goals(self) -> bool:
        return self._goal_cache is not None

    @property
    def goal_cached_precision(self) -> str | None:
        """What detecting from encoded goal features computes in (None: no goal cache)."""
        return self._goal_cache.precision if self._goal_cache is not None else None

    def encode_goal(self, goal: ImageSource, align: bool = False) -> GoalFeatures:
        """The goal lane's maps, to pass to ``detect`` in place of the goal image; with ``align``, also
        the goal's keypoints, so that ``detect(features, current, align=True)`` can register to it."""
        if self.closed:
            raise InputError(f"{self.name}: this detector was closed")
        if self._goal_cache is None:
            raise InputError(f"{self.name}: no goal-lane graph beside it (export with --goal-cache)")
        image = load_image(goal, "goal image")
        goal_x = pixels(image, self.info)
        maps = tuple(self._goal_cache.goal_lane({self.info.inputs[0]: goal_x}))
        view = registration.goal_view(image) if align else None
        return GoalFeatures(maps, self.name, self._goal_cache.identity, goal_x, view)

    def prepare(self, image: ImageSource, name: str = "image") -> np.ndarray:
        """What the backend takes of an image (path or array): its pixels at the model's input size."""
        return pixels(load_image(image, name), self.info)

    def logits(self, goal: np.ndarray | GoalFeatures, current: np.ndarray) -> np.ndarray:
        """The backend alone on prepared images (``prepare``), e.g. for timing without pre- and postprocessing."""
        if self.closed:
            raise InputError(f"{self.name}: this detector was closed")
        if not isinstance(goal, GoalFeatures):
            return self._checked(self._pair_logits(goal, current))
        if self._goal_cache is None or goal.identity != self._goal_cache.identity:
            raise InputError(f"{self.name}: goal features from {goal.model} do not fit this model "
                             f"(encoded by another goal-lane graph)")
        return self._checked(self._goal_cache.logits(goal.maps, self.info.inputs[1], current))

    def _checked(self, logits: np.ndarray) -> np.ndarray:
        """The contract's [1, 2, H, W] at the input size, before anything is made of them. An ONNX graph whose
        computed output shape is not the declared one is refused when it is opened (rtd_edge/model/shapes.py); this
        is the second line against one that a shape rule got wrong, and the only one for torch's networks."""
        expected = (1, 2, *self.info.input_size)
        if logits.shape != expected:
            raise RuntimeFailure(f"{self.name}: produced logits of shape {list(logits.shape)}, "
                                 f"the contract says {list(expected)}")
        return logits

    def detect(self, goal: ImageSource | GoalFeatures, current: ImageSource,
               threshold: float | None = None, min_area: int = 0, align: bool = False,
               min_difference: float = MIN_DIFFERENCE) -> DetectionResult:
        """Mask of what was moved in ``current`` compared with ``goal`` (paths or arrays, any sizes).

        Pixels are changed where the changed class wins the argmax of the logits (a tie goes to
        the lower class index, as with ``numpy.argmax``), or, given ``threshold``, where the
        change probability is above it. Regions in which the two images, as the network saw them, hardly
        differ (by ``min_difference`` grey levels in too few pixels: ``regions.drop_alike_regions``; 0 keeps
        them) are dropped, then regions of fewer than ``min_area`` pixels (of the current image).

        With ``align`` the current is first registered to the goal (runtime/align.py) and detected
        warped into the goal's frame; the mask and the probability come back in the current's pixels,
        False (0) where the goal does not see them, which ``valid`` marks unknown. Where registration
        fails, the pair is detected as it is and ``alignment`` says why. Goal features must then come
        from ``encode_goal(goal, align=True)``.
        """
        check_threshold(threshold)
        check_min_area(min_area)
        check_min_difference(min_difference)
        start = time.perf_counter()
        current_image = load_image(current, "current image")
        cached = isinstance(goal, GoalFeatures)
        goal_image = None if cached else load_image(goal, "goal image")
        goal_x = goal if cached else pixels(goal_image, self.info)
        goal_pixels = goal.pixels if cached else goal_x   # what the network sees of the goal, uint8 [1, h, w, 3]
        current_x = pixels(current_image, self.info)
        timings = {"preprocess": (time.perf_counter() - start) * 1e3}
        alignment = None
        if align:
            start = time.perf_counter()
            view = self._goal_view(goal, goal_image)
            alignment = registration.register(view, current_image)
            if alignment.aligned:   # the two model grids: the current's resized, and the goal's
                grid = registration.model_homography(alignment.homography, current_image.shape[:2], view.shape,
                                                     self.info.input_size)
                current_x = registration.warp_into_goal(current_x[0], goal_pixels[0], grid)[None]
            timings["align"] = (time.perf_counter() - start) * 1e3
        start = time.perf_counter()
        logits = self.logits(goal_x, current_x)
        timings["inference"] = (time.perf_counter() - start) * 1e3
        start = time.perf_counter()
        probability, model_mask = decide(logits, self.info.changed_class, threshold, self.name)
        model_mask = drop_alike_regions(model_mask, goal_pixels[0], current_x[0], min_difference)
        valid = None
        if alignment is not None and alignment.aligned:
            # the mask and its probabilities by the same nearest mapping, as find_regions pairs them
            probability = registration.back_to_current(probability, grid, probability.shape)
            model_mask = registration.back_to_current(model_mask.view(np.uint8), grid, model_mask.shape).view(bool)
            valid = registration.known_pixels(alignment.homography, current_image.shape[:2], view.shape)
        elif alignment is not None:
            valid = np.ones(current_image.shape[:2], bool)
        mask = resize_nearest(model_mask.view(np.uint8), current_image.shape[:2]).view(bool)
        if valid is not None:
            mask = mask & valid
        mask = drop_specks(mask, min_area)
        regions = find_regions(mask, probability)
        timings["postprocess"] = (time.perf_counter() - start) * 1e3
        ran_on = f"{self.backend} {self.goal_cached_precision}" if cached else self.runs_on
        return DetectionResult(mask=mask, probability=probability, regions=regions, timings=timings, ran_on=ran_on,
                               valid=valid, alignment=alignment)

    def _goal_view(self, goal: GoalFeatures | None, goal_image: np.ndarray | None) -> registration.GoalView:
        """What registration needs of the goal: kept in its features, else made from its image."""
        if goal_image is not None:
            return registration.goal_view(goal_image)
        if goal.view is None:
            raise InputError(f"{self.name}: goal features encoded without alignment; "
                             f"encode the goal with encode_goal(goal, align=True) to detect with align=True")
        return goal.view


def decide(
    logits: np.ndarray, changed_class: int, threshold: float | None = None, name: str = "model"
) -> tuple[np.ndarray, np.ndarray]:
    """[1, 2, h, w] logits -> (float32 change probability h x w, bool change mask h x w)."""
    if logits.ndim != 4 or logits.shape[:2] != (1, 2):
        raise RuntimeFailure(f"{name}: produced logits of shape {list(logits.shape)}, expected [1, 2, H, W]")
    logits = logits[0].astype(np.float32, copy=False)
    if not np.isfinite(logits).all():
        raise RuntimeFailure(f"{name}: produced non-finite logits")
    # Softmax over two classes is the logistic of their difference: one exp instead of two.
    margin = logits[changed_class] - logits[1 - changed_class]
    probability = np.negative(margin)                     # 1 / (1 + exp(-margin)), in one float32 array
    with np.errstate(over="ignore"):                      # exp(+large) = inf gives probability 0, as it should
        np.exp(probability, out=probability)
    probability += 1
    np.reciprocal(probability, out=probability)
    if threshold is None:
        # argmax: the changed class wins only with the larger logit, or on a tie as the lower index
        mask = margin > 0 if changed_class == 1 else margin >= 0
    else:
        mask = probability > threshold
    return probability, mask


def _is_real(value) -> bool:
    """A real number, not a bool (True is an int to Python, not a threshold to a user)."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def check_threshold(threshold: float | None) -> None:
    if threshold is not None and not (_is_real(threshold) and 0.0 <= threshold <= 1.0):
        raise InputError(f"threshold must be a number between 0 and 1 (None: argmax), got {threshold!r}")


def available_cpus() -> int:
    """The CPUs this process may run on (its affinity mask, where the system has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def check_min_area(min_area: int) -> None:
    if not is_whole_number(min_area, 0):
        raise InputError(f"min_area must be a whole number of pixels, 0 or more, got {min_area!r}")


def check_min_difference(min_difference: float) -> None:
    if not (_is_real(min_difference) and 0.0 <= min_difference <= 255.0):
        raise InputError(f"min_difference must be a number of grey levels from 0 to 255 (0: off), "
                         f"got {min_difference!r}")


def check_threads(threads: int | None) -> None:
    """The one check of a thread count, for every command and backend that takes one.

    None leaves the choice to the backend (onnxruntime: one thread per physical core). More
    threads than CPUs only contend for them, and a huge count grows memory without end.
    """
    if threads is None:
        return
    limit = available_cpus()
    if not is_whole_number(threads, 1, limit):
        raise InputError(f"threads must be a positive integer up to {limit} (the CPUs this process may use), "
                         f"got {threads!r}")
