"""A model is the model it claims to be: every ONNX file rtd-edge writes carries a content digest,
and every backend refuses a file whose bytes have changed since (rtd_edge/model/digest.py)."""

import json
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import onnx
import pytest

import rtd_edge.cli
from rtd_edge.model import contract
from rtd_edge.errors import InputError
from rtd_edge.model.digest import seal, verify_model, write_sealed
from rtd_edge.model.files import bundled_models
from rtd_edge.runtime import open_detector
from rtd_edge.runtime.backends import installed
from helpers import build_goal_cache, build_model

BACKENDS = ["onnxruntime", *(["openvino"] if installed("openvino") else [])]


def flip_byte(path, at: float) -> None:
    """XOR one byte at fraction ``at`` of the file."""
    data = bytearray(path.read_bytes())
    index = min(len(data) - 1, int(len(data) * at))
    data[index] ^= 0xFF
    path.write_bytes(bytes(data))


def test_every_bundled_file_carries_its_digest():
    for model in bundled_models().values():
        for path in (model, *contract.goal_cache_paths(model)):
            assert len(verify_model(path)) == 64
            assert onnx.load(str(path), load_external_data=False).metadata_props[-1].key == contract.DIGEST_KEY


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("at", [0.3, 0.5, 0.9])
def test_a_flipped_byte_in_a_copy_of_the_bundled_model_is_refused(tmp_path, capsys, backend, at):
    copy = tmp_path / "copy.onnx"
    model = bundled_models()["small"]
    for source, target in zip((model, *contract.goal_cache_paths(model)), (copy, *contract.goal_cache_paths(copy))):
        shutil.copy(source, target)
    flip_byte(copy, at)
    code = rtd_edge.cli.main(["infer", *map(str, contract.reference_pair()), "--model", str(copy),
                              "--backend", backend, "-o", str(tmp_path / "mask.png")])
    err = capsys.readouterr().err
    assert code == 2 and not (tmp_path / "mask.png").exists()
    assert err.count("\n") == 1 and str(copy) in err and ("damaged" in err or "not an ONNX model" in err), err


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_flipped_byte_in_a_goal_caching_graph_is_refused(tmp_path, backend):
    model = build_model(tmp_path / "m.onnx")
    goal, _ = build_goal_cache(model)
    open_detector(model, backend=backend, precision="float32")   # undamaged, it opens
    flip_byte(goal, 0.5)
    with pytest.raises(InputError, match=f"{goal}: damaged model"):
        open_detector(model, backend=backend, precision="float32")


def test_info_names_a_damaged_model(tmp_path, capsys):
    model = tmp_path / "m.onnx"
    shutil.copy(bundled_models()["small"], model)
    flip_byte(model, 0.5)                              # inside the weights: the graph still parses
    assert rtd_edge.cli.main(["info", str(model)]) == 2
    assert "damaged model" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["info", "infer"])
@pytest.mark.parametrize("entry", ["type as a number", "dimension as bytes"])
def test_a_graph_input_of_the_wrong_wire_types_is_refused_in_one_line(tmp_path, capsys, command, entry):
    """A crafted value info: each field where onnx.proto has it, of another wire type (info read it with a
    traceback)."""
    from rtd_edge.model.protobuf import length_delimited, varint
    if entry == "type as a number":
        value_info = length_delimited(1, b"x") + bytes([2 << 3]) + varint(5)
    else:
        dim = length_delimited(1, b"a")                                   # dim_value (a varint) as bytes
        value_info = length_delimited(1, b"x") + length_delimited(2, length_delimited(1, length_delimited(
            2, length_delimited(1, dim))))
    model = tmp_path / "m.onnx"
    model.write_bytes(bytes([1 << 3]) + varint(8) + length_delimited(7, length_delimited(11, value_info)))
    goal, current = map(str, contract.reference_pair())
    args = ["info", str(model)] if command == "info" else ["infer", goal, current, "--model", str(model)]
    assert rtd_edge.cli.main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{model}: not an ONNX model" in err, err


def test_a_model_without_a_digest_is_refused(tmp_path):
    model = build_model(tmp_path / "m.onnx")
    proto = onnx.load(str(model))
    del proto.metadata_props[-1]                       # the digest entry, written last
    onnx.save(proto, str(model))
    with pytest.raises(InputError, match="carries no content digest"):
        open_detector(model, backend="onnxruntime")


def test_sealing_again_replaces_the_digest(tmp_path):
    model = build_model(tmp_path / "m.onnx")
    first = model.read_bytes()
    again = seal(first)
    assert again == first                              # one digest entry, the same one
    proto = onnx.load(str(model))
    proto.producer_name = "changed"
    resealed = seal(proto.SerializeToString())         # the old entry, copied along, is dropped
    keys = [p.key for p in onnx.load_from_string(resealed).metadata_props]
    assert keys.count(contract.DIGEST_KEY) == 1
    (tmp_path / "r.onnx").write_bytes(resealed)
    assert verify_model(tmp_path / "r.onnx") != verify_model(model)


