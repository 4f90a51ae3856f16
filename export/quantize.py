"""Static int8 quantisation of an exported float model, calibrated on real image pairs.

1. Calibrate (MinMax) on pairs of a dataset's calibration split and quantize every weight
   MatMul and Conv to QDQ int8 (per-channel weights, uint8 activations: the U8S8 kernels that
   VNNI and AMX run). Products of two activations (attention, correlation) stay float.
2. Measure each quantised layer's sensitivity: the signal-to-quantisation-noise ratio of its
   output against the float model's, on held-out pairs (onnxruntime's qdq_loss_debug).
3. Keep the least tolerant layers in float, more of them each round, until the mask agrees with
   the float model's on held-out pairs (another split than calibration) on >= 99 % of pixels.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
from onnxruntime.quantization import CalibrationDataReader

from rtd_edge.model import contract
from rtd_edge.data.layout import load_sample, sample_names
from rtd_edge.errors import InputError, RuntimeFailure
from rtd_edge.files.outputs import atomic_path
from rtd_edge.model.digest import write_sealed
from rtd_edge.runtime.images import preprocess
from rtd_edge.model.contract import ModelInfo

MIN_AGREEMENT = 0.99
# Layers kept in float per round, most sensitive first (0: quantize everything that can be).
EXCLUSION_ROUNDS = (0, 4, 8, 16, 32, 64)


@dataclass
class QuantReport:
    agreement: float = 0.0
    max_prob_diff: float = 0.0
    kept_float: list[str] = field(default_factory=list)
    quantized: int = 0
    rounds: list[dict] = field(default_factory=list)


# The first of these splits that exists calibrates; the first other one checks the result.
CALIBRATION_SPLITS = ("train", "valid", "test")
CHECK_SPLITS = ("valid", "test", "train")


def first_split(data: Path, preferred: tuple[str, ...], avoid: str | None = None) -> str:
    for split in preferred:
        if split != avoid and (data / split).is_dir():
            return split
    if avoid is None:
        raise InputError(f"{data}: needs a {' or '.join(preferred)} split for int8 calibration")
    others = " or ".join(f"{s}/" for s in preferred if s != avoid)
    raise InputError(f"{data}: int8 calibrates on {avoid}/ and needs another split ({others}) to check "
                     f"the int8 model against the float one on pairs it was not calibrated on")


def check_calibration_data(data: Path) -> None:
    """Before anything is written: ``data`` has both splits ``quantize_int8`` reads, each with samples."""
    calib_split = first_split(data, CALIBRATION_SPLITS)
    for split in (calib_split, first_split(data, CHECK_SPLITS, avoid=calib_split)):
        sample_names(data / split)   # refuses a split without samples


def split_pairs(data: Path, preferred: tuple[str, ...], limit: int, info: ModelInfo, avoid: str | None = None):
    """(split, list of {goal, current} feeds) from the first split of ``preferred`` that exists."""
    split = first_split(data, preferred, avoid)
    feeds = []
    for name in sample_names(data / split)[:limit]:
        goal, current, _ = load_sample(data / split, name)
        feeds.append({info.inputs[0]: preprocess(goal, info), info.inputs[1]: preprocess(current, info)})
    return split, feeds


class FeedReader(CalibrationDataReader):
    """onnxruntime's calibration reader over a list of feeds."""

    def __init__(self, feeds: list[dict]):
        self._feeds = iter(feeds)

    def get_next(self):
        return next(self._feeds, None)


def quantisable_nodes(model: onnx.ModelProto) -> list[str]:
    """MatMul and Conv nodes whose second input is a weight (an initializer)."""
    weights = {i.name for i in model.graph.initializer}
    return [n.name for n in model.graph.node
            if n.op_type in ("MatMul", "Conv") and len(n.input) > 1 and n.input[1] in weights]


def quantize_graph(float_path: Path, out: Path, calib: list[dict], nodes: list[str]) -> None:
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    quantize_static(str(float_path), str(out), FeedReader(calib), quant_format=QuantFormat.QDQ,
                    op_types_to_quantize=["MatMul", "Conv"], nodes_to_quantize=nodes, per_channel=True,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                    calibrate_method=CalibrationMethod.MinMax)


def change_probability(session, feed: dict, info: ModelInfo) -> np.ndarray:
    logits = session.run([info.output], feed)[0][0].astype(np.float64)
    e = np.exp(logits - logits.max(0))
    return e[info.changed_class] / e.sum(0)


