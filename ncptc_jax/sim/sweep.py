"""Monte Carlo studies: the inputs of rollout k drawn from a seed, applied to a base
RolloutParams, and the chunked run sharded over a device mesh. Pure functions of arrays;
files, resumption and processes are the app layer's (app/sweep.py).

    spec = Spec.from_config(cfg["sweep"], n, m, m_total, controller)  # static
    base = Base(params, theta, scale, deg, theta_hat0_scale)         # traced, replicated
    f = chunk_runner(scn, spec, mesh, device_batch)                 # jitted, one per structure
    inputs, metrics, theta_hat = f(base, root_key, idx)             # idx (B,) sharded

Reproducibility: every input of rollout k comes from `jax.random.fold_in(root, k)` (root
= `jax.random.PRNGKey(seed)`), each quantity from its own stream `fold_in(that, id)`
(`STREAMS`; gain multipliers: an id from the gain's path), and the rollout's measurement
noise from the stream "noise". So a row's inputs depend on (seed, k) only: not on the
chunk size, the device count, the number of processes, or which other quantities are
sampled.

Inputs (`sample`, each a traced leaf of RolloutParams after `apply`, so no recompilation
per chunk or per value):
  e0 (n,): the initial error q(0) - q_d(0): 'fixed' (initial.e0), 'scale' (initial.e0 times
    U(lo, hi) per joint) or 'box' (U(-b chi0, b chi0) per joint, b < 1). Every e0 lies in
    (-chi0, chi0), the initial bounds of eq. 9 for either sign of e0: the config refuses a
    distribution whose support leaves them (app/config.py: _check_sweep), so no sample is
    clipped or rejected;
  payload (): plant parameters scaled by it (plants.scale_payload), before and after a
    payload fault;
  nominal (m,): per-parameter multipliers of the controllers' nominal model (the scale
    that controller.theta_nominal sets: the model-based baselines' feed-forward, Gamma's
    nominal_squared scaling, the projection box, the IE normalisation; `Base.deg`);
  theta_hat0_scale (): the initial estimate theta_hat(0) = s theta (faults.theta_hat0_scale);
  d_amp, d_freq, d_phase, d_bias, noise_q, noise_qd (n,): the disturbance and sensor noise
    (rollout.Faults);
  gain_<path> (): a multiplier of one gain leaf of the controller's gains pytree.
A quantity without a range keeps its configured value (and is reported as such).
"""
from __future__ import annotations

import dataclasses
import functools
import math
import zlib
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.laws import references
from ncptc_jax.models import plants
from ncptc_jax.sim import rollout

FAULT_INPUTS = ("d_amp", "d_freq", "d_phase", "d_bias", "noise_q", "noise_qd")


# the version of the layout of a row's random streams (what `sample` draws from which key); a
# change of it changes every row, so a sweep or tune of another layout cannot be resumed
STREAM_LAYOUT = 2


def stream_id(name: str) -> int:
    """The fold_in id of input `name`'s stream: a CRC of the name (below 2^30), so that a
    row's draw of one input does not depend on which other inputs exist or their order."""
    return zlib.crc32(name.encode()) & 0x3FFFFFFF


STREAMS = {name: stream_id(name) for name in ("e0", "payload", "nominal", "theta_hat0_scale", *FAULT_INPUTS, "noise")}
PARAM_SCALE_FLOOR = 1e-3  # learning.PARAM_SCALE_FLOOR (the floored relative scale)


def gain_stream(path: str) -> int:
    """The fold_in id of the multiplier of gain `path` (stable: a CRC of 'gain:' + path, so
    it never meets an input's stream_id)."""
    return stream_id("gain:" + path)


def gain_column(path: str) -> str:
    """The table column of gain `path` ('smc.k' -> 'gain_smc_k')."""
    return "gain_" + path.replace(".", "_")


def _pairs(x):
    return None if x is None else tuple((float(a), float(b)) for a, b in np.asarray(x, np.float64).reshape(-1, 2))


