"""rtd-edge: rearrangement target detection on a robot's CPU.

``load_model`` and ``save_checkpoint`` need torch (the [train] or [export] extra); they are
imported on first use so that the torch-free runtime can import this package.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("rtd-edge")
except PackageNotFoundError:  # imported from a source tree that was never installed
    __version__ = "unknown"
__all__ = ["load_model", "save_checkpoint", "RTDConfig"]


def __getattr__(name: str):
    if name in ("load_model", "save_checkpoint"):
        try:
            import torch  # noqa: F401
        except ImportError:
            from rtd_edge.torch_support import needs_torch

            # Still an ImportError, so that callers who catch one keep working.
            raise ModuleNotFoundError(needs_torch(f"rtd_edge.{name}"), name="torch") from None
        from rtd_edge import checkpoint

        return getattr(checkpoint, name)
    if name == "RTDConfig":
        from rtd_edge.config import RTDConfig

        return RTDConfig
    raise AttributeError(f"module 'rtd_edge' has no attribute {name!r}")
