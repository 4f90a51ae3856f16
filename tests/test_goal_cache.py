"""Goal caching: the goal lane as its own graph; detect(goal features, current) equals detect(goal, current)."""

import shutil

import numpy as np
import pytest

from rtd_edge.errors import InputError
from rtd_edge.runtime import open_detector


def test_export_writes_both_graphs(cached_model):
    assert cached_model.with_suffix(".goal.onnx").is_file() and cached_model.with_suffix(".detect.onnx").is_file()


def test_cached_goal_gives_the_same_detection(cached_model, scene):
    goal, current, _ = scene
    detector = open_detector(cached_model, backend="onnxruntime")
    assert detector.caches_goals
    features = detector.encode_goal(goal)
    direct, cached = detector.detect(goal, current), detector.detect(features, current)
    assert np.abs(direct.probability - cached.probability).max() < 1e-5
    assert np.array_equal(direct.mask, cached.mask)
    assert len(features.maps) == 4


def test_without_the_graphs_encoding_a_goal_is_refused(cached_model, tmp_path, scene):
    alone = tmp_path / "alone.onnx"
    shutil.copy(cached_model, alone)
    detector = open_detector(alone, backend="onnxruntime")
    assert not detector.caches_goals
    with pytest.raises(InputError, match="export with --goal-cache"):
        detector.encode_goal(scene[0])


def test_graphs_of_another_checkpoint_are_refused(cached_model, other_cached_model, tmp_path):
    copy_model(other_cached_model, tmp_path / "m.onnx")
    shutil.copy(cached_model, tmp_path / "m.onnx")      # the pair model of one checkpoint, lanes of another
    with pytest.raises(InputError, match="another checkpoint"):
        open_detector(tmp_path / "m.onnx", backend="onnxruntime")


def copy_model(source, target):
    for suffix in (".onnx", ".goal.onnx", ".detect.onnx"):
        shutil.copy(source.with_suffix(suffix), target.with_suffix(suffix))


def test_features_are_matched_to_the_model_by_content_not_by_path(cached_model, other_cached_model, tmp_path, scene,
                                                                  monkeypatch):
    # Model A's features, then model B copied over A's files and opened under the same path: refused.
    a = tmp_path / "a.onnx"
    copy_model(cached_model, a)
    features = open_detector(a, backend="onnxruntime").encode_goal(scene[0])
    copy_model(other_cached_model, a)
    with pytest.raises(InputError, match="do not fit"):
        open_detector(a, backend="onnxruntime").detect(features, scene[1])
    # The same model again, by a relative path from elsewhere: its own features fit.
    copy_model(cached_model, a)
    monkeypatch.chdir(tmp_path)
    relative = open_detector("a.onnx", backend="onnxruntime")
    assert np.array_equal(relative.detect(features, scene[1]).mask, open_detector(cached_model, backend="onnxruntime").detect(*scene[:2]).mask)


def test_goal_graphs_of_another_input_size_are_refused(cached_model, tmp_path):
    # The same checkpoint's goal-caching graphs, as exported at 32 x 32, beside its 64 x 64 pair model:
    # their metadata says so (what the check reads), sealed again as an export seals it.
    import onnx

    from rtd_edge.model import contract
    from rtd_edge.model.digest import write_sealed

    smaller = tmp_path / "m.onnx"
    copy_model(cached_model, smaller)
    for graph in contract.goal_cache_paths(smaller):
        model = onnx.load(str(graph))
        props = {p.key: p.value for p in model.metadata_props}
        assert props[contract.PREFIX + "input_size"] == "[64, 64]"
        contract.set_metadata_props(model, {**props, contract.PREFIX + "input_size": "[32, 32]"})
        write_sealed(model, graph)
    with pytest.raises(InputError, match="another input size"):
        open_detector(smaller, backend="onnxruntime")


@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
def test_a_detail_network_caches_its_detail_map_too(scene, backend):
    from rtd_edge.runtime import open_detector

    goal, current, _ = scene
    detector = open_detector("small", backend=backend, precision="float32")   # the bundled edge network
    features = detector.encode_goal(goal)
    assert len(features.maps) == 5 and features.maps[4].shape[-2:] == (64, 64)   # 256 x 256 at stride 4
    direct, cached = detector.detect(goal, current), detector.detect(features, current)
    assert np.abs(direct.probability - cached.probability).max() < 1e-4


@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
def test_a_config_nested_past_the_stack_beside_goal_caching_graphs_is_one_line(tmp_path, backend):
    from helpers import build_goal_cache, build_model, contract_metadata

    deep = "[" * 100_000 + "]" * 100_000   # JSON that Python's parser cannot descend
    model = build_model(tmp_path / "m.onnx", metadata=contract_metadata(overrides={"config": deep}))
    build_goal_cache(model)
    with pytest.raises(InputError, match="its metadata's config is not a JSON object"):
        open_detector(model, backend=backend, precision="float32")
