"""`ncptc sweep`: a Monte Carlo study of a config's [sweep] distributions, in chunks
sharded over every device of every process, resumable, one table of every rollout.

    summary = run_sweep(cfg, "out/sweep", n=10000)       # rollouts.parquet, summary.json, figures/
    b, traj, wall = replay(cfg, "nclptc", "out/sweep", 17)   # rollout 17 alone, recorded

Chunks: the N rollouts of each controller are cut into chunks of B rows (`chunk`, rounded
up to a whole number of sub-batches per device: sim/sweep.py local_batch), the last one
padded with rows N.. (computed, then dropped), so memory is bounded by B whatever N. A
chunk is one call of the jitted chunk function on a global mesh over every device of
every process (jax.distributed), its rows written by the process that holds them as one
part file, atomically: after a kill, --resume derives the finished chunks from the part
files present (every process must have its part of a chunk, agreed by an all-gather), and
redoes the others; a row's inputs depend on (seed, index) only, so the table is the same
whatever the chunk size, the device count, the number of processes or the interruptions.

Several processes: `init_distributed` before anything touches a device; every process
runs the same chunks in the same order; each writes its own rows (rollouts-<p>.parquet);
process 0 writes the summary and the figures after a barrier, reading every process's
table, so DIR must be one folder every process reaches (a shared file system).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ncptc_jax.app.config import ConfigError

# what a resume must match (run_sweep): the study (config content, rows, seed, controllers,
# dtype, library version) and the layout that cut it into chunks
MANIFEST_KEYS = ("config_sha256", "library_version", "stream_layout", "n", "seed", "chunk", "device_batch",
                 "controllers", "processes", "devices", "dtype")


# ----------------------------------------------------------------------------- processes
def init_distributed(coordinator: str | None = None, num_processes: int | None = None,
                     process_id: int | None = None, auto: bool = False) -> None:
    """Join this process to a multi-process JAX runtime, before any device is used:
    explicitly (coordinator 'HOST:PORT', num_processes, process_id) or with auto=True
    whatever jax.distributed.initialize() detects by itself (SLURM, Open MPI, Kubernetes,
    Cloud TPU). CPU collectives go through gloo (jax_cpu_collectives_implementation),
    which a CPU-only cluster needs and accelerators ignore. JAX's coordinator service has
    no authentication: process 0 binds exactly the coordinator address given (JAX's
    default would be every interface, [::]:PORT), which belongs on a trusted network
    (127.0.0.1, a cluster's private interface)."""
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if coordinator:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id, coordinator_bind_address=coordinator)
    elif auto:
        jax.distributed.initialize()


def barrier(name: str) -> None:
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def _all_done(done: np.ndarray) -> np.ndarray:
    """The chunks every process has finished (an all-gather of each one's own)."""
    import jax

    if jax.process_count() == 1:
        return done
    from jax.experimental import multihost_utils

    alld = np.asarray(multihost_utils.process_allgather(done.astype(np.int32)))
    return np.all(alld.reshape((jax.process_count(),) + done.shape) > 0, axis=0)


# ----------------------------------------------------------------------------- plan
class Plan(NamedTuple):
    """One controller's sweep: the build, the sweep's scenario (one recorded sample), the
    static Spec, the traced Base (numpy), and what the table needs."""

    name: str
    built: Any
    scenario: Any
    spec: Any
    base: Any
    theta_end: np.ndarray  # (m,) the true parameters in force at the last step (before the payload factor)
    learns: bool


def _model_file(cfg) -> Path | None:
    model = ((cfg.get("_raw") or {}).get("arm") or {}).get("model")
    if not isinstance(model, str) or model.lstrip().startswith("<") or not Path(model).suffix:
        return None
    return Path(model)


def portable_raw(cfg) -> dict:
    """The config as read (cfg['_raw'], overrides included) with a model file's path written
    relative to the config's folder (cfg['_path']), so that it does not change when the
    checkout moves."""
    import copy

    raw = copy.deepcopy(cfg.get("_raw", {k: v for k, v in cfg.items() if not k.startswith("_")}))
    f = _model_file(cfg)
    if f is not None and cfg.get("_path"):
        import os

        base = Path(cfg["_path"]).resolve().parent
        raw["arm"]["model"] = Path(os.path.relpath(f.resolve(), base)).as_posix()
    return raw


