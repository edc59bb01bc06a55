"""Symmetric eigendecompositions of the small (m, m) matrices of the learning law.

Two methods, chosen statically (`method`):

* ``"lapack"``: ``jnp.linalg.eigh`` (LAPACK on CPU, cuSOLVER on GPU). Exact to round-off,
  but on a GPU each call is a library kernel outside XLA's fusions.
* ``"jacobi"``: cyclic Jacobi with the round-robin (parallel) ordering and a fixed number of
  sweeps, written in plain jnp (static permutations, elementwise rotations): no library
  call, so it vectorises over a batch like any other op and never meets LAPACK's threading
  (see eigvalsh_min). On a GPU it is slower than cuSOLVER inside the control loop, so
  'lapack' stays the default of the learning step.
  Jacobi converges quadratically; `sweeps` (default 8 for m <= 8, 10 up to 16, 15 above)
  reaches round-off in float32 and float64 on random, repeated-eigenvalue and
  ill-conditioned (1e8) matrices (tests/test_linalg.py). The sweeps run as a loop, the
  rounds inside unrolled.

Neither is differentiated: callers use the decomposition inside custom JVP rules
(learning.spectral_step) or under stop_gradient (lambda_min).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

METHODS = ("lapack", "jacobi")


@functools.lru_cache(maxsize=64)
def _round_robin(M: int):
    """(rounds, M/2) index arrays p, q: every pair of 0..M-1 exactly once per sweep, disjoint
    within a round (circle method), and per round the permutation `perm` that puts the
    pairs' p rows first and q rows next, with its inverse."""
    players = list(range(M))
    P, Q = [], []
    for _ in range(M - 1):
        pairs = [(players[i], players[M - 1 - i]) for i in range(M // 2)]
        P.append([min(a, b) for a, b in pairs])
        Q.append([max(a, b) for a, b in pairs])
        players = [players[0]] + [players[-1]] + players[1:-1]
    P, Q = np.array(P), np.array(Q)
    perm = np.concatenate([P, Q], axis=1)  # (rounds, M)
    inv = np.argsort(perm, axis=1)
    return P, Q, perm, inv


def _jacobi(S, sweeps: int, vectors: bool = True):
    m = S.shape[-1]
    M = m + (m % 2)
    A = S
    if M != m:  # pad with a decoupled diagonal entry; it is never rotated (off-diagonal 0)
        A = jnp.pad(A, ((0, 1), (0, 1)))
    V = jnp.eye(M, dtype=S.dtype)
    P, Q, perm, inv = _round_robin(M)
    h = M // 2

    def sweep(_, AV):
        A, V = AV
        for r in range(M - 1):  # one sweep: every pair once, M/2 disjoint rotations per round
            p, q = P[r], Q[r]
            app, aqq, apq = A[p, p], A[q, q], A[p, q]
            d = aqq - app  # the smaller of the two zeroing angles, |phi| <= pi/4 (0 when apq = 0)
            phi = 0.5 * jnp.arctan2(2.0 * apq * jnp.where(d >= 0.0, 1.0, -1.0), jnp.abs(d))
            c, s = jnp.cos(phi), jnp.sin(phi)
            # A <- J^T A J with J[p,p] = J[q,q] = c, J[p,q] = s, J[q,p] = -s, for all pairs at once
            Ar = A[perm[r]]  # rows p..., q...
            rp, rq = Ar[:h], Ar[h:]
            A = jnp.concatenate([c[:, None] * rp - s[:, None] * rq, s[:, None] * rp + c[:, None] * rq])[inv[r]]
            Ac = A[:, perm[r]]
            cp, cq = Ac[:, :h], Ac[:, h:]
            A = jnp.concatenate([c[None] * cp - s[None] * cq, s[None] * cp + c[None] * cq], axis=1)[:, inv[r]]
            if vectors:
                Vc = V[:, perm[r]]
                vp, vq = Vc[:, :h], Vc[:, h:]
                V = jnp.concatenate([c[None] * vp - s[None] * vq, s[None] * vp + c[None] * vq], axis=1)[:, inv[r]]
        return A, V

    # the sweeps are a loop (small graph, fast compile); the rounds inside are unrolled
    A, V = jax.lax.fori_loop(0, sweeps, sweep, (A, V))
    w = jnp.diagonal(A)[:m]
    return w, V[:m, :m]


def _sweeps(m, sweeps):
    return sweeps if sweeps is not None else (8 if m <= 8 else 10 if m <= 16 else 15)


def eigh(S, method: str = "lapack", sweeps: int | None = None):
    """(w (m,), U (m, m)) with S = U diag(w) U^T for symmetric S (m, m). Eigenvalues are
    ascending for 'lapack' and unordered for 'jacobi'. Not meant to be differentiated."""
    if method == "lapack":
        return jnp.linalg.eigh(S)
    if method == "jacobi":
        return _jacobi(S, _sweeps(S.shape[-1], sweeps))
    raise ValueError(f"eigh method must be one of {METHODS}, got {method!r}")


def eigvalsh_min(S, method: str = "jacobi", sweeps: int | None = None):
    """Smallest eigenvalue of symmetric S (m, m), no gradient. Jacobi (eigenvalues only)
    by default: it keeps the monitor out of LAPACK, so a control step makes at most one
    library call (two concurrent LAPACK eigensolves per step deadlocked jaxlib 0.10.2's CPU
    runtime in batched rollouts)."""
    S = jax.lax.stop_gradient(S)
    if method == "lapack":
        return jnp.linalg.eigvalsh(S)[0]
    if method == "jacobi":
        return jnp.min(_jacobi(S, _sweeps(S.shape[-1], sweeps), vectors=False)[0])
    raise ValueError(f"eigh method must be one of {METHODS}, got {method!r}")
