"""The two kinds of failure a user sees, each with its exit code.

Commands raise these with one line that names the file and the problem; the CLI prints
that line and exits with the code, never a traceback (``--debug`` shows one).
"""

import numbers


class RTDError(Exception):
    """Base class: a failure the user should read as one line."""

    exit_code = 1


class InputError(RTDError):
    """Bad usage or bad input (missing file, unreadable image, wrong model file): exit 2."""

    exit_code = 2


class WriteFailure(InputError):
    """An output that cannot be written for a reason outside the command that will not go away by
    itself (a full disk, a quota, a read-only file system): exit 2, and folder mode stops at the first."""


class RuntimeFailure(RTDError):
    """The input was fine but the work failed (verification failed, out of memory): exit 1."""

    exit_code = 1


def first_line(error: BaseException | str, skip: tuple[str, ...] = ()) -> str:
    """The first line of an error's message worth showing in a one-line error.

    Blank lines and lines starting with one of ``skip`` (a library's own location prefix, say)
    are passed over; an exception with nothing left gives its type's name, so this never fails.
    """
    lines = [line.strip() for line in str(error).splitlines()]
    shown = [line for line in lines if line and not line.startswith(skip)]
    if shown:
        return shown[0]
    return type(error).__name__ if isinstance(error, BaseException) else ""


# Where a command or function needs torch: a clear error instead of an ImportError traceback.
def needs_torch(what: str) -> str:
    """The one line that says ``what`` needs PyTorch and how to install it."""
    return f"{what} needs PyTorch: install the [train] or [export] extra (pip install 'rtd-edge[train]')"


def require_torch(command: str) -> None:
    try:
        import torch  # noqa: F401
    except ImportError:
        raise InputError(needs_torch(f"'{command}'")) from None


def is_whole_number(value, low: float = float("-inf"), high: float = float("inf")) -> bool:
    """An integer (Python's or numpy's; a bool is none) from ``low`` to ``high``: the one check behind every
    "N must be a whole number" refusal, whether N came from the command line, a config or a model's metadata."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool) and low <= value <= high
