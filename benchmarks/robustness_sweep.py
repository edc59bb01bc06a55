"""Variants one step off the shipped paper cases (README, Robustness), each run through the
command line in its own process (`python -m ncptc_jax.cli run`, so that what is checked is
what a user gets: metrics.json written, whatever happens), NCLPTC, closed-form plant, full
horizons:

  * initial errors at 95 % of the way to either bound (upper, lower) of either joint;
  * a bounded disturbance at the robust term's design bound (|d_j| <= K_r,j = 1.6 / 0.6 N m:
    d = 0.6 + 1.0 sin(6 t), 0.2 + 0.4 sin(9 t)) with the window never frozen;
  * control periods of 2 ms and 5 ms;
  * other arm parameters (m1 x 1.3, m2 x 0.7, f x 2) with the controllers' nominal model of
    the shipped arm (controller.theta_nominal fixed to it).

    python benchmarks/robustness_sweep.py [--out DIR] [--cases case1,case2] [--set sweep|remedies]

writes DIR/sweep.json (per variant: whether metrics.json was written, diverged,
violations, whether the error was back inside and stayed to the end, re-entry time, worst
parameter error) and prints a table; `--set remedies` runs the remedies table of the
README (the shipped disturbance and payload faults with the robust term, bias torques and
an open window) into DIR/remedies.json. The committed outputs are
benchmarks/results/robustness/{sweep,remedies}_case1_case2_cpu2_20261215.json.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ncptc_jax.app import build, config
from ncptc_jax.app.io import atomic_write_json
from ncptc_jax.app.io import to_toml

CASES = {"case1": "case1_regulation", "case2": "case2_tracking"}


def variants(case: str):
    """(name, overrides) of the sweep for one shipped case."""
    cfg = config.load(CASES[case])
    p = cfg["ppf"]
    e0 = [float(x) for x in cfg["initial"]["e0"]]
    out = []
    for j in range(cfg["n"]):
        for side in (+1, -1):
            e = list(e0)
            # e0 >= 0: bounds (-vartheta chi0, chi0); e0 < 0: (-chi0, vartheta chi0) (eq. 9)
            e[j] = side * 0.95 * float(p["chi0"][j])
            out.append((f"e0 joint {j + 1} at 95 % of its {'upper' if side > 0 else 'lower'} bound",
                        {"initial.e0": e}))
    out.append(("disturbance at the design bound |d| <= K_r, window never frozen",
                {"faults.d_bias": [0.6, 0.2], "faults.d_amp": [1.0, 0.4], "faults.d_freq": [6.0, 9.0],
                 "nclptc.K_r": [1.6, 0.6], "nclptc.delta_r": 0.05, "learning.freeze": "never"}))
    for dt in (0.002, 0.005):
        out.append((f"control period {dt * 1e3:g} ms", {"run.dt": dt}))
    theta_nom = build.one_sig_fig(build.make_arm(cfg)[1]).tolist()
    a = cfg["arm"]
    out.append(("other arm (m1 x 1.3, m2 x 0.7, friction x 2), shipped nominal model",
                {"arm.m1": 1.3 * a["m1"], "arm.m2": 0.7 * a["m2"], "arm.f1": 2 * a["f1"], "arm.f2": 2 * a["f2"],
                 "controller.theta_nominal": theta_nom}))
    return out


KR = {"nclptc.K_r": [1.6, 0.6], "nclptc.delta_r": 0.05}  # the robust term at the shipped faults' bound


def remedies(case: str):
    """(name, config, overrides) of the remedies table (README, Robustness): the shipped
    disturbance and payload faults and the exciting 2-link run with a disturbance, with and
    without the robust term, bias torques and an open window."""
    dist, pay = f"faults/{case}_disturbance", f"faults/{case}_payload"
    out = [("disturbance, as shipped", dist, {}),
           ("disturbance + K_r", dist, dict(KR)),
           ("disturbance + K_r + bias terms", dist, {**KR, "learning.bias_terms": True}),
           ("disturbance + K_r, window never frozen", dist, {**KR, "learning.freeze": "never"}),
           ("disturbance + K_r + bias, window never frozen", dist,
            {**KR, "learning.freeze": "never", "learning.bias_terms": True}),
           ("disturbance + K_r = 3.0 / 1.0", dist, {"nclptc.K_r": [3.0, 1.0], "nclptc.delta_r": 0.05}),
           ("payload, as shipped", pay, {}),
           ("payload, window never frozen", pay, {"learning.freeze": "never"}),
           ("payload + K_r, window never frozen", pay, {**KR, "learning.freeze": "never"})]
    if case == "case1":
        d = {"faults.d_bias": [0.5, 0.2]}
        ds = {"faults.d_amp": [1.0, 0.3], "faults.d_freq": [6.0, 9.0], "faults.d_bias": [0.5, 0.2]}
        out += [("exciting 2-link, constant d, no bias terms", "excitation/two_link", d),
                ("exciting 2-link, constant d, bias terms", "excitation/two_link", {**d, "learning.bias_terms": True}),
                ("exciting 2-link, shipped sinusoid + K_r", "excitation/two_link", {**ds, **KR}),
                ("exciting 2-link, shipped sinusoid + K_r + bias", "excitation/two_link",
                 {**ds, **KR, "learning.bias_terms": True})]
    return out


def run_variant(case, idx, name, over, work: Path, source=None):
    raw = config.apply_overrides(config.read_raw(config.resolve_path(source or CASES[case])), over)
    cfg_path = work / f"{case}_{idx}.toml"
    cfg_path.write_text(to_toml(raw))
    out = cfg_path.with_suffix("")
    t0 = time.perf_counter()
    rc = subprocess.run([sys.executable, "-m", "ncptc_jax.cli", "run", str(cfg_path), "--out", str(out), "--no-figures"],
                        capture_output=True, text=True).returncode
    wall = time.perf_counter() - t0
    mp = out / "metrics.json"
    row = {"case": case, "variant": name, "overrides": over, "exit_code": rc, "metrics_written": mp.exists(),
           "wall_s": wall}
    if mp.exists():
        m = json.loads(mp.read_text())
        left = m["ppb_violations"] > 0
        row.update(diverged=m["diverged"], violations=m["ppb_violations"], first_violation=m["ppb_first_violation"],
                   back_inside_to_end=(m["ppb_reentered"] is True) if left else True,
                   reentry_time=m["ppb_reentry_time"], min_margin=m["ppb_min_margin"],
                   worst_param_error=m["param_error_worst_final"], worst_param=m["param_worst_name"])
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="out/robustness_sweep")
    ap.add_argument("--cases", default="case1,case2")
    ap.add_argument("--set", default="sweep", choices=["sweep", "remedies"],
                    help="sweep: the variants above (sweep.json); remedies: the remedies table (remedies.json)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for case in args.cases.split(","):
            todo = ([(n, None, o) for n, o in variants(case)] if args.set == "sweep" else remedies(case))
            for idx, (name, source, over) in enumerate(todo):
                rows.append(run_variant(case, idx, name, over, Path(tmp), source))
                rows[-1]["config"] = source or CASES[case]
                r = rows[-1]
                print(f"{case} | {name} | metrics.json {r['metrics_written']} | violations {r.get('violations')} | "
                      f"back inside to the end {r.get('back_inside_to_end')} (from {r.get('reentry_time')}) | "
                      f"worst param {r.get('worst_param_error')}")
                atomic_write_json(out / f"{args.set}.json", {"rows": rows})
    ok = all(r["metrics_written"] and r.get("back_inside_to_end") and not r.get("diverged") for r in rows)
    print(f"all variants back inside to the end, none diverged: {ok}")
    return 0 if all(r["metrics_written"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
