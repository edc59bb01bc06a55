"""MJCF arms: the derived regressor against MuJoCo's C engine, for every shipped model."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from ncptc_jax.models import arm
from ncptc_jax.laws import learning
from helpers import mujoco_reference

MODELS = ["two_link", "vp6242", "panda"]
TOL = 1e-9


def test_skew_symmetry_of_christoffel_form():
    a = arm.load_arm("vp6242")
    th = jnp.asarray(a.theta_base)
    rng = np.random.default_rng(1)
    q, qd = jnp.asarray(rng.normal(size=6)), jnp.asarray(rng.normal(size=6))
    z = jnp.zeros(6)
    C = jax.jacfwd(lambda v: a.regressor(q, qd, v, z) @ th)(z)  # Y(q, qd, v, 0) theta = C v + D qd + g
    Hdot = jax.jvp(lambda qq: a.mass_matrix(th, qq), (q,), (qd,))[1]
    N = Hdot - 2 * C
    np.testing.assert_allclose(N, -N.T, atol=1e-10)


def test_base_parameters_reproduce_full_torques():
    a = arm.load_arm("panda")
    rng = np.random.default_rng(2)
    for _ in range(5):
        args = [jnp.asarray(rng.normal(size=a.n)) for _ in range(4)]
        np.testing.assert_allclose(a.regressor(*args) @ a.theta_base, a.full_regressor(*args) @ a.theta_full,
                                   atol=1e-9)
    assert a.m < a.m_full


def test_generic_split_matches_arm_split():
    a = arm.load_arm("two_link")

    class Generic:
        n, m = a.n, a.m
        regressor = staticmethod(a.regressor)

    q, qd = jnp.array([0.3, -1.1]), jnp.array([0.7, 0.2])
    for x, y in zip(learning.split_regressor(Generic(), q, qd), a.split_regressor(q, qd)):
        np.testing.assert_allclose(x, y, atol=1e-12)


def test_unknown_model_is_a_clear_error():
    with pytest.raises(FileNotFoundError, match="shipped models"):
        arm.load_arm("no_such_arm")


SLIDER_XML = """<mujoco><option gravity="0 0 -9.81"/><worldbody>
<body name="cart"><joint name="s" type="slide" axis="1 0 0" damping="0.3" armature="0.05"/>
<inertial pos="0.1 0 0" mass="2" diaginertia="0.01 0.02 0.03"/>
<body name="pole" pos="0 0 0.1"><joint name="h" type="hinge" axis="0 1 0" damping="0.1"/>
<inertial pos="0 0 0.3" quat="0.9 0.1 0.2 0.3" mass="0.5" diaginertia="0.004 0.005 0.002"/>
</body></body></worldbody></mujoco>"""


@pytest.mark.parametrize("source", ["vp6242", SLIDER_XML])
def test_public_arm_from_mjcf_against_mj_inverse(source):
    import ncptc_jax

    arm = ncptc_jax.arm_from_mjcf(source)
    assert arm.theta_full.shape == (arm.m_full,) and arm.theta_base.shape == (arm.r,) and arm.r < arm.m_full
    assert len(arm.full_names) == arm.m_full and arm.m_full == 10 * arm.n + 2 * arm.n
    m = mujoco.MjModel.from_xml_string(arm.controller_arm.xml)
    d = mujoco.MjData(m)
    # the model's own numbers: masses and damping read back, not recomputed
    np.testing.assert_allclose(arm.theta_full[[10 * b for b in range(arm.n)]], m.body_mass[1:])
    np.testing.assert_allclose(arm.theta_full[-arm.n:], m.dof_damping)
    rng = np.random.default_rng(5)
    Y, Yb = jax.jit(arm.full_regressor), jax.jit(arm.base_regressor)
    for _ in range(6):
        q, qd, acc = (rng.uniform(-2, 2, arm.n) for _ in range(3))
        d.qpos[:], d.qvel[:], d.qacc[:] = q, qd, acc
        mujoco.mj_inverse(m, d)
        args = tuple(jnp.asarray(x) for x in (q, qd, qd, acc))
        assert Y(*args).shape == (arm.n, arm.m_full) and Yb(*args).shape == (arm.n, arm.r)
        np.testing.assert_allclose(Y(*args) @ arm.theta_full, d.qfrc_inverse, atol=TOL)
        np.testing.assert_allclose(Yb(*args) @ arm.theta_base, d.qfrc_inverse, atol=TOL)
        M = np.zeros((arm.n, arm.n))
        mujoco.mj_fullM(m, d, M)
        np.testing.assert_allclose(arm.mass_matrix(jnp.asarray(q)), M, atol=TOL)


def test_panda_config_nominal_inertia_is_sampled_data_stable():
    """README claim: the shipped Panda Lambda keeps eig(H^-1 Lambda) <= 1.24 over 200 random
    poses within 0.7 rad of the offset pose, so dt (kappa_cap/dt + k0) eig <= 2 (stable)."""
    import tomllib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    cfg = tomllib.loads((root / "configs" / "panda_tracking.toml").read_text())
    lam = np.asarray(cfg["controller"]["Lambda"])
    q0 = np.asarray(cfg["reference"]["offset"])
    m = mujoco.MjModel.from_xml_path(str(root / "ncptc_jax" / "models" / "panda.xml"))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(200):
        d.qpos[:] = q0 + rng.uniform(-0.7, 0.7, 7)
        mujoco.mj_forward(m, d)
        M = np.zeros((7, 7))
        mujoco.mj_fullM(m, d, M)
        worst = max(worst, np.linalg.eigvals(np.linalg.solve(M, np.diag(lam))).real.max())
    gain = cfg["nclptc"]["kappa_cap"] + cfg["run"]["dt"] * cfg["nclptc"]["k0"]
    assert worst <= 1.25 and gain * worst < 2.0


# ----------------------------------------------------------------------------- recursive dynamics
# Inline models that exercise what the shipped arms do not: off-diagonal inertias
# (fullinertia), rotated bodies and joints on tilted axes, anchors away from the body origin,
# armature, damping, a slide joint in the middle of the chain and a branching tree.
TREE_XML = """<mujoco><option gravity="0.3 -0.2 -9.81"/><worldbody>
<body name="b1" pos="0.1 0.2 0.3" quat="0.9 0.1 -0.3 0.2">
  <joint name="j1" type="hinge" axis="0.2 0.3 1" pos="0.05 -0.02 0.01" damping="0.2" armature="0.03"/>
  <inertial pos="0.1 0.02 -0.03" mass="1.7" fullinertia="0.03 0.02 0.025 0.004 -0.003 0.002"/>
  <body name="b2" pos="0.3 0 0.05" quat="0.7 0.7 0 0">
    <joint name="s2" type="slide" axis="1 0.2 -0.1" damping="0.5" armature="0.1"/>
    <inertial pos="0.0 0.05 0.1" quat="0.8 0.2 0.5 0.1" mass="0.8" diaginertia="0.01 0.012 0.006"/>
    <body name="b3" pos="0 0.1 0.2" euler="0.3 -0.4 0.8">
      <joint name="j3" type="hinge" axis="1 0 0.5" pos="0 0 -0.05" armature="0.02"/>
      <inertial pos="0.02 -0.01 0.15" mass="0.6" fullinertia="0.008 0.009 0.004 0.001 0.0005 -0.0008"/>
    </body>
    <body name="b4" pos="0.1 -0.1 0" euler="-0.5 0.2 0.1">
      <joint name="j4" type="hinge" axis="0 1 0.3" damping="0.05"/>
      <inertial pos="0.05 0.05 0.0" mass="0.4" diaginertia="0.003 0.002 0.004"/>
      <body name="b5" pos="0.12 0 0.04">
        <inertial pos="0.01 0 0.02" mass="0.2" diaginertia="0.001 0.001 0.001"/>
      </body>
    </body>
  </body>
