"""``rtd-edge train``: the run folder, exact resumption, and DistributedDataParallel over two processes."""

import json
import os
import subprocess
import sys

import pytest
import torch

import rtd_edge.cli
from rtd_edge.network.checkpoint import load_checkpoint, load_model


pytestmark = pytest.mark.slow   # the slow tier: pytest --slow, scripts/test.sh

def train(data, out, *extra):
    """``rtd-edge train`` of the small network at 64x64 unless ``extra`` says otherwise: what these tests prove
    of the loop holds for any network at any size, and the small one trains three times as fast."""
    return rtd_edge.cli.main(["train", "--data", str(data), "--out", str(out), "--variant", "small", "--batch-size",
                              "2", "--val-batch-size", "2", "--workers", "0", "--size", "64", *map(str, extra)])


def test_a_run_writes_state_best_log_and_curves(toy_dataset, tmp_path):
    out = tmp_path / "run"
    assert train(toy_dataset, out, "--epochs", "1") == 0
    assert {p.name for p in out.iterdir()} == {"state.pt", "best.pt", "log.jsonl", "curves.png"}
    row = json.loads((out / "log.jsonl").read_text().splitlines()[0])
    assert row["epoch"] == 1 and row["samples_seen"] == 4
    assert {"train_loss", "val_loss", "val_miou", "val_f1", "lr"} <= set(row)
    best = load_checkpoint(out / "best.pt")
    assert best.meta["epoch"] == 1 and best.meta["variant"] == "small"
    assert best.meta["metrics"]["val_loss"] == pytest.approx(row["val_loss"])
    load_model(out / "best.pt")


def test_resume_continues_exactly(toy_dataset, tmp_path):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    assert train(toy_dataset, straight, "--epochs", "2") == 0
    assert train(toy_dataset, resumed, "--epochs", "1") == 0
    assert train(toy_dataset, resumed, "--epochs", "2", "--resume") == 0
    a = torch.load(straight / "state.pt", weights_only=True)
    b = torch.load(resumed / "state.pt", weights_only=True)
    assert a["epoch"] == b["epoch"] == 2
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), key
    assert [r["train_loss"] for r in a["progress"]["history"]] == [r["train_loss"] for r in b["progress"]["history"]]


def test_resume_refuses_options_that_contradict_the_run_and_takes_the_rest_from_it(toy_dataset, tmp_path, capsys):
    import shutil

    out = tmp_path / "run"
    assert train(toy_dataset, out, "--epochs", "1", "--augment", "robot") == 0
    capsys.readouterr()
    state = out / "state.pt"
    before = state.read_bytes()
    other_data = tmp_path / "other"
    shutil.copytree(toy_dataset, other_data)
    for extra, named in [(["--size", "128"], "--size 128 contradicts the run (--size 64)"),
                         (["--variant", "paper", "--batch-size", "16"],
                          "--variant paper, --batch-size 16 contradict the run (--variant small, --batch-size 2)"),
                         (["--recipe", "cpu"], "--recipe cpu contradicts the run (--recipe paper)"),
                         (["--init", "small"], "--init "),
                         (["--augment", "paper"], "--augment paper contradicts the run (--augment robot)"),
                         (["--data", toy_dataset], f"--data {toy_dataset} --data {toy_dataset} contradicts")]:
        assert train(toy_dataset, out, "--epochs", "2", "--resume", *extra) == 2, extra
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"{state}: " in err and named in err, err
    assert rtd_edge.cli.main(["train", "--data", str(other_data), "--out", str(out), "--epochs", "2",
                              "--resume", "--workers", "0"]) == 2
    assert f"--data {other_data} contradicts the run (--data {toy_dataset})" in capsys.readouterr().err
    assert state.read_bytes() == before                                   # nothing was trained
    # Options left out are the run's (--variant small, 64x64, batch 2), however their defaults differ.
    assert rtd_edge.cli.main(["train", "--data", str(toy_dataset) + "/", "--out", str(out), "--epochs", "2",
                              "--resume", "--workers", "0", "--val-batch-size", "2"]) == 0
    resumed = torch.load(state, weights_only=True)
    assert resumed["epoch"] == 2
    assert {k: resumed["settings"][k] for k in ("variant", "size", "batch_size", "augment")} == {
        "variant": "small", "size": 64, "batch_size": 2, "augment": "robot"}


