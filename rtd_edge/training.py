"""``rtd-edge train``: a recipe (rtd_edge/recipes.py), resumable to the step, on a CPU, a GPU,
or several processes.

Loss: cross-entropy + soft Dice (with ``--teacher``, plus the KL divergence to a teacher's soft
targets: rtd_edge/distill.py); optimizer Adam; batch 16. ``--recipe paper`` is the authors'
released code (learning rate 1e-4 with its linear decay, dropout 0.1, 256x256, early stopping
after 5 epochs without a lower validation loss); ``--recipe cpu`` is the small-budget recipe
this project measured (warm-up plus cosine at 1e-3, no dropout, 128x128, best validation mIoU).

Run folder: ``state.pt`` (everything ``--resume`` needs, written atomically at each epoch's
end and every ``checkpoint_every_s`` seconds inside an epoch, so that a killed run loses
minutes), ``best.pt`` (our checkpoint format, loadable by ``load_model``), ``log.jsonl``
(one line per epoch) and ``curves.png`` (losses and validation mIoU).

Under ``torchrun --nproc-per-node N`` the same command trains with DistributedDataParallel
(gloo on CPU, nccl on GPU); ``--batch-size`` stays the global batch.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Sampler, Subset
from torch.utils.data.distributed import DistributedSampler
from tqdm import tqdm

from rtd_edge.checkpoint import load_model, read_checkpoint, save_checkpoint, save_torch_file
from rtd_edge.config import RTDConfig
from rtd_edge.data import RTDDataset
from rtd_edge.errors import InputError, RuntimeFailure, first_line
from rtd_edge.fileio import atomic_path, make_output_folder, one_writer, write_text_atomic
from rtd_edge.inputs import open_regular_file, sha256_of
from rtd_edge.distill import open_soft_targets, teacher_identity
from rtd_edge.losses import distillation_loss, rtd_loss
from rtd_edge.metrics import Metrics
from rtd_edge.model import RTDNet
from rtd_edge.recipes import RECIPES, lr_factor

STATE_FORMAT = "rtd-edge-train-state/1"
# What save_state writes, and the types --resume relies on.
STATE_ENTRIES = {"settings": dict, "config": dict, "model": dict, "optimizer": dict, "scheduler": dict,
                 "epoch": int, "torch_rng": torch.Tensor, "progress": dict}


# Settings a resumed run keeps from its state (the rest, such as --epochs, may change).
# --lr on resume is applied after this, as a new base rate.
RUN_IDENTITY = ("variant", "recipe", "batch_size", "lr", "size", "drop_rate", "patience", "warmup_steps",
                "schedule", "select", "betas", "seed", "max_train_samples", "init", "bf16", "teacher",
                "distill_weight")
# Identity settings added after the first states were written: a state without them had their default.
LATER_IDENTITY = {"teacher": None, "distill_weight": 1.0}


@dataclass
class TrainSettings:
    """One run. Fields left None take the recipe's value (rtd_edge/recipes.py)."""

    data: str
    out: str
    variant: str = "paper"
    recipe: str = "paper"
    epochs: int = 100
    batch_size: int = 16
    val_batch_size: int = 16
    lr: float | None = None
    size: int | None = None
    drop_rate: float | None = None
    patience: int | None = None
    warmup_steps: int | None = None
    schedule: str | None = None
    select: str | None = None
    betas: tuple[float, float] | None = None
    seed: int = 0
    max_train_samples: int | None = None
    max_val_samples: int | None = None
    init: str | None = None               # weights to start from, e.g. a 128x128 run's best.pt
    teacher: str | None = None            # soft-targets folder (rtd-edge distill-targets) to distill from
    distill_weight: float = 1.0           # the distillation term's weight beside CE + Dice
    bf16: bool = True
    workers: int = 1
    checkpoint_every_s: float = 600.0     # state.pt inside an epoch at least this often
    stop_after_steps: int | None = None   # checkpoint and stop after this many steps (this call)

    def __post_init__(self):
        if self.recipe not in RECIPES:
            raise InputError(f"unknown recipe {self.recipe!r}; choose from {', '.join(RECIPES)}")
        recipe = asdict(RECIPES[self.recipe])
        for name, value in recipe.items():
            if getattr(self, name) is None:
                setattr(self, name, value)
        self.betas = tuple(self.betas)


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
        t = self._flag_tensor(flag)
        dist.broadcast(t, 0)
        return bool(t.item())

    def any_flag(self, flag: bool) -> bool:
        """True on every process when ``flag`` is true on any, so that all of them stop together."""
        if self.world == 1:
            return flag
        t = self._flag_tensor(flag)
        dist.all_reduce(t, dist.ReduceOp.MAX)
        return bool(t.item())

    def _flag_tensor(self, flag: bool) -> torch.Tensor:
        return torch.tensor([int(flag)], device=device_for(self))   # nccl takes GPU tensors only

    def close(self) -> None:
        if self.world > 1 and dist.is_initialized():
            dist.destroy_process_group()


