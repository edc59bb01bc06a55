"""`ncptc certify`: a statement, with a confidence bound, that a config's controller keeps
its prescribed bounds over the uncertainty its [sweep] table states.

    cert = certify(cfg, "out/cert", n=100_000, seed=7)     # certificate.json beside the sweep's table
    cert = certify(cfg, "out/cert", resume=True)           # continues a killed run (same result)

A certificate is a sweep (app/sweep.py: run_sweep, the same rows `ncptc sweep --seed SEED`
runs, so `ncptc run CONFIG --from-sweep DIR --row K` replays any of them) of N fresh rollouts
and a summary of it, `certificate.json`:

* the one-sided Clopper-Pearson upper bound, at 95 %, on the probability that a rollout
  drawn from the [sweep] distributions leaves a bound (or diverges: a non-finite step is a
  violation), from the number of violating rollouts among N independent draws; with none,
  1 - 0.05^(1/N), 3.0e-5 at N = 10^5;
* the smallest margin's quantiles, the inputs the violations follow (`violation_split`),
  the worst parameter error at the end of the rollout, t = horizon (learning controllers;
  the sweep's streaming metrics keep no earlier window);
* what a reader needs to reproduce or reject it: the config's content hash, the library
  version, the distribution table as written, N, the seed, the dtype and device;
* where a tune over the same distributions chose the gains (tuning.distribution = 'sweep'),
  the rows it trained and checked on: a certificate refuses that tuning seed, whose rows
  would overlap them (ConfigError on --seed, naming both seeds), since a bound on rows the
  tune has seen is no bound;
* with a reference config (`reference`), `tracking_ratio`: the certified gains' tracking cost
  over the reference's on the reference's nominal held-out batch (its [tuning] table,
  initial-error and payload spreads only, tracking terms: `nominal_tracking_cost`);
* `precision`: the rows whose smallest margin is closest to 0 re-run in float64 from the same
  inputs and measurement noise, and how many change status (a bound is stated in the sweep's
  dtype; rows within rounding of a bound can change status with the precision).

What it states is a property of the distribution as written, not of the world: a range left
out of [sweep] is held at its configured value in every rollout (docs/certify.md).
"""
from __future__ import annotations

import copy
import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np

from ncptc_jax.app import sweep as app_sweep
from ncptc_jax.app import sweep_io
from ncptc_jax.app.config import ConfigError
from ncptc_jax.app.io import atomic_write_json, jsonable

CERTIFICATE_VERSION = 1
CONFIDENCE = 0.95
MARGIN_QUANTILES = (("min", 0.0), ("q0001", 1e-4), ("q001", 1e-3), ("q01", 0.01), ("q05", 0.05),
                    ("median", 0.5))


def check_seed(cfg, seed: int) -> None:
    """ConfigError (--seed) where `seed` could draw a row that the config's tune over the
    [sweep] distributions trained or was checked on (tuning.distribution = 'sweep' under the
    same seed: tune/loop.py sweep_rows); the rows of two different seeds come from
    different keys, PRNGKey(seed)."""
    tc = cfg.get("tuning") or {}
    if tc.get("distribution") == "sweep" and int(tc.get("seed", -1)) == int(seed):
        last = int(tc["batch"]) + int(tc["heldout"]) - 1
        raise ConfigError("--seed", f"{seed} is tuning.seed = {tc['seed']}: the tune drew its training and held-out "
                          f"rows 0..{last} from it, and a certificate must count rollouts the tune never saw; "
                          f"pass another --seed (sweep.seed = {cfg['sweep']['seed']})")


def violation_split(table, columns, violating: np.ndarray) -> list[dict]:
    """For each input column that varies: the violation rate among the rows in its lowest
    and highest quarter, their ratio (high over low; inf where low has none), and the mean
    of the input over the violating rows and over all rows. Sorted by how far the ratio is
    from 1 (either way). violating: (N,) bool."""
    out = []
    v = np.asarray(violating, bool)
    for c in columns:
        x = np.asarray(table.column(c).to_numpy(zero_copy_only=False), np.float64)
        if x.size == 0 or not np.all(np.isfinite(x)) or np.ptp(x) == 0:
            continue
        lo, hi = np.quantile(x, [0.25, 0.75])
        r_lo = float(v[x <= lo].mean()) if np.any(x <= lo) else 0.0
        r_hi = float(v[x >= hi].mean()) if np.any(x >= hi) else 0.0
        ratio = r_hi / r_lo if r_lo > 0 else (math.inf if r_hi > 0 else 1.0)
        out.append({"input": c, "rate_low_quarter": r_lo, "rate_high_quarter": r_hi, "ratio_high_low": ratio,
                    "mean_violating": float(x[v].mean()) if v.any() else None, "mean_all": float(x.mean())})
    far = lambda d: abs(math.log(d["ratio_high_low"])) if 0 < d["ratio_high_low"] < math.inf else math.inf
    return sorted(out, key=lambda d: (d["rate_low_quarter"] == d["rate_high_quarter"] == 0.0, -far(d)))


