"""The whole three-layer job on the simulated paint at the L515's resolution, against the goals of
docs/inspection.md (the bench prints the same figures for more scenes)."""

from __future__ import annotations

import pytest

from cellctl.runtime.config import load_config
from fakes.rework_loop import run_layers


@pytest.mark.slow
def test_three_layers_stripped_within_the_passes_and_the_goals():
    config = load_config().config
    r = run_layers(config, "layered_panel", "aero_3layer")
    assert [p.layer for p in r.passes if p.pass_ == 1] == ["topcoat", "primer", "conversion"]
    assert all(p.pass_ <= 1 + config.inspect.max_rework_passes for p in r.passes)
    assert r.final_paint_fraction <= 0.005
    assert r.bare_rastered_fraction <= 0.05
    assert min(p.accuracy for p in r.passes) >= 0.99
    rework = [p for p in r.passes if p.pass_ > 1]
    true = sum(p.true_residue_m2 for p in rework)
    assert sum(p.true_residue_m2 * p.true_residue_covered for p in rework) >= 0.995 * true
    for p in r.passes:
        if p.rework_region_m2 > 0:
            assert p.rastered_m2 <= 1.5 * p.rework_region_m2, p
    first = r.passes[0]
    assert 0.03 * r.part_area_m2 < first.remaining_after_m2 < 0.3 * r.part_area_m2  # rework was needed
