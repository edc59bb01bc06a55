"""Command line: `ncptc run | compare | validate | realtime | tune | excite | init | sweep | certify | bench`.

Config errors print one line `config error: FIELD: message` and exit with code 2 before
anything is compiled (an unknown --controller / --controllers name included); config
warnings (values without effect) print `warning: FIELD: message` on stderr. Results are
written atomically; a diverged run still writes its metrics (`diverged`, `divergence_time`).
`run` and `compare` print one line saying where the controllers' nominal model comes from
(controller.theta_nominal, or the [arm]'s true parameters to one significant figure), also
recorded as `nominal_model_source` in metrics.json / comparison.json. Every command takes
`--compile-cache DIR` (default $NCPTC_COMPILE_CACHE): compiled executables are kept there and
reused by later runs (`use_compile_cache`).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _load(path):
    from ncptc_jax.app.config import load

    return load(path)


def _check_controllers(names):
    """The names, each checked against the config schema's controllers (ConfigError)."""
    from ncptc_jax.app.config import check_controller

    return [check_controller(x) for x in names]


def _warn(cfg, controllers=None):
    """Print the config's warnings to stderr; return them (for metrics.json)."""
    from ncptc_jax.app.config import config_warnings

    ws = config_warnings(cfg, controllers)
    for w in ws:
        print(f"warning: {w}", file=sys.stderr)
    return ws


def _fmt_list(xs):
    return [None if x is None else round(x, 5) for x in xs]


def cmd_validate(args):
    cfg = _load(args.config)
    _warn(cfg)
    print(f"{args.config}: ok (n = {cfg['n']}, controller = {cfg['controller']['name']}, "
          f"{int(round(cfg['run']['horizon'] / cfg['run']['dt']))} steps)")
    return 0


def _nominal_line(cfg):
    """Print where the controllers' nominal model comes from (one line on stdout); return
    the key that metrics.json records as `nominal_model_source`."""
    from ncptc_jax.app.build import nominal_model_source

    key, line = nominal_model_source(cfg)
    print(line)
    return key


def cmd_run(args):
    if args.controller is not None:
        _check_controllers([args.controller])
    if args.row is not None and args.from_sweep is None:
        from ncptc_jax.app.config import ConfigError

        raise ConfigError("--row", "needs --from-sweep DIR (the sweep whose rollout to rerun)")
    if args.config is not None:
        cfg = _load(args.config)
    elif args.from_sweep is not None:  # the sweep folder records its config
        from ncptc_jax.app.sweep import sweep_config

        cfg = sweep_config(args.from_sweep)
    else:
        from ncptc_jax.app.config import ConfigError

        raise ConfigError("CONFIG", "required (or --from-sweep DIR, whose sweep.json records the config)")
    _nominal_line(cfg)
    from ncptc_jax.app import api
    from ncptc_jax.app.figures import run_figures
    from ncptc_jax.app.io import atomic_write_json

    out = Path(args.out)
    name = args.controller or cfg["controller"]["name"]
    warnings = _warn(cfg, [name])
    if args.from_sweep is not None:  # rollout --row of a sweep, alone (its metrics are the row's)
        from ncptc_jax.app.sweep import replay

        args.row = 0 if args.row is None else args.row
        b, traj, wall = replay(cfg if args.config is not None else None, name, args.from_sweep, args.row)
    else:
        b, traj, wall = api.simulate(cfg, name)
    met = api.run_metrics(cfg, b, traj)
    if args.from_sweep is not None:
        met["from_sweep"] = {"dir": str(args.from_sweep), "row": args.row}
    met["controller"] = name
    met["wall_time_s"] = wall
    met["warnings"] = warnings
    arrs = api.trajectory_arrays(b, traj)
    api.save_trajectory(out / "trajectory.npz", arrs)
    if not args.no_figures:
        run_figures(arrs, out / "figures", b.param_names, title=name)
    atomic_write_json(out / "metrics.json", met)  # written last: its presence marks a complete run
    div = f" DIVERGED at t={met['divergence_time']}" if met["diverged"] else ""
    print(f"{name}:{div} violations={met['ppb_violations']} min_margin={met['ppb_min_margin']} "
          f"param_error_final={met['param_error_final']} settle={met['settle_time']} wall={wall:.1f}s -> {out}")
    return 0


