"""The torch-free runtime: image loading, the model contract, detection, regions, outputs."""

from __future__ import annotations

import ast
import importlib
import json
import struct
import subprocess
import sys
import textwrap
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from helpers import DIFF_MARGIN
from rtd_edge.model.contract import reference_pair
from rtd_edge.errors import InputError, RuntimeFailure, WriteFailure
from rtd_edge.runtime import (
    REFERENCE, decide, find_regions, open_detector, load_image, preprocess, render_overlay,
    save_mask, save_overlay, save_probability, save_report,
)
from rtd_edge.runtime import backends, images

RUNTIME_DIR = Path(importlib.import_module("rtd_edge.runtime").__file__).parent


def reference_input(bgr: np.ndarray) -> np.ndarray:
    """The reference's own preprocessing: float32 / 128 - 1, HWC -> CHW, batch of one."""
    return (bgr.astype(np.float32) / 128.0 - 1.0).transpose(2, 0, 1)[None]


def expected_probability(goal: np.ndarray, current: np.ndarray) -> np.ndarray:
    """What the tiny "diff" model's change probability must be, computed independently in float64."""
    diff = np.abs(goal.astype(np.float64) - current.astype(np.float64)) / 128.0
    logit = diff.mean(axis=2) - DIFF_MARGIN
    return 1.0 / (1.0 + np.exp(-logit))


@pytest.fixture(scope="module")
def detector(tiny_model):
    return open_detector(tiny_model, threads=1, backend="onnxruntime")


# --- images -----------------------------------------------------------------------------------

def test_fixture_pair_is_preprocessed_bit_exactly_as_the_reference():
    for resource in reference_pair():
        path = Path(str(resource))   # package data: always installed
        expected = reference_input(cv2.imread(str(path), cv2.IMREAD_COLOR))
        got = preprocess(load_image(path), REFERENCE)
        assert got.dtype == np.float32 and got.shape == (1, 3, 256, 256)
        assert np.array_equal(got, expected)


def test_image_at_input_size_is_not_resized():
    image = np.random.default_rng(1).integers(0, 256, size=(256, 256, 3), dtype=np.uint8)
    assert np.array_equal(preprocess(image, REFERENCE), reference_input(image))


@pytest.mark.parametrize("shape", [(50, 70), (50, 70, 1)])
def test_grayscale_becomes_three_equal_channels(shape):
    gray = np.random.default_rng(2).integers(0, 256, size=shape, dtype=np.uint8)
    bgr = load_image(gray)
    assert bgr.shape == (50, 70, 3) and bgr.dtype == np.uint8
    for channel in range(3):
        assert np.array_equal(bgr[:, :, channel], gray.reshape(50, 70))


def test_bgra_drops_alpha(tmp_path):
    rng = np.random.default_rng(3)
    bgra = rng.integers(0, 256, size=(40, 30, 4), dtype=np.uint8)
    assert np.array_equal(load_image(bgra), bgra[:, :, :3])
    path = tmp_path / "alpha.png"
    cv2.imwrite(str(path), bgra)
    assert np.array_equal(load_image(path), bgra[:, :, :3])


def test_16_bit_is_scaled_as_round_x_over_257(tmp_path):
    every_value = np.arange(65536, dtype=np.uint16).reshape(256, 256)
    expected = np.round(every_value / 257.0).astype(np.uint8)
    assert np.array_equal(load_image(every_value)[:, :, 0], expected)
    path = tmp_path / "deep.png"
    cv2.imwrite(str(path), np.dstack([every_value] * 3))
    assert np.array_equal(load_image(path), np.dstack([expected] * 3))


@pytest.mark.parametrize("size, interpolation", [((301, 517), cv2.INTER_AREA), ((37, 101), cv2.INTER_LINEAR),
                                                 ((37, 999), cv2.INTER_AREA)])
def test_odd_sizes_are_resized_area_down_linear_up(size, interpolation):
    image = np.random.default_rng(4).integers(0, 256, size=(*size, 3), dtype=np.uint8)
    expected = reference_input(cv2.resize(image, (256, 256), interpolation=interpolation))
    assert np.array_equal(preprocess(image, REFERENCE), expected)


