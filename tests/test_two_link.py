"""The closed-form 2-link arm against MuJoCo's C engine (mj_fullM, mj_rne, mj_inverse)."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ncptc_jax.laws import learning
from ncptc_jax.laws import references
from ncptc_jax.models import two_link

PHYS = two_link.TwoLinkPhysical(1.0, 0.5, 0.5, 0.5, 0.25, 0.25, 0.0208333, 0.0104167, 0.2, 0.1)
TOL = 1e-10


def _mj():
    m = mujoco.MjModel.from_xml_string(two_link.mjcf(PHYS))
    return m, mujoco.MjData(m)


def test_against_mujoco_mass_matrix_and_bias():
    m, d = _mj()
    th = two_link.theta_from_physical(PHYS)
    rng = np.random.default_rng(0)
    for _ in range(50):
        q, qd = rng.uniform(-3, 3, 2), rng.uniform(-5, 5, 2)
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(m, d)
        M = np.zeros((2, 2))
        mujoco.mj_fullM(m, d, M)
        np.testing.assert_allclose(two_link.mass_matrix(th, q), M, atol=TOL)
        # qfrc_bias = C qd + g (MuJoCo keeps damping in qfrc_passive)
        np.testing.assert_allclose(two_link.coriolis_matrix(th, q, qd) @ qd + two_link.gravity(th, q), d.qfrc_bias, atol=TOL)
        res = np.zeros(2)
        mujoco.mj_rne(m, d, 0, res)
        np.testing.assert_allclose(two_link.coriolis_matrix(th, q, qd) @ qd + two_link.gravity(th, q), res, atol=TOL)
        a = rng.uniform(-10, 10, 2)
        d.qacc[:] = a
        mujoco.mj_inverse(m, d)
        np.testing.assert_allclose(two_link.regressor(q, qd, qd, a) @ th, d.qfrc_inverse, atol=TOL)


def test_regressor_matches_closed_form():
    th = jnp.asarray(two_link.theta_from_physical(PHYS))
    rng = np.random.default_rng(1)
    for _ in range(20):
        q, qd, v, a = (jnp.asarray(rng.normal(size=2)) for _ in range(4))
        lhs = two_link.regressor(q, qd, v, a) @ th
        rhs = two_link.mass_matrix(th, q) @ a + two_link.coriolis_matrix(th, q, qd) @ v + th[5:] * qd + two_link.gravity(th, q)
        np.testing.assert_allclose(lhs, rhs, atol=1e-12)


def test_skew_symmetry():
    th = jnp.asarray(two_link.theta_from_physical(PHYS))
    q, qd = jnp.array([0.3, -0.7]), jnp.array([1.1, -0.4])
    Hdot = jax.jvp(lambda qq: two_link.mass_matrix(th, qq), (q,), (qd,))[1]
    N = Hdot - 2 * two_link.coriolis_matrix(th, q, qd)
    np.testing.assert_allclose(N, -N.T, atol=1e-12)


def test_split_regressor_identity():
    """Y(q,qd,qd,qdd) theta = d/dt [Y1 theta] + Y2 theta along any motion."""
    arm = two_link.TwoLinkArm()
    th = jnp.asarray(two_link.theta_from_physical(PHYS))
    q_fn = lambda t: jnp.array([jnp.sin(2 * t), 0.5 * jnp.cos(3 * t)])
    for t in [0.1, 0.7, 1.9]:
        t = jnp.asarray(t)
        q, qd, qdd = references.derivatives(references.SinesReference(jnp.zeros(2), jnp.array([[1.0, 0.0], [0.0, 0.5]]),
                                                    jnp.array([2.0, 3.0]), jnp.array([[0.0, 0.0], [0.0, np.pi / 2]])), t)
        Y1, Y2 = learning.split_regressor(arm, q, qd)
        np.testing.assert_allclose(Y1 @ th, two_link.mass_matrix(th, q) @ qd, atol=1e-12)
        y1dot = jax.jvp(lambda tt: learning.split_regressor(arm, *references.derivatives(
            references.SinesReference(jnp.zeros(2), jnp.array([[1.0, 0.0], [0.0, 0.5]]), jnp.array([2.0, 3.0]),
                             jnp.array([[0.0, 0.0], [0.0, np.pi / 2]])), tt)[:2])[0] @ th, (t,), (jnp.ones_like(t),))[1]
        np.testing.assert_allclose(y1dot + Y2 @ th, two_link.regressor(q, qd, qd, qdd) @ th, atol=1e-10)
    del q_fn


def test_ik_roundtrip():
    ref = references.CircleReference(jnp.array([0.5, 0.3]), jnp.asarray(0.15), jnp.asarray(1.5), jnp.asarray(0.0),
                            jnp.asarray(0.5), jnp.asarray(0.5), jnp.asarray(1.0))
    for t in np.linspace(0, 5, 11):
        q = ref.position(jnp.asarray(t))
        np.testing.assert_allclose(references.two_link_fk(q, 0.5, 0.5), ref.cartesian(jnp.asarray(t)), atol=1e-12)


def test_mjx_payload_scaling_matches_theta_scaling():
    """plants.scale_payload on the mjx.Model (masses, inertias, damping x s) is the same plant
    as the closed form with theta x s: inverse dynamics (with damping) agree."""
    from mujoco import mjx

    from ncptc_jax.models import plants

    m, _ = _mj()
    mx = mjx.put_model(m, impl="jax")
    th = two_link.theta_from_physical(PHYS)
    rng = np.random.default_rng(3)
    for s in (0.8, 1.25):
        ms = plants.scale_payload(mx, s)
        for _ in range(5):
            q, qd, a = rng.uniform(-3, 3, 2), rng.uniform(-5, 5, 2), rng.uniform(-10, 10, 2)
            d = mjx.make_data(ms).replace(qpos=jnp.asarray(q), qvel=jnp.asarray(qd), qacc=jnp.asarray(a))
            d = mjx.inverse(ms, d)
            np.testing.assert_allclose(two_link.regressor(q, qd, qd, a) @ (th * s), d.qfrc_inverse, atol=1e-9)
    np.testing.assert_allclose(plants.scale_payload(jnp.asarray(th), 1.25), th * 1.25)
