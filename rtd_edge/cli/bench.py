"""``rtd-edge bench``: latency of one goal/current pair, inference alone and end to end."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

from rtd_edge.cli import MODEL_HELP, model_argument


def register(sub: argparse._SubParsersAction) -> None:
    from rtd_edge.runtime.backends import add_threads_argument

    p = sub.add_parser("bench", help="measure latency against the paper's 18 ms and PyTorch eager",
                       description="Time one goal/current pair on every configuration the model allows: "
                                   "inference alone and end to end (read, preprocess, infer, decide, regions), "
                                   "interleaved so that a busy machine slows all alike; one line on stderr per "
                                   "configuration opened and per round timed. A checkpoint is exported to ONNX on "
                                   "the fly; --eager adds PyTorch eager; without --model, every configuration of "
                                   "every bundled model, * marking what --backend auto runs.")
    p.add_argument("--model", type=model_argument, help=f"{MODEL_HELP}, or a checkpoint (exported on the fly) "
                                                        "(default: every bundled model)")
    p.add_argument("--eager", action="store_true",
                   help="add each model's PyTorch eager row (its checkpoint; a bundled model's weights; needs torch): "
                        "minutes for the paper model")
    p.add_argument("--checkpoint", type=Path, help="weights for the PyTorch eager row when --model is .onnx "
                                                   "(implies --eager)")
    p.add_argument("images", nargs="*", type=Path, metavar="GOAL CUR",
                   help="images to time on, as in infer (default: the reference fixture pair, 256x256)")
    add_threads_argument(p)
    p.add_argument("--runs", type=int, default=30, help="timed runs per configuration")
    p.add_argument("--warmup", type=int, default=3, help="untimed runs per configuration before the timed ones")
    p.add_argument("--align", action="store_true",
                   help="detect with --align (registration in every end-to-end run), and time the registration "
                        "alone beside them")
    p.add_argument("--json", type=Path, help="write the results as JSON")
    p.add_argument("--require-faster-than-eager", action="store_true",
                   help="exit 1 unless every configuration of the exported model (each backend and precision) "
                        "beats PyTorch eager end to end (implies --eager)")
    p.add_argument("--auto", action="store_true",
                   help="measure what --backend auto runs the model on (each bundled model without --model) again, "
                        "replacing the cached choice, and print it; no table. --threads as the runs to come will "
                        "use it (the choice is cached per thread count)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import sys
    import time

    import cv2
    from tqdm import tqdm

    from rtd_edge.model import contract
    from rtd_edge.runtime.bench.configurations import configurations
    from rtd_edge.runtime.bench.latency import PAPER_GPU_MS, Result, machine, table
    from rtd_edge.runtime.timing import time_interleaved
    from rtd_edge.cli import progress
    from rtd_edge.model.files import CHECKPOINT, ONNX, files_read_by
    from rtd_edge.runtime.backends import BACKENDS
    from rtd_edge.errors import InputError, RuntimeFailure
    from rtd_edge.files.outputs import check_outputs, write_text_atomic
    from rtd_edge.runtime.detector import check_threads
    from rtd_edge.runtime.images import load_image
    from rtd_edge.runtime import align as registration

    check_threads(args.threads)
    if args.images and len(args.images) != 2:
        raise InputError(f"give the pair as GOAL CUR (two images), got {len(args.images)}")
    if args.runs < 1 or args.warmup < 0:
        raise InputError("--runs must be at least 1, --warmup at least 0")
    goal_path, current_path = args.images or contract.reference_pair()
    check_outputs([args.json] if args.json else [],
                  inputs=[*files_read_by(args.model), *(files_read_by(args.checkpoint) if args.checkpoint else []),
                          *args.images])
    goal, current = load_image(goal_path, "goal image"), load_image(current_path, "current image")
    if args.align and args.threads:
        cv2.setNumThreads(args.threads)   # registration's OpenCV calls on the threads the model gets

    def log(message: str) -> None:   # minutes of work: its steps go to any stderr, a log's too
        progress("bench", message, on_any_stderr=True)

    if args.auto:
        return remeasure_auto(args.model, args.threads)
    eager = args.eager or args.require_faster_than_eager or args.checkpoint is not None
    with configurations(args.model, args.checkpoint, args.threads, eager, log=log, export=_export_float) as configs:
        calls = []
        for config in configs:
            detector = config.detector
            # Goal cached: the goal's features are made once, before timing, as a robot would.
            goal_in = detector.encode_goal(goal, align=args.align) if config.goal_cached else goal
            goal_x = goal_in if config.goal_cached else detector.prepare(goal)
            current_x = detector.prepare(current)
            calls += [lambda d=detector, g=goal_x, c=current_x: d.logits(g, c),
                      lambda d=detector, g=goal_in: d.detect(g, current, align=args.align)]
        if args.align:   # the goal's keypoints made once, as goal caching keeps them
            view = registration.goal_view(goal)
            calls.append(lambda: registration.register(view, current))
        log(f"timing {len(configs)} configuration{'s' if len(configs) != 1 else ''}, "
            f"{args.warmup} + {args.runs} runs each, in turns: "
            + ", ".join(config.name for config in configs))
        # The bar goes to stderr and only on a terminal; elsewhere a line per round.
        start = time.monotonic()

        def round_done(done: int, rounds: int) -> None:
            if not sys.stderr.isatty():
                left = (time.monotonic() - start) / done * (rounds - done)
                log(f"round {done} of {rounds} timed" + (f", about {left:.0f} s left" if done < rounds else ""))

        with tqdm(total=len(calls) * (args.warmup + args.runs), desc="bench", unit="call", disable=None) as bar:
            stats = time_interleaved(calls, args.runs, args.warmup, after_call=bar.update, after_round=round_done)
        align_stats = stats.pop() if args.align else None
        results = [Result(config.name, config.backend, config.precision, args.threads, end_to_end, inference,
                          config.input_size, config.goal_cached, config.default, config.model)
                   for config, inference, end_to_end in zip(configs, stats[0::2], stats[1::2])]

    print(table(results))
    auto = {c.model: c.auto_reason for c in configs if c.auto_reason}   # what auto chose for each model, and why
    for model, reason in auto.items():
        print(f"{model}: {reason}")
    if align_stats:
        alignment = registration.register(view, current)
        outcome = f"aligned, {alignment.describe()}" if alignment.aligned else f"not aligned: {alignment.reason}"
        print(f"registration alone (the goal's keypoints made once): p50 {align_stats.p50_ms:.1f} ms, "
              f"p90 {align_stats.p90_ms:.1f} ms ({outcome}); included in every end-to-end figure above")
    if args.json:
        payload = {"machine": machine(), "pair": [str(goal_path), str(current_path)], "auto": auto,
                   "paper_gpu_ms": PAPER_GPU_MS, "results": [r.to_dict() for r in results],
                   "registration": asdict(align_stats) if align_stats else None}
        write_text_atomic(args.json, json.dumps(payload, indent=2) + "\n")
    if args.require_faster_than_eager:
        eager = {r.model: r.end_to_end.p50_ms for r in results if BACKENDS[r.backend].reads == CHECKPOINT}
        if not eager:
            raise InputError("--require-faster-than-eager needs a PyTorch eager row (torch and a checkpoint)")
        exported = [r for r in results if BACKENDS[r.backend].reads == ONNX and r.model in eager]
        slow = [r.name for r in exported if r.end_to_end.p50_ms >= eager[r.model]]
        if slow:
            raise RuntimeFailure(f"not faster than PyTorch eager end to end: {', '.join(slow)}")
        print(f"ok: every exported-model configuration ({len(exported)}) is faster than PyTorch eager in this run")
    return 0


def remeasure_auto(model: Path | None, threads: int | None) -> int:
    """``bench --auto``: --backend auto's choice for ``model`` (None: each bundled model) measured now and cached."""
    from rtd_edge.model.files import ONNX, bundled_models, bundled_name, require_model
    from rtd_edge.errors import InputError
    from rtd_edge.runtime.auto import auto_choice

    if model is not None and require_model(model) != ONNX:
        raise InputError(f"{model}: --auto chooses among the ONNX backends; a checkpoint runs on torch (export it)")
    for name, path in (bundled_models() if model is None else {bundled_name(model) or model.name: model}).items():
        print(f"{name}: {auto_choice(path, threads, remeasure=True).reason()}")
    return 0


def _export_float(checkpoint, folder, log):
    """A checkpoint's float graphs for its rows (torch's side of the bench, imported only for a checkpoint)."""
    from rtd_edge.export.onnx_export import export_float

    return export_float(checkpoint, folder, log)
