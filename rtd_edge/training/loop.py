"""The training loop: the network and its optimizer, one step, validation, and train() reading
from set-up through the epochs to the summary it returns."""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Collection
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from rtd_edge.network.checkpoint import load_model, save_checkpoint
from rtd_edge.model.config import RTDConfig
from rtd_edge.errors import InputError, first_line
from rtd_edge.evaluation.report import bar_disabled
from rtd_edge.files.outputs import make_output_folder, one_writer
from rtd_edge.training.losses import rtd_loss
from rtd_edge.evaluation.metrics import Metrics
from rtd_edge.network import Network, build_network, start_at_prior
from rtd_edge.training.recipes import CHANGED_PRIOR, lr_factor
from rtd_edge.training.batches import Batches, make_batches
from rtd_edge.training.hardware import Distributed, autocast, device_for, use_bf16
from rtd_edge.training.reporting import dataset_identity, file_identity, report_epoch
from rtd_edge.training.run_state import (finite_weights, fresh_progress, not_finite, read_state, restore_state,
                                         resumed_settings, save_state)
from rtd_edge.training.settings import TrainSettings


def build_model(s: TrainSettings) -> Network:
    """The network a run trains: the variant at the run's size, with the recipe's dropout, from
    ``s.init`` if given, else from its init (the classifier at the class prior with ``--head-init prior``).
    The size goes into the config, so the checkpoint exports and runs at it."""
    try:
        cfg = RTDConfig.for_variant(s.variant, drop_rate=s.drop_rate, input_size=(s.size, s.size))
    except ValueError as err:
        raise InputError(f"--size {s.size}: {first_line(err)}") from None
    model = build_network(cfg)
    if s.init is None and s.head_init == "prior":
        start_at_prior(model, CHANGED_PRIOR)
    if s.init is not None:
        start = load_model(s.init)
        ours, theirs = model.cfg.to_dict(), start.cfg.to_dict()
        # the head's scale moves the head, not its weights: the same state dict starts either
        same_weights = ("drop_rate", "input_size", "head_stride")
        differ = sorted(k for k in ours if k not in same_weights and ours[k] != theirs.get(k))
        if differ and set(differ) <= {"detail_dim", "detail_depth"} and theirs["detail_dim"] == 0:
            # The same network without the detail path: its weights, and the path from its init
            # (whose zero last conv leaves the outputs nearly as they were).
            missing, unexpected = model.load_state_dict(start.state_dict(), strict=False)
            assert not unexpected and all(".detail." in k or k.startswith("decoder.refine.") for k in missing)
        elif differ == ["serial_depths"] and all(a >= b for a, b in zip(ours["serial_depths"], theirs["serial_depths"])):
            grow_encoder_depth(model, start)
        elif differ:
            raise InputError(f"{s.init}: another network ({', '.join(differ)} differ from --variant {s.variant})")
        else:
            model.load_state_dict(start.state_dict())
    return model


def grow_encoder_depth(model: Network, start: Network) -> None:
    """``start``'s weights in a network with more blocks per encoder stage. Each added block's attention
    and MLP end in zero projections, so it adds only the stage's shared cpe step (whose weights it already
    has): the grown network starts near where ``start`` ends, and training gives the new blocks their use."""
    missing, unexpected = model.load_state_dict(start.state_dict(), strict=False)
    depths = start.cfg.serial_depths

    def added(key: str) -> bool:   # encoder_LANE.stages.S.blocks.B.*, B past the start's depth
        parts = key.split(".")
        return parts[0].startswith("encoder_") and parts[1:4:2] == ["stages", "blocks"] \
            and int(parts[4]) >= depths[int(parts[2])]
    assert not unexpected and all(added(k) for k in missing), (unexpected, missing)
    with torch.no_grad():
        for lane in (model.encoder_goal, model.encoder_current):
            for stage, depth in zip(lane.stages, depths):
                for block in stage.blocks[depth:]:
                    for layer in (block.attn.proj, block.mlp.fc2):
                        layer.weight.zero_()
                        layer.bias.zero_()


