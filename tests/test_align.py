"""--align: registering the current image to the goal (runtime/align.py), detection on the aligned pair, the mask
mapped back to the current's pixels, the border the goal does not see unknown; and the commands that take it."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

import rtd_edge.cli
from rtd_edge.benchmarks.align_cost import return_pose
from rtd_edge.errors import InputError
from rtd_edge.runtime import align, open_detector

CORNER_TOLERANCE_PX = 0.5   # the bar for the recovered transform
MARGIN = 48                 # world pixels around the goal's view: the current sees past the goal, never past the world


def world(height: int, width: int, seed: int, blur: float = 1.2) -> np.ndarray:
    """A textured BGR image of rectangles and discs (deterministic): corners for the features to find, softened
    by a Gaussian of ``blur`` pixels (the more, the less a resampling changes it, and the less sharp the corners)."""
    rng = np.random.default_rng(seed)
    image = np.full((height, width, 3), 128, np.uint8)
    for _ in range(height * width // 300):
        x, y = (int(v) for v in rng.integers(0, (width, height)))
        size = int(rng.integers(3, max(4, width // 12)))
        colour = tuple(int(v) for v in rng.integers(0, 256, 3))
        if rng.random() < 0.5:
            cv2.rectangle(image, (x, y), (x + size, y + int(size * rng.uniform(0.5, 1.5))), colour, -1)
        else:
            cv2.circle(image, (x, y), size // 2, colour, -1)
    return cv2.GaussianBlur(image, (0, 0), blur)


def views(shape, homography, seed=1, current_shape=None, blur=1.2):
    """(goal, current): the goal a window of a larger world, the current what ``homography`` says it sees."""
    height, width = shape
    current_height, current_width = current_shape or shape
    scene = world(height + 2 * MARGIN, width + 2 * MARGIN, seed, blur)
    goal = scene[MARGIN:MARGIN + height, MARGIN:MARGIN + width].copy()
    into_world = np.array([[1, 0, MARGIN], [0, 1, MARGIN], [0, 0, 1]]) @ homography
    current = cv2.warpPerspective(scene, into_world, (current_width, current_height),
                                  flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)
    return goal, current


def corners(shape) -> np.ndarray:
    height, width = shape
    return np.array([[[0, 0]], [[width - 1, 0]], [[width - 1, height - 1]], [[0, height - 1]]], np.float64)


def corner_error(found: np.ndarray, truth: np.ndarray, shape) -> float:
    return float(np.abs(cv2.perspectiveTransform(corners(shape), found)
                        - cv2.perspectiveTransform(corners(shape), truth)).max())


@pytest.mark.parametrize("shape, pose", [
    ((256, 256), {}),
    ((256, 256), {"degrees": -4.0, "scale": 0.98, "shift": (-6.0, 5.0), "perspective": (-2e-5, 1e-5)}),
    ((480, 640), {}),
    ((480, 640), {"degrees": 2.0, "scale": 1.03, "shift": (7.0, 4.0), "perspective": (1e-5, 2e-5)}),
])
def test_a_known_homography_is_recovered_within_half_a_pixel_at_every_corner(shape, pose):
    truth = return_pose(shape, **pose)
    goal, current = views(shape, truth)
    alignment = align.register(align.goal_view(goal), current)
    assert alignment.aligned, alignment.reason
    assert corner_error(alignment.homography, truth, shape) <= CORNER_TOLERANCE_PX
    # the untouched pose is far beyond the tolerance: the check measures the registration, not the pose
    assert corner_error(np.eye(3), truth, shape) > 4 * CORNER_TOLERANCE_PX


def test_registration_is_deterministic():
    goal, current = views((256, 256), return_pose((256, 256)))
    first, second = (align.register(align.goal_view(goal), current) for _ in range(2))
    assert first.aligned and np.array_equal(first.homography, second.homography) and first.inliers == second.inliers


def test_identical_images_give_the_identity():
    goal, _ = views((256, 256), np.eye(3))
    alignment = align.register(align.goal_view(goal), goal)
    assert alignment.aligned
    assert corner_error(alignment.homography, np.eye(3), goal.shape[:2]) < CORNER_TOLERANCE_PX / 50


def test_a_moved_square_is_found_at_its_place_in_the_current_image(tiny_model):
    # The current at 1.5 times the goal's size: the mask comes back through both resizings and the homography.
    truth = return_pose((256, 256)) @ align.resizing((384, 384), (256, 256))
    # softer texture: the pixel-difference network marks no resampling edges, so every changed pixel is the square's
    goal, current = views((256, 256), truth, current_shape=(384, 384), blur=2.0)
    x, y, side = 150, 120, 60
    current[y:y + side, x:x + side] = 250
    detector = open_detector(tiny_model, backend="onnxruntime")   # a pixel-difference network: exact geometry
    result = detector.detect(goal, current, align=True)
    assert result.alignment.aligned and result.mask.shape == current.shape[:2]
    square = np.zeros(current.shape[:2], bool)
    square[y:y + side, x:x + side] = True
    slack = np.ones((7, 7), np.uint8)   # 3 px: two nearest-neighbour mappings of model pixels 1.5 px wide
    inside = cv2.erode(square.view(np.uint8), slack).view(bool)
    around = cv2.dilate(square.view(np.uint8), slack).view(bool)
    assert result.mask[inside].all() and not result.mask[~around].any()
    assert len(result.regions) == 1
    unaligned = detector.detect(goal, current)
    assert unaligned.mask[~around].mean() > 10 * result.mask[~around].mean() + 0.01   # the pose error everywhere


def test_the_border_the_goal_does_not_see_is_unknown_not_changed(tiny_model):
    truth = return_pose((256, 256), degrees=0.0, scale=1.0, shift=(30.0, 0.0), perspective=(0.0, 0.0))
    goal, current = views((256, 256), truth)   # the current's right 30 columns are beyond the goal's view
    result = open_detector(tiny_model, backend="onnxruntime").detect(goal, current, align=True)
    assert result.alignment.aligned
    beyond = np.zeros(goal.shape[:2], bool)
    beyond[:, 256 - 30:] = True
    band = cv2.dilate(beyond.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool) & ~cv2.erode(
        beyond.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)   # a pixel either side of the edge
    assert not result.valid[beyond & ~band].any() and result.valid[~beyond & ~band].all()
    assert not result.mask[~result.valid].any()
    assert not result.probability[:, 256 - 28:].any()   # the probability, at the model's grid, is 0 there too
    report = result.to_dict()["alignment"]
    assert report["aligned"] and report["known_fraction"] == pytest.approx(result.valid.mean())


def test_a_flat_grey_image_falls_back_to_the_unaligned_pair_and_says_so(tiny_model):
    goal = np.full((256, 256, 3), 128, np.uint8)
    current = goal.copy()
    current[100:140, 60:100] = 250
    detector = open_detector(tiny_model, backend="onnxruntime")
    result = detector.detect(goal, current, align=True)
    assert not result.alignment.aligned and result.alignment.homography is None
    assert "too few features" in result.alignment.reason
    assert result.valid.all() and np.array_equal(result.mask, detector.detect(goal, current).mask)
    assert result.to_dict()["alignment"]["reason"] == result.alignment.reason


@pytest.mark.parametrize("shape", [(1, 1), (1, 5000), (5000, 1)])   # (1, 5000): ORB itself refuses it
def test_images_too_small_or_thin_to_register_fall_back(tiny_model, shape):
    image = np.random.default_rng(0).integers(0, 256, (*shape, 3), dtype=np.uint8)
    result = open_detector(tiny_model, backend="onnxruntime").detect(image, image, align=True)
    assert not result.alignment.aligned and result.alignment.reason and result.mask.shape == shape


def test_unrelated_images_are_not_aligned():
    goal = world(256, 256, seed=1)
    noise = np.random.default_rng(2).integers(0, 256, (256, 256, 3), dtype=np.uint8)
    alignment = align.register(align.goal_view(goal), noise)
    assert not alignment.aligned and alignment.reason


@pytest.mark.parametrize("homography, problem", [
    (np.diag([2.0, 2.0, 1.0]), "implausible scale"),
    (np.diag([-1.0, 1.0, 1.0]) + np.array([[0, 0, 255], [0, 0, 0], [0, 0, 0]]), "mirrors"),
    (np.array([[1.0, 0.9, 0], [0, 1, 0], [0, 0, 1]]), "implausible shear"),
    (np.array([[1.0, 0, 0], [0, 1, 0], [-0.01, 0, 1]]), "through infinity"),
    (np.array([[1.0, 0, 180], [0, 1, 0], [0, 0, 1]]), "barely overlap"),
    (np.full((3, 3), np.nan), "not finite"),
])
def test_implausible_homographies_are_refused(homography, problem):
    assert problem in align.implausibility(homography, (256, 256), (256, 256))
    assert align.implausibility(np.eye(3), (256, 256), (256, 256)) == ""


def test_another_camera_resolution_is_no_zoom():
    assert align.implausibility(align.resizing((480, 640), (240, 320)), (480, 640), (240, 320)) == ""


def test_goal_features_keep_what_alignment_needs():
    truth = return_pose((256, 256))
    goal, current = views((256, 256), truth)
    detector = open_detector("small", backend="onnxruntime")
    direct = detector.detect(goal, current, align=True)
    cached = detector.detect(detector.encode_goal(goal, align=True), current, align=True)
    assert cached.alignment.aligned and np.array_equal(cached.alignment.homography, direct.alignment.homography)
    assert np.array_equal(cached.valid, direct.valid) and cached.mask.shape == current.shape[:2]
    assert set(cached.timings) == {"preprocess", "align", "inference", "postprocess"}
    with pytest.raises(InputError, match="align=True"):
        detector.detect(detector.encode_goal(goal), current, align=True)


def _room_pair(tmp_path):
    """The bundled example pair, the current seen again from a pose 3 degrees off and at 320 x 240."""
    goal = cv2.imread("examples/room_goal.png")
    into_current = return_pose((256, 256)) @ align.resizing((240, 320), (256, 256))
    current = cv2.warpPerspective(cv2.imread("examples/room_cur.png"), into_current, (320, 240),
                                  flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)
    cv2.imwrite(str(tmp_path / "goal.png"), goal)
    cv2.imwrite(str(tmp_path / "current.png"), current)
    return tmp_path / "goal.png", tmp_path / "current.png"


def test_infer_align_writes_the_mask_at_the_current_images_size(cli, tmp_path):
    goal, current = _room_pair(tmp_path)
    code, out, err = cli(goal, current, "--align", "-o", tmp_path / "mask.png", "--json", tmp_path / "r.json")
    assert code == 0, err
    assert cv2.imread(str(tmp_path / "mask.png"), cv2.IMREAD_UNCHANGED).shape == (240, 320)
    assert "align " in out and "; aligned (" in out
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["alignment"]["aligned"] and np.array(report["alignment"]["homography"]).shape == (3, 3)
    assert 0 < report["alignment"]["known_fraction"] < 1 and "align" in report["timings_ms"]


def test_infer_align_on_a_pair_it_cannot_register_says_so(cli, tmp_path):
    for name in ("goal.png", "current.png"):
        cv2.imwrite(str(tmp_path / name), np.full((64, 64, 3), 90, np.uint8))
    code, out, err = cli(tmp_path / "goal.png", tmp_path / "current.png", "--align")
    assert code == 0, err
    assert "; not aligned (too few features" in out


def test_eval_and_bench_take_align(toy_dataset, tiny_model, tmp_path, capsys):
    code = rtd_edge.cli.main(["eval", "--model", str(tiny_model), "--data", str(toy_dataset), "--align",
                              "--json", str(tmp_path / "e.json")])
    assert code == 0 and json.loads((tmp_path / "e.json").read_text())["align"] is True
    code = rtd_edge.cli.main(["bench", "--model", str(tiny_model), "--align", "--runs", "1", "--warmup", "0",
                              "--threads", "1", "--json", str(tmp_path / "b.json")])
    assert code == 0
    assert json.loads((tmp_path / "b.json").read_text())["registration"]["p50_ms"] > 0
    assert "registration alone" in capsys.readouterr().out


def test_where_features_find_nothing_ecc_registers_within_a_pixel():
    # a smooth world (blur 6: no corner for ORB), darker in the current (a change of light): the intensities
    shape = (256, 256)
    truth = return_pose(shape, degrees=2.0, scale=1.02, shift=(5.0, -3.0))
    goal, current = views(shape, truth, blur=6.0)
    current = cv2.convertScaleAbs(current, alpha=0.8, beta=10)
    view = align.goal_view(goal)
    assert not align._register_by_features(view, current, align._registration_grey(current)).aligned
    alignment = align.register(view, current)
    assert alignment.aligned and alignment.method == "ecc", alignment.reason
    assert alignment.describe() == "by ECC" and alignment.to_dict()["method"] == "ecc"
    assert corner_error(alignment.homography, truth, shape) <= 1.0
    assert corner_error(np.eye(3), truth, shape) > 4.0


def test_ecc_does_not_align_what_it_cannot_improve():
    goal, _ = views((256, 256), np.eye(3), blur=6.0)
    other, _ = views((256, 256), np.eye(3), seed=7, blur=6.0)   # another smooth world: nothing to register
    alignment = align._register_by_intensity(align.goal_view(goal), other, align._registration_grey(other))
    assert not alignment.aligned and "ECC" in alignment.reason


def test_training_pairs_are_registered_as_detect_registers_them():
    from rtd_edge.data.torch_dataset import homography_to_goal, into_goal_frame

    shape = (256, 256)
    truth = return_pose(shape, degrees=3.0, scale=1.02, shift=(6.0, -4.0))
    goal, current = views(shape, truth)
    mask = np.zeros(shape, bool)
    mask[100:140, 90:130] = True                       # a label in the current's frame
    homography = homography_to_goal(goal, current)
    assert homography is not None and corner_error(homography, truth, shape) <= CORNER_TOLERANCE_PX
    _, aligned, moved = into_goal_frame(goal, current, mask, homography)
    expected = cv2.warpPerspective(mask.astype(np.uint8), truth, shape[::-1], flags=cv2.INTER_NEAREST) > 0
    assert (moved != expected).sum() <= 0.05 * expected.sum()     # the label moved with the photo
    inside = cv2.erode(np.ones(shape, np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
    assert np.abs(aligned.astype(int) - goal.astype(int))[inside].mean() < 6    # the photo now sits on the goal
