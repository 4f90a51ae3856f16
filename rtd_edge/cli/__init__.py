"""The ``rtd-edge`` command: one sub-command per module of this package.

Each module here (``info.py``, ``infer.py``, ...) is a sub-command: its ``register(subparsers)``
adds its parser and sets ``func`` to a function taking the parsed arguments. Heavy imports
(torch, pybullet) happen inside those functions, so ``rtd-edge infer`` works in the base
install without torch.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
import traceback
import warnings

from rtd_edge.errors import InputError, RTDError, first_line
from rtd_edge.model.files import BUNDLED_MODELS, DEFAULT_MODEL_NAME

# How every --model's help begins: the bundled models by name first.
MODEL_HELP = f"a bundled model by name ({', '.join(BUNDLED_MODELS)}), an .onnx model"
DEFAULT_MODEL_HELP = f"(default: the bundled {DEFAULT_MODEL_NAME})"

# 128 + SIGPIPE: what a shell reports for a process that a closed pipe ended.
EXIT_STDOUT_CLOSED = 141


def progress(command: str, message: str, on_any_stderr: bool = False) -> None:
    """A line saying what a long step is doing, for a person at a terminal (like a progress bar, never
    into a log or a pipe, where the command's result lines and one-line errors stand alone); with
    ``on_any_stderr`` into a log too, for a command of minutes whose log should show where it is (bench)."""
    if on_any_stderr or sys.stderr.isatty():
        print(f"rtd-edge {command}: {message}", file=sys.stderr)


def add_min_difference_argument(parser) -> None:
    """--min-difference, as infer, eval and the ROS node take it (its default, regions.MIN_DIFFERENCE, is set by
    the command: the parser loads without OpenCV)."""
    parser.add_argument("--min-difference", metavar="D", type=float,
                        help="drop regions in which fewer than 20 pixels (fewer than all, in a smaller region) "
                             "differ by D grey levels or more between GOAL and CUR as the network saw them "
                             "(registered with --align, blurred lightly): a moved object changes what the camera "
                             "sees, so identical frames or sensor noise alone give no region (default: 12; 0 keeps "
                             "every region the network marks)")


def settle_min_difference(args: argparse.Namespace) -> None:
    """--min-difference's default where it was not given, then its one check (runtime.detector's)."""
    from rtd_edge.runtime.detector import check_min_difference
    from rtd_edge.runtime.regions import MIN_DIFFERENCE

    if args.min_difference is None:
        args.min_difference = MIN_DIFFERENCE
    check_min_difference(args.min_difference)


def model_argument(value: str):
    """argparse type of --model: a bundled model's name (small, paper) or a path."""
    from rtd_edge.model.files import model_path

    return _as_argument_error(model_path, value)


def checkpoint_argument(value: str):
    """argparse type of a checkpoint argument: a bundled model's weights by name, or a path."""
    from rtd_edge.model.files import checkpoint_path

    return _as_argument_error(checkpoint_path, value)


def _as_argument_error(resolve, value: str):
    try:
        return resolve(value)
    except RTDError as err:   # a bundled name whose file this install lacks: a usage error, exit 2
        raise argparse.ArgumentTypeError(str(err)) from None


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's help ends with its default, except where there is none to show.

    No "(default: None)" (the help says what happens instead), no default of a flag, and none
    where the help already names it.
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        flag = action.nargs == 0 and not isinstance(action, argparse.BooleanOptionalAction)
        if action.default is None or flag or "default" in text:
            return text
        return super()._get_help_string(action)

class Terminated(BaseException):
    """SIGTERM, raised where the command is, so that its ``finally`` blocks remove temporary files."""


_command_pid: int | None = None   # the process that installed the handlers
_command = ""                      # and the command it runs, for the watchdog's line
_stopping: str | None = None       # "terminated" or "interrupted" once a stop signal came
_stop_reported = False             # its line printed
_report_lock = threading.Lock()
# Reentrant: a second signal's handler can run in the main thread while the first one's holds it.
_stopping_lock = threading.RLock()
STOP_CODES = {"interrupted": 130, "terminated": 143}


def in_forked_child() -> bool:
    """Whether this is a process forked from the command (a DataLoader worker), not the command itself."""
    return _command_pid is not None and os.getpid() != _command_pid


# A stopped command that has not exited this long after the signal leaves anyway: the exception the
# signal raised can be swallowed where Python ignores exceptions (a finalizer) or the unwinding can
# block on a queue the signal interrupted. Its temporary files then go at the next write to their targets.
STOP_GRACE_S = 10.0