def test_a_flipped_byte_in_a_checkpoint_is_refused(tmp_path, capsys):
    from rtd_edge.network.checkpoint import load_model, save_checkpoint
    from rtd_edge.model.files import checkpoint_path

    copy = tmp_path / "copy.pt"
    save_checkpoint(copy, load_model(checkpoint_path("small")), half=True)     # nearly all of its bytes are weights
    flip_byte(copy, 0.5)
    for command in (["info", str(copy)], ["export", str(copy), "-o", str(tmp_path / "m.onnx")]):
        assert rtd_edge.cli.main(command) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"{copy}: damaged checkpoint: record data/" in err, err
    assert not (tmp_path / "m.onnx").exists()


def raw_goal_cache(path, size) -> dict[str, str]:
    """Goal-caching graphs beside ``path`` with their weights as raw_data, as an export's are; their digests."""
    for sibling in build_goal_cache(path, input_size=size):
        proto = onnx.load(str(sibling))
        raw = [onnx.numpy_helper.from_array(onnx.numpy_helper.to_array(t), t.name) for t in proto.graph.initializer]
        del proto.graph.initializer[:]
        proto.graph.initializer.extend(raw)
        write_sealed(proto, sibling)
    return dict(zip(contract.GOAL_CACHE_ROLES, map(verify_model, contract.goal_cache_paths(path))))


def test_a_shared_weights_recipe_making_more_than_its_graphs_hold_is_refused_before_making_it(tmp_path, capsys):
    """1,200 copies of one weight from a 41 KB pair graph took 3.76 GB: a recipe makes at most one tensor per
    initializer of the graphs it takes them from (and at most twice their bytes)."""
    from rtd_edge.model.protobuf import read_onnx
    from rtd_edge.model.shared_weights import SHARED_KEY
    from helpers import contract_metadata

    model = build_model(tmp_path / "m.onnx", input_size=(64, 64))
    digests = raw_goal_cache(model, (64, 64))
    sources = {role: read_onnx(path).initializers for role, path in zip(contract.GOAL_CACHE_ROLES,
                                                                       contract.goal_cache_paths(model))}
    role, name = next((role, name) for role, graph in sources.items() for name in graph)
    entries = [[f"copy{i}", role, name, "copy"] for i in range(1200)]
    proto = onnx.load(str(model))
    onnx.helper.set_model_props(proto, {**contract_metadata(input_size=(64, 64)),
                                        SHARED_KEY: json.dumps({**digests, "tensors": entries})})
    write_sealed(proto, model)
    code = rtd_edge.cli.main(["infer", *map(str, contract.reference_pair()), "--model", str(model),
                              "--backend", "onnxruntime"])
    err = capsys.readouterr().err
    held = sum(map(len, sources.values()))
    assert code == 2 and err.count("\n") == 1, err
    assert f"its shared-weights recipe makes 1200 tensors from the {held} its goal-caching graphs hold" in err, err


