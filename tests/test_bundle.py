"""The bundle layout (``rtd-edge export --bundle``) and ``--backend auto``: each backend runs its graphs."""

import json

import numpy as np
import onnx
import pytest
import torch

import rtd_edge.cli
from rtd_edge.model import contract
from rtd_edge.model import files as model_files
from rtd_edge.runtime import backends, open_detector
from rtd_edge.runtime.backends import registry
from rtd_edge.network.checkpoint import save_checkpoint
from rtd_edge.errors import InputError
from rtd_edge.network import RTDNet
from helpers import tiny


pytestmark = pytest.mark.slow   # the slow tier: pytest --slow, scripts/test.sh

@pytest.fixture(scope="module")
def bundle(tmp_path_factory, toy_dataset):
    """`rtd-edge export tiny.pt --bundle --calib DATA`: (its int8 pair graph, tiny.pt)."""
    torch.manual_seed(2)
    folder = tmp_path_factory.mktemp("bundle")
    checkpoint = folder / "tiny.pt"
    save_checkpoint(checkpoint, RTDNet(tiny("paper")), half=True)
    out = folder / "b" / "tiny.onnx"
    out.parent.mkdir()
    assert rtd_edge.cli.main(["export", str(checkpoint), "-o", str(out), "--bundle", "--calib", str(toy_dataset),
                              "--calib-samples", "4"]) == 0
    return out, checkpoint


def _bgr(scene):
    goal, current, _ = scene
    return goal, current


def test_bundle_writes_int8_pair_and_float16_goal_cache_graphs(bundle):
    out, _ = bundle
    assert sorted(p.name for p in out.parent.iterdir()) == ["tiny.detect.onnx", "tiny.goal.onnx", "tiny.onnx",
                                                           "tiny.weights.json"]
    assert open_detector(out, backend="onnxruntime").info.precision == "int8"
    for sibling in contract.goal_cache_paths(out):
        model = onnx.load(str(sibling))
        floats = [init.data_type for init in model.graph.initializer
                  if init.data_type in (onnx.TensorProto.FLOAT, onnx.TensorProto.FLOAT16) and np.prod(init.dims) >= 16]
        assert floats and set(floats) == {onnx.TensorProto.FLOAT16}, sibling
        meta = {p.key: p.value for p in model.metadata_props}
        assert meta["rtd_edge.precision"] == "float32"     # stored as float16, computed in float32


def test_bundle_goal_cache_matches_its_checkpoint(bundle, scene):
    out, checkpoint = bundle
    goal, current = _bgr(scene)
    bundled = open_detector(out, backend="onnxruntime")
    a = bundled.detect(bundled.encode_goal(goal), current)
    b = open_detector(checkpoint, backend="torch").detect(goal, current)   # float16 weights, as stored
    assert np.abs(a.probability - b.probability).max() < 1e-4
    assert a.ran_on == "onnxruntime float32" and bundled.detect(goal, current).ran_on == "onnxruntime int8"


def test_openvino_answers_pairs_through_the_float_graphs(bundle, scene):
    out, checkpoint = bundle
    goal, current = _bgr(scene)
    chained = open_detector(out, 1, "openvino", "float32")
    assert chained.runs_on == "openvino float32" and chained.caches_goals
    expected = open_detector(checkpoint, backend="torch").detect(goal, current).probability
    assert np.abs(chained.detect(goal, current).probability - expected).max() < 1e-3
    cached = chained.detect(chained.encode_goal(goal), current).probability
    assert np.abs(cached - expected).max() < 1e-3


def test_openvino_bfloat16_refuses_a_lone_int8_graph(bundle, tmp_path):
    out, _ = bundle
    from rtd_edge.model.digest import write_sealed
    from rtd_edge.model.shared_weights import SHARED_KEY, complete_model

    alone = tmp_path / "alone.onnx"   # the bundle's int8 graph with all its weights, no goal-caching graphs
    model = onnx.load_from_string(complete_model(out).source)
    kept = [p for p in model.metadata_props if p.key != SHARED_KEY]
    del model.metadata_props[:]
    model.metadata_props.extend(kept)
    write_sealed(model, alone)
    with pytest.raises(InputError, match="cannot run an int8 graph"):
        open_detector(alone, 1, "openvino", "bfloat16")
    assert open_detector(alone, 1, "openvino", "float32").runs_on == "openvino int8"


