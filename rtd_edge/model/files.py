"""What kind of model file a path holds, told from its bytes rather than its name.

A user may pass an ONNX model where a checkpoint is expected (or the other way round), or a
file of neither kind under either suffix. Each loader asks ``model_kind`` first, so the one
line it prints calls the file by what it is instead of by the way its own parser failed.
Also the bundled models by name and the files beside a model. Torch-free: reads a few bytes, and for
ONNX walks the top level of the protobuf (rtd_edge/model/protobuf.py).
"""

from __future__ import annotations

import os
import zipfile
from importlib import resources
from pathlib import Path

from rtd_edge.errors import InputError
from rtd_edge.files.inputs import NotARegularFile, open_regular_file, regular_file
from rtd_edge.model.contract import ModelInfo, goal_cache_paths, read_model_info
from rtd_edge.model.digest import verify_model
from rtd_edge.model.protobuf import read_onnx

ONNX = "an ONNX model"
CHECKPOINT = "a PyTorch checkpoint"

_PICKLE_PROTOCOL = b"\x80"          # pickle protocol 2 and up: the legacy torch.save format
_ZIP = b"PK\x03\x04"                 # torch.save's zip format holds ARCHIVE/data.pkl
# A bundle's weight map (rtd_edge/network/weight_map.py): JSON whose first entry names this format.
WEIGHT_MAP_FORMAT = "rtd-edge-weight-map/1"
_WEIGHT_MAP_HEAD = f'"format": "{WEIGHT_MAP_FORMAT}"'.encode()
WEIGHTS_SUFFIX = ".weights.json"

# The bundled models by name: each a file stem inside the rtd_edge package (STEM.onnx and its
# goal-caching graphs; STEM.weights.json, the map that rebuilds its checkpoint from them). Every
# --model and open_detector takes these names; DEFAULT_MODEL_NAME is what runs without one
# (README: "Models").
BUNDLED_MODELS = {"small": "bundled/small", "paper": "bundled/paper"}
DEFAULT_MODEL_NAME = "small"


def bundled_model_path(name: str, suffix: str = ".onnx") -> Path:
    """The bundled model ``name``'s file (``suffix`` .onnx, or WEIGHTS_SUFFIX for its checkpoint)."""
    resource = resources.files("rtd_edge").joinpath(*(BUNDLED_MODELS[name] + suffix).split("/"))
    if not resource.is_file():
        what = "weights" if suffix == WEIGHTS_SUFFIX else "model"
        raise InputError(f"the bundled {name} {what} ({BUNDLED_MODELS[name]}{suffix}) is not in this install; pass --model M")
    return Path(str(resource))


def default_model_path() -> Path:
    """The bundled model that ``open_detector()`` and every command without --model use."""
    return bundled_model_path(DEFAULT_MODEL_NAME)


def bundled_models() -> dict[str, Path]:
    """The bundled models this install holds, name -> ONNX file, the default first."""
    names = sorted(BUNDLED_MODELS, key=lambda name: name != DEFAULT_MODEL_NAME)
    found = {}
    for name in names:
        try:
            found[name] = bundled_model_path(name)
        except InputError:
            pass
    return found


def model_path(value: str | os.PathLike, suffix: str = ".onnx") -> Path:
    """What a --model (or checkpoint) argument names: a bundled model by name (small, paper: its
    ``suffix`` file), else a path. A file called like a bundled model is ./NAME."""
    if isinstance(value, str) and value in BUNDLED_MODELS:
        return bundled_model_path(value, suffix)
    return Path(value)


def checkpoint_path(value: str | os.PathLike) -> Path:
    """A checkpoint argument (export CKPT, train --init): a bundled model's weight map by name, else a path."""
    return model_path(value, WEIGHTS_SUFFIX)


def weight_map_path(pair_graph: str | os.PathLike) -> Path:
    """NAME.weights.json beside a bundle's pair graph NAME.onnx."""
    return Path(pair_graph).with_suffix(WEIGHTS_SUFFIX)


def pair_graph_path(weight_map: str | os.PathLike) -> Path:
    """NAME.onnx beside a bundle's weight map NAME.weights.json: ``weight_map_path``'s inverse."""
    weight_map = Path(weight_map)
    return weight_map.with_name(weight_map.name.removesuffix(WEIGHTS_SUFFIX) + ".onnx")


def bundled_name(path: Path) -> str | None:
    """The name of the bundled model whose file ``path`` is, if it is one."""
    for name in BUNDLED_MODELS:
        for suffix in (".onnx", WEIGHTS_SUFFIX):
            try:
                if path.resolve() == bundled_model_path(name, suffix).resolve():
                    return name
            except InputError:
                continue
    return None