def cmd_compare(args):
    names = None if args.controllers is None else _check_controllers([x.strip() for x in args.controllers.split(",")])
    cfg = _load(args.config)
    if args.tuned:
        from ncptc_jax.app.config import ConfigError
        from ncptc_jax.tune.fair import compare_tuned

        if args.budget is not None and args.budget < cfg["tuning"]["batch"]:
            raise ConfigError("--budget", f"must be at least tuning.batch = {cfg['tuning']['batch']} rollouts")
        _warn(cfg, names)
        def done(name, entry):
            p, t = entry["paper"], entry["tuned"]
            f = lambda x: "-" if x is None else f"{x:.3g}"
            print(f"  {name:20s} held-out cost {f(p['cost_mean'])} -> {f(t['cost_mean'])} "
                  f"(violating rollouts {p['rollouts_with_violations']} -> {t['rollouts_with_violations']}), "
                  f"{entry['wall_s']:.0f} s")

        doc = compare_tuned(cfg, Path(args.out), budget=args.budget, names=names, resume=args.resume, on_done=done)
        print(f"-> {args.out}/comparison_tuned.json ({len(doc['controllers'])} controllers, "
              f"{doc['budget']} training rollouts each)")
        return 0
    nominal = _nominal_line(cfg)
    from ncptc_jax.app import api
    from ncptc_jax.app.compare import markdown_table
    from ncptc_jax.app.figures import comparison_figures
    from ncptc_jax.app.io import atomic_write_json, atomic_write_text

    out = Path(args.out)
    names = names or cfg["controller"]["compare"]
    warnings = _warn(cfg, names)
    results, runs = {}, {}
    for name, b, traj, met in api.compare_runs(cfg, names):
        results[name] = met
        runs[name] = api.trajectory_arrays(b, traj)
        div = f" DIVERGED at t={met['divergence_time']}" if met["diverged"] else ""
        print(f"  {name:20s} violations={met['ppb_violations']:6d} rmse={_fmt_list(met['rmse'])} "
              f"param_err={met['param_error_final']}{div}")
    comparison_figures(runs, out / "figures")
    atomic_write_text(out / "comparison.md", markdown_table(results))
    atomic_write_json(out / "comparison.json", {"config": cfg["_path"], "warnings": warnings,
                                                "nominal_model_source": nominal, "controllers": results})
    print(f"-> {out}/comparison.json")
    return 0


def _host_settings(args):
    """realtime.HostSettings from the command line, validated with the loop's numbers
    (ConfigError naming the flag)."""
    import math

    from ncptc_jax import realtime
    from ncptc_jax.app.config import ConfigError

    if args.warm_us != "auto":
        try:
            args.warm_us = float(args.warm_us)
        except ValueError:
            pass  # refused below, named
    try:
        realtime.check_pacing(args.spin_us, args.warm_us)
    except ValueError as exc:
        field = str(exc).split(" = ", 1)[0]
        raise ConfigError("--" + field.replace("_", "-"), str(exc)[len(field) + 3:]) from None
    if not (math.isfinite(args.seconds) and args.seconds > 0):
        raise ConfigError("--seconds", f"{args.seconds!r}: must be a finite number > 0")
    dma = None if args.cpu_dma_latency_us < 0 else args.cpu_dma_latency_us
    hs = realtime.HostSettings(cpu_dma_latency_us=dma, cpu=args.cpu, priority=args.rt_priority, mlock=args.mlock)
    flags = {"cpu_dma_latency_us": "--cpu-dma-latency-us", "cpu": "--cpu", "priority": "--rt-priority",
             "mlock": "--mlock"}
    try:
        return hs.validate()
    except ValueError as exc:
        field = str(exc).split(" = ", 1)[0]  # "<field> = <value>: must be ..."
        raise ConfigError(flags.get(field, field), str(exc)[len(field) + 3:]) from None


