"""A bundle's pair graph keeps no copy of the weights its goal-caching graphs hold.

The pair graph (NAME.onnx) computes the same network as NAME.goal.onnx and NAME.detect.onnx chained,
so each of its large weights is one of theirs: the same bytes, cast to float32, or quantized to int8
with the pair graph's own scale and zero point. The bundle (export/bundle.py) leaves those out of the
pair graph and records in one metadata entry (``SHARED_KEY``) where each lies and how it is made,
beside the content digests of the two graphs it takes them from. ``complete_model`` gives a backend
the graph's full bytes: the file's own, then one more GraphProto holding the made initializers
(protobuf merges a second occurrence of a message field into the first, so appending them is the same
as having stored them); the shape screen reads the file's reading and those. Every made tensor was
checked bit for bit against the one it replaces before the file was written (``derive`` is that
check's code too). Torch-free.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rtd_edge.model import contract
from rtd_edge.errors import InputError
from rtd_edge.model.digest import verify_model
from rtd_edge.model.protobuf import (ELEMENT_TYPES, GRAPH, GRAPH_INITIALIZER, TENSOR_DATA_TYPE, TENSOR_DIMS,
                                    TENSOR_NAME, TENSOR_RAW_DATA, Initializer, OnnxFile, external_tensor,
                                    length_delimited, read_onnx, varint)

SHARED_KEY = contract.PREFIX + "shared_weights"
# How a tensor is made from its source: the same bytes; cast to float32; quantized (DequantizeLinear's
# inverse: round(x / scale) + zero_point, saturated, with the pair graph's scale and zero point).
COPY, FLOAT32, QUANTIZE = "copy", "float32", "quantize"
# The element types a shared weight may have, as protobuf.ELEMENT_TYPES names them (index tables are int64 or bool).
KINDS = {"float": np.float32, "float16": np.float16, "int8": np.int8, "uint8": np.uint8, "int32": np.int32,
         "int64": np.int64, "bool": np.bool_}
_ONNX_TYPE = {name: code for code, name in ELEMENT_TYPES.items()}   # TensorProto.DataType
_SATURATION = {"int8": (-127, 127), "uint8": (0, 255)}   # the quantizer's symmetric int8 range


@dataclass(frozen=True)
class CompleteModel:
    """What a backend loads for an ONNX file (``source``), and what the shape screen reads of it: the file's one
    reading (None where it is no protobuf: the backend says what it is) and the weights made for it."""

    path: str
    file: OnnxFile | None
    made: bytes | None = None   # GraphProto fields: the initializers made from the goal-caching graphs, if any

    @property
    def source(self) -> str | bytes:
        """Its path where it holds all its weights, else its bytes with the made ones appended as one more GraphProto
        (a backend given its path would load it without them)."""
        return self.path if self.made is None else b"".join((self.file.view, length_delimited(GRAPH, self.made)))


def complete_model(path: str | os.PathLike, sources: tuple[Path, Path] | None = None) -> CompleteModel:
    """What a backend loads for the ONNX file ``path``: the file where it holds all its weights, else the file with
    the shared ones made from the goal-caching graphs beside it (``sources``: from these instead), once
    ``check_sources`` has passed."""
    try:
        file = read_onnx(path)
    except (OSError, ValueError):   # no ONNX file: the backend says what it is
        return CompleteModel(str(path), None)
    try:
        metadata = file.interface[0]
    except ValueError:   # the backend and the shape screen say what is wrong with it
        metadata = {}
    if SHARED_KEY not in metadata:
        return CompleteModel(str(path), file)
    sources = sources or contract.goal_cache_paths(path)
    entries = check_sources(path, metadata, sources)
    refuse_external_data(path, file)
    try:
        graphs = {role: read_onnx(sibling).initializers for role, sibling in zip(contract.GOAL_CACHE_ROLES, sources)}
        check_recipe_size(path, entries, graphs)
        made = b"".join(tensor_proto(derive(entry, graphs, file.initializers)) for entry in entries)
    except (ValueError, KeyError, TypeError, IndexError):
        raise InputError(f"{path}: its shared weights do not fit the graphs beside it; re-export the bundle") from None
    return CompleteModel(str(path), file, made)


def refuse_external_data(path: str | os.PathLike, model: OnnxFile) -> None:
    """InputError where ``model`` (``path``'s reading) stores a tensor as external data. A backend given a
    model's bytes finds no folder to resolve a location against but the working directory, and would read
    whatever file there the model names into its weights (and so into the outputs); rtd-edge's exports hold
    every weight themselves."""
    try:
        name = external_tensor(model)
    except ValueError:   # sealed, so not damaged: written so
        raise InputError(f"{path}: not an ONNX model (a malformed message inside it)") from None
    if name is not None:
        raise InputError(f"{path}: stores tensor {name!r} as external data, in a file it names; rtd-edge's models "
                         "hold all their weights, so it is refused: re-export it")


def check_sources(path: str | os.PathLike, metadata: dict[str, str], sources: tuple[Path, Path] | None = None) -> list:
    """The recipe entries of the pair graph ``path`` (whose metadata is ``metadata``; [] where it holds all its
    weights), once the file and the graphs it takes its weights from (its goal-caching graphs, or ``sources``)
    are checked against their content digests; InputError where those are missing or not the graphs it was
    made with."""
    if SHARED_KEY not in metadata:
        return []
    verify_model(path)   # before its recipe is read
    try:
        recipe = json.loads(metadata[SHARED_KEY])
        digests = {role: recipe[role] for role in contract.GOAL_CACHE_ROLES}
        entries = recipe["tensors"]
    except (ValueError, KeyError, TypeError):
        raise InputError(f"{path}: its {SHARED_KEY} entry is not one rtd-edge wrote; re-export the bundle") from None
    for role, sibling in zip(contract.GOAL_CACHE_ROLES, sources or contract.goal_cache_paths(path)):
        if not sibling.is_file():
            raise InputError(f"{path}: takes its weights from {sibling.name} beside it, which is missing; "
                             f"keep the bundle's files together")
        if verify_model(sibling) != digests[role]:
            raise InputError(f"{path}: takes its weights from {sibling}, which is not the graph it was made with; "
                             f"re-export the bundle")
    return entries


def check_recipe_size(path: str | os.PathLike, entries: list, graphs: dict[str, dict[str, Initializer]]) -> None:
    """Before any tensor is made: a recipe makes at most one tensor per initializer of the graphs it takes them
    from, in at most twice their bytes (float16 cast to float32), so a small pair graph cannot ask for copies
    of a weight without end. A bundle's recipe makes fewer (some weights are the pair graph's own)."""
    held = sum(map(len, graphs.values()))
    if len(entries) > held:
        raise InputError(f"{path}: its shared-weights recipe makes {len(entries)} tensors from the {held} its "
                         "goal-caching graphs hold; re-export the bundle")
    held_bytes = sum(len(tensor.raw) for graph in graphs.values() for tensor in graph.values())
    made_bytes = sum(_made_bytes(entry, graphs) for entry in entries)
    if made_bytes > 2 * held_bytes:
        raise InputError(f"{path}: its shared-weights recipe makes {made_bytes} bytes of tensors from the "
                         f"{held_bytes} its goal-caching graphs hold; re-export the bundle")


def _made_bytes(entry: list, graphs: dict[str, dict[str, Initializer]]) -> int:
    _, role, source_name, how, *args = entry
    source = graphs[role][source_name]
    if how == COPY:
        return len(source.raw)
    itemsize = 4 if how == FLOAT32 else np.dtype(KINDS[args[0]]).itemsize
    return int(np.prod(source.shape, dtype=np.int64)) * itemsize


def derive(entry: list, graphs: dict[str, dict[str, Initializer]], own: dict[str, Initializer]) -> Initializer:
    """The initializer one recipe entry makes: [name, source role, source name, how, *how's arguments]
    (QUANTIZE: the element type, the scale's and the zero point's names in the pair graph, the axis)."""
    name, role, source_name, how, *args = entry
    source = graphs[role][source_name]
    if how == COPY:
        return Initializer(name, source.dtype, source.shape, source.raw)
    values = array_of(source).astype(np.float32)
    if how == FLOAT32:
        return Initializer(name, "float", source.shape, values.tobytes())
    if how != QUANTIZE:
        raise ValueError(f"unknown derivation {how!r}")
    dtype, scale_name, zero_point_name, axis = args
    scale, zero_point = array_of(own[scale_name]), array_of(own[zero_point_name])
    per_axis = [1] * values.ndim
    if scale.ndim:
        per_axis[axis] = -1
    low, high = _SATURATION[dtype]
    quantized = np.round(values / scale.reshape(per_axis)) + zero_point.astype(np.float32).reshape(per_axis)
    return Initializer(name, dtype, source.shape, np.clip(quantized, low, high).astype(KINDS[dtype]).tobytes())


def array_of(tensor: Initializer) -> np.ndarray:
    return np.frombuffer(tensor.raw, dtype=KINDS[tensor.dtype]).reshape(tensor.shape)


def tensor_proto(tensor: Initializer) -> bytes:
    """GraphProto.initializer's entry for ``tensor``: a TensorProto with its dims, type, name and raw data."""
    dims = b"".join(varint(TENSOR_DIMS << 3) + varint(d) for d in tensor.shape)   # unpacked, as proto2 writes
    body = (dims + varint(TENSOR_DATA_TYPE << 3) + varint(_ONNX_TYPE[tensor.dtype])
            + length_delimited(TENSOR_NAME, tensor.name.encode()) + length_delimited(TENSOR_RAW_DATA, tensor.raw))
    return length_delimited(GRAPH_INITIALIZER, body)