def test_the_pair_graph_stores_only_what_its_goal_caching_graphs_do_not_hold(bundle):
    from rtd_edge.model.shared_weights import SHARED_KEY, complete_model

    out, _ = bundle
    stored = sum(len(t.raw_data) for t in onnx.load(str(out)).graph.initializer)
    completed = onnx.load_from_string(complete_model(out).source)
    onnx.checker.check_model(completed)
    made = sum(len(t.raw_data) for t in completed.graph.initializer)
    assert stored < 0.2 * made, (stored, made)
    recipe = json.loads({p.key: p.value for p in completed.metadata_props}[SHARED_KEY])
    assert {entry[3] for entry in recipe["tensors"]} >= {"quantize"}   # the int8 weights from the float16 ones


@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
def test_a_pair_graph_apart_from_its_goal_caching_graphs_is_refused(bundle, other_cached_model, tmp_path, capsys,
                                                                    backend):
    import shutil

    out, _ = bundle
    pair = tmp_path / "tiny.onnx"
    shutil.copy(out, pair)
    args = ["infer", *map(str, contract.reference_pair()), "--model", str(pair), "--backend", backend,
            "-o", str(tmp_path / "mask.png")]
    assert rtd_edge.cli.main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "takes its weights from tiny.goal.onnx beside it, which is missing" in err, err
    for sibling in contract.goal_cache_paths(other_cached_model):   # another export's graphs, of the same network
        shutil.copy(sibling, tmp_path / sibling.name.replace("other", "tiny"))
    assert rtd_edge.cli.main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "which is not the graph it was made with" in err, err
    assert not (tmp_path / "mask.png").exists()


def test_bundle_refuses_int8_and_goal_cache_flags_and_needs_calibration(bundle, capsys):
    out, checkpoint = bundle
    assert rtd_edge.cli.main(["export", str(checkpoint), "-o", str(out.parent / "x.onnx"), "--bundle"]) == 2
    assert "--bundle needs --calib" in capsys.readouterr().err
    assert rtd_edge.cli.main(["export", str(checkpoint), "-o", str(out.parent / "x.onnx"), "--bundle", "--int8",
                              "--calib", str(out.parent)]) == 2
    assert "leave out --int8" in capsys.readouterr().err
    assert not (out.parent / "x.onnx").exists()


def pretend(monkeypatch, openvino_installed: bool, native_bfloat16: bool = False) -> None:
    """This machine as one with or without OpenVINO, with or without native bfloat16."""
    real = registry.installed
    monkeypatch.setattr(registry, "installed", lambda name: openvino_installed if name == "openvino" else real(name))
    native = ("bfloat16", "float32") if native_bfloat16 else ("float32",)
    monkeypatch.setattr(backends.BACKENDS["openvino"].__class__, "native_precisions",
                        lambda self: native if self.name == "openvino" else ("float32",))


@pytest.mark.parametrize("installed, native_bfloat16, expected", [
    (True, True, ("openvino", "bfloat16")),
    (True, False, ("openvino", "float32")),
    (False, True, ("onnxruntime", "float32")),
])
def test_auto_decides_by_what_is_installed_and_the_cpu(monkeypatch, installed, native_bfloat16, expected):
    pretend(monkeypatch, installed, native_bfloat16)
    backend, precision = backends.choose("auto", "auto")
    assert (backend.name, precision) == expected
    backend, precision = backends.choose("onnxruntime", "auto")
    assert (backend.name, precision) == ("onnxruntime", "float32")
    backend, precision = backends.choose("auto", "auto", kind=model_files.CHECKPOINT)
    assert (backend.name, precision) == ("torch", "float32")


def test_auto_without_openvino_runs_onnxruntime_and_bfloat16_needs_it(monkeypatch, tiny_model):
    pretend(monkeypatch, openvino_installed=False)
    assert open_detector(tiny_model, 1).runs_on == "onnxruntime float32"
    with pytest.raises(InputError, match="needs --backend openvino"):
        open_detector(tiny_model, 1, precision="bfloat16")
    with pytest.raises(InputError, match=r"needs the \[openvino\] extra"):
        open_detector(tiny_model, 1, backend="openvino")