def device_for(d: Distributed) -> torch.device:
    return torch.device(f"cuda:{d.local_rank}") if torch.cuda.is_available() else torch.device("cpu")


def autocast(device: torch.device, bf16: bool):
    if not bf16:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def split_dataset(data: Path, split: str, limit: int | None, augment: bool, seed: int, size: int,
                  teacher: str | None = None):
    """The split as a Dataset (its first ``limit`` samples), and the whole split's; with ``teacher``,
    each sample also carries the teacher's soft targets."""
    folder = data / split
    if not folder.is_dir():
        raise InputError(f"{folder}: no '{split}' split in the dataset folder")
    dataset = RTDDataset(folder, augment=augment, seed=seed, size=size)
    if teacher is not None:
        dataset.soft_targets = open_soft_targets(Path(teacher), data, split, dataset.names)
    if limit is not None and limit < len(dataset):
        return Subset(dataset, range(limit)), dataset
    return dataset, dataset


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
        info.update({k: stats[k] for k in ("generator_version", "seed", "counts") if k in stats})
    except (OSError, ValueError):
        pass
    return info


def file_identity(path: Path) -> dict:
    """What identifies a file a run started from (its name and content), not where it lay."""
    return {"file": path.name, "sha256": sha256_of(path)}


class ResumableSampler(Sampler):
    """The DistributedSampler's order for an epoch, from its ``skip``-th index on (mid-epoch resume)."""

    def __init__(self, base: DistributedSampler):
        self.base = base
        self.skip = 0

    def set_position(self, epoch: int, skip: int) -> None:
        self.base.set_epoch(epoch)
        self.skip = skip

    def __iter__(self):
        return iter(list(self.base)[self.skip:])

    def __len__(self) -> int:
        return len(self.base) - self.skip


def build_model(s: TrainSettings) -> RTDNet:
    """The network a run trains: the variant at the run's size, with the recipe's dropout, from
    ``s.init`` if given. The size goes into the config, so the checkpoint exports and runs at it."""
    try:
        cfg = RTDConfig.for_variant(s.variant, drop_rate=s.drop_rate, input_size=(s.size, s.size))
    except ValueError as err:
        raise InputError(f"--size {s.size}: {first_line(err)}") from None
    model = RTDNet(cfg)
    if s.init is not None:
        start = load_model(s.init)
        ours, theirs = model.cfg.to_dict(), start.cfg.to_dict()
        differ = sorted(k for k in ours if k not in ("drop_rate", "input_size") and ours[k] != theirs[k])
        if differ == ["detail_dim"] and theirs["detail_dim"] == 0:
            # The same network without the detail path: its weights, and the path from its init
            # (whose zero last conv leaves the outputs as they were).
            missing, unexpected = model.load_state_dict(start.state_dict(), strict=False)
            assert not unexpected and all(".detail." in k or k.startswith("decoder.refine.") for k in missing)
        elif differ:
            raise InputError(f"{s.init}: another network ({', '.join(differ)} differ from --variant {s.variant})")
        else:
            model.load_state_dict(start.state_dict())
    return model


def build_optimizer(model: torch.nn.Module, s: TrainSettings) -> torch.optim.Optimizer:
    # fused: one kernel for all parameters instead of ~10 small ops each, whose per-op overhead
    # dominates the optimizer step on a CPU (benchmarks/train_speed.md).
    return torch.optim.Adam(model.parameters(), lr=s.lr, betas=s.betas, fused=True)


def training_step(net, optimizer, x: torch.Tensor, y: torch.Tensor, device: torch.device, bf16: bool,
                  soft: torch.Tensor | None = None, distill_weight: float = 1.0) -> torch.Tensor:
    """One optimizer step on a batch (with ``soft``, the teacher's probabilities, distilling); returns
    the (detached) loss."""
    with autocast(device, bf16):
        logits = net(x)
    loss = rtd_loss(logits, y)
    if soft is not None:
        loss = loss + distill_weight * distillation_loss(logits, soft)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss.detach()


