"""The input/output contract of an rtd-edge ONNX model, as recorded in its ``metadata_props``.

The exporter writes these keys; the runtime reads them and assumes nothing else. Values are
strings (ONNX metadata is string-to-string); structured values are JSON.

| key                       | example value                          | meaning                                   |
|---------------------------|----------------------------------------|-------------------------------------------|
| rtd_edge.format           | "1"                                    | version of this contract                  |
| rtd_edge.inputs           | '["goal", "current"]'                  | graph input names, goal lane first        |
| rtd_edge.output           | "logits"                               | graph output name, [1, 2, H, W] logits    |
| rtd_edge.input_size       | "[256, 256]"                           | [height, width] the graph expects         |
| rtd_edge.color_order      | "BGR"                                  | channel order of the 3-channel inputs     |
| rtd_edge.normalization    | '{"scale": 0.0078125, "offset": -1.0}' | x = uint8 * scale + offset, per channel   |
| rtd_edge.changed_class    | "1"                                    | class index of "rearrangement target"     |
| rtd_edge.config           | JSON of RTDConfig                      | the network's hyperparameters             |
| rtd_edge.source_sha256    | hex digest                             | SHA-256 of the checkpoint it came from    |
| rtd_edge.precision        | "float32" or "int8"                    | what the graph computes in                |
| rtd_edge.content_sha256   | hex digest                             | SHA-256 of the file's other bytes (last)  |
"""

PREFIX = "rtd_edge."
FORMAT_VERSION = "1"
# Written last into every ONNX file rtd-edge writes, checked by every backend (rtd_edge/model_digest.py).
DIGEST_KEY = PREFIX + "content_sha256"

# The reference's contract (docs/parity-fixture.md): cv2.imread BGR uint8, x / 128 - 1.
INPUT_SIZE = (256, 256)
COLOR_ORDER = "BGR"
SCALE = 1.0 / 128.0
OFFSET = -1.0
CHANGED_CLASS = 1
INPUT_NAMES = ("goal", "current")
OUTPUT_NAME = "logits"

# Bounds on what a model file may declare (its metadata here, a checkpoint's config likewise):
# a side bounds the memory one pair takes to prepare and run, a length bounds a value read.
MAX_INPUT_SIDE = 1024

# torch's ONNX exporter implements opset 18 and newer; an older request would silently come out as 18.
MIN_OPSET = 18
# Opset 20 has a Gelu operator: one node where 18 needs Div, Erf, Add and two Muls.
DEFAULT_OPSET = 20
MAX_VALUE_CHARS = 4096

KEYS = (
    "format", "inputs", "output", "input_size", "color_order",
    "normalization", "changed_class", "config", "source_sha256", "precision",
)


def normalize_pixels(pixels, scale: float, offset: float):
    """uint8 pixels (any shape) -> float32 ``pixels * scale + offset``: the model's input values.

    The runtime, the exporter's verification and the training data all normalize through this one
    function, so the graph sees in use the values it was trained and verified on.
    """
    import numpy as np  # here, not above: the CLI's parser imports this module and stays numpy-free

    # float32 arithmetic throughout, so scale 1/128 and offset -1 equal the reference's x / 128 - 1 bit for bit;
    # one array written, not three (the cast, the product and the sum each made one).
    out = np.multiply(pixels, np.float32(scale), dtype=np.float32)
    out += np.float32(offset)
    return out


def reference_pair():
    """Paths of the authors' fixture pair (goal.png, current.png) shipped in the package."""
    from importlib import resources

    folder = resources.files("rtd_edge").joinpath("reference")
    return folder.joinpath("goal.png"), folder.joinpath("current.png")


# Goal caching: the goal lane and the rest of the network as two graphs beside the pair model
# (metadata rtd_edge.role "goal_lane" and "detect_from_goal"), joined by the goal lane's maps:
# h1..h4, and the detail map where the network has a detail path.
GOAL_FEATURES = ("goal_h1", "goal_h2", "goal_h3", "goal_h4")
GOAL_DETAIL = "goal_detail"
CSCDNET_GOAL_FEATURES = tuple(f"goal_f{i}" for i in range(1, 7))   # CSCDNet's lane: f1..f6


def goal_features(config: dict) -> tuple[str, ...]:
    """The goal lane's maps, in order, for a network's config (the checkpoint's, or the metadata's)."""
    if config.get("architecture") == "cscdnet":
        return CSCDNET_GOAL_FEATURES
    return GOAL_FEATURES + ((GOAL_DETAIL,) if config.get("detail_dim") else ())


# The goal-caching graphs by role, in goal_cache_paths' order: how weight maps and shared weights name them.
GOAL_CACHE_ROLES = ("goal", "detect")


def goal_cache_paths(model_path):
    """(goal-lane graph, detect-from-goal graph) beside an exported pair model."""
    from pathlib import Path

    model_path = Path(model_path)
    return model_path.with_suffix(".goal.onnx"), model_path.with_suffix(".detect.onnx")


def metadata_props(input_size, config_json: str, source_sha256: str, precision: str = "float32",
                   changed_class: int = CHANGED_CLASS) -> dict[str, str]:
    """The metadata_props of an exported model: this module's contract, as ONNX's strings."""
    import json

    values = {
        "format": FORMAT_VERSION,
        "inputs": json.dumps(list(INPUT_NAMES)),
        "output": OUTPUT_NAME,
        "input_size": json.dumps(list(input_size)),
        "color_order": COLOR_ORDER,
        "normalization": json.dumps({"scale": SCALE, "offset": OFFSET}),
        "changed_class": str(changed_class),
        "config": config_json,
        "source_sha256": source_sha256,
        "precision": precision,
    }
    return {PREFIX + k: v for k, v in values.items()}


def set_metadata_props(model, props: dict[str, str]) -> None:
    """Make ``props`` the metadata_props of the ONNX ModelProto ``model`` (the one writer of them).
    A content digest among them is dropped: it belongs to the file it was read from, and writing
    the model seals it anew (rtd_edge/model_digest.py)."""
    del model.metadata_props[:]
    for key, value in props.items():
        if key != DIGEST_KEY:
            model.metadata_props.add(key=key, value=value)
