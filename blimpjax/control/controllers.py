"""Controllers that fly the blimp in the evaluation tasks: a cascaded PID and trained policies.

Every controller has the same three pure functions, so `blimpjax.envs.rollout.rollout` flies any of
them through `BlimpEnv`'s own step under `jit` and `vmap` (docs/environment.md, "PID baseline"):

    carry = controller.init(blimp)
    carry = controller.decide(carry, obs, blimp, target_ned)             # once per policy step (0.5 s)
    carry, command = controller.tick(carry, blimp, target_ned, command)  # every physics tick (0.1 s)

`obs` is the env's noisy observation, `command` the (8,) actuator command `[m0, m1, m2, s, f0,
f1, f2, f3]` of the previous tick; the env clips what `tick` returns to the preset's limits, adds
the actuator noise and clips again. A policy picks an action once per policy step from `obs`, and
that action's increment moves the command on each tick, exactly as in training: a row of the
action table for a discrete QR-DQN policy, or, for a continuous PPO policy, its rates in
[-1, 1]^k times `continuous_basis` (the env's `continuous=True` actions).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from blimpjax.control.names import PID_PRESETS
from blimpjax.envs.actions import command_delta
from blimpjax.envs.config import EnvConfig, make_config
from blimpjax.envs.pid import PIDController as PIDController
from blimpjax.envs.pid import PIDGains as PIDGains
from blimpjax.envs.pid import PIDState as PIDState
from blimpjax.onboard import memory
from blimpjax.onboard.layout import OBS_SIZE
from blimpjax.onboard.loop import recorded_actuation
from blimpjax.onboard.policy import NumpyPolicy, ppo_forward, quantile_forward
from blimpjax.physics.dynamics import NUM_ACTUATORS, BlimpState

# ---------------------------------------------------------------------------------------------
# A trained policy (policy.npz), flown in JAX or through the numpy `NumpyPolicy` itself.
# ---------------------------------------------------------------------------------------------


@struct.dataclass
class IncrementState:
    """The carry of a controller that flies the env's incremental actions."""

    delta: jax.Array  # (8,) the current action's command change per tick
    # bool: the change is still to be made this step (one increment per step, increment_per_tick off)
    pending: jax.Array
    # what the decider keeps between decisions: a policy's memory (`PolicyMemory`), the teacher's PID
    decider: Any


@struct.dataclass
class PolicyMemory:
    # the policy's input at its last decision (`blimpjax.onboard.memory`); unused when obs_stack is 1
    stack: jax.Array
    action: jax.Array  # int32: its last discrete action, -1 before the first


class IncrementController:
    """A tick controller that flies the env's incremental actions, as the env's own step does: a
    decision every 0.5 s step picks an action (`choose`), whose command change is applied on every tick
    (`increment_per_tick`) or once per step. Subclasses say how an action is chosen."""

    config: EnvConfig
    name: str

    def init_decider(self, blimp: BlimpState) -> Any:
        raise NotImplementedError

    def choose(
        self, decider: Any, obs: jax.Array, blimp: BlimpState, target_ned: jax.Array
    ) -> tuple[jax.Array, Any]:
        """(the action, the decider's new state)."""
        raise NotImplementedError

    def init(self, blimp: BlimpState) -> IncrementState:
        return IncrementState(
            delta=jnp.zeros(NUM_ACTUATORS, jnp.float32),
            pending=jnp.bool_(False),
            decider=self.init_decider(blimp),
        )

    def decide(
        self, carry: IncrementState, obs: jax.Array, blimp: BlimpState, target_ned: jax.Array
    ) -> IncrementState:
        return self.start_action(*self.choose(carry.decider, obs, blimp, target_ned))

    def start_action(self, action: jax.Array, decider: Any) -> IncrementState:
        """The carry that flies `action`'s increment from this decision on, with the decider's new state."""
        return IncrementState(
            delta=command_delta(self.config, action), pending=jnp.bool_(True), decider=decider
        )

    def tick(
        self, carry: IncrementState, blimp: BlimpState, target_ned: jax.Array, command: jax.Array
    ) -> tuple[IncrementState, jax.Array]:
        if self.config.increment_per_tick:
            return carry, command + carry.delta
        return carry.replace(pending=jnp.bool_(False)), command + jnp.where(carry.pending, carry.delta, 0.0)