def test_a_state_from_before_a_config_field_was_added_resumes(tmp_path):
    """A field added since (head_stride) is read as its default from a state that lacks it; another value is not."""
    import dataclasses

    from helpers import tiny
    from rtd_edge.errors import InputError
    from rtd_edge.network import RTDNet
    from rtd_edge.training.run_state import fresh_progress, read_state, restore_state, save_state
    from rtd_edge.training.settings import TrainSettings

    model = RTDNet(tiny("paper"))
    optimizer = torch.optim.Adam(model.parameters())
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    path = tmp_path / "state.pt"
    save_state(path, model, optimizer, scheduler, 1, fresh_progress(), TrainSettings(data="d", out="o"))
    state = read_state(path)
    del state["config"]["head_stride"]   # as written before the field existed
    assert restore_state(state, path, model, optimizer, scheduler)[0] == 1
    other = RTDNet(dataclasses.replace(tiny("paper"), head_stride=4))
    with pytest.raises(InputError, match="another variant or config"):
        restore_state(state, path, other, optimizer, scheduler)


def test_resume_from_a_mid_epoch_stop_continues_exactly(toy_dataset, tmp_path):
    # Dropout on, so that the global RNG's state at the stop matters too.
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    assert train(toy_dataset, straight, "--epochs", "2", "--workers", "1") == 0
    assert train(toy_dataset, resumed, "--epochs", "2", "--workers", "1", "--stop-after-steps", "3") == 0
    middle = torch.load(resumed / "state.pt", weights_only=True)
    assert (middle["epoch"], middle["progress"]["step_in_epoch"]) == (1, 1)     # 2 steps an epoch
    assert train(toy_dataset, resumed, "--epochs", "2", "--workers", "1", "--resume") == 0
    a = torch.load(straight / "state.pt", weights_only=True)
    b = torch.load(resumed / "state.pt", weights_only=True)
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), key
    assert a["progress"]["history"][-1]["train_loss"] == b["progress"]["history"][-1]["train_loss"]
    assert a["progress"]["samples_seen"] == b["progress"]["samples_seen"] == 8


def test_the_cpu_recipe_trains_at_its_size_without_dropout(toy_dataset, tmp_path):
    out = tmp_path / "run"
    assert train(toy_dataset, out, "--epochs", "2", "--recipe", "cpu", "--size", "64", "--warmup-steps", "2") == 0
    state = torch.load(out / "state.pt", weights_only=True)
    assert state["config"]["drop_rate"] == 0.0
    history = state["progress"]["history"]
    assert [r["size"] for r in history] == [64, 64]
    assert history[0]["lr"] == pytest.approx(1e-3)              # warm-up over steps 1-2 done
    assert history[1]["lr"] == pytest.approx(0.0, abs=1e-12)    # cosine to zero at the last step
    best = load_checkpoint(out / "best.pt").meta
    assert best["select"] == "val_miou" and best["recipe"] == "cpu"


