"""The contract: our network computes what the authors' code computes, from their checkpoint."""

import numpy as np
import pytest
import torch

from reference_fixture import EXPECTED_LOGITS, build_authors_state_dict, fixture_input
from rtd_edge.network.checkpoint import load_model

TOLERANCE = 1e-4


@pytest.fixture(scope="module")
def fixture_logits(authors_checkpoint):
    model = load_model(authors_checkpoint)
    with torch.no_grad():
        return model(torch.from_numpy(fixture_input())).numpy()


def test_logits_match_reference(fixture_logits):
    expected = np.load(EXPECTED_LOGITS)
    assert fixture_logits.shape == expected.shape == (1, 2, 256, 256)
    assert np.abs(fixture_logits - expected).max() <= TOLERANCE


def test_mask_matches_reference(fixture_logits):
    expected = np.load(EXPECTED_LOGITS)
    assert np.array_equal(fixture_logits.argmax(1), expected.argmax(1))


def test_dataparallel_prefix_loads(tmp_path):
    state = {f"module.{k}": v for k, v in build_authors_state_dict().items()}
    path = tmp_path / "dp.pth"
    torch.save(state, path)
    model = load_model(path)
    with torch.no_grad():
        logits = model(torch.from_numpy(fixture_input())).numpy()
    assert np.abs(logits - np.load(EXPECTED_LOGITS)).max() <= TOLERANCE


def test_loaded_model_is_in_eval_mode(authors_checkpoint):
    model = load_model(authors_checkpoint)
    assert not any(m.training for m in model.modules())