def _stop(how: str, exception: type[BaseException]):
    if in_forked_child():
        # Reached by a signal to the whole process group (Ctrl-C, systemd's stop, kill -- -PGID): it
        # ends quietly, and the command reports the stop, not a worker's death by signal.
        os._exit(0)
    _start_stopping(how)
    raise exception


def _start_stopping(how: str) -> None:
    """The stop's watchdog, once: armed by the signal's handler, or by the StopListener first where the
    main thread is inside native code and the handler waits for it."""
    global _stopping
    with _stopping_lock:
        if _stopping is not None:
            return
        _stopping = how
        # What fails while the command unwinds (a data loader's clean-up finding its workers gone) is
        # part of the stop, not news.
        sys.unraisablehook = lambda unraisable: None
        watchdog = threading.Timer(STOP_GRACE_S, _leave_now, args=(how,))
        watchdog.daemon = True
        watchdog.start()


class StopListener:
    """Python runs a signal's handler in the main thread between bytecodes, so while that thread is in
    one long native call (an inference in ONNX Runtime or OpenVINO, which may never return) SIGTERM
    and SIGINT did nothing. The C-level handler still writes the signal's number to the wakeup fd at
    once: this thread reads it and arms the stop's watchdog, so the command ends within STOP_GRACE_S
    whatever the backend is doing (it unwinds, removing its temporary files, if the call returns first)."""

    SIGNALS = {signal.SIGTERM: "terminated", signal.SIGINT: "interrupted"}

    def __init__(self):
        self._read, self._write = os.pipe()
        os.set_blocking(self._write, False)   # as set_wakeup_fd requires; the reader blocks
        self._previous = signal.set_wakeup_fd(self._write, warn_on_full_buffer=False)
        self._thread = threading.Thread(target=self._listen, name="rtd-edge-stop-listener", daemon=True)
        self._thread.start()

    def _listen(self) -> None:
        while True:
            for number in os.read(self._read, 64):
                if number == 0:   # close()'s byte: no signal is numbered 0
                    return
                if number in self.SIGNALS:
                    _start_stopping(self.SIGNALS[number])

    def close(self) -> None:
        signal.set_wakeup_fd(self._previous)
        os.write(self._write, b"\0")
        self._thread.join()
        os.close(self._read)
        os.close(self._write)

    @staticmethod
    def forget_in_child() -> None:
        """A forked child (a data-loader worker) inherits the wakeup fd: its own signals (a worker
        terminated by its loader) would reach the parent's listener as the parent's stop."""
        if _command_pid is not None:
            with contextlib.suppress(ValueError):   # a fork from a thread other than the main one
                signal.set_wakeup_fd(-1)


os.register_at_fork(after_in_child=StopListener.forget_in_child)


def _report_stop(how: str) -> None:
    """The stop's one line, once: the command's unwinding and the watchdog can both reach it."""
    global _stop_reported
    with _report_lock:
        if _stop_reported:
            return
        _stop_reported = True
        with contextlib.suppress(OSError, ValueError):
            print(f"rtd-edge {_command}: {how}", file=sys.stderr, flush=True)


def _leave_now(how: str) -> None:
    _report_stop(how)
    _exit_now(STOP_CODES[how])


def _exit_now(code: int) -> None:
    """os._exit, after ending the processes the command started (data-loader workers): the exit-time
    clean-up that would end them is what os._exit skips."""
    if "multiprocessing" in sys.modules:
        for child in sys.modules["multiprocessing"].active_children():
            with contextlib.suppress(OSError):
                child.kill()
    os._exit(code)


def _raise_terminated(signum, frame):
    _stop("terminated", Terminated)


def _raise_interrupted(signum, frame):
    _stop("interrupted", KeyboardInterrupt)


def _stop_signals_raise(command: str):
    """Install the SIGTERM and SIGINT handlers and their StopListener; returns what undoes that (None
    off the main thread: no signals there)."""
    global _command_pid, _command, _stopping, _stop_reported
    if threading.current_thread() is not threading.main_thread():
        return None
    _command_pid, _command, _stopping, _stop_reported = os.getpid(), command, None, False
    previous = signal.signal(signal.SIGTERM, _raise_terminated), signal.signal(signal.SIGINT, _raise_interrupted)
    listener = StopListener()

    def restore() -> None:
        listener.close()
        signal.signal(signal.SIGTERM, previous[0])
        signal.signal(signal.SIGINT, previous[1])

    return restore


