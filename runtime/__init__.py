"""The torch-free runtime: an rtd-edge ONNX model on the robot's CPU.

    from rtd_edge.runtime import Detector, open_detector, save_mask
    detector = open_detector(threads=2)         # the bundled model on the fastest backend installed
    detector = Detector("model.onnx", threads=2)   # or a model on ONNX Runtime itself
    result = detector.detect("goal.png", "current.png")
    save_mask("moved.png", result.mask)

    goal = detector.encode_goal("goal.png")     # the bundled model, or one exported --goal-cache
    result = detector.detect(goal, "current.png")   # the current lane and the fusion only

Imports onnxruntime, numpy, opencv and the torch-free parts of rtd_edge only.
"""

from rtd_edge.detectors import open_detector
from rtd_edge.runtime.detector import DetectionResult, Detector, GoalFeatures, PairDetector, decide
from rtd_edge.runtime.images import IMAGE_SUFFIXES, MAX_PIXELS, load_image, preprocess, read_image
from rtd_edge.runtime.model_info import REFERENCE, ModelInfo, read_model_info
from rtd_edge.runtime.outputs import (
    render_overlay, save_image, save_mask, save_overlay, save_probability, save_report,
)
from rtd_edge.runtime.regions import Region, find_regions

__all__ = [
    "open_detector", "DetectionResult", "Detector", "GoalFeatures", "PairDetector", "decide",
    "IMAGE_SUFFIXES", "MAX_PIXELS", "load_image", "preprocess", "read_image",
    "REFERENCE", "ModelInfo", "read_model_info",
    "render_overlay", "save_image", "save_mask", "save_overlay", "save_probability", "save_report",
    "Region", "find_regions",
]
