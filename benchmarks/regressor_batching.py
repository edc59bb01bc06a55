"""Issue 14: the recursive regressor of this round (ncptc_jax/models/spatial.py: the
world-to-body transforms of V, W, A and gravity in one batched product, one body-to-world
transform and one projection for all column sets) against the previous round's module
(commit 24f28b9, read with `git show`), in one process: time per evaluation inside a
compiled lax.scan over 1000 random states, Y alone and (Y, Y1, Y2), float32, and the
number of XLA:CPU kernels in each compiled program (fusions, library dots and copies:
on this CPU each costs a fixed overhead per call, so their number sets the time).

usage: XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \
       python benchmarks/regressor_batching.py      (run from a git checkout)
"""
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.models import spatial
from ncptc_jax.models.arm import load_arm

root = Path(__file__).resolve().parents[1]
src = subprocess.run(["git", "show", "24f28b9:ncptc_jax/models/spatial.py"], cwd=root, check=True,
                     capture_output=True, text=True).stdout
tmp = Path(tempfile.mkdtemp()) / "spatial_previous.py"
tmp.write_text(src)
spec = importlib.util.spec_from_file_location("spatial_previous", tmp)
old = importlib.util.module_from_spec(spec)
sys.modules["spatial_previous"] = old
spec.loader.exec_module(old)

L = 1000
for name in ("vp6242", "panda"):
    arm = load_arm(name)
    tr = arm.tree
    X = jnp.asarray(np.random.default_rng(0).uniform(-1.5, 1.5, (L, 4, arm.n)), jnp.float32)
    diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(spatial.regressors(tr, *X[0]), old.regressors(tr, *X[0])))
    fs, ops = {}, {}
    for lab, mod in (("previous", old), ("this round", spatial)):
        for split in (False, True):
            def fn(x, mod=mod, split=split):
                return sum(jnp.sum(y) for y in mod.regressors(tr, x[0], x[1], x[2], x[3], split) if y is not None)
            f = jax.jit(lambda X, fn=fn: jax.lax.scan(lambda c, x: (c + fn(x), None), jnp.float32(0.0), X)[0])
            f(X).block_until_ready()
            fs[(lab, split)] = f
            txt = f.lower(X).compile().as_text()
            ops[(lab, split)] = sum(txt.count(k) for k in (" fusion(", " dot(", " copy("))
    best = {k: 1e9 for k in fs}
    for _ in range(8):  # interleaved, best of 8
        for k, f in fs.items():
            t0 = time.perf_counter()
            f(X).block_until_ready()
            best[k] = min(best[k], time.perf_counter() - t0)
    row = ", ".join(f"{lab} {'(Y, Y1, Y2)' if split else 'Y'} {best[(lab, split)] / L * 1e6:.2f} us "
                    f"({ops[(lab, split)]} kernels)" for lab, split in fs)
    print(f"{name}: {row}; max |difference| float32 {diff:.2e}", flush=True)