def nominal_tracking_cost(cfg, name: str) -> float:
    """The mean tracking cost (tuner.TRACKING_TERMS with the [tuning] table's weights) of the
    config's gains as configured over its [tuning] table's held-out batch drawn with the
    'spread' distribution (initial errors and payload only: nominal conditions), at
    tuning.horizon."""
    import jax

    from ncptc_jax.sim import rollout
    from ncptc_jax.tune import loop, tuner

    c = copy.deepcopy(cfg)
    c["tuning"] = dict(c["tuning"], distribution="spread", w_param_window=0.0)
    s = loop.setup(c, name)
    spec = s.spec._replace(w_param=0.0, w_param_window=0.0, w_violation=0.0, w_tail=0.0)
    roll = jax.jit(jax.vmap(lambda p: rollout.rollout(s.built.scenario, p)))
    tr = roll(s.held.params)
    terms = jax.vmap(lambda m, th, t, sc: tuner.cost_terms(m, th, t, sc, spec))(
        tr.metrics, tr.theta_hat_final, s.held.theta, s.held.theta_scale)
    return float(np.mean(sum(np.asarray(terms[k], np.float64) for k in tuner.TRACKING_TERMS)))


def with_gains_of(ref, cfg, name: str) -> dict:
    """The reference config `ref` with `cfg`'s controller table, [learning] table and torque
    limit: cfg's controller under ref's [tuning] table (the same arm: ConfigError if the
    joint counts differ)."""
    if int(ref["n"]) != int(cfg["n"]):
        raise ConfigError("--reference", f"the reference has {ref['n']} joints, the config {cfg['n']}")
    key = lambda c: json.dumps(c["arm"], sort_keys=True, default=lambda o: np.asarray(o).tolist())
    if key(ref) != key(cfg):
        raise ConfigError("--reference", f"the reference's [arm] ({ref.get('_path')}) is not the config's: a tracking "
                          "ratio compares gains on one arm")
    out = copy.deepcopy(ref)
    out[name] = copy.deepcopy(cfg[name])
    out["learning"] = copy.deepcopy(cfg["learning"])
    out["controller"] = dict(out["controller"], tau_max=cfg["controller"]["tau_max"], name=name)
    return out


def precision_check(cfg, name: str, table, seed: int, rows: np.ndarray, out=None, chunk: int = 64) -> dict:
    """The rows `rows` re-run in float64 from their inputs as the sweep drew them (in the
    sweep's dtype, then cast): how many change their violating status. The rows run `chunk`
    at a time (the sweep's scenario, one recorded sample). float64 is switched on only
    before anything is traced: where this process runs without it, the rows are re-run in a
    child process (`python -m ncptc_jax.tune.certify`) that reads the config from the sweep
    folder `out`."""
    import jax

    rows = np.asarray(rows, np.int64)
    if rows.size == 0:
        return {"rows": 0, "changed": 0, "changed_rows": []}
    if jax.config.jax_enable_x64:
        v64 = float64_violations(cfg, name, seed, rows, chunk)
    else:
        import os
        import subprocess
        import sys
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            src, dst = Path(tmp) / "rows.json", Path(tmp) / "v64.json"
            src.write_text(json.dumps({"name": name, "seed": int(seed), "rows": rows.tolist(), "chunk": chunk}))
            env = dict(os.environ, JAX_ENABLE_X64="1")
            subprocess.run([sys.executable, "-m", "ncptc_jax.tune.certify", str(out), str(src), str(dst)],
                           check=True, env=env)
            v64 = np.asarray(json.loads(dst.read_text()), bool)
    index = np.asarray(table.column("index").to_numpy(), np.int64)
    v_tab = np.asarray(table.column("ppb_violations").to_numpy(), np.int64) > 0
    where = {int(k): i for i, k in enumerate(index)}
    v32 = np.asarray([v_tab[where[int(k)]] for k in rows])
    changed = rows[v32 != v64]
    return {"rows": int(rows.size), "changed": int(changed.size), "changed_rows": changed.tolist(),
            "violating_in_float64": int(v64.sum()), "violating_in_sweep_dtype": int(v32.sum())}


