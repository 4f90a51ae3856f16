"""Inputs are bounded before they are read: image headers, thread counts, model sizes, special files.

Crafted files are a few bytes; a refusal must come before any decoder runs (the decoders are
replaced by ones that fail the test), so nothing here allocates what the headers declare.
"""

import json
import os
import struct
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import rtd_edge.cli
from rtd_edge.model import contract
from rtd_edge.network.checkpoint import FORMAT, network_of, parse_checkpoint, read_checkpoint
from rtd_edge.model.config import RTDConfig
from rtd_edge.data.layout import load_meta, sample_names
from rtd_edge.errors import InputError
from rtd_edge.runtime import load_image, open_detector
from rtd_edge.runtime.detector import available_cpus, check_threads
from rtd_edge.model.contract import read_model_info
from rtd_edge.model.digest import write_sealed
from rtd_edge.model.files import BUNDLED_MODELS, bundled_model_path
from rtd_edge.model.protobuf import read_onnx
from rtd_edge.model.shapes import check_shapes
from rtd_edge.model.shared_weights import complete_model
from rtd_edge.runtime.backends import installed
from rtd_edge.training.reporting import dataset_identity


def run(capsys, *args):
    code = rtd_edge.cli.main([str(a) for a in args])
    return code, capsys.readouterr().err.strip().splitlines()


