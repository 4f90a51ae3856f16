"""Int8 export: calibrated on dataset pairs, checked on another split, refused under the agreement floor."""

import dataclasses
import json

import onnx
import pytest

import rtd_edge.cli
from rtd_edge.errors import InputError, RuntimeFailure
from rtd_edge.export import quantize
from rtd_edge.model.contract import REFERENCE


def test_int8_model_is_calibrated_checked_and_labelled(cached_model, toy_dataset, tmp_path):
    from rtd_edge.runtime import open_detector

    out = tmp_path / "tiny.int8.onnx"
    info = open_detector(cached_model, backend="onnxruntime").info
    report = quantize.quantize_int8(cached_model, out, toy_dataset, info, calib_samples=4, check_samples=2)
    assert report.agreement >= quantize.MIN_AGREEMENT
    model = onnx.load(str(out))
    ops = {n.op_type for n in model.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["rtd_edge.precision"] == "int8"
    assert json.loads(meta["rtd_edge.int8"])["calibration"] == "train/ x4"   # calibration split != check split
    assert open_detector(out, backend="onnxruntime").info.precision == "int8"


def test_int8_under_the_floor_writes_nothing(cached_model, toy_dataset, tmp_path, monkeypatch):
    from rtd_edge.runtime import open_detector

    monkeypatch.setattr(quantize, "MIN_AGREEMENT", 1.01)       # no model can agree on 101 % of pixels
    monkeypatch.setattr(quantize, "EXCLUSION_ROUNDS", (0, 2))
    out = tmp_path / "never.int8.onnx"
    info = open_detector(cached_model, backend="onnxruntime").info
    with pytest.raises(RuntimeFailure, match="stays under"):
        quantize.quantize_int8(cached_model, out, toy_dataset, info, calib_samples=2, check_samples=2)
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_int8_without_calibration_data_is_a_usage_error(cached_model, tmp_path, capsys):
    checkpoint = cached_model.with_suffix(".pt")
    assert rtd_edge.cli.main(["export", str(checkpoint), "-o", str(tmp_path / "m.onnx"), "--int8"]) == 2
    assert "--int8 needs --calib" in capsys.readouterr().err


def test_calibration_pairs_come_at_the_models_input_size(toy_dataset):
    """The dataset's 256 x 256 pairs are resized to what the graph takes (an `export --size 160`)."""
    info = dataclasses.replace(REFERENCE, input_size=(160, 160))
    _, feeds = quantize.split_pairs(toy_dataset, quantize.CALIBRATION_SPLITS, 2, info)
    assert [x.shape for feed in feeds for x in feed.values()] == [(1, 3, 160, 160)] * 4


def test_a_lone_train_split_asks_for_a_second_one_to_check_against(tmp_path):
    from helpers import write_toy_split

    write_toy_split(tmp_path / "data" / "train", 2, seed=0)
    with pytest.raises(InputError) as err:
        quantize.check_calibration_data(tmp_path / "data")
    assert str(err.value).endswith("int8 calibrates on train/ and needs another split (valid/ or test/) to check the "
                                   "int8 model against the float one on pairs it was not calibrated on")
