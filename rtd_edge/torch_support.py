"""A clear error, instead of an ImportError traceback, where a command or function needs torch."""

from rtd_edge.errors import InputError


def needs_torch(what: str) -> str:
    """The one line that says ``what`` needs PyTorch and how to install it."""
    return f"{what} needs PyTorch: install the [train] or [export] extra (pip install 'rtd-edge[train]')"


def require_torch(command: str) -> None:
    try:
        import torch  # noqa: F401
    except ImportError:
        raise InputError(needs_torch(f"'{command}'")) from None
