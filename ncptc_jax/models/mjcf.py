"""MuJoCo MJX as the plant.

`mjx_plant(arm, cfg, phys, dtype)` builds an MJX model of the configured arm (for the
2-link arm, the MJCF twin of the closed form, `two_link.mjcf`; an MJCF or URDF arm from
its text), with the control period as its timestep and RK4 as integrator, contacts,
constraints and the model's own actuators disabled (MJX's constraint
solver is not reverse-differentiable once a model has constraint rows), `impl='jax'`;
stepped by the library's RK4 around `mjx.forward` (`plant.mjx_rk4 = "scan"`, plants.rk4_scan)
or by `mjx.step` (`"mjx"`).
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
        # an MJCF file from its path (its includes, meshdir and assets resolve beside it, from any
        # working directory); inline MJCF and the prepared URDF (models/urdf.py) from the text
        path = getattr(arm, "path", None)
        m = (mujoco.MjModel.from_xml_path(path) if path else mujoco.MjModel.from_xml_string(arm.xml))
        # the controllers' torques enter as qfrc_applied; the model's own actuators are off
        # (a position servo of a robot description would pull its joint towards ctrl = 0)
        m.opt.disableflags |= (mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
                               | mujoco.mjtDisableBit.mjDSBL_ACTUATION)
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
    rk4 = cfg["plant"]["mjx_rk4"]
    if rk4 == "scan" and not rk4_scan_applies(m):
        rk4 = "mjx"  # free or ball joints, or activations: mjx.step's own RK4
    return plants.MJXPlant(template=d, dtype=dtype, model=mx, key=key, rk4=rk4), plants.mjx_params(mx)


def rk4_scan_applies(m: mujoco.MjModel) -> bool:
    """plants.rk4_scan integrates qpos += dt qvel: hinge and slide joints only, no activations."""
    hinge_slide = (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)
    return m.na == 0 and m.nq == m.nv and all(int(t) in hinge_slide for t in m.jnt_type)
