"""Registering the current image to the goal (``--align``): a homography from the current's pixels to the goal's.

A robot that returns to a viewpoint is off by centimetres and degrees; the network then sees every
edge of the room as moved. Here ORB features of the two images are matched (Lowe's ratio test), a
homography is fitted to the matches by MAGSAC++, then refined: the inliers are tracked into the goal
with pyramidal Lucas-Kanade from where the first fit puts them (sub-pixel, where ORB's keypoints sit
on pyramid levels of whole pixels) and the homography is fitted again to the tracks. ECC refinement
was tried instead and left out: from the true homography it drifted by 0.3 to 0.8 px on the synthetic
test pairs (its Gaussian smoothing and the interpolated current bias it), where the tracks land within
0.1 px. Every step is deterministic (OpenCV's USAC seeds its own generator).

Registration runs at REGISTRATION_SIDE pixels on the longer side, whatever the images' sizes: small
images gain keypoints, large ones cost no more. A fit that is not plausible for a robot's return
(too few inliers, mapping through infinity or mirrored, scale or shear beyond the limits below, views
that barely overlap) is refused with the reason, and the caller detects on the unaligned pair.

Coordinates are OpenCV's: x (column) then y (row), pixel centres at whole numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from rtd_edge.runtime.images import opencv_reason

REGISTRATION_SIDE = 512      # pixels on the longer side of both images while registering
FEATURES = 1000              # ORB keypoints per image at most: matching costs their product (2,000: five times 1,000's)
# ORB's FAST corner threshold (OpenCV's default 20): at 7 a blurred, noisy or dim room still gives keypoints
# (the robot profile's valid pairs: 45 of 60 registered against 34 at 20)
FAST_THRESHOLD = 7
# Where features find no homography (a plain wall, a blurred photo), ECC on the images' intensities:
# accepted when its correlation reaches ECC_MIN_CORRELATION and beats the unaligned pair's by ECC_GAIN
ECC_SIDE = 256               # ECC's finest level, pixels on the longer side (coarse levels at 1/2 and 1/4)
ECC_MIN_CORRELATION = 0.8
ECC_GAIN = 0.02
RATIO = 0.8                  # Lowe's ratio test: best match closer than this share of the second best
MIN_INLIERS = 20             # fewer matches consistent with one homography: no registration
FIT_PX = 3.0                 # MAGSAC++'s inlier threshold on the ORB matches (registration pixels)
TRACK_FIT_PX = 1.0           # and on the sub-pixel tracks
TRACK_WINDOW = 21            # Lucas-Kanade's window (registration pixels)
MAX_SCALE = 1.5              # local zoom at any corner of the current image, either way
MAX_SHEAR = 1.5              # ratio of the local stretch along two axes at any corner
MIN_OVERLAP = 0.5            # share of the current image the goal must see


@dataclass(frozen=True)
class GoalView:
    """What registration needs of the goal image, made once per goal (goal caching keeps it)."""

    shape: tuple[int, int]      # the goal image's height and width
    grey: np.ndarray            # its grey image at the registration resolution
    points: np.ndarray          # its ORB keypoints there, N x 2 float32
    descriptors: np.ndarray     # their ORB descriptors, N x 32 uint8 (N may be 0)


@dataclass(frozen=True)
class Alignment:
    """How the current image was registered to the goal, or why it was not."""

    aligned: bool
    homography: np.ndarray | None = None   # 3 x 3 float64: current pixels -> goal pixels; None when not aligned
    inliers: int = 0                       # matches the homography explains
    reason: str = ""                       # why it was not aligned ("" when it was)
    method: str = "features"               # what found it: "features" (ORB matches) or "ecc" (the intensities)

    def describe(self) -> str:
        """How it was found, for a summary line: "12 inliers" or "by ECC"."""
        return f"{self.inliers} inliers" if self.method == "features" else "by ECC"

    def to_dict(self) -> dict:
        return {"aligned": self.aligned, "method": self.method if self.aligned else None,
                "reason": self.reason or None, "inliers": self.inliers,
                "homography": None if self.homography is None else self.homography.tolist()}


def goal_view(goal: np.ndarray) -> GoalView:
    """The goal's side of registration, from its BGR uint8 image."""
    grey = _registration_grey(goal)
    points, descriptors = _features(grey)
    return GoalView(goal.shape[:2], grey, points, descriptors)