def cmd_realtime(args):
    """A wall-clock loop at the config's control period with MuJoCo's C engine as the robot
    (realtime.run_loop): latency.json, metrics.json, trajectory.npz, figures/latency.png."""
    import dataclasses
    import os
    import platform

    if args.controller is not None:
        _check_controllers([args.controller])
    hs = _host_settings(args)  # checked before anything is built
    cfg = _load(args.config)
    if "XLA_FLAGS" not in os.environ:  # read when the CPU client starts (no computation has run yet)
        from ncptc_jax.realtime.host import single_thread_cpu_flags

        os.environ["XLA_FLAGS"] = single_thread_cpu_flags()
    import jax
    import numpy as np

    jax.config.update("jax_cpu_enable_async_dispatch", False)  # run each step on the calling thread
    from ncptc_jax import realtime
    from ncptc_jax.app.figures import latency_figure
    from ncptc_jax.app.io import atomic_savez, atomic_write_json

    out = Path(args.out)
    name = args.controller or cfg["controller"]["name"]
    warnings = _warn(cfg, [name])
    rt = realtime.RealTimeController(cfg, name).configure()
    probe = realtime.host_probe()  # the host's own latency, beside the loop's
    with realtime.host_settings(hs) as applied:
        rec = realtime.run_loop(rt, args.seconds, paced=not args.unpaced, spin_us=args.spin_us, warm_us=args.warm_us)
    for k, v in applied.items():
        if v != "applied":
            print(f"warning: host setting {k}: {v}", file=sys.stderr)
    st = rt.stats()
    dev = jax.devices()[0]
    lat = {**st, "controller": name, "config": cfg["_path"], "paced": not args.unpaced, "compile_s": rt.compile_s,
           "device": f"{dev.platform}: {dev.device_kind}", "host": platform.processor() or platform.machine(),
           "cpus": os.cpu_count(), "xla_flags": os.environ.get("XLA_FLAGS", ""), "spin_us": args.spin_us, "warm_us": args.warm_us,
           "host_settings": {**dataclasses.asdict(hs), "applied": applied},
           "late_start_p99_us": float(np.percentile(rec["late_us"], 99)) if not args.unpaced else None,
           **(realtime.response_stats(rec["late_us"], rec["latency_us"], rt.dt) if not args.unpaced else {}),
           "host_probe": probe}
    met, _ = realtime.loop_metrics(rt, rec)
    met.update(controller=name, warnings=warnings, plant="mujoco C mj_step (realtime loop)")
    atomic_savez(out / "trajectory.npz", **{k: v for k, v in rec.items()})  # rec's latency_us: every period's
    latency_figure(rec["latency_us"], rt.dt * 1e6, out / "figures" / "latency.png",
                   title=f"{name}, {cfg['_path']}, {'paced' if not args.unpaced else 'unpaced'}")
    atomic_write_json(out / "latency.json", lat)
    atomic_write_json(out / "metrics.json", met)  # written last
    print(f"{name}: {st['steps']} steps, misses {st['misses']}, p50 {st['p50_us']:.0f} us, p99 {st['p99_us']:.0f} us, "
          f"p99.9 {st['p999_us']:.0f} us, max {st['max_us']:.0f} us; violations {met['ppb_violations']} -> {out}")
    print(f"host probe: trivial compiled call p50 {probe['call_p50_us']:.1f} us, p99 {probe['call_p99_us']:.1f} us; "
          f"fixed Python work p50 {probe['python_p50_us']:.1f} us, p99 {probe['python_p99_us']:.1f} us")
    return 0


def _tqdm_progress():
    """A progress callback for the tuner: one tqdm bar per method, in FRE."""
    from tqdm import tqdm

    bars = {}

    def cb(method, spent, budget, best):
        if method not in bars:
            for b in bars.values():
                b.close()
            bars[method] = tqdm(total=round(budget), desc=method, unit="FRE")
        bar = bars[method]
        bar.n = min(round(spent), bar.total)
        bar.set_postfix(best=f"{best:.4g}" if best is not None else "-")
        bar.refresh()

    cb.close = lambda: [b.close() for b in bars.values()]
    return cb


