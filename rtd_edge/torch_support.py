"""A clear error, instead of an ImportError traceback, where a command needs torch."""

from rtd_edge.errors import InputError


def require_torch(command: str) -> None:
    try:
        import torch  # noqa: F401
    except ImportError:
        raise InputError(
            f"'{command}' needs PyTorch: install the [train] or [export] extra (pip install 'rtd-edge[train]')"
        ) from None
