"""The shape of every tensor an ONNX graph computes, known from its inputs' fixed shapes before any backend opens it.

A backend allocates what a graph computes, whatever its outputs declare: ONNX Runtime runs a graph as it computes
it (a 1.2 KB model whose ConstantOfShape makes [1, 2, 12000, 12000] logits allocates 3.7 GB in ``run``) and, while
it opens one, folds each node of constant inputs into a new weight of up to 1 GiB; OpenVINO folds them as it
compiles one.
``check_shapes`` gives each node's outputs their shapes by a rule of its op, from the graph inputs' declared shapes
and the weights' dims, and refuses the model in one line naming the node where a tensor would have more than
MAX_ELEMENTS elements, where an input that sets a shape (Reshape's shape, Pad's pads, Resize's scales, ...) is no
constant of the graph (its values, and so the shape, known only once it runs), where an op has no rule here (those
whose outputs' shapes depend on their inputs' values among them: NonZero, If, ...), or where a graph output's
computed shape is not the one it declares. Both backends call it before they open a graph (OpenVINO once it has
read it, so that its own reasons for refusing a file stay its own).

Read from the file's one reading (rtd_edge/model/protobuf.py), as complete_model hands it over with the weights it
makes: a weight's dims, never its bytes; the values of small constants only. Torch- and onnx-free.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

import numpy as np

from rtd_edge.errors import InputError
from rtd_edge.model.contract import shown_shape
from rtd_edge.model.protobuf import (
    ATTR_FLOATS, ATTR_G, ATTR_I, ATTR_INTS, ATTR_NAME, ATTR_S, ATTR_T, ATTR_TYPE, EXTERNAL, FLOATS_ATTR, GRAPH_ATTR,
    GRAPH_INITIALIZER, INT_ATTR, INTS_ATTR, NODE_DOMAIN, NODE_INPUT, NODE_NAME, NODE_OP_TYPE, NODE_OUTPUT, SPARSE_DIMS,
    SPARSE_VALUES, STRING_ATTR, TENSOR_ATTR, TENSOR_DATA_LOCATION, TENSOR_DATA_TYPE, TENSOR_DOUBLE_DATA,
    TENSOR_FLOAT_DATA, TENSOR_INT32_DATA, TENSOR_INT64_DATA, TENSOR_NAME, TENSOR_RAW_DATA, Fields, GraphArg,
    GraphFields, int64, length_delimited_value, packed_varints, tensor_fields, varint_value, view_fields)
from rtd_edge.model.shared_weights import CompleteModel

# The most elements one tensor of a model may have: 32 times the most the bundled paper model computes in one
# ([1, 4097, 512], 2,097,664), and twice what the same network computes at the largest input the contract allows
# (1024 x 1024 pixels, 16 times as many: 33.6 million). 256 MiB of float32.
MAX_ELEMENTS = 2 ** 26
# The most elements a graph's tensors may hold at once, its nodes run in the order it stores them (ONNX's
# topological one, which onnxruntime's sequential executor follows), each tensor kept from the node that makes it to
# the last that takes it: many tensors each under MAX_ELEMENTS add up. 8 times the bundled paper pair graph's
# 32.5 million at 256 x 256 (its int8 weights' float copies among them), and above what the same network would hold
# at 1024 x 1024 (an estimate, its activations 16 times as large: about 145 million). 1 GiB of float32.
MAX_LIVE_ELEMENTS = 2 ** 28
# The constants whose values are read: a shape, axes, pads or scales input holds one or two numbers a dimension.
MAX_VALUE_ELEMENTS = 64
# The element types such an input may have (TensorProto.DataType), and the typed field holding them without raw_data.
_VALUE_TYPES = {1: (np.float32, TENSOR_FLOAT_DATA), 6: (np.int32, TENSOR_INT32_DATA),
                7: (np.int64, TENSOR_INT64_DATA), 11: (np.float64, TENSOR_DOUBLE_DATA)}
_DATA_FIELDS = (TENSOR_FLOAT_DATA, TENSOR_INT32_DATA, TENSOR_INT64_DATA, TENSOR_RAW_DATA, TENSOR_DOUBLE_DATA)


class _Refusal(Exception):
    """What is wrong with a graph, as its one line says it after the model's name."""


@dataclass(frozen=True)
class Tensor:
    shape: tuple[int, ...]
    value: np.ndarray | None = None   # a constant's values (or a Cast or an Identity of one), where read


@dataclass
class Node:
    op: str                  # op_type, with its domain where that is not the default one
    name: str
    inputs: list[str]        # "" for an optional input left out
    outputs: list[str]
    attributes: dict = field(default_factory=dict)   # name -> int, list of ints, str, Tensor or Graph

    def __str__(self) -> str:
        """The node as a refusal names it: by its name, else by what it makes."""
        if self.name:
            return f"node {self.name!r} ({self.op})"
        return f"the {self.op} node that outputs {self.outputs[0]!r}" if self.outputs else f"an unnamed {self.op} node"