def cmd_tune(args):
    if args.controller is not None:
        _check_controllers([args.controller])
    cfg = _load(args.config)
    if args.controller:
        cfg["controller"]["name"] = args.controller
    if args.budget is not None:
        if not (args.budget >= cfg["tuning"]["batch"]):
            from ncptc_jax.app.config import ConfigError

            raise ConfigError("--budget", f"{args.budget!r}: must be at least tuning.batch = {cfg['tuning']['batch']} "
                              "(forward-rollout equivalents)")
        cfg["tuning"]["budget"] = float(args.budget)
    _warn(cfg, [cfg["controller"]["name"]])
    from ncptc_jax.app.io import JsonCheckpoint
    from ncptc_jax.tune.loop import run_tuning, write_tuning

    out = Path(args.out)
    ckpt = JsonCheckpoint(out / "checkpoint.json")
    if not args.resume:
        ckpt.clear()
    cb = _tqdm_progress()
    try:
        res = run_tuning(cfg, checkpoint=ckpt, resume=args.resume, progress=cb)
    finally:
        cb.close()
    write_tuning(out, res, title=f"{res['controller']}, {cfg['_path']}")
    _print_tuning(res, out)
    return 0


def _print_tuning(res, out):
    """cmd_tune's summary of a tune's result on stdout; a cost that is None (a candidate
    that diverged on that batch) is printed as '-'."""
    def g(x):
        return "-" if x is None else f"{x:.4g}"

    h0 = res["initial"]["heldout"]["cost"]
    for m, r in res["methods"].items():
        print(f"  {m:9s} held-out {g(h0)} -> {g(r['heldout']['cost'])} (train {g(r['train_cost'])}; "
              f"{r['spent']:.0f} FRE, {r['wall_s']:.0f} s; violations {r['heldout']['ppb_violations']})")
    print(f"tuned.toml: {res['selected_method']} (held-out {g(res['selected']['heldout']['cost'])}) "
          f"-> {out}/tuning.json")


def _positive_int(flag, value):
    from ncptc_jax.app.config import ConfigError

    if value is not None and not value >= 1:
        raise ConfigError(flag, f"{value!r}: must be an integer >= 1")
    return value


def cmd_sweep(args):
    """A Monte Carlo study of the config's [sweep] distributions (app/sweep.py; docs/sweeps.md)."""
    import os

    from ncptc_jax.app.config import ConfigError

    names = None if args.controllers is None else _check_controllers([x.strip() for x in args.controllers.split(",")])
    for flag in ("n", "chunk", "host_devices"):
        _positive_int("--" + flag.replace("_", "-"), getattr(args, flag))
    if args.seed is not None and not 0 <= args.seed < 2**31:
        raise ConfigError("--seed", f"{args.seed!r}: must be in [0, 2^31)")
    manual = [args.coordinator is not None, args.num_processes is not None, args.process_id is not None]
    if any(manual) and not all(manual):
        raise ConfigError("--coordinator", "--coordinator HOST:PORT, --num-processes P and --process-id I go together")
    if all(manual):
        if args.distributed == "auto":
            raise ConfigError("--distributed", "'auto' and --coordinator exclude each other")
        if ":" not in args.coordinator:
            raise ConfigError("--coordinator", f"{args.coordinator!r}: expected HOST:PORT")
        if not (args.num_processes >= 1 and 0 <= args.process_id < args.num_processes):
            raise ConfigError("--process-id", f"{args.process_id}: must be in [0, --num-processes = {args.num_processes})")
    cfg = _load(args.config)
    _warn(cfg, names or cfg["sweep"]["controllers"] or [cfg["controller"]["name"]])
    if args.host_devices and "XLA_FLAGS" not in os.environ:  # read when the CPU client starts
        os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={args.host_devices}"
    from ncptc_jax.app.sweep import init_distributed, run_sweep

    init_distributed(args.coordinator, args.num_processes, args.process_id, auto=args.distributed == "auto")
    doc = run_sweep(cfg, Path(args.out), n=args.n, chunk=args.chunk, seed=args.seed, controllers=names,
                    resume=args.resume, progress=not args.no_progress, figures=False if args.no_figures else None)
    for name, s in (doc.get("controllers_summary") or {}).items():
        print(f"  {name:20s} {s['rollouts']} rollouts: violating {s['violating']}, diverged {s['diverged']}, "
              f"P(violation) <= {s['violation_probability_upper_95']:.3g} (95 % one-sided Clopper-Pearson)")
    if doc:
        print(f"-> {args.out}/summary.json ({doc['rows']} rows in {args.out}/rollouts*.parquet, {doc['wall_s']:.0f} s)")
    return 0