def test_head_init_prior_starts_every_pixel_at_the_prior():
    """--head-init prior: p(changed) = CHANGED_PRIOR everywhere at the start, for RTDNet and CSCDNet alike; the
    reference's init leans by the seed (benchmarks/table2.md)."""
    from helpers import tiny
    from rtd_edge.network import build_network, start_at_prior
    from rtd_edge.training.recipes import CHANGED_PRIOR
    from rtd_edge.training.loop import build_model
    from rtd_edge.training.settings import TrainSettings

    torch.manual_seed(0)
    x = torch.rand(2, 6, 64, 64) * 2 - 1
    prior = build_model(TrainSettings(data="d", out="o", variant="small", recipe="cpu", size=64, head_init="prior"))
    reference = build_model(TrainSettings(data="d", out="o", variant="small", recipe="cpu", size=64))
    narrow_cscdnet = start_at_prior(build_network(tiny("cscdnet")), CHANGED_PRIOR)
    with torch.no_grad():
        for model in (prior, narrow_cscdnet):
            p = model.train()(x).softmax(1)[:, 1]
            assert abs(p.mean().item() - CHANGED_PRIOR) < 0.01 and 0.03 < p.min() and p.max() < 0.1
        spread = reference.train()(x).softmax(1)[:, 1]
    assert spread.max() - spread.min() > 0.5   # Xavier's random logits: the classifier is not at any prior


def test_a_state_from_before_head_init_resumes_as_the_reference_init(tmp_path):
    from dataclasses import asdict

    from rtd_edge.training.run_state import resumed_settings
    from rtd_edge.training.settings import TrainSettings

    stored = {k: v for k, v in asdict(TrainSettings(data="d", out="o")).items() if k != "head_init"}
    resumed = resumed_settings(TrainSettings(data="d", out="o", head_init="prior"), {"settings": stored},
                               tmp_path / "state.pt")
    assert resumed.head_init == "reference"


def test_a_state_from_before_dice_and_epoch_samples_resumes_as_before(tmp_path):
    from dataclasses import asdict

    from rtd_edge.training.run_state import resumed_settings
    from rtd_edge.training.settings import TrainSettings

    stored = {k: v for k, v in asdict(TrainSettings(data="d", out="o")).items() if k not in ("dice", "epoch_samples")}
    resumed = resumed_settings(TrainSettings(data="d", out="o", dice="sample", epoch_samples=64),
                               {"settings": stored}, tmp_path / "state.pt")
    assert (resumed.dice, resumed.epoch_samples) == ("batch", None)


