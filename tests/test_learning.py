import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ncptc_jax.laws import learning
from ncptc_jax.models import two_link
from ncptc_jax.app.api import simulate

from helpers import short_config


def _lg(m=7, Gamma=None, eps_gain=1.0):
    f = jnp.asarray
    G = jnp.ones(m) * 0.5 if Gamma is None else Gamma
    return learning.LearningGains(Gamma=G, a=f(20.0), T_e=f(0.3), sigma=f(0.06), theta_scale=jnp.ones(m),
                                  lower=-10 * jnp.ones(m), upper=10 * jnp.ones(m), v_floor=f(1e-12), eps_gain=f(eps_gain))


PT = dict(Tc=0.8, eta=0.5)  # NCLPTC's predefined-time constants of the eps term


def test_implicit_step_equals_direct_solve():
    rng = np.random.default_rng(0)
    m = 7
    A = rng.normal(size=(m, m))
    Theta = jnp.asarray(A @ A.T + 0.1 * np.eye(m))
    N = jnp.asarray(rng.normal(size=m))
    Y = jnp.asarray(rng.normal(size=(2, m)))
    sigma = jnp.asarray(rng.normal(size=2))
    th = jnp.asarray(rng.normal(size=m)) * 0.1
    G = jnp.asarray(rng.uniform(0.1, 2.0, m))
    g = _lg(m, G, eps_gain=3.0)
    dt = 1e-3
    new, eps = learning.composite_update(g, th, Theta, N, Y, sigma, dt, "implicit", **PT)
    kap = g.eps_gain * learning.epsilon_gain(g, N - Theta @ th, **PT)
    Amat = G[:, None] * (Theta.T * G[None, :]) @ Theta
    b = th + dt * G * (kap * Theta.T @ (G * N) - Y.T @ sigma)
    direct = np.linalg.solve(np.eye(m) + dt * kap * np.asarray(Amat), np.asarray(b))
    np.testing.assert_allclose(new, np.clip(direct, -10, 10), rtol=1e-9, atol=1e-12)


def test_explicit_step_is_the_printed_law():
    rng = np.random.default_rng(1)
    m = 7
    A = rng.normal(size=(m, m))
    Theta, N = jnp.asarray(A @ A.T), jnp.asarray(rng.normal(size=m))
    Y, sigma, th = jnp.asarray(rng.normal(size=(2, m))), jnp.asarray(rng.normal(size=2)), jnp.zeros(m)
    g = _lg(m)
    new, eps = learning.composite_update(g, th, Theta, N, Y, sigma, 1e-3, "explicit", **PT)
    kap = learning.epsilon_gain(g, eps, **PT)
    expect = th + 1e-3 * g.Gamma * (kap * Theta.T @ (g.Gamma * eps) - Y.T @ sigma)
    np.testing.assert_allclose(new, expect, rtol=1e-12)


def test_large_gain_is_a_least_squares_reset():
    rng = np.random.default_rng(2)
    m = 7
    A = rng.normal(size=(m, m))
    Theta = jnp.asarray(A @ A.T + np.eye(m))
    theta_true = jnp.asarray(rng.uniform(-1, 1, m))
    g = _lg(m, eps_gain=1e12)
    new, _ = learning.composite_update(g, jnp.zeros(m), Theta, Theta @ theta_true, jnp.zeros((2, m)), jnp.zeros(2), 1e-3, **PT)
    np.testing.assert_allclose(new, theta_true, rtol=1e-6, atol=1e-8)


def test_projection_box():
    g = _lg()
    out = learning.project(g, jnp.array([-20.0, 20.0, 0.0, 5.0, -5.0, 11.0, -11.0]))
    np.testing.assert_array_equal(out, [-10, 10, 0, 5, -5, 10, -10])