def config_sha256(cfg) -> str:
    """The config's content hash: a digest of `portable_raw` and, for a model file, of the
    file's bytes (so the same study in a moved checkout has the same hash)."""
    h = hashlib.sha256(json.dumps(portable_raw(cfg), sort_keys=True,
                                  default=lambda o: np.asarray(o).tolist()).encode())
    f = _model_file(cfg)
    if f is not None and f.is_file():
        h.update(hashlib.sha256(f.read_bytes()).digest())
    return h.hexdigest()



def library_version() -> str:
    """The installed ncptc-jax version (where it is not installed, a checkout on sys.path
    without metadata: the version its pyproject.toml declares)."""
    try:
        from importlib.metadata import version

        return version("ncptc-jax")
    except Exception:  # noqa: BLE001 - a checkout on sys.path without metadata
        import tomllib

        pyproject = Path(__file__).resolve().parents[2] / "pyproject.toml"
        return tomllib.loads(pyproject.read_text())["project"]["version"]


def sweep_config(sweep_dir):
    """The validated config a sweep folder was run with, rebuilt from its sweep.json (the
    raw config it records, a model file found relative to the config's original folder or,
    after the checkout moved, relative to the sweep folder as recorded). ConfigError if the
    folder is no sweep or the model file cannot be found."""
    from ncptc_jax.app import config as _config

    d = Path(sweep_dir)
    mpath = d / "sweep.json"
    if not mpath.is_file():
        raise ConfigError("--from-sweep", f"{d}: no sweep.json (not a sweep folder)")
    man = json.loads(mpath.read_text())
    raw = man.get("config_raw")
    if raw is None:
        raise ConfigError("--from-sweep", f"{d}: sweep.json records no config (an older sweep): pass CONFIG")
    import copy

    raw = copy.deepcopy(raw)
    rel = man.get("model_from_sweep")
    if rel is not None:
        cands = [Path(man.get("config") or ".").parent / raw["arm"]["model"], d / rel]
        hit = next((c for c in cands if c.is_file()), None)
        if hit is None:
            raise ConfigError("arm.model", f"the sweep's model file is neither at {cands[0]} nor at {cands[1]}")
        raw["arm"]["model"] = str(hit.resolve())
    cfg = _config.validate(raw)
    cfg["_raw"] = raw
    cfg["_path"] = man.get("config")
    return cfg


def nominal_degrees(cfg, name: str, b):
    """A pytree like b.params.gains of numpy float arrays: for each gain entry, the degree d
    in {0, 1, 2} with gain(c s) = c^d gain(s) under a scaling of the nominal model s
    (controller.theta_nominal): the controller is built a second time with theta_nominal
    = 2 s and each entry's ratio read off. Entries that are 0 get degree 0. ValueError if an
    entry is not homogeneous (the sweep could not perturb that controller's nominal model)
    or if a nonzero degree sits on a leaf without a per-parameter last axis."""
    import jax

    from ncptc_jax.app import build as _build

    arm, theta, _ = _build.make_arm(cfg)
    scale = _build.nominal_scale(cfg, theta, arm.m)

    def gains_at(s):
        c2 = dict(cfg)
        c2["controller"] = dict(cfg["controller"], theta_nominal=np.asarray(s, np.float64))
        return _build.make_controller(name, c2, arm, theta, b.dtype)[1]

    g1, g2 = gains_at(scale), gains_at(2.0 * scale)
    m_total = _m_total(b)

    def deg(path, a, c):
        a, c = np.asarray(a, np.float64), np.asarray(c, np.float64)
        # entries that are 0, or infinite and equal in both builds (learn.T_e = inf with
        # learning.freeze = "never", tau_max = inf: no limit), do not scale with the model: degree 0
        fixed = (a == 0) | (np.isinf(a) & (a == c))
        r = np.ones_like(a)
        with np.errstate(divide="ignore", invalid="ignore"):
            r[~fixed] = c[~fixed] / a[~fixed]
        d = np.log2(np.where(r > 0, r, np.nan))
        if not np.all(np.isfinite(d)) or np.max(np.abs(d - np.round(d)), initial=0.0) > 1e-3 \
                or not set(np.round(d).ravel().tolist()) <= {0.0, 1.0, 2.0}:
            raise ValueError(f"{name}: gain {jax.tree_util.keystr(path)} is not homogeneous in the nominal model; "
                             "sweep.nominal cannot perturb it")
        d = np.round(d)
        if np.any(d != 0) and (a.ndim == 0 or a.shape[-1] != m_total):
            raise ValueError(f"{name}: gain {jax.tree_util.keystr(path)} depends on the nominal model but has no "
                             f"per-parameter axis of {m_total}")
        return d

    return jax.tree_util.tree_map_with_path(deg, g1, g2)