@pytest.mark.parametrize("image, problem", [
    (np.zeros((0, 5, 3), np.uint8), "zero size"),
    (np.zeros((5, 5, 3), np.float32), "float32 images are not supported"),
    (np.zeros((5, 5, 2), np.uint8), "expected a grayscale, BGR or BGRA image"),
    (np.zeros((5,), np.uint8), "expected a grayscale, BGR or BGRA image"),
])
def test_unusable_arrays_are_refused(image, problem):
    with pytest.raises(InputError, match=problem):
        load_image(image, "goal image")


@pytest.mark.parametrize("content, reason", [
    (None, "no such file"),
    (b"", "empty file"),
    (b"this is a text file, not an image\n", "not an image, or corrupt"),
    (b"\x89PNG\r\n\x1a\n" + b"garbage" * 20, "not an image, or corrupt"),
])
def test_unreadable_files_give_one_line(tmp_path, capfd, content, reason):
    path = tmp_path / "bad.png"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(InputError) as err:
        load_image(path)
    assert str(err.value) == f"{path}: cannot read image ({reason})"
    assert capfd.readouterr().err == ""  # OpenCV's own warnings are silenced


def test_folder_is_not_an_image(tmp_path):
    with pytest.raises(InputError, match=r"cannot read image \(is a folder\)"):
        load_image(tmp_path)


def _png_header(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))


def _jpeg_header(width: int, height: int) -> bytes:
    app0 = b"\xff\xe0" + struct.pack(">H", 16) + b"JFIF\x00\x01\x01\x00\x00\x01\x00\x01\x00\x00"
    sof0 = b"\xff\xc0" + struct.pack(">HBHHB", 11, 8, height, width, 1) + b"\x01\x11\x00"
    return b"\xff\xd8" + app0 + sof0 + b"\xff\xd9"


@pytest.mark.parametrize("header", [_png_header, _jpeg_header])
def test_huge_image_is_refused_from_its_header_before_decoding(tmp_path, monkeypatch, header):
    path = tmp_path / "huge.img"
    path.write_bytes(header(60_000, 50_000))

    def no_decoding(*args):
        raise AssertionError("decoded a file whose header is over the limit")

    monkeypatch.setattr(images.cv2, "imread", no_decoding)
    with pytest.raises(InputError, match=r"60000x50000 pixels, more than the limit of 100 megapixels"):
        load_image(path)


@pytest.mark.parametrize("suffix", [".png", ".jpg", ".bmp"])
def test_pixel_limit_applies_to_every_format(tmp_path, monkeypatch, suffix):
    path = tmp_path / f"img{suffix}"
    cv2.imwrite(str(path), np.zeros((30, 40, 3), np.uint8))
    monkeypatch.setattr(images, "MAX_PIXELS", 30 * 40)
    assert load_image(path).shape == (30, 40, 3)
    monkeypatch.setattr(images, "MAX_PIXELS", 30 * 40 - 1)
    with pytest.raises(InputError, match="40x30 pixels, more than the limit"):
        load_image(path)


# --- the model contract -----------------------------------------------------------------------

@pytest.mark.parametrize("content", [b"", b"hello, not a model", bytes(range(256)) * 8])
def test_non_onnx_file_is_refused(tmp_path, content):
    path = tmp_path / "model.onnx"
    path.write_bytes(content)
    with pytest.raises(InputError) as err:
        open_detector(path, backend="onnxruntime")   # told by its bytes before any backend opens it
    message = str(err.value)
    assert message.startswith(f"{path}: ") and "neither an ONNX model nor" in message and "\n" not in message
    with pytest.raises(InputError) as err:
        backends.BACKENDS["onnxruntime"].open(path, None, "float32")   # the backend alone says so too
    message = str(err.value)
    assert message.startswith(f"{path}: not an ONNX model (") and "\n" not in message


def test_missing_model_and_folder_are_refused(tmp_path):
    with pytest.raises(InputError, match="no such model file"):
        open_detector(tmp_path / "absent.onnx", backend="onnxruntime")
    with pytest.raises(InputError, match="is a folder"):
        open_detector(tmp_path, backend="onnxruntime")