</body></worldbody></mujoco>"""


@pytest.mark.parametrize("source", [*MODELS, TREE_XML, SLIDER_XML])
def test_recursive_dynamics_against_mujoco_c(source):
    """Spatial-algebra regressor, split regressor, mass matrix (CRBA) and bias (RNEA)
    against MuJoCo's C engine at random states; the Christoffel regressor for v != qd and
    the split against the Lagrangian oracle (the first implementation)."""
    a = arm.load_arm(source)
    rng = np.random.default_rng(11)
    fY = jax.jit(a.full_regressor)
    fS = jax.jit(a.full_split_regressor)
    fL = jax.jit(a.lagrangian_full_regressor)
    fH = jax.jit(a.mass_matrix)
    fb = jax.jit(a.bias)
    fYb = jax.jit(a.regressor)
    th = jnp.asarray(a.theta_base)
    fHdot = jax.jit(lambda q, qd: jax.jvp(lambda qq: a.mass_matrix(th, qq), (q,), (qd,))[1])
    fLS = jax.jit(a.lagrangian_split_regressor)
    fSS = jax.jit(a.split_regressor)
    for _ in range(12):
        q, qd, v, acc = (rng.uniform(-2, 2, a.n) for _ in range(4))
        tau, M, bias = mujoco_reference(a.xml, q, qd, acc)
        Q, QD, V, ACC = (jnp.asarray(x) for x in (q, qd, v, acc))
        np.testing.assert_allclose(fY(Q, QD, QD, ACC) @ a.theta_full, tau, atol=1e-10)
        np.testing.assert_allclose(fYb(Q, QD, QD, ACC) @ th, tau, atol=1e-10)  # base parameters
        np.testing.assert_allclose(fH(th, Q), M, atol=1e-10)
        np.testing.assert_allclose(fb(th, Q, QD), bias, atol=1e-10)
        # v != qd: the Christoffel-consistent C, entry by entry against the Lagrangian form
        np.testing.assert_allclose(fY(Q, QD, V, ACC), fL(Q, QD, V, ACC), atol=1e-10)
        Y1, Y2 = fS(Q, QD)
        np.testing.assert_allclose(Y1 @ a.theta_full, M @ qd, atol=1e-10)
        Hdot = fHdot(Q, QD)
        np.testing.assert_allclose(Y2 @ a.theta_full, bias - np.asarray(Hdot) @ qd, atol=1e-9)
        b1, b2 = fLS(Q, QD)
        s1, s2 = fSS(Q, QD)
        np.testing.assert_allclose(s1, b1, atol=1e-10)
        np.testing.assert_allclose(s2, b2, atol=1e-10)


def test_tree_model_base_parameters_and_float32():
    """The branching model: base parameters reproduce the torques; float32 regressor within
    float32 rounding of MuJoCo's float64 torques."""
    a = arm.load_arm(TREE_XML)
    assert a.n == 4 and a.m < a.m_full
    rng = np.random.default_rng(12)
    for _ in range(4):
        q, qd, acc = (rng.uniform(-1.5, 1.5, a.n) for _ in range(3))
        tau, _, _ = mujoco_reference(a.xml, q, qd, acc)
        Y32 = a.regressor(*(jnp.asarray(x, jnp.float32) for x in (q, qd, qd, acc)))
        assert Y32.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(Y32, float) @ a.theta_base, tau, rtol=2e-4, atol=2e-4)