def register(goal: GoalView, current: np.ndarray) -> Alignment:
    """The homography that maps the current image (BGR uint8) onto the goal, or an Alignment saying why not."""
    try:
        return _register(goal, current)
    except cv2.error as err:   # an image OpenCV's steps refuse (e.g. a strip one pixel high): detected unaligned
        return _failed(f"OpenCV refused the pair: {opencv_reason(err)}")


def _register(goal: GoalView, current: np.ndarray) -> Alignment:
    """The features' homography, or where they find none ECC's; then the one plausibility check for either."""
    grey = _registration_grey(current)
    fit = _register_by_features(goal, current, grey)
    failed_before = ""
    if not fit.aligned:
        failed_before = f"{fit.reason}; "
        fit = _register_by_intensity(goal, current, grey)
        if not fit.aligned:
            return _failed(failed_before + fit.reason)
    problem = implausibility(fit.homography, current.shape[:2], goal.shape)
    return _failed(failed_before + problem) if problem else fit


def _register_by_intensity(goal: GoalView, current: np.ndarray, grey: np.ndarray) -> Alignment:
    """ECC's homography from the current to the goal (not yet checked for plausibility), coarse to fine from
    the identity (it converges within a robot's return error), or why not. Its correlation is on images
    normalised in mean and contrast, so a change of light does not stop it; a fit must correlate better than
    the pair as it is."""
    scale = ECC_SIDE / max(grey.shape)
    blur = lambda image: cv2.GaussianBlur(  # noqa: E731
        cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA).astype(np.float32), (0, 0), 1.0)
    goal_small, current_small = _same_size(blur(goal.grey), blur(grey))
    fit = np.eye(3, dtype=np.float32)             # ECC's warp: goal pixels -> current pixels
    correlation = 0.0
    for level in (0.25, 0.5, 1.0):
        to_level = np.diag([level, level, 1.0]).astype(np.float32)
        template = cv2.resize(goal_small, None, fx=level, fy=level, interpolation=cv2.INTER_AREA)
        moving = cv2.resize(current_small, None, fx=level, fy=level, interpolation=cv2.INTER_AREA)
        guess = (to_level @ fit @ np.linalg.inv(to_level)).astype(np.float32)
        try:
            correlation, guess = cv2.findTransformECC(
                template, moving, guess, cv2.MOTION_HOMOGRAPHY,
                (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4), None, 1)
        except cv2.error as err:   # no convergence: a flat image or a view too far off
            return _failed(f"ECC found no fit ({opencv_reason(err)})")
        fit = np.linalg.inv(to_level) @ guess @ to_level
    unaligned = float(np.corrcoef(goal_small.ravel(), current_small.ravel())[0, 1])
    if not correlation >= max(ECC_MIN_CORRELATION, unaligned + ECC_GAIN):   # NaN (a flat image) fails too
        return _failed(f"ECC's fit correlates {correlation:.2f} against {unaligned:.2f} unaligned")
    grid = (round(grey.shape[0] * scale), round(grey.shape[1] * scale))
    goal_grid = (round(goal.grey.shape[0] * scale), round(goal.grey.shape[1] * scale))
    homography = _to_image_pixels(np.linalg.inv(fit.astype(np.float64)), current.shape[:2], grid, goal.shape,
                                  goal_grid)
    return Alignment(True, homography, 0, method="ecc")


def _register_by_features(goal: GoalView, current: np.ndarray, grey: np.ndarray) -> Alignment:
    """ORB's matches fitted by MAGSAC++ and refined by tracks (not yet checked for plausibility), or why not."""
    points, descriptors = _features(grey)
    if min(len(points), len(goal.points)) < MIN_INLIERS:
        return _failed(f"too few features ({len(goal.points)} in the goal, {len(points)} in the current; "
                       f"{MIN_INLIERS} needed)")
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(descriptors, goal.descriptors, k=2)
    good = [best for best, second in (p for p in pairs if len(p) == 2) if best.distance < RATIO * second.distance]
    if len(good) < MIN_INLIERS:
        return _failed(f"too few matches ({len(good)}; {MIN_INLIERS} needed)")
    source = points[[m.queryIdx for m in good]]
    target = goal.points[[m.trainIdx for m in good]]
    fit, inliers = _fit(source, target, FIT_PX)
    if fit is None:
        return _failed(f"too few inliers ({np.count_nonzero(inliers)} of {len(good)} matches; {MIN_INLIERS} needed)")
    refined, tracked_inliers = _refine(grey, goal.grey, source[inliers], fit)
    if refined is not None:   # else the tracks were lost (a blurred current): the fit to the matches stands
        fit, inliers = refined, tracked_inliers
    homography = _to_image_pixels(fit, current.shape[:2], grey.shape, goal.shape, goal.grey.shape)
    return Alignment(True, homography, int(np.count_nonzero(inliers)))


