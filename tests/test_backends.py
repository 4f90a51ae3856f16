"""The backend registry: one list that open_detector, the CLI and bench read, options checked once."""

from __future__ import annotations

import importlib

import pytest

import rtd_edge.cli
from rtd_edge.errors import InputError
from rtd_edge.runtime import backends


def test_every_backend_is_one_module_opened_alike():
    for backend in backends.BACKENDS.values():
        module = importlib.import_module(backend.module)
        assert callable(module.open_model) and callable(module.native_precisions), backend.name
        assert set(backend.precisions) <= {"float32", "bfloat16"}, backend.name   # the contract's words
    assert backends.CHOICES == ("auto", "onnxruntime", "openvino", "torch")


@pytest.mark.parametrize("backend", backends.CHOICES)
@pytest.mark.parametrize("threads", [-3, 0, 10_000])
def test_options_are_checked_before_any_backend_opens(monkeypatch, tiny_model, backend, threads):
    def must_not_open(self, *args):
        raise AssertionError(f"{self.name} opened with bad options")

    monkeypatch.setattr(backends.Backend, "open", must_not_open)
    with pytest.raises(InputError, match="threads must be a positive integer"):
        backends.open_detector(tiny_model, threads, backend)


@pytest.mark.parametrize("command", ["infer", "eval"])
def test_the_cli_refuses_bad_threads_on_every_backend(capsys, tiny_model, tmp_path, command):
    for backend in backends.CHOICES:
        args = ["a.png", "b.png"] if command == "infer" else ["--data", str(tmp_path)]
        code = rtd_edge.cli.main([command, *args, "--model", str(tiny_model), "--backend", backend,
                                  "--threads", "-3"])
        err = capsys.readouterr().err
        assert code == 2 and "threads must be a positive integer" in err and len(err.splitlines()) == 1, (backend, err)


def test_a_backend_refuses_the_other_kind_of_model_and_a_precision_it_lacks(tiny_model):
    with pytest.raises(InputError, match=r"--backend torch cannot run an ONNX model \(a PyTorch checkpoint only\)"):
        backends.open_detector(tiny_model, 1, "torch")
    with pytest.raises(InputError, match="--precision bfloat16 needs --backend openvino; onnxruntime computes in"):
        backends.open_detector(tiny_model, 1, "onnxruntime", "bfloat16")
    with pytest.raises(InputError, match="--precision 'bf16': choose from auto, float32, bfloat16"):
        backends.choose("auto", "bf16")