def cmd_certify(args):
    """N fresh rollouts of the config's [sweep] distributions and a certificate.json stating
    the bound they give (tune/certify.py; docs/certify.md)."""
    import os

    from ncptc_jax.app.config import ConfigError

    if args.controller is not None:
        _check_controllers([args.controller])
    for flag in ("n", "chunk", "host_devices"):
        _positive_int("--" + flag.replace("_", "-"), getattr(args, flag))
    if args.seed is not None and not 0 <= args.seed < 2**31:
        raise ConfigError("--seed", f"{args.seed!r}: must be in [0, 2^31)")
    if not 0 <= args.recheck <= 1_000_000:
        raise ConfigError("--recheck", f"{args.recheck!r}: must be an integer in [0, 1e6]")
    cfg = _load(args.config)
    ref = _load(args.reference) if args.reference else None
    from ncptc_jax.tune.certify import check_seed

    check_seed(cfg, cfg["sweep"]["seed"] if args.seed is None else args.seed)  # before anything compiles
    _warn(cfg, [args.controller or cfg["controller"]["name"]])
    if args.host_devices and "XLA_FLAGS" not in os.environ:  # read when the CPU client starts
        os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={args.host_devices}"
    from ncptc_jax.tune.certify import certify

    cert = certify(cfg, Path(args.out), n=args.n, seed=args.seed, chunk=args.chunk, controller=args.controller,
                   resume=args.resume, reference=ref, recheck=args.recheck, progress=not args.no_progress)
    if cert:
        print(cert["statement"])
        if cert.get("tracking_ratio") is not None:
            print(f"tracking_ratio {cert['tracking_ratio']:.3f} (nominal held-out tracking cost over "
                  f"{cert['tracking']['reference']}'s)")
        pr = cert.get("precision")
        if pr and pr["rows"]:
            print(f"float64 re-run of the {pr['rows']} rows closest to a bound: {pr['changed']} change status")
        print(f"-> {args.out}/certificate.json")
    return 0


def cmd_excite(args):
    from ncptc_jax.tune.excite import main as excite_main

    return excite_main(args)


def cmd_init(args):
    from ncptc_jax.tune.init import main as init_main

    return init_main(args)


def cmd_bench(args):
    from ncptc_jax.bench.bench import main as bench_main

    # --parts is checked first (ConfigError, exit 2): `numpy` names the checkout script
    # benchmarks/numpy_baseline.py, which the installed package does not carry
    return bench_main(args)


def use_compile_cache(path):
    """Keep XLA's compiled executables in the folder `path` (JAX's persistent compilation
    cache), so a later run of the same config, in this process or another, loads them
    instead of compiling again (loading is much faster than compiling). Takes effect also
    after earlier compilations in this process. None: leave JAX's setting as it is
    (JAX_COMPILATION_CACHE_DIR)."""
    if not path:
        return
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    Path(path).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    compilation_cache.reset_cache()  # re-read the setting at the next compilation


