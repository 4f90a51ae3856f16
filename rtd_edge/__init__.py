"""rtd-edge: rearrangement target detection on a robot's CPU.

``load_model`` and ``save_checkpoint`` need torch (the [train] or [export] extra); they are
imported on first use so that the torch-free runtime can import this package.
"""

__version__ = "0.1.0"
__all__ = ["load_model", "save_checkpoint", "RTDConfig"]


def __getattr__(name: str):
    if name in ("load_model", "save_checkpoint"):
        from rtd_edge import checkpoint

        return getattr(checkpoint, name)
    if name == "RTDConfig":
        from rtd_edge.config import RTDConfig

        return RTDConfig
    raise AttributeError(f"module 'rtd_edge' has no attribute {name!r}")
