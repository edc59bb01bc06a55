"""Exciting references (tune/excite.py, `ncptc excite`): the Fourier reference, the limit
projection, the excitation matrix against an independent filter of the full regressor, the
optimiser (limits at every iterate, level raised), the command and its configs."""
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ncptc_jax.app import build, config
from ncptc_jax.cli import main
from ncptc_jax.laws import references
from ncptc_jax.tune import excite

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]

SRC = {  # a small 2-link excitation problem: Case 2's arm, a 1 s window
    "run.horizon": 2.0, "learning.T_e": 1.0, "learning.t_d": 1.0, "learning.blocks": 10,
    "reference.kind": "sines", "reference.offset": [0.3, 1.5], "reference.freq": [1.0],
    "reference.amp": [[0.3], [0.3]], "reference.phases": [[0.0], [0.0]],
    "excite.harmonics": 3, "excite.base_freq": 1.0, "excite.sample_dt": 0.01, "excite.iters": 12,
}


def _cfg(**over):
    return config.load(ROOT / "configs" / "case2_tracking.toml", {**SRC, **over})


def test_fourier_reference_derivatives_are_the_closed_form():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(3, 4)), rng.normal(size=(3, 4))
    w = 2 * math.pi * 0.7
    ref = references.FourierReference(jnp.asarray([0.1, -0.2, 0.3]), jnp.asarray(a), jnp.asarray(b), jnp.asarray(w))
    t = np.array([0.0, 0.13, 1.7])
    p, pd, pdd = (np.asarray(x) for x in excite.fourier_profiles(jnp.asarray(a), jnp.asarray(b), w, jnp.asarray(t)))
    for k, tt in enumerate(t):
        q, qd, qdd = (np.asarray(x) for x in references.derivatives(ref, jnp.asarray(tt)))
        # the closed form written out by hand, harmonic by harmonic
        l = np.arange(1, 5)
        q_hand = np.array([0.1, -0.2, 0.3]) + ((a * np.sin(l * w * tt) - b * np.cos(l * w * tt)) / (l * w)).sum(1)
        np.testing.assert_allclose(q, q_hand, atol=1e-12)
        np.testing.assert_allclose(q, np.array([0.1, -0.2, 0.3]) + p[k], atol=1e-12)
        np.testing.assert_allclose(qd, pd[k], atol=1e-12)
        np.testing.assert_allclose(qdd, pdd[k], atol=1e-11)
    # periodic with period 2 pi / w
    q0 = np.asarray(ref.position(jnp.asarray(0.2)))
    np.testing.assert_allclose(np.asarray(ref.position(jnp.asarray(0.2 + 2 * math.pi / w))), q0, atol=1e-12)


def test_limit_scale_projects_into_the_limits():
    rng = np.random.default_rng(1)
    n, L = 3, 4
    a, b = 5 * rng.normal(size=(n, L)), 5 * rng.normal(size=(n, L))  # far outside
    w = 2 * math.pi * 0.5
    offset = np.array([0.0, 0.5, -0.2])
    lim = excite.Limits(offset - np.array([0.3, 0.5, 0.4]), offset + np.array([0.6, 0.2, 0.4]),
                        np.array([1.0, 2.0, 0.5]), np.array([4.0, 8.0, 3.0]))
    t = jnp.linspace(0.0, 2.0, 4000, endpoint=False)
    s = np.asarray(excite.limit_scale(jnp.asarray(a), jnp.asarray(b), w, t, jnp.asarray(offset), lim))
    assert np.all(s < 1) and np.all(s > 0)
    p, pd, pdd = (np.asarray(x) * s for x in excite.fourier_profiles(jnp.asarray(a), jnp.asarray(b), w, t))
    q = offset + p
    assert np.all(q >= lim.q_min - 1e-12) and np.all(q <= lim.q_max + 1e-12)
    assert np.all(np.abs(pd) <= lim.qd_max + 1e-12) and np.all(np.abs(pdd) <= lim.qdd_max + 1e-12)
    # each joint touches (at least) one of its limits: s is the largest scale, not just a safe one
    touch = np.stack([np.isclose(q.max(0), lim.q_max), np.isclose(q.min(0), lim.q_min),
                      np.isclose(np.abs(pd).max(0), lim.qd_max), np.isclose(np.abs(pdd).max(0), lim.qdd_max)])
    assert touch.any(axis=0).all()
    # coefficients already inside are left alone
    s_small = np.asarray(excite.limit_scale(jnp.asarray(a) * 1e-3, jnp.asarray(b) * 1e-3, w, t, jnp.asarray(offset), lim))
    np.testing.assert_array_equal(s_small, 1.0)