@dataclass
class Graph:
    nodes: list[Node] = field(default_factory=list)
    constants: dict[str, Tensor] = field(default_factory=dict)   # its initializers, dense and sparse
    inputs: list[GraphArg] = field(default_factory=list)
    outputs: list[GraphArg] = field(default_factory=list)


def check_shapes(model: CompleteModel, name: str) -> dict[str, tuple[int, ...]]:
    """The shapes the graph outputs of ``model`` (what a backend loads: complete_model's) compute, once every tensor
    it computes is known and at most MAX_ELEMENTS; InputError naming ``name`` otherwise."""
    if model.file is None:
        raise InputError(f"{name}: not an ONNX model (its bytes do not parse as one)")
    key = model.file.key   # the weights made for it are fixed by its bytes, which name their sources' digests
    if key in _PASSED:
        return dict(_PASSED[key])
    try:
        graph = _read_graph(model)
    except ValueError:
        raise InputError(f"{name}: not an ONNX model (its bytes do not parse as one)") from None
    except RecursionError:
        raise InputError(f"{name}: its graphs nest too deeply to be checked") from None
    try:
        shapes = _output_shapes(graph)
    except _Refusal as refusal:
        raise InputError(f"{name}: {refusal}") from None
    if len(_PASSED) >= _PASSED_MAX:
        _PASSED.clear()
    _PASSED[key] = shapes
    return dict(shapes)


# Graphs that passed in this process, by their file's content_key, as digest.py keys what it verified. A process opens
# one model several times (--backend auto measures three configurations; each graph of a bundle is opened by each),
# and the walk takes tens of milliseconds a graph. Bounded: a long-running process forgets.
_PASSED: dict[object, dict[str, tuple[int, ...]]] = {}
_PASSED_MAX = 64


def _output_shapes(graph: Graph) -> dict[str, tuple[int, ...]]:
    known = dict(graph.constants)
    for arg in graph.inputs:
        if arg.name in known:   # an initializer the caller may override: its own dims
            continue
        if not all(isinstance(d, int) for d in arg.shape):
            raise _Refusal(f"input {arg.name!r} has shape {shown_shape(arg.shape)}: a model's inputs must have fixed "
                           "shapes, every dimension fixed")
        known[arg.name] = Tensor(arg.shape)
        _check_size(arg.shape, f"input {arg.name!r} has")
    known = _walk(graph, known)
    _check_live(graph, known)
    computed = {}
    for arg in graph.outputs:
        if arg.name not in known:
            raise _Refusal(f"output {arg.name!r} is made by no node")
        shape, declared = known[arg.name].shape, arg.shape
        if declared and (len(declared) != len(shape) or any(isinstance(d, int) and d != s
                                                            for d, s in zip(declared, shape))):
            raise _Refusal(f"output {arg.name!r} has shape {shown_shape(shape)} as its graph computes it, "
                           f"not the {shown_shape(declared)} it declares")
        computed[arg.name] = shape
    return computed


def _walk(graph: Graph, known) -> dict[str, Tensor]:
    """``known`` (name -> Tensor: the graph's inputs, weights and what an outer graph makes) with every tensor its
    nodes make, in the order the graph stores them (ONNX's topological one); each graph's weights are checked
    where it is walked (a Loop's body's too)."""
    for name, tensor in graph.constants.items():
        _check_size(tensor.shape, f"weight {name!r} has")
    for node in graph.nodes:
        inputs = [_tensor(known, name, node) if name else None for name in node.inputs]
        if node.op == "Loop":   # the one rule that reads the tensors its body takes from this graph
            outputs = _loop(node, inputs, known)
        elif node.op in VALUE_DEPENDENT:
            raise _Refusal(f"{node}: its outputs' shapes depend on the values it is given, known only once it runs; "
                           "a model's tensors must have fixed shapes")
        elif node.op in RULES:
            outputs = RULES[node.op](node, inputs)
        else:
            raise _Refusal(f"{node}: no rule here gives its op's output shapes, so what it allocates cannot be "
                           "bounded before it runs")
        if len(node.outputs) > len(outputs):
            raise _Refusal(f"{node}: has {len(node.outputs)} outputs, its op makes {len(outputs)}")
        for name, tensor in zip(node.outputs, outputs):
            if name:
                _check_size(tensor.shape, f"{node} makes a tensor of")
                known[name] = tensor
    return known


def _check_live(graph: Graph, known: dict[str, Tensor]) -> None:
    """At most MAX_LIVE_ELEMENTS in the tensors the graph's inputs and nodes make that are alive at once."""
    last_use = {name: i for i, node in enumerate(graph.nodes) for name in node.inputs if name}
    last_use.update((arg.name, len(graph.nodes)) for arg in graph.outputs)
    alive = {arg.name for arg in graph.inputs if arg.name not in graph.constants}
    live = sum(math.prod(known[name].shape) for name in alive)
    for i, node in enumerate(graph.nodes):
        made = [name for name in node.outputs if name and name not in alive and name not in graph.constants]
        alive.update(made)
        live += sum(math.prod(known[name].shape) for name in made)
        if live > MAX_LIVE_ELEMENTS:
            raise _Refusal(f"{node}: with it the graph holds {live:,} elements at once, more than the "
                           f"{MAX_LIVE_ELEMENTS:,} a model may")
        done = [name for name in alive if last_use.get(name, -1) <= i]
        alive.difference_update(done)
        live -= sum(math.prod(known[name].shape) for name in done)


