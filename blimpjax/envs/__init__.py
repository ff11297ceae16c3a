"""The RL environment in JAX: its config, actions, the batched `BlimpEnv` (brax's `Env`/`State`),
the residual PID a residual env adds its agent's corrections to, and the jitted rollout. It imports
the physics and the onboard code (the observation's layout is defined there, in numpy)."""
