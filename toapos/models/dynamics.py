"""Motion models for the trackers: constant position (3.21) and constant velocity (3.22).

A motion model is a :class:`LinearDynamics` ``(F, Q)``: ``x_{k+1} = F x_k + w``, ``w ~ N(0, Q)``.
States are 2-D positions ``(theta_x, theta_y)`` [m] (CP) or ``(theta_x, theta_y, v_x, v_y)``
[m, m, m/s, m/s] (CV); the sampling interval ``dt`` is in seconds.

Example:
    >>> dyn = constant_velocity(1.0, 1.0)
    >>> dyn.F.shape, dyn.Q.shape
    ((4, 4), (4, 4))
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

__all__ = ["LinearDynamics", "constant_position", "constant_velocity", "position_selector"]


class LinearDynamics(NamedTuple):
    """Linear Gaussian motion model ``x_{k+1} = F x_k + w_{k+1}``, ``w ~ N(0, Q)``.

    Attributes:
        F: ``(state_dim, state_dim)`` transition matrix.
        Q: ``(state_dim, state_dim)`` process-noise covariance (units of the state squared).
    """

    F: jnp.ndarray
    Q: jnp.ndarray


def constant_position(dt, sigma_w, dtype=None) -> LinearDynamics:
    """Constant-position (random-walk) model, eq. (3.21).

    ``F = I_2``, ``Q = sigma_w^2 T^2 I_2``: ``sigma_w`` [m/s] acts as a random velocity.

    Args:
        dt: sampling interval T [s].
        sigma_w: process-noise standard deviation [m/s].
        dtype: array dtype (default: JAX's default float).
    """
    dt = jnp.asarray(dt, dtype=dtype)
    eye = jnp.eye(2, dtype=dt.dtype)
    return LinearDynamics(eye, (jnp.asarray(sigma_w, dt.dtype) * dt) ** 2 * eye)


def constant_velocity(dt, sigma_w, dtype=None) -> LinearDynamics:
    """Constant-velocity model, eqs. (3.22) and (5.10f-g).

    ``F = [[I, T I], [0, I]]`` and ``Q = sigma_w^2 G G^T`` with ``G = [(T^2/2) I; T I]``:
    ``sigma_w`` [m/s^2] is a random acceleration held over one interval.

    Args:
        dt: sampling interval T [s].
        sigma_w: process-noise standard deviation [m/s^2].
        dtype: array dtype (default: JAX's default float).

    Returns:
        :class:`LinearDynamics` with ``(4, 4)`` matrices for the state ``(x, y, v_x, v_y)``.
    """
    dt = jnp.asarray(dt, dtype=dtype)
    eye = jnp.eye(2, dtype=dt.dtype)
    zero = jnp.zeros((2, 2), dt.dtype)
    F = jnp.block([[eye, dt * eye], [zero, eye]])
    G = jnp.concatenate([0.5 * dt**2 * eye, dt * eye], axis=0)
    Q = jnp.asarray(sigma_w, dt.dtype) ** 2 * G @ G.T
    return LinearDynamics(F, Q)


def position_selector(state_dim: int, dtype=None) -> jnp.ndarray:
    """``H = [I_2 0]`` of shape ``(2, state_dim)``: picks the position out of a state (5.10f)."""
    return jnp.eye(2, state_dim, dtype=dtype)
