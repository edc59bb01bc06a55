"""Throughput of `ncptc sweep` on the CPU: rollouts/s against the chunk size, against one and
two processes, and the sweep's env-steps/s against the bare batched rollout's at the same
batch, measured in one run (the sweep's chunking, sampling and writing are what the ratio
charges).

    python benchmarks/sweep_throughput.py --out benchmarks/results/sweep/sweep_throughput_cpu2_YYYYMMDD.json
        [--config configs/case1_regulation.toml] [--horizon 1.0] [--n 512] [--chunks 32,64,128,256]

Every measurement runs in its own process (the host device count is fixed when JAX starts):
  chunk_scan   one process, 2 host devices, the sweep at each chunk size;
  processes    1 process x 1 device, 1 process x 2 host devices, 2 processes x 1 device
               (jax.distributed on 127.0.0.1, gloo), chunk 128;
  ratio        one process, 2 host devices: the bare batched rollout
               (make_rollout(batched=True) on shard_batch'ed params, batch = the chunk) and
               the sweep at that chunk, alternated `--rounds` times; ratio = the sweep's
               env-steps/s / the bare rollout's (medians).
Compilation is excluded everywhere: each process runs its sweep once at n = chunk first
(the same compiled chunk function serves the timed run) and calls the bare rollout once.
The sweep's time is run_sweep's wall time (sampling, the sharded chunks, the part files,
the table, the summary; no figures).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _cfg(config, horizon):
    from ncptc_jax.app.config import load

    return load(config, {"run.horizon": horizon})


def _timed_sweep(cfg, n, chunk, tmp, warm=True):
    from ncptc_jax.app.sweep import run_sweep

    if warm:
        run_sweep(cfg, Path(tmp) / "warm", n=chunk, chunk=chunk, progress=False, figures=False)
    t0 = time.perf_counter()
    doc = run_sweep(cfg, Path(tmp) / "timed", n=n, chunk=chunk, progress=False, figures=False)
    return time.perf_counter() - t0, doc


def worker(args) -> dict:
    """One measurement in this process (its device count set by the parent)."""
    import jax

    from ncptc_jax.app.sweep import init_distributed

    if args.coordinator:
        init_distributed(args.coordinator, args.num_processes, args.process_id)
    cfg = _cfg(args.config, args.horizon)
    steps = int(round(args.horizon / cfg["run"]["dt"]))
    out = {"devices": jax.device_count(), "local_devices": jax.local_device_count(), "processes": jax.process_count()}
    with tempfile.TemporaryDirectory() as tmp:
        if args.mode == "sweep":
            wall, doc = _timed_sweep(cfg, args.n, args.chunk, tmp)
            out.update(chunk=doc.get("chunk", args.chunk), n=args.n, wall_s=wall, rollouts_per_s=args.n / wall,
                       env_steps_per_s=args.n * steps / wall)
        else:  # ratio: the bare batched rollout and the sweep at the same batch, alternated
            from ncptc_jax.app.sweep import make_plan
            from ncptc_jax.sim import rollout

            plan = make_plan(cfg, cfg["controller"]["name"])
            B = args.chunk
            p = rollout.shard_batch(rollout.batch_params(plan.base.params, B))
            f = rollout.make_rollout(plan.scenario, batched=True)
            jax.block_until_ready(f(p))  # compile
            calls = max(1, args.n // B)
            bare, sweep = [], []
            _timed_sweep(cfg, B, B, tmp)  # compile the sweep's chunk function
            for r in range(args.rounds):
                t0 = time.perf_counter()
                for _ in range(calls):
                    jax.block_until_ready(f(p))
                bare.append(calls * B * steps / (time.perf_counter() - t0))
                wall, _ = _timed_sweep(cfg, calls * B, B, Path(tmp) / f"r{r}", warm=False)
                sweep.append(calls * B * steps / wall)
            import numpy as np

            out.update(batch=B, rollouts_per_round=calls * B, rounds=args.rounds, bare_env_steps_per_s=bare,
                       sweep_env_steps_per_s=sweep, bare_median=float(np.median(bare)),
                       sweep_median=float(np.median(sweep)), ratio=float(np.median(sweep) / np.median(bare)))
    return out


def _run(mode, devices, config, horizon, n, chunk, rounds=1, processes=1):
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}", "JAX_PLATFORMS": "cpu"}
    base = [sys.executable, __file__, "--worker", "--mode", mode, "--config", str(config), "--horizon", str(horizon),
            "--n", str(n), "--chunk", str(chunk), "--rounds", str(rounds)]
    if processes == 1:
        r = subprocess.run(base, env=env, capture_output=True, text=True)
        if r.returncode:
            raise RuntimeError(r.stdout[-2000:] + r.stderr[-4000:])
        return json.loads(r.stdout.strip().splitlines()[-1])
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = [subprocess.Popen(base + ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(processes),
                                      "--process-id", str(i)], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(processes)]
    outs = [p.communicate() for p in procs]
    if any(p.returncode for p in procs):
        raise RuntimeError("\n".join(o[0][-2000:] + o[1][-4000:] for o in outs))
    return json.loads(outs[0][0].strip().splitlines()[-1])  # process 0's wall time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=None, help="the result JSON (default: print only)")
    ap.add_argument("--config", default=str(ROOT / "configs" / "case1_regulation.toml"))
    ap.add_argument("--horizon", type=float, default=1.0)
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument("--chunks", default="32,64,128,256")
    ap.add_argument("--ratio-chunk", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--mode", default="sweep", help=argparse.SUPPRESS)
    ap.add_argument("--chunk", type=int, default=128, help=argparse.SUPPRESS)
    ap.add_argument("--coordinator", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--num-processes", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--process-id", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args)))
        return 0
    t0 = time.perf_counter()
    res = {"config": str(Path(args.config).relative_to(ROOT)) if Path(args.config).is_relative_to(ROOT) else args.config,
           "horizon_s": args.horizon, "n": args.n, "host": platform.processor() or platform.machine(),
           "cpus": os.cpu_count(), "date": time.strftime("%Y-%m-%d"), "controller": "config's controller.name"}
    ratio = _run("ratio", 2, args.config, args.horizon, args.n, args.ratio_chunk, rounds=args.rounds)
    res["ratio"] = ratio
    print(f"ratio at batch {ratio['batch']}: sweep {ratio['sweep_median']:.4g} / bare {ratio['bare_median']:.4g} "
          f"env-steps/s = {ratio['ratio']:.3f}", flush=True)
    res["chunk_scan"] = []
    for c in [int(x) for x in args.chunks.split(",")]:
        r = _run("sweep", 2, args.config, args.horizon, args.n, c)
        res["chunk_scan"].append(r)
        print(f"chunk {c} (run as {r['chunk']}): {r['rollouts_per_s']:.3g} rollouts/s", flush=True)
    res["processes"] = []
    for procs, devs in ((1, 1), (1, 2), (2, 1)):
        r = _run("sweep", devs, args.config, args.horizon, args.n, args.ratio_chunk, processes=procs)
        r["label"] = f"{procs} process(es) x {devs} device(s)"
        res["processes"].append(r)
        print(f"{r['label']}: {r['rollouts_per_s']:.3g} rollouts/s", flush=True)
    res["wall_s"] = time.perf_counter() - t0
    if args.out:
        from ncptc_jax.app.io import atomic_write_json

        atomic_write_json(args.out, res)
        print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