def implausibility(homography: np.ndarray, current_shape: tuple[int, int], goal_shape: tuple[int, int]) -> str:
    """Why ``homography`` cannot be a robot's return to its viewpoint ("" where it can)."""
    if not np.isfinite(homography).all():
        return "degenerate homography (not finite)"
    # as if the goal had the current's size: another camera resolution is no zoom
    homography = resizing(goal_shape, current_shape) @ homography
    height, width = current_shape
    corners = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], np.float64)
    mapped = np.c_[corners, np.ones(4)] @ homography.T
    if (mapped[:, 2] <= 1e-9).any():   # a corner at or beyond the horizon: the image folds through infinity
        return "degenerate homography (maps the current image through infinity)"
    for jacobian in _jacobians(homography, mapped):
        if np.linalg.det(jacobian) <= 0:
            return "degenerate homography (mirrors the image)"
        stretch = np.linalg.svd(jacobian, compute_uv=False)
        scale = float(np.sqrt(stretch[0] * stretch[1]))
        if not 1 / MAX_SCALE <= scale <= MAX_SCALE:
            return f"implausible scale (x{scale:.2f} at a corner; x{1 / MAX_SCALE:.2f} to x{MAX_SCALE:.2f} allowed)"
        if stretch[0] / stretch[1] > MAX_SHEAR:
            return f"implausible shear ({stretch[0] / stretch[1]:.2f}:1 at a corner; {MAX_SHEAR:.2f}:1 allowed)"
    quad = (mapped[:, :2] / mapped[:, 2:]).astype(np.float32)
    frame = np.array([[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5], [-0.5, height - 0.5]],
                     np.float32)
    shared, _ = cv2.intersectConvexConvex(quad, frame)
    overlap = shared / cv2.contourArea(quad)
    if overlap < MIN_OVERLAP:
        return f"the views barely overlap ({overlap:.0%} of the current image in the goal's; {MIN_OVERLAP:.0%} needed)"
    return ""


def model_homography(homography: np.ndarray, current_shape: tuple[int, int], goal_shape: tuple[int, int],
                     model_shape: tuple[int, int]) -> np.ndarray:
    """``homography`` between the model's grids: the current resized to the model's input -> the goal resized so."""
    return resizing(goal_shape, model_shape) @ homography @ np.linalg.inv(resizing(current_shape, model_shape))


def warp_into_goal(current: np.ndarray, goal: np.ndarray, homography: np.ndarray) -> np.ndarray:
    """The current image (h x w x C, a model grid) in the goal's frame (the goal's grid, its size).

    Where the current does not reach, the goal's own pixels: the network sees no change there
    (black would be a change, and spill into the pixels beside it), and the caller marks it unknown.
    """
    height, width = goal.shape[:2]
    # replicated, not black, beyond the edge: the pixels along it interpolate with their neighbours only
    warped = cv2.warpPerspective(current, homography, (width, height), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_REPLICATE)
    unseen = cv2.warpPerspective(np.ones(current.shape[:2], np.uint8), homography, (width, height),
                                 flags=cv2.INTER_NEAREST) == 0
    warped[unseen] = goal[unseen]
    return warped


