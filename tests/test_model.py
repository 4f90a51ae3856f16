"""The network's parts: the correlation against its definition, the ablations, one training step,
the depthwise convs' precision under autocast."""

import dataclasses

import pytest
import torch

from helpers import tiny
from rtd_edge.model.config import VARIANTS, RTDConfig
from rtd_edge.training.losses import rtd_loss, soft_dice_loss
from rtd_edge.network import RTDNet, build_network
from rtd_edge.network.attention import DepthwiseConv2d
from rtd_edge.network.correlation import Correlation


def correlation_by_definition(a, b, radius, stride):
    """out[(j+R)*D + (i+R), y, x] = mean_c a[c, y, x] * b[c, y + s*j, x + s*i], zero outside."""
    B, C, H, W = a.shape
    D = 2 * radius + 1
    out = torch.zeros(B, D * D, H, W, dtype=a.dtype)
    for j in range(-radius, radius + 1):
        for i in range(-radius, radius + 1):
            for y in range(H):
                for x in range(W):
                    yy, xx = y + stride * j, x + stride * i
                    if 0 <= yy < H and 0 <= xx < W:
                        out[:, (j + radius) * D + (i + radius), y, x] = (a[:, :, y, x] * b[:, :, yy, xx]).sum(1) / C
    return out


@pytest.mark.parametrize("size", [(8, 8), (5, 7)])
def test_correlation_matches_definition(size):
    torch.manual_seed(0)
    a, b = torch.randn(2, 6, *size, dtype=torch.float64), torch.randn(2, 6, *size, dtype=torch.float64)
    corr = Correlation(max_displacement=6, stride=2, negative_slope=0.1)
    expected = torch.nn.functional.leaky_relu(correlation_by_definition(a, b, 3, 2), 0.1)
    assert torch.allclose(corr(a, b), expected, atol=1e-12)


def test_correlation_of_paper_size_has_441_channels():
    a = torch.randn(1, 16, 8, 8)
    assert Correlation()(a, a).shape == (1, 441, 8, 8)


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_variant_runs_forward_and_backward(variant):
    torch.manual_seed(0)
    model = build_network(tiny(variant))
    x = torch.randn(2, 6, 64, 64)
    target = (torch.rand(2, 64, 64) > 0.8).long()
    logits = model(x)
    assert logits.shape == (2, 2, 64, 64)
    rtd_loss(logits, target).backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)


def test_variants_differ_in_structure():
    names = {v: set(build_network(tiny(v)).state_dict()) for v in VARIANTS}
    assert not any("cross_attention" in k for k in names["no-ca"])
    assert any("self_attention" in k for k in names["ca-sa"])
    assert any("bn1" in k for k in names["resblock"]) and not any("bn1" in k for k in names["paper"])
    assert any(".detail." in k for k in names["small"]) and not any(".detail." in k for k in names["paper"])


def test_a_detail_path_needs_a_patch_size_of_its_stride():
    with pytest.raises(ValueError, match="detail_dim 8 needs a patch_size that is a multiple of 4"):
        RTDConfig(detail_dim=8, patch_size=2)


@pytest.mark.parametrize("shape, factor", [((1, 2, 64, 64), 4), ((2, 3, 5, 9), 2), ((1, 1, 7, 3), 8)])
def test_upsampling_by_products_is_bilinear_upsampling(shape, factor):
    from rtd_edge.network.decoder import upsample, upsample_by_products

    x = torch.randn(shape)
    assert torch.allclose(upsample_by_products(x, factor), upsample(x, factor), atol=1e-5)
    assert upsample_by_products(x, 1) is x


