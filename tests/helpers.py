"""Shared test helpers: small configs built from the shipped ones, a stub trajectory."""
import copy
import math
import pathlib
import tomllib
from types import SimpleNamespace

import numpy as np

from ncptc_jax.app.config import validate

ROOT = pathlib.Path(__file__).resolve().parents[1]


def raw_config(name="case1_regulation"):
    with open(ROOT / "configs" / f"{name}.toml", "rb") as fh:
        return tomllib.load(fh)


def short_config(name="case1_regulation", horizon=1.0, **overrides):
    """A validated config with a short horizon; overrides: {'section.key': value}."""
    raw = copy.deepcopy(raw_config(name))
    raw["run"]["horizon"] = horizon
    raw["learning"]["T_e"] = min(raw["learning"]["T_e"], horizon)
    for k, v in overrides.items():
        sec, key = k.split(".")
        raw.setdefault(sec, {})[key] = v
    cfg = validate(raw)
    cfg["_path"] = name
    return cfg


def stub_trajectory(t, theta_hat, n=2):
    """A minimal single-run Trajectory stand-in for metrics.compute (numpy only)."""
    T = len(t)
    z = np.zeros((T, n))
    rec = SimpleNamespace(t=np.asarray(t), q=z, q_d=z, theta_hat=np.asarray(theta_hat), lambda_min=np.zeros(T))
    met = SimpleNamespace(nonfinite=0, first_nonfinite=math.inf, violations=0, first_violation=math.inf,
                          min_margin=0.1, ise=np.zeros(n), iae=np.zeros(n), ie_time=0.2, tau_peak=np.zeros(n),
                          tau_tv=np.zeros(n), effort=np.zeros(n), last_violation=-math.inf, inside_now=True)
    return SimpleNamespace(record=rec, metrics=met)


def mujoco_reference(xml, q, qd, acc):
    """MuJoCo's C engine at one state, contacts and constraints off (as every plant of the
    library): (mj_inverse torques, mj_fullM mass matrix, bias = mj_rne + damping qd)."""
    import mujoco
    import numpy as np

    m = mujoco.MjModel.from_xml_string(xml)
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.qacc[:] = q, qd, acc
    mujoco.mj_inverse(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    rne = np.zeros(m.nv)
    mujoco.mj_rne(m, d, 0, rne)
    return d.qfrc_inverse.copy(), M, rne + m.dof_damping * qd
