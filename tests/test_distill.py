"""Distillation: a teacher's soft targets written once, checked against the dataset, augmented with the
mask, and a training run of the small network that learns from them."""

import json

import numpy as np
import pytest
import torch

import rtd_edge.cli
from rtd_edge.network.checkpoint import load_checkpoint
from rtd_edge.model.config import RTDConfig
from rtd_edge.data import RTDDataset
from rtd_edge.training.teacher import LEVELS, open_soft_targets
from rtd_edge.errors import InputError
from rtd_edge.training.losses import distillation_loss


@pytest.fixture(scope="module")
def soft_targets(toy_dataset, tiny_model, tmp_path_factory):
    out = tmp_path_factory.mktemp("soft") / "targets"
    code = rtd_edge.cli.main(["distill-targets", "--model", str(tiny_model), "--data", str(toy_dataset),
                              "--splits", "train", "valid", "-o", str(out), "--backend", "onnxruntime"])
    assert code == 0
    return out


def test_targets_hold_the_teachers_probabilities_per_sample(soft_targets, toy_dataset):
    record = json.loads((soft_targets / "targets.json").read_text())
    assert record["splits"]["train"] == sorted(p.stem for p in (toy_dataset / "train" / "goal").iterdir())
    assert record["teacher"]["ran_on"] == "onnxruntime float32" and len(record["teacher"]["sha256"]) == 64
    assert "path" not in record["data"]      # what identifies the data, not where it lay
    targets = np.load(soft_targets / "train.npy")
    assert targets.shape == (4, 256, 256) and targets.dtype == np.uint8
    # The tiny teacher's change logit is |goal - current| - margin: likely changed inside the masks.
    mask = np.stack([RTDDataset(toy_dataset / "train")[i][1].numpy() for i in range(4)]).astype(bool)
    assert targets[mask].mean() > 127 > targets[~mask].mean()


def test_targets_for_other_samples_are_refused(soft_targets, toy_dataset):
    with pytest.raises(InputError, match="other samples"):
        open_soft_targets(soft_targets, toy_dataset, "train", ["999999"])
    with pytest.raises(InputError, match="no soft targets for the test split"):
        open_soft_targets(soft_targets, toy_dataset, "test", ["000000"])


def test_soft_targets_follow_the_masks_shift_and_flip(toy_dataset):
    dataset = RTDDataset(toy_dataset / "train", augment=True, seed=3, size=128)
    plain = RTDDataset(toy_dataset / "train", augment=True, seed=3, size=128)
    # Soft targets equal to the masks: after augmenting and resizing they must still agree with them.
    from rtd_edge.data.layout import load_sample

    dataset.soft_targets = np.stack([load_sample(toy_dataset / "train", n)[2].astype(np.uint8) * LEVELS
                                     for n in dataset.names])
    for epoch in (0, 1):
        dataset.set_epoch(epoch), plain.set_epoch(epoch)
        for i in range(len(dataset)):
            x, y, soft = dataset[i]
            x0, y0 = plain[i]
            assert torch.equal(x, x0) and torch.equal(y, y0)     # the soft targets draw nothing extra
            agree = ((soft > 0.5) == y.bool()).float().mean()
            assert agree > 0.98


def test_the_distillation_term_is_zero_only_where_student_and_teacher_agree():
    logits = torch.randn(2, 2, 8, 8)
    teacher = logits.softmax(1)[:, 1]
    assert float(distillation_loss(logits, teacher)) == pytest.approx(0.0, abs=1e-6)
    assert float(distillation_loss(logits, 1 - teacher)) > 0.01


def test_the_small_network_trains_from_a_teacher_and_records_it(soft_targets, toy_dataset, tmp_path):
    out = tmp_path / "run"
    code = rtd_edge.cli.main(["train", "--data", str(toy_dataset), "--out", str(out), "--variant", "small",
                              "--recipe", "cpu", "--size", "128", "--epochs", "1", "--batch-size", "2",
                              "--val-batch-size", "2", "--workers", "0", "--teacher", str(soft_targets)])
    assert code == 0
    best = load_checkpoint(out / "best.pt")
    assert best.config == RTDConfig.for_variant("small", input_size=(128, 128), drop_rate=0.0)
    assert best.meta["teacher"]["targets"] == "targets" and best.meta["distill_weight"] == 1.0
    assert best.meta["data"]["folder"] == toy_dataset.name and "path" not in best.meta["data"]


def test_a_size_the_network_cannot_take_is_one_line(toy_dataset, tmp_path, capsys):
    code = rtd_edge.cli.main(["train", "--data", str(toy_dataset), "--out", str(tmp_path / "r"), "--variant",
                              "small", "--recipe", "cpu", "--size", "96", "--epochs", "1", "--workers", "0"])
    assert code == 2
    assert "--size 96: config input_size [96, 96]: each side must be a multiple of 64" in capsys.readouterr().err
