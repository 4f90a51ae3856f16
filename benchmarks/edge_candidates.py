"""Candidate edge networks, measured before any is trained: cost and latency with random weights.

    python -m rtd_edge.benchmarks.edge_candidates --work DIR [--names A B ...] [--threads 2] [--runs 30]

Each candidate is a named ``RTDConfig`` (below): the same code as the paper model, other widths,
depths, correlation radius and input size. For each, random weights are exported with
``--goal-cache`` into DIR/NAME-CONFIGHASH/ (reused by later runs) and the table reports parameters,
multiply-adds (counted), the operators of the pair and detect-from-goal graphs, and the
end-to-end p50 of the pair and of the goal-cached path on every installed float32 backend,
timed interleaved like ``rtd-edge bench``. Latency does not depend on the weights' values, so
the figures hold for the trained network. Run on a quiet machine; compare within one run.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

from rtd_edge.model.config import VARIANTS, RTDConfig
from rtd_edge.errors import InputError

# Fields that differ from the paper's RTDConfig; "small" is the shipped edge network (half width, depth 1, a detail path,
# radius 8, patch 8 at 256x256).
CANDIDATES = {
    "paper-128": {"input_size": (128, 128)},
    "half-128": {"embed_dims": (32, 64, 160, 256), "fusion_dims": (32, 64, 160), "bottleneck_dim": 256,
                 "decoder_dims": (160, 64, 32, 16), "mlp_ratios": (4, 4, 4, 4), "input_size": (128, 128)},
    "quarter-128": {"embed_dims": (16, 32, 64, 128), "fusion_dims": (16, 32, 64), "bottleneck_dim": 128,
                    "decoder_dims": (64, 32, 16, 16), "mlp_ratios": (4, 4, 4, 4), "num_heads": 8,
                    "input_size": (128, 128)},
    "half-d1-128": {"embed_dims": (32, 64, 160, 256), "fusion_dims": (32, 64, 160), "bottleneck_dim": 256,
                    "decoder_dims": (160, 64, 32, 16), "mlp_ratios": (4, 4, 4, 4), "serial_depths": (1, 1, 1, 1),
                    "input_size": (128, 128)},
    "half-d1-r8-128": {"embed_dims": (32, 64, 160, 256), "fusion_dims": (32, 64, 160), "bottleneck_dim": 256,
                       "decoder_dims": (160, 64, 32, 16), "mlp_ratios": (4, 4, 4, 4),
                       "serial_depths": (1, 1, 1, 1), "corr_max_displacement": 8, "input_size": (128, 128)},
    "half-d1-r8-160": {"embed_dims": (32, 64, 160, 256), "fusion_dims": (32, 64, 160), "bottleneck_dim": 256,
                       "decoder_dims": (160, 64, 32, 16), "mlp_ratios": (4, 4, 4, 4),
                       "serial_depths": (1, 1, 1, 1), "corr_max_displacement": 8, "input_size": (160, 160)},
    "half-d1-r8-p8-192": {"embed_dims": (32, 64, 160, 256), "fusion_dims": (32, 64, 160), "bottleneck_dim": 256,
                          "decoder_dims": (160, 64, 32, 16), "mlp_ratios": (4, 4, 4, 4), "patch_size": 8,
                          "serial_depths": (1, 1, 1, 1), "corr_max_displacement": 8, "input_size": (192, 192)},
    "half-d1-r8-w1-128": {"embed_dims": (32, 64, 160, 256), "fusion_dims": (32, 64, 160), "bottleneck_dim": 256,
                          "decoder_dims": (160, 64, 32, 16), "mlp_ratios": (4, 4, 4, 4), "crpe_window": ((3, 8),),
                          "serial_depths": (1, 1, 1, 1), "corr_max_displacement": 8, "input_size": (128, 128)},
    "quarter-d1-r8-w1-128": {"embed_dims": (16, 32, 64, 128), "fusion_dims": (16, 32, 64), "bottleneck_dim": 128,
                             "decoder_dims": (64, 32, 16, 16), "mlp_ratios": (4, 4, 4, 4), "crpe_window": ((3, 8),),
                             "serial_depths": (1, 1, 1, 1), "corr_max_displacement": 8, "input_size": (128, 128)},
    "half-d1-r8-w1-p8-256": {"embed_dims": (32, 64, 160, 256), "fusion_dims": (32, 64, 160), "bottleneck_dim": 256,
                             "decoder_dims": (160, 64, 32, 8), "mlp_ratios": (4, 4, 4, 4), "crpe_window": ((3, 8),),
                             "patch_size": 8, "serial_depths": (1, 1, 1, 1), "corr_max_displacement": 8,
                             "input_size": (256, 256)},
    "small-without-detail": {**VARIANTS["small"], "detail_dim": 0, "detail_depth": 0},   # as first shipped
    "small-detail24": {**VARIANTS["small"], "detail_dim": 24, "detail_depth": 0},        # a narrower path
    "small-head1": {**VARIANTS["small"], "head_stride": 1},   # as shipped 2026-12-21: the head at full size
    "small": VARIANTS["small"],
    # issue 46's design step: depth where tokens are few (stages 3 and 4: 8x8 and 4x4 at 256x256)
    "small-d1122": {**VARIANTS["small"], "serial_depths": (1, 1, 2, 2)},
    "small-d1222": {**VARIANTS["small"], "serial_depths": (1, 2, 2, 2)},
    "small-d2222": {**VARIANTS["small"], "serial_depths": (2, 2, 2, 2)},
}


def candidate_config(name: str) -> RTDConfig:
    return RTDConfig(drop_rate=0.0, **CANDIDATES[name])


def export_candidate(name: str, work: Path, log) -> tuple[Path, dict]:
    """DIR/NAME-CONFIGHASH/model.onnx with its goal-caching graphs (random weights, seed 0), and its costs."""
    import onnx
    import torch

    from rtd_edge.model import contract
    from rtd_edge.network.checkpoint import save_checkpoint
    from rtd_edge.network.complexity import count_macs, count_parameters
    from rtd_edge.export.onnx_export import export_onnx
    from rtd_edge.network import RTDNet

    torch.manual_seed(0)
    cfg = candidate_config(name)
    model = RTDNet(cfg).eval()
    folder = work / f"{name}-{hashlib.sha256(cfg.to_json().encode()).hexdigest()[:8]}"   # a changed config: anew
    path = folder / "model.onnx"
    if not all(p.is_file() for p in (path, *contract.goal_cache_paths(path))):
        folder.mkdir(parents=True, exist_ok=True)
        log(f"exporting {name} ({cfg.input_size[0]}x{cfg.input_size[1]})")
        save_checkpoint(folder / "random.pt", model)
        export_onnx(folder / "random.pt", path, goal_cache=True)
    detect_path = contract.goal_cache_paths(path)[1]
    costs = {"params_m": count_parameters(model) / 1e6, "gmacs": count_macs(model, cfg.input_size)["total"] / 1e9,
             "ops_pair": len(onnx.load(str(path)).graph.node), "ops_detect": len(onnx.load(str(detect_path)).graph.node),
             "size": cfg.input_size[0]}
    return path, costs


def main(argv=None) -> int:
    from rtd_edge.runtime.bench.latency import machine
    from rtd_edge.runtime.timing import time_interleaved
    from rtd_edge.model.contract import reference_pair
    from rtd_edge.runtime import backends
    from rtd_edge.runtime.images import load_image

    p = argparse.ArgumentParser(prog="python -m rtd_edge.benchmarks.edge_candidates", description=__doc__.split("\n")[0])
    p.add_argument("--work", type=Path, required=True, help="folder for the exported candidates (reused)")
    p.add_argument("--names", nargs="+", default=list(CANDIDATES), choices=list(CANDIDATES))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=30)
    args = p.parse_args(argv)
    log = lambda message: print(message, file=sys.stderr, flush=True)  # noqa: E731

    goal, current = (load_image(path, "image") for path in reference_pair())
    rows, calls = [], []
    for name in args.names:
        path, costs = export_candidate(name, args.work, log)
        for backend in ("openvino", "onnxruntime"):
            if not backends.installed(backend):
                continue
            detector = backends.open_detector(path, args.threads, backend, "float32")
            features = detector.encode_goal(goal)
            calls += [lambda d=detector: d.detect(goal, current), lambda d=detector, f=features: d.detect(f, current)]
            rows.append((name, backend, costs))
    log(f"timing {len(calls)} calls, {args.runs} runs each, interleaved")
    stats = time_interleaved(calls, args.runs)
    m = machine()
    print(f"CPU: {m['cpu']}; features: {' '.join(m['features']) or 'none of note'}; threads {args.threads}; "
          f"end-to-end p50 in ms, float32, random weights\n")
    print("| candidate | input | params (M) | G multiply-adds | ops pair / detect | backend | pair p50 | goal cached p50 |")
    print("|---|---|---|---|---|---|---|---|")
    for (name, backend, c), pair, cached in zip(rows, stats[0::2], stats[1::2]):
        print(f"| {name} | {c['size']} | {c['params_m']:.2f} | {c['gmacs']:.3f} | {c['ops_pair']} / {c['ops_detect']} "
              f"| {backend} | {pair.p50_ms:.1f} | {cached.p50_ms:.1f} |")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except InputError as err:
        sys.exit(f"edge_candidates: {err}")
