"""``rtd-edge export``: a checkpoint to a verified, self-describing ONNX model.

The graph is traced at a static input size with torch's ONNX exporter, its input contract
and provenance are written into ``metadata_props``, and it is checked (onnx.checker, then
ONNX Runtime against PyTorch) before it is renamed into place. A failed check leaves no file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import logging
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from rtd_edge.model import contract
from rtd_edge.model.contract import DEFAULT_OPSET, MIN_OPSET
from rtd_edge.network.checkpoint import network_of, load_checkpoint
from rtd_edge.files.inputs import sha256_of
from rtd_edge.model.config import RTDConfig
from rtd_edge.errors import InputError, RuntimeFailure, first_line
from rtd_edge.files.outputs import OutputSet, atomic_path, check_outputs
from rtd_edge.network import inference
from rtd_edge.model.digest import write_sealed
from rtd_edge.export.graph import PairAndGoalMapsGraph
from rtd_edge.export.verify import (
    PairCheck, check_finite_weights, check_onnx_file, compare, logit_tolerance, run_onnxruntime, verification_pairs,
)



@dataclass
class ExportReport:
    output: Path
    input_size: tuple[int, int]               # (height, width) of the graph's inputs
    checks: list[PairCheck] = field(default_factory=list)
    goal_cache_diff: float | None = None      # goal lane + detect graph vs PyTorch, when written

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    def table(self) -> str:
        lines = [f"{'pair':<10} {'max |diff|':>12} {'mask agreement':>15}  result"]
        for c in self.checks:
            lines.append(f"{c.name:<10} {c.max_abs_diff:>12.2e} {100 * c.mask_agreement:>14.4f}%  "
                         f"{'ok' if c.passed else 'FAIL'}")
        return "\n".join(lines)


@contextlib.contextmanager
def quiet_exporter():
    """The exporter reports progress on stdout, and warnings through logging: hide both."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


def trace_graph(model, opset: int, name: str) -> TracedGraphs:
    """torch.onnx (dynamo exporter) of the pair with the goal lane's maps, at the model's static input size."""
    features = list(contract.goal_features(model.cfg.to_dict()))
    example = (image_example(model), image_example(model))   # two tensors: one passed twice is traced as one input
    try:
        with quiet_exporter(), torch.no_grad():
            program = torch.onnx.export(PairAndGoalMapsGraph(model).eval(), example, dynamo=True,
                                        opset_version=opset, input_names=list(contract.INPUT_NAMES),
                                        output_names=[contract.OUTPUT_NAME, *features], optimize=True)
    except Exception as err:
        raise RuntimeFailure(f"{name}: the ONNX exporter failed ({type(err).__name__}: {err})") from None
    return TracedGraphs(program.model_proto, features)


def image_example(model) -> torch.Tensor:
    return torch.zeros(1, model.cfg.in_chans, *model.cfg.input_size)


class TracedGraphs:
    """One trace, and the exported graphs cut from it: each keeps the nodes that lead from its inputs
    to its outputs, as the traced graph holds them."""

    def __init__(self, traced, features: list[str]):
        from onnx.utils import Extractor

        self.traced = traced
        self.features = features                 # the goal lane's maps, in order
        self.extractor = Extractor(traced)       # its shape inference once, for every cut

    def cut(self, inputs: list[str], outputs: list[str]):
        graph = self.extractor.extract_model(inputs, outputs)
        graph.producer_name, graph.producer_version = self.traced.producer_name, self.traced.producer_version
        graph.graph.name = self.traced.graph.name   # the exporter's, not "Extracted from ..."
        return graph

    def pair(self):
        """goal, current -> logits."""
        return self.cut(list(contract.INPUT_NAMES), [contract.OUTPUT_NAME])

    def goal_lane(self):
        """goal -> the goal lane's maps."""
        return self.cut([contract.INPUT_NAMES[0]], self.features)

    def detect_from_goal(self):
        """the goal lane's maps, current -> logits."""
        return self.cut([*self.features, contract.INPUT_NAMES[1]], [contract.OUTPUT_NAME])


