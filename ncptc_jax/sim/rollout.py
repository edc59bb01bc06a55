"""Closed-loop rollouts as pure functions under jax.lax.scan.

    traj = rollout(scenario, params)         # jit-compiled on first call per structure

`Scenario` is static (plant, controller, dt, steps, recording); `RolloutParams` holds every
number (gains, plant parameters, reference, initial state, metric PPF, faults), so vmap over
any of them (initial conditions, payloads, gains) works unchanged and a new gain value does
not recompile.

Each control period: the controller reads (t, q, qd) (with measurement noise), outputs tau,
which passes the optional delay line and plant-side saturation and is held over dt while
the plant integrates (with disturbance d(t) added). Metrics are accumulated in the carry
(streaming), so they are exact even when the trajectory is subsampled.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.laws import ppf as _ppf
from ncptc_jax.laws import references


class Faults(NamedTuple):
    """Fault parameters (traced), zeros = no fault. Shapes (n,) unless stated.

    d_amp, d_freq, d_phase, d_bias: disturbance d(t) = d_bias + d_amp sin(d_freq t + d_phase) [N m];
    noise_q, noise_qd: std of Gaussian measurement noise [rad], [rad/s];
    plant_tau_max: plant-side torque saturation [N m] (inf = none);
    payload_time: scalar time at which the plant parameters switch to `params_after`.
    """

    d_amp: jax.Array
    d_freq: jax.Array
    d_phase: jax.Array
    d_bias: jax.Array
    noise_q: jax.Array
    noise_qd: jax.Array
    plant_tau_max: jax.Array
    payload_time: jax.Array


def no_faults(n, dtype=jnp.float32):
    z = jnp.zeros((n,), dtype)
    return Faults(z, z, z, z, z, z, jnp.full((n,), jnp.inf, dtype), jnp.asarray(jnp.inf, dtype))


class RolloutParams(NamedTuple):
    gains: Any
    plant_params: Any
    plant_params_after: Any  # parameters after the payload change (same structure)
    ref: Any
    q0: jax.Array
    qd0: jax.Array
    ppf: _ppf.PPFParams  # the performance bounds the metrics are taken against
    faults: Faults
    key: jax.Array


class Record(NamedTuple):
    """Recorded samples, each with a leading (T,) axis."""

    t: jax.Array
    q: jax.Array
    qd: jax.Array
    q_d: jax.Array
    qd_d: jax.Array
    tau: jax.Array
    theta_hat: jax.Array
    lower: jax.Array
    upper: jax.Array
    lambda_min: jax.Array


class Metrics(NamedTuple):
    """Streaming metrics over every control step (not only the recorded ones)."""

    violations: jax.Array  # int32: steps with any joint outside its bounds (NaN counts)
    first_violation: jax.Array  # time of the first violation (inf if none)
    min_margin: jax.Array  # smallest (distance to a bound)/chi over joints and time
    ise: jax.Array  # (n,) integral of e^2
    iae: jax.Array  # (n,) integral of |e|
    effort: jax.Array  # (n,) integral of tau^2
    tau_peak: jax.Array  # (n,) max |tau|
    tau_tv: jax.Array  # (n,) total variation of tau
    ie_time: jax.Array  # first IE time (inf if never)
    nonfinite: jax.Array  # int32 steps with a non-finite value
    first_nonfinite: jax.Array  # time of the first step with a non-finite q, qd or tau (inf if none)
    last_violation: jax.Array  # time of the last violating step (-inf if none): re-entry after it
    inside_now: jax.Array  # bool: the latest step was inside the bounds (and finite)
    violation_depth: jax.Array  # integral over time of max(0, -margin) [s]: how far and how long outside
    # (n,) time of the last step at which joint j was outside its steady band
    # (d_lo chi_inf, d_hi chi_inf) (-inf if never; NaN counts as outside): the streaming form
    # of metrics.settle_time (sim/sweep.py: settle_times), exact whatever is recorded
    band_last_outside: jax.Array = None


class Trajectory(NamedTuple):
    record: Record
    metrics: Metrics
    theta_hat_final: jax.Array


@dataclasses.dataclass(frozen=True)
class Scenario:
    """Static structure of a rollout.

    steps: total control steps; record_every: keep one sample every this many steps
    (steps must be a multiple); delay: control-loop delay in whole steps (static);
    noise_dtype: the dtype the measurement noise is drawn in before it is cast to the run's
    (None: the run's), so that a run in another precision can see the same noise samples.
    Compared and hashed by content (plant, controller and arm are too), so two builds of
    the same structure share one compiled executable (`make_rollout`'s cache, jit's
    static arguments); the numbers of a run are never part of it (RolloutParams).
    """

    plant: Any
    controller: Any
    dt: float
    steps: int
    record_every: int = 1
    delay: int = 0
    noise_dtype: str | None = None


def record_every_for(steps: int, at_most: int) -> int:
    """The largest record_every that divides `steps` and is at most max(1, at_most) (a
    Scenario's steps must be a multiple of its record_every)."""
    every = max(1, min(int(at_most), int(steps)))
    while steps % every:
        every -= 1
    return every


class _Carry(NamedTuple):
    t: jax.Array
    k: jax.Array
    plant: Any
    ctrl: Any
    d_lo: jax.Array
    d_hi: jax.Array
    tau_prev: jax.Array
    delay_buf: jax.Array
    key: jax.Array
    met: Metrics


def _disturbance(f: Faults, t):
    return f.d_bias + f.d_amp * jnp.sin(f.d_freq * t + f.d_phase)


def update_metrics(ppf, m: Metrics, d_lo, d_hi, t, k, q, qd, q_d, tau_app, tau_prev, ie_time, dt):
    """One step of the streaming metrics, against the true (noise-free) state q, qd and the
    applied torque; returns (Metrics, the PPF transform at t, tau with non-finite entries
    as 0). Shared by the rollout and the real-time loop (realtime.py), so both report the
    same quantities."""
    e = q - q_d
    tr = _ppf.transform(ppf, d_lo, d_hi, t, e)
    bad = ~jnp.all(tr.inside)
    finite = jnp.all(jnp.isfinite(tau_app)) & jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(qd))
    e_safe = jnp.where(jnp.isfinite(e), e, 0.0)
    tau_safe = jnp.where(jnp.isfinite(tau_app), tau_app, 0.0)
    met = Metrics(
        violations=m.violations + (bad | ~finite).astype(jnp.int32),
        first_violation=jnp.where((bad | ~finite) & jnp.isinf(m.first_violation), t, m.first_violation),
        min_margin=jnp.minimum(m.min_margin, jnp.min(tr.margin)),
        ise=m.ise + dt * e_safe**2,
        iae=m.iae + dt * jnp.abs(e_safe),
        effort=m.effort + dt * tau_safe**2,
        tau_peak=jnp.maximum(m.tau_peak, jnp.abs(tau_safe)),
        tau_tv=m.tau_tv + jnp.where(k > 0, jnp.abs(tau_safe - tau_prev), 0.0),
        ie_time=ie_time,
        nonfinite=m.nonfinite + (~finite).astype(jnp.int32),
        first_nonfinite=jnp.where(~finite & jnp.isinf(m.first_nonfinite), t, m.first_nonfinite),
        last_violation=jnp.where(bad | ~finite, t, m.last_violation),
        inside_now=~(bad | ~finite),
        violation_depth=m.violation_depth + dt * jnp.maximum(-jnp.min(jnp.where(jnp.isfinite(tr.margin), tr.margin, 0.0)),
                                                              0.0),
        band_last_outside=jnp.where(~((e > d_lo * ppf.chi_inf) & (e < d_hi * ppf.chi_inf)), t, m.band_last_outside),
    )
    return met, tr, tau_safe


def init_metrics(n, dtype) -> Metrics:
    z = jnp.zeros((n,), dtype)
    inf = jnp.asarray(jnp.inf, dtype)
    return Metrics(violations=jnp.int32(0), first_violation=inf, min_margin=inf, ise=z, iae=z, effort=z, tau_peak=z,
                   tau_tv=z, ie_time=inf, nonfinite=jnp.int32(0), first_nonfinite=inf, last_violation=-inf,
                   inside_now=jnp.asarray(True), violation_depth=jnp.zeros((), dtype),
                   band_last_outside=jnp.full((n,), -jnp.inf, dtype))


def control_step(scn: Scenario, p: RolloutParams, c: _Carry):
    """One control step of the closed loop from carry `c` (init_carry's): (the next carry,
    this step's Record sample). Pure; `rollout` scans it scn.steps times."""
    plant, ctrl, dt = scn.plant, scn.controller, scn.dt
    q, qd = plant.observe(c.plant)
    key, kq, kv = jax.random.split(c.key, 3)
    nd = scn.noise_dtype or q.dtype
    qm = q + p.faults.noise_q * jax.random.normal(kq, q.shape, nd).astype(q.dtype)
    qdm = qd + p.faults.noise_qd * jax.random.normal(kv, qd.shape, nd).astype(qd.dtype)
    tau_c, ctrl_state, info = ctrl.step(p.gains, c.ctrl, c.t, qm, qdm, p.ref)
    if scn.delay > 0:
        tau_app = c.delay_buf[0]
        delay_buf = jnp.concatenate([c.delay_buf[1:], tau_c[None]], axis=0)
    else:
        tau_app, delay_buf = tau_c, c.delay_buf
    tau_app = jnp.clip(tau_app, -p.faults.plant_tau_max, p.faults.plant_tau_max)
    after = c.t >= p.faults.payload_time
    pp = jax.tree_util.tree_map(lambda a, b: jnp.where(after, b, a), p.plant_params, p.plant_params_after)
    new_plant = plant.step(pp, c.plant, tau_app + _disturbance(p.faults, c.t), dt)

    # metrics against the true (noise-free) state
    q_d, qd_d, _ = references.derivatives(p.ref, c.t)
    met, tr, tau_safe = update_metrics(p.ppf, c.met, c.d_lo, c.d_hi, c.t, c.k, q, qd, q_d, tau_app, c.tau_prev,
                                       info.ie_time, dt)
    rec = Record(t=c.t, q=q, qd=qd, q_d=q_d, qd_d=qd_d, tau=tau_app, theta_hat=info.theta_hat,
                 lower=c.d_lo * tr.chi, upper=c.d_hi * tr.chi, lambda_min=info.lambda_min)
    # the clock from the integer step counter (an accumulated t + dt drifts in float32:
    # 1.3 ms behind after 7 s)
    t_next = (c.k + 1).astype(c.t.dtype) * jnp.asarray(dt, c.t.dtype)
    new = _Carry(t=t_next, k=c.k + 1, plant=new_plant, ctrl=ctrl_state, d_lo=c.d_lo, d_hi=c.d_hi, tau_prev=tau_safe,
                 delay_buf=delay_buf, key=key, met=met)
    return new, rec


def init_carry(scn: Scenario, p: RolloutParams) -> _Carry:
    dtype = p.q0.dtype
    n = p.q0.shape[0]
    t0 = jnp.asarray(0.0, dtype)
    q_d0, _, _ = references.derivatives(p.ref, t0)
    d_lo, d_hi = _ppf.bounds_from_initial_error(p.ppf, p.q0 - q_d0)
    z = jnp.zeros((n,), dtype)
    met = init_metrics(n, dtype)
    return _Carry(
        t=t0, k=jnp.int32(0), plant=scn.plant.init(p.plant_params, p.q0, p.qd0),
        ctrl=scn.controller.init(p.gains, t0, p.q0, p.qd0, p.ref), d_lo=d_lo, d_hi=d_hi, tau_prev=z,
        delay_buf=jnp.zeros((max(scn.delay, 1), n), dtype), key=p.key, met=met)


def nested_scan(f, c0, length: int, levels: int = 1, unroll: int = 1):
    """`jax.lax.scan(f, c0, None, length)` (outputs stacked on a leading (length,) axis),
    with the memory of reverse-mode differentiation bounded by nested checkpointing.

    levels = 1 is the plain scan: reverse mode stores the residuals of every step,
    O(length). levels = L > 1 splits the loop into segments of s = ceil(length^((L-1)/L))
    steps, each a `jax.checkpoint`-ed nested_scan of L - 1 levels: reverse mode stores one
    carry per segment and recomputes a segment's residuals when its backward pass comes,
    so memory is O(L length^(1/L)) carries and residuals at the price of about L - 1 more
    forward passes (the recursive checkpointing of diffrax's RecursiveCheckpointAdjoint,
    with a fixed depth instead of the binomial schedule). Values and derivatives are those
    of the plain scan (the same operations in the same order)."""
    if levels <= 1 or length <= 1:
        return jax.lax.scan(f, c0, None, length=length, unroll=unroll)
    inner = max(1, int(math.ceil(length ** ((levels - 1) / levels))))
    outer, rem = divmod(length, inner)

    # prevent_cse=False: inside a scan, XLA's common-subexpression elimination cannot undo the
    # rematerialisation (the JAX documentation's recommendation for checkpoints in loops)
    @functools.partial(jax.checkpoint, prevent_cse=False)
    def segment(c, _):
        return nested_scan(f, c, inner, levels - 1, unroll)

    c, ys = jax.lax.scan(segment, c0, None, length=outer)
    ys = jax.tree_util.tree_map(lambda y: y.reshape((outer * inner,) + y.shape[2:]), ys)
    if rem:
        c, yr = nested_scan(f, c, rem, levels - 1, unroll)
        ys = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), ys, yr)
    return c, ys


