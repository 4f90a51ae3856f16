"""ONNX export of the reference network: operators, contract metadata, verification, and parity in the runtime."""

import contextlib
import io
import json
import subprocess
import sys
from collections import Counter

import cv2
import numpy as np
import onnx
import pytest
import torch

import rtd_edge.cli
from reference_fixture import CURRENT, EXPECTED_LOGITS, GOAL
from rtd_edge.model import contract
from rtd_edge.network.checkpoint import load_model
from rtd_edge.files.inputs import sha256_of
from rtd_edge.errors import InputError, RuntimeFailure
from rtd_edge.export import onnx_export
from rtd_edge.export.verify import MAX_LOGIT_DIFF

pytestmark = pytest.mark.slow   # the slow tier: pytest --slow, scripts/test.sh

# What a portable runtime (onnxruntime, OpenVINO, TensorRT) runs natively; nothing custom or contrib.
PORTABLE_OPS = {
    "Add", "BatchNormalization", "Concat", "Conv", "Div", "Erf", "Expand", "Gather", "GatherElements",
    "LayerNormalization", "LeakyRelu", "MatMul", "Mul", "Pad", "Relu", "Reshape", "Resize", "Slice",
    "Softmax", "Split", "Sub", "Transpose", "Gelu", "Constant", "Squeeze", "Unsqueeze", "Where", "Not",
    "And", "GreaterOrEqual", "Less",   # the correlation index, built from aranges, folded by ORT at load
    "Cast",                            # the merged-heads block-diagonal mask, bool -> float
}