def _tensor(known, name: str, node: Node) -> Tensor:
    if name not in known:
        raise _Refusal(f"{node}: takes {name!r}, which nothing before it makes")
    return known[name]


def _check_size(shape: tuple[int, ...], what: str) -> None:
    """``what`` starts the line ("node 'x' (Tile) makes a tensor of"); it goes on with the shape. No dimension may
    be larger either, so that an empty tensor's cannot grow past any size through the rules."""
    elements = math.prod(shape)
    if elements > MAX_ELEMENTS:
        raise _Refusal(f"{what} shape {shown_shape(shape)} ({elements:,} elements), more than the {MAX_ELEMENTS:,} "
                       "a model may compute")
    if max(shape, default=0) > MAX_ELEMENTS:
        raise _Refusal(f"{what} shape {shown_shape(shape)}, a dimension larger than the {MAX_ELEMENTS:,} elements "
                       "a model may compute")


# --- reading: the graph's nodes, inputs, outputs and the weights' dims ---------------------------------------------

def _read_graph(model: CompleteModel) -> Graph:
    """The main graph of what a backend loads: the file's, as its reading has it, merged with the weights
    complete_model makes (as protobuf merges the GraphProto it appends). ValueError where the bytes are not
    protobuf."""
    made = [] if model.made is None else [GraphFields([memoryview(model.made)])]
    return _graph([model.file.graph, *made])


def _graph(parts: list[GraphFields]) -> Graph:
    graph = Graph()
    for part in parts:
        graph.nodes += [_node(*node) for node in part.nodes]
        for number, fields in part.constants:   # a sparse one made dense by a backend: its dims are what it allocates
            graph.constants.update([_tensor_proto(fields) if number == GRAPH_INITIALIZER else _sparse_tensor(fields)])
        graph.inputs += part.inputs
        graph.outputs += part.outputs
    return graph


def _text(value) -> str:
    return str(length_delimited_value(value), "utf-8", "replace")


def _node(fields: Fields, attributes: list[Fields]) -> Node:
    node, domain = Node("", "", [], []), ""
    for number, value, _ in fields:
        if number == NODE_INPUT:
            node.inputs.append(_text(value))
        elif number == NODE_OUTPUT:
            node.outputs.append(_text(value))
        elif number == NODE_OP_TYPE:
            node.op = _text(value)
        elif number == NODE_NAME:
            node.name = _text(value)
        elif number == NODE_DOMAIN:
            domain = _text(value)
    node.attributes.update(map(_attribute, attributes))
    if domain not in ("", "ai.onnx"):
        node.op = f"{domain}.{node.op}"
    return node


def _attribute(attribute: Fields) -> tuple[str, object]:
    """(name, value) of an AttributeProto: an int, ints, a string, a Tensor or a Graph; floats as their count
    (no rule needs their values); None for the other kinds."""
    ints, fields, floats = [], {}, 0
    for number, value, _ in attribute:
        if number == ATTR_INTS:   # repeated varints, or packed
            ints.extend(_int64s(value))
        elif number == ATTR_FLOATS:   # repeated fixed32, or packed
            floats += len(length_delimited_value(value)) // 4
        else:
            fields[number] = value
    kind = fields.get(ATTR_TYPE)
    if kind == INT_ATTR:
        value = int64(varint_value(fields.get(ATTR_I, 0)))
    elif kind == STRING_ATTR:
        value = _text(fields.get(ATTR_S, memoryview(b"")))
    elif kind == TENSOR_ATTR and ATTR_T in fields:
        value = _tensor_proto(view_fields(length_delimited_value(fields[ATTR_T])))[1]
    elif kind == GRAPH_ATTR and ATTR_G in fields:
        value = _graph([GraphFields([fields[ATTR_G]])])
    else:
        value = ints if kind == INTS_ATTR else floats if kind == FLOATS_ATTR else None
    return _text(fields.get(ATTR_NAME, memoryview(b""))), value


def _int64s(value) -> list[int]:
    """A repeated int64 field's one varint, or its packed varints."""
    return [int64(v) for v in ([value] if isinstance(value, int) else packed_varints(value))]


def _tensor_proto(tensor: Fields) -> tuple[str, Tensor]:
    """(name, Tensor) of a TensorProto: its dims, and its values where it is small enough to set a shape."""
    stored, fields = tensor_fields(tensor)
    dims = [int64(d) for d in stored]
    if any(d < 0 for d in dims):
        raise ValueError("a negative dimension")
    data = {number: length_delimited_value(fields[number]) for number in _DATA_FIELDS if number in fields}
    stored_here = fields.get(TENSOR_DATA_LOCATION) != EXTERNAL
    values = _values(fields.get(TENSOR_DATA_TYPE), dims, data) if stored_here else None
    return _text(fields.get(TENSOR_NAME, memoryview(b""))), Tensor(tuple(dims), values)