def test_infer_and_info_say_what_ran(bundle, scene, tmp_path, capsys):
    import cv2

    out, _ = bundle
    goal, current = _bgr(scene)
    cv2.imwrite(str(tmp_path / "g.png"), goal)
    cv2.imwrite(str(tmp_path / "c.png"), current)
    backend, precision = backends.choose("auto", "auto")
    runs_on = open_detector(out, 1).runs_on
    assert runs_on.startswith(backend.name)
    assert rtd_edge.cli.main(["infer", str(tmp_path / "g.png"), str(tmp_path / "c.png"), "--model", str(out)]) == 0
    assert capsys.readouterr().out.rstrip().endswith(f"on {runs_on}")
    assert rtd_edge.cli.main(["info", str(out), "--json", "-"]) == 0
    assert json.loads(capsys.readouterr().out)["auto_backend"] == runs_on


def test_size_table_exports_each_size_once_and_measures_both(cached_model, toy_dataset, tmp_path, capsys, monkeypatch):
    import shutil

    from rtd_edge.benchmarks import sizes

    monkeypatch.setenv("RTD_EDGE_AUTO", "rule")   # auto's measurement is test_backends'; here it would time 4 graphs

    checkpoint = cached_model.with_suffix(".pt")   # a 64x64 network, exported at 64 as cached_model
    at_64 = tmp_path / "float" / "64" / "model.onnx"
    at_64.parent.mkdir(parents=True)
    for path, copy in zip((cached_model, *contract.goal_cache_paths(cached_model)),
                          (at_64, *contract.goal_cache_paths(at_64))):
        shutil.copy(path, copy)   # this checkpoint's export at 64, there already: reused; 96 is exported
    # float graphs: the bundle layout's int8 calibration is the bundle fixture's to test
    args = [str(checkpoint), str(toy_dataset), "--work", str(tmp_path), "--sizes", "64", "96", "--runs", "2",
            "--layout", "float", "--json", str(tmp_path / "sizes.json")]
    assert sizes.main(args) == 0
    printed, log = capsys.readouterr()
    assert "| 64x64 |" in printed and "| 96x96 |" in printed
    assert f"exporting {checkpoint} at 96x96" in log and "at 64x64" not in log
    report = json.loads((tmp_path / "sizes.json").read_text())
    assert set(report["accuracy"]) == {"64", "96"}
    assert {tuple(r["input_size"]) for r in report["latency"]} == {(64, 64), (96, 96)}
    assert any(r["goal_cached"] for r in report["latency"])
    exported = tmp_path / "float" / "96" / "model.onnx"
    info = open_detector(exported, backend="onnxruntime").info
    assert info.input_size == (96, 96) and info.precision == "float32"
    stamps = [path.stat().st_mtime_ns for path in (at_64, exported)]
    assert sizes.main([*args[:5], "96", "--layout", "float", "--measure", "accuracy"]) == 0   # the export is reused
    assert [path.stat().st_mtime_ns for path in (at_64, exported)] == stamps


def test_the_weight_map_rebuilds_the_checkpoint_bit_for_bit(bundle):
    """No .pt beside a bundle: its weight map and goal-caching graphs give back the exported weights."""
    from rtd_edge.network.weight_map import state_sha256
    from rtd_edge.network.checkpoint import load_checkpoint

    out, checkpoint = bundle
    source = load_checkpoint(checkpoint)
    rebuilt = load_checkpoint(out.with_suffix(".weights.json"))
    assert model_files.model_kind(out.with_suffix(".weights.json")) == model_files.CHECKPOINT
    assert sorted(rebuilt.state_dict) == sorted(source.state_dict)
    assert all(torch.equal(rebuilt.state_dict[k].float(), v.float()) for k, v in source.state_dict.items())
    assert state_sha256(rebuilt.state_dict) == state_sha256(source.state_dict)
    assert rebuilt.config == source.config


