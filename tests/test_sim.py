"""The simulated dataset engine: determinism, resume, masks, meta, split separation."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from rtd_edge.errors import InputError
from rtd_edge.sim import make_dataset
from rtd_edge.sim.rearrange import MIN_VISIBLE_PX

COUNTS = {"train": 6, "valid": 2, "test": 2}
SEED = 11


def hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ds") / "out"
    make_dataset(out, COUNTS, seed=SEED, workers=2, preview=True)
    return out


def samples(out: Path):
    for split, n in COUNTS.items():
        for i in range(n):
            yield out / split, f"{i:06d}"


def test_layout_complete(built):
    for split_dir, name in samples(built):
        for folder in ("goal", "current", "mask", "mask_goal", "mask_current"):
            assert (split_dir / folder / f"{name}.png").is_file()
        assert (split_dir / "meta" / f"{name}.json").is_file()
    assert (built / "preview.png").is_file()
    assert not list(built.rglob("*.tmp*")), "temporary files left behind"


def test_same_seed_same_bytes_whatever_the_workers(built, tmp_path):
    again = tmp_path / "again"
    make_dataset(again, COUNTS, seed=SEED, workers=1, preview=True)
    assert hashes(again) == hashes(built)


def test_other_seed_differs(built, tmp_path):
    other = tmp_path / "other"
    make_dataset(other, {"train": 1}, seed=SEED + 1, workers=1)
    name = "train/goal/000000.png"
    assert hashes(other)[name] != hashes(built)[name]


def test_resume_completes_without_rewriting(built, tmp_path):
    partial = tmp_path / "partial"
    shutil.copytree(built, partial)
    (partial / "train/meta/000002.json").unlink()  # interrupted before its meta: not finished
    (partial / "train/goal/000004.png").unlink()
    (partial / "train/meta/000004.json").unlink()
    (partial / "dataset.json").unlink()
    kept = partial / "train/goal/000001.png"
    before = kept.stat()
    make_dataset(partial, COUNTS, seed=SEED, workers=1, preview=True)
    after = kept.stat()
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)
    assert hashes(partial) == hashes(built)


def test_images_and_masks(built):
    for split_dir, name in samples(built):
        goal = cv2.imread(str(split_dir / "goal" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        current = cv2.imread(str(split_dir / "current" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        assert goal.shape == current.shape == (256, 256, 3) and goal.dtype == np.uint8
        assert not np.array_equal(goal, current)
        masks = {f: cv2.imread(str(split_dir / f / f"{name}.png"), cv2.IMREAD_UNCHANGED)
                 for f in ("mask", "mask_goal", "mask_current")}
        for m in masks.values():
            assert m.shape == (256, 256) and set(np.unique(m)) <= {0, 255}
        assert np.array_equal(masks["mask"], masks["mask_goal"] | masks["mask_current"])
        assert masks["mask"].any(), f"{name}: empty mask"


def test_meta_follows_the_paper_definitions(built):
    door_or_drawer = distractors = 0
    for split_dir, name in samples(built):
        meta = json.loads((split_dir / "meta" / f"{name}.json").read_text())
        mask_goal = cv2.imread(str(split_dir / "mask_goal" / f"{name}.png"), cv2.IMREAD_UNCHANGED) > 0
        mask = cv2.imread(str(split_dir / "mask" / f"{name}.png"), cv2.IMREAD_UNCHANGED) > 0
        assert 1 <= len(meta["targets"]) <= 4
        # Only what shows in the goal view is changed: every target and distractor is visible there.
        assert all(c["area_goal_px"] >= MIN_VISIBLE_PX for c in meta["targets"] + meta["distractors"])
        for t in meta["targets"]:
            if t["kind"] == "object":
                assert t["displacement_m"] > 0.30
            else:
                assert t["opening_change"] > 0.60
        for d in meta["distractors"]:
            if d["kind"] == "object":
                assert d["displacement_m"] < 0.30
            else:
                assert d["opening_change"] < 0.60
        # Target pixels overlap (occlusion aside) so the union is at most their sum.
        assert mask_goal.sum() <= sum(t["area_goal_px"] for t in meta["targets"])
        assert mask_goal.sum() >= max(t["area_goal_px"] for t in meta["targets"])
        assert meta["mask_cover"] == pytest.approx(mask.mean(), abs=1e-6)
        assert abs(meta["yaw_perturbation_deg"]) == 2.0
        cam = meta["camera_goal"]
        assert 0.8 <= cam["eye"][2] <= 1.5 and 60 <= cam["hfov_deg"] <= 90
        assert meta["camera_current"]["yaw_deg"] == pytest.approx(cam["yaw_deg"] + meta["yaw_perturbation_deg"], abs=1e-2)
        door_or_drawer += any(t["kind"] != "object" for t in meta["targets"])
        distractors += bool(meta["distractors"])
    assert door_or_drawer > 0 and distractors > 0


def _pixels_and_record(split_dir: Path, name: str) -> tuple[str, str]:
    """sha256 of a sample's decoded goal, current and mask, and of its record less the generator version."""
    pixels = b"".join(cv2.imread(str(split_dir / f / f"{name}.png"), cv2.IMREAD_UNCHANGED).tobytes()
                      for f in ("goal", "current", "mask"))
    record = json.loads((split_dir / "meta" / f"{name}.json").read_text())
    record.pop("generator_version")
    return (hashlib.sha256(pixels).hexdigest(),
            hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest())


