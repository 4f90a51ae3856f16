"""Checkpoint files: our round trip, and every promised error for a bad file."""

import os
import pickle
import zipfile

import pytest
import torch

from reference_fixture import build_authors_state_dict
from rtd_edge.network.checkpoint import load_checkpoint, load_model, save_checkpoint
from rtd_edge.model.config import RTDConfig
from rtd_edge.errors import InputError
from rtd_edge.network import RTDNet


def small_config(**kw) -> RTDConfig:
    return RTDConfig(input_size=(64, 64), embed_dims=(16, 32, 40, 64), serial_depths=(1, 1, 1, 1),
                     fusion_dims=(16, 32, 40), bottleneck_dim=64, decoder_dims=(40, 32, 16, 16), **kw)


def test_round_trip_gives_identical_outputs(tmp_path):
    torch.manual_seed(0)
    model = RTDNet(small_config()).eval()
    path = tmp_path / "ours.pt"
    save_checkpoint(path, model, meta={"epoch": 3, "data": "sim_v1", "metrics": {"miou": 12.5}})
    loaded = load_model(path)
    assert loaded.cfg == model.cfg
    x = torch.randn(2, 6, 64, 64)
    with torch.no_grad():
        assert torch.equal(model(x), loaded(x))
    assert load_checkpoint(path).meta["metrics"]["miou"] == 12.5


def test_half_precision_checkpoint_loads_as_float32(tmp_path):
    model = RTDNet(small_config()).eval()
    path = tmp_path / "half.pt"
    save_checkpoint(path, model, half=True)
    loaded = load_model(path)
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
    x = torch.randn(1, 6, 64, 64)
    with torch.no_grad():
        assert torch.allclose(model(x), loaded(x), atol=5e-2)


def test_save_leaves_no_temporary_files(tmp_path):
    save_checkpoint(tmp_path / "a.pt", RTDNet(small_config()))
    assert sorted(os.listdir(tmp_path)) == ["a.pt"]


def test_failed_save_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "a.pt"
    path.write_bytes(b"old")

    def broken_save(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError):
        save_checkpoint(path, RTDNet(small_config()))
    assert path.read_bytes() == b"old"
    assert sorted(os.listdir(tmp_path)) == ["a.pt"]


def write_state(tmp_path, state, name="bad.pth"):
    path = tmp_path / name
    torch.save(state, path)
    return path


def test_missing_key_is_named(tmp_path):
    state = build_authors_state_dict()
    del state["coat.down4.weight"]
    with pytest.raises(InputError, match=r"missing key 'coat\.down4\.weight'"):
        load_model(write_state(tmp_path, state))


def test_unexpected_key_is_named(tmp_path):
    state = build_authors_state_dict()
    state["coat.extra.weight"] = torch.zeros(3)
    with pytest.raises(InputError, match=r"unexpected key 'coat\.extra\.weight'"):
        load_model(write_state(tmp_path, state))


def test_misshaped_key_is_named(tmp_path):
    state = build_authors_state_dict()
    state["classifier.weight"] = torch.zeros(3, 32, 1, 1)
    with pytest.raises(InputError, match=r"'classifier\.weight' has shape \[3, 32, 1, 1\]"):
        load_model(write_state(tmp_path, state))


def test_differing_aliases_are_refused(tmp_path):
    state = build_authors_state_dict()
    key = "coat.enc1_serial.serial_blocks1.1.cpe.proj.bias"
    state[key] = state[key] + 1
    with pytest.raises(InputError, match="aliased key"):
        load_model(write_state(tmp_path, state))


def test_our_checkpoint_of_other_shape_is_refused(tmp_path):
    path = tmp_path / "ours.pt"
    save_checkpoint(path, RTDNet(small_config()))
    payload = torch.load(path, weights_only=True)
    payload["config"] = RTDConfig().to_dict()          # weights of a small net, config of the paper's
    torch.save(payload, path)
    with pytest.raises(InputError, match="has shape"):
        load_model(path)


@pytest.mark.parametrize("content", [b"", b"this is not a checkpoint\n", b"\x80\x02}q\x00."[:3]])
def test_not_a_checkpoint(tmp_path, content):
    path = tmp_path / "junk.pt"
    path.write_bytes(content)
    with pytest.raises(InputError, match="junk.pt"):
        load_model(path)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="no such checkpoint"):
        load_model(tmp_path / "nope.pt")


class Exploit:
    """Unpickling this would call os.system; weights_only loading must refuse it."""

    def __reduce__(self):
        return (os.system, (f"touch {Exploit.marker}",))


def test_hostile_pickle_is_refused_and_runs_nothing(tmp_path):
    Exploit.marker = tmp_path / "pwned"
    path = tmp_path / "hostile.pth"
    with open(path, "wb") as f:
        pickle.dump({"weights": Exploit()}, f)
    with pytest.raises(InputError, match="refused"):
        load_model(path)
    assert not Exploit.marker.exists()


def test_hostile_pickle_inside_torch_zip_is_refused(tmp_path):
    Exploit.marker = tmp_path / "pwned2"
    path = tmp_path / "hostile.pt"
    torch.save({"format": "x", "payload": Exploit()}, path)
    with pytest.raises(InputError, match="refused"):
        load_model(path)
    assert not Exploit.marker.exists()


def test_a_deflated_archive_is_refused_before_anything_is_inflated(tmp_path, monkeypatch):
    """torch.save's records re-packed deflated: 64 MiB of zeros in a file of a few hundred KiB."""
    saved = tmp_path / "saved.pt"
    torch.save({"state_dict": {"big": torch.zeros(16 << 20)}}, saved)
    bomb = tmp_path / "bomb.pt"
    with zipfile.ZipFile(saved) as source, zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as packed:
        for record in source.infolist():
            packed.writestr(record.filename, source.read(record))
    assert bomb.stat().st_size < 1 << 20
    monkeypatch.setattr(torch, "load", lambda *a, **k: pytest.fail("torch.load was reached"))
    monkeypatch.setattr(zipfile.ZipFile, "testzip", lambda self: pytest.fail("the records were inflated"))
    with pytest.raises(InputError, match=r"bomb.pt: refused: its records inflate to 64 MiB from a \d+ KiB file"):
        load_model(bomb)


def test_a_saved_checkpoint_is_well_within_the_inflation_bound(tmp_path):
    path = tmp_path / "ok.pt"
    save_checkpoint(path, RTDNet(RTDConfig()).eval())
    with zipfile.ZipFile(path) as archive:
        assert sum(r.file_size for r in archive.infolist()) <= path.stat().st_size
    load_model(path)


def test_a_json_file_is_not_called_pickled_code(tmp_path):
    path = tmp_path / "config.pt"
    path.write_text('{"lr": 0.001}')
    with pytest.raises(InputError, match=r"config.pt: is not a PyTorch checkpoint \(neither torch.save's archive"):
        load_model(path)


def test_a_protocol_4_pickle_says_so_without_torch_warnings(tmp_path, recwarn):
    path = tmp_path / "p4.pt"
    path.write_bytes(pickle.dumps({"state_dict": {}}, protocol=4))
    with pytest.raises(InputError, match="refused: a pickle of protocol 4, which torch's weights-only loader cannot check"):
        load_model(path)
    assert not [w for w in recwarn if "pickle protocol" in str(w.message)]