def test_a_weight_map_refuses_graphs_it_was_not_made_with(bundle, other_cached_model, tmp_path, capsys):
    import shutil

    out, _ = bundle
    copy = tmp_path / "tiny.onnx"
    for path in (out, *contract.goal_cache_paths(out), out.with_suffix(".weights.json")):
        shutil.copy(path, tmp_path / path.name)
    weight_map = copy.with_suffix(".weights.json")
    shutil.copy(other_cached_model.with_suffix(".detect.onnx"), tmp_path / "tiny.detect.onnx")   # another export
    assert rtd_edge.cli.main(["info", str(weight_map)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "tiny.detect.onnx is not the graph this weight map was made with" in err, err
    (tmp_path / "tiny.goal.onnx").unlink()
    assert rtd_edge.cli.main(["export", str(weight_map), "-o", str(tmp_path / "m.onnx")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "its graph tiny.goal.onnx is missing" in err, err
    weight_map.write_text(weight_map.read_text()[:200])
    assert rtd_edge.cli.main(["info", str(weight_map)]) == 2
    assert "unreadable weight map" in capsys.readouterr().err
    assert not (tmp_path / "m.onnx").exists()


def test_a_weight_map_naming_other_tensors_is_refused_before_any_is_copied(bundle, tmp_path, capsys, monkeypatch):
    """600 extra located keys took 2.96 GB (a float32 copy each) before the strict load refused them, naming none."""
    import json
    import shutil

    import rtd_edge.network.weight_map as bundle_weights

    out, _ = bundle
    for path in (out, *contract.goal_cache_paths(out), out.with_suffix(".weights.json")):
        shutil.copy(path, tmp_path / path.name)
    weight_map = tmp_path / "tiny.weights.json"
    original = json.loads(weight_map.read_text())
    copied = []
    monkeypatch.setattr(bundle_weights, "_float32_view", lambda init: copied.append(init.name))
    first_located = next(iter(original["located"]))
    for change, problem in [
        (lambda m: m["located"].update({f"extra.{i}": m["located"][first_located] for i in range(600)}),
         "unexpected key 'extra.0' and 599 more"),
        (lambda m: m["located"].pop(first_located), f"missing key {first_located!r}"),
    ]:
        damaged = json.loads(json.dumps(original))
        change(damaged)
        weight_map.write_text(json.dumps(damaged))
        assert rtd_edge.cli.main(["info", str(weight_map)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"malformed weight map ({problem})" in err, err
    assert copied == []
    key, entry = next(iter(original["stored"].items()))   # a tensor of the right size, in another shape
    damaged = json.loads(json.dumps(original))
    damaged["stored"][key]["shape"] = [*entry["shape"], 1]
    weight_map.write_text(json.dumps(damaged))
    monkeypatch.undo()
    assert rtd_edge.cli.main(["info", str(weight_map)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert f"malformed weight map (key {key!r} has shape {[*entry['shape'], 1]}, the network needs {entry['shape']})" in err


@pytest.mark.parametrize("name", ["small", "paper"])
def test_each_bundled_model_is_its_checkpoint(name):
    """The bundled weight map rebuilds a network that computes what the bundle's float graphs compute."""
    from rtd_edge.network.checkpoint import load_model
    from rtd_edge.export.verify import MAX_LOGIT_DIFF, verification_pairs
    from rtd_edge.runtime.backends.onnxruntime import open_session, session_goal_cache

    model = load_model(model_files.checkpoint_path(name))
    goal, current = verification_pairs(tuple(model.cfg.input_size), random_pairs=0)["fixture"]
    with torch.no_grad():
        expected = model(torch.from_numpy(np.concatenate([goal, current], 1))).numpy()
    graphs = contract.goal_cache_paths(model_files.bundled_model_path(name))
    cache = session_goal_cache(*(open_session(p) for p in graphs))
    logits = cache.logits(cache.goal_lane({contract.INPUT_NAMES[0]: goal}), contract.INPUT_NAMES[1], current)
    assert np.abs(logits - expected).max() <= MAX_LOGIT_DIFF


def test_float16_storage_converts_only_the_weights_it_holds_exactly(tmp_path):
    import numpy as np
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from rtd_edge.export.bundle import float16_storage

    exact = np.full((4, 8), 0.5, np.float32)              # float16 holds it
    folded = np.full((4, 8), 0.1, np.float32)             # float16 does not (e.g. BatchNorm folded into a conv)
    graph = helper.make_graph(
        [helper.make_node("Add", ["x", "exact"], ["y"]), helper.make_node("Add", ["y", "folded"], ["z"])], "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [4, 8])],
        [helper.make_tensor_value_info("z", TensorProto.FLOAT, [4, 8])],
        [numpy_helper.from_array(exact, "exact"), numpy_helper.from_array(folded, "folded")])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), tmp_path / "m.onnx")
    assert float16_storage(tmp_path / "m.onnx", tmp_path / "h.onnx") == 1
    stored = {i.name: i.data_type for i in onnx.load(tmp_path / "h.onnx").graph.initializer}
    assert stored == {"exact_float16": TensorProto.FLOAT16, "folded": TensorProto.FLOAT}
