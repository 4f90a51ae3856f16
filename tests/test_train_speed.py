"""The training-speed benchmark times the training code's own step and writes its JSON; its
baseline's depthwise convs follow autocast, as the code's did before DepthwiseConv2d."""

import copy
import json

import pytest
import torch

from rtd_edge.benchmarks import train_speed
from rtd_edge.network.complexity import count_macs
from rtd_edge.network.attention import DepthwiseConv2d


pytestmark = pytest.mark.slow   # the slow tier: pytest --slow, scripts/test.sh

def test_the_benchmark_writes_one_row_per_size_and_configuration(tmp_path):
    out = tmp_path / "speed.json"
    assert train_speed.main(["--sizes", "32", "--batch", "2", "--blocks", "2", "--steps", "1",
                             "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["results"]
    assert [(r["size"], r["configuration"]) for r in rows] == [(32, c) for c in train_speed.CONFIGURATIONS]
    for r in rows:
        assert r["batch"] == 2 and r["threads"] == 2 and r["ms_per_sample"] > 0
        assert len(r["blocks_ms_per_sample"]) == 2
        assert r["heap_kept"] == train_speed.CONFIGURATIONS[r["configuration"]][2]
        assert r["gflop_per_sample"] > 0 and r["matmul_gflops"] > 0
        # each of the three figures is rounded (to 0.01 GFLOP, 0.1 GFLOPS and 0.1 ms)
        assert r["floor_ms_per_sample"] == pytest.approx(r["gflop_per_sample"] / r["matmul_gflops"] * 1000, abs=0.15)


def test_the_floor_counts_three_times_the_multiply_adds_that_info_reports():
    model = train_speed.Configuration("cpu", 64, 1).model.eval()
    forward_flops = 2 * count_macs(model, (64, 64))["total"]
    assert train_speed.training_gflop_per_sample(64) == pytest.approx(3 * forward_flops / 1e9)


def test_the_baseline_differs_from_the_current_code_in_its_depthwise_precision_and_heap():
    baseline, current = (train_speed.Configuration(name, 32, 2) for name in ("baseline", "paper"))
    depthwise = lambda c: {type(m) for m in c.model.modules() if isinstance(m, DepthwiseConv2d)}  # noqa: E731
    assert depthwise(baseline) == {train_speed.AutocastDepthwiseConv2d} and depthwise(current) == {DepthwiseConv2d}
    assert (baseline.keep_heap, current.keep_heap) == (False, True)
    assert baseline.model.cfg == current.model.cfg


def test_cpu_returned_differs_from_cpu_only_in_its_heap():
    returned, current = (train_speed.Configuration(name, 32, 2) for name in ("cpu-returned", "cpu"))
    assert (returned.keep_heap, current.keep_heap) == (False, True)
    assert returned.model.cfg == current.model.cfg
    assert [type(m) for m in returned.model.modules()] == [type(m) for m in current.model.modules()]


def test_the_baselines_depthwise_convs_follow_autocast_and_are_the_same_conv_outside_it():
    torch.manual_seed(0)
    conv = DepthwiseConv2d(8, 8, 3, 1, 1, groups=8)
    replay = train_speed.plain_autocast_depthwise(copy.deepcopy(conv))
    assert type(replay) is train_speed.AutocastDepthwiseConv2d and type(conv) is DepthwiseConv2d
    x = torch.randn(2, 8, 6, 6)
    with torch.no_grad():
        assert torch.equal(replay(x), conv(x))
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert replay(x).dtype == torch.bfloat16 and conv(x).dtype == torch.float32
