"""CSCDNet, the paper's comparison (rtd_edge/network/cscdnet.py): the authors' layers, its correlation on large
maps, and a network like the others: it trains, evaluates, exports and runs on every backend."""

import json

import cv2
import numpy as np
import pytest
import torch

import rtd_edge.cli
from rtd_edge.model import contract
from rtd_edge.model.config import VARIANTS, RTDConfig
from rtd_edge.network import CSCDNet, RTDNet, build_network
from rtd_edge.network import correlation as correlation_module
from rtd_edge.network.correlation import Correlation
from rtd_edge.runtime import open_detector


def test_the_authors_layers_at_their_widths():
    """kensakurada/sscdnet, cscdnet.py: ResNet-18 lanes with two 1024-channel convs; the decoder's inputs."""
    model = build_network(RTDConfig.for_variant("cscdnet"))
    assert isinstance(model, CSCDNet)
    maps = model.encode_goal(torch.zeros(1, 3, 256, 256))
    assert [tuple(m.shape[1:]) for m in maps] == [(64, 128, 128), (64, 64, 64), (128, 32, 32), (256, 16, 16),
                                                  (512, 8, 8), (1024, 4, 4)]
    weights = model.state_dict()
    assert weights["decoder.top.0.weight"].shape == (1024, 2048, 3, 3)              # dec_conv6
    assert weights["decoder.res5.conv2.weight"].shape == (512, 512 + 1024, 3, 3)   # dec_res4_2, skip2 1024
    assert weights["decoder.res3.conv1.weight"].shape == (128, 128 + 256 + 441, 3, 3)   # dec_res2_2, corr
    assert weights["decoder.fuse1.weight"].shape == (64, 192 + 441, 7, 7)          # dec_conv1
    assert "decoder.fuse1.bias" not in weights and "encoder_goal.top.0.bias" in weights
    assert not any(k.startswith("encoder_goal.") and k.replace("_goal", "_current") not in weights for k in weights)
    assert model(torch.zeros(1, 6, 256, 256)).shape == (1, 2, 256, 256)


def test_configs_are_refused_by_the_other_network():
    with pytest.raises(ValueError, match="no RTDNet's"):
        RTDNet(RTDConfig.for_variant("cscdnet"))
    with pytest.raises(ValueError, match="no CSCDNet's"):
        CSCDNet(RTDConfig())
    with pytest.raises(ValueError, match="multiple of 64 for cscdnet"):
        RTDConfig.for_variant("cscdnet", input_size=(96, 96))
    with pytest.raises(ValueError, match="architecture must be one of"):
        RTDConfig(architecture="unet")


def test_the_correlation_of_large_maps_by_shifts_is_the_matrix_products(monkeypatch):
    torch.manual_seed(0)
    a, b = torch.randn(2, 5, 66, 63, dtype=torch.float64), torch.randn(2, 5, 66, 63, dtype=torch.float64)
    corr = Correlation(max_displacement=20, stride=2, negative_slope=0.1)
    by_shifts = corr(a, b)                     # more positions than GRAM_MAX_POSITIONS
    monkeypatch.setattr(correlation_module, "GRAM_MAX_POSITIONS", 66 * 63)
    assert torch.allclose(by_shifts, corr(a, b), atol=1e-12, rtol=0)


def test_it_trains_and_evaluates_as_a_variant(toy_dataset, tmp_path, monkeypatch):
    monkeypatch.setitem(VARIANTS, "cscdnet", {**VARIANTS["cscdnet"], "cscdnet_width": 8})   # narrow: quick
    out = tmp_path / "run"
    assert rtd_edge.cli.main(["train", "--data", str(toy_dataset), "--out", str(out), "--variant", "cscdnet",
                              "--size", "64", "--epochs", "1", "--batch-size", "2", "--val-batch-size", "2",
                              "--workers", "0"]) == 0
    report = tmp_path / "eval.json"
    assert rtd_edge.cli.main(["eval", "--model", str(out / "best.pt"), "--data", str(toy_dataset),
                              "--json", str(report)]) == 0
    scores = json.loads(report.read_text())["model"]
    assert 0 <= scores["miou"] <= 100 and 0 <= scores["f1"] <= 100


def test_it_exports_and_runs_on_every_backend(tiny_cscdnet_checkpoint, tmp_path):
    model = tmp_path / "cscdnet.onnx"
    assert rtd_edge.cli.main(["export", str(tiny_cscdnet_checkpoint), "-o", str(model), "--goal-cache"]) == 0
    goal, current = (cv2.imread(str(p), cv2.IMREAD_COLOR) for p in contract.reference_pair())
    with torch.inference_mode():
        from rtd_edge.network.checkpoint import load_model
        from rtd_edge.runtime.images import preprocess

        net = load_model(tiny_cscdnet_checkpoint)
        info = open_detector(model, threads=1, backend="onnxruntime").info
        expected = net(torch.from_numpy(np.concatenate([preprocess(goal, info), preprocess(current, info)], 1)))
    for backend in ("onnxruntime", "openvino"):
        detector = open_detector(model, threads=1, backend=backend, precision="float32")
        assert detector.caches_goals
        pair = detector.logits(detector.prepare(goal), detector.prepare(current))
        cached = detector.logits(detector.encode_goal(goal), detector.prepare(current))
        for logits in (pair, cached):
            assert np.abs(logits - expected.numpy()).max() <= 1e-4, backend
        assert detector.detect(goal, current).mask.shape == current.shape[:2]


def test_its_export_is_held_to_its_own_tolerance():
    """Its wide convolutions round differently in another summation order: 2e-4 passes for it, not for RTDNet."""
    import numpy as np

    from helpers import tiny
    from rtd_edge.export.verify import MAX_LOGIT_DIFF, compare, logit_tolerance
    from rtd_edge.network import CSCDNet, RTDNet

    reference = np.zeros((1, 2, 4, 4), np.float32)
    reference[:, 1] = 1.0
    candidate = reference + 2e-4
    assert compare("x", reference, candidate, logit_tolerance(CSCDNet(tiny("cscdnet")))).passed
    assert not compare("x", reference, candidate, logit_tolerance(RTDNet(tiny("paper")))).passed
    assert logit_tolerance(RTDNet(tiny("paper"))) == MAX_LOGIT_DIFF