def compare_models(float_path: Path, int8_path: Path, feeds: list[dict], info: ModelInfo) -> tuple[float, float]:
    """(mask agreement, max |probability difference|) of the int8 model against the float one."""
    from rtd_edge.runtime.backends.onnxruntime import open_session

    f, q = open_session(float_path), open_session(int8_path)
    agree, total, worst = 0, 0, 0.0
    for feed in feeds:
        pf, pq = change_probability(f, feed, info), change_probability(q, feed, info)
        agree += int(((pf > 0.5) == (pq > 0.5)).sum())
        total += pf.size
        worst = max(worst, float(np.abs(pf - pq).max()))
    return agree / total, worst


def layer_sensitivity(float_path: Path, int8_path: Path, feeds: list[dict], scratch: Path) -> dict[str, float]:
    """SQNR (dB) of each quantised node's output against the float model's, lowest = most sensitive."""
    from onnxruntime.quantization.qdq_loss_debug import (
        collect_activations, compute_activation_error, create_activation_matching,
        modify_model_output_intermediate_tensors,
    )

    f_aug, q_aug = scratch / "float_aug.onnx", scratch / "int8_aug.onnx"
    modify_model_output_intermediate_tensors(str(float_path), str(f_aug))
    modify_model_output_intermediate_tensors(str(int8_path), str(q_aug))
    float_acts = collect_activations(str(f_aug), FeedReader(feeds))
    int8_acts = collect_activations(str(q_aug), FeedReader(feeds))
    errors = compute_activation_error(create_activation_matching(int8_acts, float_acts))
    producer = {o: n.name for n in onnx.load(str(float_path), load_external_data=False).graph.node for o in n.output}
    return {producer[t]: float(e["xmodel_err"]) for t, e in errors.items() if t in producer}


def quantize_int8(float_path: Path, output: Path, data: Path, info: ModelInfo, calib_samples: int = 64,
                  check_samples: int = 24, log=print) -> QuantReport:
    """Write ``output``: the int8 model, or raise RuntimeFailure (nothing written) under 99 % agreement."""
    calib_split, calib = split_pairs(data, CALIBRATION_SPLITS, calib_samples, info)
    check_split, check = split_pairs(data, CHECK_SPLITS, check_samples, info, avoid=calib_split)
    log(f"int8: calibrating on {len(calib)} pairs of {calib_split}/, checking on {len(check)} pairs of {check_split}/")
    nodes = quantisable_nodes(onnx.load(str(float_path), load_external_data=False))
    report = QuantReport()
    with tempfile.TemporaryDirectory(prefix="rtd-int8-") as scratch:
        scratch = Path(scratch)
        candidate = scratch / "int8.onnx"
        ranked: list[str] | None = None
        for keep in EXCLUSION_ROUNDS:
            kept = ranked[:keep] if ranked else []
            quantize_graph(float_path, candidate, calib, [n for n in nodes if n not in kept])
            agreement, worst = compare_models(float_path, candidate, check, info)
            report.rounds.append({"kept_float": keep, "agreement": agreement, "max_prob_diff": worst})
            log(f"int8: {len(nodes) - len(kept)} of {len(nodes)} layers int8 -> mask agreement "
                f"{100 * agreement:.3f} %, max |dp| {worst:.3f}")
            if agreement >= MIN_AGREEMENT:
                report.agreement, report.max_prob_diff, report.kept_float = agreement, worst, kept
                report.quantized = len(nodes) - len(kept)
                break
            if ranked is None:   # measured once, on the fully quantised model
                sqnr = layer_sensitivity(float_path, candidate, check[:4], scratch)
                ranked = sorted(nodes, key=lambda n: sqnr.get(n, float("inf")))
        else:
            raise RuntimeFailure(f"{output}: int8 mask agreement {100 * agreement:.2f} % stays under "
                                 f"{100 * MIN_AGREEMENT:.0f} % even with {EXCLUSION_ROUNDS[-1]} layers in float")
        model = onnx.load(str(candidate))
        props = {p.key: p.value for p in onnx.load(str(float_path), load_external_data=False).metadata_props}
        props[contract.PREFIX + "precision"] = "int8"
        props[contract.PREFIX + "int8"] = json.dumps({"calibration": f"{calib_split}/ x{len(calib)}",
                                                      "agreement": agreement, "kept_float": kept})
        contract.set_metadata_props(model, props)
        with atomic_path(output) as tmp:
            write_sealed(model, tmp)
    return report
