"""The NumPy baseline of `ncptc bench`: the 2-link NCLPTC closed loop written in plain
NumPy, one environment at a time (tests/oracles/numpy_ref.py, the test oracle that
reproduces the library's trajectory), timed in steps per second, beside the library's
batched closed-form 2-link loop (`ncptc_jax.bench.bench.loop_case`, the `closed` part of
`ncptc bench`) at `--batch` in the same process; their ratio is
`speedup_vs_numpy_at_<batch>`. Case 1 (case1_regulation), float64 for the NumPy loop (as
the oracle test), the config's dtype for the JAX loop, metrics only.

Runs from a checkout of the repository (the oracle is not in the installed package):

    python benchmarks/numpy_baseline.py [--quick] [--batch 1024] [--no-jax] [--out FILE.json]

--quick: 300 NumPy steps and 200 JAX steps (else 1000 and 1000, as `ncptc bench`).
Prints one line per measurement and writes FILE.json (default out/numpy_baseline.json).
"""
from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def numpy_steps_per_s(steps: int) -> float:
    """Steps per second of the NumPy loop on Case 1 (float64), one environment."""
    import numpy as np

    from ncptc_jax.app import build
    from ncptc_jax.bench.bench import bench_config

    sys.path.insert(0, str(ROOT / "tests"))  # the oracle lives in the checkout's tests/
    from oracles import numpy_ref

    cfg = bench_config("case1_regulation", steps, **{"run.dtype": "float64"})
    b = build.build(cfg)
    g, ref = numpy_ref.gains_from_built(b)
    t0 = time.perf_counter()
    numpy_ref.run(g, b.theta, np.asarray(b.params.q0), np.asarray(b.params.qd0), ref, cfg["run"]["dt"], steps)
    return steps / (time.perf_counter() - t0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="out/numpy_baseline.json", help="JSON written (atomically)")
    ap.add_argument("--quick", action="store_true", help="300 NumPy steps, 200 JAX steps (else 1000 / 1000)")
    ap.add_argument("--batch", type=int, default=1024, help="batch of the closed-form JAX loop (default 1024)")
    ap.add_argument("--no-jax", action="store_true", help="time the NumPy loop only")
    args = ap.parse_args(argv)

    import jax

    from ncptc_jax.app.io import atomic_write_json
    from ncptc_jax.bench.bench import loop_case

    dev = jax.devices()[0]
    res = {"device": f"{dev.platform}: {dev.device_kind}", "jax": jax.__version__,
           "host": platform.processor() or platform.machine(), "python": sys.version.split()[0],
           "quick": args.quick}
    print(f"device {res['device']}", flush=True)
    res["numpy_reference_steps_per_s"] = numpy_steps_per_s(300 if args.quick else 1000)
    print(f"  numpy reference: {res['numpy_reference_steps_per_s']:.4g} steps/s", flush=True)
    if not args.no_jax:
        rows = loop_case("case1_regulation", "closed_form", [args.batch], 200 if args.quick else 1000)
        res["closed_form_2link"] = rows
        res[f"speedup_vs_numpy_at_{args.batch}"] = rows[0]["env_steps_per_s"] / res["numpy_reference_steps_per_s"]
        print(f"  speedup at batch {args.batch}: {res[f'speedup_vs_numpy_at_{args.batch}']:.3g}x", flush=True)
    atomic_write_json(Path(args.out), res)
    print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
