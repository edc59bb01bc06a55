"""Any serial (or tree) arm of hinge and slide joints from MJCF or URDF, with its regressor
derived automatically and exactly. URDF goes through MuJoCo's URDF compiler after the checks
and rewrites of models/urdf.py (fixed base, revolute / continuous / prismatic joints, fixed
joints fused, absent collision meshes dropped with a warning); `check_supported` refuses,
naming the element, what the library's model leaves out (free or ball joints, joint springs,
equality constraints, ...).

Parameters: per body the 10 standard inertial parameters pi_b = [m, m c (3), I_o (6: xx,
xy, xz, yy, yz, zz)] in the body frame about the body origin, then per degree of freedom
the armature and the viscous damping (theta_full, MuJoCo's own numbers).

Dynamics (`full_regressor`, `split_regressor`, `mass_matrix`, `bias`): the recursions over
the kinematic tree in spatial algebra of `spatial.py` (body regressor of Atkeson, An &
Hollerbach 1986 propagated to the joints as in Pinocchio's computeJointTorqueRegressor;
Christoffel-consistent Coriolis factorisation of Echeandia & Wensing 2021), in MuJoCo's
conventions, so with v = qd the regressor times theta equals `mj_inverse`'s qfrc_inverse.

Test oracle (the first implementation, kept to check the recursions for v != qd, where
MuJoCo has no counterpart): a Lagrangian linear in the parameters, with v, w the
body-frame linear (origin) and angular velocities,

    T = sum_b 1/2 m |v|^2 + v . (w x h) + 1/2 w^T I_o w  +  sum_j 1/2 a_j qd_j^2,
    V = -sum_b g . (m o_b + R_b h),                         h = m c,

so that p(q, x) = dT/dqd (q, x) = H(q) x, g(q) = dV/dq, and with the Christoffel form of C

    (C(q, qd) v)_i = 1/2 [ (H_dot v)_i + ((sum_j v_j dH/dq_j) qd)_i - d/dq_i (v^T H qd) ];

`lagrangian_full_regressor` applies the Euler-Lagrange expression to the kinetic and
potential feature vectors (T = pi . k, V = pi . u).

Base parameters: Y stacked over random states (one vmapped call); column pivoting with
rounding-proof ties picks the independent set, the others are regrouped onto it;
Y theta = Y_base theta_base exactly.
"""
from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ncptc_jax.models import spatial, urdf

MODELS = Path(__file__).resolve().parent  # the shipped MJCF and URDF files sit beside this module


def _quat_to_mat(q):
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _axis_angle(axis, angle):
    """Rotation matrix about a unit axis (Rodrigues), jnp."""
    z = jnp.zeros((), angle.dtype)
    K = jnp.stack([jnp.stack([z, -axis[2], axis[1]]), jnp.stack([axis[2], z, -axis[0]]),
                   jnp.stack([-axis[1], axis[0], z])])
    return jnp.eye(3, dtype=angle.dtype) + jnp.sin(angle) * K + (1.0 - jnp.cos(angle)) * (K @ K)


def _unskew(S):
    return jnp.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]]) * 0.5


