"""Filtered regression without acceleration, excitation matrix, interval-excitation
freezing (paper eqs. 20-26, docs/method.md §7-§8) and the composite learning law with projection
(eq. 27, corrected as in docs/method.md §9).

Discrete-time formulation (dt fixed):
  * filters x_f' = a (x - x_f) are advanced with the zero-order-hold exact factor
    c = 1 - exp(-a dt) (exact for the piecewise-constant torque);
  * the window integrals Theta = int W_f^T W_f, N = int W_f^T tau_f over [t - t_d, t]
    are kept as a ring of K block sums of B = t_d / (K dt) steps: memory K (m^2 + m)
    instead of t_d/dt (m^2 + m). Exact while t < t_d (the window is then [0, t]); after
    that the window covers between (K-1) B and K B steps (length in [t_d - t_d/K, t_d]);
  * lambda_min is taken of the parameter-normalised matrix D Theta D, D = diag(theta_scale)
    (docs/method.md §12.13: the raw lambda_min is a units effect), and compared with sigma there.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.laws import linalg
from ncptc_jax.laws.torque import predefined_time_gain


class LearningGains(NamedTuple):
    """Traced gains of the learning part.

    Gamma: (m,) adaptation gains (diagonal Gamma);  a: scalar filter constant [1/s];
    T_e: scalar freeze time [s] (freeze='fixed');  sigma: scalar IE level (normalised);
    theta_scale: (m,) nominal magnitudes used for normalisation;  lower, upper: (m,)
    projection box;  v_floor: floor of V_eps inside its powers;  eps_gain: multiplier c_eps of the eps term
    (1 = the paper's law; a named departure when larger, see composite_update).
    """

    Gamma: jax.Array
    a: jax.Array
    T_e: jax.Array
    sigma: jax.Array
    theta_scale: jax.Array
    lower: jax.Array
    upper: jax.Array
    v_floor: jax.Array
    eps_gain: jax.Array


class FilterState(NamedTuple):
    """Filter states at the current sample and the previous inputs.

    Y1f, Y2f: (n, m); tauf: (n,); Y1p, Y2p: (n, m) regressor parts at the previous sample;
    taup: (n,) torque applied since the previous sample; started: bool (False at t0).
    """

    Y1f: jax.Array
    Y2f: jax.Array
    tauf: jax.Array
    Y1p: jax.Array
    Y2p: jax.Array
    taup: jax.Array
    started: jax.Array


class ExcitationState(NamedTuple):
    """Ring of block sums, running window sums and the frozen pair.

    blocks_T: (K, m, m), blocks_N: (K, m) completed blocks (slot idx is the one the block
    being accumulated will take, its old content is the oldest block);  cur_T (m, m),
    cur_N (m,): the block being accumulated;  sum_T (m, m), sum_N (m,): the K - 1 completed
    blocks other than slot idx (re-summed exactly once per block);  idx, count: int32
    scalars;  Theta_bar: (m, m); N_bar: (m,); lam_bar: scalar lambda_min(D Theta_bar D);
    lam_win: scalar lambda_min of the current window; ie_time: first t with lam_bar >= sigma
    (inf if never);  U (m, m), s (m,): eigendecomposition of Gamma^1/2 Theta_bar Gamma^1/2
    kept for the learning step when refresh = 'block' (zeros otherwise).

    excitation_step touches the ring only through ring_write and ring_sum_but, which
    dispatch on the container type of blocks_T / blocks_N (default: the stacked arrays).
    """

    blocks_T: jax.Array
    blocks_N: jax.Array
    cur_T: jax.Array
    cur_N: jax.Array
    sum_T: jax.Array
    sum_N: jax.Array
    idx: jax.Array
    count: jax.Array
    Theta_bar: jax.Array
    N_bar: jax.Array
    lam_bar: jax.Array
    lam_win: jax.Array
    ie_time: jax.Array
    U: jax.Array
    s: jax.Array


def split_regressor(arm, q, qd):
    """(Y1, Y2), each (n, m), with Y1 theta = H(q) qd and Y2 theta = -C^T qd + F qd + g,
    so that Y(q, qd, qd, qdd) theta = d/dt[Y1 theta] + Y2 theta (docs/method.md §7).

    Derived from any regressor: Y1 = Y(q,0,0,qd) - Y(q,0,0,0); H_dot qd is the jvp of
    Y1(., qd) along qd; Y2 = Y(q,qd,qd,0) - H_dot qd. An arm may provide a cheaper
    `split_regressor` of its own (the MJCF arms do).
    """
    if hasattr(arm, "split_regressor"):
        return arm.split_regressor(q, qd)
    z = jnp.zeros_like(qd)

    def y1(qq):
        return arm.regressor(qq, z, z, qd) - arm.regressor(qq, z, z, z)

    Y1, Hdot_qd = jax.jvp(y1, (q,), (qd,))
    Y2 = arm.regressor(q, qd, qd, z) - Hdot_qd
    return Y1, Y2


def filter_init(arm, q0, qd0):
    """Y1f(0) = Y1(0), Y2f(0) = 0, tau_f(0) = 0 (docs/method.md §7)."""
    Y1, Y2 = split_regressor(arm, q0, qd0)
    z = jnp.zeros((arm.n,), dtype=Y1.dtype)
    return FilterState(Y1, jnp.zeros_like(Y1), z, Y1, Y2, z, jnp.asarray(False))


def filtered_regressor(a, f: FilterState, Y1):
    """W_f = a (Y1 - Y1f) + Y2f, (n, m); tau_f = W_f theta up to integration error."""
    return a * (Y1 - f.Y1f) + f.Y2f


def filter_advance(a, dt, f: FilterState, Y1, Y2) -> FilterState:
    """Advance x_f' = a (x - x_f) from the previous sample to this one, exactly for a
    torque held over the step (zero-order hold) and for regressor parts varying linearly
    between the samples (first-order hold):
    x_f+ = e^{-a dt} x_f + (1 - e^{-a dt}) x0 + (x1 - x0) (1 - (1 - e^{-a dt}) / (a dt)).
    No-op at t0."""
    h = a * dt
    c0 = -jnp.expm1(-h)  # 1 - e^{-h}
    c1 = 1.0 - c0 / h
    c0 = jnp.where(f.started, c0, 0.0)
    c1 = jnp.where(f.started, c1, 0.0)
    foh = lambda xf, x0, x1: xf + c0 * (x0 - xf) + c1 * (x1 - x0)
    return FilterState(foh(f.Y1f, f.Y1p, Y1), foh(f.Y2f, f.Y2p, Y2), f.tauf + c0 * (f.taup - f.tauf),
                       Y1, Y2, f.taup, f.started)


def filter_commit(f: FilterState, tau) -> FilterState:
    """Record the torque applied from this sample on."""
    return f._replace(taup=tau, started=jnp.asarray(True))


def block_steps(t_d: float, blocks: int, dt: float) -> int:
    """Steps per block of the excitation ring (static): round(t_d / (blocks dt)), at least 1."""
    return max(1, int(round(t_d / (blocks * dt))))


def excitation_init(m, K, dtype):
    z = jnp.zeros((m, m), dtype)
    zm = jnp.zeros((m,), dtype)
    return ExcitationState(
        blocks_T=jnp.zeros((K, m, m), dtype), blocks_N=jnp.zeros((K, m), dtype), cur_T=z, cur_N=zm, sum_T=z, sum_N=zm,
        idx=jnp.int32(0), count=jnp.int32(0), Theta_bar=z, N_bar=zm, lam_bar=jnp.asarray(0.0, dtype),
        lam_win=jnp.asarray(0.0, dtype), ie_time=jnp.asarray(jnp.inf, dtype), U=jnp.eye(m, dtype=dtype), s=zm)


@functools.singledispatch
def ring_write(blocks, idx, wrap, new):
    """The ring `blocks` (K, ...) with slot idx set to `new` (...) where wrap, else unchanged.
    Dispatches on type(blocks): another ring container registers its own implementation,
    which must give the same numbers bit for bit."""
    return blocks.at[idx].set(jnp.where(wrap, new, blocks[idx]))


@functools.singledispatch
def ring_sum_but(blocks, idx):
    """The sum of the ring's K blocks (K, ...) minus slot idx, shape (...). Dispatches on
    type(blocks), as ring_write."""
    return jnp.sum(blocks, axis=0) - blocks[idx]


PARAM_SCALE_FLOOR = 1e-3  # relative to the largest parameter magnitude


def parameter_scale(theta):
    """(..., m) the scale s_i = max(|theta_i|, 1e-3 max_j |theta_j|) of each parameter
    (NumPy, host side), taken over the last axis; 1 where every theta_j is 0. The unit of
    "relative error" throughout: the per-parameter metrics (sim/metrics.py) measure
    |theta_hat_i - theta_i| / s_i against the true theta, and the IE test normalises the
    excitation matrix with D = diag(s) of the nominal theta (docs/method.md §12.13), so a
    parameter that is (near) 0, such as a product of inertia of a symmetric link, is
    measured against 1e-3 of the largest parameter in both, not against its own ~0 value."""
    a = np.abs(np.asarray(theta, dtype=np.float64))
    if a.shape[-1] == 0:
        return np.ones_like(a)
    top = a.max(axis=-1, keepdims=True)
    return np.where(top > 0, np.maximum(a, PARAM_SCALE_FLOOR * top), 1.0)


def lambda_min_normalised(Theta, theta_scale, eigh: str = "jacobi"):
    """The excitation level the IE test compares with sigma (docs/method.md §12.13); no
    gradient flows through it. With D = diag(theta_scale) (the nominal parameter scale),
    lambda_min(D Theta D) / (tr(D Theta D) / m), in [0, 1]: the least excited direction's
    share of the mean excitation (0 where the trace is 0). Dimensionless and independent
    of the window length, the torque units and the number of parameters, so one sigma
    means the same on any arm (sigma = 0.06: the least excited combination of relative
    parameter changes carries at least 6 % of the average).

    eigh: 'jacobi' (fused, see linalg.eigvalsh_min) | 'lapack'."""
    Tn = theta_scale[:, None] * Theta * theta_scale[None, :]
    Tn = 0.5 * (Tn + Tn.T)
    lam = linalg.eigvalsh_min(Tn, eigh)
    mean = jnp.trace(Tn) / Tn.shape[0]
    ok = mean > 0
    lam = jnp.where(ok, lam / jnp.where(ok, mean, 1.0), 0.0)
    return jax.lax.stop_gradient(lam)


def window(ex: ExcitationState):
    """(Theta (m, m), N (m,)) of the current window: the K - 1 completed blocks other than
    slot idx plus the block being accumulated (right after a block end: the K - 1 most
    recent blocks, as the per-step law of eq. 25 sees them)."""
    return ex.sum_T + ex.cur_T, ex.sum_N + ex.cur_N


def scaled_data_matrix(Gamma, Theta_bar):
    """S = Gamma^1/2 sym(Theta_bar) Gamma^1/2 (m, m): the matrix of the proximal learning step."""
    rg = jnp.sqrt(Gamma)
    return rg[:, None] * (0.5 * (Theta_bar + Theta_bar.T)) * rg[None, :]


def excitation_step(g: LearningGains, ex: ExcitationState, Wf, tauf, t, dt, block_steps: int,
                    freeze: str, monitor: bool = True, eigh: str = "auto", refresh: str = "step",
                    step_eigh: str = "lapack") -> ExcitationState:
    """Accumulate the window, then freeze per eq. (25) ('fixed': Theta_bar = Theta(t) for
    t < T_e) or by data ('best': keep the window with the largest lambda_min so far).

    Per step the cost is O(m^2): the block being accumulated gets dt W_f^T W_f and the
    window is the running sum of the other K - 1 blocks plus it. Everything that needs the
    whole ring or an eigensolve runs once per block, at the step that completes it
    (`wrap`), inside a `lax.cond`: `wrap` depends only on the step counter, which is not
    batched, so under vmap it stays a real branch (a per-step eigensolve of the monitor
    would otherwise be a large share of a batched step). There the K - 1 sum is recomputed
    exactly (no drift of a running subtraction), lambda_min is evaluated (the reported
    lambda_min / ie_time have block resolution t_d / K), and with freeze='best' a window can
    be taken.

    refresh='step' (the paper's eq. 25): Theta_bar, N_bar follow the window every step
    while t < T_e. refresh='block' (a named departure, README "Departures from the paper"): they are refreshed
    at block ends only, from the full window of the K completed blocks, and the
    eigendecomposition (U, s) of Gamma^1/2 Theta_bar Gamma^1/2 is computed there once, so
    the implicit learning step costs O(m^2) per step (composite_update with `cache`).
    """
    K = len(ex.blocks_T)  # the ring's slots, whatever its container
    dT = dt * (Wf.T @ Wf)
    dN = dt * (Wf.T @ tauf)
    cur_T, cur_N = ex.cur_T + dT, ex.cur_N + dN
    count = ex.count + 1
    wrap = count >= block_steps
    # the monitor's solver (`eigh`): 'auto' takes the fused Jacobi sweeps for small m and
    # LAPACK for large m (the sweeps' cost grows quickly with m); inside the cond it cannot
    # run concurrently with the learning step's LAPACK call, which depends on the cond's
    # outputs (two concurrent LAPACK eigensolves deadlocked jaxlib 0.10.2's CPU runtime,
    # linalg.eigvalsh_min). The real-time wrapper asks for 'lapack' (one environment, its
    # step run in order on one thread, where one LAPACK call is cheaper than the sweeps).
    if eigh not in ("auto", "jacobi", "lapack"):
        raise ValueError(f"eigh (the monitor's solver) must be 'auto', 'jacobi' or 'lapack', got {eigh!r}")
    mon = ("jacobi" if Wf.shape[-1] <= 16 else "lapack") if eigh == "auto" else eigh
    lam = lambda M: lambda_min_normalised(M, g.theta_scale, mon)
    if freeze not in ("fixed", "best"):
        raise ValueError(f"freeze must be 'fixed' or 'best', got {freeze!r}")
    if refresh not in ("step", "block"):
        raise ValueError(f"refresh must be 'step' or 'block', got {refresh!r}")

    # the ring write is a per-step O(m^2) in-place update (selected by wrap), kept out of
    # the cond so that no branch passes the whole ring through
    bT = ring_write(ex.blocks_T, ex.idx, wrap, cur_T)
    bN = ring_write(ex.blocks_N, ex.idx, wrap, cur_N)
    idx = jnp.where(wrap, (ex.idx + 1) % K, ex.idx)

    def at_block_end():
        full_T, full_N = ex.sum_T + cur_T, ex.sum_N + cur_N  # the K completed blocks: the whole window
        sum_T = ring_sum_but(bT, idx)  # the K - 1 most recent, summed exactly
        sum_N = ring_sum_but(bN, idx)
        # the window at a block end: the paper's per-step window has just dropped the
        # oldest block (K - 1 blocks); the block refresh takes the K completed ones
        if refresh == "step":
            win_T, win_N = sum_T, sum_N
            if freeze == "fixed":
                take = t < g.T_e
                Th = jnp.where(take, win_T, ex.Theta_bar)
                if monitor:  # both matrices in one batched solve (half the sweeps' operations)
                    lam_win, lam_bar = jax.vmap(lam)(jnp.stack([win_T, Th]))
                else:
                    lam_win, lam_bar = ex.lam_win, ex.lam_bar
            else:
                lam_win = lam(win_T)
                take = lam_win > ex.lam_bar
                Th = jnp.where(take, win_T, ex.Theta_bar)
                lam_bar = jnp.where(take, lam_win, ex.lam_bar)
            Nb = jnp.where(take, win_N, ex.N_bar)
            return jnp.zeros_like(cur_T), jnp.zeros_like(cur_N), sum_T, sum_N, Th, Nb, lam_bar, lam_win, ex.U, ex.s
        # refresh == "block": Theta_bar changes only here, so one eigensolve of the window
        # serves both lambda_min reports, and the learning step's eigendecomposition is
        # recomputed only when Theta_bar changed (a real branch for one environment). The
        # monitor uses the learning step's solver here (LAPACK by default: the fused
        # Jacobi sweeps are costly at large m), and the two solves are made to run
        # one after the other (a data dependence): two concurrent LAPACK eigensolves
        # deadlocked jaxlib 0.10.2's CPU runtime (see linalg.eigvalsh_min).
        win_T, win_N = full_T, full_N
        if monitor or freeze == "best":
            lam_win = lambda_min_normalised(win_T, g.theta_scale, step_eigh)
        else:
            lam_win = ex.lam_win
        take = (t < g.T_e) if freeze == "fixed" else (lam_win > ex.lam_bar)
        Th = jnp.where(take, win_T, ex.Theta_bar)
        Nb = jnp.where(take, win_N, ex.N_bar)
        lam_bar = jnp.where(take, lam_win, ex.lam_bar)
        S_new, _ = jax.lax.optimization_barrier((scaled_data_matrix(g.Gamma, Th), lam_win))
        s, U = jax.lax.cond(take, lambda: tuple(jax.lax.stop_gradient(linalg.eigh(S_new, step_eigh))),
                            lambda: (ex.s, ex.U))
        return jnp.zeros_like(cur_T), jnp.zeros_like(cur_N), sum_T, sum_N, Th, Nb, lam_bar, lam_win, U, s

    def within_block():
        Th, Nb = ex.Theta_bar, ex.N_bar
        if refresh == "step" and freeze == "fixed":
            take = t < g.T_e
            Th = jnp.where(take, ex.sum_T + cur_T, Th)
            Nb = jnp.where(take, ex.sum_N + cur_N, Nb)
        return cur_T, cur_N, ex.sum_T, ex.sum_N, Th, Nb, ex.lam_bar, ex.lam_win, ex.U, ex.s

    (cur_T, cur_N, sum_T, sum_N, Theta_bar, N_bar, lam_bar, lam_win, U, s) = jax.lax.cond(
        wrap, at_block_end, within_block)
    count = jnp.where(wrap, 0, count)
    ie_time = jnp.where((lam_bar >= g.sigma) & jnp.isinf(ex.ie_time), t, ex.ie_time)
    return ExcitationState(blocks_T=bT, blocks_N=bN, cur_T=cur_T, cur_N=cur_N, sum_T=sum_T, sum_N=sum_N, idx=idx,
                           count=count, Theta_bar=Theta_bar, N_bar=N_bar, lam_bar=lam_bar, lam_win=lam_win,
                           ie_time=ie_time, U=U, s=s)


def epsilon_gain(g: LearningGains, eps, Tc, eta):
    """kappa_eps = pi/(2 eta Tc) ((1/2 eps^T Gamma^-1 eps)^{-eta/2} + (.)^{eta/2}).

    Tc, eta: scalars, NCLPTC's predefined-time constants (NCLPTCGains.Tc, .eta: the same
    numbers as in kappa(s) of the torque law, eq. 35; they have one home)."""
    V = 0.5 * jnp.sum(eps**2 / g.Gamma)
    return predefined_time_gain(V, Tc, eta, g.v_floor)


def project(g: LearningGains, theta_hat):
    """Proj onto the box [lower, upper] (applied after the discrete update, docs/method.md §9)."""
    return jnp.clip(theta_hat, g.lower, g.upper)


def _step_weights(s, c, quadratic):
    """(f1, f2) of the proximal step: quadratic eps term: 1/(1 + c s^2), c s/(1 + c s^2);
    linear eps term: 1/(1 + c s), c/(1 + c s)."""
    if quadratic:
        d = 1.0 + c * s**2
        return 1.0 / d, c * s / d
    d = 1.0 + c * jnp.where(s >= 0.0, s, 0.0)  # S is PSD; round-off negatives are cut (slope 1 at 0)
    return 1.0 / d, c / d


@functools.partial(jax.custom_jvp, nondiff_argnums=(4, 5))
def spectral_step(S, c, v1, v2, quadratic=True, eigh="lapack"):
    """y = f1(S) v1 + f2(S) v2 for the symmetric PSD matrix S (m, m), f1, f2 of
    _step_weights, via eigh. Its JVP uses the Daleckii-Krein divided differences, so
    derivatives stay finite when eigenvalues coincide (S = 0 at t = 0) where eigh's own
    JVP divides by zero. eigh: 'lapack' | 'jacobi' (linalg.eigh; static)."""
    s, U = linalg.eigh(S, eigh)
    f1, f2 = _step_weights(s, c, quadratic)
    return U @ (f1 * (U.T @ v1) + f2 * (U.T @ v2))


def _divided(f, fp, s):
    ds = s[:, None] - s[None, :]
    close = jnp.abs(ds) <= 1e-9 * (1.0 + jnp.abs(s[:, None]) + jnp.abs(s[None, :]))
    safe = jnp.where(close, 1.0, ds)
    mid = 0.5 * (s[:, None] + s[None, :])
    return jnp.where(close, fp(mid), (f[:, None] - f[None, :]) / safe)


def _spectral_jvp(s, U, c, v1, v2, dS, dc, dv1, dv2, quadratic):
    """(y, dy) of y = U (f1(s) U^T v1 + f2(s) U^T v2) for S = U diag(s) U^T, with the
    Daleckii-Krein divided differences for the tangent dS of S (finite when eigenvalues
    coincide)."""
    f1, f2 = _step_weights(s, c, quadratic)
    a1, a2 = U.T @ v1, U.T @ v2
    y = U @ (f1 * a1 + f2 * a2)
    g1 = lambda x: _step_weights(x, c, quadratic)[0]
    g2 = lambda x: _step_weights(x, c, quadratic)[1]
    d1 = jax.vmap(jax.grad(g1))
    d2 = jax.vmap(jax.grad(g2))
    shape_fp = lambda d: (lambda x: d(x.ravel()).reshape(x.shape))
    F1 = _divided(f1, shape_fp(d1), s)
    F2 = _divided(f2, shape_fp(d2), s)
    dSu = U.T @ (0.5 * (dS + dS.T)) @ U
    dc1, dc2 = jax.jvp(lambda cc: _step_weights(s, cc, quadratic), (c,), (dc,))[1]
    dy_u = (F1 * dSu) @ a1 + (F2 * dSu) @ a2 + f1 * (U.T @ dv1) + f2 * (U.T @ dv2) + dc1 * a1 + dc2 * a2
    return y, U @ dy_u


@spectral_step.defjvp
def _spectral_step_jvp(quadratic, eigh, primals, tangents):
    S, c, v1, v2 = primals
    dS, dc, dv1, dv2 = tangents
    s, U = linalg.eigh(S, eigh)
    return _spectral_jvp(s, U, c, v1, v2, dS, dc, dv1, dv2, quadratic)


@functools.partial(jax.custom_jvp, nondiff_argnums=(6,))
def spectral_step_cached(S, U, s, c, v1, v2, quadratic=True):
    """spectral_step with the eigendecomposition S = U diag(s) U^T given (computed once per
    excitation block, refresh='block'): O(m^2). S itself is used only by the derivative,
    which is taken with respect to S (the tangents of U, s are ignored: they are functions
    of S), so forward-mode gradients equal spectral_step's."""
    f1, f2 = _step_weights(s, c, quadratic)
    return U @ (f1 * (U.T @ v1) + f2 * (U.T @ v2))


@spectral_step_cached.defjvp
def _spectral_step_cached_jvp(quadratic, primals, tangents):
    S, U, s, c, v1, v2 = primals
    dS, _, _, dc, dv1, dv2 = tangents
    return _spectral_jvp(s, U, c, v1, v2, dS, dc, dv1, dv2, quadratic)


def implicit_data_step(Gamma, Theta_bar, c, v1, n, quadratic=True, eigh="lapack", cache=None):
    """G^1/2 y for y = f1(S) v1 + f2(S) G^1/2 n, S = G^1/2 Theta_bar G^1/2 (the proximal
    step of a data term, in z = G^-1/2 theta coordinates); cache = (U, s) of S when it was
    computed once per block (refresh='block'), else an eigensolve here."""
    rg = jnp.sqrt(Gamma)
    S = scaled_data_matrix(Gamma, Theta_bar)
    if cache is None:
        z = spectral_step(S, c, v1, rg * n, quadratic, eigh)
    else:
        z = spectral_step_cached(S, cache[0], cache[1], c, v1, rg * n, quadratic)
    return rg * z


def composite_update(g: LearningGains, theta_hat, Theta_bar, N_bar, Y, sigma, dt, step: str = "implicit",
                     eigh: str = "lapack", cache=None, *, Tc, eta):
    """One step of the composite learning law (27), corrected sign (docs/method.md §9):

    theta_hat' = Gamma [ c_eps kappa_eps Theta_bar^T Gamma eps - Y^T sigma ],  eps = N_bar - Theta_bar theta_hat,

    with c_eps = g.eps_gain (1 in the paper) and kappa_eps of `epsilon_gain` with the
    predefined-time constants Tc, eta (keyword-only scalars: NCLPTCGains.Tc, .eta).

    step='explicit': forward Euler of the law as printed.
    step='implicit': backward Euler in the eps term (departure, docs/method.md §12.10):
        (I + dt k A) theta+ = theta + dt Gamma (k Theta_bar^T Gamma N_bar - Y^T sigma),  k = c_eps kappa_eps,
        A = Gamma Theta_bar^T Gamma Theta_bar.
      Since Theta_bar is symmetric and Gamma diagonal, A = G^1/2 S^2 G^-1/2 with the symmetric
      S = G^1/2 Theta_bar G^1/2, so the solve is done through eigh(S):
      theta+ = G^1/2 U diag(1 / (1 + dt k s_i^2)) U^T G^-1/2 b, evaluated per eigen-direction
      as w (z - dt t) + dt k s w n (z, n, t: theta, the data and the tracking term in those
      coordinates) so that no large terms cancel: stable for any gain, also in float32. It is the proximal (regularised least-squares) step of the
      eps term: a large gain turns it into a least-squares reset to Theta_bar^-1 N_bar along
      the excited directions while the tracking term keeps acting along the others.
    cache: (U, s) of S kept in the ExcitationState (refresh='block'): the same step without
      an eigensolve, O(m^2).
    Returns (theta_hat+ (m,), eps (m,)).
    """
    eps = N_bar - Theta_bar @ theta_hat
    kap = g.eps_gain * epsilon_gain(g, eps, Tc, eta)
    G = g.Gamma
    track = Y.T @ sigma
    if step == "explicit":
        new = theta_hat + dt * G * (kap * (Theta_bar.T @ (G * eps)) - track)
    elif step == "implicit":
        rg = jnp.sqrt(G)
        # in z = G^-1/2 theta: z+ = w (z - dt t) + c s w n, with w = 1/(1 + c s^2) per
        # eigen-direction of S, n = G^1/2 N_bar, t = G^1/2 Y^T sigma; no large terms cancel
        new = implicit_data_step(G, Theta_bar, dt * kap, theta_hat / rg - dt * rg * track, N_bar, True, eigh, cache)
    else:
        raise ValueError(f"learning step must be 'implicit' or 'explicit', got {step!r}")
    return project(g, new), eps