def _m_total(b) -> int:
    g = b.params.gains
    for leaf in ("theta_hat0", "theta_nom"):
        if hasattr(g, leaf):
            return int(np.shape(getattr(g, leaf))[-1])
    return int(b.arm.m)


def make_plan(cfg, name: str) -> Plan:
    """Build controller `name`'s sweep from the validated config (no compilation).
    ConfigError for a sweep.gains path that is not a gain of that controller."""
    import jax.numpy as jnp

    from ncptc_jax.app import build as _build
    from ncptc_jax.sim import sweep as _sw

    sw = cfg["sweep"]
    b = _build.build(cfg, name)
    n, m = int(cfg["n"]), int(len(b.theta))
    m_total = _m_total(b)
    paths = _sw.gain_paths(b.params.gains)
    for p in (sw["gains"] or {}).get(name, {}):
        if p not in paths:
            raise ConfigError(f"sweep.gains.{name}.{p}", f"not a gain of controller {name!r}; its gains: {paths}")
    th0 = cfg["learning"]["theta_hat0"]
    spec = _sw.Spec.from_config(sw, n, m, m_total, name, theta_hat0_fixed=th0 is not None and len(th0) > 0)
    if spec.nominal is not None:
        deg = nominal_degrees(cfg, name, b)
    else:
        import jax

        deg = jax.tree_util.tree_map(lambda x: np.zeros(np.shape(x)), b.params.gains)
    arm_m = int(b.arm.m)
    scale = _build.nominal_scale(cfg, b.theta, arm_m)
    if m_total > arm_m:
        scale = np.concatenate([scale, np.full(m_total - arm_m, cfg["learning"]["bias_scale"])])
    base = _sw.Base(params=b.params, theta=jnp.asarray(b.theta, b.dtype), scale=jnp.asarray(scale, b.dtype),
                    deg=deg, theta_hat0_scale=jnp.asarray(cfg["faults"]["theta_hat0_scale"], b.dtype))
    scn = b.scenario
    dt_ = np.dtype(b.dtype)
    last = np.asarray(scn.steps - 1, dt_) * np.asarray(scn.dt, dt_)
    changes = b.theta_after is not None and last >= np.asarray(b.payload_time, dt_)
    theta_end = np.asarray(b.theta_after if changes else b.theta, np.float64)
    return Plan(name, b, _sw.sweep_scenario(scn), spec, base, theta_end, bool(scn.controller.learns))


