"""eval.score.noise: the summary over seeds, its figure, and its flag errors (no flight needed)."""

from __future__ import annotations

import pytest

from eval.score import noise


def _rows():
    key = "mean_altitude_error_m"
    return [
        {"controller": "a", "obs_noise_std": 0.0, "seed": 0, key: 0.2},
        {"controller": "a", "obs_noise_std": 0.0, "seed": 1, key: 0.6},
        {"controller": "a", "obs_noise_std": 0.05, "seed": 0, key: 1.5},
        # e.g. a far start never reached
        {"controller": "a", "obs_noise_std": 0.05, "seed": 1, key: None},
        {"controller": "pid", "obs_noise_std": 0.0, "seed": 0, key: 0.0},
    ]


def test_summary_is_per_controller_and_level_over_the_seeds():
    out = noise.summary(_rows(), "mean_altitude_error_m")
    assert [(s["controller"], s["obs_noise_std"], s["seeds"]) for s in out] == [
        ("a", 0.0, 2),
        ("a", 0.05, 1),
        ("pid", 0.0, 1),
    ]
    assert out[0]["mean"] == pytest.approx(0.4)
    assert (out[0]["min"], out[0]["max"]) == (0.2, 0.6)


def test_the_figure_is_written(tmp_path):
    path = tmp_path / "hover.png"
    noise.noise_figure(_rows(), "hover", path)
    assert path.stat().st_size > 1000


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--obs-noise"], "at least one"),
        (["--obs-noise", "1.5"], "--obs-noise must be in"),
        (["--task", "square"], "square"),
    ],
)
def test_bad_flags_are_one_error_line(argv, message, capsys):
    assert noise.main(argv) == 2
    assert message in capsys.readouterr().err
