"""High-level entry points used by the command line and the notebooks."""
from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np

from ncptc_jax.app import build as _build
from ncptc_jax.sim import metrics as _metrics
from ncptc_jax.laws import ppf as _ppf
from ncptc_jax.laws import references
from ncptc_jax.sim import rollout
from ncptc_jax.app.io import atomic_savez


def simulate(cfg, controller: str | None = None):
    """Build and run one rollout. Returns (Built, trajectory as numpy, wall seconds incl. compile)."""
    b = _build.build(cfg, controller)
    f = rollout.make_rollout(b.scenario, unroll=cfg["run"]["unroll"])
    t0 = time.perf_counter()
    traj = jax.block_until_ready(f(b.params))
    wall = time.perf_counter() - t0
    return b, jax.tree_util.tree_map(np.asarray, traj), wall


def compare_runs(cfg, controllers=None):
    """One rollout of each controller (default controller.compare), one at a time: yields
    (name, Built, trajectory as numpy, metrics with wall_time_s). `compare` and `ncptc
    compare` both iterate it."""
    for name in list(controllers or cfg["controller"]["compare"]):
        b, traj, wall = simulate(cfg, name)
        met = run_metrics(cfg, b, traj)
        met["wall_time_s"] = wall
        yield name, b, traj, met


def compare(cfg, controllers=None) -> dict:
    """{controller: metrics} of one rollout of each controller (default controller.compare),
    as `ncptc compare` computes them (without writing files)."""
    return {name: met for name, _, _, met in compare_runs(cfg, controllers)}


def initial_error_bounds(b):
    """(d_lo, d_hi), (n,) numpy each: the prescribed performance bounds' constants at the
    built run's initial error e0 = q0 - q_d(0) (ppf.bounds_from_initial_error), as the
    rollout takes them."""
    p = b.params
    e0 = np.asarray(p.q0) - np.asarray(references.derivatives(p.ref, np.asarray(0.0, p.q0.dtype))[0])
    d_lo, d_hi = (np.asarray(x) for x in _ppf.bounds_from_initial_error(p.ppf, e0))
    return d_lo, d_hi


def trajectory_metrics(b, traj, horizon, payload_time=float("inf")):
    """metrics.compute of one trajectory (numpy) of the built run: over `horizon` [s] (the
    steps the streaming metrics cover, times dt), against the bounds at the initial error
    (initial_error_bounds); payload_time: the time from which b.theta_after is in force
    (inf: the parameters never change)."""
    p, scn = b.params, b.scenario
    d_lo, d_hi = initial_error_bounds(b)
    return _metrics.compute(traj, b.theta, horizon, b.Tf_bound, d_lo, d_hi, np.asarray(p.ppf.chi_inf),
                            learns=scn.controller.learns, param_names=b.param_names,
                            theta_after=b.theta_after, payload_time=payload_time, dt=scn.dt)


def run_metrics(cfg, b, traj):
    """metrics.json content of a rollout of the built run (trajectory as numpy)."""
    scn = b.scenario
    # the payload change happens only if a control step t_k = k dt (k < steps, in the run's
    # dtype, as rollout.control_step compares) reaches payload_time
    dt_ = np.dtype(b.dtype)
    last = np.asarray(scn.steps - 1, dt_) * np.asarray(scn.dt, dt_)
    pt = b.payload_time if b.theta_after is not None and last >= np.asarray(b.payload_time, dt_) else float("inf")
    met = trajectory_metrics(b, traj, scn.steps * scn.dt, pt)
    met["nominal_model_source"] = _build.nominal_model_source(cfg)[0]
    return met


def trajectory_arrays(b, traj) -> dict:
    r = traj.record
    return dict(t=r.t, q=r.q, qd=r.qd, q_d=r.q_d, qd_d=r.qd_d, tau=r.tau, theta_hat=r.theta_hat,
                theta=b.theta, lower=r.lower, upper=r.upper, lambda_min=r.lambda_min,
                learns=np.asarray(b.scenario.controller.learns))


def save_trajectory(path: Path, arrs: dict) -> None:
    atomic_savez(path, **arrs)