def build_optimizer(model: torch.nn.Module, s: TrainSettings) -> torch.optim.Optimizer:
    # fused: one kernel for all parameters instead of ~10 small ops each, whose per-op overhead
    # dominates the optimizer step on a CPU (benchmarks/train_speed.md).
    return torch.optim.Adam(model.parameters(), lr=s.lr, betas=s.betas, fused=True)


def build_scheduler(optimizer: torch.optim.Optimizer, s: TrainSettings,
                    steps_per_epoch: int) -> torch.optim.lr_scheduler.LambdaLR:
    total_steps = s.epochs * steps_per_epoch
    # A plain function, not a callable object: LambdaLR's state_dict (in state.pt) then holds no
    # state of its own for it.
    factor = lambda step: lr_factor(s.schedule, step, steps_per_epoch, total_steps, s.warmup_steps)  # noqa: E731
    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def training_step(net, optimizer, x: torch.Tensor, y: torch.Tensor, device: torch.device, bf16: bool,
                  dice: str = "batch") -> torch.Tensor:
    """One optimizer step on a batch (``dice``: the Dice term's scope); returns the (detached) loss."""
    with autocast(device, bf16):
        logits = net(x)
    loss = rtd_loss(logits, y, dice)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss.detach()


def validate(model, loader, device, bf16: bool, dice: str = "batch") -> dict:
    """Validation loss (the run's loss: ``dice`` its Dice term's scope), mIoU and F1 over ``loader``."""
    model.eval()
    metrics, loss_sum, n = Metrics(), 0.0, 0
    with torch.no_grad(), autocast(device, bf16):
        for x, y in loader:
            x, y = x.to(device), y.to(device)
            logits = model(x)
            loss_sum += float(rtd_loss(logits, y, dice)) * len(x)
            n += len(x)
            metrics.update(logits.argmax(1).cpu().numpy(), y.cpu().numpy())
    result = metrics.result()
    return {"val_loss": loss_sum / n, "val_miou": result["miou"], "val_f1": result["f1"]}


@dataclass
class Run:
    """What stays fixed while one call trains: its settings, processes and device, the run folder,
    the network with its optimizer and schedule, and the batches."""

    s: TrainSettings
    d: Distributed
    device: torch.device
    bf16: bool
    data: Path
    out: Path
    model: Network
    net: torch.nn.Module    # the model, or its DistributedDataParallel wrapper, which training steps go through
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    batches: Batches

    @property
    def state_path(self) -> Path:
        return self.out / "state.pt"


def train(settings: TrainSettings, resume: bool = False, new_lr: float | None = None,
          given: Collection[str] = ()) -> dict:
    """Train, or with ``resume`` continue the run in ``settings.out``; ``new_lr`` then replaces the
    run's base learning rate from the next epoch on (the decay schedule continues), and any setting
    named in ``given`` (those the caller chose, not defaults) must be the run's own."""
    d = Distributed()
    out = Path(settings.out).absolute()
    made = [folder for folder in (out, *out.parents) if not folder.exists()]
    try:
        out = make_output_folder(settings.out)   # on every process: all of them fail alike where it cannot be made
        with one_writer(out, "run folder") if d.main else contextlib.nullcontext():   # rank 0 writes the folder
            return _train(settings, resume, d, new_lr, given)
    except BaseException:
        if d.main:
            _remove_empty(made)   # a run refused (or stopped) before writing leaves no empty run folder behind
        raise
    finally:
        d.close()


def _remove_empty(folders: list[Path]) -> None:
    """The folders this call made, innermost first, as far as they are still empty."""
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:   # something was written into it (or it is gone): keep it and those above
            return


def _train(s: TrainSettings, resume: bool, d: Distributed, new_lr: float | None, given: Collection[str]) -> dict:
    data, out = Path(s.data), Path(s.out)
    state_path = out / "state.pt"
    _check_call(s, d, data, state_path, resume)
    state = None
    if resume:
        state = read_state(state_path)
        s = resumed_settings(s, state, state_path, given)

    device = device_for(d)
    torch.manual_seed(s.seed)
    model = build_model(s if state is None else replace(s, init=None)).to(device)   # a state has weights
    optimizer = build_optimizer(model, s)
    batches = make_batches(s, d, data)
    scheduler = build_scheduler(optimizer, s, batches.steps_per_epoch)

    progress, start_epoch = fresh_progress(), 0
    if state is not None:
        start_epoch, progress = restore_state(state, state_path, model, optimizer, scheduler)
        if new_lr is not None:
            _change_base_lr(optimizer, scheduler, new_lr)
            progress.setdefault("lr_changes", []).append({"from_epoch": start_epoch + 1, "lr": new_lr})
            s.lr = new_lr
    # After the restore: DistributedDataParallel spreads rank 0's weights to the others.
    net = DistributedDataParallel(model) if d.world > 1 else model
    run = Run(s, d, device, use_bf16(s, device), data, out, model, net, optimizer, scheduler, batches)
    return _train_epochs(run, progress, start_epoch)