@pytest.mark.parametrize("options, problem", [
    (dict(metadata={}), r"not an rtd-edge model: metadata lacks rtd_edge\.format, rtd_edge\.inputs"),
    (dict(meta={"output": None}), r"metadata lacks rtd_edge\.output"),
    (dict(meta={"format": "2"}), r"contract format '2' is not supported"),
    (dict(meta={"inputs": "goal,current"}), r"rtd_edge\.inputs is not JSON"),
    (dict(meta={"inputs": '["goal"]'}), r"must list two input names"),
    (dict(meta={"inputs": '["a", "b"]'}), r"graph inputs \['current', 'goal'\] do not match"),
    (dict(meta={"output": "scores"}), r"graph has no output 'scores'"),
    (dict(meta={"input_size": "[128, 128]"}), r"input 'goal' has shape \[1, 3, 256, 256\], expected \[1, 3, 128, 128\]"),
    (dict(meta={"color_order": "XYZ"}), r"colour order 'XYZ' is not supported"),
    (dict(meta={"normalization": '{"scale": 1}'}), r"normalization must hold numbers scale and offset"),
    (dict(meta={"changed_class": "2"}), r"changed_class must be 0 or 1"),
])
def test_model_without_a_valid_contract_is_refused(make_model, options, problem):
    path = make_model(**options)
    with pytest.raises(InputError, match=problem) as err:
        open_detector(path, backend="onnxruntime")
    assert str(err.value).startswith(f"{path}: ")


def test_contract_is_read_from_the_metadata(tiny_model):
    info = open_detector(tiny_model, backend="onnxruntime").info
    assert info == REFERENCE


def test_input_size_comes_from_the_metadata(make_model, scene):
    goal, current, _ = scene
    result = open_detector(make_model(input_size=(64, 48)), threads=1, backend="onnxruntime").detect(goal, current)
    assert result.probability.shape == (64, 48)
    assert result.mask.shape == (256, 256)


def test_normalization_comes_from_the_metadata(make_model, scene):
    goal, current, boxes = scene
    path = make_model(meta={"normalization": json.dumps({"scale": 1 / 255, "offset": 0.5})})
    probability = open_detector(path, threads=1, backend="onnxruntime").detect(goal, current).probability
    logit = (np.abs(goal.astype(np.float64) - current) / 255).mean(axis=2) - DIFF_MARGIN
    np.testing.assert_allclose(probability, 1 / (1 + np.exp(-logit)), rtol=1e-6)


def test_changed_class_comes_from_the_metadata(tiny_model, make_model, scene):
    goal, current, _ = scene
    class_one = open_detector(tiny_model, threads=1, backend="onnxruntime").detect(goal, current)
    class_zero = open_detector(make_model(changed_class=0), threads=1, backend="onnxruntime").detect(goal, current)
    assert class_one.mask.any() and not class_one.mask.all()
    assert np.array_equal(class_zero.mask, class_one.mask)
    np.testing.assert_allclose(class_zero.probability, class_one.probability, rtol=1e-6)


@pytest.mark.parametrize("order, changed", [("BGR", False), ("RGB", True)])
def test_colour_order_comes_from_the_metadata(make_model, order, changed):
    red = np.zeros((256, 256, 3), np.uint8)
    red[:, :, 2] = 255  # BGR: red is the last channel
    path = make_model(graph="channel0", meta={"color_order": order})
    detector = open_detector(path, threads=1, backend="onnxruntime")
    assert detector.detect(red, red, min_difference=0).mask.all() == changed


# --- detection ---------------------------------------------------------------------------------

def test_detection_matches_the_model(detector, scene):
    goal, current, boxes = scene
    result = detector.detect(goal, current)
    expected_mask = np.zeros((256, 256), bool)
    for x, y, w, h in boxes:
        expected_mask[y:y + h, x:x + w] = True
    assert result.mask.dtype == bool and np.array_equal(result.mask, expected_mask)
    assert result.probability.dtype == np.float32 and result.probability.shape == (256, 256)
    np.testing.assert_allclose(result.probability, expected_probability(goal, current), rtol=1e-5)
    assert set(result.timings) == {"preprocess", "inference", "postprocess"}
    assert all(t >= 0 for t in result.timings.values())


