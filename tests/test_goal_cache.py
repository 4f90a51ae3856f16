"""Goal caching: the goal lane as its own graph; detect(goal features, current) equals detect(goal, current)."""

import shutil

import numpy as np
import pytest
import torch

import rtd_edge.cli
from rtd_edge.checkpoint import save_checkpoint
from rtd_edge.errors import InputError
from rtd_edge.model import RTDNet
from rtd_edge.runtime import Detector
from test_model import tiny


@pytest.fixture(scope="module")
def cached_model(tmp_path_factory):
    torch.manual_seed(1)
    folder = tmp_path_factory.mktemp("goal_cache")
    save_checkpoint(folder / "tiny.pt", RTDNet(tiny("paper")))
    assert rtd_edge.cli.main(["export", str(folder / "tiny.pt"), "-o", str(folder / "tiny.onnx"),
                              "--goal-cache"]) == 0
    return folder / "tiny.onnx"


def test_export_writes_both_graphs(cached_model):
    assert cached_model.with_suffix(".goal.onnx").is_file() and cached_model.with_suffix(".detect.onnx").is_file()


def test_cached_goal_gives_the_same_detection(cached_model, scene):
    goal, current, _ = scene
    detector = Detector(cached_model)
    assert detector.caches_goals
    features = detector.encode_goal(goal)
    direct, cached = detector.detect(goal, current), detector.detect(features, current)
    assert np.abs(direct.probability - cached.probability).max() < 1e-5
    assert np.array_equal(direct.mask, cached.mask)
    assert len(features.maps) == 4


def test_without_the_graphs_encoding_a_goal_is_refused(cached_model, tmp_path, scene):
    alone = tmp_path / "alone.onnx"
    shutil.copy(cached_model, alone)
    detector = Detector(alone)
    assert not detector.caches_goals
    with pytest.raises(InputError, match="export with --goal-cache"):
        detector.encode_goal(scene[0])


def test_graphs_of_another_checkpoint_are_refused(cached_model, tmp_path):
    other = tmp_path / "other.pt"
    save_checkpoint(other, RTDNet(tiny("paper")))
    assert rtd_edge.cli.main(["export", str(other), "-o", str(tmp_path / "m.onnx"), "--goal-cache"]) == 0
    shutil.copy(cached_model, tmp_path / "m.onnx")      # the pair model of one checkpoint, lanes of another
    with pytest.raises(InputError, match="another checkpoint"):
        Detector(tmp_path / "m.onnx")


def test_features_of_one_model_do_not_feed_another(cached_model, tmp_path, scene):
    copy = tmp_path / "copy.onnx"
    for suffix in (".onnx", ".goal.onnx", ".detect.onnx"):
        shutil.copy(cached_model.with_suffix(suffix), copy.with_suffix(suffix))
    features = Detector(cached_model).encode_goal(scene[0])
    with pytest.raises(InputError, match="do not fit"):
        Detector(copy).detect(features, scene[1])