def test_the_head_stride_moves_the_head_not_its_weights():
    """The same weights at head_stride 1 and 4: logits of the same shape, the mask nearly the same."""
    full = RTDNet(dataclasses.replace(tiny("small"), head_stride=1)).eval()
    strided = RTDNet(tiny("small")).eval()
    assert strided.cfg.head_stride == 4
    strided.load_state_dict(full.state_dict())
    x = torch.randn(1, 6, 64, 64)
    with torch.no_grad():
        a, b = full(x), strided(x)
    assert a.shape == b.shape == (1, 2, 64, 64)
    assert not torch.equal(a, b)    # the head's nonlinearity now comes before the upsampling
    with pytest.raises(ValueError, match="head_stride 3 must divide 4"):
        dataclasses.replace(tiny("small"), head_stride=3)


def test_unknown_variant_is_refused():
    with pytest.raises(ValueError, match="unknown variant"):
        RTDConfig.for_variant("transformer-xl")


def test_one_optimiser_step_lowers_the_loss():
    torch.manual_seed(0)
    model = RTDNet(tiny("paper")).train()
    x = torch.randn(4, 6, 64, 64)
    target = torch.zeros(4, 64, 64, dtype=torch.long)
    target[:, 16:40, 20:44] = 1
    opt = torch.optim.Adam(model.parameters(), lr=1e-3, betas=(0.5, 0.999))
    model.eval()  # no dropout, so the two losses differ only by the step
    before = rtd_loss(model(x), target)
    opt.zero_grad()
    before.backward()
    opt.step()
    with torch.no_grad():
        after = rtd_loss(model(x), target)
    assert after < before


def test_soft_dice_by_hand():
    logits = torch.tensor([[[[0.0, 0.0]], [[0.0, 0.0]]]])      # p = 0.5 everywhere, [1, 2, 1, 2]
    target = torch.tensor([[[0, 1]]])
    # class 0: 2 * 0.5 / (1 + 1) = 0.5; class 1 likewise; loss = 1 - 0.5
    assert soft_dice_loss(logits, target).item() == pytest.approx(0.5, abs=1e-6)


def test_soft_dice_per_sample_counts_a_small_target_as_much_as_a_large_one():
    """Sample 0: a 1-pixel target, missed; sample 1: a 15-pixel target, 14 of its pixels found. Over the batch
    the miss is 2 pixels of 16 changed; per sample, sample 0's change-class Dice is 0, as its IoU is."""
    target = torch.zeros(2, 4, 4, dtype=torch.long)
    target[0, 0, 0] = 1
    target[1].view(-1)[:15] = 1
    found = target.clone()
    found[0, 0, 0] = 0
    found[1].view(-1)[14] = 0
    logits = torch.stack([1 - found, found], 1).float() * 40    # certain: p in {0, 1}
    per_sample = soft_dice_loss(logits, target, "sample").item()
    each = [soft_dice_loss(logits[i:i + 1], target[i:i + 1], "batch").item() for i in range(2)]
    assert per_sample == pytest.approx(sum(each) / 2, abs=1e-6)    # the mean of the samples' own Dice losses
    assert each[0] == pytest.approx(1 - (0 + 30 / 31) / 2, abs=1e-6)
    # over the batch: class 1 2*14/(14+16), class 0 2*16/(18+16)
    assert soft_dice_loss(logits, target, "batch").item() == pytest.approx(1 - (28 / 30 + 32 / 34) / 2, abs=1e-6)
    assert rtd_loss(logits, target, "sample") > rtd_loss(logits, target) + 0.25