def rollout(scn: Scenario, p: RolloutParams, unroll: int = 1, checkpoint: int = 1) -> Trajectory:
    """Run the closed loop for scn.steps steps. Pure; jit it with `scn` static
    (see :func:`make_rollout`). Recorded arrays have T = steps // record_every samples,
    the sample of each chunk's first step.

    checkpoint: the nesting depth of `nested_scan` over the control steps (1: a plain
    scan). It changes only what reverse-mode differentiation keeps in memory, never a
    value or a derivative."""
    if scn.steps % scn.record_every:
        raise ValueError("steps must be a multiple of record_every")
    chunks = scn.steps // scn.record_every

    def inner(c, _):
        return control_step(scn, p, c)

    def silent(c, _):
        return control_step(scn, p, c)[0], None

    def outer(c, _):
        # the chunk's first step is recorded; the other record_every - 1 store nothing
        c, rec = control_step(scn, p, c)
        c, _ = jax.lax.scan(silent, c, None, length=scn.record_every - 1, unroll=unroll)
        return c, rec

    c0 = init_carry(scn, p)
    if scn.record_every == 1:
        cT, rec = nested_scan(inner, c0, scn.steps, checkpoint, unroll)
    elif chunks == 1:  # one sample (the tuner's rollouts): the first step, then the silent rest
        c1, rec = control_step(scn, p, c0)
        rec = jax.tree_util.tree_map(lambda x: x[None], rec)
        cT, _ = nested_scan(silent, c1, scn.steps - 1, checkpoint, unroll)
    else:
        cT, rec = nested_scan(outer, c0, chunks, checkpoint)
    return Trajectory(rec, cT.met, getattr(cT.ctrl, "theta_hat", jnp.zeros((0,), p.q0.dtype)))