# Generator 1.2.0's pixels of seed 11's paper-profile samples: every figure measured on the paper profile
# holds only while they do (decoded pixels, so a PNG encoder's choices do not count).
PAPER_PIXELS_1_2_0 = {
    ("train", "000000"): "686a632ef737d894bb2e356ebf2e215cd91cb621ed40035f905b080a0865ce2c",
    ("test", "000001"): "3cecf4e25a715a5864e00bd63e1ad2c256b58bfb178897b57501164005cf2e05",
}


def test_paper_profile_pixels_are_those_of_1_2_0(built):
    for (split, name), digest in PAPER_PIXELS_1_2_0.items():
        assert _pixels_and_record(built / split, name)[0] == digest


def test_dataset_json(built):
    info = json.loads((built / "dataset.json").read_text())
    assert info["seed"] == SEED and info["counts"] == COUNTS
    stats = info["statistics"]["all"]
    assert stats["samples"] == 10
    assert sum(stats["targets_per_kind"].values()) == stats["targets"]
    assert 0 < stats["mask_cover"]["mean"] < 1


def test_splits_never_share_environments_or_test_only_shapes():
    from rtd_edge.sim.objects import kinds_for
    from rtd_edge.sim.scene import environment

    named, shapes = kinds_for("train")
    test_named, test_shapes = kinds_for("test")
    assert not any(k.test_only for k in named + shapes)
    assert {k.name for k in test_named + test_shapes} - {k.name for k in named + shapes}
    assert len(test_named) + len(test_shapes) >= 30

    def looks(split):
        keys = set()
        for i in range(5):
            env = environment(0, split, i)
            keys |= {env.floor.texture.key} | {w.texture.key for w in env.walls}
        return keys

    assert not looks("train") & looks("test") and not looks("train") & looks("valid")


def test_bad_counts_are_one_line_errors(tmp_path):
    with pytest.raises(InputError, match="--train"):
        make_dataset(tmp_path / "x", {"train": -1})
    with pytest.raises(InputError, match="workers"):
        make_dataset(tmp_path / "x", {"train": 1}, workers=0)


def test_cli_without_pybullet_says_install_sim(monkeypatch, tmp_path):
    import argparse
    import sys

    from rtd_edge.cli import make_dataset as cli

    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers())
    args = parser.parse_args(["make-dataset", "-o", str(tmp_path / "o"), "--train", "1"])
    monkeypatch.setitem(sys.modules, "pybullet", None)
    with pytest.raises(InputError, match=r"\[sim\]"):
        args.func(args)


# The robot profile: seed 5's first 18 training samples hold a nuisance-only pair (7) and an identical one (17).
ROBOT_COUNTS = {"train": 18}
ROBOT_SEED = 5


