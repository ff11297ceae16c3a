"""`eval.descent`'s turning table: the figure behind the 0-25 m band of the paper task (docs/results.md,
"What the main job reaches"). Turning raises the nose, so the paper preset's strongest descent
sinks slower the harder it turns; a descent that circles (as the teacher's does) pays for it in time."""

from __future__ import annotations

from eval.descent import TURN_RUDDERS, turning_descents


def test_the_strongest_descent_sinks_slower_the_harder_it_turns():
    rows = turning_descents(settle_s=100.0, measure_s=20.0)
    assert [r["rudder"] for r in rows] == list(TURN_RUDDERS)
    sink = [r["sink_rate_mps"] for r in rows]
    assert sink[0] > 0.8  # straight, at the flap stall and half thrust: about 1 m/s (docs/physics.md)
    assert all(a > b for a, b in zip(sink, sink[1:], strict=False))
    assert rows[0]["turn_radius_m"] is None
    radii = [r["turn_radius_m"] for r in rows[1:]]
    assert all(a > b for a, b in zip(radii, radii[1:], strict=False))  # more rudder, a tighter circle