@functools.lru_cache(maxsize=64)
def make_rollout(scn: Scenario, batched: bool = False, unroll: int = 1, checkpoint: int = 1, sub_batch: int = 0,
                 devices=None):
    """A jitted rollout for this scenario; batched=True vmaps over a leading axis of
    every leaf of RolloutParams; checkpoint: see :func:`rollout`.

    Batched only: sub_batch > 0 runs the batch sub_batch rollouts at a time (lax.map over
    vmapped groups; a remainder runs as one smaller group), and devices (a tuple of
    devices, so that the cache's key hashes) splits the batch over them with shard_map (B a
    multiple of len(devices)), each device running its share sub_batch at a time. Results
    equal the plain vmapped rollout's to float rounding (tests/test_rollout.py). Why: on a
    CPU split into several host devices, `shard_batch` with a plain batched rollout leaves
    each device's whole share in one call, and jaxlib 0.10's batched LAPACK kernels (the
    learning law's eigendecompositions) deadlock several busy host devices above about 64
    rollouts per call (docs/performance.md); sub_batch <= 64 with devices keeps every call
    below that.
    """
    f = functools.partial(rollout, scn, unroll=unroll, checkpoint=checkpoint)
    if not batched:
        if sub_batch or devices:
            raise ValueError("sub_batch and devices apply to a batched rollout (batched=True)")
        return jax.jit(f)
    if sub_batch < 0:
        raise ValueError(f"sub_batch must be >= 0, got {sub_batch}")
    g = (lambda p: jax.lax.map(f, p, batch_size=sub_batch)) if sub_batch else jax.vmap(f)
    if devices:
        from jax.sharding import Mesh, PartitionSpec

        mesh = Mesh(np.asarray(list(devices)), ("batch",))
        g = jax.shard_map(g, mesh=mesh, in_specs=PartitionSpec("batch"), out_specs=PartitionSpec("batch"),
                          check_vma=False)
    return jax.jit(g)


def batch_params(p: RolloutParams, n: int) -> RolloutParams:
    """Broadcast every leaf of p to a leading batch axis of size n (then edit fields)."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), p)


def shard_batch(p: RolloutParams, devices=None) -> RolloutParams:
    """Place a batched RolloutParams with its leading axis split over `devices` (all local
    devices by default): one mesh axis 'batch', jax.sharding.NamedSharding. The batched
    rollout (make_rollout(scn, batched=True)) then runs data-parallel with no code change."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = list(devices or jax.local_devices())
    B = jax.tree_util.tree_leaves(p)[0].shape[0]
    if B % len(devices):
        raise ValueError(f"batch size {B} must be a multiple of the device count {len(devices)}")
    mesh = Mesh(devices, ("batch",))

    def put(x):
        spec = PartitionSpec("batch", *([None] * (x.ndim - 1)))
        return jax.device_put(x, NamedSharding(mesh, spec))

    return jax.tree_util.tree_map(put, p)
