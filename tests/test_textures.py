"""The generator's texture families and the robot profile's choice among them."""

from __future__ import annotations

import numpy as np
import pytest

from rtd_edge.sim.textures import (GENERATORS, SIZE, VARIED_FAMILIES, VARIETY_SHARE, TextureSpec,
                                   render_texture, with_variety)


@pytest.mark.parametrize("family", sorted(GENERATORS))
def test_every_family_is_a_pure_function_of_its_seed(family, tmp_path):
    a, again, other = (render_texture(TextureSpec(family, seed), tmp_path) for seed in (3, 3, 4))
    assert a.shape == (SIZE, SIZE, 3) and a.dtype == np.uint8
    assert np.array_equal(a, again) and not np.array_equal(a, other)
    assert a.std() > 5   # a pattern, not a flat colour


def test_with_variety_draws_the_new_families_for_its_share_and_keeps_the_rest():
    specs = [TextureSpec(["wood", "plaster", "tiles"][i % 3], 1000 + i) for i in range(3000)]
    varied = [with_variety(s) for s in specs]
    assert varied == [with_variety(s) for s in specs]   # a pure function of the spec
    changed = [v for s, v in zip(specs, varied) if v != s]
    assert abs(len(changed) / len(specs) - VARIETY_SHARE) < 0.03
    assert {v.family for v in changed} == set(VARIED_FAMILIES)
    assert all(v.seed == s.seed and not v.image for s, v in zip(specs, varied) if v != s)