def _values(data_type: int | None, dims: list[int], data: dict[int, memoryview]) -> np.ndarray | None:
    """A tensor's values, read only where it has at most MAX_VALUE_ELEMENTS of a type a shape or scales input may
    have, in raw_data or the field of its type (float and double data little-endian, ints as packed varints)."""
    count = math.prod(dims)
    if data_type not in _VALUE_TYPES or count > MAX_VALUE_ELEMENTS:
        return None
    dtype, typed = _VALUE_TYPES[data_type]
    little = np.dtype(dtype).newbyteorder("<")
    raw = data.get(TENSOR_RAW_DATA)
    if raw is None and typed in (TENSOR_INT32_DATA, TENSOR_INT64_DATA):   # packed varints, of ten bytes at most
        packed = data.get(typed, memoryview(b""))
        if len(packed) > 10 * count:
            return None
        values = np.array([int64(v) for v in packed_varints(packed)], dtype)
    else:   # raw_data, float_data and double_data: little-endian
        payload = raw if raw is not None else data.get(typed, memoryview(b""))
        if len(payload) != count * little.itemsize:
            return None
        values = np.frombuffer(bytes(payload), little)
    return values.astype(dtype).reshape(dims) if values.size == count else None


def _sparse_tensor(sparse: Fields) -> tuple[str, Tensor]:
    dims, name = [], ""
    for number, value, _ in sparse:
        if number == SPARSE_DIMS:
            dims.extend(_int64s(value))
        elif number == SPARSE_VALUES:
            name = _tensor_proto(view_fields(length_delimited_value(value)))[0]
    if any(d < 0 for d in dims):
        raise ValueError("a negative dimension")
    return name, Tensor(tuple(dims))


# --- the rules: a node's inputs' Tensors -> its outputs' -------------------------------------------------------------

def _needs(node: Node, inputs: list[Tensor | None], count: int) -> list[Tensor]:
    """The first ``count`` inputs, which the op requires."""
    if len(inputs) < count or None in inputs[:count]:
        raise _Refusal(f"{node}: lacks one of the {count} inputs its op requires")
    return inputs[:count]


def _ints(node: Node, name: str, default=None):
    if name not in node.attributes:
        return default
    if not isinstance(node.attributes[name], list):
        raise _Refusal(f"{node}: its attribute {name!r} is no list of integers")
    return node.attributes[name]


def _int(node: Node, name: str, default: int) -> int:
    if name not in node.attributes:
        return default
    if not isinstance(node.attributes[name], int):
        raise _Refusal(f"{node}: its attribute {name!r} is no integer")
    return node.attributes[name]


def _constant(node: Node, inputs: list[Tensor | None], index: int, role: str) -> np.ndarray | None:
    """The values of input ``index`` (None where it is left out), which set the shape of what ``node`` makes: they
    must be a constant of the graph, known before it runs."""
    if index >= len(inputs) or inputs[index] is None:
        return None
    if inputs[index].value is None:
        raise _Refusal(f"{node}: its {role} input {node.inputs[index]!r} is computed when the graph runs, not a "
                       "constant the model file holds; a model's tensors must have fixed shapes")
    return inputs[index].value


def _integers(node: Node, inputs: list[Tensor | None], index: int, role: str, attribute: str | None = None):
    """A list of ints from the attribute ``attribute`` (older opsets) or else the constant input ``index``."""
    if attribute is not None and attribute in node.attributes:
        return _ints(node, attribute)
    values = _constant(node, inputs, index, role)
    if values is None:
        return None
    if not np.issubdtype(values.dtype, np.integer):
        raise _Refusal(f"{node}: its {role} input {node.inputs[index]!r} holds no integers")
    return [int(v) for v in values.reshape(-1)]


def _axis(node: Node, axis: int, rank: int) -> int:
    if not -rank <= axis < rank:
        raise _Refusal(f"{node}: axis {axis} is outside its input's {rank} dimensions")
    return axis % rank


def _unfit(node: Node, inputs: list[Tensor | None]) -> _Refusal:
    shapes = ", ".join(shown_shape(t.shape) for t in inputs if t is not None)
    return _Refusal(f"{node}: its inputs' shapes ({shapes}) do not fit its op")


def _broadcast(node: Node, shapes: list[tuple[int, ...]], inputs: list[Tensor | None]) -> tuple[int, ...]:
    try:
        return tuple(int(d) for d in np.broadcast_shapes(*shapes))
    except ValueError:
        raise _unfit(node, inputs) from None