class ActionController(IncrementController):
    """Any policy `act(obs (10,)) -> action` (an int action, or k rates if `config.continuous`) flown
    with the env's incremental actions: a Q-network, a brax PPO policy, a policy file.

    With `obs_stack` k > 1 (a discrete policy with memory) `act` reads the stack of the last k
    observations and actions instead (`blimpjax.onboard.memory`), which the carry keeps per episode."""

    def __init__(
        self,
        act: Callable[[jax.Array], jax.Array],
        config: EnvConfig,
        name: str = "policy",
        obs_stack: int = 1,
    ):
        if obs_stack < 1 or (config.continuous and obs_stack != 1):
            raise ValueError(f"obs_stack must be >= 1 (and 1 for continuous actions), got {obs_stack}")
        self.act = act
        self.config = config
        self.name = name
        self.obs_stack = obs_stack

    def init_decider(self, blimp: BlimpState) -> PolicyMemory:
        size = memory.input_size(self.obs_stack, self.config.num_actions, OBS_SIZE)
        return PolicyMemory(stack=jnp.zeros(size), action=jnp.int32(-1))

    def choose(
        self, decider: PolicyMemory, obs: jax.Array, blimp: BlimpState, target_ned: jax.Array
    ) -> tuple[jax.Array, PolicyMemory]:
        k, n = self.obs_stack, self.config.num_actions
        stack = obs
        if k > 1:  # the first decision of an episode starts the memory
            stack = jnp.where(
                decider.action < 0,
                memory.start(obs, k, n, jnp),
                memory.push(decider.stack, obs, decider.action, k, n, jnp),
            )
        action = self.act(stack)
        remembered = action.astype(jnp.int32) if k > 1 else decider.action
        return action, PolicyMemory(stack=stack, action=remembered)


class PolicyController(ActionController):
    """Runs `policy.npz` with the env's incremental actions.

    A QR-DQN policy picks one of the discrete actions; a PPO policy (`policy.continuous`) gives
    rates in [-1, 1]^k and flies the preset's `continuous=True` config, as it was trained.
    `backend="jax"` evaluates the network in `jax.numpy` (vectorised, inside the compiled task);
    `backend="numpy"` calls `NumpyPolicy.act` on the host through `jax.pure_callback`, so a
    task flies exactly the code an onboard computer runs. Both give the same actions.
    """

    def __init__(
        self,
        policy: NumpyPolicy | str | Path,
        config: EnvConfig | None = None,
        backend: Literal["jax", "numpy"] = "jax",
        name: str | None = None,
    ):
        if not isinstance(policy, NumpyPolicy):
            path = Path(policy)
            name = name or policy_name(path)
            policy = NumpyPolicy.load(path)
        if backend not in ("jax", "numpy"):
            raise ValueError(f"backend must be 'jax' or 'numpy', got {backend!r}")
        preset = policy.metadata.get("preset", "paper")
        config = config if config is not None else make_config(preset, continuous=policy.continuous)
        if config.preset != preset:
            raise ValueError(
                f"the policy was trained on the {preset!r} preset; the task config is {config.preset!r}"
            )
        if config.continuous != policy.continuous:
            kind = "continuous-action (PPO)" if policy.continuous else "discrete-action (QR-DQN)"
            raise ValueError(f"the policy is {kind}; the task config has continuous={config.continuous}")
        if policy.num_actions != config.num_actions:
            raise ValueError(
                f"the policy has {policy.num_actions} actions; the {preset!r} config has {config.num_actions}"
            )
        self.policy = policy
        self.backend = backend
        self._weights = {k: jnp.asarray(v) for k, v in policy.weights.items()}
        super().__init__(self.policy_action, config, name or "policy", policy.obs_stack)

    def policy_action(self, obs: jax.Array) -> jax.Array:
        """The policy's action for its input (..., input_size: the obs, or its stack with memory):
        int32 (...) greedy, or float32 (..., k) rates if continuous."""
        if self.policy.continuous:
            shape, dtype = obs.shape[:-1] + (self.policy.num_actions,), jnp.float32
        else:
            shape, dtype = obs.shape[:-1], jnp.int32
        if self.backend == "numpy":
            out = jax.ShapeDtypeStruct(shape, dtype)

            def host(o):
                return np.asarray(self.policy.act(np.asarray(o)), dtype)

            return jax.pure_callback(host, out, obs, vmap_method="expand_dims")
        if self.policy.continuous:
            return ppo_forward(self._weights, obs, self.policy.metadata, jnp).astype(dtype)
        quantiles = quantile_forward(self._weights, obs, self.policy.metadata, jnp)
        return jnp.argmax(quantiles.mean(-1), axis=-1).astype(dtype)


