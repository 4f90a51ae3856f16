"""A model is the model it claims to be: every ONNX file rtd-edge writes carries a content digest,
and every backend refuses a file whose bytes have changed since (rtd_edge/model_digest.py)."""

import shutil

import onnx
import pytest

import rtd_edge.cli
from rtd_edge import contract
from rtd_edge.errors import InputError
from rtd_edge.model_digest import seal, verify_model
from rtd_edge.model_files import bundled_models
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
    from rtd_edge.checkpoint import load_model, save_checkpoint
    from rtd_edge.model_files import checkpoint_path

    copy = tmp_path / "copy.pt"
    save_checkpoint(copy, load_model(checkpoint_path("small")), half=True)     # nearly all of its bytes are weights
    flip_byte(copy, 0.5)
    for command in (["info", str(copy)], ["export", str(copy), "-o", str(tmp_path / "m.onnx")]):
        assert rtd_edge.cli.main(command) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"{copy}: damaged checkpoint: record data/" in err, err
    assert not (tmp_path / "m.onnx").exists()
