"""The decision threshold (rtd_edge.evaluation.decision): a shift of the changed logit, folded into the classifier."""

import copy

import numpy as np
import pytest

torch = pytest.importorskip("torch")


@pytest.fixture(scope="module")
def settled_tiny():
    from helpers import tiny
    from rtd_edge.network import RTDNet, settle_batch_norms

    torch.manual_seed(0)
    return settle_batch_norms(RTDNet(tiny("paper")))


@pytest.mark.parametrize("shift", [0.5, -0.25, 1.75])
def test_a_shifted_model_calls_changed_where_the_margin_passes_minus_the_shift(settled_tiny, shift):
    from rtd_edge.evaluation.decision import shift_changed_logit

    x = torch.rand(2, 6, 64, 64) * 2 - 1
    with torch.no_grad():
        logits = settled_tiny(x)
        shifted = shift_changed_logit(copy.deepcopy(settled_tiny), shift)(x)
    margin = (logits[:, 1] - logits[:, 0]).numpy()
    assert np.abs(margin).max() > abs(shift)   # some pixels on either side of the moved threshold
    near = np.abs(margin + shift) < 1e-5       # float rounding of the bias decides these, not the rule
    np.testing.assert_array_equal(shifted.argmax(1).numpy()[~near], (margin > -shift)[~near])
    torch.testing.assert_close(shifted[:, 0], logits[:, 0])   # the background logit is untouched


def test_the_table_row_of_a_shift_is_what_the_shifted_model_measures_at_the_argmax(settled_tiny, toy_dataset):
    from rtd_edge.evaluation.decision import SHIFTS, choose_shift, shift_changed_logit, shift_table

    table = shift_table(settled_tiny, toy_dataset / "valid", progress=False)
    assert list(table) == list(SHIFTS) and 0.0 in table
    chosen = choose_shift(table)
    assert table[chosen]["miou"] == max(row["miou"] for row in table.values())
    shifted = shift_changed_logit(copy.deepcopy(settled_tiny), chosen)
    again = shift_table(shifted, toy_dataset / "valid", progress=False)[0.0]
    assert again["miou"] == pytest.approx(table[chosen]["miou"], abs=1e-6)
    assert again["f1"] == pytest.approx(table[chosen]["f1"], abs=1e-6)


def test_of_equal_shifts_the_one_nearest_the_argmax_is_chosen():
    from rtd_edge.evaluation.decision import choose_shift

    assert choose_shift({-0.5: {"miou": 40.0}, 0.25: {"miou": 41.0}, 0.75: {"miou": 41.0}}) == 0.25
    assert choose_shift({-0.25: {"miou": 41.0}, 0.0: {"miou": 41.0}, 0.25: {"miou": 41.0}}) == 0.0


def test_a_cap_keeps_the_choice_among_the_shifts_up_to_it():
    from rtd_edge.evaluation.decision import choose_shift

    table = {0.0: {"miou": 40.0}, 0.5: {"miou": 41.0}, 1.25: {"miou": 42.0}}
    assert choose_shift(table) == 1.25
    assert choose_shift(table, most=0.5) == 0.5
    with pytest.raises(ValueError, match="at most -1"):
        choose_shift(table, most=-1)


def test_the_ship_command_folds_the_shift_chosen_on_valid_into_a_float16_checkpoint(settled_tiny, toy_dataset,
                                                                                     tmp_path, capsys):
    import json

    from rtd_edge.evaluation.decision import main, shift_table
    from rtd_edge.network.checkpoint import load_checkpoint, save_checkpoint

    best = tmp_path / "best.pt"
    save_checkpoint(best, settled_tiny, meta={"run": "toy"})
    main([str(best), str(tmp_path / "ship.pt"), str(toy_dataset / "valid"), str(tmp_path / "decision.json"),
          "--at-most", "0.5"])
    decision = json.loads((tmp_path / "decision.json").read_text())
    allowed = {row["shift"]: row["miou"] for row in decision["table"] if row["shift"] <= 0.5}
    assert decision["shift"] == max(allowed, key=lambda s: (allowed[s], -abs(s))) and decision["at_most"] == 0.5
    assert "<- chosen" in capsys.readouterr().out
    shipped = load_checkpoint(tmp_path / "ship.pt")
    assert shipped.meta["run"] == "toy" and shipped.meta["decision_shift"]["shift"] == decision["shift"]
    assert shipped.state_dict["head.classifier.bias"].dtype == torch.float16
    table = shift_table(settled_tiny, toy_dataset / "valid", progress=False)
    assert decision["table"][0]["miou"] == pytest.approx(table[min(table)]["miou"])
