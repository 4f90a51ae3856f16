"""The decision threshold: how sure a model must be before it calls a pixel changed, chosen on valid.

Every network here ends in a 1x1 conv to two logits, and the runtime takes their argmax: a pixel is
changed where ``logit1 - logit0 > 0``, p(changed) above 0.5. The paper's mIoU averages IoU over samples,
so a small target missed costs a whole sample's IoU while a few extra pixels around a large one cost
little; the IoU-best threshold can lie below 0.5. A shift ``s`` of the changed class's logit moves it:
changed where ``logit1 - logit0 > -s``. Folded into the classifier's bias (``shift_changed_logit``),
the shift costs nothing at run time, and export, int8 calibration, every backend and the ONNX contract
see an ordinary model. ``shift_table`` measures each of ``SHIFTS`` on a split and ``choose_shift`` takes
the best, as ``rtd-edge eval`` chooses the pixel-difference threshold on valid.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from rtd_edge.evaluation.metrics import Metrics
from rtd_edge.network import Network

SHIFTS = tuple(float(s) for s in np.round(np.arange(-1.0, 2.01, 0.25), 2))   # logit units; 0 is the argmax


@torch.no_grad()
def shift_changed_logit(model: Network, shift: float) -> Network:
    """The same network with ``shift`` added to the changed class's logit (its classifier's bias):
    its argmax is the original's ``logit1 - logit0 > -shift`` up to float rounding (a head at a coarser
    stride upsamples its logits bilinearly, whose weights sum to 1, so the shift passes through)."""
    model.classifier.bias[1] += shift
    return model


@torch.no_grad()
def shift_table(model: Network, split_dir: Path, limit: int | None = None, batch_size: int = 16,
                progress: bool = True) -> dict[float, dict]:
    """Each of SHIFTS -> the paper's metrics (``Metrics.result``, in percent, without the per-sample
    array; with ``samples``, their count) of ``model`` on the first ``limit`` samples of ``split_dir``,
    at the model's input size."""
    from torch.utils.data import DataLoader, Subset
    from tqdm import tqdm

    from rtd_edge.data.torch_dataset import RTDDataset
    from rtd_edge.evaluation.report import bar_disabled

    dataset = RTDDataset(split_dir, augment=False, seed=0, size=model.cfg.input_size[0])
    if limit is not None and limit < len(dataset):
        dataset = Subset(dataset, range(limit))
    metrics = {shift: Metrics() for shift in SHIFTS}
    model.eval()
    for x, truth in tqdm(DataLoader(dataset, batch_size=batch_size), desc=f"decision threshold ({split_dir.name})",
                         disable=bar_disabled(progress)):
        logits = model(x).float()
        margin = (logits[:, 1] - logits[:, 0]).numpy()     # [B, H, W]
        for shift, m in metrics.items():
            m.update(margin > -shift, truth.numpy())
    table = {}
    for shift, m in metrics.items():
        result = m.result()
        result.pop("iou_per_sample")
        table[shift] = {**result, "samples": m.count}
    return table


def choose_shift(table: dict[float, dict], most: float | None = None) -> float:
    """The shift with the best mIoU, of those up to ``most`` where given (a larger shift marks more pixels,
    and buys its mIoU with regions on pairs where nothing moved); of equal ones, the nearest to the argmax (0)."""
    allowed = [s for s in table if most is None or s <= most]
    if not allowed:
        raise ValueError(f"no measured shift is at most {most}")
    return max(allowed, key=lambda s: (table[s]["miou"], -abs(s)))


def ship(best: Path, out: Path, valid: Path, table_json: Path, most: float | None) -> float:
    """The run's ``best`` checkpoint with its decision shift chosen on ``valid`` and folded into its classifier,
    saved to ``out`` in float16 (what scripts/ship_model.sh exports); the table of shifts to ``table_json``."""
    from rtd_edge.network.checkpoint import load_checkpoint, network_of, save_checkpoint

    ckpt = load_checkpoint(best)
    model = network_of(ckpt, str(best))
    table = shift_table(model, valid)
    shift = choose_shift(table, most)
    for s, row in table.items():
        print(f"decision shift {s:+.2f}: valid mIoU {row['miou']:.2f}  F1 {row['f1']:.2f}"
              + ("  <- chosen" if s == shift else ""))
    decision = {"shift": shift, "chosen_on": "valid", "at_most": most, "samples": table[shift]["samples"],
                "table": [{"shift": s, **row} for s, row in table.items()]}
    table_json.write_text(json.dumps(decision, indent=1) + "\n")
    meta = {**ckpt.meta, "decision_shift": {k: decision[k] for k in ("shift", "chosen_on", "at_most", "samples")}}
    save_checkpoint(out, shift_changed_logit(model, shift), meta=meta, half=True)
    return shift


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m rtd_edge.evaluation.decision",
                                     description="choose a checkpoint's decision shift on a valid split and fold it in")
    parser.add_argument("best", type=Path, help="the training run's best.pt")
    parser.add_argument("out", type=Path, help="the checkpoint to write (float16 weights, the shift folded in)")
    parser.add_argument("valid", type=Path, help="the valid split the shift is chosen on")
    parser.add_argument("table", type=Path, help="where the table of shifts and the choice go (JSON)")
    parser.add_argument("--at-most", type=float, help="choose among shifts up to this one (default: any)")
    args = parser.parse_args(argv)
    ship(args.best, args.out, args.valid, args.table, args.at_most)


if __name__ == "__main__":
    main()
