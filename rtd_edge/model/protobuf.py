"""ONNX files read (and a few fields written) at the protobuf level, without the onnx package or a session.

The runtime must describe a model (its contract, its interface, its weights) before, or instead of,
opening it, and it ships without onnx: these walk the file's fields, skipping what they do not need
unread. The field numbers are onnx.proto's.

Every reader of a file takes what it needs from its reading (``read_onnx``): the file mapped, its fields
walked once, and each message inside walked on first use, once, whoever reads it next (the kind sniff,
the content digest, the contract, the shared weights, the shape screen); within ``files_read_once``
(opening a model), each file is read once.
"""

from __future__ import annotations

import mmap
import os
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from functools import cached_property

from rtd_edge.files.inputs import content_key, open_regular_file

# ModelProto's field numbers (onnx.proto): ir_version and graph are in every model; and
# OperatorSetIdProto's, an opset_import entry's.
IR_VERSION, GRAPH, OPSET_IMPORT = 1, 7, 8
DOMAIN, VERSION = 1, 2
METADATA_PROPS, KEY, VALUE = 14, 1, 2          # ModelProto.metadata_props: StringStringEntryProto
TRAINING_INFO, FUNCTIONS = 20, 25              # ModelProto: TrainingInfoProto, FunctionProto
GRAPH_INPUT, GRAPH_OUTPUT = 11, 12             # GraphProto.input, .output: ValueInfoProto
NAME, TYPE, TENSOR_TYPE, ELEM_TYPE, SHAPE = 1, 2, 1, 1, 2   # ValueInfoProto -> TypeProto -> Tensor
DIM, DIM_VALUE, DIM_PARAM = 1, 1, 2            # TensorShapeProto.dim: Dimension
GRAPH_INITIALIZER = 5                          # GraphProto.initializer: TensorProto
TENSOR_DIMS, TENSOR_DATA_TYPE, TENSOR_NAME, TENSOR_RAW_DATA = 1, 2, 8, 9
TENSOR_EXTERNAL_DATA, TENSOR_DATA_LOCATION, EXTERNAL = 13, 14, 1   # TensorProto: data in a file it names
# TensorProto's typed value fields, packed, for tensors stored without raw_data (the values of each type in one)
TENSOR_FLOAT_DATA, TENSOR_INT32_DATA, TENSOR_INT64_DATA, TENSOR_DOUBLE_DATA = 4, 5, 7, 10
GRAPH_NODE, GRAPH_SPARSE_INITIALIZER = 1, 15   # GraphProto.node: NodeProto; .sparse_initializer: SparseTensorProto
SPARSE_VALUES, SPARSE_DIMS = 1, 3              # SparseTensorProto: its values (a TensorProto, named), its dense dims
NODE_INPUT, NODE_OUTPUT, NODE_NAME, NODE_OP_TYPE, NODE_ATTRIBUTE, NODE_DOMAIN = 1, 2, 3, 4, 5, 7   # NodeProto
# AttributeProto's fields (i, s, t, g: one int, string, tensor, graph), and its AttributeType's values
ATTR_NAME, ATTR_I, ATTR_S, ATTR_T, ATTR_G, ATTR_FLOATS, ATTR_INTS, ATTR_TYPE = 1, 3, 4, 5, 6, 7, 8, 20
INT_ATTR, STRING_ATTR, TENSOR_ATTR, GRAPH_ATTR, FLOATS_ATTR, INTS_ATTR = 2, 3, 4, 5, 6, 7
ELEMENT_TYPES = {1: "float", 2: "uint8", 3: "int8", 6: "int32", 7: "int64", 9: "bool", 10: "float16",
                 11: "double", 16: "bfloat16"}   # TensorProto.DataType, as onnxruntime names them
VARINT, FIXED64, LENGTH_DELIMITED, FIXED32 = 0, 1, 2, 5   # wire types

Fields = list[tuple[int, "int | memoryview", int]]   # view_fields': (field number, value, offset of its tag)


@dataclass(frozen=True)
class GraphArg:
    """A graph input or output as the ONNX file declares it (the fields of onnxruntime's NodeArg)."""

    name: str
    type: str                                  # "tensor(float)", ...
    shape: tuple[int | str | None, ...]        # a symbolic dimension by its name, an unnamed one None


@dataclass(frozen=True)
class Initializer:
    """One of a graph's weights as the file stores it: raw little-endian bytes of ``dtype``."""

    name: str
    dtype: str                                 # as ELEMENT_TYPES names it: "float16", "float", ...
    shape: tuple[int, ...]
    raw: bytes | memoryview                    # a view of the mapped file where it was read from one


