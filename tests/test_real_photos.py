"""The real-photo check (python -m rtd_edge.benchmarks.real_photos): its pairs, its table, its outputs."""

import json
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from rtd_edge.benchmarks import real_photos
from rtd_edge.benchmarks.photo_edits import (CASES, MOVED_CASES, PATCH_SIDE, WIDTH, camera_motion, load_photo,
                                             make_pair, moved_places)
from rtd_edge.errors import InputError


def test_one_photo_with_the_small_model(tmp_path, capsys):
    out, sheets = tmp_path / "r.json", tmp_path / "sheets"
    assert real_photos.main(["--photos", "china", "--models", "small", "--backend", "onnxruntime",
                             "--json", str(out), "--out", str(sheets)]) == 0
    printed = capsys.readouterr().out
    summary = [line for line in printed.split("\n\n")[1].splitlines()]
    assert summary[0].startswith("| case | small: photos with a region >= 100 px")
    assert "pixel difference: IoU" in summary[0]
    assert [line.split(" | ")[0][2:] for line in summary[2:]] == list(CASES)
    assert all(line.count("|") == summary[0].count("|") for line in summary)

    report = json.loads(out.read_text())
    assert report["ran_on"] == {"small": "onnxruntime float32"} and report["min_area"] == 100
    assert report["photos"]["china"]["size"][0] == WIDTH
    rows = {(r["case"], r["method"]): r for r in report["rows"]}
    assert set(rows) == {(case, method) for case in CASES for method in ("small", "pixel difference")}
    identical = rows["identical", "small"]   # computed: its figures are the model's, not checked here
    assert identical["regions"] >= 0 and 0 <= identical["changed_percent"] <= 100 and identical["iou"] is None
    assert rows["identical", "pixel difference"]["changed_percent"] == 0     # the same image: no difference
    assert all((r["iou"] is not None) == (r["case"] in MOVED_CASES) for r in report["rows"])
    assert all((r["found_where_cut"] is not None) == (r["found_where_pasted"] is not None) == (r["case"] in MOVED_CASES)
               for r in report["rows"])
    # the pasted square differs from what it covers (choose_move's pick): pixel difference sees it there
    assert rows["moved_patch", "pixel difference"]["found_where_pasted"] > 0.5
    places = printed.split("\n\n")[2].splitlines()
    assert places[0] == "| moved square: share of each place marked | small: where cut / where pasted |" \
        " pixel difference: where cut / where pasted |"
    assert [line.split(" | ")[0][2:] for line in places[2:]] == list(MOVED_CASES)

    sheet = cv2.imread(str(sheets / "china.png"))
    photo = load_photo("china")
    tile_height = round(photo.shape[0] * real_photos.SHEET_TILE_WIDTH / WIDTH)
    assert sheet.shape == (len(CASES) * tile_height, 5 * real_photos.SHEET_TILE_WIDTH, 3)  # goal .. pixel diff


@pytest.mark.parametrize("case", list(CASES))
def test_pairs_are_deterministic(case):
    photo = load_photo("flower")
    first, again = make_pair(photo, case), make_pair(photo, case)
    for a, b in zip(first, again):
        assert (a is None and b is None) or np.array_equal(a, b)


def test_a_moved_patch_changes_only_what_its_truth_marks():
    photo = load_photo("china")
    goal, current, truth = make_pair(photo, "moved_patch")
    assert truth.sum() == 2 * PATCH_SIDE * PATCH_SIDE          # two places, apart
    assert not (goal != current).any(axis=2)[~truth].any()
    swapped_goal, swapped_current, swapped_truth = make_pair(photo, "swapped")
    assert np.array_equal(swapped_goal, current) and np.array_equal(swapped_current, goal)
    assert np.array_equal(swapped_truth, truth)


def test_align_is_passed_where_detect_takes_it():
    class WithAlign:
        name = "with"

        def detect(self, goal, current, threshold=None, align=False):
            return SimpleNamespace(mask=np.full(current.shape[:2], align))

    class WithoutAlign:
        name = "without"

        def detect(self, goal, current, threshold=None):
            return SimpleNamespace(mask=np.zeros(current.shape[:2], bool))

    image = np.zeros((4, 4, 3), np.uint8)
    assert real_photos.model_masks(WithAlign(), align=True)(image, image).all()
    assert not real_photos.model_masks(WithAlign(), align=False)(image, image).any()
    with pytest.raises(InputError, match="takes no align"):
        real_photos.model_masks(WithoutAlign(), align=True)


@pytest.mark.parametrize("case", MOVED_CASES)
def test_the_two_places_make_the_truth(case):
    photo = load_photo("china")
    cut, pasted = moved_places(photo, case)
    goal, current, truth = make_pair(photo, case)
    assert np.array_equal(cut | pasted, truth) and not (cut & pasted).any()
    if case == "moved_patch_camera":
        assert np.array_equal((cut, pasted), [camera_motion(m, nearest=True) for m in moved_places(photo, "moved_patch")])
    else:   # the pasted square is the photo's own pixels from where it was cut, in whichever image was edited
        edited = current if case == "moved_patch" else goal
        assert np.array_equal(edited[pasted], photo[cut])
    assert moved_places(photo, "identical") is None