def test_six_joint_closed_loop_short_run():
    """A short NCLPTC run on the 6-joint arm (closed-form plant from the same MJCF, the
    recursions above; the MJX plant equals it to 1.8e-14 rad in float64): inside the bounds,
    finite, the estimate moving towards the base parameters."""
    import copy

    from ncptc_jax.app import config
    from ncptc_jax.app.api import run_metrics, simulate

    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    cfg = copy.deepcopy(config.load(root / "configs" / "vp6242_tracking.toml"))
    cfg["run"]["horizon"] = 0.3
    cfg["run"]["record_every"] = 10
    cfg["learning"]["T_e"] = 0.3
    cfg["plant"]["kind"] = "closed_form"
    b, traj, _ = simulate(cfg)
    met = run_metrics(cfg, b, traj)
    assert met["ppb_violations"] == 0 and not met["diverged"]
    err0 = np.linalg.norm(np.asarray(traj.record.theta_hat[0]) - b.theta) / np.linalg.norm(b.theta)
    assert met["param_error_final"] < 0.9 * err0


@pytest.mark.parametrize("source", [*MODELS, TREE_XML])
def test_forward_dynamics_against_mujoco_c(source):
    """The closed-form plant's qdd = H^-1 (tau - bias) (the unrolled Cholesky solve, n <= 8)
    against MuJoCo's C engine: mj_forward's qacc with tau applied as generalized forces."""
    from ncptc_jax.models import plants

    a = arm.load_arm(source)
    m = mujoco.MjModel.from_xml_string(a.xml)
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    d = mujoco.MjData(m)
    f = jax.jit(lambda q, qd, tau: plants.forward_dynamics(a, jnp.asarray(a.theta_base), q, qd, tau))
    rng = np.random.default_rng(5)
    for _ in range(8):
        q, qd, tau = rng.uniform(-2, 2, a.n), rng.uniform(-2, 2, a.n), rng.uniform(-5, 5, a.n)
        d.qpos[:], d.qvel[:], d.qfrc_applied[:], d.ctrl[:] = q, qd, tau, 0.0
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(f(q, qd, tau), d.qacc, rtol=1e-8, atol=1e-8)


