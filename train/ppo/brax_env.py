"""How `BlimpEnv` meets brax's PPO trainer (`brax.training.agents.ppo.train`), for `train.ppo`.

How the env meets brax's trainer, and why not through brax's default wrappers.
`ppo.train(wrap_env=True)` wraps with `envs.training.wrap`: VmapWrapper, EpisodeWrapper,
AutoResetWrapper. Two of them clash with what `BlimpEnv` already does:

- `EpisodeWrapper` counts `info["steps"]` itself and rewrites `info["truncation"]`. `BlimpEnv.step`
  already adds 1 to `info["steps"]`, so the count would advance by 2 per step and episodes would
  be cut at 200 steps instead of 400; its float `steps` would also replace the env's int32 one.
- `AutoResetWrapper` resets a finished env to the start state cached at the first reset: every
  env would fly the same target in the same conditions forever, which undoes the random targets
  and the domain randomisation. `BlimpEnv`'s own auto-reset samples a fresh episode.

So `wrap_env_fn=BlimpBatch`: a vmap over the auto-resetting `BlimpEnv` and nothing else. Step
counting, truncation and auto-reset stay the env's; the first reset staggers the episode clocks
so that episodes do not all end in lockstep. `BlimpBatch` adds only the info keys brax's rollout
reads (`episode_done`, `episode_metrics`). What brax's PPO needs from an env is exactly what
`BlimpEnv` gives: `done = 1, truncation = 0` at a crash (termination: no bootstrap) and
`done = 1, truncation = 1` at the time limit. brax's GAE masks the truncated transition out
(its `next_observation` is already the reset one) and bootstraps the step before it from the
value of the last real observation, so `info["final_obs"]` is not needed. `episode_length` is
`config.episode_steps`.
"""

from __future__ import annotations

import contextlib
from typing import Any

from blimpjax.envs.config import EnvConfig


def batch_wrapper_class():
    from brax.envs.base import Wrapper

    class BlimpBatch(Wrapper):
        """A batch of `BlimpEnv`s for brax's trainers: vmap, plus the info keys brax's rollout reads.

        Steps, truncation and auto-reset are the wrapped env's own (see the module docstring).
        With auto-reset (training), the first reset staggers the episode clocks uniformly over
        the episode length.
        """

        def __init__(self, env, episode_length=None, action_repeat=1, randomization_fn=None):
            if action_repeat != 1 or randomization_fn is not None:
                raise ValueError("BlimpBatch supports neither action_repeat nor a brax randomization_fn")
            if episode_length is not None and episode_length != env.config.episode_steps:
                raise ValueError(
                    f"episode_length {episode_length} is not the env's episode_steps "
                    f"{env.config.episode_steps}"
                )
            super().__init__(env)

        def reset(self, rng):
            import jax
            import jax.numpy as jnp

            state = jax.vmap(self.env.reset)(rng)
            cfg = self.env.config
            if cfg.auto_reset:
                stagger = jax.random.randint(
                    jax.random.fold_in(rng[0], 1), rng.shape[:1], 0, cfg.episode_steps
                )
                state.info["steps"] = stagger.astype(state.info["steps"].dtype)
            zero = jnp.zeros(rng.shape[:1], jnp.float32)
            state.info["episode_done"] = zero
            state.info["episode_metrics"] = {"sum_reward": zero, "length": zero, "success": zero}
            return state

        def step(self, state, action):
            import jax

            # BlimpEnv's auto-reset rebuilds every info key from a fresh reset, so ours stay out of its step.
            inner = state.replace(
                info={k: v for k, v in state.info.items() if k not in ("episode_done", "episode_metrics")}
            )
            nstate = jax.vmap(self.env.step)(inner, action)
            # its episode statistics are valid where done, like brax's episode_metrics
            m = nstate.metrics
            episode = {
                "sum_reward": m["episode_return"],
                "length": m["episode_steps"],
                "success": m["episode_reached"],
            }
            return nstate.replace(
                info={**nstate.info, "episode_done": nstate.done, "episode_metrics": episode}
            )

    return BlimpBatch


def make_env(config: EnvConfig):
    """The training env: one unbatched, auto-resetting `BlimpEnv`, for `wrap_env_fn=BlimpBatch`."""
    from blimpjax.envs.blimp import BlimpEnv

    return BlimpEnv(config)


def network_factory(args: Any):
    import functools

    from brax.training.agents.ppo import networks as ppo_networks
    from flax import linen

    activation = {"swish": linen.swish, "relu": linen.relu, "tanh": linen.tanh}[args.activation]
    return functools.partial(
        ppo_networks.make_ppo_networks,
        policy_hidden_layer_sizes=tuple(args.policy_hidden),
        value_hidden_layer_sizes=tuple(args.value_hidden),
        activation=activation,
    )


def make_inference(args: Any, action_size: int):
    """brax's `make_policy(params, deterministic)` for this run's networks, as `ppo.train` builds it."""
    from brax.training import types
    from brax.training.acme import running_statistics
    from brax.training.agents.ppo import networks as ppo_networks

    from blimpjax.envs.blimp import OBS_SIZE

    normalize = (
        running_statistics.normalize
        if args.normalize_observations
        else types.identity_observation_preprocessor
    )
    network = network_factory(args)(OBS_SIZE, action_size, preprocess_observations_fn=normalize)
    return ppo_networks.make_inference_fn(network)


@contextlib.contextmanager
def brax_jax_compat():
    """`jax.device_put_replicated` for the duration of a brax training call.

    brax 0.14.2 (the latest release) still calls it, and jax 0.10 removed it (google/brax#671).
    The replacement is the one jax's deprecation message points to: `jax.device_put` of each
    leaf stacked once per device, sharded over a 1-D mesh of those devices, which is what
    brax's `pmap`ped training epoch takes. Installed only while needed, and only if missing.
    """
    import jax

    if hasattr(jax, "device_put_replicated"):  # jax < 0.10
        yield
        return

    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    def device_put_replicated(tree, devices):
        sharding = NamedSharding(Mesh(np.asarray(list(devices)), ("devices",)), PartitionSpec("devices"))
        return jax.tree.map(
            lambda x: jax.device_put(jnp.stack([jnp.asarray(x)] * len(devices)), sharding), tree
        )

    jax.device_put_replicated = device_put_replicated
    try:
        yield
    finally:
        del jax.device_put_replicated


def deterministic_act(make_policy, params):
    """`act(obs) -> actions` of the deterministic policy (tanh of the mean), for evaluate_policy."""
    import jax

    policy = make_policy(params, deterministic=True)
    return lambda obs: policy(obs, jax.random.PRNGKey(0))[0]


def host_params(params):
    """brax's (normalizer, policy, value) as plain single-device float32 arrays.

    The params brax hands out before training carry weak types (a Python float `std_eps` in the
    normaliser state), those after an epoch do not; without this the evaluation would compile twice.
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), params)