@pytest.fixture
def no_decoding(monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("a decoder ran on a file that should have been refused from its header")

    monkeypatch.setattr(cv2, "imdecode", fail)
    monkeypatch.setattr(cv2, "imread", fail)


def encoded(suffix: str, shape=(30, 40, 3), dtype=np.uint8, params=()) -> bytes:
    ok, buf = cv2.imencode(suffix, np.full(shape, 100, dtype), list(params))
    assert ok
    return buf.tobytes()


# --- image headers ---------------------------------------------------------------------------------

def jpeg_declaring(width: int, height: int, after_app0: bytes = b"") -> bytes:
    """A real 8x8 JPEG whose frame header declares width x height, ``after_app0`` inserted after APP0."""
    data = bytearray(encoded(".jpg", (8, 8, 3)))
    sof = data.index(b"\xff\xc0")
    data[sof + 5:sof + 9] = struct.pack(">HH", height, width)
    app0_end = 4 + struct.unpack(">H", data[4:6])[0]
    return bytes(data[:app0_end]) + after_app0 + bytes(data[app0_end:])


def patched(data: bytes, offset: int, fmt: str, *values) -> bytes:
    out = bytearray(data)
    struct.pack_into(fmt, out, offset, *values)
    return bytes(out)


def tiff_header(width: int, height: int, order: str = "<", big: bool = False) -> bytes:
    """A TIFF (or BigTIFF) whose first IFD holds ImageWidth and ImageLength."""
    mark = b"II" if order == "<" else b"MM"
    if big:
        head = mark + struct.pack(order + "HHHQ", 43, 8, 0, 16)
        entries = struct.pack(order + "HHQQ", 256, 16, 1, width) + struct.pack(order + "HHQQ", 257, 16, 1, height)
        return head + struct.pack(order + "Q", 2) + entries + struct.pack(order + "Q", 0)
    head = mark + struct.pack(order + "HI", 42, 8)
    entries = struct.pack(order + "HHII", 256, 4, 1, width) + struct.pack(order + "HHII", 257, 4, 1, height)
    return head + struct.pack(order + "H", 2) + entries + struct.pack(order + "I", 0)


def webp_vp8x(width: int, height: int) -> bytes:
    body = b"WEBPVP8X" + struct.pack("<I", 10) + b"\x00" * 4
    body += (width - 1).to_bytes(3, "little") + (height - 1).to_bytes(3, "little")
    return b"RIFF" + struct.pack("<I", len(body)) + body


HUGE = {  # format: (bytes declaring width x height, width, height); all above the 100 MP limit
    "tiff little-endian": (tiff_header(20000, 20000), 20000, 20000),
    "tiff big-endian": (tiff_header(20000, 20000, ">"), 20000, 20000),
    "bigtiff": (tiff_header(20000, 20000, "<", big=True), 20000, 20000),
    "webp lossless": (patched(encoded(".webp"), 21, "<I", 16383 | 16383 << 14), 16384, 16384),
    "webp lossy": (patched(encoded(".webp", params=(cv2.IMWRITE_WEBP_QUALITY, 50)), 26, "<HH", 16383, 16383),
                   16383, 16383),
    "webp extended": (webp_vp8x(16383, 16383), 16383, 16383),
    "bmp": (patched(encoded(".bmp"), 18, "<ii", 20000, -20000), 20000, 20000),
    "ppm": (b"P6\n# a comment\n40000 40000\n255\n" + bytes(12), 40000, 40000),
    "pgm": (b"P5 20000\t20000 255 " + bytes(4), 20000, 20000),
    "sun raster": (patched(encoded(".sr"), 4, ">II", 20000, 20000), 20000, 20000),
}


@pytest.mark.parametrize("kind", list(HUGE))
def test_every_format_is_refused_from_its_header_before_decoding(tmp_path, no_decoding, kind):
    data, width, height = HUGE[kind]
    path = tmp_path / "huge.img"
    path.write_bytes(data)
    with pytest.raises(InputError) as err:
        load_image(path)
    assert str(err.value) == (f"{path}: image is {width}x{height} pixels, more than the limit of 100 megapixels")


JPEG_BAD_MARKERS = {
    "junk byte after APP0": b"\x00",
    "stuffed zero after a marker prefix": b"\xff\x00",
    "second SOI": b"\xff\xd8",
    "scan before the frame": b"\xff\xda\x00\x02",
    "reserved marker": b"\xff\x02\x00\x02",
    "segment length below 2": b"\xff\xe1\x00\x01",
}


@pytest.mark.parametrize("kind", list(JPEG_BAD_MARKERS))
def test_jpeg_whose_markers_hide_the_frame_is_refused_undecoded(tmp_path, no_decoding, kind):
    """libjpeg skips junk to find the frame; a size check must not be what stops at it."""
    path = tmp_path / "huge.jpg"
    path.write_bytes(jpeg_declaring(30000, 30000, JPEG_BAD_MARKERS[kind]))
    with pytest.raises(InputError, match=r"cannot read image \(not an image, or corrupt\)$"):
        load_image(path)


def test_jpeg_with_fill_bytes_and_height_from_dnl(tmp_path, no_decoding):
    path = tmp_path / "fill.jpg"
    path.write_bytes(jpeg_declaring(30000, 30000, b"\xff\xff\xff"))  # fill bytes before SOF: still read
    with pytest.raises(InputError, match="30000x30000 pixels"):
        load_image(path)
    path.write_bytes(jpeg_declaring(8, 0))  # height defined after the first scan: cannot be bounded
    with pytest.raises(InputError, match=r"not an image, or corrupt"):
        load_image(path)


@pytest.mark.parametrize("suffix, shape, dtype, params", [
    (".png", (30, 40, 3), np.uint8, ()), (".jpg", (30, 40, 3), np.uint8, ()), (".jpg", (30, 40), np.uint8, ()),
    (".bmp", (30, 40, 3), np.uint8, ()), (".tif", (30, 40, 3), np.uint8, ()), (".tif", (30, 40, 4), np.uint16, ()),
    (".webp", (30, 40, 3), np.uint8, ()), (".webp", (30, 40, 3), np.uint8, (cv2.IMWRITE_WEBP_QUALITY, 50)),
    (".ppm", (30, 40, 3), np.uint8, ()), (".pgm", (30, 40), np.uint8, ()), (".pbm", (30, 40), np.uint8, ()),
    (".sr", (30, 40, 3), np.uint8, ()),
])
def test_real_images_of_every_format_still_load(tmp_path, suffix, shape, dtype, params):
    path = tmp_path / f"small{suffix}"
    path.write_bytes(encoded(suffix, shape, dtype, params))
    assert load_image(path).shape == (30, 40, 3)


@pytest.mark.parametrize("suffix", [".gif", ".hdr", ".pam"])
def test_formats_whose_size_is_not_read_are_refused_undecoded(tmp_path, no_decoding, suffix):
    data = encoded(suffix)  # before no_decoding applies: encoding is not decoding
    path = tmp_path / "image.png"  # OpenCV goes by the content, whatever the name
    path.write_bytes(data)
    with pytest.raises(InputError, match=r"not an image, or corrupt"):
        load_image(path)


def test_a_decoder_refusal_is_an_input_error_that_folder_mode_skips(tmp_path, tiny_model, monkeypatch, capsys):
    goals, currents, masks = tmp_path / "goal", tmp_path / "cur", tmp_path / "masks"
    goals.mkdir(), currents.mkdir()
    for folder in (goals, currents):
        (folder / "a.png").write_bytes(encoded(".png", (256, 256, 3)))
        (folder / "b.ppm").write_bytes(encoded(".ppm", (256, 256, 3)))
    imdecode, imread = cv2.imdecode, cv2.imread

    def refuse_ppm(decode):
        def decoder(source, flags):
            content = source.tobytes()[:2] if isinstance(source, np.ndarray) else Path(source).read_bytes()[:2]
            if content == b"P6":
                raise cv2.error("OpenCV(5.1.0) grfmt_pxm.cpp:1: error: (-215:Assertion failed) size in function 'x'")
            return decode(source, flags)
        return decoder

    monkeypatch.setattr(cv2, "imdecode", refuse_ppm(imdecode))
    monkeypatch.setattr(cv2, "imread", refuse_ppm(imread))
    code, err = run(capsys, "infer", goals, currents, "--model", tiny_model, "-o", masks)
    assert code == 2
    assert sorted(p.name for p in masks.iterdir()) == ["a.png"]
    skipped = [line for line in err if "skipped b.ppm" in line]
    assert len(skipped) == 1 and "cannot read image (the decoder refused it: " in skipped[0]


# --- threads ---------------------------------------------------------------------------------------

def test_more_threads_than_cpus_is_refused_by_every_command(capsys, tmp_path, toy_dataset):
    too_many = available_cpus() + 1
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    image = tmp_path / "a.png"
    image.write_bytes(encoded(".png"))
    for args in (["infer", image, image, "--model", junk], ["eval", "--data", toy_dataset, "--model", junk],
                 ["bench", "--model", junk, "--runs", "1"], ["infer", image, image, "--backend", "openvino"]):
        code, err = run(capsys, *args, "--threads", too_many)
        assert code == 2 and len(err) == 1, args
        assert f"threads must be a positive integer up to {available_cpus()}" in err[0], args


def test_every_backend_checks_its_thread_count(tiny_model, tmp_path):
    from rtd_edge.runtime import open_detector

    checkpoint = tmp_path / "junk.pt"
    checkpoint.write_bytes(b"not a checkpoint")
    too_many = available_cpus() + 1
    for opening in (lambda: open_detector(tiny_model, threads=too_many, backend="onnxruntime"),
                    lambda: open_detector(checkpoint, too_many),
                    lambda: open_detector(tiny_model, too_many, "openvino")):
        with pytest.raises(InputError, match="threads must be a positive integer up to"):
            opening()
    for bad in (0, -1, True, 2.0):
        with pytest.raises(InputError, match="threads must be"):
            check_threads(bad)
    check_threads(None)
    check_threads(available_cpus())


# --- sizes read from a model ------------------------------------------------------------------------

class Arg:
    def __init__(self, name, shape):
        self.name, self.shape, self.type = name, shape, "tensor(float)"


SYMBOLIC_INPUTS = [Arg("goal", [1, 3, "H", "W"]), Arg("current", [1, 3, "H", "W"])]
SYMBOLIC_OUTPUTS = [Arg("logits", [1, 2, "H", "W"])]


def metadata(**overrides) -> dict[str, str]:
    props = contract.metadata_props((256, 256), "{}", "0" * 64)
    props.update({contract.PREFIX + k: v for k, v in overrides.items()})
    return props


@pytest.mark.parametrize("key, value, problem", [
    ("input_size", "[30000, 30000]", "input_size must be [height, width] of 1 to 1024 pixels"),
    ("input_size", "[true, true]", "input_size must be"),
    ("input_size", "[256, -256]", "input_size must be"),
    ("normalization", '{"scale": NaN, "offset": -1}', "normalization must hold numbers"),
    ("normalization", '{"scale": 0.1, "offset": -Infinity}', "normalization must hold numbers"),
    ("normalization", '{"scale": true, "offset": 0}', "normalization must hold numbers"),
    ("normalization", '{"scale": 1e400, "offset": 0}', "normalization must hold numbers"),
    ("inputs", "[" * 2000 + "]" * 2000, "inputs is not JSON"),
    ("output", "x" * 5000, "output is longer than 4096 characters"),
])
def test_contract_values_are_bounded(key, value, problem):
    with pytest.raises(InputError) as err:
        read_model_info("m.onnx", metadata(**{key: value}), SYMBOLIC_INPUTS, SYMBOLIC_OUTPUTS)
    assert str(err.value).startswith("m.onnx: ") and problem in str(err.value) and "\n" not in str(err.value)


def test_a_model_declaring_a_huge_input_is_refused_on_opening(make_model):
    with pytest.raises(InputError, match=r"input 'goal' has shape \[1, 3, 30000, 30000\] \(2,700,000,000 elements\), "
                                         "more than the 67,108,864 a model may compute"):
        open_detector(make_model(input_size=(30000, 30000)), backend="onnxruntime")


def checkpoint_with(**config) -> dict:
    return {"format": FORMAT, "config": {**RTDConfig().to_dict(), **config}, "state_dict": {}}


@pytest.mark.parametrize("field, value, problem", [
    ("input_size", [8192, 8192], "input_size must be an integer from 32 to 1024"),
    ("input_size", [250, 256], "must be a multiple of 32"),
    ("num_heads", 0, "num_heads must be an integer from 1 to 64"),
    ("num_heads", True, "num_heads must be an integer"),
    ("patch_size", "4", "patch_size must be an integer"),
    ("embed_dims", [64, 128, 320, 100000], "embed_dims must be an integer from 1 to 1024"),
    ("serial_depths", [2, 2, 2, -1], "serial_depths must be an integer"),
    ("crpe_window", [[3, 2], [5, 3], [7, 4]], "must add up to num_heads 8"),
    ("drop_rate", float("nan"), "drop_rate must be a number in [0, 1)"),
    pytest.param("corr_max_displacement", 10 ** 400, "corr_max_displacement must be an integer", id="401 digits"),
    ("fusion", {"a": 1}, "fusion must be a name"),
])
def test_checkpoint_config_values_are_bounded(field, value, problem):
    with pytest.raises(InputError) as err:
        parse_checkpoint(checkpoint_with(**{field: value}), "c.pt")
    assert str(err.value).startswith("c.pt: ") and problem in str(err.value) and "\n" not in str(err.value)


def test_deeply_nested_config_is_refused_in_one_line():
    nested = 0
    for _ in range(5000):
        nested = [nested]
    for config in (checkpoint_with(embed_dims=nested), {"format": FORMAT, "config": [1, 2], "state_dict": {}}):
        with pytest.raises(InputError, match=r"^c\.pt: malformed rtd-edge checkpoint \('?config'? "):
            parse_checkpoint(config, "c.pt")


def test_info_refuses_a_huge_checkpoint_before_building_it(capsys, tmp_path):
    path = tmp_path / "huge.pt"
    torch.save(checkpoint_with(input_size=[8192, 8192]), path)
    code, err = run(capsys, "info", path)
    assert code == 2 and len(err) == 1 and str(path) in err[0] and "input_size" in err[0]


FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
JSONISH = st.recursive(
    st.none() | st.booleans() | st.integers(-2 ** 70, 2 ** 70) | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=10,
)
SPECIAL = st.sampled_from(["[true, true]", "[30000, 30000]", "[0, 256]", '{"scale": NaN, "offset": 0}',
                           '{"scale": 1, "offset": true}', "[" * 1500 + "]" * 1500, '["goal", "current"]',
                           "[256, 256]", "[64, 32]", '{"scale": 0.0078125, "offset": -1.0}', "BGR", "1", "logits"])
META_KEYS = ["format", "inputs", "output", "input_size", "color_order", "normalization", "changed_class", "precision"]


@FUZZ
@given(values=st.dictionaries(st.sampled_from(META_KEYS), st.one_of(SPECIAL, JSONISH.map(json.dumps), st.text())))
def test_fuzzed_metadata_gives_a_bounded_contract_or_an_input_error(values):
    try:
        info = read_model_info("fuzz.onnx", metadata(**values), SYMBOLIC_INPUTS, SYMBOLIC_OUTPUTS)
    except InputError as err:
        assert str(err).startswith("fuzz.onnx: ") and "\n" not in str(err)
        return
    assert all(type(n) is int and 1 <= n <= contract.MAX_INPUT_SIDE for n in info.input_size)
    assert all(type(x) is float and np.isfinite(x) for x in (info.scale, info.offset))
    assert info.color_order in ("BGR", "RGB") and info.changed_class in (0, 1)


FIELD_VALUES = st.one_of(JSONISH, st.integers(0, 1100), st.lists(st.integers(0, 1100), min_size=1, max_size=5),
                         st.sampled_from([[64, 64], [32, 96], [1, 1], [[3, 8]], [[3, 1]], 1, 2, 4, "cross", "none"]))


@FUZZ
@given(fields=st.dictionaries(st.sampled_from(sorted(RTDConfig().to_dict())), FIELD_VALUES, max_size=3))
def test_fuzzed_checkpoint_config_builds_a_network_or_is_an_input_error(fields):
    try:
        loaded = parse_checkpoint(checkpoint_with(**fields), "fuzz.pt")
    except InputError as err:
        assert str(err).startswith("fuzz.pt: ") and "\n" not in str(err)
        return
    assert all(1 <= n <= contract.MAX_INPUT_SIDE for n in loaded.config.input_size)
    with torch.device("meta"), pytest.raises(InputError) as err:  # meta: shapes only, nothing allocated
        network_of(loaded, "fuzz.pt")  # builds, then misses the weights (or names an unknown block kind)
    assert "missing key" in str(err.value) or "bad network config" in str(err.value)


# --- special files ---------------------------------------------------------------------------------

def refused_without_blocking(fifo: Path, call, match: str) -> None:
    """``call`` must raise InputError matching ``match``; if it blocks on ``fifo``, release it and fail."""
    outcome = {}

    def attempt():
        try:
            call()
        except Exception as err:  # reported below
            outcome["error"] = err

    worker = threading.Thread(target=attempt, daemon=True)
    worker.start()
    worker.join(5)
    if worker.is_alive():
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))  # a writer appears: the blocked reader reads EOF
        worker.join(5)
        pytest.fail(f"blocked on the FIFO {fifo}")
    assert isinstance(outcome.get("error"), InputError), outcome
    assert str(fifo) in str(outcome["error"]) and match in str(outcome["error"])


