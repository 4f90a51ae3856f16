"""``rtd-edge infer``: mark what was moved between a goal image and a current image.

    rtd-edge infer goal.png now.png                      one line: regions, % changed, time
    rtd-edge infer goal.png now.png -o moved.png         the mask, 0/255, at now.png's size; the same line
                                                         ending "saved to moved.png"
    rtd-edge infer goals/ nows/ -o masks/                every file name found in both folders
    rtd-edge infer goal.png nows/ -o masks/              every image in nows/ against the one goal, the goal
                                                         encoded once (read once where the model caches no goals)
    cat now.png | rtd-edge infer goal.png - -o - > m.png  ``-``: CUR (or GOAL) from stdin, the mask PNG
                                                         to stdout (the line then goes to stderr)

In folder mode (CUR a folder; GOAL a folder too, or one image) every output option names a folder:
``-o`` and ``--overlay`` get NAME.png, ``--probs`` NAME.npy and ``--json`` NAME.json, NAME being
the current image's name without its suffix. One model session serves all pairs. A pair that fails
is reported and skipped; the command then exits non-zero after the others are done. One goal
against a folder (a robot's patrol) ends with a line of the median time per pair and what the goal
cost once: its encoding, or where the model caches no goals its reading (its lane then runs in
every pair).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Callable

from rtd_edge.model.files import files_read_by
from rtd_edge.runtime.backends import add_arguments, open_detector
from rtd_edge.errors import InputError, RuntimeFailure, WriteFailure
from rtd_edge.cli import (DEFAULT_MODEL_HELP, MODEL_HELP, add_min_difference_argument, model_argument, printable,
                          settle_min_difference)

STDIO = Path("-")   # GOAL or CUR from stdin, the mask (-o) to stdout


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "infer",
        help="mark what was moved between a goal image and a current image",
        description="Mark what was moved between a goal image and a current image (or two folders of them, "
                    "or one goal image and a folder of current images).",
        epilog="Prints one line per pair: regions, % changed, time, and where its results were saved (--quiet: "
               "nothing). Given two folders, pairs their files by name; given one goal image and a folder, runs "
               "every image of the folder against that goal, encoding it once (with a goal-cache model; else "
               "reading it once), and ends with the median time per pair and the goal's. In both folder modes "
               "each output option names a folder that gets NAME.png (mask, overlay), NAME.npy or NAME.json.",
    )
    parser.add_argument("goal", metavar="GOAL", type=Path,
                        help="the room as it should be (image, or a folder when CUR is one; - reads the image "
                             "from stdin)")
    parser.add_argument("current", metavar="CUR", type=Path,
                        help="the room as it is now (image or folder; - reads the image from stdin)")
    parser.add_argument("--model", "-m", metavar="M", type=model_argument,
                        help=f"{MODEL_HELP} or a .pt/.pth checkpoint (needs the [train] extra) "
                             f"{DEFAULT_MODEL_HELP}")
    parser.add_argument("-o", "--out", metavar="MASK.png", type=Path,
                        help="write the mask: one-channel PNG, 255 where something was moved, at CUR's size "
                             "(- writes it to stdout)")
    parser.add_argument("--probs", metavar="P.npy", type=Path,
                        help="write the float32 change probabilities at the model's resolution")
    parser.add_argument("--overlay", metavar="O.png", type=Path,
                        help="write CUR with each region tinted and outlined in yellow or blue, whichever stands out "
                             "from the scene under it, labelled 'N p' (its number, largest first, and mean change "
                             "probability), a legend line saying so")
    parser.add_argument("--json", metavar="R.json", type=Path, help="write the regions and timings as JSON")
    parser.add_argument("--threshold", metavar="T", type=float,
                        help="changed where the change probability exceeds T (default: the argmax of the logits)")
    # Its default is regions.SMALLEST_TARGET_PX, set in run(): the parser loads without OpenCV.
    parser.add_argument("--min-area", metavar="N", type=int,
                        help="drop regions of fewer than N pixels (of CUR) from the mask and the regions (default: 20, "
                             "the smallest target in view in the simulator's test split, 200 pairs at 256x256, which "
                             "drops half the specks off target there; 0 keeps every region)")
    add_min_difference_argument(parser)
    parser.add_argument("--align", action="store_true",
                        help="register CUR to GOAL first (features and a homography) and detect on the aligned pair: "
                             "for a robot back at a viewpoint with some pose error, not needed for a fixed camera. "
                             "Pixels GOAL does not see are unknown, never marked changed; where registration fails "
                             "the pair is detected as it is and the line says why")
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="print nothing on success (warnings and errors still go to stderr)")
    add_arguments(parser)
    parser.set_defaults(func=run)


@dataclass(frozen=True)
class Outputs:
    """Where each output goes (files in pair mode, folders in folder mode); None: not wanted."""

    mask: Path | None = None
    probs: Path | None = None
    overlay: Path | None = None
    json: Path | None = None

    def given(self) -> dict[str, Path]:
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}

    def for_pair(self, stem: str) -> "Outputs":
        """The files a pair named ``stem`` writes into these folders."""
        suffixes = {"mask": ".png", "probs": ".npy", "overlay": ".png", "json": ".json"}
        return Outputs(**{kind: folder / (stem + suffixes[kind]) for kind, folder in self.given().items()})


def run(args: argparse.Namespace) -> int:
    from rtd_edge.runtime.detector import check_min_area, check_threads, check_threshold
    from rtd_edge.runtime.regions import SMALLEST_TARGET_PX

    if args.min_area is None:
        args.min_area = SMALLEST_TARGET_PX
    check_threshold(args.threshold)
    check_threads(args.threads)
    check_min_area(args.min_area)
    settle_min_difference(args)
    outputs = Outputs(mask=args.out, probs=args.probs, overlay=args.overlay, json=args.json)
    _check_stdio(args, outputs)
    if args.goal.is_dir():
        return _run_folders(args, outputs)
    if args.current.is_dir():
        return _run_one_goal(args, outputs)
    return _run_pair(args, outputs)


def _check_stdio(args: argparse.Namespace, outputs: Outputs) -> None:
    """``-`` is stdin for one image of a pair, stdout for the mask alone, and never a folder."""
    if args.goal == STDIO and args.current == STDIO:
        raise InputError("GOAL and CUR cannot both be - (stdin holds one image)")
    folder_mode = args.goal.is_dir() or args.current.is_dir()
    if STDIO in (args.goal, args.current) and folder_mode:
        raise InputError("- (stdin) is one image; in folder mode GOAL and CUR are read from files")
    for kind, path in outputs.given().items():
        if path == STDIO and folder_mode:
            raise InputError(f"--{kind} -: in folder mode each output names a folder, not stdout")
        if path == STDIO and kind != "mask":
            raise InputError(f"--{kind} -: only the mask (-o -) can go to stdout")
    if outputs.mask == STDIO and sys.stdout.isatty():
        raise InputError("-o -: stdout is a terminal; redirect it to a file or a pipe, or give -o MASK.png")


def _run_pair(args: argparse.Namespace, outputs: Outputs) -> int:
    from rtd_edge.runtime.outputs import run_report

    inputs = [path for path in (args.goal, args.current) if path != STDIO]
    _check_output_files(outputs, [*inputs, *files_read_by(args.model)])
    goal = _load_image(args.goal, "goal image")
    current = _load_image(args.current, "current image")
    detector = open_detector(args.model, args.threads, args.backend, args.precision)
    result = detector.detect(goal, current, threshold=args.threshold, min_area=args.min_area, align=args.align,
                             min_difference=args.min_difference)
    _save(outputs, current, result, goal=str(args.goal), current=str(args.current),
          **run_report(detector.name, args.threshold, args.min_area, args.min_difference))
    if not args.quiet:
        # With the mask on stdout, the line goes where a person still sees it.
        print(summary(result, detector.name) + saved_to(outputs),
              file=sys.stderr if outputs.mask == STDIO else sys.stdout)
    return 0


def _load_image(path: Path, name: str):
    from rtd_edge.runtime.images import load_image, read_image_stream, to_bgr8

    if path == STDIO:
        if sys.stdin.isatty():   # nothing was piped in: waiting for a person to type a PNG would hang
            raise InputError(f"- ({name}): stdin is a terminal; pipe an image in (cat now.png | rtd-edge infer ...)")
        return to_bgr8(read_image_stream(sys.stdin.buffer, f"{name} from stdin"), f"{name} from stdin")
    return load_image(path)


def _run_folders(args: argparse.Namespace, outputs: Outputs) -> int:
    """GOAL and CUR both folders: each file name in both is a pair."""
    goal_dir, current_dir = args.goal, args.current
    if not current_dir.is_dir():
        raise InputError(f"{current_dir}: is not a folder, but GOAL {goal_dir} is (give two folders to pair files "
                         f"by name, or one goal image and a folder)")
    names, unpaired = pair_names(goal_dir, current_dir)
    for path, other in unpaired:
        print(f"rtd-edge infer: warning: {printable(str(path))} has no file of the same name in "
              f"{printable(str(other))}", file=sys.stderr)
    if not names:
        raise InputError(f"no file name is in both {goal_dir} and {current_dir}")
    _check_output_folders(outputs, (goal_dir, current_dir), names, files_read_by(args.model))
    detector = open_detector(args.model, args.threads, args.backend, args.precision)
    # Each goal a path: detect reads it, inside the loop, where a broken one is skipped like a current.
    times, failures = _detect_each(args, detector, outputs, current_dir, names,
                                   lambda name: (goal_dir / name, goal_dir / name))
    _print_totals(args, outputs, times, failures, unpaired=len(unpaired))
    _raise_failures(failures, len(names))
    return 0


def _run_one_goal(args: argparse.Namespace, outputs: Outputs) -> int:
    """GOAL one image, CUR a folder (a patrol): every image against that goal, which is prepared once."""
    from rtd_edge.runtime.images import load_image

    goal_path, current_dir = args.goal, args.current
    names = sorted(_image_names(current_dir))
    if not names:
        raise InputError(f"{current_dir}: holds no image to compare with {goal_path}")
    _check_output_folders(outputs, (current_dir,), names, [goal_path, *files_read_by(args.model)])
    start = time.perf_counter()
    goal = load_image(goal_path)   # before the model loads, as in pair mode: a broken goal fails at once
    once = f"the goal read once in {_ms_since(start):.0f} ms (this model does not cache goals)"
    detector = open_detector(args.model, args.threads, args.backend, args.precision)
    if detector.caches_goals:   # then the goal lane runs here alone, not again for every pair
        start = time.perf_counter()
        goal = detector.encode_goal(goal, align=args.align)
        once = f"the goal encoded once in {_ms_since(start):.0f} ms"
    times, failures = _detect_each(args, detector, outputs, current_dir, names, lambda name: (goal_path, goal))
    _print_totals(args, outputs, times, failures, once=once)
    _raise_failures(failures, len(names))
    return 0


def _print_totals(args: argparse.Namespace, outputs: Outputs, times: list[float], failures: list, unpaired: int = 0,
                  once: str = "") -> None:
    """Folder modes' closing line: pairs done, their median time, what failed or had no partner, where the
    results went."""
    if args.quiet or not (times or failures):
        return
    pairs = f"{len(times)} pair{'s' if len(times) != 1 else ''}"
    median = f", {statistics.median(times):.0f} ms per pair (median)" if times else ""
    notes = [once] if once else []
    notes += [f"{len(failures)} failed"] if failures else []
    notes += [f"{unpaired} without a partner of the same name"] if unpaired else []
    print(f"{pairs}{median}{''.join(', ' + note for note in notes)}{saved_to(outputs)}")


def _ms_since(start: float) -> float:
    return (time.perf_counter() - start) * 1e3


def _detect_each(args: argparse.Namespace, detector, outputs: Outputs, current_dir: Path, names: list[str],
                 goal_of: Callable[[str], tuple[Path, object]]) -> tuple[list[float], list[Exception]]:
    """Make the output folders, then detect, save and report each of ``names`` in ``current_dir``.

    ``goal_of(name)`` gives the goal's path (for the report) and what ``detect`` takes as the goal:
    a path it reads, or the goal read or encoded once. Returns each done pair's time (ms) and
    the failures, each already reported and skipped; an output that cannot be written for a lasting reason
    (a full disk) stops it.
    """
    from tqdm import tqdm

    from rtd_edge.files.outputs import make_output_folder
    from rtd_edge.runtime.images import load_image
    from rtd_edge.runtime.outputs import run_report

    for folder in outputs.given().values():
        make_output_folder(folder)
    times: list[float] = []
    failures: list[Exception] = []
    # The bar goes to stderr and only on a terminal; warnings are written above it.
    for name in tqdm(names, desc="pairs", unit="pair", disable=True if args.quiet else None):
        try:
            goal_path, goal = goal_of(name)
            current = load_image(current_dir / name)
            result = detector.detect(goal, current, threshold=args.threshold, min_area=args.min_area,
                                     align=args.align, min_difference=args.min_difference)
            written = outputs.for_pair(Path(name).stem)
            _save(written, current, result, goal=str(goal_path), current=str(current_dir / name),
                  **run_report(detector.name, args.threshold, args.min_area, args.min_difference))
            times.append(sum(result.timings.values()))
            if not args.quiet:
                tqdm.write(f"{printable(name)}: {summary(result, detector.name)}{saved_to(written)}", file=sys.stdout)
        except WriteFailure as err:   # a full disk or the like: every later pair would fail alike
            raise WriteFailure(f"{err}; stopped after {len(times)} of {len(names)} pairs") from None
        except (InputError, RuntimeFailure) as err:
            failures.append(err)
            tqdm.write(printable(f"rtd-edge infer: warning: skipped {name}: {err}"), file=sys.stderr)
    return times, failures


def _raise_failures(failures: list[Exception], total: int) -> None:
    """After the other pairs are done: one line for the skipped ones, exit 1 if any was the network's fault."""
    if failures:
        kind = RuntimeFailure if any(isinstance(err, RuntimeFailure) for err in failures) else InputError
        raise kind(f"{len(failures)} of {total} pairs failed (see the warnings above)")


