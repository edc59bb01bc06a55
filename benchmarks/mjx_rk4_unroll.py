"""Probe for issue 14 (compile time of the 6-joint MJX rollout): MJX's RK4 integrator
(mujoco.mjx._src.forward.rungekutta4, mujoco-mjx 3.17.0) runs its three inner stages in
`lax.scan(..., unroll=3)`, i.e. fully unrolled, so each mjx.step holds four copies of
mjx.forward. This compiles a 100-step `lax.scan` of bare `mjx.step` on the shipped VP-6242
(RK4, constraints and contacts off, as the library's MJX plant) with MJX's unroll=3 and
with the same function re-created at unroll=1 (a probe of a private function: not used by
the library), and prints compile time, run time and the final qpos of both.

usage: python benchmarks/mjx_rk4_unroll.py [UNROLL]   (one setting per process)
"""
import inspect
import sys
import textwrap
import time
from pathlib import Path

import jax
import mujoco
from mujoco import mjx
from mujoco.mjx._src import forward as F

unroll = int(sys.argv[1]) if len(sys.argv) > 1 else 3
if unroll != 3:  # re-create rungekutta4 in its own module with another unroll
    src = inspect.getsource(F.rungekutta4)
    assert "unroll=3" in src, "MJX's RK4 changed: this probe no longer applies"
    exec(compile(textwrap.dedent(src.replace("unroll=3", f"unroll={unroll}")), "rk4", "exec"), F.__dict__)

xml = Path(__file__).resolve().parents[1] / "ncptc_jax" / "models" / "vp6242.xml"
m = mujoco.MjModel.from_xml_path(str(xml))
m.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT | mujoco.mjtDisableBit.mjDSBL_CONTACT
mx = mjx.put_model(m, impl="jax")
d = mjx.make_data(mx)


def roll(d):
    return jax.lax.scan(lambda dd, _: (mjx.step(mx, dd), None), d, None, length=100)[0].qpos


t = time.perf_counter()
c = jax.jit(roll).lower(d).compile()
tc = time.perf_counter() - t
c(d).block_until_ready()
t = time.perf_counter()
q = c(d).block_until_ready()
tr = time.perf_counter() - t
print(f"unroll={unroll} compile_s={tc:.2f} run_100_steps_ms={tr * 1e3:.1f} qpos_final={list(map(float, q))}")
