"""Long and concurrent use: threads, repeatability, flat memory over many pairs; fuzzed inputs."""

import json
import threading
from pathlib import Path

import cv2
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import rtd_edge.cli
from rtd_edge.data import load_sample
from rtd_edge.errors import InputError
from rtd_edge.runtime import open_detector, outputs
from rtd_edge.runtime.images import load_image, preprocess, read_image
from rtd_edge.model.contract import REFERENCE, read_model_info


def random_pair(seed: int):
    rng = np.random.default_rng(seed)
    goal = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
    current = goal.copy()
    x, y = rng.integers(0, 200, 2)
    current[y:y + 40, x:x + 40] = 255
    return goal, current


def test_one_detector_from_many_threads_matches_serial_use(tiny_model):
    detector = open_detector(tiny_model, threads=1, backend="onnxruntime")
    pairs = [random_pair(i) for i in range(16)]
    serial = [detector.detect(g, c).mask for g, c in pairs]
    concurrent = [None] * len(pairs)

    def work(i):
        concurrent[i] = detector.detect(*pairs[i]).mask

    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(pairs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(np.array_equal(a, b) for a, b in zip(serial, concurrent))


def test_same_input_gives_the_same_bytes(tiny_model, tmp_path):
    goal, current = random_pair(7)
    cv2.imwrite(str(tmp_path / "goal.png"), goal)
    cv2.imwrite(str(tmp_path / "cur.png"), current)
    runs = []
    for i in range(2):
        out = tmp_path / f"run{i}"
        out.mkdir()
        assert rtd_edge.cli.main(["infer", str(tmp_path / "goal.png"), str(tmp_path / "cur.png"), "--model",
                                  str(tiny_model), "-o", str(out / "m.png"), "--probs", str(out / "p.npy"),
                                  "--overlay", str(out / "o.png"), "--json", str(out / "r.json")]) == 0
        regions = json.loads((out / "r.json").read_text())["regions"]
        runs.append(((out / "m.png").read_bytes(), (out / "p.npy").read_bytes(), (out / "o.png").read_bytes(),
                     regions))
    assert runs[0] == runs[1]


def resident_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def test_folder_mode_memory_stays_flat_over_500_pairs(tiny_model, tmp_path, monkeypatch, capsys):
    goals, currents, masks = tmp_path / "goal", tmp_path / "cur", tmp_path / "masks"
    goals.mkdir(), currents.mkdir()
    for i in range(500):
        goal, current = random_pair(i)
        cv2.imwrite(str(goals / f"{i:04d}.png"), goal)
        cv2.imwrite(str(currents / f"{i:04d}.png"), current)
    rss, save_mask = {}, outputs.save_mask

    def measuring_save_mask(path, mask):
        save_mask(path, mask)
        done = len(rss.setdefault("calls", [])) + 1
        rss["calls"].append(done)
        if done in (50, 500):
            rss[done] = resident_mb()

    monkeypatch.setattr(outputs, "save_mask", measuring_save_mask)
    assert rtd_edge.cli.main(["infer", str(goals), str(currents), "--model", str(tiny_model), "-o", str(masks)]) == 0
    growth = rss[500] - rss[50]
    print(f"resident memory after pair 50: {rss[50]:.1f} MB, after pair 500: {rss[500]:.1f} MB")
    assert len(list(masks.iterdir())) == 500
    assert growth < 50, f"grew by {growth:.1f} MB"


# --- fuzzing ---------------------------------------------------------------------------------------

FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@FUZZ
@given(height=st.integers(1, 300), width=st.integers(1, 300), channels=st.sampled_from([None, 1, 2, 3, 4, 5]),
       dtype=st.sampled_from([np.uint8, np.uint16, np.int32, np.float32, np.float64, bool]))
def test_any_array_preprocesses_or_is_refused(height, width, channels, dtype):
    shape = (height, width) if channels is None else (height, width, channels)
    array = (np.random.default_rng(0).random(shape) * 200).astype(dtype)
    try:
        x = preprocess(load_image(array, "fuzz"), REFERENCE)
    except InputError as err:
        assert "\n" not in str(err)
        return
    assert x.shape == (1, 3, 256, 256) and x.dtype == np.float32 and np.isfinite(x).all()


@FUZZ
@given(data=st.binary(max_size=2048), keep_png_header=st.booleans())
def test_corrupt_files_are_refused_in_one_line(tmp_path, data, keep_png_header):
    path = tmp_path / "fuzz.png"
    path.write_bytes((b"\x89PNG\r\n\x1a\n" if keep_png_header else b"") + data)
    try:
        image = read_image(path)
    except InputError as err:
        assert str(path) in str(err) and "\n" not in str(err)
        return
    assert image.size > 0


META_KEYS = ["format", "inputs", "output", "input_size", "color_order", "normalization", "changed_class"]


class Arg:
    def __init__(self, name, shape):
        self.name, self.shape, self.type = name, shape, "tensor(float)"


@FUZZ
@given(meta=st.dictionaries(st.sampled_from(["rtd_edge." + k for k in META_KEYS]),
                            st.one_of(st.text(max_size=20), st.sampled_from(
                                ['["goal", "current"]', "logits", "[256, 256]", "BGR", "1",
                                 '{"scale": 0.0078125, "offset": -1.0}', "[0, -3]", "null", "{}"]))))
def test_model_metadata_parses_or_is_refused(meta):
    inputs = [Arg("goal", [1, 3, 256, 256]), Arg("current", [1, 3, 256, 256])]
    try:
        info = read_model_info("fuzz.onnx", meta, inputs, [Arg("logits", [1, 2, 256, 256])])
    except InputError as err:
        assert str(err).startswith("fuzz.onnx: ") and "\n" not in str(err)
        return
    assert info.input_size[0] > 0 and info.color_order in ("BGR", "RGB")


@FUZZ
@given(mask_value=st.integers(0, 255), size=st.sampled_from([(256, 256), (255, 256), (10, 10)]),
       channels=st.sampled_from([1, 3, 4]), corrupt=st.booleans())
def test_dataset_loader_reads_or_refuses(tmp_path, mask_value, size, channels, corrupt):
    split = tmp_path / f"split{mask_value}{size}{channels}{corrupt}"
    for folder in ("goal", "current", "mask"):
        (split / folder).mkdir(parents=True)
    image = np.full((256, 256, 3), 100, np.uint8)
    cv2.imwrite(str(split / "goal" / "a.png"), image)
    cv2.imwrite(str(split / "current" / "a.png"), image)
    mask = np.full((*size, channels) if channels > 1 else size, mask_value, np.uint8)
    if corrupt:
        (split / "mask" / "a.png").write_bytes(b"not a png")
    else:
        cv2.imwrite(str(split / "mask" / "a.png"), mask)
    try:
        goal, current, m = load_sample(split, "a")
    except InputError as err:
        assert "a.png" in str(err) and "\n" not in str(err)
        return
    assert m.dtype == bool and m.shape == (256, 256) and bool(m.all()) == (mask_value in (1, 255))
    assert mask_value in (0, 1, 255)   # any other is no mask: refused above