def pair_names(goal_dir: Path, current_dir: Path) -> tuple[list[str], list[tuple[Path, Path]]]:
    """Image file names in both folders (sorted), and (file, other folder) for those in one only."""
    goal_names, current_names = _image_names(goal_dir), _image_names(current_dir)
    unpaired = [(goal_dir / n, current_dir) for n in sorted(goal_names - current_names)]
    unpaired += [(current_dir / n, goal_dir) for n in sorted(current_names - goal_names)]
    return sorted(goal_names & current_names), unpaired


def _image_names(folder: Path) -> set[str]:
    """Names in ``folder`` of image files (by suffix; hidden ones left out). One named like an image that
    is no regular file (a broken or looping link, a FIFO, a folder) is skipped with a warning naming it."""
    from rtd_edge.runtime.images import IMAGE_SUFFIXES

    names = set()
    for p in sorted(folder.iterdir()):
        if p.name.startswith(".") or p.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        if p.is_file():
            names.add(p.name)
            continue
        what = "a link that leads nowhere (broken or looping)" if p.is_symlink() and not p.exists() else \
            "not a regular file"
        print(f"rtd-edge infer: warning: skipped {printable(str(p))}: {what}", file=sys.stderr)
    return names


def summary(result, model: str) -> str:
    """A pair's line: regions, % changed, time by stage, the model (a bundled one by name) and what ran it."""
    from rtd_edge.model.files import model_label

    t = result.timings
    count = len(result.regions)
    stages = ", ".join(f"{stage} {ms:.0f}" for stage, ms in t.items())
    return (
        f"{count} region{'s' if count != 1 else ''}, {100 * result.changed_fraction:.1f}% changed, "
        f"{sum(t.values()):.0f} ms ({stages}) by {model_label(model)} on {result.ran_on}{_alignment_note(result)}"
    )