def main(argv=None):
    import os

    ap = argparse.ArgumentParser(prog="ncptc", description="Predefined-time composite adaptive control (NCLPTC) in JAX")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--compile-cache", metavar="DIR", default=os.environ.get("NCPTC_COMPILE_CACHE") or None,
                        help="keep compiled executables in DIR and reuse them in later runs "
                             "(default: $NCPTC_COMPILE_CACHE; unset: off)")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("run", parents=[common], help="run one controller on a case")
    p.add_argument("config", nargs="?", default=None, help="a config (optional with --from-sweep: the sweep's own)")
    p.add_argument("--out", default="out/run")
    p.add_argument("--controller", default=None)
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--from-sweep", metavar="DIR", default=None,
                   help="rerun rollout --row of the sweep in DIR alone (same inputs; its metrics are the row's)")
    p.add_argument("--row", type=int, default=None, help="--from-sweep: the rollout's index (default 0)")
    p.set_defaults(fn=cmd_run)
    p = sub.add_parser("compare", parents=[common], help="run every controller on a case")
    p.add_argument("config")
    p.add_argument("--out", default="out/compare")
    p.add_argument("--controllers", default=None, help="comma-separated subset")
    p.add_argument("--tuned", action="store_true",
                   help="tune every controller first (CMA-ES, same budget and training batch), then compare "
                        "paper and tuned gains on the same held-out batch")
    p.add_argument("--budget", type=float, default=None, help="--tuned: training rollouts per controller")
    p.add_argument("--resume", action="store_true", help="--tuned: keep the controllers already done")
    p.set_defaults(fn=cmd_compare)
    p = sub.add_parser("validate", parents=[common], help="check a config without running it")
    p.add_argument("config")
    p.set_defaults(fn=cmd_validate)
    p = sub.add_parser("realtime", parents=[common], help="run a controller in a wall-clock loop against MuJoCo's C engine")
    p.add_argument("config")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--out", default="out/realtime")
    p.add_argument("--controller", default=None)
    p.add_argument("--unpaced", action="store_true", help="as fast as possible (no wall-clock pacing)")
    p.add_argument("--spin-us", type=float, default=200.0,
                   help="busy-wait this long before each period instead of sleeping (>= the period: never sleep)")
    p.add_argument("--warm-us", default="0",
                   help="run the step once on a scratch state this long before each period, keeping it in the "
                        "CPU's caches: a number [us] is a fixed lead, 'auto' follows the prewarm's own time so "
                        "that it ends a fixed margin (realtime.loop.AUTO_MARGIN_S) before the period; 0 (default): "
                        "off; at most --spin-us "
                        "(realtime.RealTimeController.prewarm, realtime.run_loop)")
    p.add_argument("--cpu-dma-latency-us", type=int, default=0,
                   help="PM QoS request held for the loop (/dev/cpu_dma_latency): CPUs skip idle states slower to "
                        "wake than this [us]; -1: none (default 0; realtime.HostSettings)")
    p.add_argument("--cpu", type=int, default=None, help="pin the loop's thread to this CPU")
    p.add_argument("--rt-priority", type=int, default=None,
                   help="run the loop's thread SCHED_FIFO at this priority, 1..99 (root or CAP_SYS_NICE)")
    p.add_argument("--mlock", action="store_true", help="lock the process's memory (mlockall)")
    p.set_defaults(fn=cmd_realtime)
    p = sub.add_parser("tune", parents=[common], help="tune gains by gradients through batched rollouts")
    p.add_argument("config")
    p.add_argument("--out", default="out/tune")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.json")
    p.add_argument("--budget", type=float, default=None,
                   help="forward-rollout equivalents per method (default tuning.budget)")
    p.add_argument("--controller", default=None,
                   help="tune this controller instead of controller.name (nclptc or any baseline)")
    p.set_defaults(fn=cmd_tune)
    p = sub.add_parser("excite", parents=[common], help="optimise a Fourier reference for interval excitation; write a config using it")
    p.add_argument("config")
    p.add_argument("--out", default="out/excite")
    p.add_argument("--iters", type=int, default=None, help="optimiser iterations (default excite.iters)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--sigma", type=float, default=None,
                   help="learning.sigma of the written config (default: 0.5 x the excitation level reached)")
    p.set_defaults(fn=cmd_excite)
    p = sub.add_parser("init", parents=[common], help="write a complete, commented config for an arm from its MJCF or "
                                                      "URDF file (docs/own-arm.md)")
    p.add_argument("model", help="an MJCF or URDF file, or a shipped model name")
    p.add_argument("--out", required=True, help="the config to write (.toml)")
    p.add_argument("--controller", default="nclptc", help="controller.name (default nclptc)")
    p.add_argument("--task", default="tracking", help="tracking (default), regulation or excitation")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.set_defaults(fn=cmd_init)
    p = sub.add_parser("sweep", parents=[common], help="a Monte Carlo study of the config's [sweep] distributions "
                                                       "(docs/sweeps.md)")
    p.add_argument("config")
    p.add_argument("--n", type=int, default=None, help="rollouts per controller (default sweep.n)")
    p.add_argument("--out", default="out/sweep")
    p.add_argument("--chunk", type=int, default=None, help="rollouts per compiled call over all devices (default sweep.chunk)")
    p.add_argument("--seed", type=int, default=None, help="the study's seed (default sweep.seed)")
    p.add_argument("--controllers", default=None, help="comma-separated (default sweep.controllers, else controller.name)")
    p.add_argument("--resume", action="store_true", help="continue the sweep in --out, keeping its finished chunks")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--host-devices", type=int, default=None,
                   help="CPU: split the host into this many JAX devices (XLA_FLAGS, when not set already)")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="several processes: the coordinator's address (process 0 serves it; no authentication: "
                        "a trusted network only)")
    p.add_argument("--num-processes", type=int, default=None)
    p.add_argument("--process-id", type=int, default=None)
    p.add_argument("--distributed", default="off", choices=["off", "auto"],
                   help="auto: jax.distributed.initialize() with what it detects (SLURM, Open MPI, ...)")
    p.set_defaults(fn=cmd_sweep)
    p = sub.add_parser("certify", parents=[common], help="a confidence bound on P(violation) over the config's [sweep] "
                                                         "distributions from N fresh rollouts (docs/certify.md)")
    p.add_argument("config")
    p.add_argument("--n", type=int, default=None, help="rollouts (default sweep.n)")
    p.add_argument("--out", default="out/certify")
    p.add_argument("--seed", type=int, default=None,
                   help="the rollouts' seed (default sweep.seed); refused where it is the seed a tune over the same "
                        "distributions drew its rows from (tuning.seed with tuning.distribution = 'sweep')")
    p.add_argument("--chunk", type=int, default=None, help="rollouts per compiled call (default sweep.chunk)")
    p.add_argument("--controller", default=None, help="default controller.name")
    p.add_argument("--reference", default=None, metavar="CONFIG",
                   help="a config whose gains and [tuning] table give the certificate's tracking_ratio (e.g. the "
                        "tracking-only tune's)")
    p.add_argument("--recheck", type=int, default=256,
                   help="re-run this many rows, those of smallest |margin|, in float64 (0: none)")
    p.add_argument("--resume", action="store_true", help="continue the certificate in --out")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--host-devices", type=int, default=None,
                   help="CPU: split the host into this many JAX devices (XLA_FLAGS, when not set already)")
    p.set_defaults(fn=cmd_certify)
    p = sub.add_parser("bench", parents=[common], help="throughput benchmarks")
    p.add_argument("--out", default="out/bench")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--parts", default=None,
                   help="comma list of closed,mjx2,mjx6,nlink,ablation,latency (default all but ablation and nlink); "
                        "the NumPy baseline runs from a checkout: python benchmarks/numpy_baseline.py")
    p.add_argument("--eigh", default=None, choices=["lapack", "jacobi"], help="override learning.eigh of the configs")
    p.add_argument("--refresh", default=None, choices=["step", "block"], help="override learning.refresh of the configs")
    p.set_defaults(fn=cmd_bench)
    args = ap.parse_args(argv)
    from ncptc_jax.app.config import ConfigError

    use_compile_cache(args.compile_cache)

    try:
        return args.fn(args)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