@dataclasses.dataclass(frozen=True, eq=False)
class MJCFArm:
    """Static kinematic structure read from an MjModel (numpy constants) and the true
    parameters. Implements the arm protocol: n, m, regressor(q, qd, v, a), mass_matrix,
    bias (over the *base* parameters) and full_regressor over all parameters."""

    xml: str  # the model text MuJoCo compiles: MJCF, or the URDF as models/urdf.py prepared it
    name: str
    n: int
    parent: tuple  # per body (1..nbody-1) its parent body index (0 = world)
    body_pos: np.ndarray
    body_rot: np.ndarray
    jnt_dof: tuple  # per body: dof index or -1
    jnt_type: tuple  # per body: 'hinge' | 'slide' | None
    jnt_axis: np.ndarray
    jnt_pos: np.ndarray
    gravity: np.ndarray
    theta_full: np.ndarray  # (10 nb + 2 n,)
    base_idx: np.ndarray  # (r,) independent columns
    base_map: np.ndarray  # (r, m_full): theta_base = base_map @ theta_full
    theta_base: np.ndarray
    param_names_full: tuple
    qpos0: np.ndarray
    tree: spatial.Tree
    # the MJCF file the text was read from (None: inline text or a prepared URDF), so that a
    # plant compiles it where its includes, meshdir and assets resolve (models/mjcf.py)
    path: str | None = None

    # Compared and hashed by content, so that two loads of the same model are one static
    # structure and share one compiled executable (jit's static arguments, lru caches):
    # everything else (kinematics, base_map, theta) is derived from the MJCF text and the
    # chosen base columns.
    @functools.cached_property
    def _key(self):
        return (self.xml, self.name, tuple(int(i) for i in self.base_idx))

    def __eq__(self, other):
        return isinstance(other, MJCFArm) and (self is other or self._key == other._key)

    def __hash__(self):
        return hash(self._key)

    @property
    def m(self) -> int:
        return int(len(self.base_idx))

    @property
    def m_full(self) -> int:
        return int(len(self.theta_full))

    @property
    def param_names(self):
        return tuple(f"base{i}({self.param_names_full[j]})" for i, j in enumerate(self.base_idx))

    # -------------------------------------------------------------- dynamics in pi
    def _fk(self, q):
        """World rotations and origins of bodies 1..nb, as lists."""
        R_w = [jnp.eye(3, dtype=q.dtype)]
        o_w = [jnp.zeros(3, dtype=q.dtype)]
        for b in range(len(self.parent)):
            p = self.parent[b]
            Rp, op = R_w[p], o_w[p]
            Rb = jnp.asarray(self.body_rot[b], q.dtype)
            pos = jnp.asarray(self.body_pos[b], q.dtype)
            R, o = Rp @ Rb, op + Rp @ pos
            if self.jnt_type[b] == "hinge":
                ax = jnp.asarray(self.jnt_axis[b], q.dtype)
                anchor = jnp.asarray(self.jnt_pos[b], q.dtype)
                Rj = _axis_angle(ax, q[self.jnt_dof[b]])
                o = o + R @ (anchor - Rj @ anchor)
                R = R @ Rj
            elif self.jnt_type[b] == "slide":
                ax = jnp.asarray(self.jnt_axis[b], q.dtype)
                o = o + R @ (ax * q[self.jnt_dof[b]])
            R_w.append(R)
            o_w.append(o)
        return R_w[1:], o_w[1:]

    def _features_T(self, q, qd):
        """Kinetic-energy features k (m_full,): T = pi . k(q, qd)."""
        nb = len(self.parent)
        (Rs, _), (Rds, ods) = jax.jvp(self._fk, (q,), (qd,))
        feats = []
        for b in range(nb):
            R, Rd, od = Rs[b], Rds[b], ods[b]
            v = R.T @ od
            w = _unskew(R.T @ Rd)
            feats.append(jnp.concatenate([
                0.5 * (v @ v)[None], jnp.cross(v, w),
                jnp.stack([0.5 * w[0] ** 2, w[0] * w[1], w[0] * w[2], 0.5 * w[1] ** 2, w[1] * w[2], 0.5 * w[2] ** 2]),
            ]))
        feats.append(0.5 * qd**2)  # armature
        feats.append(jnp.zeros_like(qd))  # damping does not enter T
        return jnp.concatenate(feats)

    def _features_V(self, q):
        """Potential-energy features u (m_full,): V = pi . u(q)."""
        Rs, os = self._fk(q)
        g = jnp.asarray(self.gravity, q.dtype)
        feats = []
        for b in range(len(self.parent)):
            feats.append(jnp.concatenate([-(g @ os[b])[None], -(Rs[b].T @ g), jnp.zeros(6, q.dtype)]))
        feats.append(jnp.zeros(2 * self.n, q.dtype))
        return jnp.concatenate(feats)

    def lagrangian_full_regressor(self, q, qd, v, a):
        """Test oracle (the first implementation, kept to check `full_regressor`):
        (n, m_full) Y with Y pi = H a + C(q, qd) v + D qd + g (Christoffel C), exact.

        With P(q, x) = d k / d qd at qd = x, (m_full, n) (linear in x: pi . P(q, x) = H(q) x),
        Y^T = P(q, a) + 1/2 [ dP(., v)/dq . qd + dP(., qd)/dq . v - d/dq (P(q, qd) v) ] + du/dq + D part.
        Only n-dimensional Jacobians are taken, so the cost grows with n, not with m_full.
        """
        P = lambda qq, x: jax.jacfwd(lambda xx: self._features_T(qq, xx))(x)
        Ha = P(q, a)
        Hdot_v = jax.jvp(lambda qq: P(qq, v), (q,), (qd,))[1]
        dHv_qd = jax.jvp(lambda qq: P(qq, qd), (q,), (v,))[1]
        grad_vHqd = jax.jacfwd(lambda qq: P(qq, qd) @ v)(q)
        G = jax.jacfwd(self._features_V)(q)
        Yt = Ha + 0.5 * (Hdot_v + dHv_qd - grad_vHqd) + G
        nb = len(self.parent)
        damp = jnp.zeros((2 * self.n, self.n), q.dtype).at[self.n + jnp.arange(self.n), jnp.arange(self.n)].set(qd)
        Yt = Yt.at[10 * nb:].add(damp)
        return Yt.T

    def lagrangian_split_regressor(self, q, qd):
        """Test oracle: (Y1, Y2) over the base parameters from the energy features:
        Y1^T = P(q, qd) (Y1 pi = H qd) and Y2^T = -dk/dq + du/dq + D part
        (Y2 pi = -C^T qd + D qd + g = -dT/dq + dV/dq + D qd)."""
        Y1t = jax.jacfwd(lambda xx: self._features_T(q, xx))(qd)
        dT = jax.jacfwd(lambda qq: self._features_T(qq, qd))(q)
        G = jax.jacfwd(self._features_V)(q)
        nb = len(self.parent)
        Y2t = (-dT + G).at[10 * nb + self.n + jnp.arange(self.n), jnp.arange(self.n)].add(qd)
        idx = np.asarray(self.base_idx)
        return Y1t.T[:, idx], Y2t.T[:, idx]

    # -------------------------------------------------------------- recursive (spatial.py)
    def _expand(self, theta_base):
        """Full-length parameters that reproduce every torque of theta_base: theta_base on the
        independent columns, 0 on the dependent ones (Y_full[:, dep] = Y_full[:, idx] K)."""
        z = jnp.zeros((self.m_full,), theta_base.dtype)
        return z.at[np.asarray(self.base_idx)].set(theta_base)

    def full_regressor(self, q, qd, v, a):
        """(n, m_full) Y with Y pi = H a + C(q, qd) v + D qd + g (Christoffel C), exact;
        recursive spatial algebra (spatial.regressors)."""
        return spatial.regressors(self.tree, q, qd, v, a, split=False)[0]

    def full_split_regressor(self, q, qd):
        """(Y1, Y2) over all parameters: Y1 pi = H qd, Y2 pi = -C^T qd + D qd + g."""
        _, Y1, Y2 = spatial.regressors(self.tree, q, qd, qd, jnp.zeros_like(q))
        return Y1, Y2

    def split_regressor(self, q, qd):
        """(Y1, Y2) (n, r) of the acceleration-free filter (paper eqs. 20-22) over the base
        parameters: Y1 theta = H qd, Y2 theta = -C^T qd + D qd + g."""
        Y1, Y2 = self.full_split_regressor(q, qd)
        idx = np.asarray(self.base_idx)
        return Y1[:, idx], Y2[:, idx]

    def regressors(self, q, qd, v, a):
        """(Y, Y1, Y2) (n, r) over the base parameters in one pass (shared kinematics)."""
        idx = np.asarray(self.base_idx)
        return tuple(x[:, idx] for x in spatial.regressors(self.tree, q, qd, v, a))

    def inverse_dynamics(self, pi, q, qd, v, a):
        """H(q) a + C(q, qd) v + D qd + g(q), (n,)."""
        return self.full_regressor(q, qd, v, a) @ pi

    def regressor(self, q, qd, v, a):
        """(n, r) base regressor: regressor @ theta_base = H a + C v + D qd + g."""
        return self.full_regressor(q, qd, v, a)[:, np.asarray(self.base_idx)]

    def mass_matrix(self, theta_base, q):
        """H(q) (n, n) at base parameters theta_base (r,) (spatial.mass_matrix)."""
        return spatial.mass_matrix(self.tree, self._expand(theta_base), q)

    def bias(self, theta_base, q, qd):
        """C(q, qd) qd + D qd + g(q) (n,) at base parameters theta_base (RNEA)."""
        return spatial.bias(self.tree, self._expand(theta_base), q, qd)


