"""Files the renderer loads: texture PNGs and tiling quads, made on demand into a cache folder.

Each file's name is derived from its content's parameters and written atomically, so
concurrent workers can share one cache folder without locks.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from rtd_edge.files.outputs import write_bytes_atomic, write_text_atomic
from rtd_edge.sim.textures import TextureSpec, render_texture


def data_root() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath())


class AssetCache:
    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.root = data_root()

    def texture_file(self, spec: TextureSpec) -> Path:
        path = self.folder / f"tex-{spec.key}.png"
        if not path.exists():
            # Uncompressed: the file lives only for this run and pybullet decodes the same pixels.
            ok, png = cv2.imencode(".png", render_texture(spec, self.root), [cv2.IMWRITE_PNG_COMPRESSION, 0])
            write_bytes_atomic(path, png.tobytes())
        return path

    def quad_file(self, repeat_u: float, repeat_v: float) -> Path:
        """A unit square in the XY plane facing +Z whose texture repeats (u, v) times across it."""
        path = self.folder / f"quad-{repeat_u:.2f}-{repeat_v:.2f}.obj"
        if not path.exists():
            u, v = repeat_u, repeat_v
            write_text_atomic(path, (
                "v -0.5 -0.5 0\nv 0.5 -0.5 0\nv 0.5 0.5 0\nv -0.5 0.5 0\n"
                f"vt 0 0\nvt {u:.2f} 0\nvt {u:.2f} {v:.2f}\nvt 0 {v:.2f}\n"
                "vn 0 0 1\nf 1/1/1 2/2/1 3/3/1\nf 1/1/1 3/3/1 4/4/1\n"))
        return path


@lru_cache(maxsize=None)
def mesh_vertices(path: str) -> np.ndarray:
    """The vertex positions of an OBJ file (pybullet reports no bounds for visual-only bodies)."""
    with open(path) as f:
        rows = [line.split()[1:4] for line in f if line.startswith("v ")]
    return np.asarray(rows, np.float64)