def test_excitation_matrix_against_a_filter_of_the_full_regressor():
    """W_f theta = tau_f: the filtered regressor the controller builds without acceleration
    (split regressor, first-order-hold filters) equals the full regressor Y(q, qd, qd, qdd)
    passed through the same first-order filter, here integrated independently (NumPy,
    exact exponential update on a grid 20 times finer)."""
    cfg = _cfg()
    with jax.enable_x64(True):
        pb = excite.problem(cfg)
        rng = np.random.default_rng(2)
        a, b = 0.5 * rng.normal(size=(2, 3)), 0.5 * rng.normal(size=(2, 3))
        ref = references.FourierReference(jnp.asarray(pb.offset), jnp.asarray(a), jnp.asarray(b), jnp.asarray(pb.w))
        dt, steps = 0.002, 500
        Th = np.asarray(excite.excitation_matrix(pb.arm, ref, pb.a_filter, dt, steps, 0))
        fine = 20
        tt = np.arange(steps * fine) * (dt / fine)
        q, qd, qdd = (np.asarray(x) for x in jax.vmap(lambda s: references.derivatives(ref, s))(jnp.asarray(tt)))
        Y = np.asarray(jax.vmap(lambda x, v, acc: pb.arm.regressor(x, v, v, acc))(jnp.asarray(q), jnp.asarray(qd),
                                                                                 jnp.asarray(qdd)))
    af, h = pb.a_filter, dt / fine
    c = 1 - math.exp(-af * h)
    Wf = np.zeros_like(Y[0])
    Th_ref = np.zeros((Y.shape[2], Y.shape[2]))
    for k in range(1, len(tt)):
        Wf = Wf + c * (0.5 * (Y[k - 1] + Y[k]) - Wf)
        if k % fine == 0:
            Th_ref += Wf.T @ Wf * dt
    assert np.linalg.norm(Th - Th_ref) / np.linalg.norm(Th_ref) < 5e-3
    lev, cond = excite.excitation_level(jnp.asarray(Th), jnp.asarray(pb.scale))
    lev_ref, cond_ref = excite.excitation_level(jnp.asarray(Th_ref), jnp.asarray(pb.scale))
    assert float(lev) > 0 and abs(float(lev) / float(lev_ref) - 1) < 0.05


def test_optimiser_keeps_limits_at_every_iterate_and_raises_the_level():
    cfg = _cfg()
    res = excite.optimise(cfg, progress=False, history=True)
    assert len(res["levels"]) == 13 and all(res["kept_every_iterate"]) and res["check"]["kept"]
    assert res["after"]["level"] == max(res["levels"])
    assert res["after"]["level"] > 1.25 * res["start"]["level"]
    assert res["after"]["level"] > 100 * res["before"]["level"]  # the configured single sine
    lim = res["limits"]
    assert np.all(np.asarray(res["check"]["qd_peak"]) <= np.asarray(lim["qd_max"]))
    assert np.all(np.asarray(res["check"]["qdd_peak"]) <= np.asarray(lim["qdd_max"]))
    assert np.all(np.asarray(res["check"]["q_min"]) >= np.asarray(lim["q_min"]))
    assert np.all(np.asarray(res["check"]["q_max"]) <= np.asarray(lim["q_max"]))
    # position limits: the configured offset -/+ q_span (no MJCF range on the closed-form arm)
    np.testing.assert_allclose(lim["q_min"], np.array([0.3, 1.5]) - 0.8)


def test_excite_command_writes_a_config_that_runs(tmp_path):
    src = tmp_path / "src.toml"
    raw = config.apply_overrides(config.read_raw(ROOT / "configs" / "case2_tracking.toml"),
                                 {**SRC, "excite.iters": 3})
    from ncptc_jax.app.io import to_toml

    src.write_text(to_toml(raw))
    assert main(["excite", str(src), "--out", str(tmp_path / "ex"), "--no-progress"]) == 0
    rep = json.loads((tmp_path / "ex" / "excitation.json").read_text())
    for k in ("before", "start", "after", "limits", "check", "a", "b", "tau_peak", "window"):
        assert k in rep
    assert rep["window"] == [0.0, 1.0]
    cfg = config.load(tmp_path / "ex" / "excited.toml")
    assert cfg["reference"]["kind"] == "fourier"
    np.testing.assert_allclose(cfg["reference"]["a"], rep["a"])
    # sigma: half the level reached along the optimised reference, 2 significant figures
    assert rep["sigma"]["value"] == excite.round_sig(excite.SIGMA_FRACTION * rep["after"]["level"])
    assert cfg["learning"]["sigma"] == rep["sigma"]["value"] and rep["sigma"]["source"].startswith("0.5 x")
    assert rep["warnings"] == [] and 0 < cfg["learning"]["sigma"] < rep["after"]["level"]
    b = build.build(cfg)
    q_d0 = np.asarray(references.derivatives(b.params.ref, jnp.asarray(0.0))[0])
    np.testing.assert_allclose(np.asarray(b.params.q0) - q_d0, cfg["initial"]["e0"], atol=1e-6)


@pytest.mark.parametrize("over, field", [
    ({"excite.offset": [0.1]}, "excite.offset"),
    ({"excite.q_min": [1.0, 1.0], "excite.q_max": [0.0, 2.0]}, "excite.q_min[0]"),
    ({"excite.qd_max": -1.0}, "excite.qd_max[0]"),
    ({"excite.harmonics": 0}, "excite.harmonics"),
    ({"reference.kind": "fourier", "reference.a": [[0.1, 0.2], [0.1, 0.2]], "reference.b": [[0.1], [0.1]]},
     "reference.b"),
    ({"reference.kind": "fourier", "reference.a": [[0.1, 0.2]], "reference.b": [[0.1, 0.2]]}, "reference.a"),
])
def test_bad_excitation_settings_name_the_field(over, field):
    with pytest.raises(config.ConfigError) as exc:
        _cfg(**over)
    assert exc.value.field == field


