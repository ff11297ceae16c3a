"""The paper's own setup, for the side-by-side benchmark: one gymnasium env and Stable-Baselines3.

- `gym_env_ticks_per_second`: `blimpjax.integrations.gym.BlimpGymEnv` stepped one policy step at a time from
  Python, as a single-env trainer (SB3) drives it.
- `sb3_qrdqn_throughput`: `sb3_contrib.QRDQN` with the paper's hyperparameters
  (docs/training.md, "QR-DQN as the reference code ran it") on that env for a wall-time
  budget, then the greedy policy on fresh episodes.

    python -m eval.bench.sb3 BUDGET_S [EVAL_EPISODES] [SEED] [TORCH_THREADS]   # one JSON line
    python -m eval.bench.sb3 gym STEPS                                          # the env alone

Differences from the paper's run: SB3 2.x / sb3-contrib 2.x instead of SB3 1.1, and SB3's
QR-DQN MLP has no LayerNorm (the paper's network had one after the second Linear). The budget
stops training long before the paper's 1,209,600 steps, so epsilon (decayed over the first 10 %
of those) is still high at the end and the success rate measures throughput, not the recipe.
Needs `pip install -e ".[peers]"` (with torch pinned to a CPU build).
"""

from __future__ import annotations

import copy
import json
import platform
import sys
import time

# docs/training.md, "QR-DQN as the reference code ran it": (1 env, SB3 1.1, 7 days).
PAPER_TOTAL_TIMESTEPS = 1_209_600
PAPER_QRDQN = dict(
    learning_rate=1e-4,
    buffer_size=1_000_000,
    learning_starts=30_000,
    batch_size=256,
    tau=0.95,
    gamma=0.999,
    train_freq=4,
    gradient_steps=1,
    target_update_interval=500,
    exploration_fraction=0.1,
    exploration_initial_eps=1.0,
    exploration_final_eps=0.01,
    max_grad_norm=0.5,
    # Adam (SB3's default)
    policy_kwargs=dict(net_arch=[64, 64], n_quantiles=13, optimizer_kwargs=dict(eps=3.9e-5)),
)


def gym_env_ticks_per_second(preset: str = "paper", steps: int = 4000, seed: int = 0) -> float:
    """Physics ticks per second of `BlimpGymEnv` stepped one at a time in a Python loop.

    Random actions from the action space, a reset at every episode end (included in the time),
    compilation excluded. A policy step is `EnvConfig.ticks_per_step` (5) ticks of 0.1 s.
    """
    from blimpjax.integrations.gym import BlimpGymEnv

    env = BlimpGymEnv(preset)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    env.step(env.action_space.sample())  # compile
    env.reset(seed=seed)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    seconds = time.perf_counter() - start
    return steps * env.config.ticks_per_step / seconds


def _greedy_success_rate(model, episodes: int, seed: int) -> dict:
    """Greedy policy on `episodes` fresh paper-preset episodes, all flown at once in `BlimpVectorEnv`.

    Success = within `EnvConfig.success_radius_m` at any step (info reward_success > 0), as in training.
    """
    import numpy as np

    from blimpjax.integrations.gym import BlimpVectorEnv

    envs = BlimpVectorEnv(episodes, preset="paper")
    obs, _ = envs.reset(seed=seed)
    active = np.ones(episodes, bool)
    reached = np.zeros(episodes, bool)
    returns = np.zeros(episodes)
    for _ in range(envs.config.episode_steps):
        actions, _ = model.predict(obs, deterministic=True)
        obs, rewards, terminations, truncations, info = envs.step(actions)
        reached |= active & (info["reward_success"] > 0.0)
        returns += np.where(active, rewards, 0.0)
        active &= ~(terminations | truncations)
        if not active.any():
            break
    return {
        "eval_episodes": episodes,
        "success_rate": float(reached.mean()),
        "eval_mean_return": float(returns.mean()),
        "success_radius_m": float(envs.config.success_radius_m),
    }