def test_regions_are_the_moved_boxes(detector, scene):
    goal, current, boxes = scene
    result = detector.detect(goal, current)
    probability = expected_probability(goal, current)
    assert [r.bbox for r in result.regions] == boxes  # largest first
    for region, (x, y, w, h) in zip(result.regions, boxes):
        assert region.area == w * h
        assert region.centroid == pytest.approx((x + (w - 1) / 2, y + (h - 1) / 2))
        assert region.mean_probability == pytest.approx(probability[y:y + h, x:x + w].mean(), rel=1e-5)


def test_mask_and_regions_are_at_the_current_images_size(detector, scene):
    goal, current, boxes = scene
    big = cv2.resize(current, (512, 512), interpolation=cv2.INTER_NEAREST)  # shrinks back exactly
    result = detector.detect(goal, big)
    assert result.mask.shape == (512, 512)
    assert [r.bbox for r in result.regions] == [(2 * x, 2 * y, 2 * w, 2 * h) for x, y, w, h in boxes]
    assert result.probability.shape == (256, 256)

    small = detector.detect(goal, cv2.resize(current, (100, 60), interpolation=cv2.INTER_AREA))
    assert small.mask.shape == (60, 100)


def test_goal_and_current_may_differ_in_size_and_kind(detector, scene, tmp_path):
    goal, current, _ = scene
    path = tmp_path / "current.png"
    cv2.imwrite(str(path), current)
    from_path = detector.detect(cv2.cvtColor(goal, cv2.COLOR_BGR2BGRA), path)
    from_array = detector.detect(goal, current)
    assert np.array_equal(from_path.mask, from_array.mask)
    gray = detector.detect(cv2.cvtColor(goal, cv2.COLOR_BGR2GRAY), cv2.resize(current, (300, 200)))
    assert gray.mask.shape == (200, 300)


def test_regions_of_a_known_mask():
    mask = np.zeros((20, 30), bool)
    mask[2:5, 3:9] = True  # 18 pixels
    mask[10:20, 25:30] = True  # 50 pixels
    mask[15, 0] = True  # 1 pixel
    mask[16, 1] = True  # touches the previous one diagonally: one 8-connected region
    probability = np.where(mask, 0.9, 0.1).astype(np.float32)
    probability[2, 3] = 0.0
    regions = find_regions(mask, probability)
    assert [(r.bbox, r.area) for r in regions] == [((25, 10, 5, 10), 50), ((3, 2, 6, 3), 18), ((0, 15, 2, 2), 2)]
    assert regions[1].mean_probability == pytest.approx((17 * 0.9) / 18, rel=1e-6)
    assert find_regions(np.zeros((4, 4), bool), np.zeros((4, 4), np.float32)) == []


@pytest.mark.parametrize("shape, blur", [((256, 256), 3), ((97, 131), 1), ((480, 640), 6)])
def test_regions_are_labelled_as_opencvs_default_labels_them(shape, blur):
    from rtd_edge.runtime.regions import _components

    rng = np.random.default_rng(blur)
    mask = cv2.GaussianBlur(rng.random(shape, np.float32), (0, 0), blur) > 0.52
    count, labels, stats, centroids = _components(mask)
    default = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    assert count == default[0] > 2
    for ours, theirs in zip((labels, stats, centroids), default[1:]):
        assert np.array_equal(ours, theirs)


def test_the_change_probability_is_the_logistic_of_the_margin():
    rng = np.random.default_rng(0)
    logits = (rng.standard_normal((1, 2, 64, 64)) * 30).astype(np.float32)
    logits[0, 0, 0, 0] = 200.0                              # exp overflows: probability 0
    probability, _ = decide(logits, 1)
    margin = logits[0, 1] - logits[0, 0]
    with np.errstate(over="ignore"):
        expected = (1.0 / (1.0 + np.exp(-margin))).astype(np.float32)
    assert probability.dtype == np.float32 and np.array_equal(probability, expected)
    assert probability[0, 0] == 0.0


