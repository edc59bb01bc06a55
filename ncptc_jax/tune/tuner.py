"""The tuning problem (docs/method.md §13): decision variables, batches, the cost and its
gradients, for NCLPTC and for every baseline.

Decision variables u (a pytree of scalars, or of (n,) leaves for k, mu, lam, omega with
TuneSpec.per_joint, and an (m,) Gamma with TuneSpec.gamma = 'diagonal') map to gains that
satisfy the constraints *by construction* at every iterate: for NCLPTC the predefined-time
constraints iota = lam/(1+mu) > 1 and omega >= 1/(k(iota-1)) + e^{lam/2e}/k
(`controllers/nclptc.py: PredefinedTimeTuning`), for a baseline positive multipliers of
its configured gains (`controllers/registry.py: MultiplierTuning`). Every u is a log
scale: u = 0 is the configured controller's excess over each floor, du a relative change.

The cost of one rollout is a weighted sum of streaming metrics (`cost_terms`): tracking
ISE, effort, total variation of tau, a barrier on the smallest performance-bound margin,
and, for an identification-aware tune, the mean squared relative error of the estimated
parameters at the end of the rollout (floored as the metrics floor it), the same error
averaged over the window from T_f = T_s + T_c + T_e on, and the depth of bound violations
over time. The tuning cost is its mean over a batch (`make_cost`), with a tail term for
a tune over a distribution: the mean barrier over the worst fraction of the batch (a CVaR
of the smallest margin, `tail_terms`).

Gradients (`value_and_grad`): forward mode (jacfwd: its cost grows with the number of
variables p, no per-step memory) or reverse mode through the scan (a cost independent of
p; memory bounded by the rollout's nested checkpointing, `sim/rollout.py: nested_scan`).
`plan_gradient` picks the mode and the checkpoint depth from p, the horizon and the
residual memory a plain reverse pass would need.

Surrogate gradients (`surrogate`): NCLPTC's boundary-layer switch sat(zeta/delta) has a
kink at |zeta| = delta that the 1 kHz loop crosses many times, so the cost as a function
of the gains is a sawtooth at fine scale and the exact pathwise derivative is the slope of
one tooth, not of the trend (`benchmarks/tuning_gradients.py` measures both). The tuner
follows the gradient of the same controller with sat replaced by a smooth switch
('softsat', C^1, of half-width `tuning.surrogate_width`), while every cost it compares,
the held-out check and the black boxes evaluate the controller as configured (sat). The
controller's reference acceleration is the time derivative of its reference velocity,
sat's derivative included, so a surrogate changes the closed loop, not only its gradient:
a wide switch is smooth but moves the optimum, a narrow one is close to sat but ripples
like it. A list of widths (a continuation, `loop.surrogate_widths`) narrows it in stages.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.controllers import registry
from ncptc_jax.laws import learning
from ncptc_jax.models import plants
from ncptc_jax.sim import rollout


class TuneSpec(NamedTuple):
    """Floors of the tuning map and weights of the cost (every number static)."""

    k_min: float = 0.1
    mu_min: float = 0.05
    iota_margin_min: float = 1e-3
    Tc_floor: float = 0.3
    w_ise: float = 1.0
    w_effort: float = 1e-4
    w_tv: float = 1e-5
    w_barrier: float = 1e-3
    barrier_level: float = 0.05
    w_param: float = 0.0      # mean over parameters of ((theta_hat_i - theta_i) / s_i)^2 at the end
    w_violation: float = 0.0  # integral of max(0, -margin) dt [s]
    # mean over the samples from T_f on (the recorded ones at t >= T_f and the end) of the
    # mean over parameters of ((theta_hat_i - theta_i) / s_i)^2; T_f = window_from + T_c
    w_param_window: float = 0.0
    window_from: float = 0.0  # max_j T_s,j + T_e [s] (static; T_c is tuned)
    per_joint: bool = False   # NCLPTC: k, mu, lam, omega one per joint (else one shared scalar each)
    gamma: str = "scalar"     # NCLPTC: 'scalar' one Gamma multiplier, 'diagonal' one per parameter
    caps: tuple = ()          # NCLPTC: ((name, cap of its excess), ...); () = nclptc.CAPS
    # NCLPTC: the configured k, one per joint, held fixed instead of tuned (the scalar map uses
    # their mean); () tunes k. k enters the law only through omega k (nclptc.PredefinedTimeTuning)
    k_fixed: tuple = ()
    # the tail term: w_tail x the mean barrier over the tail_fraction of the batch with the
    # smallest margins (`tail_terms`)
    w_tail: float = 0.0
    tail_fraction: float = 0.1
    # NCLPTC: one multiplier of the configured robust gain nclptc.K_r (n,) tuned beside the
    # other gains (PredefinedTimeTuning)
    tune_K_r: bool = False


TERMS = ("ise", "effort", "tv", "barrier", "tail", "param", "param_window", "violation")
TRACKING_TERMS = ("ise", "effort", "tv", "barrier")


class Batch(NamedTuple):
    """A batch of B rollouts and what the identification term compares with.

    params: RolloutParams with a leading (B,) axis;  theta: (B, m) the true parameters of
    each member's plant (payload-scaled);  theta_scale: (B, m) their floored scale
    (learning.parameter_scale), the unit of the relative error;  payload: (B,) the payload
    factor of each member."""

    params: Any
    theta: jax.Array
    theta_scale: jax.Array
    payload: jax.Array


def tuning_map(name: str) -> registry.TuningMap:
    """The tuning map of controller `name`, from its registry entry (a registry.TuningMap:
    registry.MultiplierTuning or NCLPTC's PredefinedTimeTuning)."""
    return registry.get(name).tuning


def tunable(name: str, spec: TuneSpec | None = None) -> tuple:
    """The names of u for controller `name` under `spec` (default TuneSpec(): NCLPTC's six;
    without k where spec.k_fixed holds it, with K_r where spec.tune_K_r tunes it)."""
    return tuple(tuning_map(name).names_for(spec if spec is not None else TuneSpec()))


def init_u(gains, spec: TuneSpec, name: str = "nclptc"):
    """Unconstrained variables reproducing the given gains (joint-averaged scalars for
    NCLPTC without per_joint; zeros, i.e. multipliers of 1, for a baseline)."""
    return tuning_map(name).init_u(gains, spec)


def constrained(u, spec: TuneSpec, name: str = "nclptc"):
    """The tuned values from u, constraints exact: NCLPTC's (k, mu, lam, omega, Tc, Gamma
    multiplier), or a baseline's multipliers exp(u_g) > 0."""
    return tuning_map(name).constrained(u, spec)


def apply(gains, u, spec: TuneSpec, name: str = "nclptc"):
    """The controller's gains with u applied (traced: no recompilation per iterate)."""
    return tuning_map(name).apply(gains, u, spec)


def margins(u, spec: TuneSpec, name: str = "nclptc"):
    """(omega_margin, iota_margin) as the tuning.json reports them, the smallest over the
    joints with per-joint gains (None for a controller without a predefined-time bound)."""
    return tuning_map(name).margins(u, spec)


def as_number(x):
    """A gain for JSON/TOML: a float, or a list of floats for a per-joint gain."""
    a = np.asarray(x, np.float64)
    return float(a) if a.ndim == 0 else a.tolist()


def gains_dict(u, spec: TuneSpec, name: str) -> dict:
    """{gain: number or list} of u, for JSON."""
    return {k: as_number(x) for k, x in constrained(u, spec, name).items()}


def surrogate(scn: rollout.Scenario, kind: str = "softsat", width: float = 0.5) -> rollout.Scenario:
    """The scenario whose gradients the tuner follows: kind 'softsat' (of half-width `width`,
    _numerics.soft_sat) or 'tanh' replaces a controller's switch 'sat' by that smooth
    switch (same boundary layer delta; see the module docstring); 'none' (or a controller
    without a sat switch, as the baselines) returns `scn` itself."""
    if kind not in ("softsat", "tanh", "none"):
        raise ValueError(f"surrogate must be 'softsat', 'tanh' or 'none', got {kind!r}")
    c = scn.controller
    if kind == "none" or getattr(c, "switch", None) != "sat":
        return scn
    return dataclasses.replace(scn, controller=dataclasses.replace(c, switch=kind, switch_width=float(width)))


def _rel_sq(theta_hat, theta, theta_scale):
    """mean_i ((theta_hat_i - theta_i) / s_i)^2 over the arm's parameters (the leading m of
    theta_hat's last axis: bias terms appended by learning.bias_terms have no true value);
    a non-finite error counts as 1e6. theta_hat (..., m'), theta and theta_scale (m,)."""
    rel = (theta_hat[..., : theta.shape[-1]] - theta) / theta_scale
    return jnp.mean(jnp.where(jnp.isfinite(rel), rel, 1e6) ** 2, axis=-1)


def window_error(theta_hat_rec, t, theta_hat, theta, theta_scale, Tf):
    """The mean squared relative parameter error (`_rel_sq`) averaged over the samples from
    Tf on: the recorded ones at t >= Tf and the end of the rollout, which always counts, so
    the window is never empty and a Tf beyond the horizon gives the error at the end (a
    tune cannot empty the window by lengthening T_c). theta_hat_rec (T, m'), t (T,),
    theta_hat (m',) the final estimate, theta and theta_scale (m,), Tf a scalar (traced:
    the mask moves with T_c, its derivative in T_c is 0)."""
    inside = t >= Tf - 1e-9
    rec = jnp.where(inside, _rel_sq(theta_hat_rec, theta, theta_scale), 0.0)
    return (jnp.sum(rec) + _rel_sq(theta_hat, theta, theta_scale)) / (jnp.sum(inside) + 1)


def cost_terms(met: rollout.Metrics, theta_hat, theta, theta_scale, spec: TuneSpec, window=None) -> dict:
    """The weighted terms of one rollout's cost, each a scalar (TERMS):

    ise, effort, tv: w_ise sum_j int e_j^2, w_effort sum_j int tau_j^2, w_tv sum_j TV(tau_j);
    barrier: w_barrier softplus(5 (level - min_margin) / level) (`margin_barrier`);
    tail: 0 here: a batch term, each rollout's share written by make_cost (`tail_terms`);
    param: w_param mean_i ((theta_hat_i - theta_i) / s_i)^2 at the end of the rollout
      (theta_hat (m,), theta (m,) the true parameters, theta_scale (m,) s_i; 0 for a
      controller that estimates nothing, m = 0);
    param_window: w_param_window x the same error averaged from T_f on (`window_error`;
      window = (theta_hat_rec (T, m'), t (T,), Tf), needed when w_param_window > 0);
    violation: w_violation int max(0, -margin) dt.
    A weight of 0 gives an exact 0 (no 0 * inf)."""
    z = jnp.zeros((), met.min_margin.dtype)
    w = lambda c, x: (c * x) if c else z
    barrier = margin_barrier(met.min_margin, spec)
    learns = theta_hat.shape[-1] > 0
    param = _rel_sq(theta_hat, theta, theta_scale) if learns and spec.w_param else z
    if learns and spec.w_param_window:
        if window is None:
            raise ValueError("w_param_window > 0 needs window = (theta_hat_rec, t, Tf)")
        param_window = window_error(window[0], window[1], theta_hat, theta, theta_scale, window[2])
    else:
        param_window = z
    return {"ise": w(spec.w_ise, jnp.sum(met.ise)), "effort": w(spec.w_effort, jnp.sum(met.effort)),
            "tv": w(spec.w_tv, jnp.sum(met.tau_tv)), "barrier": w(spec.w_barrier, barrier), "tail": z,
            "param": w(spec.w_param, param), "param_window": w(spec.w_param_window, param_window),
            "violation": w(spec.w_violation, met.violation_depth)}


def margin_barrier(min_margin, spec: TuneSpec):
    """softplus(5 (level - min_margin) / level), level = spec.barrier_level: about 0 above the
    level, 5 (level - margin) / level below it; smooth in the margin (any shape)."""
    return jax.nn.softplus((spec.barrier_level - min_margin) / spec.barrier_level * 5.0)


def tail_terms(min_margin, spec: TuneSpec):
    """(B,) each rollout's share of the tail term, w_tail CVaR_a(barrier): with K =
    ceil(tail_fraction B) the K rollouts of largest barrier (smallest margin) get w_tail
    barrier_i B / K, the others 0, so the batch mean of these shares is w_tail times the
    mean barrier of the worst K. min_margin: (B,). The selection is piecewise constant in
    the gains, so the gradient is that of the selected rollouts' barriers (a CVaR's
    subgradient). A weight of 0 gives exact zeros."""
    B = min_margin.shape[0]
    if not spec.w_tail:
        return jnp.zeros((B,), min_margin.dtype)
    K = max(1, min(B, int(math.ceil(spec.tail_fraction * B - 1e-9))))
    b = margin_barrier(min_margin, spec)
    # rank by a finite stand-in (a diverged rollout, margin -inf or nan, ranks first)
    key = jnp.where(jnp.isfinite(b), b, jnp.finfo(b.dtype).max)
    _, idx = jax.lax.top_k(jax.lax.stop_gradient(key), K)
    sel = jnp.zeros((B,), b.dtype).at[idx].set(1.0)
    return spec.w_tail * jnp.where(sel > 0, b, 0.0) * (B / K)


def rollout_cost(terms: dict):
    """The cost of one rollout: the sum of its terms (cost_terms)."""
    return sum(terms[k] for k in TERMS)


def make_cost(scn, batch: Batch, spec: TuneSpec, name: str = "nclptc", checkpoint: int = 1):
    """cost(u) -> (mean over the batch of rollout_cost, (terms {name: (B,)}, Metrics (B,))).

    The rollouts are vmapped over the batch; checkpoint: the rollout's nested-scan depth
    (memory of reverse mode only; values unchanged). With spec.w_param_window the window
    term reads the recorded theta_hat (scn.record_every sets its samples; loop.setup
    records tuning.window_samples of them) from T_f = spec.window_from + T_c on, the T_c
    each rollout ran with."""
    roll = jax.vmap(lambda p: rollout.rollout(scn, p, checkpoint=checkpoint))

    def cost(u):
        gains = jax.vmap(lambda g: apply(g, u, spec, name))(batch.params.gains)
        tr = roll(batch.params._replace(gains=gains))
        window = (tr.record.theta_hat, tr.record.t, spec.window_from + gains.Tc) if spec.w_param_window else None
        terms = jax.vmap(lambda m, th, t, s, w: cost_terms(m, th, t, s, spec, w))(
            tr.metrics, tr.theta_hat_final, batch.theta, batch.theta_scale, window)
        terms["tail"] = tail_terms(tr.metrics.min_margin, spec)
        return jnp.mean(rollout_cost(terms)), (terms, tr.metrics)

    return cost


def value_and_grad(cost, mode: str):
    """(value, aux, grad) of cost(u) -> (value, aux), forward ('forward', jacfwd) or
    reverse ('reverse') mode."""
    if mode == "reverse":
        vg = jax.value_and_grad(cost, has_aux=True)

        def f(u):
            (v, aux), g = vg(u)
            return v, aux, g
        return f
    if mode != "forward":
        raise ValueError(f"grad mode must be 'forward' or 'reverse', got {mode!r}")

    def inner(uu):
        v, aux = cost(uu)
        return v, (v, aux)

    def fwd(u):
        g, (v, aux) = jax.jacfwd(inner, has_aux=True)(u)
        return v, aux, g
    return fwd


# Cost models of one gradient, in forward rollouts of the same batch: forward mode carries
# p tangents beside the primal, reverse mode a fixed multiple plus about one more forward
# pass per checkpoint level. The coefficients are rough CPU figures from
# benchmarks/gradient_cost.py; they only choose between the modes (grad_mode = 'auto').
FORWARD_PER_VARIABLE = 0.4
REVERSE_BASE = 3.5
# grad_mode = 'auto' measures both modes in the run where the model's estimates are closer
# than this factor, since the coefficients are machine-dependent (docs/tuning.md, Gradients)
MEASURE_BOTH_WITHIN = 2.0
REMAT_PER_LEVEL = 1.0
MAX_LEVELS = 4


class GradientPlan(NamedTuple):
    """How gradients are taken: mode 'forward' | 'reverse'; levels: the rollout's nested
    checkpointing depth (reverse mode); residual_mb: the estimated memory of the reverse
    pass's residuals at that depth [MiB] (None for forward mode); why: one line."""

    mode: str
    levels: int
    residual_mb: float | None
    why: str
    model_fre: tuple = ()   # ((mode, FRE of one gradient by the cost model), ...) for 'auto'

    def close_call(self) -> bool:
        """Whether the cost model's two estimates are within MEASURE_BOTH_WITHIN of each
        other, so that the run measures both modes instead (loop.calibrate)."""
        if len(self.model_fre) != 2:
            return False
        a, b = sorted(f for _, f in self.model_fre)
        return b < MEASURE_BOTH_WITHIN * a


def step_residual_bytes(scn: rollout.Scenario, params) -> int:
    """Bytes of the residuals reverse mode keeps for one control step of one rollout (the
    linearisation of rollout.control_step at its initial carry, shapes only: nothing is run), and
    of its carry."""
    c0 = jax.eval_shape(lambda p: rollout.init_carry(scn, p), params)
    step = lambda p, c: rollout.control_step(scn, p, c)[0]

    def res(p):
        c = rollout.init_carry(scn, p)
        return jax.vjp(lambda cc: step(p, cc), c)[1]

    leaves = jax.tree_util.tree_leaves(jax.eval_shape(res, params))
    carry = sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(c0))
    return sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in leaves), carry


