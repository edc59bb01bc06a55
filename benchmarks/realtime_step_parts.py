"""Issue 16: where a real-time control step's time goes, in one process. For one config,
in interleaved rounds (so that the host's drift falls on every variant alike), the
latency of
  * `RealTimeController.update` (what `ncptc realtime` times: the call, the numpy input
    and output, the guard's bookkeeping in Python), and the same without its measurement
    check (a copy of the controller with its own state whose input is written unchecked,
    as before the check existed), with the input's loading alone, checked and unchecked:
    the check's cost as the ratio of the p50s, per round, median over the rounds,
  * the compiled step called directly with the numpy input and its output read back,
  * the same with a device-resident input and no read-back,
  * a trivial compiled call of the same form (`realtime.host_probe`'s),
  * a compiled chain of 100 (7n x 7n) @ (7n,) dots, each followed by a fusion (200 XLA:CPU
    operations: what that many operations cost on their own),
each back to back for `--calls` calls per round (no physics, no pacing), median over the
rounds of each round's p50 and p99 [us], Python's garbage collector paused as in
`run_loop`; for a learning controller's config also the median of its block-end steps
(the excitation window's branch, one call in block_steps). With --set, the config with those overrides is timed beside the config itself,
in the same rounds; with --controllers, the compiled steps of other controllers on the
same config too.

usage: XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \
       python benchmarks/realtime_step_parts.py configs/case1_regulation.toml \
       [--set learning.refresh=block learning.monitor=false] [--rounds 6] [--out FILE.json]
"""
import argparse
import copy
import gc
import time
import types

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.app import config
from ncptc_jax.app.io import atomic_write_json
from ncptc_jax.realtime import LatencyStats, RealTimeController


def _value(v):
    return {"true": True, "false": False}.get(v, v)


def _step_fns(rt, label):
    """The three timed forms of one controller's step (see the module docstring)."""
    q0, qd0 = np.asarray(rt.built.params.q0), np.asarray(rt.built.params.qd0)
    rt.activate(q0, qd0)
    inp_dev = jnp.asarray(rt._inp)

    def update(k):
        rt.update(k * rt.dt, q0, qd0)

    def step_numpy(k):
        rt._state, out = rt._step(rt._state, rt._inp)
        np.asarray(out)

    def step_device(k):
        rt._state, out = rt._step(rt._state, inp_dev)
        out.block_until_ready()

    return {f"{label}: update": update, f"{label}: compiled step, numpy in and out": step_numpy,
            f"{label}: compiled step, device input, no read-back": step_device}


def _unchecked_load(self, t, q, qd):
    """RealTimeController._load_input without the measurement check: t, q, qd written into
    the input vector as they come (a scalar q broadcast to every joint)."""
    self._inp[0] = t
    self._in_q[:] = q
    self._in_qd[:] = qd


