"""The OpenVINO backend: the same ONNX file, the same pipeline, the same masks in float32."""

import os
import subprocess
import sys

import numpy as np
import pytest

import rtd_edge.cli
from rtd_edge.errors import InputError
from rtd_edge.runtime import open_detector


def test_float32_matches_onnxruntime(tiny_model, scene):
    goal, current, boxes = scene
    ours, reference = open_detector(tiny_model, 1, "openvino", "float32"), open_detector(tiny_model, threads=1, backend="onnxruntime")
    a, b = ours.detect(goal, current), reference.detect(goal, current)
    assert np.abs(a.probability - b.probability).max() < 1e-5
    assert np.array_equal(a.mask, b.mask)
    assert [r.bbox for r in a.regions] == [tuple(b) for b in boxes]
    assert ours.info == reference.info


def test_goal_caching_matches_the_pair_graph_and_onnxruntime(cached_model, scene):  # noqa: F811
    goal, current, _ = scene
    ours, reference = open_detector(cached_model, 1, "openvino", "float32"), open_detector(cached_model, threads=1, backend="onnxruntime")
    assert ours.caches_goals
    direct, cached = ours.detect(goal, current), ours.detect(ours.encode_goal(goal), current)
    onnxruntime_cached = reference.detect(reference.encode_goal(goal), current)
    for other in (direct, onnxruntime_cached):
        assert np.abs(cached.probability - other.probability).max() < 1e-5
        assert np.array_equal(cached.mask, other.mask)
    # Features are tied to the model file, not to the backend that made them.
    assert np.array_equal(ours.detect(reference.encode_goal(goal), current).mask, cached.mask)


def test_goal_graphs_of_another_checkpoint_are_refused(cached_model, other_cached_model, tmp_path):
    import shutil

    shutil.copy(cached_model, tmp_path / "m.onnx")
    shutil.copy(cached_model.with_suffix(".detect.onnx"), tmp_path / "m.detect.onnx")
    shutil.copy(other_cached_model.with_suffix(".goal.onnx"), tmp_path / "m.goal.onnx")
    with pytest.raises(InputError, match="another checkpoint"):
        open_detector(tmp_path / "m.onnx", 1, "openvino", "float32")


def test_bfloat16_runs_and_keeps_the_regions(tiny_model, scene):
    goal, current, boxes = scene
    detector = open_detector(tiny_model, 1, "openvino", "bfloat16")
    assert detector.info.precision == "bfloat16"
    assert [r.bbox for r in detector.detect(goal, current).regions] == [tuple(b) for b in boxes]


def test_cli_runs_on_openvino(tiny_model, scene, tmp_path):
    import cv2

    goal, current, _ = scene
    cv2.imwrite(str(tmp_path / "g.png"), goal)
    cv2.imwrite(str(tmp_path / "c.png"), current)
    assert rtd_edge.cli.main(["infer", str(tmp_path / "g.png"), str(tmp_path / "c.png"), "--model", str(tiny_model),
                              "--backend", "openvino", "-o", str(tmp_path / "m.png")]) == 0
    assert (tmp_path / "m.png").is_file()


def test_bfloat16_needs_openvino_and_checkpoints_need_export(tiny_model, tmp_path):
    with pytest.raises(InputError, match="needs --backend openvino"):
        open_detector(tiny_model, 1, backend="onnxruntime", precision="bfloat16")
    import torch

    torch.save({"w": torch.zeros(1)}, tmp_path / "m.pt")
    with pytest.raises(InputError, match="export the checkpoint first"):
        open_detector(tmp_path / "m.pt", 1, backend="openvino")


def test_detectors_closed_in_any_order_leave_the_signal_stack_usable(tiny_model):
    """Each OpenVINO Core's CPU plugin swaps the thread's signal stack and puts back the one it found:
    two Cores closed first-in first-out left the main thread on a freed one, and the next signal
    handled there was a SIGSEGV (the suite died of it). The backend keeps one Core for the process."""
    import subprocess
    import sys
    import textwrap

    script = textwrap.dedent(f"""
        import faulthandler, signal
        faulthandler.enable()          # gives the main thread a signal stack, as pytest does
        from rtd_edge.runtime import open_detector
        first = open_detector({str(tiny_model)!r}, 1, "openvino")
        second = open_detector({str(tiny_model)!r}, 1, "openvino")
        del first
        del second
        signal.signal(signal.SIGUSR1, lambda *args: print("handled", flush=True))
        signal.raise_signal(signal.SIGUSR1)
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout == "handled\n", (done.returncode, done.stderr[-500:])


def test_no_run_sends_openvino_telemetry(tiny_model, tmp_path):
    """OpenVINO's import sends a telemetry event (and writes ~/intel/stats) unless opted out: nothing of ours may."""
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("OPENVINO_TELEMETRY")}
    env.update(HOME=str(home), RTD_EDGE_AUTO="measure", RTD_EDGE_CACHE=str(tmp_path / "cache"))
    for args in (["info", str(tiny_model)], ["bench", "--model", str(tiny_model), "--runs", "1", "--warmup", "0"]):
        done = subprocess.run([sys.executable, "-m", "rtd_edge", *args], env=env, capture_output=True, text=True,
                              timeout=300)
        assert done.returncode == 0, done.stderr
    assert not (home / "intel").exists(), sorted(p.name for p in (home / "intel").iterdir())


def test_an_openvino_refusal_keeps_the_lines_that_say_why(tmp_path, capsys):
    import onnx
    from onnx import TensorProto, helper

    from rtd_edge.model.digest import write_sealed

    image = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 3, 8, 8]) for n in ("goal", "current")]
    graph = helper.make_graph([helper.make_node("FooBar", ["goal", "current"], ["logits"], domain="custom.x")], "g",
                              image, [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, 2, 8, 8])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("custom.x", 1)])
    write_sealed(model, tmp_path / "m.onnx")
    with pytest.raises(InputError) as refused:
        open_detector(tmp_path / "m.onnx", 1, "openvino", "float32")
    message = str(refused.value)
    assert "\n" not in message and "No conversion rule found for operations: custom.x.FooBar" in message, message
    assert "failed at src/" not in message and "Exception from" not in message
