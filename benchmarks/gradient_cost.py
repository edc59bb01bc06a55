"""The cost of one tuning gradient as a multiple of one forward rollout, in one process.

For each problem (a config, a tuning map size) it times, after compilation, the training
cost of the batch (the forward rollouts) and its gradient in forward mode (jacfwd), in
reverse mode through a plain scan and through nested checkpointed scans (depth 2 and 3),
and reports each as a ratio to the forward rollout, with the reverse pass's estimated
residual memory (tune/tuner.py: plan_gradient) and what grad_mode = 'auto' picks.

    python benchmarks/gradient_cost.py --out benchmarks/results/tuning/gradient_cost_cpu2_YYYYMMDD.json
    python benchmarks/gradient_cost.py --problems case1_scalar --modes forward,reverse --repeat 5

Problems: case1_scalar (Case 1, 6 variables), case1_high (per-joint k, mu, lam, omega, a
diagonal Gamma and T_c: 16 variables), vp6242_high (the VP-6242 with the same map, on its
recursive dynamics as configs/tuning/vp6242_high.toml: 71 variables; --vp-horizon shortens
its horizon; --batch replaces the configs' training batch). `--skip vp6242_high:forward`
leaves out one problem's mode (71 tangents make the forward-mode program slow to compile on
a CPU).
"""
from __future__ import annotations

import argparse
import platform
import subprocess
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.app import config
from ncptc_jax.app.io import atomic_write_json
from ncptc_jax.tune import loop, tuner

PROBLEMS = {
    "case1_scalar": ("configs/case1_regulation.toml", {}),
    "case1_high": ("configs/case1_regulation.toml", {"tuning.per_joint": True, "tuning.gamma": "diagonal"}),
    "vp6242_high": ("configs/tuning/vp6242_high.toml", {}),
}


def _timed(f, x, repeat):
    t = time.perf_counter()
    jax.block_until_ready(f(x))
    compile_s = time.perf_counter() - t
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(f(x))
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), compile_s, ts


def measure(name, modes, repeat, vp_horizon, skip=(), batch=0):
    path, ov = PROBLEMS[name]
    ov = dict(ov)
    if batch:
        ov["tuning.batch"] = batch
    if name.startswith("vp6242") and vp_horizon:
        ov["tuning.horizon"] = vp_horizon
    cfg = config.load(path, ov)
    s = loop.setup(cfg)
    tc, b, spec = s.cfg["tuning"], s.built, s.spec
    u0 = {k: jnp.asarray(v, b.dtype) for k, v in tuner.init_u(b.params.gains, spec, s.name).items()}
    flat0, unravel = jax.flatten_util.ravel_pytree(u0)
    p = int(flat0.size)
    gscn = tuner.surrogate(b.scenario, tc["grad_surrogate"], loop.surrogate_widths(tc)[0])
    one = jax.tree_util.tree_map(lambda x: x[0], s.train.params)
    auto = tuner.plan_gradient(gscn, one, tc["batch"], p, "auto", "auto", tc["grad_memory_mb"])
    fwd = jax.jit(lambda x: tuner.make_cost(b.scenario, s.train, spec, s.name)(unravel(x))[0])
    t_f, c_f, _ = _timed(fwd, flat0, repeat)
    rows = {"forward_rollout": {"s": t_f, "compile_s": c_f, "ratio": 1.0}}
    for mode in modes:
        if f"{name}:{mode}" in skip:
            continue
        m, lv = (mode, 1) if mode in ("forward", "reverse") else ("reverse", int(mode.split("_")[1]))
        cost = tuner.make_cost(gscn, s.train, spec, s.name, checkpoint=lv)
        g = jax.jit(tuner.value_and_grad(lambda x: cost(unravel(x)), m))
        t, c, _ = _timed(g, flat0, repeat)
        plan = tuner.plan_gradient(gscn, one, tc["batch"], p, m, lv, tc["grad_memory_mb"])
        rows[mode] = {"s": t, "compile_s": c, "ratio": t / t_f, "residual_mb_estimate": plan.residual_mb}
        print(f"  {name} p={p} {mode:12s} {t:.3f} s = {t / t_f:.2f} forward rollouts (compile {c:.0f} s)", flush=True)
    return {"config": path, "overrides": ov, "variables": p, "batch": tc["batch"], "steps": b.scenario.steps,
            "auto": auto._asdict(), "timings": rows}


def main(argv=None):
    import sys

    argv = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="out/gradient_cost.json")
    ap.add_argument("--problems", default=",".join(PROBLEMS))
    ap.add_argument("--modes", default="forward,reverse,checkpoint_2,checkpoint_3")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--vp-horizon", type=float, default=0.0, help="[s]; 0: the config's tuning.horizon")
    ap.add_argument("--skip", default="", help="PROBLEM:MODE,... left out")
    ap.add_argument("--batch", type=int, default=0, help="the training batch; 0: the config's tuning.batch")
    a = ap.parse_args(argv)
    modes = [m for m in a.modes.split(",") if m]
    res = {"command": "python benchmarks/gradient_cost.py " + " ".join(argv),
           "device": str(jax.devices()[0].device_kind), "host": platform.node(),
           "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip(),
           "problems": {}}
    for name in a.problems.split(","):
        res["problems"][name] = measure(name, modes, a.repeat, a.vp_horizon, set(a.skip.split(",")), a.batch)
        atomic_write_json(Path(a.out), res)
    print(f"-> {a.out}")


if __name__ == "__main__":
    main()
