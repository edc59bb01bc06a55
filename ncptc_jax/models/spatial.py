"""Rigid-body dynamics of a kinematic tree in spatial algebra, linear in the parameters.

Everything here works on a static :class:`Tree` (numpy constants read from an MjModel) and
traced joint vectors; the bodies are unrolled at trace time only in the forward kinematics
(3x3 products per body), the rest is a handful of batched small-matrix products over all
bodies at once, so the traced program is small and its cost grows with n, not with the
number of parameters.

Conventions (Featherstone, "Rigid Body Dynamics Algorithms", 2008): spatial motion vectors
[angular; linear] and force vectors [moment; force]; world quantities are Plucker vectors
about the world origin, body quantities are expressed in the body frame about the body
origin. MuJoCo's frames: a body's frame is its parent's frame moved by (body_pos,
body_quat), then by its joint (a hinge rotates about jnt_axis through jnt_pos, a slide
translates along jnt_axis). Per body the 10 standard parameters
pi_b = [m, h = m c (3), I_o (xx, xy, xz, yy, yz, zz)] about the body origin in the body
frame, then per dof its armature and viscous damping: theta_full (10 nb + 2 n,), as
MuJoCo's `mj_inverse` sees them.

With J_b the body Jacobian (6, n), V_b = J_b qd, the regressor of

    tau = H(q) a + C(q, qd) v + D qd + g(q)

for the *Christoffel-consistent* C (the one of the Lagrangian, with H_dot = C + C^T) is
the factorisation of Echeandia & Wensing (2021, "Numerical methods to compute the Coriolis
matrix and Christoffel symbols for rigid-body systems", J. Comput. Nonlinear Dynam. 16):

    f_b = I_b (J_b a + J_dot_b v - a_grav) + B_b(V_b) J_b v,
    B(V) W = 1/2 [ V x* (I W) - I (V x W) + W x* (I V) ],       tau_j = sum_{b >= j} S_j . f_b,

each term linear in pi_b through the body regressor of Atkeson, An & Hollerbach (1986),
``I x = K(x) pi``. With v = qd it is the recursive Newton-Euler algorithm. The
acceleration-free split used by the filters is exact from the same quantities:
Y1 pi = H qd (the joint-space momentum) and Y2 pi = -dT/dq + g + D qd, with
dT/dq_j = sum_{b >= j} (I_b V_b) . (V_{body(j)} x S_j).

Tests: `tests/test_arm.py` checks every output against MuJoCo's C engine (`mj_inverse`,
`mj_fullM`, `mj_rne`) and the Christoffel C against the Lagrangian oracle in `arm.py`.
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True, eq=False)
class Tree:
    """Static kinematic tree (numpy, hashed by identity: build once per model).

    nb bodies (MuJoCo bodies 1..nbody-1), n dofs (one hinge or slide joint per body at
    most). parent: (nb,) parent body index, -1 for the world; body_pos (nb, 3), body_rot
    (nb, 3, 3); jnt_type: (nb,) 0 none, 1 hinge, 2 slide; jnt_axis, jnt_pos (nb, 3) in the
    body frame; dof_body: (n,) the body of each dof; anc: (nb, n) 1 where dof j's body is
    body b or one of its ancestors; gravity (3,) world.
    """

    parent: tuple
    body_pos: np.ndarray
    body_rot: np.ndarray
    jnt_type: tuple
    jnt_dof: tuple
    jnt_axis: np.ndarray
    jnt_pos: np.ndarray
    dof_body: np.ndarray
    anc: np.ndarray
    gravity: np.ndarray

    @property
    def nb(self) -> int:
        return len(self.parent)

    @property
    def n(self) -> int:
        return len(self.dof_body)

    @staticmethod
    def make(parent, body_pos, body_rot, jnt_type, jnt_dof, jnt_axis, jnt_pos, gravity) -> "Tree":
        nb = len(parent)
        dofs = [d for d in jnt_dof if d >= 0]
        n = len(dofs)
        dof_body = np.zeros(n, dtype=np.int64)
        for b, d in enumerate(jnt_dof):
            if d >= 0:
                dof_body[d] = b
        anc = np.zeros((nb, n))
        for b in range(nb):
            c = b
            while c >= 0:
                if jnt_dof[c] >= 0:
                    anc[b, jnt_dof[c]] = 1.0
                c = parent[c]
        return Tree(tuple(int(p) for p in parent), np.asarray(body_pos, float), np.asarray(body_rot, float),
                    tuple(int(t) for t in jnt_type), tuple(int(d) for d in jnt_dof),
                    np.asarray(jnt_axis, float), np.asarray(jnt_pos, float), dof_body, anc,
                    np.asarray(gravity, float))


# ----------------------------------------------------------------------------- small algebra
def skew(x):
    """(..., 3) -> (..., 3, 3) with skew(x) @ y = x x y."""
    z = jnp.zeros_like(x[..., 0])
    return jnp.stack([jnp.stack([z, -x[..., 2], x[..., 1]], -1),
                      jnp.stack([x[..., 2], z, -x[..., 0]], -1),
                      jnp.stack([-x[..., 1], x[..., 0], z], -1)], -2)


def _mm(A, B):
    """A @ B for small stacked matrices. They stay library dots: written as fused
    broadcast-and-sum loops, these 3x3 products made the regressor slower, not faster."""
    return A @ B


def _rodrigues(axis, angle):
    K = skew(jnp.asarray(axis, angle.dtype))
    return jnp.eye(3, dtype=angle.dtype) + jnp.sin(angle) * K + (1.0 - jnp.cos(angle)) * _mm(K, K)


def cross_motion(V, W):
    """V x W for spatial motion vectors (..., 6)."""
    w, v = V[..., :3], V[..., 3:]
    w2, v2 = W[..., :3], W[..., 3:]
    return jnp.concatenate([jnp.cross(w, w2), jnp.cross(w, v2) + jnp.cross(v, w2)], -1)


def cross_force_mat(V, F):
    """V x* F for a motion vector V (..., 6) and force columns F (..., 6, k)."""
    w, v = V[..., :3], V[..., 3:]
    Sw, Sv = skew(w), skew(v)
    n, f = F[..., :3, :], F[..., 3:, :]
    return jnp.concatenate([_mm(Sw, n) + _mm(Sv, f), _mm(Sw, f)], -2)


def body_regressor(x):
    """K(x) (..., 6, 10) with I x = K(x) pi for the spatial inertia I of
    pi = [m, h (3), Ixx, Ixy, Ixz, Iyy, Iyz, Izz] about the frame origin (Atkeson et al. 1986):
    I [w; u] = [I_o w + h x u; m u - h x w]."""
    w, u = x[..., :3], x[..., 3:]
    z = jnp.zeros_like(w[..., 0])
    L = jnp.stack([jnp.stack([w[..., 0], w[..., 1], w[..., 2], z, z, z], -1),
                   jnp.stack([z, w[..., 0], z, w[..., 1], w[..., 2], z], -1),
                   jnp.stack([z, z, w[..., 0], z, w[..., 1], w[..., 2]], -1)], -2)
    top = jnp.concatenate([jnp.zeros_like(u)[..., None], -skew(u), L], -1)
    bot = jnp.concatenate([u[..., None], skew(w), jnp.zeros(u.shape[:-1] + (3, 6), u.dtype)], -1)
    return jnp.concatenate([top, bot], -2)


def spatial_inertia(pi):
    """(..., 10) -> (..., 6, 6) about the frame origin: [[I_o, skew(h)], [-skew(h), m 1]]."""
    m, h, I = pi[..., 0], pi[..., 1:4], pi[..., 4:10]
    Io = jnp.stack([jnp.stack([I[..., 0], I[..., 1], I[..., 2]], -1),
                    jnp.stack([I[..., 1], I[..., 3], I[..., 4]], -1),
                    jnp.stack([I[..., 2], I[..., 4], I[..., 5]], -1)], -2)
    H = skew(h)
    eye = jnp.eye(3, dtype=pi.dtype) * m[..., None, None]
    return jnp.concatenate([jnp.concatenate([Io, H], -1), jnp.concatenate([-H, eye], -1)], -2)


# ----------------------------------------------------------------------------- kinematics
def _local_coefficients(tree: Tree):
    """Numpy constants of the joint transforms, for all bodies at once: the pose of body b
    in its parent's frame is R = A0 + sin(q) A1 + (1 - cos q) A2, o = p0 + sin(q) p1 +
    (1 - cos q) p2 + q p3 with q its joint coordinate (Rodrigues for a hinge about axis k
    through anchor c: R = Rb (1 + sin K + (1 - cos) K^2), o = pos - Rb (sin K + (1 - cos) K^2) c;
    a slide: o = pos + q Rb k)."""
    nb = tree.nb
    A = np.zeros((3, nb, 3, 3))
    P = np.zeros((4, nb, 3))
    for b in range(nb):
        Rb, pos = tree.body_rot[b], tree.body_pos[b]
        A[0, b], P[0, b] = Rb, pos
        k, c = tree.jnt_axis[b], tree.jnt_pos[b]
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        if tree.jnt_type[b] == 1:
            A[1, b], A[2, b] = Rb @ K, Rb @ K @ K
            P[1, b], P[2, b] = -Rb @ K @ c, -Rb @ K @ K @ c
        elif tree.jnt_type[b] == 2:
            P[3, b] = Rb @ k
    return A, P


class Kinematics:
    """World poses (R (nb, 3, 3), o (nb, 3)) and world joint screws S (n, 6) at q.

    The joint transforms of all bodies are one fused elementwise expression in sin q, cos q
    (`_local_coefficients`); the chain is one 4x4 product per body."""

    def __init__(self, tree: Tree, q):
        dt = q.dtype
        nb = tree.nb
        A, Pc = (jnp.asarray(x, dt) for x in _local_coefficients(tree))
        jd = np.asarray(tree.jnt_dof)
        qb = jnp.where(jnp.asarray(jd >= 0), jnp.concatenate([q, jnp.zeros(1, dt)])[np.where(jd >= 0, jd, tree.n)], 0.0)
        sn, cs = jnp.sin(qb), 1.0 - jnp.cos(qb)
        Rl = A[0] + sn[:, None, None] * A[1] + cs[:, None, None] * A[2]
        ol = Pc[0] + sn[:, None] * Pc[1] + cs[:, None] * Pc[2] + qb[:, None] * Pc[3]
        Tl = jnp.concatenate([jnp.concatenate([Rl, ol[:, :, None]], -1),
                              jnp.broadcast_to(jnp.asarray([0.0, 0.0, 0.0, 1.0], dt), (nb, 1, 4))], -2)
        T = []
        for b in range(nb):
            p = tree.parent[b]
            T.append(Tl[b] if p < 0 else T[p] @ Tl[b])
        T = jnp.stack(T)
        self.R, self.o = T[:, :3, :3], T[:, :3, 3]
        db = np.asarray(tree.dof_body)
        hinge = jnp.asarray([tree.jnt_type[b] == 1 for b in db], dt)[:, None]
        ax = jnp.asarray(tree.jnt_axis[db], dt)
        wp = _mm(self.R[db], jnp.stack([ax, jnp.asarray(tree.jnt_pos[db], dt)], -1))  # (n, 3, 2)
        w, Pw = wp[..., 0], self.o[db] + wp[..., 1]
        self.S = jnp.concatenate([hinge * w, hinge * jnp.cross(Pw, w) + (1.0 - hinge) * w], -1)
        self.anc = jnp.asarray(tree.anc, dt)
        self.tree = tree

    def to_body(self, X):
        """World motion vectors (..., nb, 6) (one per body, any leading batch) -> body
        coordinates (..., nb, 6): one batched product for the whole stack."""
        w, v = X[..., :3], X[..., 3:]
        wv = jnp.stack([w, v - jnp.cross(self.o, w)], -2)  # (..., nb, 2, 3)
        return jnp.einsum("bji,...bkj->...bki", self.R, wv).reshape(X.shape)

    def force_to_world(self, F):
        """Body force columns (nb, 6, k) -> world (nb, 6, k): [R n + o x R f; R f]."""
        k = F.shape[-1]
        RF = _mm(self.R, jnp.concatenate([F[:, :3, :], F[:, 3:, :]], -1))  # (nb, 3, 2k): [R n, R f]
        Rn, Rf = RF[..., :k], RF[..., k:]
        return jnp.concatenate([Rn + jnp.cross(self.o[:, :, None], Rf, axisa=1, axisb=1, axisc=1), Rf], -2)

    def body_velocity(self, x):
        """World spatial velocities (..., nb, 6) of the bodies for joint rates x (..., n)."""
        return jnp.einsum("bj,...jc->...bc", self.anc, self.S * x[..., :, None])

    def dof_velocity(self, V):
        """(n, 6): the velocity of each dof's own body."""
        return V[np.asarray(self.tree.dof_body)]

    def gravity_acc(self, dt):
        """World base acceleration -a_grav (6,) of the gravity trick."""
        return jnp.concatenate([jnp.zeros(3, dt), -jnp.asarray(self.tree.gravity, dt)])

    def project(self, Fw):
        """tau regressor blocks (n, nb, k) = anc[b, j] S_j . Fw_b for world force columns (nb, 6, k)."""
        return jnp.einsum("bj,jc,bck->jbk", self.anc, self.S, Fw)