# The files read within ``files_read_once`` (None outside it), by content_key, as digest.py keys what it verified.
_READ: ContextVar[dict[tuple[int, ...], OnnxFile] | None] = ContextVar("rtd_edge_read", default=None)


@contextmanager
def files_read_once():
    """Within it, each file is read once, whichever step reads it next: opening a model reads each of its files at
    several (its kind, its digest, its contract, the shared weights, the shape screen, the goal-caching graphs).
    Forgotten after it, so a model opened holds no mapping of its files, nor what was walked of them."""
    token = None if _READ.get() is not None else _READ.set({})
    try:
        yield
    finally:
        if token is not None:
            _READ.reset(token)


def read_onnx(path: str | os.PathLike) -> OnnxFile:
    """The reading of the file ``path`` (a model file: InputError where it is no regular file), its top-level fields
    walked; ValueError where its bytes are not protobuf. What its readers take of it is walked on first use."""
    read = _READ.get()
    with open_regular_file(path, "model file") as f:
        stat = os.fstat(f.fileno())
        key = content_key(stat)
        if read is not None and key in read:
            return read[key]
        # mapped, not read: of a weight only the pages a reader reads are read from the disk (an empty file maps none)
        view = memoryview(mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if stat.st_size else b"")
    model = OnnxFile(key, view)
    if read is not None:
        read[key] = model
    return model


class OnnxFile:
    """An ONNX file's bytes (``view``) and what its readers take of them, each walked once."""

    def __init__(self, key: tuple[int, ...], view: memoryview):
        self.key, self.view = key, view
        self.fields = view_fields(view)   # ModelProto's

    @property
    def is_onnx(self) -> bool:
        """Whether its fields, ending exactly at its end (as read_onnx checked), hold ir_version and a graph."""
        return {IR_VERSION, GRAPH} <= {number for number, _, _ in self.fields}

    @cached_property
    def metadata_entries(self) -> list[tuple]:
        """(key, value, start, end) of each metadata_props entry: its key and value as stored, its field's span."""
        return metadata_entries(self.fields, len(self.view))

    @cached_property
    def metadata(self) -> dict[str, str]:
        """metadata_props; ValueError where a key or a value is no UTF-8 string."""
        return {_string(key): _string(value) for key, value, _, _ in self.metadata_entries}

    @property
    def opsets(self) -> dict[str, int]:
        """The operator sets it imports, domain ("" for the default one) -> version."""
        entries = [message_fields(length_delimited_value(v)) for n, v, _ in self.fields if n == OPSET_IMPORT]
        return {str(length_delimited_value(e.get(DOMAIN)), "utf-8", "replace"): e.get(VERSION, 0) for e in entries}

    @cached_property
    def graph(self) -> GraphFields:
        return GraphFields([value for number, value, _ in self.fields if number == GRAPH])

    @property
    def interface(self) -> tuple[dict[str, str], list[GraphArg], list[GraphArg]]:
        """(metadata_props, graph inputs, graph outputs): its contract and what it is checked against, without a
        session (its nodes and weights unread). ValueError where the bytes are not an ONNX model's."""
        return self.metadata, self.graph.inputs, self.graph.outputs

    @cached_property
    def initializers(self) -> dict[str, Initializer]:
        """Its graph's weights by name, stored as raw_data (as rtd-edge's exports store them); ValueError for one
        stored any other way."""
        found = {}
        for number, fields in self.graph.constants:
            if number == GRAPH_INITIALIZER:
                tensor = initializer(fields)
                found[tensor.name] = tensor
        return found


class GraphFields:
    """A GraphProto's fields, of each occurrence of it in turn (protobuf merges them into one): its inputs and
    outputs, and its nodes and weights, whose own fields are walked on first use, once, for every reader."""

    def __init__(self, views: list):
        self.inputs: list[GraphArg] = []
        self.outputs: list[GraphArg] = []
        self._nodes, self._constants = [], []
        for view in views:
            for number, value, _ in view_fields(length_delimited_value(view)):
                if number == GRAPH_NODE:
                    self._nodes.append(value)
                elif number in (GRAPH_INITIALIZER, GRAPH_SPARSE_INITIALIZER):
                    self._constants.append((number, value))
                elif number in (GRAPH_INPUT, GRAPH_OUTPUT):
                    (self.inputs if number == GRAPH_INPUT else self.outputs).append(graph_arg(value))

    @cached_property
    def nodes(self) -> list[tuple[Fields, list[Fields]]]:
        """Each node's fields (NodeProto's), and each of its attributes' (AttributeProto's)."""
        nodes = []
        for view in self._nodes:
            fields = view_fields(length_delimited_value(view))
            attributes = [view_fields(length_delimited_value(v)) for n, v, _ in fields if n == NODE_ATTRIBUTE]
            nodes.append((fields, attributes))
        return nodes

    @cached_property
    def constants(self) -> list[tuple[int, Fields]]:
        """Each initializer's fields (a TensorProto's, or a SparseTensorProto's: by GraphProto's field number), in
        the order the graph holds them."""
        return [(number, view_fields(length_delimited_value(view))) for number, view in self._constants]


