"""Random processes and signal helpers shared by the sensor and GNSS models (numpy).

Every route draws from its own generator, so a route's numbers never depend on which
other routes share its batch; the helpers here are elementwise or act along the last
(time) axis only, which keeps batched results bit-identical to one-route results.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

_BLOCK = 16  # samples per block of the blocked linear recursion
_MIN_COEFF = float(np.exp(-2.0))  # coefficients below this are white anyway (tau < dt/2);
# the floor bounds exp(-cumsum(log a)) within a block by e^32, well inside float64


def per_route(rngs: Sequence[np.random.Generator], draw: Callable) -> np.ndarray:
    """Stack one draw per route: ``draw(rng) -> [...]`` gives ``[B, ...]``."""
    return np.stack([draw(rng) for rng in rngs])


def normal(
    rngs: Sequence[np.random.Generator], shape: tuple[int, ...], dtype=np.float64
) -> np.ndarray:
    """Standard normal draws ``[B, *shape]`` (float32 for 100 Hz noise: half float64's bytes)."""
    return per_route(rngs, lambda r: r.standard_normal(shape, dtype=dtype))


def uniform(rngs: Sequence[np.random.Generator], shape: tuple[int, ...]) -> np.ndarray:
    """Uniform [0, 1) draws ``[B, *shape]``."""
    return per_route(rngs, lambda r: r.random(shape))


def linear_recursion(drive: np.ndarray, coeff: np.ndarray) -> np.ndarray:
    """x_k = a_k x_{k-1} + u_k along the last axis, with x_{-1} = 0.

    Vectorised in blocks of 16 samples (a closed form inside each block, a carry between
    blocks), so the Python loop runs once per block, not per sample.

    Args:
      drive: ``[..., N]`` inputs u.
      coeff: ``[..., N]`` coefficients a in (0, 1] (broadcast against ``drive``).

    Returns:
      ``[..., N]`` float64.
    """
    u = np.asarray(drive, np.float64)
    a = np.broadcast_to(np.clip(coeff, _MIN_COEFF, 1.0), u.shape)
    n = u.shape[-1]
    nb = -(-n // _BLOCK)
    pad = [(0, 0)] * (u.ndim - 1) + [(0, nb * _BLOCK - n)]
    u = np.pad(u, pad).reshape(*u.shape[:-1], nb, _BLOCK)
    log_a = np.pad(np.log(a), pad).reshape(u.shape)
    c = np.cumsum(log_a, axis=-1)
    gain = np.exp(c)
    y = gain * np.cumsum(u * np.exp(-c), axis=-1)
    out = np.empty_like(y)
    carry = np.zeros(u.shape[:-2])
    for b in range(nb):
        out[..., b, :] = y[..., b, :] + gain[..., b, :] * carry[..., None]
        carry = out[..., b, -1]
    return out.reshape(*u.shape[:-2], nb * _BLOCK)[..., :n]


def gauss_markov(white: np.ndarray, coeff: np.ndarray, std: np.ndarray | float) -> np.ndarray:
    """First-order Gauss-Markov process with a stationary start, along the last axis.

    x_0 = s_0 w_0 and x_k = a_k x_{k-1} + s_k sqrt(1 - a_k^2) w_k, so with constant a and s
    the variance is s^2 throughout; where s changes the variance follows it with the
    process's own time constant (multipath grows in as a canyon begins).

    Args:
      white: ``[..., N]`` standard normal draws.
      coeff: ``[..., N]`` a_k = exp(-dt_k / tau_k).
      std: ``[..., N]`` or scalar stationary std s_k.

    Returns:
      ``[..., N]`` float64.
    """
    a = np.broadcast_to(np.clip(coeff, _MIN_COEFF, 1.0), white.shape)
    s = np.broadcast_to(std, white.shape)
    u = s * np.sqrt(1.0 - a**2) * white
    u[..., 0] = s[..., 0] * white[..., 0]
    return linear_recursion(u, a)


def delay(x: np.ndarray, steps: int) -> np.ndarray:
    """Delay along axis 1 (time of ``[B, T, ...]``) by whole samples, holding the first."""
    if steps <= 0:
        return x
    head = np.repeat(x[:, :1], steps, axis=1)
    return np.concatenate([head, x[:, :-steps]], axis=1)


def quantise(x: np.ndarray, quantum: float) -> np.ndarray:
    """Round to a multiple of ``quantum`` (no-op for quantum <= 0)."""
    if quantum <= 0:
        return x
    return np.round(x / quantum) * quantum


def normal_cdf(x: np.ndarray) -> np.ndarray:
    """Logistic approximation of the standard normal CDF (max error 0.01; numpy has no erf).

    Maps a unit Gauss-Markov process to a slowly varying uniform-like score in (0, 1).
    """
    return 1.0 / (1.0 + np.exp(-1.702 * x))


def cumtrapz(y: np.ndarray, dt: np.ndarray, initial: np.ndarray | float = 0.0) -> np.ndarray:
    """Trapezoidal running integral along the last axis: out_0 = initial.

    Args:
      y: ``[..., T]`` integrand at the sample times.
      dt: ``[..., T]`` spacing, dt_k = t_k - t_{k-1} (dt_0 unused).
      initial: value at sample 0, broadcast to ``[...]``.
    """
    inc = 0.5 * (y[..., 1:] + y[..., :-1]) * dt[..., 1:]
    zero = np.zeros((*y.shape[:-1], 1))
    return np.concatenate([zero, np.cumsum(inc, axis=-1)], axis=-1) + np.asarray(initial)[..., None]


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap to [-pi, pi)."""
    return np.mod(a + np.pi, 2.0 * np.pi) - np.pi