@dataclasses.dataclass(frozen=True)
class Spec:
    """The static distributions of a sweep (hashable: part of the compiled function's key).

    n, m: joints and the arm's parameters (the nominal multipliers); m_total: the
    controller's estimated parameters (m, or m + n with learning.bias_terms); e0: 'fixed' |
    'scale' | 'box'; e0_scale: (lo, hi); e0_box: (n,) fractions of chi0; payload, nominal,
    theta_hat0_scale: (lo, hi) or None (not sampled); faults: ((name, ((lo, hi),) * n) |
    (name, None)) for FAULT_INPUTS; gains: ((path, lo, hi), ...) multipliers;
    theta_hat0_fixed: True where learning.theta_hat0 is given explicitly (theta_hat0_scale
    has no effect)."""

    n: int
    m: int
    m_total: int
    e0: str = "fixed"
    e0_scale: tuple | None = None
    e0_box: tuple = ()
    payload: tuple | None = None
    nominal: tuple | None = None
    theta_hat0_scale: tuple | None = None
    faults: tuple = ()
    gains: tuple = ()
    theta_hat0_fixed: bool = False

    @classmethod
    def from_config(cls, sw: dict, n: int, m: int, m_total: int, controller: str, theta_hat0_fixed=False) -> "Spec":
        """From the validated [sweep] table (app/config.py normalises its ranges: None or
        (lo, hi), per-joint ranges (n, 2)); the gain multipliers of `controller`."""
        one = lambda k: None if sw[k] is None else (float(sw[k][0]), float(sw[k][1]))
        gains = tuple((p, float(lo), float(hi)) for p, (lo, hi) in sorted((sw["gains"] or {}).get(controller, {}).items()))
        return cls(n=n, m=m, m_total=m_total, e0=sw["e0"], e0_scale=one("e0_scale"),
                   e0_box=tuple(float(x) for x in np.broadcast_to(sw["e0_box"], (n,))), payload=one("payload"),
                   nominal=one("nominal"), theta_hat0_scale=one("theta_hat0_scale"),
                   faults=tuple((k, _pairs(sw[k])) for k in FAULT_INPUTS), gains=gains,
                   theta_hat0_fixed=bool(theta_hat0_fixed))

    def input_columns(self) -> list[str]:
        """The table's input columns, in order (per-joint and per-parameter ones flattened)."""
        cols = [f"e0_{j}" for j in range(self.n)] + ["payload"] + [f"nominal_{i}" for i in range(self.m)]
        cols.append("theta_hat0_scale")
        for k in FAULT_INPUTS:
            cols += [f"{k}_{j}" for j in range(self.n)]
        return cols + [gain_column(p) for p, _, _ in self.gains]


class Base(NamedTuple):
    """The traced, replicated part every rollout of a sweep starts from.

    params: the built RolloutParams (one rollout, no batch axis);  theta: (m,) the arm's
    true parameters (before any payload);  scale: (m_total,) the controllers' nominal scale
    as built (build.nominal_scale, bias scales appended);  deg: a pytree like
    params.gains of float arrays, each entry the degree (0, 1 or 2) in which that gain is
    homogeneous in the nominal scale (`nominal_degrees`): a nominal multiplier mu scales
    it by mu**deg, except `theta_scale` leaves, recomputed as the floored scale of
    scale * mu;  theta_hat0_scale: () the configured faults.theta_hat0_scale."""

    params: Any
    theta: jax.Array
    scale: jax.Array
    deg: Any
    theta_hat0_scale: jax.Array


def _uniform(key, stream, lo_hi, shape, dtype):
    lo_hi = jnp.asarray(lo_hi, dtype)
    lo, hi = lo_hi[..., 0], lo_hi[..., 1]
    u = jax.random.uniform(jax.random.fold_in(key, stream), shape, dtype)
    return lo + (hi - lo) * u


def row_key(root, k):
    """The key of rollout k: fold_in(root, k)."""
    return jax.random.fold_in(root, k)