def test_a_fifo_as_an_image_model_or_checkpoint_is_refused(tmp_path):
    from rtd_edge.runtime import open_detector

    for name, call in (("image.png", load_image), ("model.onnx", lambda p: open_detector(p, backend="onnxruntime")),
                       ("weights.pt", read_checkpoint), ("weights.pth", lambda p: open_detector(p, None))):
        fifo = tmp_path / name
        os.mkfifo(fifo)
        refused_without_blocking(fifo, lambda: call(fifo), "is a FIFO (named pipe), not a regular file")


def test_a_fifo_inside_a_dataset_is_refused(tmp_path, toy_dataset):
    split = tmp_path / "test"
    for folder in ("goal", "current", "mask", "meta"):
        (split / folder).mkdir(parents=True)
        for source in sorted((toy_dataset / "test" / folder).iterdir())[:1]:
            (split / folder / source.name).write_bytes(source.read_bytes())
    fifo = split / "mask" / "000001.png"
    os.mkfifo(fifo)
    refused_without_blocking(fifo, lambda: sample_names(split), "is a FIFO")
    fifo.unlink()
    meta = split / "meta" / "000000.json"
    meta.unlink()
    os.mkfifo(meta)
    refused_without_blocking(meta, lambda: load_meta(split, "000000"), "is a FIFO")
    os.mkfifo(tmp_path / "dataset.json")
    refused_without_blocking(tmp_path / "dataset.json", lambda: dataset_identity(tmp_path), "is a FIFO")


