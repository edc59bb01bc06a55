"""What the softsat surrogate's half-width does to the tuner's gradient, at given gains and
along the segment between two tuned points.

At each point (u0 or TUNING_JSON:METHOD) it takes the training cost of the controller as
configured (sat), its trend (central differences at step h in the tuning map's log
coordinates), and for each width r of `--widths` the surrogate's cost (its relative bias
against sat's) and its pathwise gradient (cosine with the trend, norm ratio); the exact
pathwise gradient of sat ("none") beside them. Along the segment from the first to the
second `--line` point (extended by 20 % past the second) it reports sat's cost and each
surrogate's: whether the true cost falls along it while a surrogate's rises (a biased
surrogate), or rises and falls (two basins).

    python benchmarks/surrogate_width.py --tune TUNING_JSON \\
        --out benchmarks/results/tuning/surrogate_width_case1_cpu2_YYYYMMDD.json

`--tune TUNING_JSON` gives the points u0, TUNING_JSON:gradient and TUNING_JSON:cma_es and
the segment between the last two.
"""
from __future__ import annotations

import argparse
import json
import platform
import subprocess
from pathlib import Path

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

from ncptc_jax.app import config
from ncptc_jax.app.io import atomic_write_json
from ncptc_jax.controllers.nclptc import CAPS, log_excess
from ncptc_jax.tune import loop, tuner


def _setup(cfg_path, width, sur="softsat"):
    cfg = config.load(cfg_path, {"tuning.grad_surrogate": sur, "tuning.surrogate_width": width,
                                 "tuning.blackbox_chunk": 8, "tuning.methods": ["gradient"]})
    s = loop.setup(cfg)
    u0 = {k: jnp.asarray(v, s.built.dtype) for k, v in tuner.init_u(s.built.params.gains, s.spec, s.name).items()}
    return s, u0, loop.evaluators(s, u0)


def point_u(s, point):
    """The flat u (p,) of a point: u0, or a tuned method's gains (tuning.json) mapped back
    through the tuning map (checked: they map forward to the same gains)."""
    gains = s.built.params.gains
    if point == "u0":
        u = tuner.init_u(gains, s.spec, s.name)
    else:
        path, method = point.rsplit(":", 1)
        g = json.loads(Path(path).read_text())["methods"][method]["gains"]
        dt = gains.smc.k.dtype
        full = lambda v: jnp.broadcast_to(jnp.asarray(v, dt), gains.smc.k.shape)
        smc = gains.smc._replace(k=full(g["k"]), mu=full(g["mu"]), lam=full(g["lam"]), omega=full(g["omega"]))
        u = tuner.init_u(gains._replace(smc=smc, Tc=jnp.asarray(g["Tc"], dt)), s.spec, s.name)
        C = dict(s.spec.caps) if s.spec.caps else CAPS  # init_u gives Gamma's multiplier 1; the tuned one:
        u["Gamma"] = float(log_excess(float(g["Gamma"]), C["Gamma"]))
        back = tuner.gains_dict({k: jnp.asarray(v, jnp.float64) for k, v in u.items()}, s.spec, s.name)
        for k, v in g.items():
            np.testing.assert_allclose(back[k], v, rtol=1e-4, err_msg=f"{point}: {k}")
    return np.asarray(jax.flatten_util.ravel_pytree({k: jnp.asarray(v, jnp.float64) for k, v in u.items()})[0])


def main(argv=None):
    import sys

    argv = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/case1_regulation.toml")
    ap.add_argument("--tune", required=True, help="a tuning.json of the config's scalar table")
    ap.add_argument("--widths", default="0.5,0.2,0.1,0.05,0.02")
    ap.add_argument("--h", type=float, default=0.05)
    ap.add_argument("--line-widths", default="0.5,0.1")
    ap.add_argument("--out", default="out/surrogate_width.json")
    a = ap.parse_args(argv)
    widths = [float(w) for w in a.widths.split(",")]
    points = ["u0", f"{a.tune}:gradient", f"{a.tune}:cma_es"]
    s, u0, ev = _setup(a.config, widths[0])
    if s.spec.per_joint or s.spec.gamma != "scalar":
        raise SystemExit("surrogate_width.py: the scalar tuning table only (tuning.per_joint = false, gamma = 'scalar')")
    X = {pt: point_u(s, pt) for pt in points}
    p = X["u0"].size
    res = {"command": "python benchmarks/surrogate_width.py " + " ".join(argv), "config": a.config,
           "h": a.h, "device": str(jax.devices()[0].device_kind), "host": platform.node(),
           "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip(),
           "variables": sorted(u0), "points": {}, "line": {}}
    cos = lambda g, t: float(g @ t / (np.linalg.norm(g) * np.linalg.norm(t)))
    for pt, x in X.items():
        E = np.concatenate([x[None] + a.h * np.eye(p), x[None] - a.h * np.eye(p)])
        c = np.asarray(ev.train(E), np.float64)
        trend = (c[:p] - c[p:]) / (2 * a.h)
        res["points"][pt] = {"u": x.tolist(), "train_cost": float(ev.train(x[None])[0]), "trend": trend.tolist(),
                             "surrogates": {}}
    for w in [*widths, None]:
        _, _, evw = _setup(a.config, w if w is not None else widths[0], "softsat" if w is not None else "none")
        key = f"softsat {w}" if w is not None else "none (exact sat)"
        for pt, x in X.items():
            r = res["points"][pt]
            v, g = evw.grad(x[None])
            g, t = np.asarray(g[0], np.float64), np.asarray(r["trend"])
            r["surrogates"][key] = {"cost": float(v[0]), "bias": float(v[0]) / r["train_cost"] - 1.0,
                                    "cosine": cos(g, t), "norm_ratio": float(np.linalg.norm(g) / np.linalg.norm(t)),
                                    "gradient": g.tolist()}
            print(f"{key:18s} {pt[-12:]:>12s}: bias {r['surrogates'][key]['bias']:+.4f}, "
                  f"cos {r['surrogates'][key]['cosine']:+.3f}, norm ratio {r['surrogates'][key]['norm_ratio']:.2f}", flush=True)
        atomic_write_json(Path(a.out), res)
    ga, gc = X[points[1]], X[points[2]]
    ts = np.linspace(0.0, 1.2, 13)
    L = np.stack([(1 - t) * ga + t * gc for t in ts])
    res["line"] = {"from": points[1], "to": points[2], "t": ts.tolist(),
                   "sat": np.asarray(ev.train(L), np.float64).tolist()}
    for w in [float(x) for x in a.line_widths.split(",")]:
        _, _, evw = _setup(a.config, w)
        # the surrogate's own cost along the line: its controller's forward rollouts
        cs = np.concatenate([np.asarray(evw.grad(L[i:i + 1])[0], np.float64) for i in range(len(L))])
        res["line"][f"softsat {w}"] = cs.tolist()
    atomic_write_json(Path(a.out), res)
    print("line t:", " ".join(f"{t:.1f}" for t in ts))
    for k in [k for k in res["line"] if k not in ("from", "to", "t")]:
        print(f"{k:12s}", " ".join(f"{c:.4e}" for c in res["line"][k]))
    print(f"-> {a.out}")


if __name__ == "__main__":
    main()
