"""The quantile-regression loss of QR-DQN (Dabney et al. 2018), batch axis explicit."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def quantile_midpoints(num_quantiles: int) -> jax.Array:
    """tau_i = (i + 0.5) / N."""
    return (jnp.arange(num_quantiles, dtype=jnp.float32) + 0.5) / num_quantiles


def quantile_huber_loss(predicted: jax.Array, target: jax.Array, kappa: float = 1.0) -> jax.Array:
    """Mean over the batch of sum_i mean_j |tau_i - 1{u_ij < 0}| Huber_kappa(u_ij) / kappa.

    predicted: (batch, N) quantiles of the taken action; target: (batch, N') target quantiles
    (no gradient flows into them); u_ij = target_j - predicted_i.
    """
    tau = quantile_midpoints(predicted.shape[-1])
    u = jax.lax.stop_gradient(target)[:, None, :] - predicted[:, :, None]  # (batch, N, N')
    abs_u = jnp.abs(u)
    huber = jnp.where(abs_u <= kappa, 0.5 * u * u, kappa * (abs_u - 0.5 * kappa))
    weight = jnp.abs(tau[None, :, None] - (u < 0.0).astype(u.dtype))
    return jnp.mean(jnp.sum(jnp.mean(weight * huber / kappa, axis=-1), axis=-1))
