"""The robot profile's nuisances: what differs between a goal photo and a current photo when nothing
but the targets should.

A robot that comes back to a viewpoint is off by centimetres and degrees, the daylight has moved,
and each photo goes through a real camera (exposure, white balance, noise, blur, JPEG). The paper
profile has none of these (only a +-2 degree yaw), so a network trained on it marks them as changes.
Every draw here comes from the sample's own nuisance stream (``TAG_NUISANCE``), never from the
stream that builds the room, so the profile adds nuisances without moving anything else.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from rtd_edge.sim.camera import Camera
from rtd_edge.sim.render import Light
from rtd_edge.sim.version import IDENTICAL_SHARE, NO_CHANGE_SHARE

# The return pose of a robot (the bounds): uniform in each.
YAW_DEG = 5.0
PITCH_DEG = ROLL_DEG = 2.0
TRANSLATION_M = 0.10     # in the floor plane, any direction
HEIGHT_M = 0.03

JPEG_QUALITY = (40, 95)


def return_pose(rng: np.random.Generator, camera: Camera) -> Camera:
    """The goal camera as a robot returning to its viewpoint finds it again."""
    heading = rng.uniform(-math.pi, math.pi)
    step = rng.uniform(0.0, TRANSLATION_M)
    x, y, z = camera.eye
    eye = (x + step * math.cos(heading), y + step * math.sin(heading), z + rng.uniform(-HEIGHT_M, HEIGHT_M))
    return replace(camera, eye=eye,
                   yaw=camera.yaw + math.radians(rng.uniform(-YAW_DEG, YAW_DEG)),
                   pitch=camera.pitch + math.radians(rng.uniform(-PITCH_DEG, PITCH_DEG)),
                   roll=math.radians(rng.uniform(-ROLL_DEG, ROLL_DEG)))


def _temperature(warmth: float) -> tuple[float, float, float]:
    """An RGB tint from cool (-1, bluish daylight) to warm (+1, tungsten), brightest channel 1."""
    r, g, b = 1.0 + 0.25 * min(warmth, 0.0), 1.0 - 0.12 * abs(warmth), 1.0 - 0.35 * max(warmth, 0.0)
    top = max(r, g, b)
    return (r / top, g / top, b / top)


def changed_light(rng: np.random.Generator, light: Light) -> Light:
    """The light some hours later: another direction (the shadows move), intensity, ambient, colour."""
    x, y, z = light.direction
    azimuth = math.atan2(y, x) + math.radians(rng.uniform(-60, 60))
    elevation = min(max(math.asin(max(-1.0, min(1.0, z))) + math.radians(rng.uniform(-20, 20)),
                        math.radians(25)), math.radians(85))
    direction = (math.cos(azimuth) * math.cos(elevation), math.sin(azimuth) * math.cos(elevation),
                 math.sin(elevation))
    return Light(direction, _temperature(rng.uniform(-1, 1)),
                 ambient=float(np.clip(light.ambient * rng.uniform(0.7, 1.35), 0.2, 0.8)),
                 diffuse=float(np.clip(light.diffuse * rng.uniform(0.6, 1.4), 0.2, 0.9)),
                 specular=float(np.clip(light.specular * rng.uniform(0.5, 2.0), 0.0, 0.3)))


@dataclass(frozen=True)
class CameraEffects:
    """One photo's trip through a camera, drawn independently for goal and current."""

    exposure: float                        # gain on linear light
    white_balance: tuple[float, float, float]   # BGR gains
    gamma: float
    noise_sigma: float                     # Gaussian read noise, levels of 255
    shot_noise: float                      # photon noise: sigma = shot_noise * sqrt(level)
    blur: str                              # "none" | "motion" | "defocus"
    blur_px: float                         # motion: kernel length; defocus: Gaussian sigma
    blur_angle_deg: float
    vignetting: float                      # light lost at the corners, 0 = none
    jpeg_quality: int                      # 0 = stored losslessly

    @staticmethod
    def sample(rng: np.random.Generator) -> "CameraEffects":
        hue_shift = colorsys.hsv_to_rgb(rng.random(), rng.uniform(0.0, 0.08), 1.0)   # a slight cast
        blur = str(rng.choice(["none", "motion", "defocus"], p=[0.5, 0.25, 0.25]))
        return CameraEffects(
            exposure=float(rng.uniform(0.75, 1.3)),
            white_balance=tuple(float(c) for c in hue_shift[::-1]),
            gamma=float(rng.uniform(0.85, 1.2)),
            noise_sigma=float(rng.uniform(0.0, 5.0)),
            shot_noise=float(rng.uniform(0.0, 0.5)),
            blur=blur,
            blur_px=float(rng.uniform(3, 7) if blur == "motion" else rng.uniform(0.5, 1.3)),
            blur_angle_deg=float(rng.uniform(0, 180)),
            vignetting=float(rng.uniform(0.0, 0.35)),
            jpeg_quality=int(rng.integers(JPEG_QUALITY[0], JPEG_QUALITY[1] + 1)) if rng.random() < 0.8 else 0)

    def as_dict(self) -> dict:
        return {k: (round(v, 4) if isinstance(v, float) else [round(c, 4) for c in v] if isinstance(v, tuple) else v)
                for k, v in self.__dict__.items()}

    def apply(self, rng: np.random.Generator, bgr: np.ndarray) -> np.ndarray:
        """The photo as this camera takes it (BGR uint8 in and out); ``rng`` draws the noise."""
        h, w = bgr.shape[:2]
        linear = (bgr.astype(np.float32) / 255.0) ** 2.2
        y, x = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((x - w / 2) ** 2 + (y - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        falloff = 1.0 - self.vignetting * r2                                  # [H, W]
        linear *= (self.exposure * falloff)[..., None] * np.float32(self.white_balance)
        image = np.clip(linear, 0, 1) ** (1 / (2.2 * self.gamma)) * 255.0
        image = self._blurred(image)
        noise = rng.standard_normal(image.shape).astype(np.float32)
        image += noise * np.sqrt(self.noise_sigma ** 2 + self.shot_noise ** 2 * np.maximum(image, 0))
        image = np.clip(np.rint(image), 0, 255).astype(np.uint8)
        if self.jpeg_quality:
            ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            image = cv2.imdecode(data, cv2.IMREAD_COLOR)
        return image

    def _blurred(self, image: np.ndarray) -> np.ndarray:
        if self.blur == "defocus":
            return cv2.GaussianBlur(image, (0, 0), self.blur_px)
        if self.blur == "motion":
            size = int(round(self.blur_px)) | 1
            kernel = np.zeros((size, size), np.float32)
            kernel[size // 2] = 1.0
            turn = cv2.getRotationMatrix2D((size / 2 - 0.5, size / 2 - 0.5), self.blur_angle_deg, 1.0)
            kernel = cv2.warpAffine(kernel, turn, (size, size))
            return cv2.filter2D(image, -1, kernel / max(float(kernel.sum()), 1e-6))
        return image


@dataclass(frozen=True)
class PairNuisance:
    """What separates one robot-profile pair's two photos besides the targets."""

    kind: str                 # "change" | "identical" (the same photo twice) | "nuisance" (no target moved)
    current_camera: Camera
    current_light: Light
    goal_effects: CameraEffects | None       # None: the paper profile's raw renders
    current_effects: CameraEffects | None    # None also for "identical": the goal photo is reused

    @property
    def moves_targets(self) -> bool:
        return self.kind == "change"

    def as_dict(self) -> dict:
        return {"kind": self.kind,
                "goal_effects": self.goal_effects.as_dict() if self.goal_effects else None,
                "current_effects": self.current_effects.as_dict() if self.current_effects else None}


def draw_nuisance(rng: np.random.Generator, camera: Camera, light: Light,
                  no_change_share: float = NO_CHANGE_SHARE) -> PairNuisance:
    """A pair's nuisances: mostly a change under every nuisance; ``no_change_share`` of pairs have no
    target: IDENTICAL_SHARE of all pairs one photo twice, the rest only nuisances (pose, light, camera,
    and distractors as in any pair). A dataset of nuisance-only pairs teaches what is not a change."""
    u = rng.random()
    if u < IDENTICAL_SHARE:
        return PairNuisance("identical", camera, light, CameraEffects.sample(rng), None)
    kind = "nuisance" if u < no_change_share else "change"
    current_camera = return_pose(rng, camera)
    current_light = changed_light(rng, light) if rng.random() < 0.8 else light
    return PairNuisance(kind, current_camera, current_light, CameraEffects.sample(rng), CameraEffects.sample(rng))