def _shipped_models():
    return sorted({p.stem for p in MODELS.glob("*.xml")} | {p.stem for p in MODELS.glob("*.urdf")})


def model_path(source) -> Path | None:
    """The file a model source names: a path as given, or a shipped model's file for a name
    without suffix (`MODELS/<name>.xml`, else `MODELS/<name>.urdf`); None for inline XML.
    FileNotFoundError (listing the shipped models) where there is no such file."""
    s = str(source)
    if s.lstrip().startswith("<"):
        return None
    path = Path(s)
    if not path.suffix:
        for ext in (".xml", ".urdf"):
            if (MODELS / f"{s}{ext}").is_file():
                return MODELS / f"{s}{ext}"
        path = MODELS / f"{s}.xml"
    if not path.is_file():
        raise FileNotFoundError(f"no MJCF or URDF model {s!r}; shipped models: {_shipped_models()} (or give a path)")
    return path


def _compile(text, path):
    """MjModel of MJCF or URDF text (the file itself for MJCF, so that its includes and
    assets resolve beside it); MuJoCo's message as a ModelError."""
    try:
        if path is not None and not urdf.is_urdf_text(text):
            return mujoco.MjModel.from_xml_path(str(path))
        return mujoco.MjModel.from_xml_string(text)
    except ValueError as exc:
        msg = " ".join(str(exc).split())
        raise urdf.ModelError("MuJoCo", f"could not compile the model: {msg}") from None