def test_a_state_of_a_distilled_run_is_refused_in_one_line(toy_dataset, tmp_path, capsys):
    """States from before distillation was removed (issue 46) hold teacher and distill_weight: None resumes as
    before, a teacher is refused."""
    from helpers import tiny
    from rtd_edge.network import RTDNet
    from rtd_edge.training.run_state import fresh_progress, read_state, resumed_settings, save_state
    from rtd_edge.training.settings import TrainSettings

    model = RTDNet(tiny("small"))
    optimizer = torch.optim.Adam(model.parameters())
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    state_path = tmp_path / "run" / "state.pt"
    state_path.parent.mkdir()
    save_state(state_path, model, optimizer, scheduler, 1, fresh_progress(),
               TrainSettings(data=str(toy_dataset), out=str(state_path.parent)))
    state = read_state(state_path)
    state["settings"].update(teacher=None, distill_weight=1.0)
    assert resumed_settings(TrainSettings(data="d", out="o"), state, state_path) == TrainSettings(data="d", out="o")
    state["settings"]["teacher"] = "soft/targets"
    torch.save(state, state_path)
    assert rtd_edge.cli.main(["train", "--data", str(toy_dataset), "--out", str(state_path.parent), "--resume"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{state_path}: a run distilled from soft/targets" in err, err


def test_dice_per_sample_trains_and_is_kept_in_the_run(toy_dataset, tmp_path):
    from rtd_edge.errors import InputError
    from rtd_edge.training.settings import TrainSettings

    out = tmp_path / "run"
    assert train(toy_dataset, out, "--epochs", "1", "--dice", "sample") == 0
    assert torch.load(out / "state.pt", weights_only=True)["settings"]["dice"] == "sample"
    assert load_checkpoint(out / "best.pt").meta["dice"] == "sample"   # the model says what loss made it
    with pytest.raises(InputError, match="unknown Dice scope 'pixel'"):
        TrainSettings(data="d", out="o", dice="pixel")


def test_init_starts_from_another_runs_weights(toy_dataset, tmp_path):
    first, second = tmp_path / "first", tmp_path / "second"
    assert train(toy_dataset, first, "--epochs", "1", "--recipe", "cpu", "--size", "64") == 0
    assert train(toy_dataset, second, "--epochs", "1", "--init", first / "best.pt", "--lr", "1e-12") == 0
    init = load_checkpoint(second / "best.pt").meta["init"]
    assert init["file"] == "best.pt" and len(init["sha256"]) == 64 and str(tmp_path) not in str(init)
    a, b = (dict(load_model(run / "best.pt").named_parameters()) for run in (first, second))
    # With lr 1e-12 the parameters barely move (BatchNorm's running statistics do, so they are
    # left out): the second run started from the first's weights.
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)


def test_init_adds_a_detail_path_to_a_network_without_one(tmp_path, monkeypatch):
    import dataclasses

    import rtd_edge.training.loop
    from rtd_edge.network import RTDNet
    from rtd_edge.network.checkpoint import save_checkpoint
    from rtd_edge.training.loop import build_model
    from rtd_edge.training.settings import TrainSettings
    from helpers import tiny

    class TinyConfigs:
        @staticmethod
        def for_variant(variant, **overrides):
            return dataclasses.replace(tiny(variant), **overrides)

    # build_model's network at the tiny size of the one it grows from (where build_model reads RTDConfig).
    monkeypatch.setattr(rtd_edge.training.loop, "RTDConfig", TinyConfigs)
    torch.manual_seed(0)
    start = RTDNet(dataclasses.replace(tiny("small"), detail_dim=0))   # the edge network as first shipped
    save_checkpoint(tmp_path / "small.pt", start)
    grown = build_model(TrainSettings(data="-", out="-", variant="small", size=64, drop_rate=0.0,
                                      init=str(tmp_path / "small.pt")))
    ours, theirs = grown.state_dict(), start.state_dict()
    assert all(torch.equal(ours[k], v) for k, v in theirs.items())          # every weight it had
    new = sorted(set(ours) - set(theirs))
    assert new and all(".detail." in k or k.startswith("decoder.refine.") for k in new)
    assert not grown.decoder.refine.out.weight.any()                         # the path starts silent


def test_init_grows_the_encoder_to_more_blocks_a_stage(tmp_path, monkeypatch):
    import dataclasses

    import rtd_edge.training.loop
    from rtd_edge.network import RTDNet
    from rtd_edge.network.checkpoint import save_checkpoint
    from rtd_edge.training.loop import build_model
    from rtd_edge.training.settings import TrainSettings
    from helpers import tiny

    from rtd_edge.errors import InputError
    from rtd_edge.model.config import VARIANTS

    class TinyConfigs:   # tiny widths, the variant's depths
        @staticmethod
        def for_variant(variant, **overrides):
            depths = VARIANTS[variant].get("serial_depths", (1, 1, 1, 1))
            return dataclasses.replace(tiny(variant), serial_depths=depths, **overrides)

    monkeypatch.setattr(rtd_edge.training.loop, "RTDConfig", TinyConfigs)
    torch.manual_seed(0)
    start = RTDNet(dataclasses.replace(tiny("small"), drop_rate=0.0)).eval()   # one block a stage
    save_checkpoint(tmp_path / "small.pt", start)
    grown = build_model(TrainSettings(data="-", out="-", variant="small-deep", size=64, drop_rate=0.0,
                                      init=str(tmp_path / "small.pt"))).eval()
    ours, theirs = grown.state_dict(), start.state_dict()
    assert all(torch.equal(ours[k], v) for k, v in theirs.items())          # every weight it had
    new = sorted(set(ours) - set(theirs))
    assert new and all(".blocks.1." in k for k in new)
    for lane in (grown.encoder_goal, grown.encoder_current):
        for stage in lane.stages:
            added = stage.blocks[1]
            assert added.cpe is stage.blocks[0].cpe                          # the stage's shared cpe, trained
            tokens, size = torch.rand(2, 1 + 4 * 4, added.norm1.normalized_shape[0]), (4, 4)   # CLS + 4x4
            with torch.no_grad():   # the added block is the cpe's step alone: the start's network plus that
                assert torch.equal(added(tokens, size), added.cpe(tokens, size))
    with pytest.raises(InputError, match="serial_depths differ"):               # shrinking is not growing
        save_checkpoint(tmp_path / "deep.pt", grown)
        build_model(TrainSettings(data="-", out="-", variant="small", size=64, init=str(tmp_path / "deep.pt")))


def test_a_second_run_into_the_same_folder_is_refused(toy_dataset, tmp_path, capsys):
    out = tmp_path / "run"
    assert train(toy_dataset, out, "--epochs", "1") == 0
    before = (out / "state.pt").read_bytes()
    assert train(toy_dataset, out, "--epochs", "1") == 2
    assert "pass --resume" in capsys.readouterr().err
    assert (out / "state.pt").read_bytes() == before


def test_early_stopping_after_patience(toy_dataset, tmp_path):
    out = tmp_path / "run"
    # A learning rate of 1e-12 cannot lower the validation loss: it stops after 1 + patience epochs. (The paper
    # network: the small one's BatchNorm statistics still move, and with them the validation loss.)
    assert train(toy_dataset, out, "--variant", "paper", "--epochs", "10", "--patience", "1", "--lr", "1e-12") == 0
    history = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert len(history) <= 3


def test_two_process_distributed_training(toy_dataset, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", "29531",
         "-m", "rtd_edge", "train", "--data", str(toy_dataset), "--out", str(out), "--variant", "small",
         "--epochs", "1", "--batch-size", "2", "--val-batch-size", "2", "--workers", "0"],
        env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    history = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert len(history) == 1 and history[0]["samples_seen"] == 4
    assert load_checkpoint(out / "best.pt").meta["processes"] == 2


def test_missing_dataset_is_one_line(tmp_path, capsys):
    assert train(tmp_path / "nope", tmp_path / "run", "--epochs", "1") == 2
    assert "no such dataset folder" in capsys.readouterr().err


def test_resume_with_a_new_learning_rate(toy_dataset, tmp_path):
    out = tmp_path / "run"
    assert train(toy_dataset, out, "--epochs", "1") == 0
    assert train(toy_dataset, out, "--epochs", "2", "--resume", "--lr", "5e-4") == 0
    state = torch.load(out / "state.pt", weights_only=True)
    history = state["progress"]["history"]
    assert history[0]["lr"] == pytest.approx(1e-4 * 0.99)          # epoch 1 at the default, decayed once
    assert history[1]["lr"] == pytest.approx(5e-4 * 0.98)          # epoch 2 at the new base, decayed twice
    assert state["progress"]["lr_changes"] == [{"from_epoch": 2, "lr": 5e-4}]


def test_epoch_slices_walk_the_split_once_before_any_sample_twice():
    from rtd_edge.training.batches import EpochSlices

    whole = EpochSlices(split_size=10, samples=4, world=1, rank=0, seed=3)
    order = [i for epoch in range(5) for i in whole.epoch_order(epoch)]   # 20 samples: two laps of 10
    assert sorted(order[:10]) == sorted(order[10:]) == list(range(10))
    assert order[:10] != order[10:]                                     # each lap its own permutation
    # two processes share each epoch's slice between them, and a mid-epoch resume takes up the rest
    ranks = [EpochSlices(10, 4, world=2, rank=r, seed=3) for r in (0, 1)]
    for r in ranks:
        r.set_position(epoch=2, skip=0)
    assert len(ranks[0]) == 2 and sorted([*ranks[0], *ranks[1]]) == sorted(whole.epoch_order(2))
    ranks[0].set_position(epoch=2, skip=1)
    assert list(ranks[0]) == whole.epoch_order(2)[0::2][1:] and len(ranks[0]) == 1


def test_epoch_samples_validates_after_each_slice_and_resumes_exactly(toy_dataset, tmp_path):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    # epochs of 6 of the 4 training samples, 3 steps each: epoch 2 begins inside the second lap
    assert train(toy_dataset, straight, "--epochs", "2", "--epoch-samples", "6") == 0
    history = [json.loads(line) for line in (straight / "log.jsonl").read_text().splitlines()]
    assert [row["samples_seen"] for row in history] == [6, 12]
    assert train(toy_dataset, resumed, "--epochs", "2", "--epoch-samples", "6", "--stop-after-steps", "4") == 0
    assert torch.load(resumed / "state.pt", weights_only=True)["progress"]["step_in_epoch"] == 1
    assert train(toy_dataset, resumed, "--epochs", "2", "--epoch-samples", "6", "--resume") == 0
    a = torch.load(straight / "state.pt", weights_only=True)
    b = torch.load(resumed / "state.pt", weights_only=True)
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), key
    assert b["settings"]["epoch_samples"] == 6