def graph_arg(payload) -> GraphArg:
    """A ValueInfoProto: name, and the element type and shape of a tensor type. ValueError where a field has
    another wire type than onnx.proto's (a crafted file: every reader of it then refuses it in one line)."""
    embedded = length_delimited_value
    fields = message_fields(embedded(payload))
    tensor = message_fields(embedded(message_fields(embedded(fields.get(TYPE))).get(TENSOR_TYPE)))
    shape = []
    for field, dim, _ in view_fields(embedded(tensor.get(SHAPE))):
        if field == DIM:
            value = message_fields(embedded(dim))
            shape.append(varint_value(value[DIM_VALUE]) if DIM_VALUE in value else
                         str(embedded(value[DIM_PARAM]), "utf-8", "replace") if DIM_PARAM in value else None)
    element = ELEMENT_TYPES.get(tensor.get(ELEM_TYPE), "unknown")
    return GraphArg(str(embedded(fields.get(NAME)), "utf-8", "replace"), f"tensor({element})", tuple(shape))


def tensor_fields(fields: Fields) -> tuple[list[int], dict]:
    """A TensorProto's dims as stored (repeated varints, or packed; unsigned), and the last of each of its other
    fields (as protobuf merges them)."""
    dims, last = [], {}
    for number, value, _ in fields:
        if number == TENSOR_DIMS:
            dims.extend([value] if isinstance(value, int) else packed_varints(value))
        else:
            last[number] = value
    return dims, last


def initializer(fields: Fields) -> Initializer:
    """A TensorProto with raw_data; ValueError for one without."""
    dims, last = tensor_fields(fields)
    name = _string(last.get(TENSOR_NAME))
    if TENSOR_RAW_DATA not in last:
        raise ValueError(f"initializer {name!r} is not stored as raw_data")
    dtype = ELEMENT_TYPES.get(last.get(TENSOR_DATA_TYPE), "unknown")
    return Initializer(name, dtype, tuple(dims), length_delimited_value(last[TENSOR_RAW_DATA]))


# Where else a TensorProto may lie in a model (onnx.proto) than among its graph's initializers: message -> {field
# number: the message that field holds}. Nodes hold tensors in attributes (Constant), and graphs in attributes (If,
# Loop, Scan), which hold their own; so do a model's training_info and functions.
_TENSOR_HOLDERS = {
    "model": {TRAINING_INFO: "training", FUNCTIONS: "function"},   # its graph: read already, as the reading has it
    "training": {1: "graph", 2: "graph"},                        # initialization, algorithm
    "function": {7: "node"},
    "graph": {GRAPH_NODE: "node", GRAPH_INITIALIZER: "tensor", GRAPH_SPARSE_INITIALIZER: "sparse"},
    "node": {NODE_ATTRIBUTE: "attribute"},
    "attribute": {ATTR_T: "tensor", ATTR_G: "graph", 10: "tensor", 11: "graph", 22: "sparse", 23: "sparse"},
    "sparse": {SPARSE_VALUES: "tensor", 2: "tensor"},            # values, indices
}


def external_tensor(model: OnnxFile) -> str | None:
    """The name of a tensor that ``model`` stores as external data (an initializer, a Constant's value, one in a
    subgraph or a function), None where it holds them all. Its graph's nodes and weights as its reading has them,
    the messages they hold walked without recursion, so no nesting depth makes it fail; ValueError where one of
    them is not protobuf."""
    holds = _TENSOR_HOLDERS["model"]
    pending: list = [(holds[n], v) for n, v, _ in model.fields if n in holds and isinstance(v, memoryview)]
    pending += [("tensor" if n == GRAPH_INITIALIZER else "sparse", fields) for n, fields in model.graph.constants]
    pending += [("attribute", attribute) for _, attributes in model.graph.nodes for attribute in attributes]
    while pending:
        kind, fields = pending.pop()
        if isinstance(fields, memoryview):   # a message held by one walked before, walked now
            fields = view_fields(fields)
        if kind == "tensor":
            if any(n == TENSOR_EXTERNAL_DATA or (n == TENSOR_DATA_LOCATION and v == EXTERNAL) for n, v, _ in fields):
                return str(length_delimited_value(tensor_fields(fields)[1].get(TENSOR_NAME)), "utf-8", "replace")
            continue
        holds = _TENSOR_HOLDERS[kind]
        pending += [(holds[n], v) for n, v, _ in fields if n in holds and isinstance(v, memoryview)]
    return None


