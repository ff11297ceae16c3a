"""The paper's quantile network: Linear-ReLU-Linear-LayerNorm-ReLU-Linear (64 wide)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp


class QuantileNetwork(nn.Module):
    """obs (..., 10) -> quantiles (..., num_actions, num_quantiles)."""

    num_actions: int
    num_quantiles: int = 13
    hidden: int = 64

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = nn.relu(nn.Dense(self.hidden, name="dense_0")(obs))
        x = nn.Dense(self.hidden, name="dense_1")(x)
        x = nn.relu(nn.LayerNorm(epsilon=1e-5, name="layer_norm")(x))
        x = nn.Dense(self.num_actions * self.num_quantiles, name="dense_2")(x)
        return x.reshape(*obs.shape[:-1], self.num_actions, self.num_quantiles)


def greedy_action(quantiles: jax.Array) -> jax.Array:
    """argmax over actions of the quantile mean."""
    return jnp.argmax(quantiles.mean(-1), axis=-1)