# ----------------------------------------------------------------------------- rows
def row_columns(plan: Plan, rows, index: np.ndarray) -> dict:
    """The table columns {name: numpy array} of rollouts `index` from their sim.sweep.Rows
    (numpy, leading axis len(index))."""
    from ncptc_jax.app import sweep_io
    from ncptc_jax.sim import metrics as _metrics
    from ncptc_jax.sim import sweep as _sw

    spec, scn = plan.spec, plan.scenario
    n, m = spec.n, spec.m
    B = len(index)
    horizon = scn.steps * scn.dt
    inp, met = rows.inputs, rows.metrics
    cols: dict[str, Any] = {"controller": [plan.name] * B, "index": np.asarray(index, np.int64)}
    f64 = lambda x: np.asarray(x, np.float64)
    for j in range(n):
        cols[f"e0_{j}"] = f64(inp["e0"])[:, j]
    cols["payload"] = f64(inp["payload"])
    for i in range(m):
        cols[f"nominal_{i}"] = f64(inp["nominal"])[:, i]
    cols["theta_hat0_scale"] = f64(inp["theta_hat0_scale"])
    for k in _sw.FAULT_INPUTS:
        for j in range(n):
            cols[f"{k}_{j}"] = f64(inp[k])[:, j]
    for path, _, _ in spec.gains:
        cols[_sw.gain_column(path)] = f64(inp[path])
    inf_none = lambda x: np.where(np.isfinite(f64(x)), f64(x), np.nan)
    cols["ppb_violations"] = np.asarray(met.violations, np.int64)
    cols["ppb_first_violation"] = inf_none(met.first_violation)
    cols["ppb_min_margin"] = inf_none(met.min_margin)
    cols["violation_depth"] = f64(met.violation_depth)
    cols["nonfinite_steps"] = np.asarray(met.nonfinite, np.int64)
    cols["diverged"] = np.asarray(met.nonfinite, np.int64) > 0
    cols["divergence_time"] = inf_none(met.first_nonfinite)
    cols["ie_time"] = inf_none(met.ie_time)
    rmse = np.sqrt(f64(met.ise) / horizon)
    settle = _sw.settle_times(met.band_last_outside, scn.steps, scn.dt)
    for j in range(n):
        cols[f"rmse_{j}"] = rmse[:, j]
        cols[f"iae_{j}"] = f64(met.iae)[:, j]
        cols[f"settle_time_{j}"] = settle[:, j]
        cols[f"tau_peak_{j}"] = f64(met.tau_peak)[:, j]
    th = f64(rows.theta_hat)
    if plan.learns and th.shape[-1] >= m:
        th = th[:, :m]
        theta = f64(inp["payload"])[:, None] * plan.theta_end[None]
        rel = _metrics.param_relative_errors(th, theta)  # (B, m), inf where not finite
        ratio = np.linalg.norm(th - theta, axis=1) / np.linalg.norm(theta, axis=1)
        cols["param_error_final"] = ratio
        ok = np.all(np.isfinite(rel), axis=1)
        worst = np.argmax(rel, axis=1)
        cols["param_error_worst_final"] = np.where(ok, rel.max(axis=1), np.nan)
        names = plan.built.param_names
        cols["param_worst_name"] = [str(names[w]) if o else None for w, o in zip(worst, ok)]
        for i in range(m):
            cols[f"param_error_{i}"] = rel[:, i]
    else:  # a controller that estimates nothing: its parameter-error columns are null
        cols.update(dict.fromkeys(sweep_io.param_columns(m)))
    return cols


# ----------------------------------------------------------------------------- the run
def _global(x, sharding):
    import jax

    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda i: x[i])


def _local_rows(out):
    """(global row positions, Rows of numpy) of the rows this process holds."""
    import jax

    leaves, tree = jax.tree_util.tree_flatten(out)
    shards = sorted(leaves[0].addressable_shards, key=lambda s: s.index[0].start or 0)
    pos = np.concatenate([np.arange(leaves[0].shape[0])[s.index[0]] for s in shards])
    arrs = []
    for leaf in leaves:
        by = {(s.index[0].start or 0): s for s in leaf.addressable_shards}
        arrs.append(np.concatenate([np.asarray(by[s.index[0].start or 0].data) for s in shards]))
    return pos, jax.tree_util.tree_unflatten(tree, arrs)


def _device_batch(sw_value: int) -> int:
    """sweep.device_batch in effect: as configured, or (0) 64 on CPU, no limit elsewhere.
    jaxlib 0.10's batched LAPACK kernels (eigh, LU) fan a large batch out over XLA's CPU
    thread pool and wait on it from a worker of that pool: with several host devices
    running at once every worker can end up waiting (a deadlock); 64 rollouts per call
    stay below the size at which it appeared."""
    import jax

    if sw_value:
        return int(sw_value)
    return 64 if jax.devices()[0].platform == "cpu" else 0