def float64_violations(cfg, name: str, seed: int, rows: np.ndarray, chunk: int = 64) -> np.ndarray:
    """(len(rows),) bool: whether each row, its inputs and its measurement noise drawn as
    the sweep drew them (in the config's dtype) and cast to float64, leaves a bound in a
    float64 rollout. Needs float64 on (jax_enable_x64) before anything was traced."""
    import jax
    import jax.numpy as jnp

    from ncptc_jax.sim import rollout
    from ncptc_jax.sim import sweep as sim_sweep

    plan = app_sweep.make_plan(cfg, name)
    c64 = copy.deepcopy(cfg)
    c64["run"] = dict(c64["run"], dtype="float64")
    plan64 = app_sweep.make_plan(c64, name)  # turns float64 on (app/build.py: setup_dtype)
    root = jax.random.PRNGKey(seed)
    # the measurement noise drawn as the sweep drew it (in its dtype), then cast
    scn = dataclasses.replace(plan64.scenario, noise_dtype=str(np.dtype(plan.built.dtype)))

    def one(k):
        inputs = sim_sweep.sample(plan.spec, plan.base, root, k)
        inputs = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64), inputs)
        key = jax.random.fold_in(sim_sweep.row_key(root, k), sim_sweep.STREAMS["noise"])
        p = sim_sweep.apply(plan64.spec, plan64.base, inputs, key)
        return rollout.rollout(scn, p).metrics.violations

    f = jax.jit(jax.vmap(one))
    v64 = []
    for i in range(0, rows.size, chunk):
        idx = rows[i:i + chunk]
        pad = np.concatenate([idx, np.full(chunk - idx.size, idx[-1])])
        v64.append(np.asarray(f(jnp.asarray(pad, jnp.int32)))[: idx.size])
    return np.concatenate(v64) > 0


