"""The ``rtd-edge`` command: one sub-command per module of this package.

Each module here (``info.py``, ``infer.py``, ...) is a sub-command: its ``register(subparsers)``
adds its parser and sets ``func`` to a function taking the parsed arguments. Heavy imports
(torch, pybullet) happen inside those functions, so ``rtd-edge infer`` works in the base
install without torch.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from rtd_edge.errors import RTDError

def progress(command: str, message: str) -> None:
    """A line saying what a long step is doing, for a person at a terminal (like a progress bar, never
    into a log or a pipe, where the command's result lines and one-line errors stand alone)."""
    if sys.stderr.isatty():
        print(f"rtd-edge {command}: {message}", file=sys.stderr)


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


def _raise_terminated(signum, frame):
    raise Terminated


def _sigterm_raises():
    """Install the SIGTERM handler; returns the one it replaced (None off the main thread: no signals there)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, _raise_terminated)


def build_parser() -> argparse.ArgumentParser:
    import functools
    import importlib
    import pkgutil

    from rtd_edge import __version__

    parser = argparse.ArgumentParser(prog="rtd-edge", description="Rearrangement target detection on a CPU.",
                                     formatter_class=HelpFormatter)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                parser_class=functools.partial(argparse.ArgumentParser, formatter_class=HelpFormatter))
    for command in pkgutil.iter_modules(__path__):
        importlib.import_module(f"{__name__}.{command.name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    previous_sigterm = _sigterm_raises()
    try:
        return int(args.func(args) or 0)
    except RTDError as err:
        if args.debug:
            raise
        print(f"rtd-edge {args.command}: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print(f"rtd-edge {args.command}: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print(f"rtd-edge {args.command}: terminated", file=sys.stderr)
        return 143
    except MemoryError:
        if args.debug:
            raise
        print(f"rtd-edge {args.command}: error: out of memory", file=sys.stderr)
        return 1
    except Exception as err:  # a bug of ours: still one line, with the way to see more
        if args.debug:
            raise
        print(f"rtd-edge {args.command}: internal error: {type(err).__name__}: {err} (rerun with --debug)",
              file=sys.stderr)
        return 1
    finally:
        if previous_sigterm is not None:
            signal.signal(signal.SIGTERM, previous_sigterm)


if __name__ == "__main__":
    sys.exit(main())