def _alignment_note(result) -> str:
    """With --align: how the pair was registered, or why it was detected as it is."""
    alignment = result.alignment
    if alignment is None:
        return ""
    if not alignment.aligned:
        return f"; not aligned ({alignment.reason}): detected as it is"
    return f"; aligned ({alignment.describe()}, {result.valid.mean():.0%} of CUR seen by GOAL)"


def saved_to(outputs: Outputs) -> str:
    """The end of a pair's line: where its results went (nothing where none was asked for)."""
    paths = ["stdout" if path == STDIO else str(path) for path in outputs.given().values()]
    return f"; saved to {printable(', '.join(paths))}" if paths else ""


def _save(paths: Outputs, current_image, result, **report_extra) -> None:
    """Write the outputs of one pair to ``paths``, all or none."""
    from rtd_edge.files.outputs import OutputSet
    from rtd_edge.runtime import outputs

    with OutputSet():
        if paths.mask and paths.mask != STDIO:
            outputs.save_mask(paths.mask, result.mask)
        if paths.probs:
            outputs.save_probability(paths.probs, result.probability)
        if paths.overlay:
            outputs.save_overlay(paths.overlay, current_image, result)
        if paths.json:
            outputs.save_report(paths.json, result, **report_extra)
    if paths.mask == STDIO:   # after the files, which a failure would have stopped
        sys.stdout.buffer.write(outputs.mask_png(result.mask, "stdout"))
        sys.stdout.buffer.flush()


