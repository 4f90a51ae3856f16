"""The dataset reader and torch Dataset, on small hand-made splits."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from rtd_edge.data import load_meta, load_sample, sample_names
from rtd_edge.errors import InputError


def write_split(root: Path, n: int = 3, mask_value: int = 255, rng=None) -> Path:
    """An authors'-layout split: goal/, current/, mask/ only."""
    rng = rng or np.random.default_rng(0)
    for folder in ("goal", "current", "mask"):
        (root / folder).mkdir(parents=True, exist_ok=True)
    for i in range(n):
        goal = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
        current = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
        mask = np.zeros((256, 256), np.uint8)
        mask[40:90, 20:70] = mask_value
        cv2.imwrite(str(root / "goal" / f"s{i}.png"), goal)
        cv2.imwrite(str(root / "current" / f"s{i}.png"), current)
        cv2.imwrite(str(root / "mask" / f"s{i}.png"), mask)
    return root


def test_authors_layout_reads_without_meta(tmp_path):
    split = write_split(tmp_path / "test")
    assert sample_names(split) == ["s0", "s1", "s2"]
    goal, current, mask = load_sample(split, "s1")
    assert goal.shape == current.shape == (256, 256, 3) and goal.dtype == np.uint8
    assert mask.dtype == bool and mask.sum() == 50 * 50
    assert load_meta(split, "s1") is None


def test_meta_is_read_where_present(tmp_path):
    split = write_split(tmp_path / "train", n=1)
    (split / "meta").mkdir()
    (split / "meta" / "s0.json").write_text(json.dumps({"targets": []}))
    assert load_meta(split, "s0") == {"targets": []}


@pytest.mark.parametrize("value", [255, 1])
def test_a_mask_of_0_and_255_or_of_0_and_1_is_read_as_stored(tmp_path, value):
    split = write_split(tmp_path / "s", n=1, mask_value=value)
    assert load_sample(split, "s0")[2].sum() == 50 * 50


def test_an_empty_mask_is_read_as_nothing_moved(tmp_path):
    split = write_split(tmp_path / "s", n=1)
    cv2.imwrite(str(split / "mask" / "s0.png"), np.zeros((256, 256), np.uint8))
    assert not load_sample(split, "s0")[2].any()


@pytest.mark.parametrize("values, shown", [((0, 128), "0, 128"), ((0, 1, 255), "0, 1, 255"), ((128,), "128"),
                                           ((0, 2, 3, 4, 5), "0, 2, 3, 4, ...")])
def test_a_mask_of_other_values_is_refused_in_one_line(tmp_path, values, shown):
    split = write_split(tmp_path / "s", n=1)
    mask = np.resize(np.array(values, np.uint8), (256, 256))
    cv2.imwrite(str(split / "mask" / "s0.png"), mask)
    with pytest.raises(InputError) as refused:
        load_sample(split, "s0")
    assert str(refused.value) == f"{split / 'mask' / 's0.png'}: a mask holds 0 and 255, or 0 and 1; this one holds {shown}"


def test_eval_scores_a_dataset_of_0_and_1_masks_as_stored(tmp_path, tiny_model, capsys):
    import rtd_edge.cli

    scores = []
    for value in (255, 1):
        write_split(tmp_path / str(value) / "test", n=2, mask_value=value, rng=np.random.default_rng(0))
        assert rtd_edge.cli.main(["eval", "--model", str(tiny_model), "--data", str(tmp_path / str(value)),
                                  "--json", str(tmp_path / f"{value}.json")]) == 0
        scores.append(json.loads((tmp_path / f"{value}.json").read_text()))
        del scores[-1]["data"]
    capsys.readouterr()
    assert scores[0] == scores[1] and scores[0]["model"]["recall"] > 0, scores
    grey = tmp_path / "128" / "test"
    write_split(grey, n=2, mask_value=128)
    assert rtd_edge.cli.main(["eval", "--model", str(tiny_model), "--data", str(grey.parent)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "s0.png: a mask holds 0 and 255, or 0 and 1; this one holds 0, 128" in err, err


def test_colour_mask(tmp_path):
    split = write_split(tmp_path / "s", n=1)
    mask = np.zeros((256, 256, 3), np.uint8)
    mask[0:10, 0:10, 2] = 255  # red in BGR
    cv2.imwrite(str(split / "mask" / "s0.png"), mask)
    assert load_sample(split, "s0")[2].sum() == 100


def test_unpaired_file_is_named(tmp_path):
    split = write_split(tmp_path / "s")
    (split / "current" / "s1.png").unlink()
    with pytest.raises(InputError, match=r"s1\.png: unpaired, no current/s1"):
        sample_names(split)


def test_missing_folders_and_sizes(tmp_path):
    with pytest.raises(InputError, match="split folder missing"):
        sample_names(tmp_path / "nope")
    split = write_split(tmp_path / "s", n=1)
    cv2.imwrite(str(split / "mask" / "s0.png"), np.zeros((128, 256), np.uint8))
    with pytest.raises(InputError, match=r"mask/s0\.png: is 256x128, expected 256x256"):
        load_sample(split, "s0")
    (split / "mask" / "s0.png").unlink()
    (split / "mask").rmdir()
    with pytest.raises(InputError, match="mask: folder missing"):
        sample_names(split)


def test_dataset_tensors(tmp_path):
    import torch

    from rtd_edge.data import RTDDataset

    split = write_split(tmp_path / "s")
    ds = RTDDataset(split)
    assert len(ds) == 3
    x, mask = ds[0]
    assert x.shape == (6, 256, 256) and x.dtype == torch.float32
    assert mask.shape == (256, 256) and mask.dtype == torch.int64
    goal, current, m = load_sample(split, "s0")
    assert np.array_equal(x[:3].numpy(), goal.transpose(2, 0, 1).astype(np.float32) / 128 - 1)
    assert np.array_equal(x[3:].numpy(), current.transpose(2, 0, 1).astype(np.float32) / 128 - 1)
    assert set(mask.unique().tolist()) == {0, 1} and np.array_equal(mask.numpy() == 1, m)


def test_augmentation_moves_images_and_mask_together(tmp_path):
    from rtd_edge.data import RTDDataset

    # The changed square is white in both images and everything else black: after any
    # flip and shift, the mask must still lie exactly on the bright pixels.
    split = tmp_path / "s"
    for folder in ("goal", "current", "mask"):
        (split / folder).mkdir(parents=True)
    square = np.zeros((256, 256), np.uint8)
    square[40:90, 20:70] = 255
    for folder in ("goal", "current"):
        cv2.imwrite(str(split / folder / "a.png"), cv2.merge([square] * 3))
    cv2.imwrite(str(split / "mask" / "a.png"), square)
    ds = RTDDataset(split, augment=True, seed=3)
    flipped = 0
    for epoch in range(8):
        ds.set_epoch(epoch)
        x, mask = ds[0]
        m = mask.numpy().astype(bool)
        for lane in (x[:3].numpy().mean(0), x[3:].numpy().mean(0)):
            assert lane[m].min() > lane[~m].max()
        flipped += m[:, 128:].any()
        assert 2000 < m.sum() <= 2500  # shifted, never scaled
    assert 0 < flipped < 8
    ds.set_epoch(0)
    assert np.array_equal(ds[0][0].numpy(), RTDDataset(split, augment=True, seed=3)[0][0].numpy())


def test_reader_does_not_import_torch():
    code = "import sys, rtd_edge.data; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