def test_an_epoch_smaller_than_a_batch_is_one_line(toy_dataset, tmp_path, capsys):
    assert train(toy_dataset, tmp_path / "run", "--epochs", "1", "--epoch-samples", "1") == 2
    assert "--epoch-samples 1 is less than one batch of 2" in capsys.readouterr().err


def test_two_datasets_train_as_one_mix_and_validate_on_both(toy_dataset, tmp_path):
    import shutil

    other = tmp_path / "other"
    shutil.copytree(toy_dataset, other)
    out = tmp_path / "run"
    assert train(toy_dataset, out, "--data", other, "--epochs", "1", "--augment", "robot") == 0
    row = json.loads((out / "log.jsonl").read_text().splitlines()[0])
    assert row["samples_seen"] == 8                  # both train splits of 4
    meta = load_checkpoint(out / "best.pt").meta
    assert meta["augment"] == "robot" and meta["more_data"][0]["folder"] == "other"
    assert torch.load(out / "state.pt", weights_only=True)["settings"]["more_data"] == (str(other),)


def test_robot_augmentation_makes_identical_pairs_and_warps_the_current_with_its_mask():
    import numpy as np

    from rtd_edge.data.torch_dataset import robot_nuisance

    rng = np.random.default_rng(0)
    goal = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    current = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    mask = np.zeros((64, 64), bool)
    mask[20:40, 20:40] = True
    current[mask] = 255                               # the moved object: white where the mask is
    kinds = {"identical": 0, "warped": 0, "kept": 0}
    for seed in range(200):
        g, c, m = robot_nuisance(np.random.default_rng(seed), goal, current, mask)
        if np.array_equal(g, c):
            assert not m.any()
            kinds["identical"] += 1
        elif np.array_equal(c, current):
            assert np.array_equal(m, mask)
            kinds["kept"] += 1
        else:
            kinds["warped"] += 1
            assert np.array_equal(g, goal)
            # the label moved with the photo: inside the warped mask the current is the white object
            inner = cv2_erode(m)
            assert inner.any() and (c[inner] == 255).all()
    assert kinds["identical"] and kinds["warped"] and kinds["kept"]


def cv2_erode(mask):
    import cv2
    import numpy as np

    return cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)


def test_align_registers_each_pair_and_is_kept_in_the_run(toy_dataset, tmp_path):
    out = tmp_path / "run"
    assert train(toy_dataset, out, "--epochs", "1", "--align") == 0
    assert load_checkpoint(out / "best.pt").meta["align"] is True
    assert torch.load(out / "state.pt", weights_only=True)["settings"]["align"] is True


def test_a_refused_run_leaves_no_empty_run_folder(toy_dataset, tmp_path, capsys):
    kept = tmp_path / "kept"
    kept.mkdir()
    for out in (tmp_path / "new" / "deeper" / "run", kept):
        assert rtd_edge.cli.main(["train", "--data", str(tmp_path / "absent"), "--out", str(out)]) == 2
        assert "absent: no such dataset folder" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()   # the folders this call made, gone with it
    assert kept.is_dir()                     # one that was there before stays