def use_bf16(s: TrainSettings, device: torch.device) -> bool:
    """bfloat16 autocast where the hardware computes it: a GPU, or a CPU with AMX or AVX512-BF16.
    Elsewhere oneDNN emulates it, slower than float32 itself (benchmarks/train_speed.md)."""
    if not s.bf16:
        return False
    return device.type == "cuda" or (torch.backends.mkldnn.is_available() and cpu_has_bf16())


def cpu_has_bf16() -> bool:
    cpu = torch.cpu
    checks = [getattr(cpu, name, None) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    return any(check() for check in checks if check is not None)


def save_state(path: Path, model, optimizer, scheduler, epoch: int, progress: dict, settings: TrainSettings):
    """``epoch`` epochs completed, and ``progress["step_in_epoch"]`` steps of the next one."""
    payload = {
        "format": STATE_FORMAT,
        "settings": asdict(settings),
        "config": model.cfg.to_dict(),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "epoch": epoch,
        "torch_rng": torch.get_rng_state(),
        "progress": progress,
    }
    save_torch_file(payload, path)


def train(settings: TrainSettings, resume: bool = False, new_lr: float | None = None) -> dict:
    """Train, or with ``resume`` continue the run in ``settings.out``; ``new_lr`` then replaces the
    run's base learning rate from the next epoch on (the decay schedule continues)."""
    d = Distributed()
    try:
        out = make_output_folder(settings.out)   # on every process: all of them fail alike where it cannot be made
        with one_writer(out, "run folder") if d.main else contextlib.nullcontext():   # rank 0 writes the folder
            return _train(settings, resume, d, new_lr)
    finally:
        d.close()


def _check_state(state, state_path: Path) -> None:
    """A training state as save_state writes it, before anything is read from it."""
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise InputError(f"{state_path}: not an rtd-edge training state")
    for name, kind in STATE_ENTRIES.items():
        if name not in state:
            raise InputError(f"{state_path}: damaged training state (no {name!r})")
        if not isinstance(state[name], kind):
            raise InputError(f"{state_path}: damaged training state ({name!r} is a {type(state[name]).__name__})")
    missing = sorted(set(_fresh_progress()) - set(state["progress"]))
    if missing:
        raise InputError(f"{state_path}: damaged training state (no {', '.join(missing)} in its progress)")


def _restore(state: dict, state_path: Path, model, optimizer, scheduler) -> None:
    """Weights, optimizer, schedule and RNG from a checked state; one line if they do not fit."""
    try:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"])
    except (KeyError, RuntimeError, TypeError, ValueError) as err:
        raise InputError(f"{state_path}: damaged training state ({first_line(err)})") from None


def _without_size(config: dict) -> dict:
    return {k: v for k, v in config.items() if k != "input_size"}


def _finite_weights(model: torch.nn.Module) -> bool:
    return all(bool(v.isfinite().all()) for v in model.state_dict().values() if v.is_floating_point())


def _not_finite(what: str, state_path: Path, step: int, epoch: int) -> RuntimeFailure:
    kept = "state.pt from before is kept" if state_path.exists() else "no state.pt was written"
    return RuntimeFailure(f"{state_path.parent}: {what} not finite at step {step} (epoch {epoch}); "
                          f"stopped without saving (is the learning rate too high?); {kept}")


def _resumed_settings(s: TrainSettings, state: dict, state_path: Path) -> TrainSettings:
    """The stored run's identity with this call's epochs, workers and stopping options."""
    stored = {**LATER_IDENTITY, **state["settings"]}
    missing = [k for k in RUN_IDENTITY if k not in stored]
    if missing:
        raise InputError(f"{state_path}: written by an older rtd-edge (no {', '.join(missing)}); start a new run")
    return TrainSettings(**{**asdict(s), **{k: stored[k] for k in RUN_IDENTITY}})


def _fresh_progress() -> dict:
    return {"best_value": None, "bad_epochs": 0, "history": [], "samples_seen": 0, "wall_s": 0.0,
            "cpu_s": 0.0, "best_epoch": None, "step_in_epoch": 0, "epoch_loss_sum": 0.0}


def _improved(select: str, value: float, best: float | None) -> bool:
    if best is None:
        return True
    return value > best if select == "val_miou" else value < best


def end_quietly_on_sigterm(worker_id: int) -> None:
    """A data-loading worker that a kill of the whole process group (systemd's stop, ``kill -- -PGID``)
    reaches ends quietly, so that the run stops through its main process (exit 143, state kept)
    instead of with the loader's error about a worker killed by a signal. (torch's own handler ends a
    worker quietly only for its parent's SIGTERM; the CLI's covers the moments before this runs.)"""
    signal.signal(signal.SIGTERM, lambda *_: os._exit(0))


def _train(s: TrainSettings, resume: bool, d: Distributed, new_lr: float | None = None) -> dict:
    data, out = Path(s.data), Path(s.out)
    if not data.is_dir():
        raise InputError(f"{data}: no such dataset folder")
    if s.batch_size % d.world:
        raise InputError(f"--batch-size {s.batch_size} does not split over {d.world} processes")
    state_path = out / "state.pt"
    if not resume and state_path.exists():
        raise InputError(f"{state_path}: a run is already there; pass --resume to continue it or choose another --out")
    state = None
    if resume:
        state = read_checkpoint(state_path)
        _check_state(state, state_path)
        s = _resumed_settings(s, state, state_path)

    device = device_for(d)
    torch.manual_seed(s.seed)
    model = build_model(s if state is None else replace(s, init=None)).to(device)   # a state has weights
    optimizer = build_optimizer(model, s)

    train_set, train_base = split_dataset(data, "train", s.max_train_samples, augment=True, seed=s.seed, size=s.size,
                                          teacher=s.teacher)
    val_set, _ = split_dataset(data, "valid", s.max_val_samples, augment=False, seed=s.seed, size=s.size)
    per_rank = s.batch_size // d.world
    sampler = ResumableSampler(DistributedSampler(train_set, d.world, d.rank, shuffle=True, seed=s.seed,
                                                  drop_last=True))
    # The loader's own generator: worker seeds are drawn from it, not from the global RNG that
    # dropout uses, so a run resumed mid-epoch draws the same dropout masks as one that was not.
    loader = DataLoader(train_set, batch_size=per_rank, sampler=sampler, num_workers=s.workers, drop_last=True,
                        generator=torch.Generator().manual_seed(s.seed), worker_init_fn=end_quietly_on_sigterm)
    val_loader = DataLoader(val_set, batch_size=s.val_batch_size, num_workers=s.workers,
                            worker_init_fn=end_quietly_on_sigterm)
    steps_per_epoch = len(sampler.base) // per_rank
    if steps_per_epoch == 0:
        raise InputError(f"{data / 'train'}: fewer training samples than one batch of {s.batch_size}")
    total_steps = s.epochs * steps_per_epoch
    factor = lambda step: lr_factor(s.schedule, step, steps_per_epoch, total_steps, s.warmup_steps)  # noqa: E731
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)

    progress, start_epoch = _fresh_progress(), 0
    if state is not None:
        # input_size aside: states written before the config carried the training size have 256 there.
        if _without_size(state["config"]) != _without_size(model.cfg.to_dict()):
            raise InputError(f"{state_path}: was trained with another variant or config")
        _restore(state, state_path, model, optimizer, scheduler)
        start_epoch, progress = state["epoch"], state["progress"]
        if new_lr is not None:
            scheduler.base_lrs = [new_lr for _ in scheduler.base_lrs]
            for group in optimizer.param_groups:
                group["initial_lr"], group["lr"] = new_lr, new_lr * factor(scheduler.last_epoch)
            progress.setdefault("lr_changes", []).append({"from_epoch": start_epoch + 1, "lr": new_lr})
            s.lr = new_lr
    net = DistributedDataParallel(model) if d.world > 1 else model
    bf16 = use_bf16(s, device)

    def refuse_non_finite_weights(epoch: int) -> None:
        # Before anything is saved: a step can blow the weights up while its own loss was finite.
        if d.any_flag(not _finite_weights(model)):
            raise _not_finite("the weights are", state_path, scheduler.last_epoch, epoch + 1)

    def checkpoint(epoch_done: int) -> None:
        if d.main:
            save_state(state_path, model, optimizer, scheduler, epoch_done, progress, s)
            if progress["step_in_epoch"]:
                tqdm.write(f"epoch {epoch_done + 1}: step {progress['step_in_epoch']}/{steps_per_epoch}, train "
                           f"{progress['epoch_loss_sum'] / progress['step_in_epoch']:.4f}, "
                           f"{progress['samples_seen']} samples seen ({progress['wall_s']:.0f} s); state.pt saved")

    summary = {"stopped": "epochs", "main": d.main}
    steps_this_call = 0
    for epoch in range(start_epoch, s.epochs):
        if progress["bad_epochs"] >= s.patience:
            summary["stopped"] = "early"
            break
        train_base.set_epoch(epoch)
        sampler.set_position(epoch, progress["step_in_epoch"] * per_rank)
        net.train()
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{s.epochs}", disable=None if d.main else True, leave=False,
                   initial=progress["step_in_epoch"], total=steps_per_epoch)
        last_saved = wall = time.time()
        cpu = time.process_time()
        for batch in bar:
            if s.stop_after_steps is not None and steps_this_call >= s.stop_after_steps:
                summary["stopped"] = "step limit"
                break
            batch = [t.to(device) for t in batch]
            x, y, soft = batch if len(batch) == 3 else (*batch, None)   # soft: the teacher's, with --teacher
            loss = float(training_step(net, optimizer, x, y, device, bf16, soft, s.distill_weight))
            # The weights are already updated from it: nothing is saved, so state.pt stays as it was.
            if d.any_flag(not math.isfinite(loss)):
                raise _not_finite("the training loss is", state_path, scheduler.last_epoch + 1, epoch + 1)
            scheduler.step()
            steps_this_call += 1
            progress["step_in_epoch"] += 1
            progress["epoch_loss_sum"] += loss
            progress["samples_seen"] += s.batch_size
            now, now_cpu = time.time(), time.process_time()
            progress["wall_s"] += now - wall
            progress["cpu_s"] += now_cpu - cpu
            wall, cpu = now, now_cpu
            bar.set_postfix(loss=f"{progress['epoch_loss_sum'] / progress['step_in_epoch']:.4f}")
            if now - last_saved >= s.checkpoint_every_s and progress["step_in_epoch"] < steps_per_epoch:
                refuse_non_finite_weights(epoch)
                checkpoint(epoch)
                last_saved = now
        refuse_non_finite_weights(epoch)
        if summary["stopped"] == "step limit":
            checkpoint(epoch)
            break
        stop = _end_epoch(s, d, epoch, model, val_loader, device, bf16, optimizer, progress, data, out)
        checkpoint(epoch + 1)
        d.barrier()
        if d.broadcast_flag(stop):
            summary["stopped"] = "early"
            break
    summary.update(progress, select=s.select)
    return summary