def test_a_link_to_a_regular_file_is_an_input_like_the_file(tmp_path):
    (tmp_path / "real.png").write_bytes(encoded(".png"))
    (tmp_path / "link.png").symlink_to(tmp_path / "real.png")
    assert load_image(tmp_path / "link.png").shape == (30, 40, 3)


# --- what a model's graph computes, bounded before a backend opens it (rtd_edge/model/shapes.py) -----------------

BACKENDS = ["onnxruntime", *(["openvino"] if installed("openvino") else [])]


@pytest.mark.parametrize("name", sorted(BUNDLED_MODELS))
def test_every_bundled_graph_computes_the_shapes_it_declares(name):
    pair = bundled_model_path(name)
    for path in (pair, *contract.goal_cache_paths(pair)):
        declared = {arg.name: arg.shape for arg in read_onnx(path).interface[2]}
        assert check_shapes(complete_model(path), str(path)) == declared, path


def test_a_graph_is_walked_once_until_its_file_changes(make_model, monkeypatch):
    from rtd_edge.model import shapes

    walked = []
    real = shapes._output_shapes
    monkeypatch.setattr(shapes, "_PASSED", {})
    monkeypatch.setattr(shapes, "_output_shapes", lambda graph: walked.append(1) or real(graph))
    model = make_model()
    first = check_shapes(complete_model(model), str(model))
    assert check_shapes(complete_model(model), str(model)) == first
    assert len(walked) == 1
    model.write_bytes(model.read_bytes())                      # rewritten: another file as far as anyone knows
    check_shapes(complete_model(model), str(model))
    assert len(walked) == 2


