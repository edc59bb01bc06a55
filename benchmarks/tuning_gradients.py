"""Why the tuner follows a smooth surrogate: the Case 1 tuning cost along u_lam and u_k
around the paper's gains, per switch (sat as configured, softsat, tanh), with the pathwise
(forward-mode) derivative against the trend slope (least squares over the scan) and the
ripple (mean |residual| of a per-rollout quadratic fit, over the mean cost).

    python benchmarks/tuning_gradients.py [--config FILE] [--out FILE] [--horizon S] [--points N] [--width W]

float64, the [tuning] batch of the config; prints one line per switch and writes JSON
(benchmarks/results/tuning/case1_gradient_ripple_cpu2_20261213.json is its output for the
defaults on the 2-core CPU VM). Run from the repository root (the default --config is a
path in the checkout).
"""
from __future__ import annotations

import argparse
import copy
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/case1_regulation.toml")
    ap.add_argument("--out", default="out/tuning_gradients/gradient_ripple_case1.json")
    ap.add_argument("--horizon", type=float, default=0.5)
    ap.add_argument("--points", type=int, default=26)
    ap.add_argument("--width", type=float, default=0.05, help="scan u0 +- width")
    a = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    from ncptc_jax.app import config
    from ncptc_jax.app.io import atomic_write_json
    from ncptc_jax.tune import loop
    from ncptc_jax.tune import tuner

    base = config.load(a.config)
    base["run"]["dtype"] = "float64"
    base["tuning"]["horizon"] = a.horizon
    rows = []
    for sw in ("sat", "softsat", "tanh"):
        cfg = copy.deepcopy(base)
        cfg["nclptc"]["switch"] = sw
        s = loop.setup(cfg)
        b, spec, train = s.built, s.spec, s.train
        u0 = {k: jnp.asarray(v, b.dtype) for k, v in tuner.init_u(b.params.gains, spec).items()}
        cost = tuner.make_cost(b.scenario, train, spec)
        terms = jax.jit(lambda uu: cost(uu)[1][0])

        def per_rollout(uu):  # (B,) the cost of each training rollout
            return np.asarray(tuner.rollout_cost(terms(uu)))

        _, _, grad = jax.jit(tuner.value_and_grad(cost, "forward"))(u0)
        row = {"switch": sw, "cost": float(per_rollout(u0).mean())}
        for var in [v for v in ("lam", "k") if v in u0]:  # no k with tuning.tune_k = false
            ds = np.linspace(-a.width, a.width, a.points)
            cs = np.array([per_rollout({**u0, var: u0[var] + d}) for d in ds])  # (points, batch)
            fit = np.array([np.polyval(np.polyfit(ds, cs[:, j], 2), ds) for j in range(cs.shape[1])]).T
            row[var] = {"trend_slope": float(np.polyfit(ds, cs.mean(1), 1)[0]), "pathwise": float(grad[var]),
                        "ripple": float(np.abs(cs - fit).mean() / np.abs(cs).mean())}
        rows.append(row)
        print(f"{sw:8s} cost {row['cost']:.5e}  " + "  ".join(
            f"u_{v}: trend {row[v]['trend_slope']:+.3e} pathwise {row[v]['pathwise']:+.3e} ripple {row[v]['ripple']:.1e}"
            for v in ("lam", "k") if v in row), flush=True)
    atomic_write_json(Path(a.out), {"config": a.config, "horizon": a.horizon, "points": a.points,
                                    "width": a.width, "rows": rows, "device": jax.devices()[0].device_kind})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