def test_argmax_ties_go_to_class_zero_and_threshold_is_strict():
    logits = np.array([[0.0, 0.0, 0.0, 0.0], [0.0, 1e-6, -1e-6, 3.0]], np.float32).reshape(1, 2, 1, 4)
    probability, mask = decide(logits, changed_class=1)
    assert mask.tolist() == [[False, True, False, True]]  # the tie is not a change
    np.testing.assert_allclose(probability[0], [0.5, 0.50000025, 0.49999975, 1 / (1 + np.exp(-3))], rtol=1e-6)
    _, class_zero = decide(logits, changed_class=0)
    assert class_zero.tolist() == [[True, False, True, False]]  # a tie is class 0's
    assert decide(logits, 1, threshold=0.5)[1].tolist() == [[False, True, False, True]]
    assert decide(logits, 1, threshold=0.9)[1].tolist() == [[False, False, False, True]]


def test_threshold_differs_from_argmax_on_the_detector(detector, scene):
    goal, current, _ = scene
    argmax = detector.detect(goal, current).mask
    # Background pixels have logit -0.1: probability 0.475 (kept where goal and current look alike too).
    assert detector.detect(goal, current, threshold=0.4, min_difference=0).mask.all()
    assert np.array_equal(detector.detect(goal, current, threshold=0.5).mask, argmax)
    assert not detector.detect(goal, current, threshold=0.999).mask.any()


def test_bad_settings_are_input_errors(tiny_model, detector, scene):
    goal, current, _ = scene
    for threshold in (-0.1, 1.5, float("nan")):
        with pytest.raises(InputError, match="threshold must be a number between 0 and 1"):
            detector.detect(goal, current, threshold=threshold)
    for threads in (0, -2, 1.5):
        with pytest.raises(InputError, match="threads must be a positive integer"):
            open_detector(tiny_model, threads=threads, backend="onnxruntime")
    for min_difference in (-1, 256, float("nan"), True):
        with pytest.raises(InputError, match="min_difference must be a number of grey levels"):
            detector.detect(goal, current, min_difference=min_difference)


# --- regions where nothing looks different --------------------------------------------------------

def test_identical_images_give_no_region_whatever_the_network_marks(make_model):
    """The channel0 graph marks every pixel of a red image changed: the pair is identical, so nothing is."""
    red = np.zeros((256, 256, 3), np.uint8)
    red[:, :, 2] = 255
    detector = open_detector(make_model(graph="channel0", meta={"color_order": "RGB"}), backend="onnxruntime")
    assert detector.detect(red, red, min_difference=0).mask.all()   # the network's own answer
    result = detector.detect(red, red)
    assert not result.mask.any() and result.regions == []


def test_a_region_is_kept_where_the_images_differ_and_dropped_where_they_look_alike():
    from rtd_edge.runtime.regions import MIN_DIFFERENCE, drop_alike_regions

    rng = np.random.default_rng(1)
    goal = rng.integers(60, 120, size=(128, 128, 3), dtype=np.uint8)
    # the current: the goal with sensor noise (sigma 4 grey levels) and one patch 40 levels brighter
    current = np.clip(goal + rng.normal(0, 4, goal.shape), 0, 255).astype(np.uint8)
    current[10:40, 10:40] = np.clip(current[10:40, 10:40].astype(int) + 40, 0, 255)
    mask = np.zeros((128, 128), bool)
    mask[5:45, 5:45] = True      # the patch and a rim around it: one region, kept whole
    mask[80:110, 80:110] = True  # noise alone under it: dropped
    kept = drop_alike_regions(mask, goal, current, MIN_DIFFERENCE)
    assert kept[5:45, 5:45].all() and not kept[80:110, 80:110].any()
    assert np.array_equal(drop_alike_regions(mask, goal, current, 0), mask)


