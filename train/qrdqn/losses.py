"""The quantile-regression loss of QR-DQN (Dabney et al. 2018), batch axis explicit."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from train.qrdqn.networks import greedy_action


def quantile_midpoints(num_quantiles: int) -> jax.Array:
    """tau_i = (i + 0.5) / N."""
    return (jnp.arange(num_quantiles, dtype=jnp.float32) + 0.5) / num_quantiles


def bootstrap_targets(next_quantiles: jax.Array, reward: jax.Array, discount: jax.Array) -> jax.Array:
    """QR-DQN's target quantiles r + discount * Z(s', a*), a* = argmax_a mean_j Z_j(s', a), over any
    leading axes.

    next_quantiles: (..., A, N) the target network's quantiles at s'; reward, discount: (...). The
    discount is gamma^k after a k-step return, or 0 after a ground crash: the target bootstraps through
    the time limit, not through a crash.
    """
    best_action = greedy_action(next_quantiles)[..., None, None]
    best = jnp.take_along_axis(next_quantiles, best_action, axis=-2)[..., 0, :]
    return reward[..., None] + discount[..., None] * best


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


def large_margin_loss(
    q_values: jax.Array, action: jax.Array, weight: jax.Array, margin: float = 0.8
) -> jax.Array:
    """DQfD's supervised loss (Hester et al. 2018): mean over the batch of
    weight * (max_a [Q(s, a) + margin * 1{a != a_E}] - Q(s, a_E)).

    q_values: (batch, A) action values (QR-DQN: the mean quantile); action: (batch,) the
    demonstrator's action a_E; weight: (batch,) 1.0 for a demonstration, 0.0 otherwise. It is zero
    where the demonstrated action beats every other by at least `margin`, and pushes Q(s, a_E)
    up and the best other action down where it does not.
    """
    margins = margin * (1.0 - jax.nn.one_hot(action, q_values.shape[-1], dtype=q_values.dtype))
    taken = jnp.take_along_axis(q_values, action[:, None], axis=1)[:, 0]
    return jnp.mean(weight * (jnp.max(q_values + margins, axis=-1) - taken))