def back_to_current(goal_frame: np.ndarray, homography: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A map in the goal's frame (a mask as uint8, or probabilities) sampled at the current's pixels
    (``shape``), nearest neighbour; 0 where the current sees beyond the goal."""
    return cv2.warpPerspective(goal_frame, homography, (shape[1], shape[0]),
                               flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderValue=0)


def known_pixels(homography: np.ndarray, current_shape: tuple[int, int], goal_shape: tuple[int, int]) -> np.ndarray:
    """bool, the current's size: True where the goal sees the same place (the pixels whose change is known)."""
    return back_to_current(np.ones(goal_shape, np.uint8), homography, current_shape).view(bool)


def resizing(source: tuple[int, int], target: tuple[int, int]) -> np.ndarray:
    """The 3 x 3 map of pixel coordinates that cv2.resize applies from ``source`` to ``target`` (height, width):
    pixel centres onto pixel centres."""
    sy, sx = target[0] / source[0], target[1] / source[1]
    return np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])


def _failed(reason: str) -> Alignment:
    return Alignment(False, reason=reason)


def _registration_grey(image: np.ndarray) -> np.ndarray:
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    scale = REGISTRATION_SIDE / max(grey.shape)
    size = (max(1, round(grey.shape[1] * scale)), max(1, round(grey.shape[0] * scale)))
    return cv2.resize(grey, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)


def _features(grey: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    try:
        keypoints, descriptors = cv2.ORB_create(FEATURES, fastThreshold=FAST_THRESHOLD).detectAndCompute(grey, None)
    except cv2.error:   # an image too thin for ORB's pyramid (a strip of a few pixels) has none to offer
        descriptors = None
    if descriptors is None:   # no keypoint at all (a flat or tiny image)
        return np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8)
    return np.array([k.pt for k in keypoints], np.float32).reshape(-1, 2), descriptors


def _fit(source: np.ndarray, target: np.ndarray, threshold: float) -> tuple[np.ndarray | None, np.ndarray]:
    """MAGSAC++'s homography from ``source`` to ``target`` points (None: none with MIN_INLIERS), and its inliers
    (bool, one per point)."""
    homography, inliers = cv2.findHomography(source, target, cv2.USAC_MAGSAC, threshold,
                                             maxIters=2000, confidence=0.999)
    inliers = np.zeros(len(source), bool) if inliers is None else inliers.ravel().astype(bool)
    if homography is None or np.count_nonzero(inliers) < MIN_INLIERS:
        return None, inliers
    return homography, inliers


def _refine(current: np.ndarray, goal: np.ndarray, points: np.ndarray,
            homography: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    """The homography fitted again to ``points`` tracked into the goal from where ``homography`` puts them,
    and its inliers among the points tracked (None, ...: too few tracked)."""
    start = points.reshape(-1, 1, 2)
    guess = cv2.perspectiveTransform(start.astype(np.float64), homography).astype(np.float32)
    current, goal = _same_size(current, goal)
    tracked, status, _ = cv2.calcOpticalFlowPyrLK(
        current, goal, start, guess, winSize=(TRACK_WINDOW, TRACK_WINDOW), maxLevel=1,
        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01), flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    found = status.ravel() == 1
    if found.sum() < MIN_INLIERS:
        return None, found
    return _fit(start[found], tracked[found], TRACK_FIT_PX)


def _same_size(*images: np.ndarray) -> list[np.ndarray]:
    """The images padded at the right and bottom to a common size, as Lucas-Kanade needs (coordinates kept)."""
    height, width = max(i.shape[0] for i in images), max(i.shape[1] for i in images)
    return [cv2.copyMakeBorder(i, 0, height - i.shape[0], 0, width - i.shape[1], cv2.BORDER_REPLICATE)
            for i in images]


def _to_image_pixels(fit: np.ndarray, current_shape, current_grid, goal_shape, goal_grid) -> np.ndarray:
    """A homography between the registration grids as one between the images' own pixels, scaled so H[2, 2] = 1."""
    homography = np.linalg.inv(resizing(goal_shape, goal_grid)) @ fit @ resizing(current_shape, current_grid)
    return homography / homography[2, 2]


def _jacobians(homography: np.ndarray, mapped: np.ndarray) -> list[np.ndarray]:
    """The 2 x 2 derivative of the homography at each point, given the points' images (x', y', w) under it."""
    result = []
    for x, y, w in mapped:
        u, v = x / w, y / w
        result.append(np.array([[homography[0, 0] - u * homography[2, 0], homography[0, 1] - u * homography[2, 1]],
                                [homography[1, 0] - v * homography[2, 0], homography[1, 1] - v * homography[2, 1]]])
                      / w)
    return result
