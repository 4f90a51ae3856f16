"""The robot's egocentric camera: pose, pybullet matrices, and projecting points to pixels."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pybullet as p

from rtd_edge.model.contract import INPUT_SIZE

NEAR, FAR = 0.05, 30.0


@dataclass(frozen=True)
class Camera:
    eye: tuple[float, float, float]
    yaw: float  # heading, radians, about +z from +x
    pitch: float  # radians, negative looks down
    fov_deg: float  # horizontal = vertical, the image being square
    roll: float = 0.0  # radians about the viewing axis; the paper profile's cameras never roll

    def forward(self) -> np.ndarray:
        c = math.cos(self.pitch)
        return np.array([c * math.cos(self.yaw), c * math.sin(self.yaw), math.sin(self.pitch)])

    def turned(self, degrees: float) -> "Camera":
        """The same camera with its yaw perturbed (the paper's robot pose noise)."""
        return replace(self, yaw=self.yaw + math.radians(degrees))

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(forward, right, up) unit vectors, the roll applied to right and up."""
        f = self.forward()
        right = np.cross(f, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, f)
        if self.roll:
            c, s = math.cos(self.roll), math.sin(self.roll)
            right, up = c * right + s * up, c * up - s * right
        return f, right, up

    def view_matrix(self):
        f, _, up = self.axes()
        target = np.asarray(self.eye) + f
        return p.computeViewMatrix(list(self.eye), target.tolist(), up.tolist() if self.roll else [0, 0, 1])

    def projection_matrix(self):
        h, w = INPUT_SIZE
        return p.computeProjectionMatrixFOV(self.fov_deg, w / h, NEAR, FAR)

    def project(self, points) -> np.ndarray:
        """Normalized image coordinates (u, v in [-1, 1] inside the image) and depth, per point."""
        f, right, up = self.axes()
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
        record = {"eye": [round(c, 4) for c in self.eye], "yaw_deg": round(math.degrees(self.yaw), 3),
                  "pitch_deg": round(math.degrees(self.pitch), 3), "hfov_deg": round(self.fov_deg, 3)}
        if self.roll:   # only the robot profile rolls: the paper profile's records stay as they were
            record["roll_deg"] = round(math.degrees(self.roll), 3)
        return record