def metadata_entries(fields: Fields, size: int) -> list[tuple]:
    """(key, value, start, end) of each metadata_props entry (StringStringEntryProto) among a ModelProto's
    ``fields`` (of ``size`` bytes): its key and value as stored, and its field's span. ValueError where one is no
    message."""
    ends = [start for _, _, start in fields[1:]] + [size]
    found = []
    for (number, value, start), end in zip(fields, ends):
        if number == METADATA_PROPS:
            entry = message_fields(length_delimited_value(value))
            found.append((entry.get(KEY), entry.get(VALUE), start, end))
    return found


def _string(value) -> str:
    """A string field as stored (None: absent, ""); ValueError where it is no UTF-8 string."""
    return str(length_delimited_value(value), "utf-8")


def int64(value: int) -> int:
    """An int64 field's value: protobuf writes a negative one as its two's complement in 64 bits."""
    return value - (1 << 64) if value >= 1 << 63 else value


def packed_varints(payload) -> list[int]:
    values, at = [], 0
    try:
        while at < len(payload):
            value, at = _varint_at(payload, at)
            values.append(value)
    except IndexError:
        raise ValueError("truncated varint") from None
    return values


def message_fields(payload) -> dict[int, int | memoryview]:
    """The fields of one embedded message, the last of each number (as protobuf merges them)."""
    return {number: value for number, value, _ in view_fields(payload)}


def length_delimited_value(value: bytes | memoryview | None) -> bytes | memoryview:
    """A field that must be length-delimited (a message, bytes or a string), as a reader gave it; b"" where it is
    absent. ValueError where it was a number: a crafted file, which every reader then refuses in one line."""
    if value is None:
        return b""
    if not isinstance(value, (bytes, memoryview)):
        raise ValueError("a message or string field of another wire type")
    return value


def varint_value(value) -> int:
    """A field that must be a varint; ValueError where it was length-delimited or fixed."""
    if not isinstance(value, int):
        raise ValueError("a number field of another wire type")
    return value


def view_fields(view: memoryview) -> Fields:
    """(field number, value, offset of its tag) of each field of the protobuf message ``view``: varints as int, every
    other field as a memoryview of its payload (a fixed one's 4 or 8 bytes), sliced, not copied. Over a mapped file,
    so a weight's bytes are read from the disk only where a caller reads them. ValueError where the bytes are not
    protobuf."""
    fields, at, end = [], 0, len(view)
    try:
        while at < end:
            start = at
            tag, at = _varint_at(view, at)
            number, wire_type = tag >> 3, tag & 7
            if number == 0:
                raise ValueError("field number 0")
            if wire_type == VARINT:
                value, at = _varint_at(view, at)
            else:
                if wire_type == LENGTH_DELIMITED:
                    length, at = _varint_at(view, at)
                elif wire_type in (FIXED64, FIXED32):
                    length = 8 if wire_type == FIXED64 else 4
                else:
                    raise ValueError(f"wire type {wire_type}")
                if at + length > end:
                    raise ValueError("field runs past the end")
                value, at = view[at:at + length], at + length
            fields.append((number, value, start))
    except IndexError:
        raise ValueError("truncated varint") from None
    return fields


def _varint_at(view: memoryview, at: int) -> tuple[int, int]:
    """(the varint at offset ``at`` of ``view``, the offset after it); IndexError where it runs past the end."""
    byte = view[at]
    if byte < 0x80:   # most are: field tags, lengths, small numbers
        return byte, at + 1
    value = 0
    for shift in range(0, 64, 7):
        byte = view[at]
        at += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, at
    raise ValueError("varint longer than 64 bits")


def length_delimited(field: int, payload: bytes) -> bytes:
    """One length-delimited protobuf field (an embedded message, string or bytes), encoded."""
    return varint(field << 3 | LENGTH_DELIMITED) + varint(len(payload)) + payload


def varint(value: int) -> bytes:
    out = bytearray()
    while True:
        low, value = value & 0x7F, value >> 7
        out.append(low | (0x80 if value else 0))
        if not value:
            return bytes(out)
