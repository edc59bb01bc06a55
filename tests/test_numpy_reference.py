import numpy as np

from ncptc_jax.app.api import simulate

from helpers import short_config
from oracles import numpy_ref


def test_numpy_reference_reproduces_the_jax_trajectory():
    cfg = short_config(horizon=0.4, **{"run.dtype": "float64"})
    b, tr, _ = simulate(cfg)
    g, ref = numpy_ref.gains_from_built(b)
    out = numpy_ref.run(g, b.theta, np.asarray(b.params.q0), np.asarray(b.params.qd0), ref, cfg["run"]["dt"], 400)
    np.testing.assert_allclose(out["q"], tr.record.q, atol=1e-6)
    np.testing.assert_allclose(out["tau"], tr.record.tau, atol=1e-3, rtol=1e-4)
    np.testing.assert_allclose(out["theta_hat"], tr.record.theta_hat, atol=1e-4, rtol=1e-4)