def _check_call(s: TrainSettings, d: Distributed, data: Path, state_path: Path, resume: bool) -> None:
    """Refuse, before anything is built, what this call cannot train."""
    for folder in (data, *map(Path, s.more_data)):
        if not folder.is_dir():
            raise InputError(f"{folder}: no such dataset folder")
    if s.batch_size % d.world:
        raise InputError(f"--batch-size {s.batch_size} does not split over {d.world} processes")
    if not resume and state_path.exists():
        raise InputError(f"{state_path}: a run is already there; pass --resume to continue it or choose another --out")


def _change_base_lr(optimizer, scheduler, new_lr: float) -> None:
    """``new_lr`` as the base rate from the schedule's current step on, the schedule's factor kept."""
    scheduler.base_lrs = [new_lr for _ in scheduler.base_lrs]
    for group, factor in zip(optimizer.param_groups, scheduler.lr_lambdas):
        group["initial_lr"], group["lr"] = new_lr, new_lr * factor(scheduler.last_epoch)


def _train_epochs(run: Run, progress: dict, start_epoch: int) -> dict:
    """From ``start_epoch`` (and ``progress["step_in_epoch"]`` steps into it) until the epochs, the
    patience or this call's step limit run out; returns the summary train() returns."""
    s, d = run.s, run.d
    summary = {"stopped": "epochs", "main": d.main}
    steps_this_call = 0
    for epoch in range(start_epoch, s.epochs):
        if progress["bad_epochs"] >= s.patience:
            summary["stopped"] = "early"
            break
        steps_this_call, at_step_limit = _train_epoch(run, epoch, progress, steps_this_call)
        _refuse_non_finite_weights(run, epoch)
        if at_step_limit:
            summary["stopped"] = "step limit"
            _save(run, epoch, progress)
            break
        stop = _end_epoch(run, epoch, progress)
        _save(run, epoch + 1, progress)
        d.barrier()
        if d.broadcast_flag(stop):
            summary["stopped"] = "early"
            break
    summary.update(progress, select=s.select)
    return summary


def _train_epoch(run: Run, epoch: int, progress: dict, steps_this_call: int) -> tuple[int, bool]:
    """The rest of epoch ``epoch``, with state.pt saved every ``checkpoint_every_s`` inside it; returns
    the steps this call has taken, and whether its step limit stopped the epoch before its end."""
    s, batches = run.s, run.batches
    batches.start_epoch(epoch, progress["step_in_epoch"])
    run.net.train()
    bar = tqdm(batches.loader, desc=f"epoch {epoch + 1}/{s.epochs}", disable=bar_disabled(run.d.main),
               leave=False, initial=progress["step_in_epoch"], total=batches.steps_per_epoch)
    last_saved = wall = time.time()
    cpu = time.process_time()
    for batch in bar:
        if s.stop_after_steps is not None and steps_this_call >= s.stop_after_steps:
            return steps_this_call, True
        loss = _step(run, batch, epoch)
        steps_this_call += 1
        progress["step_in_epoch"] += 1
        progress["epoch_loss_sum"] += loss
        progress["samples_seen"] += s.batch_size
        now, now_cpu = time.time(), time.process_time()
        progress["wall_s"] += now - wall
        progress["cpu_s"] += now_cpu - cpu
        wall, cpu = now, now_cpu
        bar.set_postfix(loss=f"{_epoch_loss(progress):.4f}")
        if now - last_saved >= s.checkpoint_every_s and progress["step_in_epoch"] < batches.steps_per_epoch:
            _refuse_non_finite_weights(run, epoch)
            _save(run, epoch, progress)
            last_saved = now
    return steps_this_call, False


