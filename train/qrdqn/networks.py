"""The paper's quantile network: Linear-ReLU-Linear-LayerNorm-ReLU-Linear (64 wide), or the same with a
small GRU in place of the first Linear-ReLU (`--core gru`), reading the memory stack as a sequence."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from blimpjax.envs.blimp import OBS_SIZE
from blimpjax.onboard import memory
from blimpjax.onboard.policy import gru_forward


class GRUCore(nn.Module):
    """(..., k, inputs) oldest first -> the GRU's last state (..., units), from a zero state.

    Its parameters are `blimpjax.onboard.policy.gru_forward`'s and it calls that function, so the trainer,
    the JAX controller and the numpy policy compute the same numbers."""

    units: int

    @nn.compact
    def __call__(self, steps: jax.Array) -> jax.Array:
        inputs, units = steps.shape[-1], self.units
        weights = {
            "gru/input_kernel": self.param(
                "input_kernel", nn.initializers.lecun_normal(), (inputs, 3 * units)
            ),
            "gru/input_bias": self.param("input_bias", nn.initializers.zeros, (3 * units,)),
            "gru/hidden_kernel": self.param(
                "hidden_kernel", nn.initializers.orthogonal(), (units, 3 * units)
            ),
            "gru/hidden_bias": self.param("hidden_bias", nn.initializers.zeros, (3 * units,)),
        }
        return gru_forward(weights, steps, jnp)


class QuantileNetwork(nn.Module):
    """input (..., input_size) -> quantiles (..., num_actions, num_quantiles).

    The input is the observation (10 values) or, with memory, the stack of the last `obs_stack`
    observations and actions (`blimpjax.onboard.memory`). `core` "mlp" reads it with a Dense layer and a
    ReLU; "gru" with a GRU of `gru_size` units over the stack's steps, oldest first."""

    num_actions: int
    num_quantiles: int = 13
    hidden: int = 64
    core: str = "mlp"
    obs_stack: int = 1
    gru_size: int = 32

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        if self.core == "gru":
            steps = memory.sequence(obs, self.obs_stack, self.num_actions, jnp, OBS_SIZE)
            x = GRUCore(self.gru_size, name="gru")(steps)
        else:
            x = nn.relu(nn.Dense(self.hidden, name="dense_0")(obs))
        x = nn.Dense(self.hidden, name="dense_1")(x)
        x = nn.relu(nn.LayerNorm(epsilon=1e-5, name="layer_norm")(x))
        x = nn.Dense(self.num_actions * self.num_quantiles, name="dense_2")(x)
        return x.reshape(*obs.shape[:-1], self.num_actions, self.num_quantiles)


class Imitator(nn.Module):
    """input (..., input_size) -> logits (..., num_actions): the imitation network of
    `--demo-advisor-alpha`, the quantile network's layers with one logit per action. Training only: it is
    not exported."""

    num_actions: int
    hidden: int = 64

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = nn.relu(nn.Dense(self.hidden)(obs))
        x = nn.relu(nn.LayerNorm(epsilon=1e-5)(nn.Dense(self.hidden)(x)))
        return nn.Dense(self.num_actions)(x)


def greedy_action(quantiles: jax.Array) -> jax.Array:
    """argmax over actions of the quantile mean."""
    return jnp.argmax(quantiles.mean(-1), axis=-1)