def test_filtered_identity_along_closed_loop():
    """tau_f = W_f theta along a closed-loop trajectory (docs/method.md §7-§8), and Theta theta = N."""
    cfg = short_config(horizon=0.5, **{"run.dtype": "float64"})
    from ncptc_jax.app import build
    from ncptc_jax.sim import rollout

    b = build.build(cfg)
    scn, p = b.scenario, b.params

    @jax.jit
    def go(p):
        c = rollout.init_carry(scn, p)
        c, _ = jax.lax.scan(lambda c, _: rollout.control_step(scn, p, c), c, None, length=scn.steps)
        return c

    c = go(p)
    arm = two_link.TwoLinkArm()
    q, qd = c.plant.q, c.plant.qd
    Y1, _ = learning.split_regressor(arm, q, qd)
    Wf = learning.filtered_regressor(p.gains.learn.a, c.ctrl.filt, c.ctrl.filt.Y1p)
    theta = jnp.asarray(b.theta)
    np.testing.assert_allclose(Wf @ theta, c.ctrl.filt.tauf, rtol=2e-3, atol=2e-3)
    Theta = c.ctrl.exc.Theta_bar
    N = c.ctrl.exc.N_bar
    assert float(jnp.linalg.norm(N - Theta @ theta) / jnp.linalg.norm(N)) < 1e-3


def test_excitation_ring_matches_full_window():
    """Block sums: exact while t < t_d, then a window of between (K-1)B and KB steps."""
    m, K, B = 3, 4, 5
    g = _lg(m)
    ex = learning.excitation_init(m, K, jnp.float64)
    rng = np.random.default_rng(3)
    Ws = [jnp.asarray(rng.normal(size=(2, m))) for _ in range(40)]
    step = jax.jit(lambda ex, W: learning.excitation_step(g, ex, W, jnp.zeros(2), 0.0, 1.0, B, "fixed"))
    window = jax.jit(lambda ex: learning.window(ex)[0])
    for k, W in enumerate(Ws):
        ex = step(ex, W)
        Theta = np.asarray(window(ex))
        steps_in = (k + 1) if k + 1 <= K * B - 1 else (K - 1) * B + ((k + 1) % B)
        expect = sum(np.asarray(w.T @ w) for w in Ws[k + 1 - steps_in:k + 1])
        np.testing.assert_allclose(Theta, expect, rtol=1e-12, atol=1e-12)


