"""MuJoCo MJX as the plant.

`mjx_plant(arm, cfg, phys, dtype)` builds an MJX model of the configured arm (for the
2-link arm, the MJCF twin of the closed form, `two_link.mjcf`), with the control period as
its timestep and RK4 as integrator, contacts and constraints disabled (MJX's constraint
solver is not reverse-differentiable once a model has constraint rows), `impl='jax'`.
"""
from __future__ import annotations

import mujoco

from ncptc_jax.models import plants
from ncptc_jax.models import two_link


def mj_model_for(cfg, phys, arm=None) -> mujoco.MjModel:
    """The MjModel of the configured arm, with the control period as timestep and RK4."""
    if cfg["arm"]["kind"] == "two_link":
        m = mujoco.MjModel.from_xml_string(two_link.mjcf(phys))
    else:
        m = mujoco.MjModel.from_xml_string(arm.xml)
        m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    m.opt.timestep = cfg["run"]["dt"]
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    return m


def mjx_plant(arm, cfg, phys, dtype):
    """(MJXPlant, MJXParams) for the configured arm: the mjx.Model is static in the plant,
    its masses, inertias and damping are the traced plant parameters."""
    from mujoco import mjx

    m = mj_model_for(cfg, phys, arm)
    mx = mjx.put_model(m, impl="jax")
    d = mjx.make_data(mx)
    xml = two_link.mjcf(phys) if cfg["arm"]["kind"] == "two_link" else arm.xml
    key = ("mjx", xml, float(m.opt.timestep), int(m.opt.integrator), int(m.opt.disableflags))
    return plants.MJXPlant(template=d, dtype=dtype, model=mx, key=key), plants.mjx_params(mx)
