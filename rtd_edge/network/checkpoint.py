"""Loading and saving the network's weights: the authors' checkpoints and our own.

Two formats are read, both with ``torch.load(..., weights_only=True)`` so that no pickled
code can run (and a bundled model's weight map, rebuilt from its graphs: bundle_weights.py):

* the authors' format: a raw ``state_dict`` of their ``Model`` (keys listed with shapes in
  ``authors_state_dict_keys.json``, aliases included, optionally under a ``module.`` prefix
  as DataParallel saves it). Their keys are mapped onto ours by ``AUTHORS_KEY_MAP``, the way
  timm's checkpoint filters do;
* ours: ``{"format": FORMAT, "config": {...}, "state_dict": {...}, "meta": {...}}``, written
  atomically by ``save_checkpoint``. Training checkpoints add optimiser state and the like.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import re
import warnings
import zipfile
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from rtd_edge.model.config import RTDConfig
from rtd_edge.errors import InputError, first_line
from rtd_edge.files.outputs import atomic_path
from rtd_edge.model.files import CHECKPOINT, check_model_file, is_weight_map, model_kind
from rtd_edge.network import Network, build_network

FORMAT = "rtd-edge-checkpoint/1"

# The dtypes a weight may be stored in; loading computes in float32. Integer buffers (BatchNorm's
# num_batches_tracked) must keep their own dtype.
FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)

# Modules of the authors' Model that its forward pass never uses.
AUTHORS_UNUSED = re.compile(
    r"^(enc[12]_conv1|enc[12]_bn1|coat\.(tf2|tf4|dec_tf|decoder0|decoder00|patch_embed0|patch_embed00))\."
)

# (authors' pattern, our replacement), applied in order. Stage-level cpe{i}/crpe{i} and the
# decoder's crpe are aliases of the tensors inside the blocks, so they map onto block 0.
AUTHORS_KEY_MAP = [
    (r"^coat\.enc1_serial\.", "encoder_goal."),
    (r"^coat\.enc2_serial\.", "encoder_current."),
    (r"^(encoder_\w+)\.cls_token(\d)$", lambda m: f"{m[1]}.stages.{int(m[2]) - 1}.cls_token"),
    (r"^(encoder_\w+)\.patch_embed(\d)\.", lambda m: f"{m[1]}.stages.{int(m[2]) - 1}.patch_embed."),
    (r"^(encoder_\w+)\.cpe(\d)\.", lambda m: f"{m[1]}.stages.{int(m[2]) - 1}.blocks.0.cpe."),
    (r"^(encoder_\w+)\.crpe(\d)\.", lambda m: f"{m[1]}.stages.{int(m[2]) - 1}.blocks.0.factoratt_crpe.crpe."),
    (r"^(encoder_\w+)\.serial_blocks(\d)\.", lambda m: f"{m[1]}.stages.{int(m[2]) - 1}.blocks."),
    (r"^coat\.patch_embed(\d)\.", r"decoder.stage\1.patch_embed."),
    (r"^coat\.decoder(\d)\.crpe\.", r"decoder.stage\1.block.factoratt_crpe.crpe."),
    (r"^coat\.decoder(\d)\.", r"decoder.stage\1.block."),
    (r"^coat\.down(\d)_1\.", r"fusion.down\1.mix."),
    (r"^coat\.down(\d)_2\.", r"fusion.down\1.down."),
    (r"^coat\.down4\.", "fusion.bottleneck."),
    (r"^coat\.tf3\.", "fusion.cross_attention."),
    (r"^dec_bn1\.", "head.norm."),
    (r"^classifier\.", "head.classifier."),
    (r"\.factoratt_crpe\.", ".attn."),
    (r"\.ffn\.", ".mlp."),
]


def authors_schema() -> list[dict]:
    """The authors' checkpoint keys, shapes, dtypes and aliases (from their released model)."""
    text = resources.files("rtd_edge").joinpath("reference", "authors_state_dict_keys.json").read_text()
    return json.loads(text)


def map_authors_key(key: str) -> str | None:
    """Our parameter name for one of the authors' keys; None for modules their forward ignores."""
    if AUTHORS_UNUSED.match(key):
        return None
    for pattern, repl in AUTHORS_KEY_MAP:
        key = re.sub(pattern, repl, key)
    return key


def is_authors_state_dict(obj: Any) -> bool:
    return isinstance(obj, dict) and obj.get("format") != FORMAT and is_tensor_mapping(obj)


def is_tensor_mapping(obj: Any) -> bool:
    return isinstance(obj, dict) and all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items())


def check_dtype(source: str, key: str, value: torch.Tensor, wanted: torch.dtype, model: str) -> None:
    """A weight in any floating dtype where ``model`` holds floats; otherwise exactly ``wanted``."""
    if wanted.is_floating_point:
        if value.dtype not in FLOAT_DTYPES:
            raise InputError(f"{source}: key {key!r} holds {value.dtype}, {model} needs floating-point weights")
    elif value.dtype != wanted:
        raise InputError(f"{source}: key {key!r} holds {value.dtype}, {model} needs {wanted}")