def _end_epoch(s, d, epoch, model, val_loader, device, bf16, optimizer, progress, data, out) -> bool:
    """Validate, keep best.pt, log; True when patience has run out (main process only)."""
    train_loss = progress["epoch_loss_sum"] / max(progress["step_in_epoch"], 1)
    progress.update(step_in_epoch=0, epoch_loss_sum=0.0)
    if not d.main:
        return False
    row = {"epoch": epoch + 1, "train_loss": train_loss, **evaluate(model, val_loader, device, bf16),
           "lr": optimizer.param_groups[0]["lr"], "samples_seen": progress["samples_seen"],
           "size": s.size, "wall_s": round(progress["wall_s"], 1), "cpu_s": round(progress["cpu_s"], 1)}
    progress["history"].append(row)
    if _improved(s.select, row[s.select], progress["best_value"]):
        progress.update(best_value=row[s.select], bad_epochs=0, best_epoch=epoch + 1)
        save_checkpoint(out / "best.pt", model, meta={
            "variant": s.variant, "recipe": s.recipe, "epoch": epoch + 1, "data": dataset_identity(data),
            "metrics": {k: row[k] for k in ("val_loss", "val_miou", "val_f1")}, "select": s.select,
            "size": s.size, "init": s.init and file_identity(Path(s.init)),
            "teacher": s.teacher and teacher_identity(Path(s.teacher)),
            "distill_weight": s.distill_weight if s.teacher else None, "samples_seen": progress["samples_seen"],
            "train_wall_s": round(progress["wall_s"], 1), "train_cpu_s": round(progress["cpu_s"], 1),
            "hardware": torch.cuda.get_device_name() if device.type == "cuda" else "cpu",
            "processes": d.world, "lr": s.lr, "bf16": bf16})
    else:
        progress["bad_epochs"] += 1
    write_text_atomic(out / "log.jsonl", "".join(json.dumps(h) + "\n" for h in progress["history"]))
    plot_curves(progress["history"], out / "curves.png")
    tqdm.write(f"epoch {epoch + 1}: train {row['train_loss']:.4f}  valid {row['val_loss']:.4f}  "
               f"mIoU {row['val_miou']:.1f}  F1 {row['val_f1']:.1f}  ({row['wall_s']:.0f} s)")
    return progress["bad_epochs"] >= s.patience
