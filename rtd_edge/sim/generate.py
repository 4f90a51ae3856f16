"""Orchestration: which samples are missing, a pool of pybullet workers, dataset.json, preview."""

from __future__ import annotations

import json
import multiprocessing
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from rtd_edge.model.contract import INPUT_SIZE
from rtd_edge.errors import InputError, first_line
from rtd_edge.files.outputs import (
    check_output_folder, make_output_folder, one_writer, save_image, temp_file_pattern, write_text_atomic,
)
from rtd_edge.sim.version import GENERATOR_VERSION, IDENTICAL_SHARE, NO_CHANGE_SHARE, PROFILES
from rtd_edge.sim.seeding import SPLITS
from rtd_edge.sim.stats import split_statistics
from rtd_edge.sim.writer import IMAGE_FOLDERS, is_finished, make_folders, meta_path

PREVIEW_ROWS_PER_SPLIT = 4

# Per worker process: (builder, output folder, seed, profile, no-change share), set by _init_worker.
_worker = None


def _init_worker(cache: str, out: str, seed: int, profile: str, share: float) -> None:
    global _worker
    import pybullet as p

    from rtd_edge.sim.assets import AssetCache
    from rtd_edge.sim.bodies import Builder
    from rtd_edge.sim.textures import with_variety

    restyle = with_variety if profile == "robot" else None   # the robot profile's texture families
    _worker = (Builder(p.connect(p.DIRECT), AssetCache(Path(cache)), restyle), Path(out), seed, profile, share)


def _init_pool_worker(cache: str, out: str, seed: int, profile: str, share: float) -> None:
    """A pool worker that dies with its parent: killed, the parent leaves no worker writing on into the
    folder beside the writer started after it (Linux: PR_SET_PDEATHSIG; elsewhere workers end at their
    next task, when the parent's pipe is gone)."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        if os.getppid() != multiprocessing.parent_process().pid:   # it died before prctl: no signal will come
            os._exit(1)
    _init_worker(cache, out, seed, profile, share)


def _make_one(task: tuple[str, int]) -> str:
    from rtd_edge.sim.sample import make_sample, sample_name
    from rtd_edge.sim.writer import write_sample

    split, index = task
    builder, out, seed, profile, share = _worker
    write_sample(out / split, sample_name(index), make_sample(builder, seed, split, index, profile, share))
    return split


def _check(out: Path, counts: dict[str, int], workers: int, seed: int, profile: str, share: float | None) -> None:
    unknown = set(counts) - set(SPLITS)
    if unknown:
        raise InputError(f"{out}: unknown split(s) {sorted(unknown)}; expected {list(SPLITS)}")
    for split, n in counts.items():
        if not isinstance(n, int) or n < 0:
            raise InputError(f"{out}: --{split} must be a count >= 0, got {n!r}")
    if profile not in PROFILES:
        raise InputError(f"{out}: --profile must be one of {', '.join(PROFILES)}, got {profile!r}")
    if share is not None and profile != "robot":
        raise InputError(f"{out}: --no-change-share is the robot profile's; the {profile} profile moves a target "
                         "in every pair")
    if share is not None and not (isinstance(share, float | int) and not isinstance(share, bool)
                                  and IDENTICAL_SHARE <= share <= 1):
        raise InputError(f"{out}: --no-change-share must be a number from {IDENTICAL_SHARE} (the identical pairs "
                         f"alone) to 1, got {share!r}")
    if workers < 1:
        raise InputError(f"{out}: --workers must be >= 1, got {workers}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:   # numpy's SeedSequence takes no other
        raise InputError(f"{out}: --seed must be an integer >= 0, got {seed!r}")
    check_output_folder(out)
    if out.is_dir() and any(out.iterdir()) and not _is_our_dataset(out):
        raise InputError(f"{out}: holds files of something other than an rtd-edge dataset (no dataset.json "
                         "of ours); choose a new or empty folder")


def _is_our_dataset(out: Path) -> bool:
    """A dataset this command wrote: by its dataset.json, or, without one (interrupted), by holding nothing
    but split folders of sample folders, a preview and our temporary files."""
    record = out / "dataset.json"
    if record.exists():
        # A record of ours is a few kilobytes; a FIFO or a huge file is not one (and is not read).
        if not record.is_file() or record.stat().st_size > 2**20:
            return False
        try:
            content = json.loads(record.read_text())
        except (OSError, ValueError, RecursionError):
            return False
        return isinstance(content, dict) and "generator_version" in content
    sample_folders = {*IMAGE_FOLDERS, "meta"}
    preview = out / "preview.png"
    temps = (temp_file_pattern(record), temp_file_pattern(preview))   # killed while writing them
    return all(p == preview or any(t.fullmatch(p.name) for t in temps) or
               (p.name in SPLITS and p.is_dir() and {q.name for q in p.iterdir()} <= sample_folders)
               for p in out.iterdir())


def _identity(seed: int, profile: str, share: float) -> dict:
    """What makes a sample's bytes besides its split and index: a resumed run must share it."""
    return {"generator_version": GENERATOR_VERSION, "profile": profile, "seed": seed,
            "image_size": list(INPUT_SIZE), **({"no_change_share": share} if profile == "robot" else {})}


def _read_json(path: Path) -> dict:
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError) as err:
        raise InputError(f"{path}: unreadable ({first_line(err)}); remove the folder or choose another") from None
    if not isinstance(record, dict):
        raise InputError(f"{path}: not a JSON object; remove the folder or choose another")
    return record


