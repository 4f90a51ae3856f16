"""A bundled model's checkpoint, rebuilt bit for bit from the weights its goal-caching graphs hold.

A bundle (export/bundle.py) stores every float weight once, in ``NAME.goal.onnx`` and
``NAME.detect.onnx``; a ``.pt`` copy beside them would ship the same bytes twice. ``NAME.weights.json``,
the weight map, says where each tensor of the *fused* network (network/inference.py) lies among those
graphs' initializers (the exporter stores Linear weights transposed, so some are), and holds the few
tensors no graph holds as they are: BatchNorms that the exporter folded into their convs,
num_batches_tracked. Rebuilding loads the fused network from them, undoes the inference rewrites
(``unfuse``) and checks the result against the digest the map recorded of the checkpoint it was
made from: the same weights, or refused. No pickle is read: JSON and the graphs' protobuf.

The map is what ``checkpoint_path("paper")`` names, so whatever takes a checkpoint takes a bundled
model by name (``rtd-edge export paper --size 192``, ``train --init paper``, ``--backend torch``).
"""

from __future__ import annotations

import base64
import hashlib
import json
from pathlib import Path

import numpy as np
import torch

from rtd_edge.model.config import RTDConfig
from rtd_edge.model.contract import GOAL_CACHE_ROLES, goal_cache_paths
from rtd_edge.errors import InputError, first_line
from rtd_edge.network import RTDNet
from rtd_edge.network.inference import fuse, unfuse
from rtd_edge.model.digest import verify_model
from rtd_edge.model.files import WEIGHT_MAP_FORMAT, pair_graph_path
from rtd_edge.model.protobuf import read_onnx

_FLOATS = {"float16": np.float16, "float": np.float32}   # the initializer types a weight is stored in


def state_sha256(state: dict[str, torch.Tensor]) -> str:
    """A digest of a state_dict's names, shapes and values (floats as float32, as the network loads them)."""
    digest = hashlib.sha256()
    for key in sorted(state):
        value = state[key].detach().cpu()
        value = value.float() if value.is_floating_point() else value.long()
        digest.update(f"{key}:{list(value.shape)}:{value.dtype};".encode())
        digest.update(value.contiguous().numpy().tobytes())
    return digest.hexdigest()


def _float32_view(init) -> np.ndarray | None:
    """A float initializer's values in float32 (None for the graph's integer constants)."""
    if init.dtype not in _FLOATS:
        return None
    return np.frombuffer(init.raw, dtype=_FLOATS[init.dtype]).reshape(init.shape).astype(np.float32)


def build_weight_map(model: RTDNet, meta: dict, goal: Path, detect: Path) -> dict:
    """The weight map of ``model`` (in float32, as the checkpoint loads) against its exported goal-caching
    graphs: each fused tensor found by value among their initializers (as stored, or transposed), the
    rest stored in the map."""
    index: dict[tuple, list] = {}
    digests = {}
    for role, path in zip(GOAL_CACHE_ROLES, (goal, detect)):
        digests[role] = verify_model(path)
        for init in read_onnx(path).initializers.values():
            values = _float32_view(init)
            if values is None:
                continue
            index.setdefault((values.shape, values.tobytes()), [role, init.name, False])
            if values.ndim == 2:
                transposed = np.ascontiguousarray(values.T)
                index.setdefault((transposed.shape, transposed.tobytes()), [role, init.name, True])
    located, stored = {}, {}
    for key, value in fuse(model).state_dict().items():
        array = value.detach().cpu().numpy()
        found = index.get((array.shape, array.astype(np.float32).tobytes())) if value.is_floating_point() else None
        if found is not None:
            located[key] = found
        else:
            stored[key] = {"dtype": str(array.dtype), "shape": list(array.shape),
                           "data": base64.b64encode(np.ascontiguousarray(array).tobytes()).decode("ascii")}
    return {"format": WEIGHT_MAP_FORMAT, "config": model.cfg.to_dict(), "meta": meta,
            "state_sha256": state_sha256(model.state_dict()), "graphs_sha256": digests,
            "located": located, "stored": stored}


