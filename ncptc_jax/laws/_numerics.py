"""Gradient-safe elementwise helpers (the double-where pattern of optax/MJX).

Every power, log and division in the library that can meet zero or a boundary goes
through one of these, so that values *and* gradients stay finite.
"""
from __future__ import annotations

import jax.numpy as jnp


def safe_pow_abs(x, p, tiny=1e-30):
    """|x|**p computed as exp(p ln|x|), with |0|**p := 1 when p == 0 limit is taken.

    Used for the variable exponent of the NFPTSM (docs/method.md §5), where p(x) -> 0 as x -> 0
    and |x|**p(x) -> 1. Values and gradients are finite at x = 0.
    x, p: broadcastable arrays.
    """
    ax = jnp.abs(x)
    ok = ax > tiny
    ax_safe = jnp.where(ok, ax, 1.0)
    return jnp.where(ok, jnp.exp(p * jnp.log(ax_safe)), jnp.ones_like(ax))


def floored_pow(v, p, floor):
    """max(v, floor)**p with a finite gradient everywhere (floor > 0)."""
    ok = v > floor
    v_safe = jnp.where(ok, v, floor)
    return jnp.exp(p * jnp.log(v_safe))


def safe_div(num, den, tiny=1e-30):
    """num / den, returning 0 where |den| <= tiny (finite gradients)."""
    ok = jnp.abs(den) > tiny
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), jnp.zeros_like(num))


def sat(x):
    """Unit saturation clip(x, -1, 1)."""
    return jnp.clip(x, -1.0, 1.0)


def soft_sat(x, r=0.5):
    """C^1 unit saturation: x for |x| <= 1 - r, 1 for |x| >= 1 + r, and the quadratic
    sign(x) (a - (a - 1 + r)^2 / (4 r)) between (a = |x|); within r/4 of sat everywhere."""
    a = jnp.abs(x)
    mid = a - (a - 1.0 + r) ** 2 / (4.0 * r)
    outer = jnp.sign(x) * jnp.where(a >= 1.0 + r, 1.0, mid)
    return jnp.where(a <= 1.0 - r, x, outer)  # x itself near 0: slope 1 at x = 0 (sign(x)|x| has 0 there)


def switch_fn(kind: str, width: float = 0.5):
    """The stand-in for sgn used in boundary layers (static): 'sat', 'tanh' or 'softsat'
    (soft_sat with r = width: C^1, the tuner's gradient surrogate for sat)."""
    if kind == "sat":
        return sat
    if kind == "tanh":
        return jnp.tanh
    if kind == "softsat":
        return lambda x: soft_sat(x, width)
    raise ValueError(f"switch must be 'sat', 'tanh' or 'softsat', got {kind!r}")