def _name(m, kind, i, fallback):
    return mujoco.mj_id2name(m, kind, i) or f"{fallback}{i}"


def check_supported(m: mujoco.MjModel) -> None:
    """ModelError, naming the element, for what the library's model of the arm leaves out:
    free or ball joints (a floating base), more than one joint per body, equality
    constraints (closed chains, coupled joints), joint springs, gravity compensation, fluid
    forces, or no joints at all. (Joint limits, contacts and actuators are switched off in
    the plants, models/mjcf.py; the controllers' torques are applied directly.)"""
    if m.nv == 0:
        raise urdf.ModelError("<model>", "no movable joints")
    J = mujoco.mjtObj.mjOBJ_JOINT
    for j in range(m.njnt):
        t = int(m.jnt_type[j])
        el = f"joint '{_name(m, J, j, 'joint')}'"
        if t == mujoco.mjtJoint.mjJNT_FREE:
            raise urdf.ModelError(el, "a free joint (floating base) is out of scope: the library needs a fixed base "
                                  "and hinge or slide joints")
        if t == mujoco.mjtJoint.mjJNT_BALL:
            raise urdf.ModelError(el, "a ball joint is not supported: hinge and slide joints only")
        if m.jnt_stiffness[j] != 0:
            raise urdf.ModelError(el, f"stiffness {m.jnt_stiffness[j]:g}: joint springs are not in the library's "
                                  "model (H, C, viscous damping, gravity)")
    for b in range(1, m.nbody):
        if int(m.body_jntnum[b]) > 1:
            raise urdf.ModelError(f"body '{_name(m, mujoco.mjtObj.mjOBJ_BODY, b, 'body')}'",
                                  f"has {int(m.body_jntnum[b])} joints; one joint per body is supported")
        if hasattr(m, "body_gravcomp") and m.body_gravcomp[b] != 0:
            raise urdf.ModelError(f"body '{_name(m, mujoco.mjtObj.mjOBJ_BODY, b, 'body')}'",
                                  "gravcomp: gravity compensation is not in the library's model")
    if m.neq:
        raise urdf.ModelError(f"equality '{_name(m, mujoco.mjtObj.mjOBJ_EQUALITY, 0, 'equality')}'",
                              "equality constraints (closed chains, coupled joints) are out of scope: the plants "
                              "run without constraints and the library takes kinematic trees")
    if m.opt.density > 0 or m.opt.viscosity > 0:
        raise urdf.ModelError("option", "fluid forces (density, viscosity) are not in the library's model")


def compile_model(source):
    """(MjModel, text, name) of a model source: a shipped name, an MJCF or URDF path, or
    inline MJCF / URDF text. URDF goes through `urdf.prepare` (checked, absent collision
    meshes dropped with a warning, fixed joints fused) and `text` is the prepared URDF, which
    compiles from any working directory. ModelError (naming the element) for what is out of
    scope (`check_supported`); FileNotFoundError for a missing file."""
    path = model_path(source)
    text = str(source) if path is None else path.read_text()
    name = "inline" if path is None else path.stem
    if urdf.is_urdf_text(text):
        text, _ = urdf.prepare(text, Path.cwd() if path is None else path.resolve().parent)
        m = _compile(text, None)
    else:
        m = _compile(text, path)
    check_supported(m)
    return m, text, name


