"""Recovery after a bound is crossed (ppf.recovery, docs/method.md §12.21)."""
import jax.numpy as jnp
import numpy as np

from ncptc_jax.app.api import run_metrics, simulate
from ncptc_jax.laws import ppf

from helpers import short_config


def _pp():
    f = lambda v: jnp.asarray(v, jnp.float64)
    return ppf.PPFParams(chi0=f([0.5, 0.1]), chi_inf=f([0.02, 0.02]), l=f([1.5, 1.5]), T=f([0.9, 0.9]),
                         vartheta=f([0.2, 0.2]), t0=f([0.0, 0.0]))


def test_reinit_restarts_only_the_joint_outside():
    p = _pp()
    d_lo, d_hi = jnp.asarray([-0.2, -1.0]), jnp.asarray([1.0, 0.2])
    t = 2.0  # after T: chi = chi_inf = 0.02, bounds (-0.004, 0.02) and (-0.02, 0.004)
    e = jnp.asarray([0.01, 0.015])  # joint 0 inside, joint 1 above its 0.004 bound
    new, reset = ppf.reinit_outside(p, d_lo, d_hi, t, e, 0.5)
    assert reset.tolist() == [False, True]
    np.testing.assert_allclose(new.chi0, [0.5, 0.015 / (0.5 * 0.2)])
    np.testing.assert_allclose(new.t0, [0.0, 2.0])
    c, _ = ppf.chi(new, t)
    np.testing.assert_allclose(e[1] / c[1], 0.5 * d_hi[1])  # the error starts at half its new bound
    c_late, cd_late = ppf.chi(new, t + 1.0)  # after the new predefined time: the configured band again
    np.testing.assert_allclose(c_late, p.chi_inf)
    assert np.all(cd_late == 0)
    # a non-finite error never resets; an error below its side is measured on that side
    new, reset = ppf.reinit_outside(p, d_lo, d_hi, t, jnp.asarray([jnp.nan, -0.03]), 0.5)
    assert reset.tolist() == [False, True]
    np.testing.assert_allclose(new.chi0[1], 0.03 / 0.5)


def test_error_pushed_out_of_a_bound_comes_back_and_stays():
    """Case 1 with e(0) = (0.45, -0.02) (90 % of joint 1's bound): the coupling transient
    pushes joint 2 out. The paper's policy never brings it back; 'reinit' does, within the
    predefined time of the restarted function, and it stays inside to the end."""
    out = {}
    for rec in ("none", "reinit"):
        cfg = short_config(horizon=2.0, **{"initial.e0": [0.45, -0.02], "ppf.recovery": rec})
        b, tr, _ = simulate(cfg)
        out[rec] = run_metrics(cfg, b, tr)
    assert out["none"]["ppb_violations"] > 1500 and out["none"]["ppb_reentered"] is False
    r = out["reinit"]
    assert r["ppb_violations"] > 0 and r["ppb_reentered"] is True
    assert r["ppb_reentry_time"] < 1.0 + 1e-9
    assert r["ppb_violations"] < 0.3 * out["none"]["ppb_violations"]


def test_reinit_changes_nothing_on_a_run_that_stays_inside():
    a = simulate(short_config(horizon=0.4, **{"ppf.recovery": "none"}))[1]
    b = simulate(short_config(horizon=0.4, **{"ppf.recovery": "reinit"}))[1]
    np.testing.assert_array_equal(a.record.q, b.record.q)
    assert int(a.metrics.violations) == 0