def _manifest(cfg, n, seed, B, S, controllers, out) -> dict:
    import jax

    from ncptc_jax.app.build import resolve_dtype

    import os

    f = _model_file(cfg)
    rel = None
    if f is not None and f.is_file():
        rel = Path(os.path.relpath(f.resolve(), Path(out).resolve())).as_posix()
    from ncptc_jax.sim.sweep import STREAM_LAYOUT

    return {"config": cfg.get("_path"), "config_sha256": config_sha256(cfg), "library_version": library_version(),
            "stream_layout": STREAM_LAYOUT,
            "n": int(n), "seed": int(seed), "chunk": int(B), "device_batch": int(S), "controllers": list(controllers),
            "processes": jax.process_count(), "devices": jax.device_count(),
            "dtype": resolve_dtype(cfg["run"]["dtype"]), "config_raw": portable_raw(cfg), "model_from_sweep": rel}


def run_sweep(cfg, out, n: int | None = None, chunk: int | None = None, seed: int | None = None,
              controllers=None, resume: bool = False, progress: bool = True, figures: bool | None = None,
              on_chunk=None) -> dict:
    """Run (or with resume=True, continue) the sweep of `cfg` into the folder `out`;
    returns the summary (process 0; the others return {}). n, chunk, seed, controllers:
    override sweep.n, sweep.chunk, sweep.seed, sweep.controllers (default: [controller.name]).
    Without resume an earlier sweep in `out` is replaced. on_chunk(controller, chunk,
    rows): called after each chunk's part file is written (tests interrupt here).
    ConfigError (before any compilation) for a resume whose study differs from the one in
    `out`, or a sweep.gains path that is no gain of its controller."""
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

    from ncptc_jax.app import sweep_io
    from ncptc_jax.app.io import atomic_write_json
    from ncptc_jax.sim import sweep as _sw

    t_start = time.perf_counter()
    sw = cfg["sweep"]
    n = int(sw["n"] if n is None else n)
    seed = int(sw["seed"] if seed is None else seed)
    chunk = int(sw["chunk"] if chunk is None else chunk)
    names = list(controllers or sw["controllers"] or [cfg["controller"]["name"]])
    out = Path(out)
    pid, P_ = jax.process_index(), jax.process_count()
    devices = jax.devices()
    S_cfg = _device_batch(sw["device_batch"])
    B, S = _sw.local_batch(chunk, len(devices), S_cfg)
    chunks = math.ceil(n / B)
    plans = [make_plan(cfg, c) for c in names]
    spec0 = plans[0].spec
    in_cols = list(dict.fromkeys(c for pl in plans for c in pl.spec.input_columns()))
    sch = sweep_io.schema(in_cols, spec0.n, spec0.m, plans[0].built.param_names)
    man = _manifest(cfg, n, seed, B, S, names, out)
    mpath = out / "sweep.json"
    if resume and mpath.is_file():
        old = json.loads(mpath.read_text())
        for k in MANIFEST_KEYS:
            if old.get(k) != man[k]:
                raise ConfigError("--resume", f"{k} = {man[k]!r} differs from the sweep in {out} ({old.get(k)!r}); "
                                  "rerun with the same config and flags, or without --resume")
    elif resume and any((out / "parts").glob("*.parquet")):
        raise ConfigError("--resume", f"{out} holds part files but no sweep.json: not a sweep this command can "
                          "continue; rerun without --resume")
    elif not resume:
        sweep_io.clear(out, pid)
    barrier("ncptc-sweep-cleared")
    if pid == 0:
        atomic_write_json(mpath, man)

    mesh = Mesh(np.asarray(devices), ("batch",))
    rep, bat = NamedSharding(mesh, P()), NamedSharding(mesh, P("batch"))
    root = _global(np.asarray(jax.random.PRNGKey(seed)), rep)
    done = _all_done(sweep_io.done_chunks(out, names, chunks, pid))
    total = n * len(names)
    already = sum(min(B, n - k * B) for i in range(len(names)) for k in range(chunks) if done[i, k])
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=already, unit="rollout", file=sys.stderr, disable=pid != 0,
                   desc="sweep", dynamic_ncols=True)

    def finish(plan, k, res):
        pos, rows = _local_rows(res)
        index = k * B + pos
        keep = index < n
        rows = jax.tree_util.tree_map(lambda a: a[keep], rows)
        table = sweep_io.to_table(row_columns(plan, rows, index[keep]), sch)
        sweep_io.write_part(out, plan.name, k, pid, table)
        if bar is not None:
            bar.update(min(B, n - k * B))
            bar.set_postfix(controller=plan.name)
        if on_chunk is not None:
            on_chunk(plan.name, k, table)

    try:
        for i, plan in enumerate(plans):
            todo = [k for k in range(chunks) if not done[i, k]]
            if not todo:
                continue
            f = _sw.chunk_runner(plan.scenario, plan.spec, mesh, S)
            base = jax.tree_util.tree_map(lambda x: _global(x, rep), plan.base)
            pending = None
            for k in todo:
                idx = _global(np.arange(k * B, (k + 1) * B, dtype=np.int32), bat)
                res = f(base, root, idx)  # dispatched asynchronously: the previous chunk is written meanwhile
                if pending is not None:
                    finish(plan, *pending)
                pending = (k, res)
            finish(plan, *pending)
    finally:
        if bar is not None:
            bar.close()
    barrier("ncptc-sweep-chunks")
    sweep_io.write_table(out, names, chunks, pid, P_, sch)
    barrier("ncptc-sweep-tables")
    doc = {}
    if pid == 0:
        table = sweep_io.read_table(out)
        doc = {"config": cfg.get("_path"), "n": n, "seed": seed, "chunk": B, "controllers": names,
               "processes": P_, "devices": len(devices), "device": f"{devices[0].platform}: {devices[0].device_kind}",
               "rows": table.num_rows, "param_names": list(plans[0].built.param_names),
               "horizon_s": plans[0].scenario.steps * plans[0].scenario.dt,
               "e0_inside_initial_bounds": _e0_inside(table, plans[0]),
               "wall_s": time.perf_counter() - t_start,
               "controllers_summary": sweep_io.summary(table, in_cols, spec0.n, spec0.m)}
        if figures if figures is not None else sw["figures"]:
            worst = {pl.name: worst_runs(pl, table, sw["worst"], seed) for pl in plans} if sw["worst"] else None
            sweep_io.sweep_figures(table, spec0.n, out / "figures", worst, title=f"{cfg.get('_path')}, N = {n}")
        sweep_io.write_summary(out, doc)
    barrier("ncptc-sweep-done")
    return doc