def plan_gradient(scn: rollout.Scenario, params, batch: int, p: int, mode: str = "auto", levels="auto",
                  memory_mb: float = 2048.0) -> GradientPlan:
    """Forward or reverse mode and the checkpoint depth for gradients of a cost over
    `batch` rollouts of `scn` (params: one member's RolloutParams) in p variables.

    levels 'auto': the smallest depth L <= 4 whose residual memory, about
    B (L T^(1/L)) (residual + carry bytes per step), fits `memory_mb`; mode 'auto':
    reverse where its cost model (REVERSE_BASE + REMAT_PER_LEVEL (L - 1) forward
    rollouts) is below forward mode's (1 + FORWARD_PER_VARIABLE p), else forward."""
    if mode not in ("auto", "forward", "reverse"):
        raise ValueError(f"grad mode must be 'auto', 'forward' or 'reverse', got {mode!r}")
    per, carry = step_residual_bytes(scn, params)
    T = scn.steps

    def mb(L):
        held = T if L == 1 else L * math.ceil(T ** (1.0 / L))
        return batch * held * (per + (carry if L > 1 else 0)) / 2**20

    if levels == "auto":
        L = next((L for L in range(1, MAX_LEVELS + 1) if mb(L) <= memory_mb), MAX_LEVELS)
    else:
        L = int(levels)
    rev = REVERSE_BASE + REMAT_PER_LEVEL * (L - 1)
    fwd = 1.0 + FORWARD_PER_VARIABLE * p
    model = ()
    if mode == "auto":
        mode = "reverse" if rev < fwd else "forward"
        model = (("forward", fwd), ("reverse", rev))
        why = (f"auto: p = {p} variables, forward ~{fwd:.1f} vs reverse ~{rev:.1f} rollouts per gradient "
               f"(checkpoint depth {L}, residuals ~{mb(L):.0f} MiB)")
    else:
        why = f"grad_mode = {mode!r}"
    if mode == "forward":
        return GradientPlan("forward", 1, None, why, model)
    return GradientPlan("reverse", L, mb(L), why, model)


