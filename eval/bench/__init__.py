"""The benchmarks: `python -m eval.bench` (throughput as ratios, `ratios`), its timed kernels and
training runs, SB3 beside us (`sb3`), the integrators, two commits side by side, the GPU script."""
