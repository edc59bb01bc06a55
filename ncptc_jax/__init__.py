"""ncptc-jax: robust composite adaptive predefined-time control (NCLPTC) of n-link arms
with prescribed performance, its baselines, and MJX plants, in JAX.

The thin public API (everything else lives in its module: ppf, sliding, control,
learning, linalg, arm, plants, rollout, build, baselines; the tuner is `tuning`; no name
here shadows a submodule):

    cfg = ncptc_jax.load_config("configs/case1_regulation.toml")
    built, traj, wall = ncptc_jax.simulate(cfg, "nclptc")
    arm = ncptc_jax.arm_from_mjcf("panda")           # regressor, theta, base parameters
"""
from ncptc_jax.app.api import run_metrics, simulate
from ncptc_jax.models.arm import ArmModel, arm_from_mjcf
from ncptc_jax.controllers.baselines import FTSMC, FTSMPPC, GCLFTC, SlotineLi
from ncptc_jax.app.config import ConfigError
from ncptc_jax.app.config import load as load_config
from ncptc_jax.controllers.nclptc import NCLPTC, NCLPTCGains
from ncptc_jax.sim.rollout import RolloutParams, Scenario, batch_params, make_rollout, shard_batch
from ncptc_jax.models.two_link import TwoLinkArm

__version__ = "0.1.0"

__all__ = [
    "ArmModel", "ConfigError", "FTSMC", "FTSMPPC", "GCLFTC", "NCLPTC", "NCLPTCGains", "RolloutParams",
    "Scenario", "SlotineLi", "TwoLinkArm", "arm_from_mjcf", "batch_params", "load_config",
    "make_rollout", "run_metrics", "shard_batch", "simulate",
]