def sealed_graph(path: Path, nodes: list, initializers: list) -> Path:
    """A sealed rtd-edge model of ``nodes`` on the contract's inputs, 256 x 256, and its [1, 2, 256, 256] logits."""
    from onnx import TensorProto, helper

    from helpers import contract_metadata

    inputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 3, 256, 256]) for n in contract.INPUT_NAMES]
    logits = helper.make_tensor_value_info(contract.OUTPUT_NAME, TensorProto.FLOAT, [1, 2, 256, 256])
    model = helper.make_model(helper.make_graph(nodes, "crafted", inputs, [logits], initializers),
                              opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("custom.x", 1)])
    model.ir_version = 8
    helper.set_model_props(model, contract_metadata())
    write_sealed(model, path)
    return path


def crafted(graph: str) -> tuple[list, list]:
    """(nodes, initializers) of a graph that computes more than any model may, or something no rule bounds."""
    from onnx import TensorProto, helper

    def ints(name, values):
        return helper.make_tensor(name, TensorProto.INT64, [len(values)], values)

    side = 3 * 256 * 256
    to_logits = [helper.make_node("ReduceMean", ["huge"], ["mean"], keepdims=1),
                 helper.make_node("Expand", ["mean", "logits_shape"], [contract.OUTPUT_NAME])]
    if graph == "constant":   # under a kilobyte asking for 1.15 GB of zeros
        return ([helper.make_node("ConstantOfShape", ["big_shape"], ["huge"], name="cos"), *to_logits],
                [ints("big_shape", [1, 2, 12000, 12000]), ints("logits_shape", [1, 2, 256, 256])])
    if graph == "outer product":   # each image's pixels as a column, and as a row: their product is N x N
        return ([helper.make_node("Reshape", ["goal", "column"], ["goal_column"]),
                 helper.make_node("Reshape", ["current", "row"], ["current_row"]),
                 helper.make_node("MatMul", ["goal_column", "current_row"], ["huge"]), *to_logits],
                [ints("column", [side, 1]), ints("row", [1, side]), ints("logits_shape", [1, 2, 256, 256])])
    if graph == "many at once":   # nine blocks of zeros, each under the bound, all made before the first is summed
        blocks = [f"zeros{i}" for i in range(9)]
        sums = [helper.make_node("Add", [a, b], [out]) for a, b, out in
                zip(["zeros0", *[f"sum{i}" for i in range(1, 8)]], blocks[1:], [f"sum{i}" for i in range(1, 8)] + ["huge"])]
        return ([helper.make_node("ConstantOfShape", ["block"], [name]) for name in blocks] + sums + to_logits,
                [ints("block", [2 ** 25]), ints("logits_shape", [1, 2, 256, 256])])
    return [helper.make_node("FooBar", ["goal", "current"], [contract.OUTPUT_NAME], domain="custom.x")], []


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("graph, problem", [
    ("constant", "node 'cos' (ConstantOfShape) makes a tensor of shape [1, 2, 12000, 12000] (288,000,000 elements), "
                 "more than the 67,108,864 a model may compute"),
    ("outer product", "the MatMul node that outputs 'huge' makes a tensor of shape [196608, 196608] "
                      "(38,654,705,664 elements), more than the 67,108,864 a model may compute"),
    ("many at once", "the ConstantOfShape node that outputs 'zeros8': with it the graph holds 301,989,888 elements "
                     "at once, more than the 268,435,456 a model may"),
])
def test_a_graph_computing_more_than_any_model_may_is_refused_before_a_backend_opens_it(tmp_path, monkeypatch, capsys,
                                                                                        backend, graph, problem):
    import onnxruntime

    model = sealed_graph(tmp_path / "m.onnx", *crafted(graph))
    monkeypatch.setattr(onnxruntime, "InferenceSession", lambda *a, **k: pytest.fail("a session was opened"))
    if backend == "openvino":
        from rtd_edge.runtime.backends.openvino import shared_core

        monkeypatch.setattr(type(shared_core()), "compile_model", lambda *a, **k: pytest.fail("it was compiled"))
    code, err = run(capsys, "infer", *contract.reference_pair(), "--model", model, "--backend", backend,
                    "--precision", "float32")
    assert code == 2 and err == [f"rtd-edge infer: error: {model}: {problem}"]


def test_a_graph_sizing_its_logits_by_the_pixels_values_is_refused_before_any_session(make_model, monkeypatch):
    import onnxruntime

    model = make_model(graph="outsized_by_value")
    monkeypatch.setattr(onnxruntime, "InferenceSession", lambda *a, **k: pytest.fail("a session was opened"))
    with pytest.raises(InputError) as refused:
        open_detector(model, backend="onnxruntime")
    assert str(refused.value) == (f"{model}: the ConstantOfShape node that outputs 'zeros': its shape input "
                                  "'big_shape' is computed when the graph runs, not a constant the model file holds; "
                                  "a model's tensors must have fixed shapes")


def test_an_op_without_a_shape_rule_is_refused_naming_it(tmp_path):
    model = sealed_graph(tmp_path / "m.onnx", *crafted("unknown op"))
    with pytest.raises(InputError) as refused:
        open_detector(model, backend="onnxruntime")
    assert str(refused.value) == (f"{model}: the custom.x.FooBar node that outputs 'logits': no rule here gives its "
                                  "op's output shapes, so what it allocates cannot be bounded before it runs")