def test_lambda_min_is_taken_once_per_block_and_exact_there():
    """The monitor runs at the step completing a block (lax.cond on the unbatched counter):
    constant inside a block, lambda_min(D Theta D) / (tr(D Theta D) / m) of the window at block ends,
    and lam_bar the same of Theta_bar (both solved in one batched call, with either solver);
    for freeze='fixed' Theta_bar follows Theta every step until T_e regardless; under vmap the
    same values come out per environment."""
    m, K, B = 3, 4, 5
    g = _lg(m)._replace(theta_scale=jnp.asarray([1.0, 2.0, 0.5]), T_e=jnp.asarray(12.0))
    rng = np.random.default_rng(4)
    Ws = jnp.asarray(rng.normal(size=(2, 30, 2, m)))
    D = np.diag([1.0, 2.0, 0.5])

    def normalised_min(M):
        DMD = D @ M @ D
        return np.linalg.eigvalsh(DMD)[0] / (np.trace(DMD) / m)

    for mon in ("auto", "lapack"):  # auto: the fused Jacobi sweeps at m = 3
        step = jax.jit(lambda ex, W, t: learning.excitation_step(g, ex, W, jnp.zeros(2), t, 1.0, B, "fixed",
                                                                 True, mon))
        ex = learning.excitation_init(m, K, jnp.float64)
        exs = jax.vmap(lambda _: learning.excitation_init(m, K, jnp.float64))(jnp.arange(2))
        vstep = jax.jit(jax.vmap(step, in_axes=(0, 0, None)))
        prev = float(ex.lam_win)
        for k in range(30):
            t = jnp.asarray(float(k))
            ex = step(ex, Ws[0, k], t)
            exs = vstep(exs, Ws[:, k], t)
            Theta = np.asarray(learning.window(ex)[0])
            if (k + 1) % B == 0:  # the default normalisation: lambda_min over the mean eigenvalue
                assert float(ex.lam_win) == pytest.approx(normalised_min(Theta), rel=1e-9, abs=1e-12)
                assert float(ex.lam_bar) == pytest.approx(normalised_min(np.asarray(ex.Theta_bar)),
                                                          rel=1e-9, abs=1e-12)
            else:
                assert float(ex.lam_win) == prev
            prev = float(ex.lam_win)
            if k < 12:
                np.testing.assert_allclose(ex.Theta_bar, Theta, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(exs.lam_win[0], ex.lam_win, rtol=1e-12, atol=1e-15)
        assert float(ex.lam_bar) != float(ex.lam_win)  # frozen at T_e: the two members differ


def test_paper_case_converges():
    cfg = short_config(horizon=1.0)
    b, traj, _ = simulate(cfg)
    th = traj.record.theta_hat
    err = np.linalg.norm(th - b.theta, axis=1) / np.linalg.norm(b.theta)
    assert err[-1] < 0.05
    assert int(traj.metrics.violations) == 0


def test_spectral_step_jvp_finite_at_degenerate_and_matches_fd():
    rng = np.random.default_rng(5)
    m = 5
    v1, v2 = jnp.asarray(rng.normal(size=m)), jnp.asarray(rng.normal(size=m))
    A = rng.normal(size=(m, m))
    for S in [jnp.zeros((m, m)), jnp.eye(m) * 0.3, jnp.asarray(A @ A.T)]:
        at_zero = not bool(jnp.any(S))
        dS = jnp.asarray(rng.normal(size=(m, m)))
        # at S = 0 only PSD directions keep S PSD (the linear step clips negative eigenvalues)
        dS = dS @ dS.T if at_zero else dS + dS.T
        for quad in (True, False):
            f = lambda x: learning.spectral_step(S + x * dS, 2.0 + x, v1 + x * v2, v2, quad)
            _, tan = jax.jvp(f, (0.0,), (1.0,))
            h = 1e-6
            fd = (f(h) - f(0.0)) / h if at_zero else (f(h) - f(-h)) / (2 * h)
            assert np.all(np.isfinite(tan))
            np.testing.assert_allclose(tan, fd, rtol=1e-4 if at_zero else 1e-5, atol=1e-5 if at_zero else 1e-6)


def test_update_gradients_finite_at_eps_zero_and_box_boundary():
    m = 7
    rng = np.random.default_rng(4)
    A = rng.normal(size=(m, m))
    Theta = jnp.asarray(A @ A.T)
    theta = jnp.asarray(rng.uniform(0.1, 1, m))
    g = _lg(m, eps_gain=1e3)._replace(lower=jnp.zeros(m))
    Y, sigma = jnp.asarray(rng.normal(size=(2, m))), jnp.zeros(2)
    for th0 in [theta, jnp.zeros(m)]:  # eps = 0 exactly; theta_hat on the box boundary
        f = lambda th, G: jnp.sum(learning.composite_update(g._replace(Gamma=G), th, Theta, Theta @ theta, Y, sigma, 1e-3, **PT)[0])
        gr = jax.grad(f, argnums=(0, 1))(th0, g.Gamma)
        assert all(np.all(np.isfinite(x)) for x in gr)
    gr = jax.grad(lambda e: learning.epsilon_gain(g, e, **PT))(jnp.zeros(m))
    assert np.all(np.isfinite(gr))


def test_block_refresh_takes_full_windows_at_block_ends_only():
    """refresh='block': Theta_bar, N_bar change only at block ends, where they equal the
    exact sum over the K completed blocks (the window of t_d), until T_e; (U, s) is the
    eigendecomposition of Gamma^1/2 Theta_bar Gamma^1/2 there."""
    m, K, B = 3, 4, 5
    G = jnp.asarray([0.5, 2.0, 1.0])
    g = _lg(m, G)._replace(T_e=jnp.asarray(27.0))
    rng = np.random.default_rng(9)
    Ws = [jnp.asarray(rng.normal(size=(2, m))) for _ in range(40)]
    taus = [jnp.asarray(rng.normal(size=2)) for _ in range(40)]
    step = jax.jit(lambda ex, W, tau, t: learning.excitation_step(g, ex, W, tau, t, 1.0, B, "fixed", refresh="block"))
    ex = learning.excitation_init(m, K, jnp.float64)
    prev = np.asarray(ex.Theta_bar)
    for k in range(40):
        ex = step(ex, Ws[k], taus[k], jnp.asarray(float(k)))
        if (k + 1) % B == 0 and k < 27:
            lo = max(0, k + 1 - K * B)
            expT = sum(np.asarray(w.T @ w) for w in Ws[lo:k + 1])
            expN = sum(np.asarray(w.T @ tt) for w, tt in zip(Ws[lo:k + 1], taus[lo:k + 1]))
            np.testing.assert_allclose(ex.Theta_bar, expT, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(ex.N_bar, expN, rtol=1e-12, atol=1e-12)
            S = np.sqrt(G)[:, None] * expT * np.sqrt(G)[None, :]
            np.testing.assert_allclose(np.asarray(ex.U) @ np.diag(ex.s) @ np.asarray(ex.U).T, S, atol=1e-10)
        else:
            np.testing.assert_array_equal(ex.Theta_bar, prev)
        prev = np.asarray(ex.Theta_bar)


def test_cached_step_equals_eigensolve_step_values_and_jvp():
    """composite_update with the kept eigendecomposition = with a fresh eigensolve, in value
    and in forward-mode derivative (with respect to theta_hat, Theta_bar and Gamma)."""
    rng = np.random.default_rng(10)
    m = 6
    A = rng.normal(size=(m, 3))
    Theta = jnp.asarray(A @ A.T)  # rank 3: repeated zero eigenvalues
    N = jnp.asarray(rng.normal(size=m))
    Y, sigma = jnp.asarray(rng.normal(size=(2, m))), jnp.asarray(rng.normal(size=2))
    g = _lg(m, jnp.asarray(rng.uniform(0.2, 2.0, m)), eps_gain=1e6)
    th = jnp.asarray(rng.normal(size=m))

    def both(th, Theta, G):
        gg = g._replace(Gamma=G)
        s, U = jnp.linalg.eigh(learning.scaled_data_matrix(G, Theta))
        a = learning.composite_update(gg, th, Theta, N, Y, sigma, 1e-3, "implicit", **PT)[0]
        b = learning.composite_update(gg, th, Theta, N, Y, sigma, 1e-3, "implicit", cache=jax.lax.stop_gradient((U, s)), **PT)[0]
        return a, b

    a, b = both(th, Theta, g.Gamma)
    np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
    dirs = (jnp.asarray(rng.normal(size=m)), jnp.asarray(rng.normal(size=(m, m))), jnp.asarray(rng.normal(size=m)))
    _, (ta, tb) = jax.jvp(both, (th, Theta, g.Gamma), dirs)
    assert np.all(np.isfinite(ta))
    np.testing.assert_allclose(ta, tb, rtol=1e-7, atol=1e-9)


def test_block_refresh_closed_loop_identifies_and_keeps_bounds():
    cfg = short_config(horizon=1.0, **{"learning.refresh": "block"})
    b, traj, _ = simulate(cfg)
    th = traj.record.theta_hat
    err = np.linalg.norm(th - b.theta, axis=1) / np.linalg.norm(b.theta)
    assert err[-1] < 0.05 and err[-1] < 0.5 * err[len(err) // 4]
    assert int(traj.metrics.violations) == 0


def test_rollout_clock_is_the_step_counter():
    """t = k dt from the integer counter, not an accumulated float32 sum (1.3 ms behind at
    7 s): the samples at whole seconds of a 7 s float32 run are whole to float32 rounding."""
    cfg = short_config(horizon=7.0, **{"run.dtype": "float32", "run.record_every": 1000,
                                       "learning.learn": False, "learning.monitor": False})
    _, traj, _ = simulate(cfg)
    t = np.asarray(traj.record.t)
    assert t.dtype == np.float32
    np.testing.assert_allclose(t, np.arange(7) * 1.0, atol=2e-6)


def test_ie_normalisation():
    """lambda_min(D Theta D) over its mean eigenvalue, in [0, 1] and invariant to the scale
    of Theta (window length, torque units); 0 for a zero window."""
    rng = np.random.default_rng(8)
    A = rng.normal(size=(5, 5))
    Theta = jnp.asarray(A @ A.T)
    d = jnp.asarray(rng.uniform(0.1, 3.0, 5))
    DTD = np.diag(d) @ np.asarray(Theta) @ np.diag(d)
    ev = np.linalg.eigvalsh(DTD)
    tr = learning.lambda_min_normalised(Theta, d, "lapack")
    assert float(tr) == pytest.approx(ev[0] / ev.mean(), rel=1e-9) and 0 <= float(tr) <= 1
    assert float(learning.lambda_min_normalised(1e4 * Theta, d, "lapack")) == pytest.approx(float(tr), rel=1e-9)
    assert float(learning.lambda_min_normalised(jnp.eye(5), jnp.ones(5), "lapack")) == pytest.approx(1.0)
    assert float(learning.lambda_min_normalised(jnp.zeros((5, 5)), d, "lapack")) == 0.0
