"""``rtd-edge train``: the reference's recipe, resumable, on a CPU, a GPU, or several processes.

Recipe (ARCHITECTURE.md): cross-entropy + soft Dice, Adam betas (0.5, 0.999), batch 16, early
stopping after 5 epochs without a lower validation loss, the best-validation checkpoint kept.
Learning rate: 1e-4 with the released code's linear decay lr * (101 - epoch) / 100, not the
1e-3 of the paper's table: the authors' released checkpoint came from the code, so the code's
value is the one known to produce the paper's model. ``--lr`` overrides it.

Run folder: ``state.pt`` (everything ``--resume`` needs, written atomically at each epoch's
end), ``best.pt`` (our checkpoint format, loadable by ``load_model``), ``log.jsonl`` (one line
per epoch) and ``curves.png`` (losses and validation mIoU).

Under ``torchrun --nproc-per-node N`` the same command trains with DistributedDataParallel
(gloo on CPU, nccl on GPU); ``--batch-size`` stays the global batch.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Subset
from torch.utils.data.distributed import DistributedSampler
from tqdm import tqdm

from rtd_edge.checkpoint import read_checkpoint, save_checkpoint
from rtd_edge.config import RTDConfig
from rtd_edge.data import RTDDataset
from rtd_edge.errors import InputError
from rtd_edge.fileio import atomic_path, write_text_atomic
from rtd_edge.losses import rtd_loss
from rtd_edge.metrics import Metrics
from rtd_edge.model import RTDNet

STATE_FORMAT = "rtd-edge-train-state/1"


@dataclass
class TrainSettings:
    data: str
    out: str
    variant: str = "paper"
    epochs: int = 100
    batch_size: int = 16
    val_batch_size: int = 16
    lr: float = 1e-4
    betas: tuple[float, float] = (0.5, 0.999)
    patience: int = 5
    seed: int = 0
    max_train_samples: int | None = None
    max_val_samples: int | None = None
    bf16: bool = True
    workers: int = 1


class Distributed:
    """Rank and world size, from torchrun's environment (one process when it is absent)."""

    def __init__(self):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        if self.world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()

    def broadcast_flag(self, flag: bool) -> bool:
        if self.world == 1:
            return flag
        t = torch.tensor([int(flag)])
        dist.broadcast(t, 0)
        return bool(t.item())

    def close(self) -> None:
        if self.world > 1 and dist.is_initialized():
            dist.destroy_process_group()


def device_for(d: Distributed) -> torch.device:
    return torch.device(f"cuda:{d.local_rank}") if torch.cuda.is_available() else torch.device("cpu")


def autocast(device: torch.device, bf16: bool):
    if not bf16:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def split_dataset(data: Path, split: str, limit: int | None, augment: bool, seed: int):
    folder = data / split
    if not folder.is_dir():
        raise InputError(f"{folder}: no '{split}' split in the dataset folder")
    dataset = RTDDataset(folder, augment=augment, seed=seed)
    if limit is not None and limit < len(dataset):
        return Subset(dataset, range(limit)), dataset
    return dataset, dataset


def lr_lambda(epoch: int) -> float:
    """The released code's linear decay, lr * (101 - epoch) / 100 for epoch 1..100 (epoch here from 0)."""
    return max(0.0, (100 - epoch) / 100)


def evaluate(model, loader, device, bf16: bool) -> dict:
    model.eval()
    metrics, loss_sum, n = Metrics(), 0.0, 0
    with torch.no_grad(), autocast(device, bf16):
        for x, y in loader:
            x, y = x.to(device), y.to(device)
            logits = model(x)
            loss_sum += float(rtd_loss(logits, y)) * len(x)
            n += len(x)
            metrics.update(logits.argmax(1).cpu().numpy(), y.cpu().numpy())
    result = metrics.result()
    return {"val_loss": loss_sum / n, "val_miou": result["miou"], "val_f1": result["f1"]}