def certify(cfg, out, n: int | None = None, seed: int | None = None, chunk: int | None = None,
            controller: str | None = None, resume: bool = False, reference=None, recheck: int = 256,
            progress: bool = True, on_chunk=None) -> dict:
    """Run (resume=True: continue) the certificate of `cfg`'s controller (default
    controller.name) into the folder `out` and return it (what certificate.json holds:
    non-finite numbers as None). With several processes (jax.distributed, as
    app.sweep.run_sweep) every process runs the sweep and process 0 the summary; the
    others return {}.

    n, seed, chunk: the sweep's (default sweep.n, sweep.seed, sweep.chunk); reference: a
    loaded config whose gains and [tuning] table define `tracking_ratio` (None: no ratio);
    recheck: this many rows, those whose smallest margin is closest to 0 on either side
    (the ones a change of precision can move across a bound), re-run in float64
    (`precision_check`; 0: none). on_chunk:
    as run_sweep's (tests interrupt there). ConfigError before any compilation for a seed
    that overlaps the tune's rows (`check_seed`) or a reference of another arm; the
    tracking ratio is computed before the sweep, so a reference whose [tuning] table does
    not fit fails before the N rollouts; ConfigError before the sweep compiles for a resume
    of another study (app.sweep.run_sweep)."""
    import jax

    from ncptc_jax.app.build import resolve_dtype
    from ncptc_jax.sim.sweep import violation_upper_bound

    t0 = time.perf_counter()
    name = controller or cfg["controller"]["name"]
    seed = int(cfg["sweep"]["seed"] if seed is None else seed)
    check_seed(cfg, seed)
    tracking = None
    if reference is not None:  # first: a reference that does not fit the config fails before the N rollouts
        own = nominal_tracking_cost(with_gains_of(reference, cfg, name), name)
        base = nominal_tracking_cost(reference, reference["controller"]["name"])
        tracking = {"reference": reference.get("_path"), "cost": own, "reference_cost": base,
                    "heldout": int(reference["tuning"]["heldout"]), "horizon_s": float(reference["tuning"]["horizon"])}
    out = Path(out)
    cpath = out / "certificate.json"
    if not resume:
        cpath.unlink(missing_ok=True)
    doc = app_sweep.run_sweep(cfg, out, n=n, chunk=chunk, seed=seed, controllers=[name], resume=resume,
                              progress=progress, figures=False, on_chunk=on_chunk)
    if jax.process_index() != 0:
        app_sweep.barrier("ncptc-certify-done")  # process 0 summarises; every process leaves together
        return {}
    table = sweep_io.read_table(out)
    N = table.num_rows
    viol = np.asarray(table.column("ppb_violations").to_numpy(), np.int64) > 0
    div = np.asarray(table.column("diverged").to_numpy(zero_copy_only=False), bool)
    mm = np.asarray(table.column("ppb_min_margin").to_numpy(zero_copy_only=False), np.float64)
    mm = np.where(np.isfinite(mm), mm, -np.inf)  # a diverged rollout has no margin: the smallest
    k = int(viol.sum())
    plan = app_sweep.make_plan(cfg, name)
    inputs = [c for c in plan.spec.input_columns() if c in table.column_names]
    cert = {
        "certificate_version": CERTIFICATE_VERSION, "library_version": app_sweep.library_version(),
        "config": cfg.get("_path"), "config_sha256": app_sweep.config_sha256(cfg), "controller": name,
        "distribution": copy.deepcopy((cfg.get("_raw") or {}).get("sweep", {})),
        "n": N, "seed": seed, "dtype": resolve_dtype(cfg["run"]["dtype"]),
        "device": doc.get("device"), "processes": doc.get("processes"), "devices": doc.get("devices"),
        "horizon_s": doc.get("horizon_s"),
        "violating": k, "diverged": int(div.sum()), "violation_fraction": k / N if N else None,
        "confidence": CONFIDENCE, "violation_probability_upper_95": violation_upper_bound(k, N, CONFIDENCE),
        "bound_method": "one-sided Clopper-Pearson: the 0.95 quantile of Beta(violating + 1, n - violating)",
        # quantiles that are values of the sample (no interpolation: a diverged row's -inf stays -inf)
        "min_margin": {q: float(np.quantile(mm, p, method="inverted_cdf")) for q, p in MARGIN_QUANTILES},
        "violations_follow": violation_split(table, inputs, viol) if k else [],
        "e0_inside_initial_bounds": doc.get("e0_inside_initial_bounds"),
    }
    if "param_error_worst_final" in table.column_names:
        w = np.asarray(table.column("param_error_worst_final").to_numpy(zero_copy_only=False), np.float64)
        f = w[np.isfinite(w)]
        cert["identification"] = {"worst_param_error_final_median": float(np.median(f)) if f.size else None,
                                  "worst_param_error_final_q95": float(np.quantile(f, 0.95)) if f.size else None,
                                  "rollouts_within_5pct_at_end": int((f <= 0.05).sum()), "rollouts": int(w.size)}
    tc = cfg["tuning"]
    if tc.get("distribution") == "sweep":
        cert["tuning"] = {"distribution": "sweep", "seed": int(tc["seed"]),
                          "rows": [0, int(tc["batch"]) + int(tc["heldout"])]}
    if tracking is not None:
        cert["tracking"] = tracking
        cert["tracking_ratio"] = tracking["cost"] / tracking["reference_cost"] if tracking["reference_cost"] > 0 else None
    if recheck:
        near = np.argsort(np.where(np.isfinite(mm), np.abs(mm), np.inf), kind="stable")[:recheck]
        idx = np.asarray(table.column("index").to_numpy(), np.int64)
        cert["precision"] = precision_check(cfg, name, table, seed, np.sort(idx[near]), out)
    cert["statement"] = statement(cert)
    cert["wall_s"] = time.perf_counter() - t0
    cert = jsonable(cert)  # non-finite numbers as None, as the file holds them
    atomic_write_json(cpath, cert)
    app_sweep.barrier("ncptc-certify-done")
    return cert


def statement(cert: dict) -> str:
    """The certificate in one sentence."""
    return (f"Over {cert['n']} rollouts drawn from the [sweep] distributions of {cert['config']} (seed "
            f"{cert['seed']}, {cert['dtype']}), {cert['violating']} left a prescribed bound or diverged "
            f"({cert['diverged']} diverged): P(violation) <= {cert['violation_probability_upper_95']:.3g} at 95 % "
            f"confidence (one-sided Clopper-Pearson), for that distribution only.")


def read_certificate(path) -> dict:
    """A certificate.json (a file or the folder holding it)."""
    p = Path(path)
    return json.loads((p / "certificate.json" if p.is_dir() else p).read_text())


def _main(argv) -> None:
    """`python -m ncptc_jax.tune.certify SWEEP_DIR ROWS.json OUT.json`: precision_check's
    child (float64 on from the start): the float64 violation of each row, as a JSON list."""
    sweep_dir, src, dst = argv
    job = json.loads(Path(src).read_text())
    cfg = app_sweep.sweep_config(sweep_dir)
    man = json.loads((Path(sweep_dir) / "sweep.json").read_text())
    cfg["run"]["dtype"] = man["dtype"]  # the sweep's, whatever "auto" would give with float64 on
    v = float64_violations(cfg, job["name"], job["seed"], np.asarray(job["rows"], np.int64), job["chunk"])
    Path(dst).write_text(json.dumps([bool(x) for x in v]))


if __name__ == "__main__":
    import sys

    _main(sys.argv[1:])
