"""Every backend takes the images' pixels (Detector.prepare) and normalizes them as the contract says, OpenVINO
inside its graphs: each backend's logits are those of its graphs run as exported on the numpy-normalized input,
bit for bit at the contract's scale of every rtd-edge export (1/128). In float32, asked for: on a CPU with native
bfloat16 (AMX, AVX512-BF16) OpenVINO's --precision auto is bfloat16, which is not exact."""

import json

import cv2
import numpy as np
import pytest

from helpers import contract_metadata
from rtd_edge.model import contract
from rtd_edge.model.files import bundled_models
from rtd_edge.runtime import open_detector
from rtd_edge.runtime.backends.onnxruntime import open_session
from rtd_edge.runtime.images import pixels, preprocess
from rtd_edge.model.contract import REFERENCE

GOAL, CURRENT = (cv2.imread(str(p), cv2.IMREAD_COLOR) for p in contract.reference_pair())


def as_exported(backend: str, path):
    """{inputs} -> {outputs} of the ONNX file ``path`` taking the contract's float input, on ``backend``."""
    if backend == "onnxruntime":
        session = open_session(path, threads=1)
        names = [o.name for o in session.get_outputs()]
        return lambda feeds: dict(zip(names, session.run(names, feeds)))
    from rtd_edge.runtime.backends.openvino import _read, shared_core

    core = shared_core()
    config = {"INFERENCE_PRECISION_HINT": "f32", "INFERENCE_NUM_THREADS": 1}
    request = core.compile_model(_read(core, path)[0], "CPU", config).create_infer_request()
    return lambda feeds: {port.get_any_name(): value for port, value in request.infer(feeds).items()}


# ONNX Runtime normalizes in numpy for every model alike: one model shows it; OpenVINO's graphs differ by model
@pytest.mark.parametrize("name, backend", [("small", "onnxruntime"), ("small", "openvino"), ("paper", "openvino")])
def test_bundled_logits_are_those_of_the_graphs_as_exported(name, backend):
    path = bundled_models()[name]
    goal_path, detect_path = contract.goal_cache_paths(path)
    detector = open_detector(name, threads=1, backend=backend, precision="float32")
    goal, current = preprocess(GOAL, detector.info), preprocess(CURRENT, detector.info)
    maps = as_exported(backend, goal_path)({"goal": goal})
    expected_cached = as_exported(backend, detect_path)({**maps, "current": current})["logits"]
    assert np.array_equal(detector.logits(detector.encode_goal(GOAL), detector.prepare(CURRENT)), expected_cached)
    pair = detector.logits(detector.prepare(GOAL), detector.prepare(CURRENT))
    if backend == "openvino" and name == "paper":   # OpenVINO answers the int8 bundle's pairs chained
        assert np.array_equal(pair, expected_cached)
    else:
        assert np.array_equal(pair, as_exported(backend, path)({"goal": goal, "current": current})["logits"])


@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
def test_another_normalization_and_colour_order_are_the_graphs(backend, make_model):
    """A model whose contract says RGB and another scale and offset: the backend's graph computes them."""
    path = make_model(graph="channel0", metadata=contract_metadata(overrides={
        "color_order": "RGB", "normalization": json.dumps({"scale": 0.02, "offset": -2.5})}))
    detector = open_detector(path, threads=1, backend=backend, precision="float32")
    rng = np.random.default_rng(5)
    goal, current = (rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for _ in range(2))
    assert np.array_equal(detector.prepare(current)[0], current[:, :, ::-1])
    expected = as_exported(backend, path)({"goal": preprocess(goal, detector.info),
                                           "current": preprocess(current, detector.info)})["logits"]
    got = detector.logits(detector.prepare(goal), detector.prepare(current))
    # the change logit is the current image's first input channel: red, normalized as the contract says
    red = current[:, :, 2].astype(np.float32) * np.float32(0.02) + np.float32(-2.5)
    if backend == "onnxruntime":
        assert np.array_equal(got, expected) and np.array_equal(got[0, 1], red)
    else:   # OpenVINO fuses the multiply and the add: one rounding, not two, where the scale is no power of two
        one_rounding = np.spacing(np.float32(255 * 0.02))   # of the largest product
        np.testing.assert_allclose(got, expected, rtol=0, atol=one_rounding)
        np.testing.assert_allclose(got[0, 1], red, rtol=0, atol=one_rounding)
        assert not np.array_equal(got, expected)   # so the bundled models' exactness rests on their scale, 1/128


def test_pixels_are_resized_bytes_in_the_models_colour_order():
    image = np.random.default_rng(6).integers(0, 256, (301, 517, 3), dtype=np.uint8)
    got = pixels(image, REFERENCE)
    assert got.dtype == np.uint8 and got.shape == (1, 256, 256, 3) and got.flags.c_contiguous
    assert np.array_equal(got[0], cv2.resize(image, (256, 256), interpolation=cv2.INTER_AREA))
    assert np.array_equal(preprocess(image, REFERENCE), (got.astype(np.float32) / 128 - 1).transpose(0, 3, 1, 2))


def test_the_torch_backend_normalizes_the_pixels_as_the_contract_says(tiny_checkpoint):
    import torch

    from rtd_edge.network.checkpoint import load_model

    detector = open_detector(tiny_checkpoint, threads=1, backend="torch")
    goal, current = preprocess(GOAL, detector.info), preprocess(CURRENT, detector.info)
    with torch.inference_mode():
        expected = load_model(tiny_checkpoint)(torch.from_numpy(np.concatenate([goal, current], 1))).numpy()
    assert np.array_equal(detector.logits(detector.prepare(GOAL), detector.prepare(CURRENT)), expected)