def _step(run: Run, batch: list[torch.Tensor], epoch: int) -> float:
    """One training step on ``batch`` and the schedule's step after it; returns the loss, refused
    on every process where it is not finite on any."""
    x, y = (t.to(run.device) for t in batch)
    loss = float(training_step(run.net, run.optimizer, x, y, run.device, run.bf16, run.s.dice))
    # The weights are already updated from it: nothing is saved, so state.pt stays as it was.
    if run.d.any_flag(not math.isfinite(loss)):
        raise not_finite("the training loss is", run.state_path, run.scheduler.last_epoch + 1, epoch + 1)
    run.scheduler.step()
    return loss


def _epoch_loss(progress: dict) -> float:
    """The mean training loss over the steps of the epoch so far."""
    return progress["epoch_loss_sum"] / progress["step_in_epoch"]


def _refuse_non_finite_weights(run: Run, epoch: int) -> None:
    # Before anything is saved: a step can blow the weights up while its own loss was finite.
    if run.d.any_flag(not finite_weights(run.model)):
        raise not_finite("the weights are", run.state_path, run.scheduler.last_epoch, epoch + 1)


def _save(run: Run, epochs_done: int, progress: dict) -> None:
    """state.pt (by the main process), and a line where it was saved inside an epoch."""
    if not run.d.main:
        return
    save_state(run.state_path, run.model, run.optimizer, run.scheduler, epochs_done, progress, run.s)
    if progress["step_in_epoch"]:
        tqdm.write(f"epoch {epochs_done + 1}: step {progress['step_in_epoch']}/{run.batches.steps_per_epoch}, "
                   f"train {_epoch_loss(progress):.4f}, "
                   f"{progress['samples_seen']} samples seen ({progress['wall_s']:.0f} s); state.pt saved")


def _end_epoch(run: Run, epoch: int, progress: dict) -> bool:
    """Validate, keep best.pt, log; True when patience has run out (main process only)."""
    s = run.s
    train_loss = progress["epoch_loss_sum"] / max(progress["step_in_epoch"], 1)
    progress.update(step_in_epoch=0, epoch_loss_sum=0.0)
    if not run.d.main:
        return False
    row = {"epoch": epoch + 1, "train_loss": train_loss,
           **validate(run.model, run.batches.val_loader, run.device, run.bf16, run.s.dice),
           "lr": run.optimizer.param_groups[0]["lr"], "samples_seen": progress["samples_seen"],
           "size": s.size, "wall_s": round(progress["wall_s"], 1), "cpu_s": round(progress["cpu_s"], 1)}
    progress["history"].append(row)
    if _improved(s.select, row[s.select], progress["best_value"]):
        progress.update(best_value=row[s.select], bad_epochs=0, best_epoch=epoch + 1)
        save_checkpoint(run.out / "best.pt", run.model, meta=_best_meta(run, epoch, row, progress))
    else:
        progress["bad_epochs"] += 1
    report_epoch(run.out, progress["history"])
    return progress["bad_epochs"] >= s.patience


def _improved(select: str, value: float, best: float | None) -> bool:
    if best is None:
        return True
    return value > best if select == "val_miou" else value < best


def _best_meta(run: Run, epoch: int, row: dict, progress: dict) -> dict:
    """best.pt's record of the run that wrote it, for rtd-edge eval and the model cards."""
    s = run.s
    return {
        "variant": s.variant, "recipe": s.recipe, "epoch": epoch + 1, "data": dataset_identity(run.data),
        **({"more_data": [dataset_identity(Path(p)) for p in s.more_data]} if s.more_data else {}),
        "augment": s.augment, "align": s.align,
        "metrics": {k: row[k] for k in ("val_loss", "val_miou", "val_f1")}, "select": s.select,
        "dice": s.dice, "init": s.init and file_identity(Path(s.init)), "samples_seen": progress["samples_seen"],
        "train_wall_s": round(progress["wall_s"], 1), "train_cpu_s": round(progress["cpu_s"], 1),
        "hardware": torch.cuda.get_device_name() if run.device.type == "cuda" else "cpu",
        "processes": run.d.world, "lr": s.lr, "bf16": run.bf16}