def sample(spec: Spec, base: Base, root, k) -> dict:
    """The inputs of rollout k (scalar int k), {name: array} in the run's dtype (see the
    module docstring); gain multipliers under their path."""
    p = base.params
    dt = p.q0.dtype
    key = row_key(root, k)
    n = spec.n
    q_d0 = references.derivatives(p.ref, jnp.asarray(0.0, dt))[0]
    e0_cfg = p.q0 - q_d0
    if spec.e0 == "scale":
        e0 = e0_cfg * _uniform(key, STREAMS["e0"], spec.e0_scale, (n,), dt)
    elif spec.e0 == "box":
        b = jnp.asarray(spec.e0_box, dt) * p.ppf.chi0
        e0 = b * (2.0 * jax.random.uniform(jax.random.fold_in(key, STREAMS["e0"]), (n,), dt) - 1.0)
    else:
        e0 = e0_cfg
    one = jnp.ones((), dt)
    out = {"e0": e0,
           "payload": one if spec.payload is None else _uniform(key, STREAMS["payload"], spec.payload, (), dt),
           "nominal": (jnp.ones((spec.m,), dt) if spec.nominal is None
                       else _uniform(key, STREAMS["nominal"], spec.nominal, (spec.m,), dt))}
    if spec.theta_hat0_fixed:
        out["theta_hat0_scale"] = jnp.full((), jnp.nan, dt)
    elif spec.theta_hat0_scale is None:
        out["theta_hat0_scale"] = base.theta_hat0_scale.astype(dt)
    else:
        out["theta_hat0_scale"] = _uniform(key, STREAMS["theta_hat0_scale"], spec.theta_hat0_scale, (), dt)
    for name, rngs in spec.faults:
        cfg_val = getattr(p.faults, name)
        out[name] = cfg_val if rngs is None else _uniform(key, STREAMS[name], rngs, (n,), dt)
    for path, lo, hi in spec.gains:
        out[path] = _uniform(key, gain_stream(path), (lo, hi), (), dt)
    return out


def floored_scale(x):
    """learning.parameter_scale in jnp: max(|x_i|, 1e-3 max_j |x_j|) over the last axis,
    1 where every x_j is 0."""
    a = jnp.abs(x)
    top = jnp.max(a, axis=-1, keepdims=True)
    return jnp.where(top > 0, jnp.maximum(a, PARAM_SCALE_FLOOR * top), 1.0)


def _path(kp) -> str:
    return ".".join(str(getattr(k, "name", getattr(k, "key", getattr(k, "idx", k)))) for k in kp)


def gain_paths(gains) -> list[str]:
    """The dotted paths of a gains pytree's leaves ('smc.k', 'learn.Gamma', 'Tc')."""
    return [_path(kp) for kp, _ in jax.tree_util.tree_flatten_with_path(gains)[0]]


def perturb_gains(spec: Spec, base: Base, gains, inputs):
    """gains with the nominal multipliers, the initial estimate and the gain multipliers of
    `inputs` applied (traced)."""
    dt = base.params.q0.dtype
    mu = inputs["nominal"]
    mu_full = jnp.concatenate([mu, jnp.ones((spec.m_total - spec.m,), dt)]) if spec.m_total > spec.m else mu
    mult = dict((path, inputs[path]) for path, _, _ in spec.gains)
    flat, tree = jax.tree_util.tree_flatten_with_path(gains)
    degs = jax.tree_util.tree_leaves(base.deg)
    out = []
    for (kp, leaf), deg in zip(flat, degs):
        path = _path(kp)
        if spec.nominal is not None:
            if path.split(".")[-1] == "theta_scale":
                leaf = floored_scale(base.scale * mu_full).astype(leaf.dtype)
            elif np.ndim(leaf) >= 1 and leaf.shape[-1] == spec.m_total:
                leaf = leaf * mu_full.astype(leaf.dtype) ** jnp.asarray(deg, leaf.dtype)
        if path == "theta_hat0" and not spec.theta_hat0_fixed and spec.theta_hat0_scale is not None:
            th = inputs["theta_hat0_scale"] * base.theta.astype(dt)
            leaf = jnp.concatenate([th, jnp.zeros((spec.m_total - spec.m,), dt)]).astype(leaf.dtype)
        if path in mult:
            leaf = leaf * mult[path].astype(leaf.dtype)
        out.append(leaf)
    return jax.tree_util.tree_unflatten(tree, out)


def apply(spec: Spec, base: Base, inputs: dict, key) -> rollout.RolloutParams:
    """The RolloutParams of one rollout: base.params with `inputs` written in (q0 from e0,
    payload-scaled plant parameters, faults, perturbed gains) and the noise key `key`."""
    p = base.params
    dt = p.q0.dtype
    q_d0 = references.derivatives(p.ref, jnp.asarray(0.0, dt))[0]
    pay = inputs["payload"]
    faults = p.faults._replace(**{k: inputs[k].astype(dt) for k in FAULT_INPUTS})
    return p._replace(q0=(q_d0 + inputs["e0"]).astype(dt),
                      plant_params=plants.scale_payload(p.plant_params, pay),
                      plant_params_after=plants.scale_payload(p.plant_params_after, pay),
                      faults=faults, gains=perturb_gains(spec, base, p.gains, inputs), key=key)