def strip_data_parallel_prefix(state: dict[str, torch.Tensor], source: str) -> dict[str, torch.Tensor]:
    """Keys without DataParallel's ``module.``; a key present with and without it is refused, since
    which of the two tensors would be loaded depends only on their order in the file."""
    stripped: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        name = key.removeprefix("module.")
        if name in stripped:
            raise InputError(f"{source}: holds both {name!r} and {'module.' + name!r}; cannot tell which to load")
        stripped[name] = value
    return stripped


def convert_authors_state_dict(state: dict[str, torch.Tensor], source: str) -> tuple[dict, list[str]]:
    """Check an authors'-format state_dict against their schema and map it onto our names.

    Returns our state_dict and the authors' keys that the forward pass does not use.
    """
    state = strip_data_parallel_prefix(state, source)
    schema = {e["key"]: e for e in authors_schema()}
    for key in schema:
        if key not in state:
            raise InputError(f"{source}: missing key {key!r} for the authors' model")
    for key, value in state.items():
        if key not in schema:
            raise InputError(f"{source}: unexpected key {key!r} for the authors' model")
        if list(value.shape) != schema[key]["shape"]:
            raise InputError(
                f"{source}: key {key!r} has shape {list(value.shape)}, the authors' model needs {schema[key]['shape']}"
            )
        check_dtype(source, key, value, getattr(torch, schema[key]["dtype"]), "the authors' model")
        # An alias must hold the tensor it names; otherwise which one we read would matter.
        alias_of = schema[key].get("alias_of")
        if alias_of is not None and not torch.equal(value, state[alias_of]):
            raise InputError(f"{source}: aliased key {key!r} differs from {alias_of!r}, the tensor it aliases")
    ours: dict[str, torch.Tensor] = {}
    unused = []
    for key, value in state.items():
        name = map_authors_key(key)
        if name is None:
            unused.append(key)
        else:
            ours[name] = value
    return ours, unused


def read_checkpoint(path: str | os.PathLike) -> Any:
    """torch.load with weights_only=True, with one-line errors for every way a file can be bad."""
    path = check_model_file(path, "checkpoint file")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: empty file, not a checkpoint")
    kind = model_kind(path)
    if kind is None:   # before torch reads it: its unpickler calls any junk "pickled objects beyond tensors"
        raise InputError(f"{path}: is not {CHECKPOINT} (neither torch.save's archive, its legacy pickle, nor "
                         f"a bundled model's weight map)")
    if kind != CHECKPOINT:
        raise InputError(f"{path}: is {kind}, not {CHECKPOINT}")
    if is_weight_map(path):
        from rtd_edge.network.weight_map import read_weight_map

        return {"format": FORMAT, **read_weight_map(path)}
    check_archive_crcs(path)
    try:
        with warnings.catch_warnings():   # torch's warning about a pickle protocol: the line below says it
            warnings.simplefilter("ignore", UserWarning)
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        protocol = _legacy_protocol(path)
        if protocol is not None and protocol > 2:   # torch.save's legacy format is protocol 2
            raise InputError(f"{path}: refused: a pickle of protocol {protocol}, which torch's weights-only loader "
                             f"cannot check (it could run code when loaded); re-save the weights with torch.save") from None
        if "Weights only load failed" in str(err):
            raise InputError(
                f"{path}: refused: the file holds pickled objects beyond tensors (it could run code when loaded)"
            ) from None
        raise InputError(f"{path}: not a PyTorch checkpoint ({first_line(err)})") from None
    except Exception as err:  # torch.load fails on junk bytes in many ways (IndexError, EOFError, ...)
        raise InputError(f"{path}: not a PyTorch checkpoint ({first_line(err)})") from None


# torch.save stores its records uncompressed, and weights hardly compress: an archive whose records
# inflate to more than this many times its own size is a zip bomb (a 262 KB file held a 256 MiB tensor).
MAX_INFLATION = 4


def _legacy_protocol(path: Path) -> int | None:
    """The pickle protocol of a file in torch.save's legacy format (a bare pickle), None for an archive."""
    with open(path, "rb") as f:
        head = f.read(2)
    return head[1] if len(head) == 2 and head[:1] == b"\x80" else None


