"""Bad input to every command: exit 2 (usage, input) or 1 (runtime), one line naming the problem, no traceback."""

import pickle

import pytest
import torch

import rtd_edge.cli


def run(capsys, *args):
    code = rtd_edge.cli.main([str(a) for a in args])
    err = capsys.readouterr().err.strip().splitlines()
    return code, err


class Exploit:
    def __reduce__(self):
        return (print, ("pwned",))


@pytest.fixture
def files(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("hello\n")
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    hostile = tmp_path / "hostile.pth"
    with open(hostile, "wb") as f:
        pickle.dump({"x": Exploit()}, f)
    other_arch = tmp_path / "other.pth"
    torch.save({"backbone.conv1.weight": torch.zeros(8, 3, 3, 3)}, other_arch)
    not_onnx = tmp_path / "model.onnx"
    not_onnx.write_bytes(b"\x00\x01garbage")
    empty_dir = tmp_path / "empty_dir"
    empty_dir.mkdir()
    return {"text": text, "empty": empty, "empty_dir": empty_dir, "hostile": hostile, "other": other_arch, "not_onnx": not_onnx,
            "missing": tmp_path / "missing.pt", "dir": tmp_path}


CASES = [
    ("info missing", lambda f: ["info", f["missing"]], 2, "no such model file"),
    ("info empty", lambda f: ["info", f["empty"]], 2, "empty file"),
    ("info text", lambda f: ["info", f["text"]], 2, "is neither an ONNX model nor a PyTorch checkpoint"),
    ("info hostile", lambda f: ["info", f["hostile"]], 2, "refused"),
    ("info other architecture", lambda f: ["info", f["other"]], 2, "missing key"),
    ("export hostile", lambda f: ["export", f["hostile"], "-o", f["dir"] / "m.onnx"], 2, "refused"),
    ("export other architecture", lambda f: ["export", f["other"], "-o", f["dir"] / "m.onnx"], 2, "missing key"),
    ("export into a missing folder", lambda f: ["export", f["other"], "-o", f["dir"] / "no" / "m.onnx"], 2,
     "does not exist"),
    ("export onto its input", lambda f: ["export", f["other"], "-o", f["other"]], 2, "overwrite"),
    ("bench not onnx", lambda f: ["bench", "--model", f["not_onnx"], "--runs", "1"], 2, "neither an ONNX model"),
    ("bench hostile", lambda f: ["bench", "--model", f["hostile"], "--runs", "1"], 2, "refused"),
    ("eval not onnx", lambda f: ["eval", "--model", f["not_onnx"], "--data", f["dir"]], 2, "neither an ONNX model"),
    ("eval no split", lambda f: ["eval", "--model", f["not_onnx"], "--data", f["dir"], "--split", "x"], 2, ""),
    ("train missing data", lambda f: ["train", "--data", f["missing"], "--out", f["dir"] / "r"], 2, "no such"),
    ("train bad batch", lambda f: ["train", "--data", f["dir"], "--out", f["dir"] / "r", "--batch-size", "0"], 2,
     "at least 1"),
    ("train no splits", lambda f: ["train", "--data", f["empty_dir"], "--out", f["dir"] / "r"], 2, "no 'train' split"),
    ("make-dataset onto a file", lambda f: ["make-dataset", "-o", f["text"], "--train", "1", "--valid", "0", "--test", "0"],
     2, "notes.txt"),
    ("make-dataset negative count", lambda f: ["make-dataset", "-o", f["dir"] / "d", "--train", "-1"], 2, ""),
]


@pytest.mark.parametrize("name,argv,code,message", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line(files, capsys, name, argv, code, message):
    got, err = run(capsys, *argv(files))
    assert got == code, err
    assert len(err) == 1 and "Traceback" not in err[0], err
    assert err[0].startswith(f"rtd-edge {argv(files)[0]}: error: "), err
    assert message in err[0]
