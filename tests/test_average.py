"""rtd-edge average (rtd_edge/training/averaging.py): the weighted mean of checkpoints of one network."""

import pytest

torch = pytest.importorskip("torch")


def _run(*args):
    import rtd_edge.cli

    return rtd_edge.cli.main(["average", *map(str, args)])


def _tiny_checkpoint(path, seed, variant="paper", **meta):
    from helpers import tiny
    from rtd_edge.network import RTDNet, settle_batch_norms
    from rtd_edge.network.checkpoint import save_checkpoint

    torch.manual_seed(seed)
    network = settle_batch_norms(RTDNet(tiny(variant)))
    for module in network.modules():   # BatchNorm statistics of their own, so that they average too
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-1, 1)
            module.running_var.uniform_(0.5, 2)
            module.num_batches_tracked.fill_(seed + 1)
    save_checkpoint(path, network, meta={"variant": variant, **meta})
    return network.state_dict()


def test_the_average_is_the_weighted_mean_of_the_float_tensors_and_keeps_the_first_counters(tmp_path, capsys):
    from rtd_edge.network.checkpoint import load_checkpoint, load_model

    a = _tiny_checkpoint(tmp_path / "a.pt", 0)
    b = _tiny_checkpoint(tmp_path / "b.pt", 1, decision_shift={"shift": 0.5})
    assert _run(tmp_path / "a.pt", tmp_path / "b.pt", "--weights", 3, 1, "-o", tmp_path / "soup.pt") == 0
    assert "soup.pt: the mean of" in capsys.readouterr().out
    soup = load_checkpoint(tmp_path / "soup.pt")
    floats = [k for k in a if a[k].is_floating_point()]
    assert any(k.endswith("running_var") for k in floats) and any(not torch.equal(a[k], b[k]) for k in floats)
    for key, value in soup.state_dict.items():
        if value.is_floating_point():
            torch.testing.assert_close(value, 0.75 * a[key] + 0.25 * b[key], rtol=0, atol=1e-6)
        else:
            assert torch.equal(value, a[key]), key
    assert soup.meta["variant"] == "paper"
    assert [x["share"] for x in soup.meta["averaged"]] == [0.75, 0.25]
    assert "decision_shift" not in soup.meta["averaged"][0] and soup.meta["averaged"][1]["decision_shift"] == 0.5
    load_model(tmp_path / "soup.pt")   # a checkpoint like any other


def test_equal_weights_by_default_and_a_network_averaged_with_itself_is_itself(tmp_path):
    from rtd_edge.network.checkpoint import load_model

    _tiny_checkpoint(tmp_path / "a.pt", 0)
    assert _run(tmp_path / "a.pt", tmp_path / "a.pt", "-o", tmp_path / "same.pt") == 0
    x = torch.rand(1, 6, 64, 64) * 2 - 1
    with torch.no_grad():
        torch.testing.assert_close(load_model(tmp_path / "same.pt")(x), load_model(tmp_path / "a.pt")(x),
                                   rtol=0, atol=1e-6)


@pytest.mark.parametrize("case, message", [
    ("one", "averaging needs two checkpoints or more, got 1"),
    ("other network", "another network than"),
    ("weights count", "--weights: 1 given for 2 checkpoints"),
    ("negative weight", "--weights: each must be a positive finite number, got -1.0"),
    ("nan weight", "--weights: each must be a positive finite number, got nan"),
    ("huge weights", "--weights: their sum is not a finite number (inf)"),
    ("onto an input", "is an input"),
    ("extra tensor", "its tensors are not"),
])
def test_bad_averages_are_refused_in_one_line_and_write_nothing(tmp_path, capsys, case, message):
    _tiny_checkpoint(tmp_path / "a.pt", 0)
    _tiny_checkpoint(tmp_path / "b.pt", 1)
    _tiny_checkpoint(tmp_path / "c.pt", 2, variant="no-ca")
    out = tmp_path / "soup.pt"
    args = {"one": ["a.pt"], "other network": ["a.pt", "c.pt"], "weights count": ["a.pt", "b.pt", "--weights", 1],
            "negative weight": ["a.pt", "b.pt", "--weights", 1, -1], "nan weight": ["a.pt", "b.pt", "--weights", 1, "nan"],
            "huge weights": ["a.pt", "b.pt", "--weights", "1e308", "1e308"],
            "onto an input": ["a.pt", "b.pt"], "extra tensor": ["a.pt", "b.pt"]}[case]
    if case == "onto an input":
        out = tmp_path / "b.pt"
    if case == "extra tensor":   # the same config, one tensor more than the network has
        payload = torch.load(tmp_path / "b.pt", weights_only=True)
        payload["state_dict"]["extra.weight"] = torch.zeros(2)
        torch.save(payload, tmp_path / "b.pt")
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    code = _run(*[tmp_path / a if str(a).endswith(".pt") else a for a in args], "-o", out)
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_without_torch_it_says_what_to_install(torch_blocked_env, tmp_path):
    import subprocess
    import sys

    folder = tmp_path / "work"
    folder.mkdir()
    (folder / "a.pt").write_bytes(b"x")
    run = subprocess.run([sys.executable, "-m", "rtd_edge", "average", "a.pt", "a.pt", "-o", "soup.pt"], cwd=folder,
                         env=torch_blocked_env, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2, run.stderr
    assert run.stderr.strip() == ("rtd-edge average: error: 'average' needs PyTorch: install the [train] or [export] "
                                  "extra (pip install 'rtd-edge[train]')")
    assert sorted(p.name for p in folder.iterdir()) == ["a.pt"]