def check_working_directory() -> None:
    """Refuse to start in a deleted working directory: relative paths would name nothing (or, after a
    chdir elsewhere, other files), and importing torch aborts the process there (oneMKL's loader)."""
    try:
        os.getcwd()
    except FileNotFoundError:
        raise InputError("the working directory no longer exists (it was deleted); cd to a folder that "
                         "exists and rerun") from None


def build_parser() -> argparse.ArgumentParser:
    import functools
    import importlib
    import pkgutil

    from rtd_edge import __version__

    parser = argparse.ArgumentParser(prog="rtd-edge", description="Rearrangement target detection on a CPU.",
                                     formatter_class=HelpFormatter)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--debug", action="store_true", help="also print the traceback of an error (the exit code stays the same)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                parser_class=functools.partial(argparse.ArgumentParser, formatter_class=HelpFormatter))
    for command in pkgutil.iter_modules(__path__):
        importlib.import_module(f"{__name__}.{command.name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    for stream in (sys.stdout, sys.stderr):   # a name the terminal's encoding lacks prints as \xNN, not a crash
        if hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="backslashreplace")
    parser = build_parser()
    args = parser.parse_args(argv)
    restore_signals, previous_unraisablehook = _stop_signals_raise(args.command), sys.unraisablehook
    try:
        check_working_directory()
        with _image_notes_as_lines(args.command):
            code = int(args.func(args) or 0)
        sys.stdout.flush()   # so that a reader gone away shows here, not at interpreter exit
        return code
    except BrokenPipeError:
        return stdout_closed()
    except RTDError as err:
        return fail(args, f"error: {err}", err.exit_code)
    except KeyboardInterrupt:
        _report_stop("interrupted")
        return 130
    except Terminated:
        _report_stop("terminated")
        return 143
    except MemoryError:
        return fail(args, "error: out of memory", 1)
    except Exception as err:  # a bug of ours: still one line, with the way to see more
        if _stopping is not None:   # raised while stopping (a loader's error about its stopped workers)
            _report_stop(_stopping)
            return STOP_CODES[_stopping]
        more = "" if args.debug else " (rerun with --debug)"
        return fail(args, f"internal error: {type(err).__name__}: {first_line(err)}{more}", 1)
    finally:
        sys.unraisablehook = previous_unraisablehook
        if restore_signals is not None:
            restore_signals()


@contextlib.contextmanager
def _image_notes_as_lines(command: str):
    """While the command runs, an ImageNote (an input holds more than the pixels read) is one line on stderr
    like the command's own warnings, once per message; any other warning shows as Python shows it."""
    shown: set[str] = set()
    with warnings.catch_warnings():
        python_show = warnings.showwarning

        def show(message, category, filename, lineno, file=None, line=None):
            # Only a command that reads images has imported the module that defines ImageNote (cv2's import is slow).
            images = sys.modules.get("rtd_edge.runtime.images")
            if images is None or not issubclass(category, images.ImageNote):
                return python_show(message, category, filename, lineno, file, line)
            if str(message) not in shown:
                from tqdm import tqdm   # its write keeps a progress bar (infer's folder modes) below the line

                shown.add(str(message))
                tqdm.write(f"rtd-edge {command}: warning: {printable(str(message))}", file=sys.stderr)

        warnings.showwarning = show
        yield


def console_main() -> None:
    """The ``rtd-edge`` command: ``main``, then exit with its code. After a stop signal the process
    leaves at once (streams flushed; its temporary files were removed as the command unwound): the
    interpreter's exit-time joins can otherwise wait forever on a data-loader queue that the signal
    interrupted mid-operation."""
    code = main()
    if _stopping is not None:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(OSError, ValueError):   # a reader gone, a stream closed
                stream.flush()
        _exit_now(code)
    sys.exit(code)


def fail(args: argparse.Namespace, message: str, exit_code: int) -> int:
    """One line on stderr (after the traceback with --debug); the exit code is the same either way."""
    if args.debug:
        traceback.print_exc()
    print(f"rtd-edge {args.command}: {printable(message)}", file=sys.stderr)
    return exit_code


def printable(text: str) -> str:
    """``text`` fit for one line of output: control characters escaped (a file name with a newline
    would split a result line in two, or forge one)."""
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in text)


def stdout_closed() -> int:
    """The reader of our output went away (``rtd-edge info x | head -1``): stop without a word.

    As Python's signal documentation recommends: point stdout at devnull so that the flush at
    exit cannot fail again, and exit as a process ended by SIGPIPE would (128 + 13).
    """
    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (AttributeError, OSError, ValueError):   # stdout replaced by an object without a file
        pass
    return EXIT_STDOUT_CLOSED


if __name__ == "__main__":
    sys.exit(main())
