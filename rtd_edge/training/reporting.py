"""What a run reports: log.jsonl and curves.png after each epoch, a line on the terminal, and what
identifies the files it started from (for best.pt's meta)."""

from __future__ import annotations

import json
from pathlib import Path

from tqdm import tqdm

from rtd_edge.files.outputs import atomic_path, write_text_atomic
from rtd_edge.files.inputs import open_regular_file, sha256_of


def report_epoch(out: Path, history: list[dict]) -> None:
    """log.jsonl and curves.png from the whole history, and the last epoch's line."""
    write_text_atomic(out / "log.jsonl", "".join(json.dumps(h) + "\n" for h in history))
    plot_curves(history, out / "curves.png")
    row = history[-1]
    tqdm.write(f"epoch {row['epoch']}: train {row['train_loss']:.4f}  valid {row['val_loss']:.4f}  "
               f"mIoU {row['val_miou']:.1f}  F1 {row['val_f1']:.1f}  ({row['wall_s']:.0f} s)")


def plot_curves(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seen = [h["samples_seen"] / 1000 for h in history]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    a.plot(seen, [h["train_loss"] for h in history], "o-", label="train")
    a.plot(seen, [h["val_loss"] for h in history], "o-", label="valid")
    a.set_xlabel("training samples seen (thousands)"), a.set_ylabel("CE + Dice loss")
    a.legend(), a.grid(alpha=0.3)
    b.plot(seen, [h["val_miou"] for h in history], "o-", color="tab:green")
    b.set_xlabel("training samples seen (thousands)"), b.set_ylabel("validation mIoU (%)")
    b.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def dataset_identity(data: Path) -> dict:
    """What identifies a dataset (generator version, seed, counts), not where it lay on this machine."""
    info = {"folder": data.name}
    if not (data / "dataset.json").exists():
        return info
    try:
        with open_regular_file(data / "dataset.json") as f:  # a FIFO here is refused, not waited on
            stats = json.loads(f.read())
        info.update({k: stats[k] for k in ("generator_version", "profile", "seed", "counts") if k in stats})
    except (OSError, ValueError):
        pass
    return info


def file_identity(path: Path) -> dict:
    """What identifies a file a run started from (its name and content), not where it lay."""
    return {"file": path.name, "sha256": sha256_of(path)}