@pytest.fixture(scope="module")
def exported(authors_checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "fixture.onnx"
    report = onnx_export.export_onnx(authors_checkpoint, out)
    return out, report


def test_export_verifies_against_pytorch(exported):
    _, report = exported
    assert [c.name for c in report.checks] == ["fixture", "random0", "random1", "random2"]
    for check in report.checks:
        assert check.max_abs_diff <= 1e-4 and check.mask_agreement >= 0.9999


def test_graph_uses_portable_ops_and_static_shapes(exported):
    path, _ = exported
    model = onnx.load(str(path))
    ops = Counter(n.op_type for n in model.graph.node)
    assert set(ops) <= PORTABLE_OPS, set(ops) - PORTABLE_OPS
    assert "Einsum" not in ops and all(n.domain in ("", "ai.onnx") for n in model.graph.node)
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
    dims = {i.name: [d.dim_value for d in i.type.tensor_type.shape.dim] for i in model.graph.input}
    assert dims == {"goal": [1, 3, 256, 256], "current": [1, 3, 256, 256]}
    out = model.graph.output[0]
    assert out.name == "logits" and [d.dim_value for d in out.type.tensor_type.shape.dim] == [1, 2, 256, 256]


def test_metadata_records_contract_and_provenance(exported, authors_checkpoint):
    path, _ = exported
    meta = {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
    assert meta["rtd_edge.color_order"] == "BGR"
    assert json.loads(meta["rtd_edge.normalization"]) == {"scale": 1 / 128, "offset": -1.0}
    assert json.loads(meta["rtd_edge.input_size"]) == [256, 256]
    assert meta["rtd_edge.changed_class"] == "1"
    assert json.loads(meta["rtd_edge.config"])["embed_dims"] == [64, 128, 320, 512]
    assert meta["rtd_edge.source_sha256"] == sha256_of(authors_checkpoint)


def test_failed_verification_writes_nothing(cached_model, tmp_path, monkeypatch):
    out = tmp_path / "bad.onnx"
    out.write_bytes(b"the previous model")
    broken = onnx_export.compare

    def disagreeing(name, reference, candidate, tolerance):
        return broken(name, reference, candidate + 1e-3, tolerance)   # a graph 1e-3 off must be refused

    def traced_before(model, opset, name):   # the checkpoint's pair graph as exported before: no second trace
        return onnx_export.TracedGraphs(onnx.load(str(cached_model)), features=[])

    monkeypatch.setattr(onnx_export, "compare", disagreeing)
    monkeypatch.setattr(onnx_export, "trace_graph", traced_before)
    with pytest.raises(RuntimeFailure, match="disagrees with PyTorch"):
        onnx_export.export_onnx(cached_model.with_suffix(".pt"), out, random_pairs=0)
    assert out.read_bytes() == b"the previous model"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.onnx"]


def test_old_opset_is_refused(authors_checkpoint, tmp_path):
    with pytest.raises(InputError, match="opset 18 or newer"):
        onnx_export.export_onnx(authors_checkpoint, tmp_path / "m.onnx", opset=16)


def test_runtime_without_torch_reproduces_the_reference(exported, tmp_path, torch_blocked_env):
    """Torch-free `rtd-edge infer --probs` on the fixture pair = reference softmax."""
    path, _ = exported
    probs, mask = tmp_path / "p.npy", tmp_path / "mask.png"
    # On ONNX Runtime: auto may run OpenVINO in bfloat16 on an AMX CPU, which is not exact by design.
    done = subprocess.run([sys.executable, "-m", "rtd_edge", "infer", str(GOAL), str(CURRENT), "--model", str(path),
                           "--probs", str(probs), "-o", str(mask), "--backend", "onnxruntime", "--min-area", "0",
                           "--min-difference", "0"],   # the network's own argmax, every region kept
                          env=torch_blocked_env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    logits = np.load(EXPECTED_LOGITS)[0].astype(np.float64)
    expected = np.exp(logits[1]) / np.exp(logits).sum(0)
    got = np.load(probs)
    assert got.dtype == np.float32 and got.shape == (256, 256)
    assert np.abs(got - expected).max() <= 1e-4
    import cv2

    assert np.array_equal(cv2.imread(str(mask), cv2.IMREAD_UNCHANGED) == 255, logits[1] > logits[0])


@pytest.fixture(scope="module")
def exported_160(tiny_checkpoint):
    """`rtd-edge export tiny.pt --size 160 --goal-cache`: (model path, what it printed)."""
    out = tiny_checkpoint.with_name("tiny160.onnx")
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = rtd_edge.cli.main(["export", str(tiny_checkpoint), "-o", str(out), "--size", "160", "--goal-cache"])
    assert code == 0
    return out, printed.getvalue()


def test_export_at_another_size_says_it_everywhere(exported_160):
    path, printed = exported_160
    assert f"wrote {path} (160x160, verified against PyTorch on 4 pairs)" in printed.splitlines()
    for graph in (path, *contract.goal_cache_paths(path)):   # the goal-caching graphs too
        model = onnx.load(str(graph))
        images = {i.name: [d.dim_value for d in i.type.tensor_type.shape.dim] for i in model.graph.input
                  if i.name in contract.INPUT_NAMES}
        assert images and all(shape == [1, 3, 160, 160] for shape in images.values()), graph
        meta = {p.key: p.value for p in model.metadata_props}
        assert json.loads(meta["rtd_edge.input_size"]) == [160, 160]
        assert json.loads(meta["rtd_edge.config"])["input_size"] == [160, 160]


def test_runtime_runs_the_sized_export_as_pytorch_does(exported_160, tiny_checkpoint):
    """The torch-free runtime resizes any image to 160 x 160; its logits are PyTorch's on the same input."""
    from rtd_edge.runtime import open_detector
    from rtd_edge.runtime.images import preprocess

    path, _ = exported_160
    detector = open_detector(path, backend="onnxruntime")
    model = load_model(tiny_checkpoint)   # the checkpoint's own weights, run at 160
    goal, current = (cv2.imread(str(p), cv2.IMREAD_COLOR) for p in (GOAL, CURRENT))
    wide = tuple(cv2.resize(image, (300, 180), interpolation=cv2.INTER_AREA) for image in (goal, current))
    for g, c in ((goal, current), wide):
        g_x, c_x = preprocess(g, detector.info), preprocess(c, detector.info)
        assert g_x.shape == c_x.shape == (1, 3, 160, 160)
        with torch.no_grad():
            expected = model(torch.from_numpy(np.concatenate([g_x, c_x], 1))).numpy()
        assert np.abs(detector.logits(detector.prepare(g), detector.prepare(c)) - expected).max() <= MAX_LOGIT_DIFF
        assert np.abs(detector.logits(detector.encode_goal(g), detector.prepare(c)) - expected).max() <= MAX_LOGIT_DIFF
        assert detector.detect(g, c).mask.shape == c.shape[:2]


@pytest.mark.parametrize("size", ["100", "0"])
def test_a_size_the_network_cannot_take_is_a_usage_error(size, tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "m.onnx"
    assert rtd_edge.cli.main(["export", str(tiny_checkpoint), "-o", str(out), "--size", size]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and f"--size {size}:" in err
    assert not out.exists()