@pytest.fixture(scope="module")
def robot(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("robot") / "out"
    make_dataset(out, ROBOT_COUNTS, seed=ROBOT_SEED, workers=2, profile="robot")
    return out


def test_robot_profile_same_seed_same_bytes(robot, tmp_path):
    again = tmp_path / "again"
    make_dataset(again, ROBOT_COUNTS, seed=ROBOT_SEED, workers=1, profile="robot")
    assert hashes(again) == hashes(robot)


def test_robot_profile_pairs_and_labels(robot):
    from rtd_edge.sim.robot import HEIGHT_M, PITCH_DEG, ROLL_DEG, TRANSLATION_M, YAW_DEG

    kinds = set()
    for i in range(ROBOT_COUNTS["train"]):
        split_dir, name = robot / "train", f"{i:06d}"
        meta = json.loads((split_dir / "meta" / f"{name}.json").read_text())
        goal, current = (cv2.imread(str(split_dir / f / f"{name}.png"), cv2.IMREAD_UNCHANGED)
                         for f in ("goal", "current"))
        mask = cv2.imread(str(split_dir / "mask" / f"{name}.png"), cv2.IMREAD_UNCHANGED) > 0
        kind = meta["pair"]["kind"]
        kinds.add(kind)
        assert meta["profile"] == "robot" and "yaw_perturbation_deg" not in meta and "no_change_share" not in meta
        assert meta["mask_cover"] == pytest.approx(mask.mean(), abs=1e-6)
        if kind == "identical":
            assert np.array_equal(goal, current) and not mask.any() and not meta["targets"]
            continue
        assert not np.array_equal(goal, current)
        if kind == "nuisance":
            assert not mask.any() and not meta["targets"]
        else:
            assert mask.sum() >= MIN_VISIBLE_PX and 1 <= len(meta["targets"]) <= 4
        a, b = meta["camera_goal"], meta["camera_current"]
        shift = np.subtract(b["eye"], a["eye"])
        assert np.hypot(*shift[:2]) <= TRANSLATION_M + 1e-3 and abs(shift[2]) <= HEIGHT_M + 1e-3
        assert abs(b["yaw_deg"] - a["yaw_deg"]) <= YAW_DEG + 1e-2
        assert abs(b["pitch_deg"] - a["pitch_deg"]) <= PITCH_DEG + 1e-2
        assert abs(b.get("roll_deg", 0.0)) <= ROLL_DEG + 1e-2
    assert kinds == {"change", "nuisance", "identical"}
    info = json.loads((robot / "dataset.json").read_text())
    assert info["profile"] == "robot"


def test_robot_profile_varies_textures_not_rooms(robot):
    # Generator 1.3.0 changed the robot profile's textures only: sample 1's record (room, poses,
    # targets) is 1.2.0's, its pixels are not.
    pixels, record = _pixels_and_record(robot / "train", "000001")
    assert record == "8dec98f3ff4d909287665292cb97302ceccbff3f2ebd3bdfbc4164384c36f259"
    assert pixels != "efd180b42c65888801067895d112670dd8e5cfadf8616030d0c0fb7db4930648"


def test_resuming_with_another_profile_is_refused(robot, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(robot, copy)
    with pytest.raises(InputError, match="profile 'robot' there, 'paper' now"):
        make_dataset(copy, ROBOT_COUNTS, seed=ROBOT_SEED, workers=1, profile="paper")


def test_no_change_share_makes_pairs_with_nothing_moved(robot, tmp_path):
    out = tmp_path / "still"
    info = make_dataset(out, {"train": 6}, seed=ROBOT_SEED, workers=1, profile="robot", no_change_share=1.0)
    assert info["no_change_share"] == 1.0
    for i in range(6):
        meta = json.loads((out / "train" / "meta" / f"{i:06d}.json").read_text())
        mask = cv2.imread(str(out / "train" / "mask" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert meta["pair"]["kind"] in ("identical", "nuisance") and not meta["targets"] and not mask.any()
        assert meta["no_change_share"] == 1.0
    made = hashes(out)
    make_dataset(out, {"train": 6}, seed=ROBOT_SEED, workers=1, profile="robot", no_change_share=1.0)   # resumed
    assert hashes(out) == made
    # the default share is the one recorded, and the one a record from before the option implies
    assert json.loads((robot / "dataset.json").read_text())["no_change_share"] == 0.1
    with pytest.raises(InputError, match="no_change_share 1.0 there, 0.1 now"):
        make_dataset(out, {"train": 6}, seed=ROBOT_SEED, workers=1, profile="robot")
    old = tmp_path / "old"
    shutil.copytree(robot, old)
    record = json.loads((old / "dataset.json").read_text())
    del record["no_change_share"]
    (old / "dataset.json").write_text(json.dumps(record))
    with pytest.raises(InputError, match="no_change_share 0.1 there, 0.5 now"):
        make_dataset(old, ROBOT_COUNTS, seed=ROBOT_SEED, workers=1, profile="robot", no_change_share=0.5)
    before = hashes(old)
    make_dataset(old, ROBOT_COUNTS, seed=ROBOT_SEED, workers=1, profile="robot")   # nothing to render
    assert {k: v for k, v in hashes(old).items() if k != "dataset.json"} == \
        {k: v for k, v in before.items() if k != "dataset.json"}


@pytest.mark.parametrize("profile, share, message", [
    ("paper", 0.5, "the robot profile's"), ("robot", 0.01, "from 0.05"), ("robot", float("nan"), "from 0.05"),
    ("robot", True, "from 0.05")])
def test_bad_no_change_share_is_refused(tmp_path, profile, share, message):
    with pytest.raises(InputError, match=message):
        make_dataset(tmp_path / "x", {"train": 1}, profile=profile, no_change_share=share)
    assert not (tmp_path / "x").exists()