def inertial_params(m: mujoco.MjModel) -> np.ndarray:
    """(nb, 10) standard parameters per body 1..nbody-1 in MuJoCo's model."""
    out = []
    for b in range(1, m.nbody):
        mass = m.body_mass[b]
        c = m.body_ipos[b]
        Ri = _quat_to_mat(m.body_iquat[b])
        Ic = Ri @ np.diag(m.body_inertia[b]) @ Ri.T
        Io = Ic + mass * (np.dot(c, c) * np.eye(3) - np.outer(c, c))
        out.append([mass, *(mass * c), Io[0, 0], Io[0, 1], Io[0, 2], Io[1, 1], Io[1, 2], Io[2, 2]])
    return np.asarray(out)


def _pivoted_independent_columns(W, rtol, tie=1e-6):
    """Greedy column pivoting (modified Gram-Schmidt, as column-pivoted QR): repeatedly take
    the column with the largest residual norm, until the largest is below rtol times the
    first. Norms within a relative `tie` of the largest count as equal and the lowest
    index wins, so the choice does not turn on rounding (LAPACK's pivoting did: two exact
    implementations of the same regressor picked different sets)."""
    R = np.array(W, dtype=float)
    norms = np.linalg.norm(R, axis=0)
    first = norms.max()
    chosen = []
    free = np.ones(R.shape[1], bool)
    while free.any():
        nr = np.where(free, np.linalg.norm(R, axis=0), -1.0)
        top = nr.max()
        if top <= rtol * first:
            break
        j = int(np.flatnonzero(nr >= top * (1.0 - tie))[0])
        chosen.append(j)
        free[j] = False
        u = R[:, j] / np.linalg.norm(R[:, j])
        R -= np.outer(u, u @ R)
        R[:, j] = 0.0
    return np.asarray(chosen, dtype=np.int64)


def base_parameters(full_regressor, m_full, n, rng, samples=60, rtol=1e-8):
    """(idx, map) of the base parameters from the regressor stacked over `samples` random
    states (one vmapped, compiled call).

    The base set is chosen by column pivoting (`_pivoted_independent_columns`: the best
    excited combinations first, as in the identification literature), with ties decided by
    the parameter order so that it does not depend on rounding; each dependent column is
    regrouped onto the chosen ones by least squares: W[:, dep] = W[:, idx] K (tested:
    Y theta = Y_base theta_base on every shipped arm, tests/test_arm.py).
    """
    X = jnp.asarray(rng.uniform(-np.pi, np.pi, (4, samples, n)))
    W = np.asarray(jax.jit(jax.vmap(full_regressor))(*X)).reshape(samples * n, m_full)
    idx = _pivoted_independent_columns(W, rtol)
    dep = np.setdiff1d(np.arange(m_full), idx)
    r = len(idx)
    K = np.linalg.lstsq(W[:, idx], W[:, dep], rcond=None)[0] if len(dep) else np.zeros((r, 0))
    M = np.zeros((r, m_full))
    M[np.arange(r), idx] = 1.0
    M[:, dep] = K
    return idx, M