def _e0_inside(table, plan) -> bool:
    """Every sampled e0 inside the open initial bounds (-chi0, chi0) of eq. 9."""
    chi0 = np.asarray(plan.base.params.ppf.chi0, np.float64)
    e0 = np.stack([np.asarray(table.column(f"e0_{j}").to_numpy(), np.float64) for j in range(plan.spec.n)], 1)
    return bool(np.all(np.abs(e0) < chi0[None]))


# ----------------------------------------------------------------------------- single rows
def row_rollout(plan: Plan, index, seed: int, record_every: int | None = None):
    """(RolloutParams of rollout `index` (one or a list), the scenario to run them with):
    the same inputs as in the sweep, for a recorded re-run (record_every: the
    scenario's recording, default the config's)."""
    import jax
    import jax.numpy as jnp

    from ncptc_jax.sim import sweep as _sw

    scn = plan.built.scenario if record_every is None else dataclasses.replace(plan.built.scenario,
                                                                                 record_every=record_every)
    root = jax.random.PRNGKey(seed)
    idx = jnp.asarray(index, jnp.int32)
    f = lambda k: _sw.row_params(plan.spec, plan.base, root, k)
    inputs, p = (jax.jit(jax.vmap(f)) if idx.ndim else jax.jit(f))(idx)
    return inputs, p, scn