def _check_fns(rt, label):
    """update with and without the measurement check, and the input's loading alone."""
    q0, qd0 = np.asarray(rt.built.params.q0), np.asarray(rt.built.params.qd0)
    raw = copy.copy(rt)  # the compiled step shared, its own state, input vector and account
    raw.latency = LatencyStats(rt.latency.deadline_s, rt.latency.window)
    raw._warm_lat = LatencyStats(rt.latency.deadline_s, rt.latency.window)
    raw.activate(q0, qd0)
    raw._load_input = types.MethodType(_unchecked_load, raw)
    checked_load, raw_load = rt._load_input, raw._load_input

    def update_raw(k):
        raw.update(k * raw.dt, q0, qd0)

    def load_checked(k):
        checked_load(k * rt.dt, q0, qd0)

    def load_raw(k):
        raw_load(k * rt.dt, q0, qd0)

    return {f"{label}: update, no measurement check": update_raw,
            f"{label}: input loading, checked": load_checked, f"{label}: input loading, unchecked": load_raw}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("config")
    ap.add_argument("--set", nargs="*", default=[], help="config overrides section.key=value")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--calls", type=int, default=1500)
    ap.add_argument("--controllers", default="",
                    help="comma list: also time these controllers' compiled steps (device input) in the same rounds")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    over = {k: _value(v) for k, v in (s.split("=", 1) for s in a.set)}
    fns = {}
    cfg = config.load(a.config)
    rts = {"config": RealTimeController(cfg).configure()}
    if over:
        rts["with --set"] = RealTimeController(config.load(a.config, overrides=over)).configure()
    for label, rt in rts.items():
        fns.update(_step_fns(rt, label))
        fns.update(_check_fns(rt, label))
    for name in filter(None, a.controllers.split(",")):
        rts[name] = RealTimeController(cfg, name).configure()
        fns[f"{name}: compiled step, device input, no read-back"] = _step_fns(rts[name], name)[
            f"{name}: compiled step, device input, no read-back"]
    triv = jax.jit(lambda s, x: (s + x[0], x * 2.0), donate_argnums=(0,)).lower(
        jnp.zeros(64, jnp.float32), jnp.zeros(8, jnp.float32)).compile()
    ts = [jnp.zeros(64, jnp.float32)]
    tx = np.zeros(8, np.float32)

    def trivial(k):
        ts[0], o = triv(ts[0], tx)
        np.asarray(o)

    def chain(x, A):  # 100 small dots, each with its own fusion: 200 XLA:CPU operations
        for i in range(100):
            x = jnp.tanh(A @ x) + i
        return x

    n = rts["config"].n
    chain_c = jax.jit(chain).lower(jnp.zeros(7 * n), jnp.zeros((7 * n, 7 * n))).compile()
    cx, cA = jnp.zeros(7 * n), 0.1 * jnp.eye(7 * n)

    def chain200(k):
        chain_c(cx, cA).block_until_ready()

    fns.update({"trivial compiled call": trivial, "compiled chain of 200 small operations": chain200})
    # the excitation block's last step (its lax.cond branch: ring sums, the lambda_min
    # monitor): every block_steps-th call of each of a config's four step forms, since
    # they advance their state by a multiple of block_steps per round (activate resets it)
    bsteps = {}
    for label, rt in rts.items():
        bs = getattr(rt.ctrl, "block_steps", None)
        if bs and a.calls % bs == 0 and label in ("config", "with --set"):
            for name in fns:
                if name.startswith(f"{label}: ") and "input loading" not in name:
                    bsteps[name] = bs
    per_round = {k: [] for k in fns}
    block_end = {k: [] for k in bsteps}
    pc = time.perf_counter
    gc.collect()
    gc.freeze()
    gc.disable()  # as run_loop does
    for _ in range(a.rounds):
        for name, fn in fns.items():
            lat = np.empty(a.calls)
            for k in range(a.calls):
                t0 = pc()
                fn(k)
                lat[k] = pc() - t0
            per_round[name].append(np.percentile(lat[a.calls // 10:] * 1e6, [50, 99]).tolist())
            if name in bsteps:
                bs = bsteps[name]
                block_end[name].append(float(np.median(lat[bs - 1::bs] * 1e6)))
    rows = {}
    for name, v in per_round.items():
        arr = np.asarray(v)
        rows[name] = {"p50_us_median": float(np.median(arr[:, 0])), "p99_us_median": float(np.median(arr[:, 1])),
                      "p50_us_rounds": arr[:, 0].round(1).tolist(), "p99_us_rounds": arr[:, 1].round(1).tolist()}
        if name in block_end:
            rows[name]["block_end_p50_us_median"] = float(np.median(block_end[name]))
        print(f"{name:60s} p50 {rows[name]['p50_us_median']:7.1f} us  p99 {rows[name]['p99_us_median']:7.1f} us"
              f"   (p50 per round {' '.join('%.0f' % x for x in arr[:, 0])})"
              + (f"  block end p50 {rows[name]['block_end_p50_us_median']:.0f} us" if name in block_end else ""))
    check = {}  # the measurement check's cost: per round checked / unchecked p50, median over rounds
    for label in [lb for lb in rts if f"{lb}: update, no measurement check" in per_round]:
        c = {}
        for what, (on, off) in (("update", (f"{label}: update", f"{label}: update, no measurement check")),
                                ("input_loading", (f"{label}: input loading, checked",
                                                   f"{label}: input loading, unchecked"))):
            a_on, a_off = np.asarray(per_round[on]), np.asarray(per_round[off])
            c[what] = {"p50_us_median_checked": float(np.median(a_on[:, 0])),
                       "p50_us_median_unchecked": float(np.median(a_off[:, 0])),
                       "p50_ratio_median": float(np.median(a_on[:, 0] / a_off[:, 0])),
                       "p99_ratio_median": float(np.median(a_on[:, 1] / a_off[:, 1])),
                       "p50_ratio_rounds": (a_on[:, 0] / a_off[:, 0]).round(3).tolist()}
        c["check_us"] = c["input_loading"]["p50_us_median_checked"] - c["input_loading"]["p50_us_median_unchecked"]
        check[label] = c
        u, ld = c["update"], c["input_loading"]
        print(f"{label}: measurement check: update p50 {u['p50_us_median_checked']:.1f} us checked vs "
              f"{u['p50_us_median_unchecked']:.1f} us unchecked, ratio {u['p50_ratio_median']:.3f} (p99 ratio "
              f"{u['p99_ratio_median']:.3f}); input loading alone {ld['p50_us_median_checked']:.2f} vs "
              f"{ld['p50_us_median_unchecked']:.2f} us (the check: {c['check_us']:.2f} us a call)")
    ops = {}
    for label, rt in rts.items():
        txt = rt._step.as_text()
        entry = txt[txt.index("ENTRY"):]
        ops[label] = {"entry_fusions": entry.count(" fusion("), "entry_dots": entry.count(" dot("),
                      "state_size": int(sum(c.size for c in rt._state)), "state_vectors": len(rt._state)}
        print(f"{label}: compiled step, {ops[label]['entry_fusions']} fusions and {ops[label]['entry_dots']} dots "
              "at top level")
    res = {"config": a.config, "overrides": over, "rounds": a.rounds, "calls": a.calls, "ops": ops,
           "device": jax.devices()[0].device_kind, "rows": rows, "measurement_check": check}
    if a.out:
        atomic_write_json(a.out, res)


if __name__ == "__main__":
    main()