def test_the_check_around_the_mask_alone_is_the_check_over_the_whole_image():
    """drop_alike_regions blurs only a window around the mask: the same answer as over the whole image, the
    windows at the image's edges included."""
    from rtd_edge.runtime.regions import SMALLEST_TARGET_PX, drop_alike_regions, region_areas

    def whole_image(mask, goal, current, min_difference):
        labels, areas = region_areas(mask)
        blurred = [cv2.GaussianBlur(image, (5, 5), 1.0).astype(int) for image in (goal, current)]
        differs = np.abs(blurred[0] - blurred[1]).max(axis=2) >= min_difference
        keep = np.bincount(labels[mask & differs], minlength=len(areas)) >= np.minimum(areas, SMALLEST_TARGET_PX)
        keep[0] = False
        return keep[labels]

    rng = np.random.default_rng(0)
    for case in range(150):
        height, width = rng.integers(8, 80, 2)
        goal = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
        current = goal.copy()
        y, x = rng.integers(0, height), rng.integers(0, width)
        current[y:y + rng.integers(1, 20), x:x + rng.integers(1, 20)] = rng.integers(0, 255, 3)
        current = np.clip(current + rng.normal(0, rng.uniform(0, 15), current.shape), 0, 255).astype(np.uint8)
        mask = rng.random((height, width)) < rng.uniform(0.001, 0.3)
        for min_difference in (1, 12, 40):
            assert np.array_equal(drop_alike_regions(mask, goal, current, min_difference),
                                  whole_image(mask, goal, current, min_difference)), (case, min_difference)


def test_a_large_region_around_a_small_change_stays(detector, scene):
    goal, current, _ = scene
    everything = detector.detect(goal, current, threshold=0.4, min_difference=0).mask
    gated = detector.detect(goal, current, threshold=0.4).mask
    # one region, the whole image: the two boxes (1 % of it) differ within it
    assert everything.all() and np.array_equal(gated, everything)


def test_a_network_that_outputs_nan_is_a_runtime_failure(make_model, scene):
    goal, current, _ = scene
    with pytest.raises(RuntimeFailure, match="non-finite logits"):
        open_detector(make_model(graph="nan"), backend="onnxruntime").detect(goal, current)


# --- outputs -----------------------------------------------------------------------------------