def make_batch(params, n: int, key, e0_spread: float, payload_spread: float, q_d0, theta) -> Batch:
    """A batch of n rollouts: initial errors scaled by U(1 - s, 1) and payload (plant
    parameters, `plants.scale_payload`: theta or the MJX model's masses) scaled by
    U(1 - p, 1 + p). theta: (m,) the nominal plant's true parameters; every member's are
    payload x theta (each inertial and friction parameter is linear in the scaled masses,
    inertias and damping)."""
    k1, k2 = jax.random.split(key)
    e0 = params.q0 - q_d0
    sc = jax.random.uniform(k1, (n, 1), minval=1.0 - e0_spread, maxval=1.0, dtype=params.q0.dtype)
    pay = jax.random.uniform(k2, (n, 1), minval=1.0 - payload_spread, maxval=1.0 + payload_spread,
                             dtype=params.q0.dtype)
    b = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), params)
    scale = jax.vmap(plants.scale_payload, in_axes=(None, 0))  # theta (closed form) or mjx.Model masses
    bp = b._replace(q0=q_d0[None] + sc * e0[None], plant_params=scale(params.plant_params, pay[:, 0]),
                    plant_params_after=scale(params.plant_params_after, pay[:, 0]))
    th = np.asarray(pay, np.float64) * np.asarray(theta, np.float64)[None]
    dt = params.q0.dtype
    return Batch(bp, jnp.asarray(th, dt), jnp.asarray(learning.parameter_scale(th), dt), pay[:, 0])