def check_archive_crcs(path: Path) -> None:
    """torch.save's zip format stores a CRC-32 with every record, and torch.load does not check them:
    a flipped byte in the weights loads silently. Check them here (the legacy pickle format has none),
    after the records' declared sizes, so that nothing is inflated beyond MAX_INFLATION times the file."""
    try:
        with zipfile.ZipFile(path) as archive:
            inflated, size = sum(record.file_size for record in archive.infolist()), path.stat().st_size
            if inflated > MAX_INFLATION * size + (1 << 20):
                raise InputError(f"{path}: refused: its records inflate to {inflated / 2 ** 20:.0f} MiB from a "
                                 f"{size / 2 ** 10:.0f} KiB file (torch.save stores them uncompressed)")
            damaged = archive.testzip()
    except zipfile.BadZipFile:
        return   # not a zip (the legacy format) or not one at all: torch.load says which
    except OSError as err:
        raise InputError(f"{path}: cannot read ({err.strerror or err})") from None
    if damaged is not None:
        raise InputError(f"{path}: damaged checkpoint: record {damaged.split('/', 1)[-1]} fails its CRC-32 check; "
                         "restore or re-save it")


class LoadedCheckpoint:
    """What a checkpoint file holds, in our terms."""

    def __init__(self, config: RTDConfig, state_dict: dict, meta: dict, unused_keys: list[str], fmt: str):
        self.config = config
        self.state_dict = state_dict
        self.meta = meta
        self.unused_keys = unused_keys
        self.format = fmt


def check_our_container(obj: dict, source: str) -> None:
    """Our format's entries have the types the rest of the code relies on."""
    for name in ("config", "state_dict"):
        if name not in obj:
            raise InputError(f"{source}: malformed rtd-edge checkpoint (no {name!r})")
    for name in ("config", "meta"):
        if not isinstance(obj.get(name, {}), dict):
            raise InputError(f"{source}: malformed rtd-edge checkpoint ({name!r} is a "
                             f"{type(obj[name]).__name__}, expected a mapping)")
    if not is_tensor_mapping(obj["state_dict"]):
        raise InputError(f"{source}: malformed rtd-edge checkpoint ('state_dict' is not a mapping of names "
                         f"to tensors)")


def parse_checkpoint(obj: Any, source: str) -> LoadedCheckpoint:
    if isinstance(obj, dict) and obj.get("format") == FORMAT:
        check_our_container(obj, source)
        try:
            config = RTDConfig.from_dict(obj["config"])
        except (TypeError, ValueError) as err:
            raise InputError(f"{source}: malformed rtd-edge checkpoint ({first_line(err)})") from None
        return LoadedCheckpoint(config, dict(obj["state_dict"]), dict(obj.get("meta", {})), [], "rtd-edge")
    if is_authors_state_dict(obj) and obj:
        state, unused = convert_authors_state_dict(obj, source)
        return LoadedCheckpoint(RTDConfig(), state, {}, unused, "authors")
    raise InputError(f"{source}: neither an rtd-edge checkpoint nor an authors' state_dict")


def network_of(ckpt: LoadedCheckpoint, source: str) -> Network:
    try:
        model = build_network(ckpt.config)
    except (ArithmeticError, TypeError, ValueError) as err:   # the config came from the file
        raise InputError(f"{source}: bad network config ({first_line(err)})") from None
    expected = model.state_dict()
    for key, value in ckpt.state_dict.items():
        if key not in expected:
            raise InputError(f"{source}: unexpected key {key!r} for this network config")
        if value.shape != expected[key].shape:
            raise InputError(
                f"{source}: key {key!r} has shape {list(value.shape)}, the network needs {list(expected[key].shape)}"
            )
        check_dtype(source, key, value, expected[key].dtype, "the network")
    for key in expected:
        if key not in ckpt.state_dict:
            raise InputError(f"{source}: missing key {key!r}")
    # Weights may be shipped in float16; the network computes in float32.
    state = {k: v.float() if v.is_floating_point() else v for k, v in ckpt.state_dict.items()}
    model.load_state_dict(state, strict=True)
    return model.eval()


def load_checkpoint(path: str | os.PathLike) -> LoadedCheckpoint:
    return parse_checkpoint(read_checkpoint(path), str(path))


def load_model(path: str | os.PathLike) -> Network:
    """The network in eval mode from an authors' state_dict or an rtd-edge checkpoint."""
    return network_of(load_checkpoint(path), str(path))


def save_checkpoint(path: str | os.PathLike, model: Network, meta: dict | None = None,
                    half: bool = False, **extra: Any) -> None:
    """Write our format atomically: weights, config and metadata (plus any ``extra`` entries).

    ``half`` stores floating-point weights as float16 (for shipping); loading restores float32.
    """
    state = {k: (v.half() if half and v.is_floating_point() else v).detach().clone()
             for k, v in model.state_dict().items()}
    payload = {"format": FORMAT, "config": model.cfg.to_dict(), "state_dict": state,
               "meta": dict(meta or {}), **extra}
    save_torch_file(payload, path)


def save_torch_file(payload, path: str | os.PathLike) -> None:
    """torch.save into ``path``, atomically. Serialised in memory first, then written by Python: a full
    disk then raises OSError (named by atomic_path), not torch's "unexpected pos" from a short write."""
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buffer.getbuffer())