def sb3_qrdqn_throughput(
    budget_s: float, eval_episodes: int = 100, seed: int = 0, torch_threads: int | None = None
) -> dict:
    """Train sb3-contrib QR-DQN (the paper's hyperparameters) on `BlimpGymEnv("paper")` for `budget_s`
    seconds.

    `total_timesteps` is the paper's 1,209,600, so the schedules (epsilon over its first 10 %) are
    the paper's; a callback stops training when the budget is spent. Reports the env steps done,
    env steps/s over the whole training part and separately for the first `learning_starts`
    (30,000) steps, which collect random transitions without gradient steps and so run faster,
    and after them; the gradient steps (batch 256, one per 4 env steps); and the greedy success
    rate on `eval_episodes` fresh episodes. Torch uses `torch_threads` threads (default 1: on the
    2-core machine one gradient step of batch 256 took 3.4 ms on 1 thread and 7.7 ms on 2, the
    env's XLA calls competing for the other core); env compilation is done before the clock starts and
    reported as `compile_s`.
    """
    import sb3_contrib
    import stable_baselines3
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    from blimpjax.integrations.gym import BlimpGymEnv

    threads = torch_threads or 1
    torch.set_num_threads(threads)
    learning_starts = PAPER_QRDQN["learning_starts"]

    class Budget(BaseCallback):
        def __init__(self):
            super().__init__()
            self.start = self.learning_at = self.end = None
            self.learning_steps_at = 0

        def _on_training_start(self) -> None:
            self.start = time.perf_counter()

        def _on_step(self) -> bool:
            now = time.perf_counter()
            if self.learning_at is None and self.num_timesteps >= learning_starts:
                self.learning_at, self.learning_steps_at = now, self.num_timesteps
            self.end = now
            return now - self.start < budget_s

    t0 = time.perf_counter()
    env = BlimpGymEnv("paper")
    env.reset(seed=seed)
    env.step(0)  # compile the env's step outside the budget
    compile_s = time.perf_counter() - t0

    # A deep copy: SB3 writes into policy_kwargs.
    model = sb3_contrib.QRDQN(
        "MlpPolicy", env, seed=seed, device="cpu", verbose=0, **copy.deepcopy(PAPER_QRDQN)
    )
    budget = Budget()
    model.learn(total_timesteps=PAPER_TOTAL_TIMESTEPS, callback=budget)
    steps = int(model.num_timesteps)
    train_s = budget.end - budget.start
    result: dict = {
        "preset": "paper",
        "budget_s": budget_s,
        "env_steps": steps,
        "gradient_steps": int(model._n_updates),
        "train_wall_s": train_s,
        "env_steps_per_s": steps / train_s,
        "gradient_steps_per_s": model._n_updates / train_s,
        "ticks_per_s": steps * env.config.ticks_per_step / train_s,
        "learning_starts": learning_starts,
        "warmup_env_steps_per_s": None,
        "learning_env_steps_per_s": None,
        "final_epsilon": float(model.exploration_rate),
        "compile_s": compile_s,
    }
    if budget.learning_at is not None:
        result["warmup_env_steps_per_s"] = budget.learning_steps_at / (budget.learning_at - budget.start)
        if steps > budget.learning_steps_at:
            result["learning_env_steps_per_s"] = (steps - budget.learning_steps_at) / (
                budget.end - budget.learning_at
            )
    else:
        result["warmup_env_steps_per_s"] = steps / train_s
    t_eval = time.perf_counter()
    result.update(_greedy_success_rate(model, eval_episodes, seed + 1_000_003))
    result["eval_wall_s"] = time.perf_counter() - t_eval
    result.update(
        {
            "torch_threads": threads,
            "network": "SB3 QRDQN MlpPolicy: Linear-ReLU-Linear-ReLU-Linear, [64, 64], no LayerNorm "
            "(the paper's had one)",
            "hyperparameters": {**PAPER_QRDQN, "total_timesteps": PAPER_TOTAL_TIMESTEPS},
            "versions": {
                "stable_baselines3": stable_baselines3.__version__,
                "sb3_contrib": sb3_contrib.__version__,
                "torch": torch.__version__,
                "python": platform.python_version(),
            },
        }
    )
    return result


if __name__ == "__main__":
    usage = "usage: python -m eval.bench.sb3 BUDGET_S [EVAL_EPISODES] [SEED] [TORCH_THREADS] | gym STEPS"
    if sys.argv[1:] in (["-h"], ["--help"]):
        print(usage + "\n\nRun by python -m eval.bench (the SB3 QR-DQN beside ours; needs the peers extra).")
        sys.exit(0)
    # the gymnasium env alone, in a process of its own
    if len(sys.argv) == 3 and sys.argv[1] == "gym":
        print(
            json.dumps({"gym_ticks_per_s": gym_env_ticks_per_second("paper", int(sys.argv[2]))}), flush=True
        )
        sys.exit(0)
    if not 2 <= len(sys.argv) <= 5:
        raise SystemExit(usage)
    try:
        budget = float(sys.argv[1])
        episodes = int(sys.argv[2]) if len(sys.argv) > 2 else 100
        seed = int(sys.argv[3]) if len(sys.argv) > 3 else 0
        threads = int(sys.argv[4]) if len(sys.argv) > 4 else None
    except ValueError as error:
        raise SystemExit(f"error: {error}\n{usage}") from None
    print(json.dumps(sb3_qrdqn_throughput(budget, episodes, seed, threads)), flush=True)
