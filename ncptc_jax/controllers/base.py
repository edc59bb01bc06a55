"""The one controller interface every controller of the library implements.

A controller is a frozen dataclass holding static structure only (the arm, dt, options);
its numbers live in a gains NamedTuple (traced) and its memory in a state NamedTuple:

    state = ctrl.init(gains, t0, q0, qd0, ref)
    tau, state, info = ctrl.step(gains, state, t, q, qd, ref)

`info` is a :class:`StepInfo`. Everything is pure and jittable; vmap over gains, states
or references works unchanged.
"""
from __future__ import annotations

from typing import NamedTuple, Protocol

import jax


class StepInfo(NamedTuple):
    """Per-step diagnostics common to all controllers.

    theta_hat: (m,) current estimate (the true-size zero vector for model-free controllers);
    lambda_min: scalar lambda_min of the normalised frozen excitation matrix (0 if none);
    ie_time: scalar first time IE held (inf if never / not applicable).
    """

    theta_hat: jax.Array
    lambda_min: jax.Array
    ie_time: jax.Array


class Controller(Protocol):
    name: str
    learns: bool

    def init(self, gains, t0, q0, qd0, ref): ...

    def step(self, gains, state, t, q, qd, ref): ...
