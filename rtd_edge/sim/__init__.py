"""Simulated rearrangement data: rooms rendered in pybullet before and after a rearrangement.

``make_dataset`` is the public entry; pybullet is imported only when it runs, so importing
this package works in an install without the ``[sim]`` extra.
"""

from __future__ import annotations

from pathlib import Path

from rtd_edge.sim.version import GENERATOR_VERSION, PROFILES

__all__ = ["GENERATOR_VERSION", "PROFILES", "make_dataset"]


def make_dataset(out: Path, counts: dict[str, int], seed: int = 0, workers: int = 2,
                 preview: bool = False, profile: str = "paper", no_change_share: float | None = None) -> dict:
    """Generate (or complete) the dataset under ``out``; return the content of ``out/dataset.json``.
    ``profile``: "paper" (the paper's +-2 degree yaw, one light) or "robot" (rtd_edge/sim/robot.py);
    ``no_change_share``: the robot profile's share of pairs with nothing moved (None: NO_CHANGE_SHARE)."""
    from rtd_edge.sim.generate import make_dataset as _make

    return _make(Path(out), counts, seed=seed, workers=workers, preview=preview, profile=profile,
                 no_change_share=no_change_share)