def _differences(record: dict, wanted: dict) -> list[str]:
    # a robot-profile record from before --no-change-share has the default share
    implied = {"no_change_share": NO_CHANGE_SHARE} if record.get("profile") == "robot" else {}
    there = {**implied, **record}
    return [f"{key} {there[key]!r} there, {value!r} now" for key, value in wanted.items()
            if key in there and there[key] != value]


def _check_resume(out: Path, counts: dict[str, int], seed: int, profile: str, share: float) -> None:
    """Refuse to complete a folder made with another seed, profile, generator version or image size,
    or holding samples beyond the counts asked for: the result would mix two datasets."""
    from rtd_edge.sim.sample import sample_name

    wanted = _identity(seed, profile, share)
    records = [out / "dataset.json"] if (out / "dataset.json").is_file() else []
    for split, n in counts.items():
        metas = sorted((out / split / "meta").glob("*.json"))
        asked = {sample_name(i) for i in range(n)}
        beyond = [p for p in metas if p.stem not in asked]
        if beyond:
            raise InputError(f"{out / split}: {len(beyond)} sample(s) beyond the {n} asked for (from "
                             f"{beyond[0].stem}): another --{split} made this folder; choose another folder "
                             f"or that count")
        records += metas
    for path in records:
        differ = _differences(_read_json(path), wanted)
        if differ:
            raise InputError(f"{path}: made by another run ({'; '.join(differ)}); choose another folder "
                             f"or resume with what made it")


def _run_tasks(tasks: list[tuple[str, int]], out: Path, seed: int, workers: int, profile: str, share: float) -> None:
    global _worker
    from tqdm import tqdm

    with tempfile.TemporaryDirectory(prefix="rtd-sim-assets-") as cache, \
            tqdm(total=len(tasks), unit="sample", desc="make-dataset", disable=None) as bar:  # a terminal only
        if workers == 1 or len(tasks) < 2:
            _init_worker(cache, str(out), seed, profile, share)
            try:
                for task in tasks:
                    _make_one(task)
                    bar.update()
            finally:
                import pybullet as p

                p.disconnect(_worker[0].client)
                _worker = None
            return
        # spawn, not fork: workers start clean whatever threads the parent runs (tqdm has one).
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(workers, initializer=_init_pool_worker, initargs=(cache, str(out), seed, profile, share)) as pool:
            for _ in pool.imap_unordered(_make_one, tasks, chunksize=4):
                bar.update()


def _metas(out: Path, split: str, count: int) -> list[dict]:
    from rtd_edge.sim.sample import sample_name

    return [json.loads(meta_path(out / split, sample_name(i)).read_text()) for i in range(count)]


def _preview(out: Path, counts: dict[str, int]) -> Path:
    """A contact sheet: one row per sample, goal | current | mask, a few samples per split."""
    from rtd_edge.sim.sample import sample_name

    rows = []
    for split in SPLITS:
        for i in range(min(counts.get(split, 0), PREVIEW_ROWS_PER_SPLIT)):
            name = sample_name(i)
            goal = cv2.imread(str(out / split / "goal" / f"{name}.png"), cv2.IMREAD_COLOR)
            current = cv2.imread(str(out / split / "current" / f"{name}.png"), cv2.IMREAD_COLOR)
            mask = cv2.imread(str(out / split / "mask" / f"{name}.png"), cv2.IMREAD_COLOR)
            row = np.hstack([goal, current, mask])
            cv2.putText(row, f"{split}/{name}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                        cv2.LINE_AA)
            rows.append(row)
    path = out / "preview.png"
    if rows:
        save_image(path, np.vstack(rows))
    return path


def make_dataset(out: Path, counts: dict[str, int], seed: int = 0, workers: int = 2,
                 preview: bool = False, profile: str = "paper", no_change_share: float | None = None) -> dict:
    counts = {split: counts.get(split, 0) for split in SPLITS}
    _check(out, counts, workers, seed, profile, no_change_share)
    share = NO_CHANGE_SHARE if no_change_share is None else float(no_change_share)   # the paper profile's: unused
    make_output_folder(out)
    with one_writer(out, "dataset folder"):
        # under the lock: no second writer slips in after the check
        _check_resume(out, counts, seed, profile, share)
        return _make(out, counts, seed, workers, preview, profile, share)


def _make(out: Path, counts: dict[str, int], seed: int, workers: int, preview: bool, profile: str,
          share: float) -> dict:
    from rtd_edge.sim.sample import sample_name

    tasks = []
    for split, n in counts.items():
        if n:
            make_folders(out / split)
        tasks += [(split, i) for i in range(n) if not is_finished(out / split, sample_name(i))]
    start = time.perf_counter()
    _run_tasks(tasks, out, seed, workers, profile, share)
    elapsed = time.perf_counter() - start
    metas = {split: _metas(out, split, n) for split, n in counts.items()}
    dataset = {
        **_identity(seed, profile, share),
        "counts": counts,
        "layout": "SPLIT/{goal,current,mask,mask_goal,mask_current}/NAME.png, SPLIT/meta/NAME.json",
        "statistics": {**{s: split_statistics(m) for s, m in metas.items() if m},
                       "all": split_statistics([x for m in metas.values() for x in m])},
    }
    write_text_atomic(out / "dataset.json", json.dumps(dataset, indent=1, sort_keys=True) + "\n")
    if preview:
        _preview(out, counts)
    total = sum(counts.values())
    rate = len(tasks) / elapsed if tasks and elapsed > 0 else 0.0
    print(f"make-dataset: {len(tasks)} new sample(s), {total - len(tasks)} already there; "
          f"{rate:.2f} samples/s with {workers} worker(s)", file=sys.stderr)
    return dataset