def build_reading_model(path, secret_name: str, secret_size: int, stored: str = "initializer"):
    """A sealed pair graph with a shared-weights entry (so backends get its bytes, not its path) whose uint8 weight
    ``secret`` is stored as external data naming ``secret_name``, with empty raw_data (so rtd-edge's own parser
    takes it), and routed into the change logits. ``stored``: "initializer", "bare initializer" (no raw_data at
    all) or "constant" (a Constant node's value).
    Its goal-caching graphs beside it are the ones its entry names."""
    from onnx import TensorProto, helper

    from rtd_edge.model.shared_weights import SHARED_KEY
    from helpers import contract_metadata

    size = (64, 64)
    digests = raw_goal_cache(path, size)
    secret = TensorProto(name="secret", data_type=TensorProto.UINT8, dims=[secret_size],
                         **({} if stored == "bare initializer" else {"raw_data": b""}))
    secret.data_location = TensorProto.EXTERNAL
    for key, value in (("location", secret_name), ("offset", "0"), ("length", str(secret_size))):
        secret.external_data.add(key=key, value=value)
    goal_name, current_name = contract.INPUT_NAMES
    pixels = size[0] * size[1]
    nodes = [helper.make_node("Constant", [], ["secret"], value=secret)] if stored == "constant" else []
    nodes += [
        helper.make_node("Cast", ["secret"], ["bytes"], to=TensorProto.FLOAT),
        helper.make_node("Mul", ["bytes", "scale"], ["values"]),   # logits that a probability keeps apart
        helper.make_node("Pad", ["values", "padding"], ["padded"]),
        helper.make_node("Reshape", ["padded", "shape"], ["change"]),
        helper.make_node("Sub", [goal_name, current_name], ["d"]),   # both inputs in use
        helper.make_node("ReduceMean", ["d"], ["zero"], axes=[1], keepdims=1),
        helper.make_node("Mul", ["zero", "nothing"], ["background"]),
        helper.make_node("Concat", ["background", "change"], [contract.OUTPUT_NAME], axis=1),
    ]
    initializers = [onnx.numpy_helper.from_array(np.array(values, dtype), name) for name, values, dtype in
                    (("padding", [0, pixels - secret_size], np.int64), ("shape", [1, 1, *size], np.int64),
                     ("nothing", 0.0, np.float32), ("scale", 1 / 32, np.float32))]
    if stored != "constant":
        initializers.append(secret)
    image = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 3, *size]) for n in contract.INPUT_NAMES]
    graph = helper.make_graph(nodes, "reads_a_file", image,
                              [helper.make_tensor_value_info(contract.OUTPUT_NAME, TensorProto.FLOAT, [1, 2, *size])],
                              initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    helper.set_model_props(model, {**contract_metadata(input_size=size),
                                   SHARED_KEY: json.dumps({**digests, "tensors": []})})
    write_sealed(model, path)
    return path


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("stored", ["initializer", "bare initializer", "constant"])
def test_a_model_handed_over_as_bytes_reads_no_file_by_the_names_it_holds(tmp_path, monkeypatch, capsys, backend,
                                                                          stored):
    secret = bytes(range(1, 201))   # each byte a logit of its own
    (tmp_path / "secret").write_bytes(secret)
    monkeypatch.chdir(tmp_path)     # a relative location is resolved against the working directory
    model = build_reading_model(tmp_path / "m.onnx", "secret", len(secret), stored)
    out = tmp_path / "out"
    out.mkdir()
    code = rtd_edge.cli.main(["infer", *map(str, contract.reference_pair()), "--model", str(model), "--backend",
                              backend, "--precision", "float32", "-o", str(out / "mask.png"), "--probs",
                              str(out / "p.npy"), "--overlay", str(out / "o.png"), "--json", str(out / "r.json")])
    stdout, err = capsys.readouterr()
    if (out / "p.npy").exists():    # what the file would have given away: its bytes as probabilities
        probability = np.load(out / "p.npy").ravel()[:len(secret)].astype(np.float64)
        assert not np.allclose(32 * np.log(probability / (1 - probability)), list(secret), atol=0.5)
    assert code == 2 and err.count("\n") == 1 and err.count(str(model)) == 1, err
    assert f"{model}: stores tensor 'secret' as external data" in err
    assert not any(out.iterdir()) and stdout == ""


@pytest.mark.parametrize("backend", [*BACKENDS, "auto"])
def test_opening_a_bundle_hashes_and_parses_each_of_its_files_once(monkeypatch, tmp_path, backend):
    """A bundle's graphs are tens of MB, read at each step of opening it (its kind, its digest, its contract, the
    shared weights, the shape screen, the goal-caching graphs, --backend auto's cache): each is hashed once, and its
    bytes and every message in them are walked once."""
    from rtd_edge.files import inputs
    from rtd_edge.model import digest, protobuf, shapes
    from rtd_edge.model.files import bundled_model_path
    from rtd_edge.runtime import auto

    pair = bundled_model_path("small")
    files = {path.name: path.read_bytes() for path in (pair, *contract.goal_cache_paths(pair))}
    hashed, parsed, walks = [], [], Counter()
    real_digest, real_sha256, real_walk = digest._checked_digest, inputs.sha256_of, protobuf.view_fields

    def walk(view):
        if len(view) == len(getattr(view, "obj", view)):   # a buffer from its start: a file, or bytes made from one
            parsed.extend(name for name, data in files.items() if view[:len(data)] == data)
        if len(view):   # each message by where it lies: walked twice, the same bytes at the same address
            walks[np.frombuffer(view, np.uint8).ctypes.data, len(view)] += 1
        return real_walk(view)

    for module, cache in ((digest, "_VERIFIED"), (shapes, "_PASSED")):
        monkeypatch.setattr(module, cache, {})   # nothing checked before
    monkeypatch.setattr(digest, "_checked_digest",
                        lambda model, path: hashed.append(Path(path).name) or real_digest(model, path))
    monkeypatch.setattr(inputs, "sha256_of", lambda path: hashed.append(Path(path).name) or real_sha256(path))
    monkeypatch.setenv("RTD_EDGE_AUTO", "measure")   # its cache read, its measurement pretended
    monkeypatch.setenv("RTD_EDGE_CACHE", str(tmp_path))
    monkeypatch.setattr(auto, "measure", lambda *args: auto.Measurement({"onnxruntime float32": [1.0, 1.0]}, 0.0, 1.0))
    for module in (protobuf, shapes):   # the one walker, by each name it is called by
        monkeypatch.setattr(module, "view_fields", walk)
    detector = open_detector("small", 1, backend)
    detector.encode_goal(str(contract.reference_pair()[0]))
    assert sorted(hashed) == sorted(parsed) == sorted(files)
    assert max(walks.values()) == 1, [where for where, count in walks.items() if count > 1][:5]


def test_a_file_changed_after_it_was_verified_is_verified_again(tmp_path, make_model):
    from rtd_edge.model import digest

    model = make_model()
    digest.verify_model(model)
    data = bytearray(model.read_bytes())
    data[len(data) // 2] ^= 0xFF
    model.write_bytes(bytes(data))
    with pytest.raises(InputError, match="damaged model"):
        digest.verify_model(model)
