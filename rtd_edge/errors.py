"""The two kinds of failure a user sees, each with its exit code.

Commands raise these with one line that names the file and the problem; the CLI prints
that line and exits with the code, never a traceback (``--debug`` shows one).
"""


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