def _like_first(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    """Each output the shape of the first input (an elementwise op; Dropout's mask too)."""
    (x,) = _needs(node, inputs, 1)
    return [Tensor(x.shape)] * max(1, len(node.outputs))


def _elementwise(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    """Add, Where, Sum...: numpy's broadcasting, which ONNX's multidirectional one is."""
    present = _needs(node, inputs, len(inputs))
    return [Tensor(_broadcast(node, [t.shape for t in present], inputs))]


def _identity(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    return _needs(node, inputs, 1)


# TensorProto.DataType -> numpy, for Cast of a constant's values (of the types _VALUE_TYPES reads and the ints)
_CASTS = {1: np.float32, 2: np.uint8, 3: np.int8, 5: np.int16, 6: np.int32, 7: np.int64, 11: np.float64}


def _cast(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    (x,) = _needs(node, inputs, 1)
    to = _CASTS.get(_int(node, "to", 0))
    return [Tensor(x.shape, x.value.astype(to) if x.value is not None and to is not None else None)]


def _constant_node(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    """Its value: a tensor, an integer or integers (their values known), a float or floats (their count only)."""
    attributes = node.attributes
    if isinstance(attributes.get("value"), Tensor):
        return [attributes["value"]]
    if "value_int" in attributes:
        return [Tensor((), np.array(_int(node, "value_int", 0), np.int64))]
    if "value_ints" in attributes:
        ints = _ints(node, "value_ints")
        return [Tensor((len(ints),), np.array(ints, np.int64))]
    if "value_float" in attributes:
        return [Tensor(())]
    if "value_floats" in attributes:
        return [Tensor((_int(node, "value_floats", 0),))]
    raise _Refusal(f"{node}: holds no tensor, integer or float value")


def _constant_of_shape(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    _needs(node, inputs, 1)
    return [Tensor(_dims(node, _integers(node, inputs, 0, "shape")))]


def _dims(node: Node, dims: list[int]) -> tuple[int, ...]:
    if any(d < 0 for d in dims):
        raise _Refusal(f"{node}: makes a tensor of negative dimensions {dims}")
    return tuple(dims)


def _shape(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    (x,) = _needs(node, inputs, 1)
    end = _int(node, "end", 0) if "end" in node.attributes else None
    kept = range(len(x.shape))[slice(_int(node, "start", 0), end)]
    return [Tensor((len(kept),))]


def _reshape(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    x, _ = _needs(node, inputs, 2)
    shape = _integers(node, inputs, 1, "shape")
    keep_zeros = _int(node, "allowzero", 0)
    dims = [x.shape[i] if d == 0 and not keep_zeros and i < len(x.shape) else d for i, d in enumerate(shape)]
    total, rest = math.prod(x.shape), math.prod(d for d in dims if d != -1)
    if dims.count(-1) == 1 and rest and total % rest == 0:
        dims[dims.index(-1)] = total // rest
    if any(d < 0 for d in dims) or math.prod(dims) != total:
        raise _Refusal(f"{node}: cannot reshape its input of shape {shown_shape(x.shape)} to {shape}")
    return [Tensor(tuple(dims))]


def _flatten(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    (x,) = _needs(node, inputs, 1)
    axis = _int(node, "axis", 1)
    axis += len(x.shape) if axis < 0 else 0
    if not 0 <= axis <= len(x.shape):
        raise _Refusal(f"{node}: axis {_int(node, 'axis', 1)} is outside its input's {len(x.shape)} dimensions")
    return [Tensor((math.prod(x.shape[:axis]), math.prod(x.shape[axis:])))]


def _transpose(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    (x,) = _needs(node, inputs, 1)
    perm = _ints(node, "perm", list(reversed(range(len(x.shape)))))
    if sorted(perm) != list(range(len(x.shape))):
        raise _Refusal(f"{node}: perm {perm} is no order of its input's {len(x.shape)} dimensions")
    return [Tensor(tuple(x.shape[i] for i in perm))]


def _squeeze(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    (x,) = _needs(node, inputs, 1)
    axes = _integers(node, inputs, 1, "axes", "axes")
    dropped = {_axis(node, a, len(x.shape)) for a in axes} if axes is not None else \
        {i for i, d in enumerate(x.shape) if d == 1}
    if any(x.shape[i] != 1 for i in dropped):
        raise _Refusal(f"{node}: squeezes a dimension other than 1 of its input's shape {shown_shape(x.shape)}")
    return [Tensor(tuple(d for i, d in enumerate(x.shape) if i not in dropped))]


def _unsqueeze(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    (x,) = _needs(node, inputs, 1)
    axes = _integers(node, inputs, 1, "axes", "axes")
    if axes is None:
        raise _Refusal(f"{node}: has no axes")
    rank = len(x.shape) + len(axes)
    added = {_axis(node, a, rank) for a in axes}
    if len(added) != len(axes):
        raise _Refusal(f"{node}: names an axis twice in {axes}")
    rest = iter(x.shape)
    return [Tensor(tuple(1 if i in added else next(rest) for i in range(rank)))]


def _concat(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    parts = [t.shape for t in inputs if t is not None]
    if not parts:
        raise _Refusal(f"{node}: has no inputs")
    axis = _axis(node, _int(node, "axis", 0), len(parts[0]))
    if any(len(p) != len(parts[0]) or p[:axis] + p[axis + 1:] != parts[0][:axis] + parts[0][axis + 1:] for p in parts):
        raise _unfit(node, inputs)
    return [Tensor(parts[0][:axis] + (sum(p[axis] for p in parts),) + parts[0][axis + 1:])]


def _split(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    (x,) = _needs(node, inputs, 1)
    axis = _axis(node, _int(node, "axis", 0), len(x.shape))
    sizes = _integers(node, inputs, 1, "split", "split")
    if sizes is None:   # one part an output, equal but for a smaller last one (opset 18's num_outputs)
        parts = max(len(node.outputs), 1)
        each = -(-x.shape[axis] // parts)
        sizes = [min(each, max(0, x.shape[axis] - each * i)) for i in range(parts)]
    if sum(sizes) != x.shape[axis] or any(s < 0 for s in sizes):
        raise _Refusal(f"{node}: splits the {x.shape[axis]} of its axis {axis} into {sizes}")
    return [Tensor(x.shape[:axis] + (s,) + x.shape[axis + 1:]) for s in sizes]


def _slice(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    (x,) = _needs(node, inputs, 1)
    starts = _integers(node, inputs, 1, "starts", "starts")
    ends = _integers(node, inputs, 2, "ends", "ends")
    axes = _integers(node, inputs, 3, "axes", "axes")
    steps = _integers(node, inputs, 4, "steps")
    if starts is None or ends is None:
        raise _Refusal(f"{node}: has no starts or no ends")
    axes = list(range(len(starts))) if axes is None else axes
    steps = [1] * len(starts) if steps is None else steps
    if not len(starts) == len(ends) == len(axes) == len(steps) or 0 in steps:
        raise _Refusal(f"{node}: its starts, ends, axes and steps do not fit one another")
    dims = list(x.shape)
    for start, end, axis, step in zip(starts, ends, axes, steps):
        axis = _axis(node, axis, len(dims))   # Python's slices clamp as ONNX's do
        dims[axis] = len(range(x.shape[axis])[slice(start, end, step)])
    return [Tensor(tuple(dims))]


def _pad(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    (x,) = _needs(node, inputs, 1)
    pads = _integers(node, inputs, 1, "pads", "pads")
    axes = _integers(node, inputs, 3, "axes")
    axes = list(range(len(x.shape))) if axes is None else [_axis(node, a, len(x.shape)) for a in axes]
    if pads is None or len(pads) != 2 * len(axes):
        raise _Refusal(f"{node}: its pads do not give two numbers for each of its input's {len(axes)} axes")
    dims = list(x.shape)
    for i, axis in enumerate(axes):
        dims[axis] += pads[i] + pads[i + len(axes)]
    return [Tensor(_dims(node, dims))]


def _expand(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    x, _ = _needs(node, inputs, 2)
    shape = _integers(node, inputs, 1, "shape")
    return [Tensor(_broadcast(node, [x.shape, tuple(_dims(node, shape))], inputs))]


def _tile(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    x, _ = _needs(node, inputs, 2)
    repeats = _integers(node, inputs, 1, "repeats")
    if len(repeats) != len(x.shape):
        raise _Refusal(f"{node}: repeats {repeats} do not give one number for each of its input's dimensions")
    return [Tensor(_dims(node, [d * r for d, r in zip(x.shape, repeats)]))]


def _resize(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    """Sizes where given, else each dimension times its scale (in float32, as onnxruntime computes it), floored."""
    (x,) = _needs(node, inputs, 1)
    axes = _ints(node, "axes", list(range(len(x.shape))))
    axes = [_axis(node, a, len(x.shape)) for a in axes]
    sizes = _integers(node, inputs, 3, "sizes")
    scales = None if sizes else _constant(node, inputs, 2, "scales")
    dims = list(x.shape)
    if sizes:
        if len(sizes) != len(axes):
            raise _Refusal(f"{node}: its sizes {sizes} do not give one number for each of its {len(axes)} axes")
        policy = node.attributes.get("keep_aspect_ratio_policy")
        if policy not in ("not_larger", "not_smaller"):   # "stretch"
            for axis, size in zip(axes, sizes):
                dims[axis] = size
        else:   # one scale for the axes, the smaller or the larger of those the sizes ask for
            ratios = [size / x.shape[axis] for axis, size in zip(axes, sizes) if x.shape[axis]]
            scale = (min if policy == "not_larger" else max)(ratios, default=1.0)
            for axis in axes:
                dims[axis] = int(scale * x.shape[axis] + 0.5)
    elif scales is not None and scales.size:
        if scales.size != len(axes) or not np.all(np.isfinite(scales)):
            raise _Refusal(f"{node}: its scales do not give one finite number for each of its {len(axes)} axes")
        with np.errstate(over="ignore"):
            sized = [np.float32(x.shape[axis]) * s for axis, s in zip(axes, scales.reshape(-1).astype(np.float32))]
        if not np.all(np.isfinite(sized)):
            raise _Refusal(f"{node}: scales its input past any size")
        for axis, size in zip(axes, sized):
            dims[axis] = int(np.floor(size))
    else:
        raise _Refusal(f"{node}: has neither scales nor sizes")
    return [Tensor(_dims(node, dims))]


def _range(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    _needs(node, inputs, 3)
    start, limit, delta = (_constant(node, inputs, i, role).reshape(-1) for i, role in
                           enumerate(("start", "limit", "delta")))
    if not (start.size == limit.size == delta.size == 1) or delta[0] == 0 or \
            not np.all(np.isfinite([start[0], limit[0], delta[0]])):
        raise _Refusal(f"{node}: its start, limit and delta are no three finite numbers, delta not 0")
    return [Tensor((max(math.ceil((float(limit[0]) - float(start[0])) / float(delta[0])), 0),))]


def _reduce(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    """ReduceMean and its kind: the axes from the attribute (older opsets) or the input, all where neither."""
    (x,) = _needs(node, inputs, 1)
    axes = _integers(node, inputs, 1, "axes", "axes")
    if not axes and _int(node, "noop_with_empty_axes", 0):
        return [Tensor(x.shape)]
    reduced = {_axis(node, a, len(x.shape)) for a in axes} if axes else set(range(len(x.shape)))
    keep = _int(node, "keepdims", 1)
    return [Tensor(tuple(1 if i in reduced else d for i, d in enumerate(x.shape) if keep or i not in reduced))]


def _arg_reduce(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    (x,) = _needs(node, inputs, 1)
    axis = _axis(node, _int(node, "axis", 0), len(x.shape))
    keep = _int(node, "keepdims", 1)
    return [Tensor(tuple(1 if i == axis else d for i, d in enumerate(x.shape) if keep or i != axis))]


def _top_k(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    x, _ = _needs(node, inputs, 2)
    k = _integers(node, inputs, 1, "K")
    axis = _axis(node, _int(node, "axis", -1), len(x.shape))
    if len(k) != 1 or not 0 <= k[0] <= x.shape[axis]:
        raise _Refusal(f"{node}: asks for the top {k} of {x.shape[axis]}")
    k = k[0]
    return [Tensor(x.shape[:axis] + (k,) + x.shape[axis + 1:])] * 2


def _gather(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    data, indices = _needs(node, inputs, 2)
    axis = _axis(node, _int(node, "axis", 0), len(data.shape))
    return [Tensor(data.shape[:axis] + indices.shape + data.shape[axis + 1:])]


def _gather_elements(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    data, indices = _needs(node, inputs, 2)
    if len(data.shape) != len(indices.shape):
        raise _unfit(node, inputs)
    return [Tensor(indices.shape)]


def _matmul(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    """numpy's matmul: a 1-D operand is a row (or a column) whose dimension the product drops."""
    a, b = (t.shape for t in _needs(node, inputs, 2))
    if not a or not b:
        raise _unfit(node, inputs)
    rows, columns = ((1,) + a if len(a) == 1 else a), (b + (1,) if len(b) == 1 else b)
    if rows[-1] != columns[-2]:
        raise _unfit(node, inputs)
    batch = _broadcast(node, [rows[:-2], columns[:-2]], inputs)
    return [Tensor(batch + (() if len(a) == 1 else rows[-2:-1]) + (() if len(b) == 1 else columns[-1:]))]


def _gemm(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    a, b = (t.shape for t in _needs(node, inputs, 2))
    if len(a) != 2 or len(b) != 2:
        raise _unfit(node, inputs)
    (m, k), (k2, n) = a[::-1] if _int(node, "transA", 0) else a, b[::-1] if _int(node, "transB", 0) else b
    if k != k2:
        raise _unfit(node, inputs)
    return [Tensor((m, n))]


def _windows(node: Node, spatial: tuple[int, ...], kernel: list[int]) -> tuple[int, ...]:
    """Conv's and the pools' output sizes (ONNX's formulas, as onnxruntime computes them)."""
    n = len(spatial)
    strides, dilations = _ints(node, "strides", [1] * n), _ints(node, "dilations", [1] * n)
    pads, auto_pad = _ints(node, "pads", [0] * 2 * n), node.attributes.get("auto_pad", "NOTSET")
    if not len(kernel) == len(strides) == len(dilations) == n or len(pads) != 2 * n or min(strides, default=1) < 1:
        raise _Refusal(f"{node}: its kernel, strides, dilations and pads do not fit its input's {n} spatial dimensions")
    ceil_mode = _int(node, "ceil_mode", 0)
    sizes = []
    for i, size in enumerate(spatial):
        extent = (kernel[i] - 1) * dilations[i] + 1
        if auto_pad in ("SAME_UPPER", "SAME_LOWER"):
            out = -(-size // strides[i])
        else:
            room = size - extent + (0 if auto_pad == "VALID" else pads[i] + pads[i + n])
            out = (-(-room // strides[i]) if ceil_mode else room // strides[i]) + 1
            if ceil_mode and (out - 1) * strides[i] >= size + (0 if auto_pad == "VALID" else pads[i]):
                out -= 1   # the last window would start in the padding
        if out < 1:
            raise _Refusal(f"{node}: its window of {extent} does not fit its input's {size}")
        sizes.append(out)
    return tuple(sizes)


def _conv(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    x, w = (t.shape for t in _needs(node, inputs, 2))
    group = _int(node, "group", 1)
    if len(x) < 3 or len(w) != len(x) or group < 1 or x[1] != w[1] * group or w[0] % group:
        raise _unfit(node, inputs)
    return [Tensor((x[0], w[0]) + _windows(node, x[2:], _ints(node, "kernel_shape", list(w[2:]))))]


def _pool(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    """MaxPool, AveragePool, LpPool; MaxPool's indices the same shape."""
    (x,) = _needs(node, inputs, 1)
    kernel = _ints(node, "kernel_shape")
    if len(x.shape) < 3 or kernel is None:
        raise _unfit(node, inputs)
    return [Tensor(x.shape[:2] + _windows(node, x.shape[2:], kernel))] * 2


def _global_pool(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    (x,) = _needs(node, inputs, 1)
    return [Tensor(x.shape[:2] + (1,) * (len(x.shape) - 2))]


def _layer_normalization(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    """Its output; its mean and inverse deviation with the normalized dimensions kept as 1."""
    x, _ = _needs(node, inputs, 2)
    axis = _axis(node, _int(node, "axis", -1), len(x.shape))
    return [Tensor(x.shape)] + [Tensor(x.shape[:axis] + (1,) * (len(x.shape) - axis))] * 2


def _batch_normalization(node: Node, inputs: list[Tensor | None]) -> list[Tensor]:
    """Its output; in training mode the running mean and variance, one number a channel."""
    x, *_ = _needs(node, inputs, 5)
    return [Tensor(x.shape)] + [Tensor(x.shape[1:2])] * 2


def _loop(node: Node, inputs: list[Tensor | None], known) -> list[Tensor]:
    """Its loop-carried values, where its body keeps each of their shapes (the body's tensors then have the same
    shapes each trip, whatever the trip count); refused with scan outputs, which grow with the trip count."""
    body = node.attributes.get("body")
    carried = inputs[2:]
    if not isinstance(body, Graph) or None in carried or len(body.inputs) != 2 + len(carried):
        raise _Refusal(f"{node}: its body does not take its trip count, condition and {len(carried)} carried values")
    if len(body.outputs) != 1 + len(carried):
        raise _Refusal(f"{node}: has scan outputs, which grow with its trip count, known only once it runs")
    trip = dict(body.constants)
    trip.update(zip((arg.name for arg in body.inputs), [Tensor(()), Tensor(()), *carried]))
    inside = _walk(body, collections.ChainMap(trip, known))
    for start, arg in zip(carried, body.outputs[1:]):
        shape = _tensor(inside, arg.name, node).shape
        if shape != start.shape:
            raise _Refusal(f"{node}: its body makes the carried {arg.name!r} of shape {shown_shape(shape)} from "
                           f"{shown_shape(start.shape)}: a shape that changes with each trip")
    return [Tensor(t.shape) for t in carried]


_ELEMENTWISE = ("Abs Acos Acosh Asin Asinh Atan Atanh Ceil Celu Clip Cos Cosh CumSum DequantizeLinear Dropout Elu "
                "Erf Exp Floor Gelu HardSigmoid HardSwish InstanceNormalization IsInf IsNaN LeakyRelu Log LogSoftmax "
                "LpNormalization MeanVarianceNormalization Mish Neg Not QuantizeLinear Reciprocal Relu Round Selu "
                "Shrink Sigmoid Sign Sin Sinh Softmax Softplus Softsign Sqrt Tan Tanh ThresholdedRelu Trilu")
_BROADCAST = ("Add And BitShift BitwiseAnd BitwiseOr BitwiseXor Div Equal Greater GreaterOrEqual Less LessOrEqual Max "
              "Mean Min Mod Mul Or Pow PRelu Sub Sum Where Xor")
_REDUCE = ("ReduceL1 ReduceL2 ReduceLogSum ReduceLogSumExp ReduceMax ReduceMean ReduceMin ReduceProd ReduceSum "
           "ReduceSumSquare")
RULES = {
    **dict.fromkeys(_ELEMENTWISE.split(), _like_first), **dict.fromkeys(_BROADCAST.split(), _elementwise),
    **dict.fromkeys(_REDUCE.split(), _reduce), **dict.fromkeys(("ArgMax", "ArgMin"), _arg_reduce),
    **dict.fromkeys(("MaxPool", "AveragePool", "LpPool"), _pool),
    **dict.fromkeys(("GlobalAveragePool", "GlobalMaxPool", "GlobalLpPool"), _global_pool),
    "Identity": _identity, "Cast": _cast, "Constant": _constant_node, "ConstantOfShape": _constant_of_shape,
    "Shape": _shape, "Reshape": _reshape, "Flatten": _flatten, "Transpose": _transpose, "Squeeze": _squeeze,
    "Unsqueeze": _unsqueeze, "Concat": _concat, "Split": _split, "Slice": _slice, "Pad": _pad, "Expand": _expand,
    "Tile": _tile, "Resize": _resize, "Range": _range, "TopK": _top_k, "Gather": _gather,
    "GatherElements": _gather_elements, "MatMul": _matmul, "Gemm": _gemm, "Conv": _conv,
    "LayerNormalization": _layer_normalization, "BatchNormalization": _batch_normalization,
}
# Ops whose outputs' shapes depend on the values they are given (or, for If, on which branch runs).
VALUE_DEPENDENT = frozenset("If Scan NonZero Unique Compress NonMaxSuppression StringSplit".split())