def plot_curves(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [h["epoch"] for h in history]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    a.plot(epochs, [h["train_loss"] for h in history], "o-", label="train")
    a.plot(epochs, [h["val_loss"] for h in history], "o-", label="valid")
    a.set_xlabel("epoch"), a.set_ylabel("CE + Dice loss"), a.legend(), a.grid(alpha=0.3)
    b.plot(epochs, [h["val_miou"] for h in history], "o-", color="tab:green")
    b.set_xlabel("epoch"), b.set_ylabel("validation mIoU (%)"), b.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def dataset_provenance(data: Path) -> dict:
    info = {"path": str(data)}
    try:
        stats = json.loads((data / "dataset.json").read_text())
        info.update({k: stats[k] for k in ("generator_version", "seed", "counts") if k in stats})
    except (OSError, ValueError):
        pass
    return info


def save_state(path: Path, model, optimizer, scheduler, epoch: int, progress: dict, settings: TrainSettings):
    payload = {
        "format": STATE_FORMAT,
        "settings": asdict(settings),
        "config": model.cfg.to_dict(),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "epoch": epoch,                      # epochs completed
        "torch_rng": torch.get_rng_state(),
        "progress": progress,
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def train(settings: TrainSettings, resume: bool = False, new_lr: float | None = None) -> dict:
    """Train, or with ``resume`` continue the run in ``settings.out``; ``new_lr`` then replaces the
    run's base learning rate from the next epoch on (the decay schedule continues)."""
    d = Distributed()
    try:
        return _train(settings, resume, d, new_lr)
    finally:
        d.close()


def _train(s: TrainSettings, resume: bool, d: Distributed, new_lr: float | None = None) -> dict:
    data, out = Path(s.data), Path(s.out)
    if not data.is_dir():
        raise InputError(f"{data}: no such dataset folder")
    if s.batch_size % d.world:
        raise InputError(f"--batch-size {s.batch_size} does not split over {d.world} processes")
    if d.main:
        out.mkdir(parents=True, exist_ok=True)
    d.barrier()
    state_path = out / "state.pt"
    if not resume and state_path.exists():
        raise InputError(f"{state_path}: a run is already there; pass --resume to continue it or choose another --out")

    device = device_for(d)
    torch.manual_seed(s.seed)
    model = RTDNet(RTDConfig.for_variant(s.variant)).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=s.lr, betas=s.betas)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda)
    progress = {"best_val_loss": float("inf"), "bad_epochs": 0, "history": [], "samples_seen": 0,
                "wall_s": 0.0, "best_epoch": None}
    start_epoch = 0
    if resume:
        state = read_checkpoint(state_path)
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            raise InputError(f"{state_path}: not an rtd-edge training state")
        if state["config"] != model.cfg.to_dict():
            raise InputError(f"{state_path}: was trained with another variant or config")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"])
        start_epoch, progress = state["epoch"], state["progress"]
        if new_lr is not None:
            scheduler.base_lrs = [new_lr for _ in scheduler.base_lrs]
            for group in optimizer.param_groups:
                group["initial_lr"], group["lr"] = new_lr, new_lr * lr_lambda(start_epoch)
            progress.setdefault("lr_changes", []).append({"from_epoch": start_epoch + 1, "lr": new_lr})

    train_set, train_base = split_dataset(data, "train", s.max_train_samples, augment=True, seed=s.seed)
    val_set, _ = split_dataset(data, "valid", s.max_val_samples, augment=False, seed=s.seed)
    sampler = DistributedSampler(train_set, d.world, d.rank, shuffle=True, seed=s.seed, drop_last=True)
    loader = DataLoader(train_set, batch_size=s.batch_size // d.world, sampler=sampler,
                        num_workers=s.workers, drop_last=True, persistent_workers=False)
    val_loader = DataLoader(val_set, batch_size=s.val_batch_size, num_workers=s.workers)
    net = DistributedDataParallel(model) if d.world > 1 else model
    bf16 = s.bf16 and (device.type == "cuda" or torch.backends.mkldnn.is_available())

    summary = {"stopped": "epochs", "main": d.main}
    for epoch in range(start_epoch, s.epochs):
        if progress["bad_epochs"] >= s.patience:
            summary["stopped"] = "early"
            break
        sampler.set_epoch(epoch)
        train_base.set_epoch(epoch)
        net.train()
        started, loss_sum, batches = time.time(), 0.0, 0
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{s.epochs}", disable=not d.main, leave=False)
        for x, y in bar:
            x, y = x.to(device), y.to(device)
            with autocast(device, bf16):
                logits = net(x)
            loss = rtd_loss(logits, y)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            loss_sum, batches = loss_sum + float(loss.detach()), batches + 1
            bar.set_postfix(loss=f"{loss_sum / batches:.4f}")
        scheduler.step()
        progress["samples_seen"] += batches * s.batch_size
        progress["wall_s"] += time.time() - started

        stop = False
        if d.main:
            row = {"epoch": epoch + 1, "train_loss": loss_sum / max(batches, 1),
                   **evaluate(model, val_loader, device, bf16),
                   "lr": optimizer.param_groups[0]["lr"], "samples_seen": progress["samples_seen"],
                   "wall_s": round(progress["wall_s"], 1)}
            progress["history"].append(row)
            if row["val_loss"] < progress["best_val_loss"]:
                progress.update(best_val_loss=row["val_loss"], bad_epochs=0, best_epoch=epoch + 1)
                save_checkpoint(out / "best.pt", model, meta={
                    "variant": s.variant, "epoch": epoch + 1, "data": dataset_provenance(data),
                    "metrics": {k: row[k] for k in ("val_loss", "val_miou", "val_f1")},
                    "samples_seen": progress["samples_seen"], "train_wall_s": round(progress["wall_s"], 1),
                    "hardware": torch.cuda.get_device_name() if device.type == "cuda" else "cpu",
                    "processes": d.world, "lr": s.lr, "bf16": bf16})
            else:
                progress["bad_epochs"] += 1
            write_text_atomic(out / "log.jsonl", "".join(json.dumps(h) + "\n" for h in progress["history"]))
            plot_curves(progress["history"], out / "curves.png")
            save_state(out / "state.pt", model, optimizer, scheduler, epoch + 1, progress, s)
            tqdm.write(f"epoch {epoch + 1}: train {row['train_loss']:.4f}  valid {row['val_loss']:.4f}  "
                       f"mIoU {row['val_miou']:.1f}  F1 {row['val_f1']:.1f}  ({row['wall_s']:.0f} s)")
            stop = progress["bad_epochs"] >= s.patience
        d.barrier()
        if d.broadcast_flag(stop):
            summary["stopped"] = "early"
            break
    summary.update(progress)
    return summary
