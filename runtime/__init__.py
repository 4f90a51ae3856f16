"""The torch-free runtime: an rtd-edge ONNX model on the robot's CPU.

    from rtd_edge.runtime import open_detector, save_mask
    detector = open_detector(threads=2)         # the bundled model on the fastest backend installed
    detector = open_detector("model.onnx", backend="onnxruntime")   # or a model on a backend you name
    result = detector.detect("goal.png", "current.png")
    save_mask("moved.png", result.mask)

    goal = detector.encode_goal("goal.png")     # the bundled model, or one exported --goal-cache
    result = detector.detect(goal, "current.png")   # the current lane and the fusion only

    result = detector.detect("goal.png", "current.png", align=True)   # registered to the goal first
    result.alignment.aligned, result.valid                             # how it went; the pixels the goal sees

Imports onnxruntime, numpy, opencv and the torch-free parts of rtd_edge only, each name on first
use: ``rtd_edge.runtime.backends`` (the CLI's --backend choices) or ``rtd_edge.runtime.images`` (the
dataset reader) load without onnxruntime.
"""

import importlib

_HOMES = {
    "rtd_edge.runtime.align": ("Alignment",),
    "rtd_edge.runtime.backends": ("BACKENDS", "open_detector"),
    "rtd_edge.runtime.detector": ("DetectionResult", "Detector", "GoalFeatures", "decide"),
    "rtd_edge.runtime.images": ("IMAGE_SUFFIXES", "MAX_PIXELS", "load_image", "preprocess", "read_image"),
    "rtd_edge.model.contract": ("REFERENCE", "ModelInfo", "read_model_info"),
    "rtd_edge.model.files": ("read_model_file",),
    "rtd_edge.runtime.outputs": ("render_overlay", "save_image", "save_mask", "save_overlay", "save_probability",
                                 "save_report"),
    "rtd_edge.runtime.regions": ("Region", "find_regions"),
}
_HOME_OF = {name: module for module, names in _HOMES.items() for name in names}
__all__ = list(_HOME_OF)


def __getattr__(name: str):
    if name not in _HOME_OF:
        raise AttributeError(f"module 'rtd_edge.runtime' has no attribute {name!r}")
    value = getattr(importlib.import_module(_HOME_OF[name]), name)
    globals()[name] = value   # once: later lookups find it without this function
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
