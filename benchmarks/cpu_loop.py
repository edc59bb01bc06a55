"""Where a CPU step of the batched Case 1 loop goes: the learning law's share.

The closed-form 2-link NCLPTC loop (`make_rollout(batched=True)`, metrics only) at one batch
size, in one process, with the shipped law and with the options that change the step's
cost (`learning.refresh = "block"`, the learning step's eigensolver `learning.eigh =
"jacobi"`: fused Jacobi sweeps over the batch instead of one LAPACK call per matrix, the
lambda_min monitor off, no learning at all), and
the plant's solve H^-1 (tau - bias) by the library's `plants.spd_solve` (an unrolled
Cholesky factorisation in plain jnp for n <= 8) or by `jnp.linalg.solve` (`--lu`: a
batched LAPACK call per matrix on a CPU, the library's solve before spd_solve, for the
shipped law). The process splits the host into
`--host-devices` JAX devices (XLA_FLAGS, as `ncptc sweep --host-devices` does): every
variant runs as one vmapped batch on one of them, and the laws of `--shard-laws` also
`--sub-batches` rollouts at a time (`make_rollout(sub_batch=S)`: lax.map over vmapped
groups) on one device and on all of them (`devices=`: shard_map, each device running its
share S at a time). Every variant is compiled first, then the variants are timed in
interleaved rounds (the best of `--rounds`), so the ratios compare runs under the same
machine load. Ratios are against the shipped law, one vmapped batch on one device, with
the LU solve (`--lu`; without it, against the library's solve).

    python benchmarks/cpu_loop.py --lu --out benchmarks/results/throughput/cpu_loop_case1_cpu2_YYYYMMDD.json
"""
from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time
from pathlib import Path


def _host_devices(argv) -> int:
    for i, a in enumerate(argv):
        if a == "--host-devices" and i + 1 < len(argv):
            return int(argv[i + 1])
        if a.startswith("--host-devices="):
            return int(a.split("=", 1)[1])
    return 2


if "jax" not in sys.modules and "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    # the device count is fixed when JAX starts: set it before the import
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count="
                               f"{_host_devices(sys.argv[1:])}").strip()

import jax  # noqa: E402
import jax.numpy as jnp

from ncptc_jax.app import build
from ncptc_jax.bench import bench
from ncptc_jax.models import plants
from ncptc_jax.sim import rollout

LAW = {  # learning-law settings: (label, overrides)
    "shipped law": {},
    "refresh block": {"learning.refresh": "block"},
    "no monitor": {"learning.monitor": False},
    "jacobi step solver": {"learning.eigh": "jacobi"},
    "block + jacobi": {"learning.refresh": "block", "learning.eigh": "jacobi"},
    "no learning": {"learning.monitor": False, "learning.learn": False},
}


def _lu_solve(A, b):
    """x = A^-1 b by jnp.linalg.solve (LU; on a CPU one LAPACK call per matrix)."""
    return jnp.linalg.solve(A, b[..., None])[..., 0]


def compiled(over, solve, batch, steps, devices=1, sub_batch=0):
    """The compiled batched rollout of Case 1 with `over` and the plant's solve `solve`
    (None: the library's), sub_batch rollouts at a time (0: one vmapped batch), on one
    device or shard-mapped over the first `devices`."""
    saved = plants.spd_solve
    if solve is not None:
        plants.spd_solve = solve  # looked up by plants.forward_dynamics when traced
    try:
        cfg = bench.bench_config("case1_regulation", steps, **{"plant.kind": "closed_form", **over})
        b = build.build(cfg)
        p = rollout.batch_params(b.params, batch)
        devs = tuple(jax.devices()[:devices]) if devices > 1 else None
        if devs:
            p = rollout.shard_batch(p, devs)
        t0 = time.perf_counter()
        # make_rollout unwrapped from its cache: a cached program would keep the solve it was
        # traced with
        g = rollout.make_rollout.__wrapped__(b.scenario, batched=True, sub_batch=sub_batch, devices=devs)
        f = g.lower(p).compile()
        return f, p, time.perf_counter() - t0
    finally:
        plants.spd_solve = saved


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="out/cpu_loop.json")
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--lu", action="store_true",
                    help="also the shipped law with jnp.linalg.solve (LU), one vmapped batch on one device: the baseline")
    ap.add_argument("--host-devices", type=int, default=2, help="JAX devices the host is split into (read before JAX starts)")
    ap.add_argument("--shard-laws", default="shipped law,refresh block",
                    help="comma-separated laws also run in sub-batches, on one device and on every host device")
    ap.add_argument("--sub-batches", default="16,64",
                    help="comma-separated sub-batch sizes (at most 64 with several host devices: jaxlib 0.10's "
                         "batched LAPACK kernels deadlock above, docs/performance.md)")
    a = ap.parse_args(argv)
    ndev = len(jax.devices())
    shard_laws = [x for x in a.shard_laws.split(",") if x]
    subs = [int(x) for x in a.sub_batches.split(",") if x]
    LIB, LU = "spd_solve (library)", "jnp.linalg.solve"
    base_key = (LU if a.lu else LIB, "shipped law", 1, 0)
    plan = [(LU, "shipped law", 1, 0)] if a.lu else []
    plan += [(LIB, law, 1, 0) for law in LAW]
    for law in shard_laws:
        for S in subs:
            plan += [(LIB, law, 1, S)] + ([(LIB, law, ndev, S)] if ndev > 1 else [])
    variants = {}
    for solve_name, law, d, S in plan:
        solve = _lu_solve if solve_name == LU else None
        f, p, c = compiled(LAW[law], solve, a.batch, a.steps, d, S)
        jax.block_until_ready(f(p))  # the first call
        variants[(solve_name, law, d, S)] = {"f": f, "p": p, "compile_s": c, "runs": []}
        print(f"  compiled {solve_name}, {law}, {d} device(s), sub-batch {S or a.batch} ({c:.1f} s)", flush=True)
    for _ in range(a.rounds):
        for v in variants.values():
            t0 = time.perf_counter()
            jax.block_until_ready(v["f"](v["p"]))
            v["runs"].append(time.perf_counter() - t0)
    base = min(variants[base_key]["runs"])
    rows = []
    for (solve_name, law, d, S), v in variants.items():
        t = min(v["runs"])
        rows.append({"solve": solve_name, "law": law, "overrides": LAW[law], "devices": d, "sub_batch": S,
                     "batch": a.batch,
                     "steps": a.steps, "run_s": t, "runs_s": v["runs"], "compile_s": v["compile_s"],
                     "env_steps_per_s": a.batch * a.steps / t, "speedup": base / t})
        print(f"  {solve_name:19s} {law:18s} {d} dev sub {S:4d} {a.batch * a.steps / t:10.4g} env-steps/s  x{base / t:.2f}",
              flush=True)
    res = {"command": "python benchmarks/cpu_loop.py " + " ".join(argv or []), "host": platform.node(),
           "device": str(jax.devices()[0].device_kind), "host_devices": ndev, "jax": jax.__version__,
           "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip(),
           "rows": rows}
    from ncptc_jax.app.io import atomic_write_json

    atomic_write_json(Path(a.out), res)
    print(f"-> {a.out}")


if __name__ == "__main__":
    main(sys.argv[1:])
