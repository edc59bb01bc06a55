"""How well the tuner's gradients point along the true cost's trend, at given gains.

At each point it takes the training cost of the controller as configured (NCLPTC's sat
switch), its central differences at steps h in the tuning map's log coordinates (the
trend over +-h, which averages the fine-scale sawtooth of the sat cost), and two pathwise
gradients: the smooth surrogate's (softsat of half-width tuning.surrogate_width, what the
tuner follows; the first width where it is a list, recorded as `surrogate_width`) and the
exact one of the sat controller. It reports, per h, the cosine of
each gradient with the difference trend and the ratio of their norms, and how consistent
the trends of two h are with each other.

    python benchmarks/gradient_alignment.py --config configs/case1_regulation.toml \\
        --set tuning.per_joint=true --set tuning.gamma=diagonal \\
        --point OUT/tuning.json:gradient --point OUT/tuning.json:cma_es \\
        --out benchmarks/results/tuning/gradient_alignment_cpu2_YYYYMMDD.json

A point is `u0` (the configured gains) or TUNING_JSON:METHOD (that method's gains).
"""
from __future__ import annotations

import argparse
import ast
import json
import platform
import subprocess
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.app import config
from ncptc_jax.app.io import atomic_write_json
from ncptc_jax.tune import loop, tuner


def _overrides(pairs):
    out = {}
    for kv in pairs:
        k, v = kv.split("=", 1)
        try:
            v = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            v = {"true": True, "false": False}.get(v, v)
        out[k] = v
    return out


def gains_overrides(path_method: str) -> dict:
    """Config overrides that make a method's tuned gains (tuning.json) the configured ones."""
    path, method = path_method.rsplit(":", 1)
    g = json.loads(Path(path).read_text())["methods"][method]["gains"]
    gam = np.asarray(g["Gamma"], np.float64)
    return {"nclptc.k": g["k"], "nclptc.mu": g["mu"], "nclptc.lam": g["lam"], "nclptc.omega": g["omega"],
            "nclptc.Tc": g["Tc"], "learning.Gamma": "GAMMA", "_gamma": gam.tolist()}


def measure(cfg_path, base, point, hs):
    ov = dict(base)
    gam = None
    if point != "u0":
        ov.update(gains_overrides(point))
        gam = ov.pop("_gamma")
    raw_gamma = config.load(cfg_path, base)["learning"]["Gamma"]
    if gam is not None:
        g0 = np.asarray(raw_gamma, np.float64)
        ov["learning.Gamma"] = (g0 * np.asarray(gam)).tolist() if np.ndim(gam) else float(g0 * gam)
    out = {"point": point, "surrogate_width": loop.surrogate_widths(config.load(cfg_path, base)["tuning"])[0]}
    grads = {}
    for sur in ("softsat", "none"):
        cfg = config.load(cfg_path, dict(ov, **{"tuning.grad_surrogate": sur, "tuning.blackbox_chunk": 8}))
        s = loop.setup(cfg)
        u0 = {k: jnp.asarray(v, s.built.dtype) for k, v in tuner.init_u(s.built.params.gains, s.spec, s.name).items()}
        x = np.asarray(jax.flatten_util.ravel_pytree(u0)[0], np.float64)
        ev = loop.evaluators(s, u0)
        if "trend" not in out:
            p = x.size
            out["variables"] = p
            out["train_cost"] = float(ev.train(x[None])[0])
            trends = {}
            for h in hs:
                X = np.concatenate([x[None] + h * np.eye(p), x[None] - h * np.eye(p)])
                c = np.concatenate([ev.train(X[i:i + 8]) for i in range(0, len(X), 8)])
                trends[h] = (c[:p] - c[p:]) / (2 * h)
            out["trend"] = {str(h): t.tolist() for h, t in trends.items()}
        v, g = ev.grad(x[None])
        grads[sur] = g[0]
        out[f"{sur}_cost"] = float(v[0])
    cos = lambda a, b: float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    T = {float(h): np.asarray(t) for h, t in out["trend"].items()}
    hs_ = sorted(T)
    out["trend_consistency"] = {f"{a}-{b}": cos(T[a], T[b]) for a, b in zip(hs_, hs_[1:])}
    for sur, g in grads.items():
        key = "surrogate" if sur == "softsat" else "exact"
        out[key] = {str(h): {"cosine": cos(g, T[h]), "norm_ratio": float(np.linalg.norm(g) / np.linalg.norm(T[h]))}
                    for h in hs_}
        out[key]["gradient"] = g.tolist()
    return out


def main(argv=None):
    import sys

    argv = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/case1_regulation.toml")
    ap.add_argument("--set", action="append", default=[], help="section.key=value overrides of the config")
    ap.add_argument("--point", action="append", default=None, help="u0 or TUNING_JSON:METHOD (repeatable)")
    ap.add_argument("--h", default="0.02,0.05,0.1")
    ap.add_argument("--out", default="out/gradient_alignment.json")
    a = ap.parse_args(argv)
    base = _overrides(a.set)
    hs = [float(x) for x in a.h.split(",")]
    res = {"command": "python benchmarks/gradient_alignment.py " + " ".join(argv),
           "config": a.config, "overrides": base, "device": str(jax.devices()[0].device_kind),
           "host": platform.node(),
           "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip(),
           "points": []}
    for pt in a.point or ["u0"]:
        r = measure(a.config, base, pt, hs)
        res["points"].append(r)
        print(f"{pt}: cost {r['train_cost']:.5e}; surrogate cos "
              + ", ".join(f"{h}: {r['surrogate'][h]['cosine']:+.3f}" for h in r["trend"])
              + "; exact cos " + ", ".join(f"{h}: {r['exact'][h]['cosine']:+.3f}" for h in r["trend"]), flush=True)
        atomic_write_json(Path(a.out), res)
    print(f"-> {a.out}")


if __name__ == "__main__":
    main()