def _check_output_files(outputs: Outputs, inputs: list[Path]) -> None:
    """Before any work: every output is writable, named for what it holds (PNG, .npy), and clobbers no input."""
    from rtd_edge.files.outputs import check_outputs

    seen: dict[Path, str] = {}
    files = {kind: path for kind, path in outputs.given().items() if path != STDIO}
    for kind, path in files.items():
        key = path.resolve()
        if key in seen:
            raise InputError(f"{path}: given for both the {seen[key]} and the {kind}")
        seen[key] = kind
    check_outputs(files.values(), inputs=inputs)   # special files and inputs first: the graver refusals
    for kind, path in files.items():
        if kind in ("mask", "overlay") and path.suffix.lower() != ".png":
            raise InputError(f"{path}: the {kind} is written as PNG; give it a .png name")
        if kind == "probs" and path.suffix.lower() != ".npy":
            raise InputError(f"{path}: the probabilities are written as a numpy array (.npy); give it a .npy name")


def _check_output_folders(outputs: Outputs, input_dirs: tuple[Path, ...], names: list[str],
                          inputs: list[Path]) -> None:
    """Before any work: output folders are folders (or can be made), apart from the inputs, and names do not clash."""
    from rtd_edge.files.outputs import check_outputs
    from rtd_edge.runtime.images import IMAGE_SUFFIXES

    for kind, folder in outputs.given().items():
        if folder.exists() and not folder.is_dir():
            raise InputError(f"{folder}: exists and is not a folder (in folder mode --{kind} names a folder)")
        # A file name here is a mistake, not a wish for a folder called single.png.
        if not folder.exists() and folder.suffix.lower() in (*IMAGE_SUFFIXES, ".npy", ".json"):
            raise InputError(f"{folder}: looks like a file name, but in folder mode --{kind} names a folder "
                             f"that gets one file per pair")
    if outputs.mask and outputs.overlay and outputs.mask.resolve() == outputs.overlay.resolve():
        raise InputError(f"{outputs.mask}: masks and overlays would overwrite each other; give two folders")
    stems: dict[str, str] = {}
    for name in names if outputs.given() else ():
        stem = Path(name).stem
        if stem in stems:
            raise InputError(f"{name} and {stems[stem]} would both be written as {stem}.*; rename one")
        stems[stem] = name
    files = [path for stem in stems for path in outputs.for_pair(stem).given().values()]
    check_outputs(files, folders=outputs.given().values(), inputs=inputs, input_dirs=input_dirs)
