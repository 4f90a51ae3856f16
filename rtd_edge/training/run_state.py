"""state.pt: everything ``--resume`` needs to continue a run to the step. Runs in progress are
resumed by later code, so what save_state writes stays as it is; a change means a new STATE_FORMAT.

``progress`` is the run's record beside the weights: the best value so far and the epochs since,
the history (log.jsonl's rows), samples seen, time spent, and how far into its epoch the run is."""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import asdict
from pathlib import Path

import torch

from rtd_edge.network.checkpoint import read_checkpoint, save_torch_file
from rtd_edge.model.config import RTDConfig
from rtd_edge.errors import InputError, RuntimeFailure, first_line
from rtd_edge.training.settings import LATER_IDENTITY, RUN_IDENTITY, TrainSettings

STATE_FORMAT = "rtd-edge-train-state/1"
# What save_state writes, and the types --resume relies on.
STATE_ENTRIES = {"settings": dict, "config": dict, "model": dict, "optimizer": dict, "scheduler": dict,
                 "epoch": int, "torch_rng": torch.Tensor, "progress": dict}


def fresh_progress() -> dict:
    return {"best_value": None, "bad_epochs": 0, "history": [], "samples_seen": 0, "wall_s": 0.0,
            "cpu_s": 0.0, "best_epoch": None, "step_in_epoch": 0, "epoch_loss_sum": 0.0}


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


def read_state(state_path: Path) -> dict:
    """The training state in ``state_path``, checked before anything is read from it."""
    state = read_checkpoint(state_path)
    check_state(state, state_path)
    return state


def check_state(state, state_path: Path) -> None:
    """A training state as save_state writes it, before anything is read from it."""
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise InputError(f"{state_path}: not an rtd-edge training state")
    for name, kind in STATE_ENTRIES.items():
        if name not in state:
            raise InputError(f"{state_path}: damaged training state (no {name!r})")
        if not isinstance(state[name], kind):
            raise InputError(f"{state_path}: damaged training state ({name!r} is a {type(state[name]).__name__})")
    missing = sorted(set(fresh_progress()) - set(state["progress"]))
    if missing:
        raise InputError(f"{state_path}: damaged training state (no {', '.join(missing)} in its progress)")


def resumed_settings(s: TrainSettings, state: dict, state_path: Path, given: Collection[str] = ()) -> TrainSettings:
    """The stored run's identity with this call's epochs, workers and stopping options. ``given``: the
    settings this call was given explicitly (not left to their defaults); any of them that contradicts
    the run is refused, naming it, rather than silently replaced by the stored value."""
    stored = {**LATER_IDENTITY, **state["settings"]}
    # An earlier rtd-edge's states hold "teacher" (None unless the run distilled, which was removed: issue 46).
    if stored.get("teacher") is not None:
        raise InputError(f"{state_path}: a run distilled from {stored['teacher']} (train --teacher, since removed); "
                         "this rtd-edge cannot continue it, start a new run")
    missing = [k for k in RUN_IDENTITY if k not in stored]
    if missing:
        raise InputError(f"{state_path}: written by an older rtd-edge (no {', '.join(missing)}); start a new run")
    _refuse_contradictions(s, stored, state_path, given)
    return TrainSettings(**{**asdict(s), **{k: stored[k] for k in RUN_IDENTITY}})


def _refuse_contradictions(s: TrainSettings, stored: dict, state_path: Path, given: Collection[str]) -> None:
    run = {**stored, "data": (stored["data"], *stored.get("more_data", ()))}   # --data, repeated: the training set
    call = {**asdict(s), "data": (s.data, *s.more_data)}
    # --lr on resume is the new base rate from the next step on, not a contradiction.
    checked = [k for k in ("data", *RUN_IDENTITY) if k in given and k != "lr"]
    wrong = [k for k in checked if _comparable(k, call[k]) != _comparable(k, run[k])]
    if wrong:
        asked, was = (", ".join(_as_option(k, values[k]) for k in wrong) for values in (call, run))
        verb = "contradicts" if len(wrong) == 1 else "contradict"
        raise InputError(f"{state_path}: {asked} {verb} the run ({was}); leave them out to resume the run as it "
                         "was, or choose another --out for a new one")


def _comparable(name: str, value):
    """Files by the paths they resolve to ("data/sim/" is "./data/sim"); a stored list as a tuple."""
    if name == "data":
        return [Path(folder).resolve() for folder in value]
    if name == "init" and value is not None:
        return Path(value).resolve()
    return tuple(value) if isinstance(value, list) else value


def _as_option(name: str, value) -> str:
    """A setting as the command line gives it: --size 64, --no-bf16, --data a --data b, no --init."""
    flag = "--" + {"drop_rate": "dropout"}.get(name, name).replace("_", "-")
    if name == "data":
        return " ".join(f"--data {folder}" for folder in value)
    if value is None:
        return f"no {flag}"
    if isinstance(value, bool):
        return flag if value else f"--no-{flag[2:]}"
    return f"{flag} {value}"


def restore_state(state: dict, state_path: Path, model, optimizer, scheduler) -> tuple[int, dict]:
    """Weights, optimizer, schedule and RNG from a checked state, into the network it was trained
    as; returns the epochs completed and the progress record. One line if they do not fit."""
    if _as_read(state["config"]) != model.cfg.to_dict():
        raise InputError(f"{state_path}: was trained with another variant or config")
    try:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"])
    except (KeyError, RuntimeError, TypeError, ValueError) as err:
        raise InputError(f"{state_path}: damaged training state ({first_line(err)})") from None
    return state["epoch"], state["progress"]


def _as_read(config: dict) -> dict:
    """The stored config as the config reads it (a field it lacks at its default)."""
    try:
        return RTDConfig.from_dict(config).to_dict()
    except (ValueError, TypeError):   # unknown fields or values: compared as stored, so they differ
        return config


def finite_weights(model: torch.nn.Module) -> bool:
    return all(bool(v.isfinite().all()) for v in model.state_dict().values() if v.is_floating_point())


def not_finite(what: str, state_path: Path, step: int, epoch: int) -> RuntimeFailure:
    """The failure of a run stopped before ``state_path`` took in weights or a loss that are not finite."""
    kept = "state.pt from before is kept" if state_path.exists() else "no state.pt was written"
    return RuntimeFailure(f"{state_path.parent}: {what} not finite at step {step} (epoch {epoch}); "
                          f"stopped without saving (is the learning rate too high?); {kept}")