def _flatten(tree: Tree, blocks, extra):
    """(n, nb, 10) body blocks and (n, 2n) armature/damping columns -> (n, 10 nb + 2 n)."""
    n = tree.n
    return jnp.concatenate([blocks.reshape(n, tree.nb * 10), extra], -1)


def regressors(tree: Tree, q, qd, v, a, split: bool = True):
    """(Y, Y1, Y2) over theta_full, each (n, 10 nb + 2 n):

    Y  theta = H a + C(q, qd) v + D qd + g   (Christoffel C; with v = qd MuJoCo's qfrc_inverse),
    Y1 theta = H qd,   Y2 theta = -dT/dq + D qd + g  (= -C^T qd + D qd + g),
    so that Y(q, qd, qd, qdd) = d/dt Y1 + Y2. With split=False returns (Y, None, None).
    """
    dt = q.dtype
    kin = Kinematics(tree, q)
    S = kin.S
    n = tree.n
    VW = kin.body_velocity(jnp.stack([qd, v]))  # (2, nb, 6): body velocities for qd and v
    V, W = VW[0], VW[1]
    cj = cross_motion(kin.dof_velocity(V), S)  # S_dot_j = V_body(j) x S_j
    g0 = kin.gravity_acc(dt)
    A = g0[None, :] + kin.anc @ (S * a[:, None] + cj * v[:, None])
    # every world-to-body transform in one batched product: V, W, A (and gravity for Y2)
    X = jnp.stack([V, W, A] + ([jnp.broadcast_to(g0, V.shape)] if split else []))
    Xb = kin.to_body(X)
    Vb, Wb = Xb[0], Xb[1]
    Xb = Xb.at[2].add(-0.5 * cross_motion(Vb, Wb))
    K = body_regressor(Xb)  # (3|4, nb, 6, 10): K(Vb), K(Wb), K(Ab - Vb x Wb / 2)[, K(g_b)]
    KV, KW = K[0], K[1]
    Fb = K[2] + 0.5 * cross_force_mat(jnp.stack([Vb, Wb]), jnp.stack([KW, KV])).sum(0)
    eye = jnp.eye(n, dtype=dt)
    # one body-to-world transform and one projection for all column sets
    Fw = kin.force_to_world(jnp.concatenate([Fb, KV, K[3]] if split else [Fb], -1))  # (nb, 6, 10 c)
    blocks = kin.project(Fw)  # (n, nb, 10 c)
    Y = _flatten(tree, blocks[..., :10], jnp.concatenate([eye * a, eye * qd], -1))
    if not split:
        return Y, None, None
    Mw = Fw[..., 10:20]  # momentum regressor, world
    Y1 = _flatten(tree, blocks[..., 10:20], jnp.concatenate([eye * qd, jnp.zeros_like(eye)], -1))
    blocks2 = blocks[..., 20:30] - jnp.einsum("bj,jc,bck->jbk", kin.anc, cj, Mw)
    Y2 = _flatten(tree, blocks2, jnp.concatenate([jnp.zeros_like(eye), eye * qd], -1))
    return Y, Y1, Y2


