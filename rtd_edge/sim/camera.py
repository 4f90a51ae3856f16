"""The robot's egocentric camera: pose, pybullet matrices, and projecting points to pixels."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pybullet as p

from rtd_edge.contract import INPUT_SIZE

NEAR, FAR = 0.05, 30.0


@dataclass(frozen=True)
class Camera:
    eye: tuple[float, float, float]
    yaw: float  # heading, radians, about +z from +x
    pitch: float  # radians, negative looks down
    fov_deg: float  # horizontal = vertical, the image being square

    def forward(self) -> np.ndarray:
        c = math.cos(self.pitch)
        return np.array([c * math.cos(self.yaw), c * math.sin(self.yaw), math.sin(self.pitch)])

    def turned(self, degrees: float) -> "Camera":
        """The same camera with its yaw perturbed (the paper's robot pose noise)."""
        return replace(self, yaw=self.yaw + math.radians(degrees))

    def view_matrix(self):
        target = np.asarray(self.eye) + self.forward()
        return p.computeViewMatrix(list(self.eye), target.tolist(), [0, 0, 1])

    def projection_matrix(self):
        h, w = INPUT_SIZE
        return p.computeProjectionMatrixFOV(self.fov_deg, w / h, NEAR, FAR)

    def project(self, points) -> np.ndarray:
        """Normalized image coordinates (u, v in [-1, 1] inside the image) and depth, per point."""
        f = self.forward()
        right = np.cross(f, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, f)
        d = np.atleast_2d(points) - np.asarray(self.eye)
        z = d @ f
        t = math.tan(math.radians(self.fov_deg) / 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = (d @ right) / (z * t)
            v = (d @ up) / (z * t)
        return np.stack([u, v, z], axis=1)

    def sees(self, point, margin: float = 0.9) -> bool:
        """Whether a point lies in front of the camera and inside the central ``margin`` of the image."""
        u, v, z = self.project(point)[0]
        return bool(z > NEAR and abs(u) < margin and abs(v) < margin)

    def as_dict(self) -> dict:
        return {"eye": [round(c, 4) for c in self.eye], "yaw_deg": round(math.degrees(self.yaw), 3),
                "pitch_deg": round(math.degrees(self.pitch), 3), "hfov_deg": round(self.fov_deg, 3)}
