"""What several trainer tests share."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def tiny_trainer() -> dict:
    """The flags of a QR-DQN trainer of 16 envs and 4 iterations of one gradient step on 8 rows, 12-step
    episodes near their spawn, whose planner (demonstrations, DAgger, --planner-envs) searches 2 sequences
    of 4 steps every 2 steps; a quarter of a batch demonstrated where demonstrations are on."""
    return dict(
        num_envs=16,
        total_steps=16 * 4,
        log_every=4,
        batch_size=8,
        gradient_steps=1,
        learning_starts=0,
        buffer_size=256,
        demo_share=0.25,
        demo_planner_samples=2,
        demo_planner_horizon=4,
        demo_planner_every=2,
        episode_steps=12,
        target_xy_range_m=(-15.0, 15.0),
        reward="task",
    )
