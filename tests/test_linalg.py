"""The fused Jacobi eigensolver (linalg) against LAPACK (numpy), and the learning step
with either solver."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ncptc_jax.laws import learning
from ncptc_jax.laws import linalg


def _sym(rng, m, cond, repeated=False):
    U, _ = np.linalg.qr(rng.normal(size=(m, m)))
    s = np.logspace(-cond, 0, m)
    if repeated and m > 2:
        s[: m // 2] = s[0]
    return U @ np.diag(s) @ U.T, s


@pytest.mark.parametrize("m", [1, 2, 3, 7, 9, 16, 30])
@pytest.mark.parametrize("cond", [0, 8])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_jacobi_matches_lapack(m, cond, dtype):
    rng = np.random.default_rng(m + 100 * cond)
    S, s = _sym(rng, m, cond, repeated=(cond == 0))
    w, V = jax.jit(lambda S: linalg.eigh(S, "jacobi"))(jnp.asarray(S, dtype))
    w, V = np.asarray(w, float), np.asarray(V, float)
    tol = 2e-5 if dtype == jnp.float32 else 1e-12
    np.testing.assert_allclose(np.sort(w), np.linalg.eigvalsh(S), atol=tol * np.abs(s).max())
    np.testing.assert_allclose(V @ np.diag(w) @ V.T, S, atol=10 * tol)
    np.testing.assert_allclose(V.T @ V, np.eye(m), atol=10 * tol)
    lam = float(linalg.eigvalsh_min(jnp.asarray(S, dtype)))
    assert abs(lam - s.min()) <= tol * max(1.0, abs(s).max())


def test_jacobi_zero_and_diagonal_are_exact():
    for S in (np.zeros((7, 7)), np.diag(np.arange(7.0))):
        w, V = linalg.eigh(jnp.asarray(S), "jacobi")
        np.testing.assert_array_equal(np.asarray(w), np.diag(S))
        np.testing.assert_array_equal(np.asarray(V), np.eye(7))


def test_jacobi_batches_under_vmap():
    rng = np.random.default_rng(3)
    Ss = np.stack([_sym(rng, 7, 4)[0] for _ in range(5)])
    w = jax.vmap(lambda S: linalg.eigh(S, "jacobi")[0])(jnp.asarray(Ss))
    np.testing.assert_allclose(np.sort(np.asarray(w), axis=1), np.linalg.eigvalsh(Ss), atol=1e-12)


def test_unknown_method_names_choices():
    with pytest.raises(ValueError, match="lapack"):
        linalg.eigh(jnp.eye(2), "qr")


def test_spectral_step_same_with_either_solver_values_and_jvp():
    rng = np.random.default_rng(0)
    S = jnp.asarray(_sym(rng, 7, 6)[0])
    v1, v2 = jnp.asarray(rng.normal(size=7)), jnp.asarray(rng.normal(size=7))
    dS = jnp.asarray(_sym(rng, 7, 0)[0])
    for quad in (True, False):
        outs = [jax.jvp(lambda S, c: learning.spectral_step(S, c, v1, v2, quad, e), (S, 3.0), (dS, 1.0))
                for e in ("lapack", "jacobi")]
        np.testing.assert_allclose(outs[0][0], outs[1][0], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(outs[0][1], outs[1][1], rtol=1e-8, atol=1e-10)
