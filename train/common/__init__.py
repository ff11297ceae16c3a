"""The run machinery both trainers use: flag checks and devices (`launch`), the run directory
(`rundir`), resume, Orbax checkpoints, logs, plots, the sweep grid and sharding, the policy
export and the trainers' evaluation."""