def model_label(model: str | os.PathLike | None) -> str:
    """What a report calls the model: a bundled model's name (None: the default's), else the file's name."""
    if model is None:
        return DEFAULT_MODEL_NAME
    return bundled_name(Path(model)) or Path(model).name


def files_read_by(model: Path | None) -> list[Path]:
    """The files opening ``model`` reads (None: the bundled one), to keep outputs off them: the
    model, and a bundle's every file, whichever of them is named: its pair graph, its goal-caching
    graphs (ONNX Runtime and OpenVINO read them, and the weight map rebuilds the checkpoint from their
    weights, which are the only copy) and its weight map (what --backend torch reads for the pair graph)."""

    if model is None:
        try:
            model = default_model_path()
        except InputError:   # opening it says so, in its turn
            return []
    if model.is_file() and is_weight_map(model):   # the graphs beside the file a link points to
        pair = pair_graph_path(model.resolve())
        return [model, pair, *goal_cache_paths(pair)]
    if not model.is_file() or model_kind(model) == CHECKPOINT:
        return [model]
    return [model, *goal_cache_paths(model), weight_map_path(model)]


def model_kind(path: str | os.PathLike) -> str | None:
    """ONNX, CHECKPOINT or None (neither, or unreadable) for an existing file."""
    try:
        with open_regular_file(path, "model file") as f:
            head = f.read(4)
            if head.startswith(_PICKLE_PROTOCOL):
                return CHECKPOINT
            if head.startswith(b"{"):
                f.seek(0)
                return CHECKPOINT if _WEIGHT_MAP_HEAD in f.read(64) else None
            if head == _ZIP:
                return CHECKPOINT if _is_torch_zip(path) else None
        return ONNX if read_onnx(path).is_onnx else None   # the reading every later step takes its fields from
    except (OSError, InputError, ValueError):   # missing, unreadable, not a regular file, or not protobuf: no kind
        return None


def refuse_other_kind(path: str | os.PathLike, wanted: str, hint: str = "") -> None:
    """InputError when ``path`` is recognisably the other kind of model file than ``wanted``.

    A file of neither kind passes: the loader then says why it cannot read it.
    """
    kind = model_kind(path)
    if kind is not None and kind != wanted:
        raise InputError(f"{path}: is {kind}, not {wanted}{hint}")


def check_model_file(path: str | os.PathLike, what: str = "model file") -> Path:
    """``path`` if it is a regular file; where there is none and it reads like a name (no folder, no suffix), the
    line names the bundled models, the likely meaning of ``--model big``."""
    try:
        return regular_file(path, what)
    except NotARegularFile as err:
        name = Path(path)
        if name.exists() or len(name.parts) != 1 or name.suffix:
            raise
        bundled = ", ".join(BUNDLED_MODELS)
        raise NotARegularFile(name, f"{err.problem}, nor a bundled model (by name: {bundled})") from None


def require_model(path: str | os.PathLike) -> str:
    """The kind of ``path``, where either kind will do; InputError naming the file otherwise."""
    path = check_model_file(path)
    kind = model_kind(path)
    if kind is None:
        empty = "empty file, " if path.stat().st_size == 0 else "is "
        raise InputError(f"{path}: {empty}neither {ONNX} nor {CHECKPOINT}")
    return kind


def is_weight_map(path: str | os.PathLike) -> bool:
    """Whether ``path`` (a checkpoint by model_kind) is a bundle's weight map rather than a torch file."""
    with open_regular_file(path, "checkpoint file") as f:
        head = f.read(64)
    return head.startswith(b"{") and _WEIGHT_MAP_HEAD in head


def _is_torch_zip(path: str | os.PathLike) -> bool:
    try:
        with zipfile.ZipFile(path) as archive:
            return any(name.endswith("/data.pkl") or name == "data.pkl" for name in archive.namelist())
    except (zipfile.BadZipFile, OSError):
        return False


def read_model_file(path) -> ModelInfo:
    """The contract of the ONNX model at ``path``, checked against its graph, without opening a session
    (for those that only describe or convert a model); its content digest is checked first."""
    verify_model(path)
    try:
        metadata, inputs, outputs = read_onnx(path).interface
    except ValueError:
        raise InputError(f"{path}: not an ONNX model (its bytes do not parse as one)") from None
    return read_model_info(str(path), metadata, inputs, outputs)