def write_weight_map(weight_map: dict, path: Path) -> None:
    from rtd_edge.files.outputs import write_text_atomic

    write_text_atomic(path, json.dumps(weight_map, indent=0) + "\n")   # one entry a line: diffs stay readable


def read_weight_map(path: str | Path) -> dict:
    """The checkpoint (our format's payload) that the weight map ``path`` and the graphs beside it hold
    (beside the file a link points to: a link to a bundled model's map works as the map)."""
    path = Path(path)
    graphs = goal_cache_paths(pair_graph_path(path.resolve()))
    try:
        weight_map = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise InputError(f"{path}: unreadable weight map ({first_line(err)})") from None
    return rebuild(weight_map, *graphs, source=str(path))


def _check_keys(located: dict, stored: dict, expected: dict, source: str) -> None:
    """Each tensor of the config's network named once, and no other, before any is copied to float32: 600
    extra keys in a 86 KB map took 2.96 GB before the strict load refused them (naming none)."""
    given = [*located, *stored]
    extra = sorted(set(given) - set(expected))
    missing = sorted(set(expected) - set(given))
    twice = sorted(set(located) & set(stored))
    for problem, keys in (("unexpected key", extra), ("missing key", missing), ("key located and stored", twice)):
        if keys:
            more = f" and {len(keys) - 1} more" if len(keys) > 1 else ""
            raise InputError(f"{source}: malformed weight map ({problem} {keys[0]!r}{more})")


def _check_shape(key: str, value: torch.Tensor, wanted: torch.Tensor, source: str) -> None:
    if value.shape != wanted.shape:
        raise InputError(f"{source}: malformed weight map (key {key!r} has shape {list(value.shape)}, "
                         f"the network needs {list(wanted.shape)})")


def rebuild(weight_map: dict, goal: Path, detect: Path, source: str) -> dict:
    """The checkpoint payload of ``weight_map`` over the graphs ``goal`` and ``detect``; InputError naming
    ``source`` where a graph is missing, not the one the map was made with, or the weights differ."""
    try:
        config = RTDConfig.from_dict(weight_map["config"])
        located, stored = dict(weight_map["located"]), dict(weight_map["stored"])
        expected, graph_digests = weight_map["state_sha256"], dict(weight_map["graphs_sha256"])
        fused = fuse(RTDNet(config))
    except (ArithmeticError, KeyError, TypeError, ValueError) as err:
        raise InputError(f"{source}: malformed weight map ({first_line(err)})") from None
    for role, graph in zip(GOAL_CACHE_ROLES, (goal, detect)):
        if not graph.is_file():
            raise InputError(f"{source}: its graph {graph.name} is missing; reinstall the model")
        if verify_model(graph) != graph_digests.get(role):
            raise InputError(f"{source}: {graph.name} is not the graph this weight map was made with")
    wanted = fused.state_dict()
    _check_keys(located, stored, wanted, source)
    state = {}
    key = None
    try:
        initializers = {role: read_onnx(graph).initializers for role, graph in zip(GOAL_CACHE_ROLES, (goal, detect))}
        for key, (role, name, transposed) in located.items():
            values = _float32_view(initializers[role][name])
            state[key] = torch.from_numpy(np.ascontiguousarray(values.T if transposed else values))
            _check_shape(key, state[key], wanted[key], source)
        for key, entry in stored.items():
            raw = base64.b64decode(entry["data"])
            state[key] = torch.from_numpy(np.frombuffer(raw, dtype=entry["dtype"]).reshape(entry["shape"]).copy())
            _check_shape(key, state[key], wanted[key], source)
        key = None
        fused.load_state_dict(state, strict=True)
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        where = f"key {key!r}: " if key is not None else ""
        raise InputError(f"{source}: malformed weight map ({where}{first_line(err)})") from None
    plain = unfuse(fused).state_dict()
    if state_sha256(plain) != expected:
        raise InputError(f"{source}: the weights rebuilt from its graphs differ from the checkpoint it was made from")
    # read_checkpoint marks it as our format; parse_checkpoint checks its entries as it checks a torch file's
    return {"config": config.to_dict(), "state_dict": plain, "meta": weight_map.get("meta", {})}
