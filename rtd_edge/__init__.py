"""rtd-edge: rearrangement target detection on a robot's CPU.

``load_model`` and ``save_checkpoint`` need torch (the [train] or [export] extra); they are
imported on first use so that the torch-free runtime can import this package.
"""

import os
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("rtd-edge")
except PackageNotFoundError:  # imported from a source tree that was never installed
    __version__ = "unknown"
__all__ = ["load_model", "save_checkpoint", "RTDConfig"]


def _map_checkout_folders() -> None:
    """Put the repository root on this package's path where it is imported from a source checkout."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    is_checkout = (os.path.isfile(os.path.join(root, "pyproject.toml"))
                   and os.path.isfile(os.path.join(root, "runtime", "__init__.py")))
    if is_checkout and root not in __path__:
        __path__.append(root)


# A checkout keeps runtime/, export/ and benchmarks/ at the top level, where a reader looks for
# them; only an install maps them into the package (pyproject's package-dir). Python run in the
# repository root finds this folder ahead of any install, so the package would have no
# rtd_edge.runtime; with the root on its path, rtd_edge.runtime is runtime/, as in an install.
# An installed wheel has runtime/ inside the package and no pyproject.toml beside it: nothing changes.
_map_checkout_folders()


def __getattr__(name: str):
    if name in ("load_model", "save_checkpoint"):
        try:
            import torch  # noqa: F401
        except ImportError:
            from rtd_edge.errors import needs_torch

            # Still an ImportError, so that callers who catch one keep working.
            raise ModuleNotFoundError(needs_torch(f"rtd_edge.{name}"), name="torch") from None
        from rtd_edge.network import checkpoint

        return getattr(checkpoint, name)
    if name == "RTDConfig":
        from rtd_edge.model.config import RTDConfig

        return RTDConfig
    raise AttributeError(f"module 'rtd_edge' has no attribute {name!r}")