def _unpack(tree: Tree, theta_full):
    nb, n = tree.nb, tree.n
    return theta_full[: 10 * nb].reshape(nb, 10), theta_full[10 * nb: 10 * nb + n], theta_full[10 * nb + n:]


def mass_matrix(tree: Tree, theta_full, q):
    """H(q) (n, n) = sum_b J_b^T I_b J_b + diag(armature) (composite form of CRBA)."""
    kin = Kinematics(tree, q)
    pi, arma, _ = _unpack(tree, theta_full)
    I = spatial_inertia(pi)  # (nb, 6, 6) body frame
    # J_b in body coordinates: (nb, n, 6) = anc[b, j] X_b S_j
    Sb = jnp.swapaxes(kin.to_body(jnp.broadcast_to(kin.S[:, None, :], (tree.n, tree.nb, 6))), 0, 1)
    Jb = Sb * kin.anc[:, :, None]
    return jnp.einsum("bjc,bcd,bkd->jk", Jb, I, Jb) + jnp.diag(arma)


def bias(tree: Tree, theta_full, q, qd):
    """C(q, qd) qd + D qd + g(q) (n,) by the recursive Newton-Euler algorithm."""
    kin = Kinematics(tree, q)
    pi, _, damp = _unpack(tree, theta_full)
    I = spatial_inertia(pi)
    V = kin.body_velocity(qd)
    cj = cross_motion(kin.dof_velocity(V), kin.S)
    A = kin.gravity_acc(q.dtype)[None, :] + kin.anc @ (cj * qd[:, None])
    Vb, Ab = kin.to_body(V), kin.to_body(A)
    IV = jnp.einsum("bij,bj->bi", I, Vb)
    f = jnp.einsum("bij,bj->bi", I, Ab) + cross_force_mat(Vb, IV[..., None])[..., 0]
    fw = kin.force_to_world(f[..., None])
    return kin.project(fw)[..., 0].sum(1) + damp * qd


def inverse_dynamics(tree: Tree, theta_full, q, qd, a):
    """H a + C qd + D qd + g (n,): RNEA, MuJoCo's qfrc_inverse."""
    return bias(tree, theta_full, q, qd) + mass_matrix(tree, theta_full, q) @ a
