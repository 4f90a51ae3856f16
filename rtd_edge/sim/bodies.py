"""Thin layer over pybullet: visual shapes, multibodies of rigid or jointed parts, textures.

Everything is visual only (no collision shapes, no physics): the generator places objects
exactly, which is faster and keeps the renders deterministic.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from rtd_edge.sim.assets import AssetCache
from rtd_edge.sim.textures import TextureSpec

IDENTITY = (0.0, 0.0, 0.0, 1.0)
WHITE = (1.0, 1.0, 1.0)


@dataclass
class Look:
    """How a part is coloured: an RGB tint, optionally over a texture."""

    rgb: tuple[float, float, float] = WHITE
    texture: TextureSpec | None = None


@dataclass
class Shape:
    """One primitive of a part, placed in the part's frame."""

    kind: str  # "box", "cylinder", "sphere", "mesh"
    size: tuple = ()  # box: half extents; cylinder: (radius, length); sphere: (radius,); mesh: scale xyz
    pos: tuple = (0.0, 0.0, 0.0)
    orn: tuple = IDENTITY
    file: str = ""


@dataclass
class Part:
    """A rigid piece of a body; pieces after the first hang from a parent by a joint."""

    shapes: list[Shape]
    look: Look = field(default_factory=Look)
    parent: int = 0  # index into the body's part list; 0 is the base part
    pos: tuple = (0.0, 0.0, 0.0)  # joint frame in the parent's frame
    orn: tuple = IDENTITY
    joint: int = p.JOINT_FIXED
    axis: tuple = (0.0, 0.0, 1.0)


class Builder:
    """Creates bodies in one pybullet client; textures are loaded once per scene.

    ``restyle`` maps each texture a room or an object asks for to the one it gets (the robot
    profile's ``with_variety``); None keeps them all."""

    def __init__(self, client: int, assets: AssetCache,
                 restyle: Callable[[TextureSpec], TextureSpec] | None = None):
        self.client = client
        self.assets = assets
        self.restyle = restyle
        self._textures: dict[str, int] = {}

    def reset(self) -> None:
        p.resetSimulation(physicsClientId=self.client)
        self._textures.clear()

    def _visual(self, shapes: list[Shape]) -> int:
        kinds = {"box": p.GEOM_BOX, "cylinder": p.GEOM_CYLINDER, "sphere": p.GEOM_SPHERE, "mesh": p.GEOM_MESH}
        args = dict(shapeTypes=[kinds[s.kind] for s in shapes],
                    halfExtents=[list(s.size) if s.kind == "box" else [0, 0, 0] for s in shapes],
                    radii=[s.size[0] if s.kind in ("cylinder", "sphere") else 0 for s in shapes],
                    lengths=[s.size[1] if s.kind == "cylinder" else 0 for s in shapes],
                    fileNames=[s.file for s in shapes],
                    meshScales=[list(s.size) if s.kind == "mesh" else [1, 1, 1] for s in shapes],
                    visualFramePositions=[list(s.pos) for s in shapes],
                    visualFrameOrientations=[list(s.orn) for s in shapes])
        return p.createVisualShapeArray(**args, physicsClientId=self.client)

    def texture(self, spec: TextureSpec) -> int:
        if self.restyle is not None:
            spec = self.restyle(spec)
        if spec.key not in self._textures:
            path = self.assets.texture_file(spec)
            self._textures[spec.key] = p.loadTexture(str(path), physicsClientId=self.client)
        return self._textures[spec.key]

    def apply_look(self, uid: int, link: int, look: Look | None) -> None:
        if look is None:  # keep the mesh's own material (bundled textured models)
            return
        kwargs = {"rgbaColor": [*look.rgb, 1.0]}
        if look.texture is not None:
            kwargs["textureUniqueId"] = self.texture(look.texture)
        p.changeVisualShape(uid, link, **kwargs, physicsClientId=self.client)

    def body(self, parts: list[Part], pos, orn=IDENTITY) -> int:
        """A multibody whose base is parts[0]; returns its unique id (link i = parts[i + 1])."""
        base, links = parts[0], parts[1:]
        n = len(links)
        uid = p.createMultiBody(
            baseMass=0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=self._visual(base.shapes),
            basePosition=list(pos), baseOrientation=list(orn),
            linkMasses=[0] * n, linkCollisionShapeIndices=[-1] * n,
            linkVisualShapeIndices=[self._visual(link.shapes) for link in links],
            linkPositions=[list(link.pos) for link in links],
            linkOrientations=[list(link.orn) for link in links],
            linkInertialFramePositions=[[0, 0, 0]] * n, linkInertialFrameOrientations=[list(IDENTITY)] * n,
            # pybullet numbers parents as we do: 0 = base, k = link k - 1 = parts[k].
            linkParentIndices=[link.parent for link in links],
            linkJointTypes=[link.joint for link in links], linkJointAxis=[list(link.axis) for link in links],
            physicsClientId=self.client)
        for link, part in enumerate(parts, start=-1):
            self.apply_look(uid, link, part.look)
        return uid

    def move(self, uid: int, pos, yaw: float) -> None:
        p.resetBasePositionAndOrientation(uid, list(pos), p.getQuaternionFromEuler([0, 0, yaw]),
                                          physicsClientId=self.client)

    def remove(self, uid: int) -> None:
        p.removeBody(uid, physicsClientId=self.client)

    def set_joint(self, uid: int, joint: int, q: float) -> None:
        p.resetJointState(uid, joint, q, physicsClientId=self.client)


def yaw_quat(yaw: float) -> tuple:
    return (0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2)))


def local_to_world(x: float, y: float, pose: tuple[float, float, float]) -> tuple[float, float]:
    """A point in a furniture frame to room coordinates; pose is (x, y, yaw)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return pose[0] + c * x - s * y, pose[1] + s * x + c * y
