"""The evaluations: the paper's tasks (`tasks`), the trainer's success table (`success`), the
robustness grid, noise, the physics' behaviour targets, descent, and the task metrics."""
