"""What a model file says about its arm, for `ncptc init` (tune/init.py): per joint its kind,
position range, torque (force) limit and speed limit where the model states them, with
the element each came from; a home pose (keyframe); and the joint-space inertia H(q)
computed by MuJoCo (`mj_fullM`, `mj_solveM`).

Where each figure comes from:

* position range: URDF `<limit lower upper>` (revolute, prismatic), which MuJoCo keeps as
  the joint `range`; MJCF joint `range` where the joint is limited;
* torque limit: URDF `<limit effort>`; MJCF joint `actuatorfrcrange`, an actuator on the
  joint with `forcerange` (times |gear|), or a motor (fixed gain, no bias) with `ctrlrange`
  (times |gear| and its gain); the smallest stated one;
* speed limit: URDF `<limit velocity>` only (MJCF has no joint speed limit);
* home pose: the keyframe named "home", else the model's first keyframe.

Everything is read from the model MuJoCo compiled (models/arm.py: `compile_model`, which
refuses what is out of scope with a ModelError naming the element), plus, for URDF, the
limits MuJoCo does not keep (models/urdf.py: `limits`).
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from ncptc_jax.models import arm, urdf


@dataclasses.dataclass(frozen=True)
class JointSpec:
    """One degree of freedom. kind: "hinge" | "slide"; range (lo, hi) or None where the model
    states none; effort [N m or N] and velocity [rad/s or m/s] or None; each *_source
    names the element the figure came from ("" where none is stated)."""

    name: str
    kind: str
    dof: int
    range: tuple | None
    range_source: str
    effort: float | None
    effort_source: str
    velocity: float | None
    velocity_source: str


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """A model source as the library reads it: `format` "mjcf" | "urdf", the compiled
    MjModel, its text (what MJCFArm.xml keeps), the joints in dof order, and the home pose
    (keyframe name, qpos) or None."""

    source: str
    name: str
    format: str
    model: mujoco.MjModel
    text: str
    joints: tuple
    home: tuple | None

    @property
    def n(self) -> int:
        return int(self.model.nv)


def _actuator_limits(m: mujoco.MjModel):
    """{joint id: (limit, source)} from the actuators that act on one joint."""
    out = {}
    J = mujoco.mjtObj.mjOBJ_ACTUATOR
    for a in range(m.nu):
        if int(m.actuator_trntype[a]) not in (mujoco.mjtTrn.mjTRN_JOINT, mujoco.mjtTrn.mjTRN_JOINTINPARENT):
            continue
        j = int(m.actuator_trnid[a, 0])
        gear = abs(float(m.actuator_gear[a, 0]))
        name = mujoco.mj_id2name(m, J, a) or f"actuator{a}"
        lim = None
        if m.actuator_forcelimited[a]:
            lim = gear * float(np.max(np.abs(m.actuator_forcerange[a])))
            src = f"MJCF actuator '{name}' forcerange x |gear|"
        elif (m.actuator_ctrllimited[a] and int(m.actuator_gaintype[a]) == mujoco.mjtGain.mjGAIN_FIXED
              and int(m.actuator_biastype[a]) == mujoco.mjtBias.mjBIAS_NONE):
            lim = gear * abs(float(m.actuator_gainprm[a, 0])) * float(np.max(np.abs(m.actuator_ctrlrange[a])))
            src = f"MJCF motor '{name}' ctrlrange x |gear x gain|"
        if lim is not None and lim > 0 and (j not in out or lim < out[j][0]):
            out[j] = (lim, src)
    return out


def describe(source) -> ModelSpec:
    """The ModelSpec of a model source (a shipped name, an MJCF or URDF path, inline text).
    ModelError (naming the element) for what is out of scope, FileNotFoundError for a
    missing file (models/arm.py: compile_model)."""
    m, text, name = arm.compile_model(source)
    fmt = "urdf" if urdf.is_urdf_text(text) else "mjcf"
    ul = urdf.limits(text) if fmt == "urdf" else {}
    act = _actuator_limits(m)
    J = mujoco.mjtObj.mjOBJ_JOINT
    joints = []
    for j in range(m.njnt):
        jname = mujoco.mj_id2name(m, J, j) or f"joint{j}"
        kind = "hinge" if int(m.jnt_type[j]) == mujoco.mjtJoint.mjJNT_HINGE else "slide"
        rng, rsrc = None, ""
        if m.jnt_limited[j]:
            lo, hi = (float(x) for x in m.jnt_range[j])
            if lo < hi:
                rng = (lo, hi)
                rsrc = "URDF <limit lower upper>" if fmt == "urdf" else "MJCF joint range"
        eff, esrc, vel, vsrc = None, "", None, ""
        u = ul.get(jname)
        if u is not None and u["effort"] is not None:
            eff, esrc = u["effort"], "URDF <limit effort>"
        if u is not None and u["velocity"] is not None:
            vel, vsrc = u["velocity"], "URDF <limit velocity>"
        if eff is None and fmt == "mjcf":
            cands = []
            if m.jnt_actfrclimited[j]:
                lim = float(np.max(np.abs(m.jnt_actfrcrange[j])))
                if lim > 0:
                    cands.append((lim, "MJCF joint actuatorfrcrange"))
            if j in act:
                cands.append(act[j])
            if cands:
                eff, esrc = min(cands)
        joints.append(JointSpec(jname, kind, int(m.jnt_dofadr[j]), rng, rsrc, eff, esrc, vel, vsrc))
    joints.sort(key=lambda js: js.dof)
    home = None
    if m.nkey:
        K = mujoco.mjtObj.mjOBJ_KEY
        names = [mujoco.mj_id2name(m, K, k) or "" for k in range(m.nkey)]
        k = names.index("home") if "home" in names else 0
        home = (names[k] or f"key{k}", np.array(m.key_qpos[k], dtype=np.float64))
    return ModelSpec(str(source), name, fmt, m, text, tuple(joints), home)


def inertia_at(m: mujoco.MjModel, q) -> tuple[np.ndarray, np.ndarray]:
    """(H (n, n), diag(H^-1) (n,)) at the pose q, by MuJoCo: H from `mj_fullM` (rotor
    armature included), diag(H^-1) from `mj_solveM` on the identity (the factorisation of
    `mj_forward`). 1 / diag(H^-1)_i is the inertia joint i shows with every other joint
    free (the Schur complement of H), at most H_ii."""
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(q, dtype=np.float64)
    mujoco.mj_forward(m, d)
    n = m.nv
    H = np.zeros((n, n))
    mujoco.mj_fullM(m, d, H)
    X = np.zeros((n, n))
    mujoco.mj_solveM(m, d, X, np.eye(n))
    return H, np.diag(X).copy()