@functools.lru_cache(maxsize=16)
def load_arm(source, rtol: float = 1e-8) -> MJCFArm:
    """Build an MJCFArm from a shipped model name ('vp6242', 'panda', 'two_link',
    'three_link'), an MJCF or URDF path, or an MJCF or URDF string. Hinge and slide joints;
    at most one joint per body (ModelError, naming the element, otherwise)."""
    m, xml, name = compile_model(source)
    src = model_path(source)
    path = str(src.resolve()) if src is not None and not urdf.is_urdf_text(xml) else None
    parent, jdof, jtype, jaxis, jpos, bpos, brot = [], [], [], [], [], [], []
    for b in range(1, m.nbody):
        parent.append(int(m.body_parentid[b]))
        bpos.append(np.array(m.body_pos[b]))
        brot.append(_quat_to_mat(m.body_quat[b]))
        nj = int(m.body_jntnum[b])
        if nj > 1:
            raise ValueError(f"body {b} has {nj} joints; one joint per body is supported")
        if nj == 1:
            j = int(m.body_jntadr[b])
            t = int(m.jnt_type[j])
            if t == mujoco.mjtJoint.mjJNT_HINGE:
                jtype.append("hinge")
            elif t == mujoco.mjtJoint.mjJNT_SLIDE:
                jtype.append("slide")
            else:
                raise ValueError(f"joint {j}: only hinge and slide joints are supported")
            jdof.append(int(m.jnt_dofadr[j]))
            ax = np.array(m.jnt_axis[j])
            jaxis.append(ax / np.linalg.norm(ax))
            jpos.append(np.array(m.jnt_pos[j]))
        else:
            jtype.append(None)
            jdof.append(-1)
            jaxis.append(np.zeros(3))
            jpos.append(np.zeros(3))
    n = m.nv
    theta_full = np.concatenate([inertial_params(m).ravel(), m.dof_armature, m.dof_damping])
    names = []
    for b in range(1, m.nbody):
        bn = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}"
        names += [f"{bn}.{k}" for k in ("m", "mcx", "mcy", "mcz", "Ixx", "Ixy", "Ixz", "Iyy", "Iyz", "Izz")]
    names += [f"armature{j}" for j in range(n)] + [f"damping{j}" for j in range(n)]
    tree = spatial.Tree.make([p - 1 for p in parent], bpos, brot,
                        [{None: 0, "hinge": 1, "slide": 2}[t] for t in jtype], jdof, jaxis, jpos, m.opt.gravity)
    proto = MJCFArm(xml, name, n, tuple(parent), np.array(bpos), np.array(brot), tuple(jdof), tuple(jtype),
                    np.array(jaxis), np.array(jpos), np.array(m.opt.gravity), theta_full,
                    np.arange(len(theta_full)), np.eye(len(theta_full)), theta_full, tuple(names),
                    np.array(m.qpos0), tree, path)
    with jax.enable_x64(True):  # rank decisions in float64 whatever the run's dtype
        idx, M = base_parameters(proto.full_regressor, len(theta_full), n, np.random.default_rng(0), rtol=rtol)
    return dataclasses.replace(proto, base_idx=idx, base_map=M, theta_base=M @ theta_full)


@dataclasses.dataclass(frozen=True, eq=False)
class ArmModel:
    """An MJCF arm in identification terms (what `arm_from_mjcf` returns). Every name says
    which parameter set it is about: *full* (10 per body + armature and damping per dof) or
    *base* (the identifiable combinations the controllers estimate).

    n: dofs;  m_full: number of full parameters;  r: number of base parameters;
    theta_full (m_full,): the true full parameters read from the model;  theta_base (r,) =
    base_map (r, m_full) @ theta_full;  full_names (m_full,);  base_names (r,);
    full_regressor(q, qd, v, a) -> (n, m_full) with full_regressor @ theta_full = H a +
    C(q, qd) v + D qd + g (MuJoCo's conventions: with v = qd it is mj_inverse's
    qfrc_inverse);  base_regressor(q, qd, v, a) -> (n, r), base_regressor @ theta_base the
    same torque;  mass_matrix(q) (n, n), bias(q, qd) (n,) at the true parameters;
    controller_arm: the object the controllers take (its `m` is r and its `regressor` the
    base regressor: the controller protocol's m is always the number of estimated
    parameters).
    """

    controller_arm: MJCFArm

    @property
    def n(self) -> int:
        return self.controller_arm.n

    @property
    def m_full(self) -> int:
        return self.controller_arm.m_full

    @property
    def r(self) -> int:
        return self.controller_arm.m

    @property
    def theta_full(self) -> np.ndarray:
        return self.controller_arm.theta_full

    @property
    def theta_base(self) -> np.ndarray:
        return self.controller_arm.theta_base

    @property
    def base_map(self) -> np.ndarray:
        return self.controller_arm.base_map

    @property
    def full_names(self) -> tuple:
        return self.controller_arm.param_names_full

    @property
    def base_names(self) -> tuple:
        return self.controller_arm.param_names

    def full_regressor(self, q, qd, v, a):
        return self.controller_arm.full_regressor(q, qd, v, a)

    def base_regressor(self, q, qd, v, a):
        return self.controller_arm.regressor(q, qd, v, a)

    def mass_matrix(self, q):
        return self.controller_arm.mass_matrix(jnp.asarray(self.theta_base, q.dtype), q)

    def bias(self, q, qd):
        return self.controller_arm.bias(jnp.asarray(self.theta_base, q.dtype), q, qd)


def arm_from_mjcf(source, rtol: float = 1e-8) -> ArmModel:
    """The arm of an MJCF or URDF model: a shipped name ('two_link', 'vp6242', 'panda',
    'three_link'), a path or an XML string. Hinge and slide joints, one per body; base
    parameters by column-pivoted QR at relative tolerance `rtol` (see base_parameters)."""
    return ArmModel(load_arm(source, rtol))
