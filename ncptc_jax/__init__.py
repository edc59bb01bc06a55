"""ncptc-jax: robust composite adaptive predefined-time control (NCLPTC) of n-link arms
with prescribed performance, its baselines, and MJX plants, in JAX.

The thin public API; everything else is imported by its full module name from the layer
that holds it (README, Layout): `ncptc_jax.laws` (the equations), `ncptc_jax.models`
(arms and plants), `ncptc_jax.controllers` (the controllers and their registry),
`ncptc_jax.sim` (rollouts, metrics), `ncptc_jax.app` (configs, build, compare, figures),
`ncptc_jax.realtime` (real-time control), `ncptc_jax.tune`, `ncptc_jax.bench`.

    cfg = ncptc_jax.load_config("case1_regulation", {"run.horizon": 2.0})  # shipped name or path
    built, traj, wall = ncptc_jax.simulate(cfg, "nclptc")
    metrics = ncptc_jax.run_metrics(cfg, built, traj)
    table = ncptc_jax.compare(cfg)                      # every controller of controller.compare
    arm = ncptc_jax.arm_from_mjcf("panda")              # full and base regressors and parameters
"""
from ncptc_jax.app.api import compare, run_metrics, simulate
from ncptc_jax.app.build import build
from ncptc_jax.app.compare import markdown_table
from ncptc_jax.app.config import ConfigError
from ncptc_jax.app.config import load as load_config
from ncptc_jax.app.shipped import shipped_config, shipped_names
from ncptc_jax.controllers.baselines import FTSMC, FTSMPPC, GCLFTC, SlotineLi
from ncptc_jax.controllers.nclptc import NCLPTC, NCLPTCGains
from ncptc_jax.controllers.registry import names as controller_names
from ncptc_jax.controllers.registry import register as register_controller
from ncptc_jax.laws.sliding import omega_bound
from ncptc_jax.models.arm import ArmModel, arm_from_mjcf
from ncptc_jax.models.two_link import TwoLinkArm
from ncptc_jax.sim.rollout import RolloutParams, Scenario, batch_params, make_rollout, shard_batch

__version__ = "0.1.0"

__all__ = [
    "ArmModel", "ConfigError", "FTSMC", "FTSMPPC", "GCLFTC", "NCLPTC", "NCLPTCGains", "RolloutParams",
    "Scenario", "SlotineLi", "TwoLinkArm", "arm_from_mjcf", "batch_params", "build", "compare",
    "controller_names", "load_config", "make_rollout", "markdown_table", "omega_bound", "register_controller",
    "run_metrics", "shard_batch", "shipped_config", "shipped_names", "simulate", "tune_gains",
]


def tune_gains(cfg, out=None, resume: bool = False, budget: float | None = None, progress=None) -> dict:
    """`ncptc tune` as a function: tune controller.name's gains with every method of the
    config's [tuning] table (tune.loop.run_tuning). With a folder `out`, the run is
    checkpointed into out/checkpoint.json (resume=True continues it) and tuning.json,
    tuned.toml and the curves' figure are written there. Returns the result (with
    `tuned_config`, the selected gains' complete config)."""
    from pathlib import Path

    from ncptc_jax.app.io import JsonCheckpoint
    from ncptc_jax.tune.loop import run_tuning, write_tuning

    ckpt = None if out is None else JsonCheckpoint(Path(out) / "checkpoint.json")
    if ckpt is not None and not resume:
        ckpt.clear()
    res = run_tuning(cfg, checkpoint=ckpt, resume=resume, progress=progress, budget=budget)
    if out is not None:
        write_tuning(out, res, title=f"{res['controller']}, {cfg.get('_path', '')}")
    return res
