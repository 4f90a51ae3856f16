"""A run's batches: the training split in the DistributedSampler's order (or, with ``--epoch-samples``,
in slices of a run-long order), resumable from inside an epoch, and the validation split."""

from __future__ import annotations

import os
import signal
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.utils.data import ConcatDataset, DataLoader, Sampler, Subset
from torch.utils.data.distributed import DistributedSampler

from rtd_edge.data.torch_dataset import RTDDataset
from rtd_edge.errors import InputError
from rtd_edge.training.hardware import Distributed
from rtd_edge.training.reporting import dataset_identity
from rtd_edge.training.settings import TrainSettings


class JoinedSplits(ConcatDataset):
    """One split of several datasets (``--data A --data B``: a mix of simulator profiles), one after
    the other; the augmentations of each follow the epoch."""

    def set_epoch(self, epoch: int) -> None:
        for part in self.datasets:
            part.set_epoch(epoch)


def split_dataset(data: Path | list[Path], split: str, limit: int | None, augment: bool, seed: int, size: int,
                  nuisance: bool = False, align: bool = False):
    """The split as a Dataset (its first ``limit`` samples), and the whole split's. A list of datasets
    joins their splits."""
    parts = []
    for folder_of_data in data if isinstance(data, list) else [data]:
        folder = folder_of_data / split
        if not folder.is_dir():
            raise InputError(f"{folder}: no '{split}' split in the dataset folder")
        # Registration and the robot augmentation's warp move a label with the current photo, which is right
        # where the label is drawn in the current's frame (the robot profile); the paper profile's joins two
        # frames, and stays as it is.
        in_current_frame = dataset_identity(folder_of_data).get("profile") == "robot"
        part = RTDDataset(folder, augment=augment, seed=seed, size=size, nuisance=nuisance,
                          align=align and in_current_frame, label_in_current_frame=in_current_frame)
        parts.append(part)
    dataset = parts[0] if len(parts) == 1 else JoinedSplits(parts)
    if limit is not None and limit < len(dataset):
        return Subset(dataset, range(limit)), dataset
    return dataset, dataset


class ResumableSampler(Sampler):
    """The DistributedSampler's order for an epoch, from its ``skip``-th index on (mid-epoch resume)."""

    def __init__(self, base: DistributedSampler):
        self.base = base
        self.skip = 0

    def set_position(self, epoch: int, skip: int) -> None:
        self.base.set_epoch(epoch)
        self.skip = skip

    @property
    def per_epoch(self) -> int:
        """This process's samples in a whole epoch."""
        return len(self.base)

    def __iter__(self):
        return iter(list(self.base)[self.skip:])

    def __len__(self) -> int:
        return self.per_epoch - self.skip


class EpochSlices(Sampler):
    """Epochs of ``samples`` samples that walk the split pass after pass: the run's order is a
    permutation of the split (seeded by seed + 0), then another (seed + 1), and so on, and epoch e
    takes its e-th slice of ``samples``; this process takes every ``world``-th of them. A split
    larger than an epoch is then seen once before any sample twice, with a validation after each
    slice. Resumable from inside an epoch as ResumableSampler is."""

    def __init__(self, split_size: int, samples: int, world: int, rank: int, seed: int):
        self.split_size, self.samples, self.world, self.rank, self.seed = split_size, samples, world, rank, seed
        self.epoch = self.skip = 0

    def set_position(self, epoch: int, skip: int) -> None:
        self.epoch, self.skip = epoch, skip

    @property
    def per_epoch(self) -> int:
        return self.samples // self.world

    def epoch_order(self, epoch: int) -> list[int]:
        """The indices of epoch ``epoch``'s slice, all processes' together."""
        order, at = [], epoch * self.samples
        while len(order) < self.samples:
            lap, offset = divmod(at, self.split_size)
            permutation = torch.randperm(self.split_size, generator=torch.Generator().manual_seed(self.seed + lap))
            taken = permutation[offset:offset + self.samples - len(order)].tolist()
            order += taken
            at += len(taken)
        return order

    def __iter__(self):
        return iter(self.epoch_order(self.epoch)[self.rank::self.world][self.skip:])

    def __len__(self) -> int:
        return self.per_epoch - self.skip


def end_quietly_on_sigterm(worker_id: int) -> None:
    """A data-loading worker that a kill of the whole process group (systemd's stop, ``kill -- -PGID``)
    reaches ends quietly, so that the run stops through its main process (exit 143, state kept)
    instead of with the loader's error about a worker killed by a signal. (torch's own handler ends a
    worker quietly only for its parent's SIGTERM; the CLI's covers the moments before this runs.)"""
    signal.signal(signal.SIGTERM, lambda *_: os._exit(0))


@dataclass
class Batches:
    train_split: RTDDataset | JoinedSplits   # the whole training split, whose augmentation follows the epoch
    sampler: ResumableSampler | EpochSlices
    loader: DataLoader          # this process's share of each global batch
    val_loader: DataLoader
    per_rank: int               # samples in this process's share
    steps_per_epoch: int

    def start_epoch(self, epoch: int, step_in_epoch: int) -> None:
        """The loader's next pass: epoch ``epoch``'s order and augmentation, from step ``step_in_epoch`` on."""
        self.train_split.set_epoch(epoch)
        self.sampler.set_position(epoch, step_in_epoch * self.per_rank)


def make_batches(s: TrainSettings, d: Distributed, data: Path) -> Batches:
    datasets = [data, *map(Path, s.more_data)]
    train_set, train_split = split_dataset(datasets, "train", s.max_train_samples, augment=True, seed=s.seed,
                                           size=s.size, nuisance=s.augment == "robot",
                                           align=s.align)
    # --max-val-samples caps each dataset's valid split: a mix is validated on every profile in it.
    val_parts = [split_dataset(folder, "valid", s.max_val_samples, augment=False, seed=s.seed, size=s.size,
                               align=s.align)[0]
                 for folder in datasets]
    val_set = val_parts[0] if len(val_parts) == 1 else ConcatDataset(val_parts)
    per_rank = s.batch_size // d.world
    if s.epoch_samples is None:
        sampler = ResumableSampler(DistributedSampler(train_set, d.world, d.rank, shuffle=True, seed=s.seed,
                                                      drop_last=True))
    elif s.epoch_samples < s.batch_size:
        raise InputError(f"--epoch-samples {s.epoch_samples} is less than one batch of {s.batch_size}")
    else:   # whole batches only: the next epoch's slice starts where this one's last batch ended
        sampler = EpochSlices(len(train_set), s.epoch_samples // s.batch_size * s.batch_size, d.world, d.rank,
                              s.seed)
    # The loader's own generator: worker seeds are drawn from it, not from the global RNG that
    # dropout uses, so a run resumed mid-epoch draws the same dropout masks as one that was not.
    loader = DataLoader(train_set, batch_size=per_rank, sampler=sampler, num_workers=s.workers, drop_last=True,
                        generator=torch.Generator().manual_seed(s.seed), worker_init_fn=end_quietly_on_sigterm)
    val_loader = DataLoader(val_set, batch_size=s.val_batch_size, num_workers=s.workers,
                            worker_init_fn=end_quietly_on_sigterm)
    steps_per_epoch = sampler.per_epoch // per_rank
    if steps_per_epoch == 0:
        raise InputError(f"{data / 'train'}: fewer training samples than one batch of {s.batch_size}")
    return Batches(train_split, sampler, loader, val_loader, per_rank, steps_per_epoch)