class OwnAltitude:
    """A tick controller flown toward its target's planar position at the blimp's own altitude: the
    lazy controller of the reward check (`eval.score.reward_check`), which never climbs or descends to a
    target. `lazy-pid` is the PID so (`blimpjax.control.names.LAZY_PRESETS`)."""

    def __init__(self, inner: Any, name: str) -> None:
        self.inner = inner
        self.config = inner.config
        self.name = name

    @staticmethod
    def target(blimp: BlimpState, target_ned: jax.Array) -> jax.Array:
        return target_ned.at[2].set(blimp.position_ned[2])

    def init(self, blimp: BlimpState) -> Any:
        return self.inner.init(blimp)

    def decide(self, carry: Any, obs: jax.Array, blimp: BlimpState, target_ned: jax.Array) -> Any:
        return self.inner.decide(carry, obs, blimp, self.target(blimp, target_ned))

    def tick(
        self, carry: Any, blimp: BlimpState, target_ned: jax.Array, command: jax.Array
    ) -> tuple[Any, jax.Array]:
        return self.inner.tick(carry, blimp, self.target(blimp, target_ned), command)


def policy_name(path: str | Path) -> str:
    """A policy's display name: the directory holding its policy.npz (the run's name), or the
    file's own name when it has one (`robust-trained-at-005.npz`)."""
    path = Path(path)
    if path.stem.startswith("policy") and path.parent.name:
        return path.parent.name
    return path.stem


def with_noise(config: EnvConfig, noise: bool, obs_noise_std: float | None = None) -> EnvConfig:
    """`config`'s observation and actuator noise, or none; `obs_noise_std`, if
    given, replaces the observation noise's std (scaled units) while the noise is on."""
    if obs_noise_std is not None:
        # EnvConfig checks its range, noise on or off
        config = config.replace(obs_noise_std=obs_noise_std)
    return config.replace(
        obs_noise_std=config.obs_noise_std * noise, action_noise_std=config.action_noise_std * noise
    )


def load_controller(
    spec: str,
    backend: Literal["jax", "numpy"] = "jax",
    noise: bool = True,
    obs_noise_std: float | None = None,
) -> PIDController | PolicyController:
    """`"pid"` (the PID on the paper preset), `"pid-full"` (on the full preset) or a path to a
    `policy.npz` (on the preset it was trained on, with continuous actions for a PPO policy).

    Every controller flies its preset's noise (5 %, the paper's text), whatever a policy was
    trained with, so that evaluations compare like with like; `obs_noise_std` replaces the
    observation noise's std when `noise` is on. Anything else, or a file that is not a readable
    policy, is one clear ValueError.
    """
    if spec in PID_PRESETS:
        return PIDController(with_noise(make_config(PID_PRESETS[spec]), noise, obs_noise_std))
    path = Path(spec)
    if path.suffix != ".npz":
        raise ValueError(
            f"controller must be 'pid', 'pid-full' or a path to a policy .npz file, got {spec!r}"
        )
    if not path.is_file():
        raise ValueError(f"controller file {spec} does not exist")
    policy = NumpyPolicy.load(path)  # checked: a damaged file is one ValueError naming its first problem
    # a file written before the integrator was recorded was trained on RK4
    integrator = policy.metadata.get("reward_config", {}).get("integrator", "rk4")
    trained = {"integrator": integrator, **recorded_actuation(policy.metadata, path)}
    config = with_noise(
        make_config(policy.metadata.get("preset", "paper"), continuous=policy.continuous, **trained),
        noise,
        obs_noise_std,
    )
    return PolicyController(policy, config, backend=backend, name=policy_name(path))