def export_goal_cache(model, traced: TracedGraphs, output: Path, props: dict[str, str],
                      fixture: tuple[np.ndarray, np.ndarray], expected: np.ndarray) -> float:
    """Write the two graphs of goal caching beside ``output``, verified on the fixture pair.

    Returns the max |logit difference| of goal lane + detect graph against PyTorch.
    """
    from rtd_edge.runtime.backends.onnxruntime import open_session, session_goal_cache

    goal_path, detect_path = contract.goal_cache_paths(output)
    with atomic_path(goal_path) as goal_tmp, atomic_path(detect_path) as detect_tmp:
        write_graph(traced.goal_lane(), goal_tmp, {**props, contract.PREFIX + "role": "goal_lane"})
        write_graph(traced.detect_from_goal(), detect_tmp, {**props, contract.PREFIX + "role": "detect_from_goal"})
        cache = session_goal_cache(open_session(goal_tmp), open_session(detect_tmp))
        goal_maps = cache.goal_lane({contract.INPUT_NAMES[0]: fixture[0]})
        diff = float(np.abs(cache.logits(goal_maps, contract.INPUT_NAMES[1], fixture[1]) - expected).max())
        if diff > logit_tolerance(model):
            raise RuntimeFailure(f"{output}: goal-cached graphs disagree with PyTorch by {diff:.2e}; nothing written")
    return diff


def write_graph(model, path: Path, props: dict[str, str]) -> None:
    contract.set_metadata_props(model, props)
    write_sealed(model, path)


def at_size(config: RTDConfig, size: int | None) -> RTDConfig:
    """``config`` with a ``size`` x ``size`` input (None: as it is), within the config's own bounds.

    Only the recorded size changes: no parameter's shape depends on it (the position encodings are
    convolutions, the correlation runs over whatever maps it gets), so the weights load unchanged.
    """
    if size is None:
        return config
    try:
        return dataclasses.replace(config, input_size=(size, size))
    except ValueError as err:   # a multiple of the encoder's stride, at most MAX_INPUT_SIDE
        raise InputError(f"--size {size}: {first_line(err)}") from None


def export_onnx(checkpoint: str | Path, output: str | Path, opset: int = DEFAULT_OPSET,
                random_pairs: int = 3, fuse: bool = True, goal_cache: bool = False,
                size: int | None = None) -> ExportReport:
    """Export, verify, then rename into place. ``fuse`` applies the exact inference rewrites first;
    ``goal_cache`` also writes the goal-lane and detect-from-goal graphs beside the output; ``size``
    exports at ``size`` x ``size`` instead of the checkpoint's input size (None).
    Inside an open ``OutputSet`` the files wait for that set's commit."""
    if opset < MIN_OPSET:
        raise InputError(f"--opset {opset}: rtd-edge exports opset {MIN_OPSET} or newer")
    checkpoint, output = Path(checkpoint), Path(output)
    written = [output, *contract.goal_cache_paths(output)] if goal_cache else [output]
    check_outputs(written, inputs=[checkpoint])   # fail before the slow part
    ckpt = load_checkpoint(checkpoint)
    ckpt.config = at_size(ckpt.config, size)   # before building: a bad size fails before the slow part
    model = network_of(ckpt, str(checkpoint))
    check_finite_weights(model.state_dict(), str(checkpoint))
    pairs = verification_pairs(model.cfg.input_size, random_pairs)
    with torch.no_grad():   # the reference outputs, before tracing touches the model
        expected = {name: model(torch.from_numpy(np.concatenate([g, c], 1))).numpy()
                    for name, (g, c) in pairs.items()}
    report = ExportReport(output, model.cfg.input_size)
    graph_model = inference.fuse(model) if fuse else model   # qualified: the argument fuse is the flag
    props = contract.metadata_props(model.cfg.input_size, model.cfg.to_json(), sha256_of(checkpoint))
    with OutputSet(), atomic_path(output) as tmp:   # the model and its goal-caching graphs together
        traced = trace_graph(graph_model, opset, str(output))
        write_graph(traced.pair(), tmp, props)
        try:
            check_onnx_file(tmp)
        except Exception as err:
            raise RuntimeFailure(f"{output}: onnx.checker rejected the export ({err})") from None
        got = run_onnxruntime(tmp, pairs)
        report.checks = [compare(name, expected[name], got[name], logit_tolerance(model)) for name in pairs]
        if not report.passed:
            raise RuntimeFailure(f"{output}: ONNX Runtime disagrees with PyTorch; nothing written\n{report.table()}")
        if goal_cache:
            report.goal_cache_diff = export_goal_cache(graph_model, traced, output, props, pairs["fixture"],
                                                       expected["fixture"])
    return report


def export_float(checkpoint: Path, scratch: Path, log=print) -> Path:
    """The float ONNX graphs of ``checkpoint`` (pair and goal-caching), exported and verified into ``scratch``."""
    from rtd_edge.network.checkpoint import load_checkpoint

    onnx_path = scratch / "float.onnx"
    load_checkpoint(checkpoint)   # a file it refuses is refused in its one line, before any progress line
    log(f"exporting the float graphs of {checkpoint} (pair and goal-caching, verified against PyTorch)")
    export_onnx(checkpoint, onnx_path, goal_cache=True)
    return onnx_path