def row_params(spec: Spec, base: Base, root, k):
    """(inputs, RolloutParams) of rollout k (traced; vmap over k for a batch)."""
    inputs = sample(spec, base, root, k)
    return inputs, apply(spec, base, inputs, jax.random.fold_in(row_key(root, k), STREAMS["noise"]))


class Rows(NamedTuple):
    """What a chunk returns per rollout, each with a leading (B,) axis: inputs {name:
    array}, the streaming Metrics, theta_hat_final (B, m_total)."""

    inputs: dict
    metrics: rollout.Metrics
    theta_hat: jax.Array


def one_rollout(scn: rollout.Scenario, spec: Spec, base: Base, root, k) -> Rows:
    """Rows of rollout k (no batch axis)."""
    inputs, p = row_params(spec, base, root, k)
    tr = rollout.rollout(scn, p)
    return Rows(inputs, tr.metrics, tr.theta_hat_final)


def sweep_scenario(scn: rollout.Scenario) -> rollout.Scenario:
    """The scenario of a sweep's rollouts: one recorded sample (the metrics are streaming,
    settling times included: Metrics.band_last_outside), so a rollout's memory does not
    grow with the horizon."""
    return dataclasses.replace(scn, record_every=scn.steps)


def local_batch(chunk: int, devices: int, device_batch: int) -> tuple[int, int]:
    """(B, S): the chunk size actually run, rounded up so that each of `devices` devices
    gets a whole number of sub-batches, and the sub-batch S one device runs at a time
    (device_batch; 0: the device's whole share)."""
    per = max(1, math.ceil(chunk / devices))
    if device_batch and per > device_batch:
        per = device_batch * math.ceil(per / device_batch)
        return per * devices, device_batch
    return per * devices, per


@functools.lru_cache(maxsize=32)
def chunk_runner(scn: rollout.Scenario, spec: Spec, mesh, sub_batch: int):
    """f(base, root, idx) -> Rows, jitted: idx (B,) int32 sharded over the mesh's 'batch'
    axis (B = devices x a multiple of sub_batch), base and root replicated. Each device
    runs its share of rollouts sub_batch at a time (lax.map over vmapped groups, inside
    shard_map: no communication between devices); the outputs are sharded like idx."""
    from jax.sharding import PartitionSpec as P

    def local(base, root, idx):
        f = lambda k: one_rollout(scn, spec, base, root, k)
        if idx.shape[0] <= sub_batch:
            return jax.vmap(f)(idx)
        return jax.lax.map(f, idx, batch_size=sub_batch)

    sm = jax.shard_map(local, mesh=mesh, in_specs=(P(), P(), P("batch")), out_specs=P("batch"), check_vma=False)
    return jax.jit(sm)


def settle_times(band_last_outside, steps: int, dt: float):
    """(B, n) settling times from Metrics.band_last_outside (B, n): 0 where the error never
    left its steady band, NaN where it was outside at the last step (never settles), else
    the last time outside + dt (metrics.settle_time on a full-rate record)."""
    last = np.asarray(band_last_outside, np.float64)
    k = np.round(last / dt)
    out = last + dt
    out = np.where(np.isneginf(last), 0.0, out)
    return np.where(np.isfinite(last) & (k >= steps - 1), np.nan, out)


def violation_upper_bound(violating: int, n: int, confidence: float = 0.95) -> float:
    """One-sided Clopper-Pearson upper confidence bound on a probability from `violating`
    successes in n independent trials: the p with P(X <= violating | n, p) = 1 - confidence,
    i.e. the `confidence` quantile of Beta(violating + 1, n - violating); 1 if every trial
    violated. With 0 in n: 1 - (1 - confidence)^(1/n)."""
    from scipy.stats import beta

    if n <= 0:
        return 1.0
    if violating >= n:
        return 1.0
    return float(beta.ppf(confidence, violating + 1, n - violating))