def test_outputs_round_trip(detector, scene, tmp_path):
    goal, current, boxes = scene
    big = cv2.resize(current, (512, 384), interpolation=cv2.INTER_LINEAR)
    result = detector.detect(goal, big)

    save_mask(tmp_path / "mask.png", result.mask)
    mask = cv2.imread(str(tmp_path / "mask.png"), cv2.IMREAD_UNCHANGED)
    assert mask.dtype == np.uint8 and mask.shape == (384, 512)
    assert set(np.unique(mask)) == {0, 255} and np.array_equal(mask == 255, result.mask)

    save_probability(tmp_path / "p.npy", result.probability)
    probs = np.load(tmp_path / "p.npy")
    assert probs.dtype == np.float32 and np.array_equal(probs, result.probability)

    save_report(tmp_path / "r.json", result, goal="g.png")
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["goal"] == "g.png" and report["image_size"] == {"width": 512, "height": 384}
    assert [r["bbox"] for r in report["regions"]] == [list(r.bbox) for r in result.regions]
    assert set(report["timings_ms"]) == {"preprocess", "inference", "postprocess"}

    save_overlay(tmp_path / "o.png", big, result)
    overlay = cv2.imread(str(tmp_path / "o.png"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(overlay, render_overlay(big, result)) and overlay.shape == (384, 512, 3)


def test_overlay_tints_and_outlines_each_region_in_a_colour_that_stands_out(detector, scene):
    from rtd_edge.runtime.outputs import REGION_BGR, RIM_BGR

    goal, current, boxes = scene
    result = detector.detect(goal, current)
    x, y, w, h = boxes[0]
    for background, colour in ((250, REGION_BGR[1]), (20, REGION_BGR[0]), ((0, 60, 230), REGION_BGR[1])):
        scene_now = current.copy()
        scene_now[y:y + h, x:x + w] = background          # white, black and red-orange objects
        overlay = render_overlay(scene_now, result)
        assert tuple(overlay[y, x + 5]) == colour         # the outline along the region's top edge
        assert tuple(overlay[y - 1, x + 5]) == RIM_BGR or y - 1 < 0   # its dark rim just outside
        tinted = overlay[y + 5, x + 5].astype(int)
        assert np.abs(tinted - scene_now[y + 5, x + 5]).max() > 30   # the tint shows
    untouched = np.ones((256, 256), bool)
    for bx, by, bw, bh in boxes:
        untouched[max(0, by - 3):by + bh + 3, max(0, bx - 3):bx + bw + 3] = False
        untouched[max(0, by - 24):by, max(0, bx - 60):bx + 80] = False  # its label above its box, in the image
    untouched[-20:] = False                                # the legend line at the bottom
    assert np.array_equal(overlay[untouched], scene_now[untouched])


def test_a_failed_write_leaves_the_existing_file_untouched(detector, scene, tmp_path, monkeypatch):
    goal, current, _ = scene
    result = detector.detect(goal, current)
    target = tmp_path / "mask.png"
    target.write_bytes(b"the previous mask")

    real_write = Path.write_bytes

    def write_half_then_fail(self, data):
        real_write(self, data[: len(data) // 2])
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Path, "write_bytes", write_half_then_fail)
    with pytest.raises(WriteFailure, match=r"mask.png: cannot write \(No space left on device\)"):
        save_mask(target, result.mask)
    assert target.read_bytes() == b"the previous mask"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mask.png"]  # no temporary file left


# --- torch-free ----------------------------------------------------------------------------------

# OpenVINO is its backend's alone; torch the torch backend's, which opens checkpoints with rtd_edge.network and is
# imported only when one is opened (the registry names its module).
ALLOWED_IMPORTS = {"cv2", "numpy", "onnxruntime", "__future__", "rtd_edge.errors", "rtd_edge.files", "rtd_edge.model",
                   "rtd_edge.runtime"}
# The ROS node is the [ros] extra: rclpy, its message packages, and rcl_interfaces (its parameter types,
# installed with rclpy and declared in the extra since the node imports it).
EXTRA_IMPORTS = {"backends/openvino.py": {"openvino"},
                 "backends/torch.py": {"torch", "rtd_edge.network"},
                 "ros_node.py": {"rclpy", "rcl_interfaces", "sensor_msgs", "std_msgs", "std_srvs", "diagnostic_msgs"}}
STDLIB = set(sys.stdlib_module_names)


def test_runtime_imports_only_what_the_base_install_has():
    sources = sorted(RUNTIME_DIR.rglob("*.py"))
    assert RUNTIME_DIR / "backends" / "openvino.py" in sources
    for source in sources:
        allowed_here = ALLOWED_IMPORTS | EXTRA_IMPORTS.get(source.relative_to(RUNTIME_DIR).as_posix(), set())
        for node in ast.walk(ast.parse(source.read_text())):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):  # "from rtd_edge.model import contract": rtd_edge.model.contract
                names = [f"{node.module}.{alias.name}" for alias in node.names]
            else:
                continue
            for name in names:
                allowed = name.split(".")[0] in STDLIB or any(
                    name == ok or name.startswith(ok + ".") for ok in allowed_here)
                assert allowed, f"{source.name} imports {name}"


def test_runtime_detects_where_torch_cannot_be_imported(tmp_path, tiny_model, scene, torch_blocked_env):
    goal, current, boxes = scene
    cv2.imwrite(str(tmp_path / "goal.png"), goal)
    cv2.imwrite(str(tmp_path / "current.png"), current)
    script = textwrap.dedent(f"""
        import sys
        try:
            import torch
        except ImportError:
            pass
        else:
            sys.exit("torch is importable: the test proves nothing")
        from rtd_edge.runtime import BACKENDS, backends, open_detector, save_mask
        goal, current = {str(tmp_path / 'goal.png')!r}, {str(tmp_path / 'current.png')!r}
        result = open_detector({str(tiny_model)!r}, threads=1, backend="onnxruntime").detect(goal, current)
        save_mask({str(tmp_path / 'mask.png')!r}, result.mask)
        # every torch-free backend installed here answers the same
        others = [name for name in BACKENDS if name != "torch" and backends.installed(name)]
        assert not backends.installed("torch")
        for name in others:
            assert open_detector({str(tiny_model)!r}, 1, name).detect(goal, current).regions == result.regions, name
        assert "torch" not in sys.modules
        print([r.bbox for r in result.regions], others)
    """)
    done = subprocess.run([sys.executable, "-c", script], env=torch_blocked_env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    expected = ["onnxruntime", "openvino"] if backends.installed("openvino") else ["onnxruntime"]
    assert done.stdout.strip() == f"{[tuple(b) for b in boxes]} {expected}"
    assert (tmp_path / "mask.png").is_file()


def test_the_runtime_loads_each_piece_on_first_use(tiny_model):
    """The CLI's parser (--backend choices from the registry) loads no numpy, OpenCV or onnxruntime, and
    the dataset engine writes its PNGs without onnxruntime (rtd_edge.runtime imports its names lazily)."""
    script = textwrap.dedent("""
        import sys
        import rtd_edge.cli
        rtd_edge.cli.build_parser()
        print(sorted(m for m in ("numpy", "cv2", "onnxruntime") if m in sys.modules))
        import rtd_edge.sim.writer, rtd_edge.evaluation.report
        print("onnxruntime" in sys.modules)
        from rtd_edge.runtime import Detector, open_detector
        print("onnxruntime" in sys.modules, Detector.__module__)
        open_detector(sys.argv[1], backend="onnxruntime")
        print("onnxruntime" in sys.modules)
    """)
    done = subprocess.run([sys.executable, "-c", script, str(tiny_model)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == ["[]", "False", "False rtd_edge.runtime.detector", "True"]


def test_api_arguments_take_numpy_integers_and_refuse_booleans_and_strings(tiny_model, scene):
    import numpy as np

    from rtd_edge.errors import InputError
    from rtd_edge.runtime import open_detector

    goal, current, _ = scene
    detector = open_detector(tiny_model, threads=np.int64(1))
    assert detector.detect(goal, current, min_area=np.int64(10)).mask.shape == current.shape[:2]
    assert detector.detect(goal, current, threshold=np.float32(0.5)).mask.any()
    for bad in (True, "0.5"):
        with pytest.raises(InputError, match="threshold must be a number between 0 and 1"):
            detector.detect(goal, current, threshold=bad)
    with pytest.raises(InputError, match="min_area"):
        detector.detect(goal, current, min_area=np.bool_(True))
    with pytest.raises(InputError, match="current image: an empty path"):
        detector.detect(goal, "")


def test_a_detector_closes_and_is_a_context_manager(tiny_model, scene):
    from rtd_edge.errors import InputError
    from rtd_edge.runtime import open_detector

    goal, current, _ = scene
    with open_detector(tiny_model, threads=1) as detector:
        assert detector.detect(goal, current).mask.any()
    assert detector.closed
    with pytest.raises(InputError, match="this detector was closed"):
        detector.detect(goal, current)
    detector.close()   # twice is fine


def test_the_contract_is_read_without_a_session_as_onnxruntime_reads_it(cached_model, tmp_path):
    import onnxruntime as ort

    from rtd_edge.model import contract
    from rtd_edge.model.protobuf import read_onnx
    from rtd_edge.runtime import read_model_file

    for path in (cached_model, *contract.goal_cache_paths(cached_model)):
        metadata, inputs, outputs = read_onnx(path).interface
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        assert metadata == session.get_modelmeta().custom_metadata_map
        for ours, theirs in ((inputs, session.get_inputs()), (outputs, session.get_outputs())):
            assert [(a.name, a.type, list(a.shape)) for a in ours] == [(a.name, a.type, a.shape) for a in theirs]
    assert read_model_file(cached_model) == open_detector(cached_model, backend="onnxruntime").info
    text = tmp_path / "notes.onnx"
    text.write_bytes(b"\xff" * 64)
    with pytest.raises(InputError, match="notes.onnx"):
        read_model_file(text)