def test_offset_outside_the_limits_is_an_error():
    cfg = _cfg(**{"excite.q_min": [0.5, 0.0], "excite.q_max": [1.0, 2.0]})
    with pytest.raises(config.ConfigError) as exc:
        excite.problem(cfg)
    assert exc.value.field == "excite.offset[0]"


# ----------------------------------------------------------------------------- shipped configs
def _shipped(name):
    return config.load(ROOT / "configs" / "excitation" / f"{name}.toml")


@pytest.mark.parametrize("name", ["two_link", "vp6242", "panda"])
def test_shipped_excitation_configs_keep_their_limits(name):
    cfg = _shipped(name)
    assert cfg["reference"]["kind"] == "fourier"
    assert cfg["plant"]["kind"] == ("closed_form" if name == "two_link" else "mjx")
    with jax.enable_x64(True):
        pb = excite.problem(cfg)
        np.testing.assert_allclose(pb.offset, cfg["reference"]["offset"])
        chk = excite.check_limits(pb, cfg["reference"]["a"], cfg["reference"]["b"])
    assert chk["kept"], chk


def test_shipped_vp6242_excitation_level_reaches_sigma_along_the_reference():
    """The level the shipped reference gives over the frozen window (computed as the
    controller computes it, along q_d) is above the config's sigma and far above that of
    the three-sine reference it replaced."""
    cfg = _shipped("vp6242")
    old = config.load(ROOT / "configs" / "vp6242_tracking.toml")
    with jax.enable_x64(True):
        pb = excite.problem(cfg)
        lev, _ = excite.reference_level(pb, build.make_reference(cfg, jnp.float64))
        lev_old, _ = excite.reference_level(pb, build.make_reference(old, jnp.float64))
    assert float(lev) > cfg["learning"]["sigma"]
    assert float(lev) > 1e4 * float(lev_old)


def test_shipped_two_link_excitation_run_identifies_every_parameter_by_Tf(tmp_path):
    """The done-when of the exciting references on the 2-link arm, by the command line:
    IE holds by T_e, every parameter within 5 % of its own value by T_f, no sample outside
    the bounds (6 s, closed-form plant)."""
    out = tmp_path / "run"
    assert main(["run", str(ROOT / "configs" / "excitation" / "two_link.toml"), "--out", str(out), "--no-figures"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    cfg = _shipped("two_link")
    assert m["ppb_violations"] == 0
    assert m["ie_time"] is not None and m["ie_time"] <= cfg["learning"]["T_e"]
    assert m["param_time_5pct_all"] is not None and m["param_time_5pct_all"] <= m["Tf_bound"]
    assert m["param_error_worst_final"] < 0.05


def test_excite_sigma_flag_warns_when_above_the_level_reached(tmp_path, capsys):
    """--sigma X is written as given; above the level reached a `warning:` line says IE will
    not be declared, and excitation.json records it. A non-positive X is refused before
    anything is built."""
    src = tmp_path / "src.toml"
    raw = config.apply_overrides(config.read_raw(ROOT / "configs" / "case2_tracking.toml"),
                                 {**SRC, "excite.iters": 2})
    from ncptc_jax.app.io import to_toml

    src.write_text(to_toml(raw))
    assert main(["excite", str(src), "--out", str(tmp_path / "bad"), "--sigma", "-1"]) == 2
    assert capsys.readouterr().err.strip().startswith("config error: --sigma: ")
    assert not (tmp_path / "bad").exists()
    assert main(["excite", str(src), "--out", str(tmp_path / "ex"), "--no-progress", "--sigma", "0.5"]) == 0
    err = capsys.readouterr().err
    rep = json.loads((tmp_path / "ex" / "excitation.json").read_text())
    assert rep["sigma"] == {"value": 0.5, "source": "--sigma", "level": rep["after"]["level"]}
    assert len(rep["warnings"]) == 1 and "above the excitation level" in rep["warnings"][0]
    assert f"warning: {rep['warnings'][0]}" in err
    assert config.load(tmp_path / "ex" / "excited.toml")["learning"]["sigma"] == 0.5
    assert "# warning: learning.sigma: --sigma 0.5 is above" in (tmp_path / "ex" / "excited.toml").read_text()


def test_choose_sigma_rules():
    cfg = _cfg()
    s, w = excite.choose_sigma(cfg, 4.31e-5)
    assert s["value"] == 2.2e-5 and w == []
    s, w = excite.choose_sigma(cfg, 0.0)  # nothing reached: the config's own sigma, and a warning
    assert s["value"] == cfg["learning"]["sigma"] and "no excitation" in w[0]
    s, w = excite.choose_sigma(cfg, 1e-3, sigma=5e-4)
    assert s["value"] == 5e-4 and w == []