def test_depthwise_convs_compute_in_float32_under_bfloat16_autocast():
    torch.manual_seed(0)
    conv = DepthwiseConv2d(8, 8, 3, 1, 1, groups=8)
    x = torch.randn(2, 8, 6, 6)
    with torch.no_grad():
        plain = conv(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            from_float, from_bfloat16 = conv(x), conv(x.bfloat16())
    assert from_float.dtype == torch.float32 and torch.equal(from_float, plain)
    assert from_bfloat16.dtype == torch.float32 and torch.equal(from_bfloat16, conv(x.bfloat16().float()))


def test_config_json_round_trip():
    cfg = RTDConfig.for_variant("ca-sa")
    assert RTDConfig.from_dict(__import__("json").loads(cfg.to_json())) == cfg


def test_inference_rewrites_are_exact(monkeypatch):
    from rtd_edge.network import inference

    # Merge the heads of the stages up to 32 channels only, so both attention paths run.
    monkeypatch.setattr(inference, "MERGE_HEADS_MAX_DIM", 32)
    torch.manual_seed(0)
    model = RTDNet(tiny("paper")).eval()
    fused = inference.fuse(model)
    crpe = fused.encoder_goal.stages[0].blocks[0].attn.crpe
    assert len(crpe.conv_list) == 1 and crpe.conv_list[0].kernel_size == (7, 7)
    stages = fused.encoder_goal.stages
    assert stages[1].blocks[0].attn.heads_merged                  # 32 channels: one product
    assert not stages[3].blocks[0].attn.heads_merged              # 64 channels: per head
    assert all(len(s.blocks[0].attn.qkv_split) == 3 for s in stages)  # q, k, v as three Linear layers
    x = torch.randn(2, 6, 64, 64)
    with torch.no_grad():
        assert torch.allclose(fused(x), model(x), atol=1e-5)
    assert len(model.encoder_goal.stages[0].blocks[0].attn.crpe.conv_list) == 3   # the original is untouched


@pytest.mark.parametrize("variant", ["paper", "small"])
def test_unfuse_gives_back_the_network_as_trained(variant, monkeypatch):
    """A bundle's weights are the fused network's: unfuse must undo every rewrite exactly."""
    from rtd_edge.network import inference

    monkeypatch.setattr(inference, "MERGE_HEADS_MAX_DIM", 32)     # both attention paths rewritten
    torch.manual_seed(1)
    model = RTDNet(tiny(variant)).eval()
    plain = inference.unfuse(inference.fuse(model))
    before, after = model.state_dict(), plain.state_dict()
    assert sorted(after) == sorted(before)
    assert all(torch.equal(after[key], value) for key, value in before.items())
    assert not any(getattr(m, "heads_merged", False) for m in plain.modules())
    x = torch.randn(1, 6, 64, 64)
    with torch.no_grad():
        assert torch.equal(plain(x), model(x))


def test_alarm_dice_speaks_against_a_false_region_on_a_pair_where_nothing_changed():
    """Per sample, an empty target's change-class Dice is 0 however much is marked: no gradient but the
    background class's, which a 100-pixel region of 65,536 hardly moves. "alarm" scores it
    ALARM_PX / (marked + ALARM_PX), and leaves a sample with a target as "sample" has it."""
    from rtd_edge.training.losses import ALARM_PX

    empty = torch.zeros(1, 256, 256, dtype=torch.long)
    marked = torch.zeros(1, 256, 256)
    marked[0, :10, :10] = 1                                     # a false region of 100 pixels, p = 0.98
    margin = torch.where(marked > 0, 2.0, -10.0)                # elsewhere p = 2e-9
    logits = torch.stack([-margin, margin], 1).requires_grad_()
    loss = soft_dice_loss(logits, empty, "alarm")
    p = logits.detach().softmax(1)[0]
    background = float(2 * p[0].sum() / (p[0].sum() + 256**2))
    assert loss.item() == pytest.approx(1 - (background + ALARM_PX / (float(p[1].sum()) + ALARM_PX)) / 2, abs=1e-5)
    loss.backward()
    flat = logits.detach().clone().requires_grad_()
    soft_dice_loss(flat, empty, "sample").backward()
    alarm_pull, sample_pull = (g[0, 1, :10, :10].abs().sum() for g in (logits.grad, flat.grad))
    assert alarm_pull > 100 * sample_pull
    target = torch.zeros(1, 256, 256, dtype=torch.long)
    target[0, :4, :4] = 1
    assert soft_dice_loss(logits, target, "alarm").item() == soft_dice_loss(logits, target, "sample").item()