def worst_runs(plan: Plan, table, count: int, seed: int) -> list:
    """The `count` rollouts of plan's controller with the smallest margin, re-run with a
    recording of about 1000 samples: [(index, t (T,), e (T, n), lower (T, n), upper (T, n))]."""
    import jax
    import pyarrow.compute as pc

    from ncptc_jax.sim import rollout

    t = table.filter(pc.equal(table.column("controller"), plan.name))
    if not t.num_rows or not count:
        return []
    mm = np.asarray(t.column("ppb_min_margin").to_numpy(zero_copy_only=False), np.float64)
    mm = np.where(np.isfinite(mm), mm, -np.inf)
    order = np.argsort(mm, kind="stable")[:count]
    idx = np.asarray(t.column("index").to_numpy(), np.int64)[order]
    steps = plan.built.scenario.steps
    R = rollout.record_every_for(steps, steps // 1000)
    _, p, scn = row_rollout(plan, idx, seed, record_every=R)
    tr = jax.tree_util.tree_map(np.asarray, rollout.make_rollout(scn, batched=True)(p))
    r = tr.record
    return [(int(k), r.t[i], r.q[i] - r.q_d[i], r.lower[i], r.upper[i]) for i, k in enumerate(idx)]


def replay(cfg, name: str, sweep_dir, row: int):
    """Rollout `row` of controller `name` of the sweep in `sweep_dir`, alone and recorded as
    `ncptc run` records (the config's run.record_every): (Built of that rollout, trajectory
    as numpy, wall seconds incl. compile). The Built's params are the row's, its theta the
    row's payload-scaled true parameters, so api.run_metrics gives the row's metrics.
    cfg None: the config the sweep folder records (`sweep_config`). ConfigError if the
    config is not the sweep's, the controller was not swept, the row is out of range, or
    the recomputed inputs differ from the row's in the table."""
    import jax

    from ncptc_jax.app import sweep_io
    from ncptc_jax.sim import rollout

    d = Path(sweep_dir)
    mpath = d / "sweep.json"
    if not mpath.is_file():
        raise ConfigError("--from-sweep", f"{d}: no sweep.json (not a sweep folder)")
    man = json.loads(mpath.read_text())
    if cfg is None:
        cfg = sweep_config(d)
    elif man["config_sha256"] != config_sha256(cfg):
        raise ConfigError("--from-sweep", f"{d} was run with another config ({man.get('config')}); pass that config")
    if name not in man["controllers"]:
        raise ConfigError("--controller", f"{name!r} was not swept in {d}; swept: {man['controllers']}")
    if not (0 <= row < man["n"]):
        raise ConfigError("--row", f"{row}: the sweep has rows 0..{man['n'] - 1}")
    plan = make_plan(cfg, name)
    inputs, p, scn = row_rollout(plan, row, man["seed"])
    if sweep_io.table_files(d):
        import pyarrow.compute as pc

        t = sweep_io.read_table(d)
        t = t.filter(pc.and_(pc.equal(t.column("controller"), name), pc.equal(t.column("index"), row)))
        if t.num_rows == 1:
            cols = row_columns(plan, _rows_of(plan, inputs), np.asarray([row]))
            for c in plan.spec.input_columns():
                a, b_ = np.asarray(cols[c], np.float64), np.asarray(t.column(c).to_numpy(zero_copy_only=False), np.float64)
                if not np.allclose(a, b_, rtol=1e-6, atol=0, equal_nan=True):
                    raise ConfigError("--row", f"input {c} recomputed as {a[0]!r} but the table has {b_[0]!r}")
    b = plan.built
    pay = float(np.asarray(inputs["payload"]))
    b = b._replace(params=p, theta=np.asarray(b.theta, np.float64) * pay,
                   theta_after=None if b.theta_after is None else np.asarray(b.theta_after, np.float64) * pay)
    f = rollout.make_rollout(scn, unroll=cfg["run"]["unroll"])
    t0 = time.perf_counter()
    traj = jax.block_until_ready(f(p))
    return b, jax.tree_util.tree_map(np.asarray, traj), time.perf_counter() - t0


def _rows_of(plan, inputs):
    """A one-row sim.sweep.Rows with these inputs (metrics unused: zeros)."""
    import jax

    from ncptc_jax.sim import rollout, sweep as _sw

    one = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], inputs)
    met = jax.tree_util.tree_map(lambda x: np.zeros((1,) + np.shape(x)), rollout.init_metrics(plan.spec.n, np.float64))
    return _sw.Rows(one, met, np.zeros((1, plan.spec.m_total)))
