"""Controllers that fly `BlimpEnv`: the controller protocol (`init`, `decide`, `tick`), the PID and
trained policies as controllers, the trainer's teacher and the privileged planner. They import the
environment, the physics and the onboard code."""