def _primitives(jaxpr) -> set:
    out = set()
    for e in jaxpr.eqns:
        out.add(e.primitive.name)
        for v in e.params.values():
            inner = getattr(v, "jaxpr", v)
            inner = getattr(inner, "jaxpr", inner)
            if hasattr(inner, "eqns"):
                out |= _primitives(inner)
    return out


def test_spd_solve_against_numpy_and_its_gradient():
    """spd_solve against numpy's solve for n = 1..9 (9: the library-solve fallback), batched,
    in float64 and float32; up to 8 joints its program has no LAPACK call (no `lu`), at 9 it
    has; its gradient in A and b (for symmetric A) against central differences."""
    from ncptc_jax.models.plants import SPD_UNROLL_MAX_N, spd_solve

    for n, lapack in ((SPD_UNROLL_MAX_N, False), (SPD_UNROLL_MAX_N + 1, True)):
        prims = _primitives(jax.make_jaxpr(spd_solve)(jnp.eye(n), jnp.ones(n)).jaxpr)
        assert ("lu" in prims) == lapack, (n, sorted(prims))
    rng = np.random.default_rng(2)
    for n in range(1, SPD_UNROLL_MAX_N + 2):
        G = rng.normal(size=(3, n, n))
        A = G @ np.swapaxes(G, -1, -2) + n * np.eye(n)
        b = rng.normal(size=(3, n))
        ref = np.linalg.solve(A, b[..., None])[..., 0]
        np.testing.assert_allclose(jax.jit(spd_solve)(A, b), ref, rtol=1e-11, atol=1e-11)
        x32 = spd_solve(jnp.asarray(A, jnp.float32), jnp.asarray(b, jnp.float32))
        assert x32.dtype == jnp.float32
        np.testing.assert_allclose(x32, ref, rtol=2e-4, atol=2e-4)
    n = 4
    G = rng.normal(size=(n, n))
    A0, b0 = G @ G.T + n * np.eye(n), rng.normal(size=n)
    w = rng.normal(size=n)
    fun = lambda A, b: jnp.dot(w, spd_solve(0.5 * (A + A.T), b))
    gA, gb = jax.grad(fun, argnums=(0, 1))(jnp.asarray(A0), jnp.asarray(b0))
    h = 1e-6
    for (i, j) in [(0, 0), (1, 2), (3, 1)]:
        E = np.zeros((n, n))
        E[i, j] = h
        fd = (fun(A0 + E, b0) - fun(A0 - E, b0)) / (2 * h)
        np.testing.assert_allclose(gA[i, j], fd, rtol=1e-6, atol=1e-9)
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        np.testing.assert_allclose(gb[i], (fun(A0, b0 + e) - fun(A0, b0 - e)) / (2 * h), rtol=1e-6, atol=1e-9)
