"""The controller registry: the developer guide's worked example of adding a controller
(docs/developer.md), executed as written, and the registry's guarantees (every shipped
controller owns its table)."""
import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ncptc_jax.app import build, config
from ncptc_jax.app.api import simulate
from ncptc_jax.app.config import ConfigError, validate
from ncptc_jax.controllers import registry
from ncptc_jax.tune import loop, tuner

from helpers import raw_config, short_config

GUIDE = pathlib.Path(__file__).resolve().parents[1] / "docs" / "developer.md"


def _example_source():
    text = GUIDE.read_text()
    m = re.search(r"<!-- example: add-controller -->\n```python\n(.*?)```", text, re.S)
    assert m, "docs/developer.md lost its add-controller example"
    return m.group(1)


@pytest.fixture
def pd_gravity():
    ns = {}
    exec(compile(_example_source(), "docs/developer.md:add-controller", "exec"), ns)
    yield ns
    registry.unregister("pd_gravity")


def test_readme_example_adds_a_controller_everywhere(pd_gravity):
    assert "pd_gravity" in registry.names()
    assert "pd_gravity" in config.SCHEMA and "pd_gravity" in config.SCHEMA["controller"]["name"][2]
    # its table is validated like any other, the field named
    raw = raw_config()
    raw["pd_gravity"] = {"KP": -1.0}
    with pytest.raises(ConfigError) as ei:
        validate(raw)
    assert ei.value.field == "pd_gravity.KP[0]"
    raw["pd_gravity"] = {"KP": 100.0, "KX": 1.0}
    with pytest.raises(ConfigError, match="unknown key"):
        validate(raw)
    # it runs: PD + the nominal gravity regulates Case 1's joint 1; joint 2 sags by the
    # nominal model's gravity error over Lambda KP (0.23 N m / 12 N m/rad, about 0.02 rad)
    cfg = short_config(horizon=0.4, **{"controller.name": "pd_gravity", "pd_gravity.KP": [400.0, 400.0]})
    b, traj, _ = simulate(cfg, "pd_gravity")
    e = np.abs(np.asarray(traj.record.q) - np.asarray(traj.record.q_d))
    assert np.all(np.isfinite(e)) and e[-1, 0] < 0.1 * e[0, 0] and e.max() <= 0.1 + 1e-6
    assert b.Tf_bound is None
    # and the tuner tunes its gains
    cfg = short_config(horizon=0.05, **{"controller.name": "pd_gravity", "tuning.horizon": 0.05,
                                        "tuning.batch": 2, "tuning.heldout": 2})
    cfg["_raw"] = raw_config()
    st = loop.setup(cfg)
    bt, spec = st.built, st.spec
    u = {k: jnp.asarray(0.5) for k in tuner.tunable("pd_gravity")}
    g = tuner.apply(bt.params.gains, u, spec, "pd_gravity")
    np.testing.assert_allclose(g.KP, bt.params.gains.KP * np.exp(0.5), rtol=1e-6)
    raw = loop.tuned_config(cfg["_raw"], u, spec, "pd_gravity")
    np.testing.assert_allclose(raw["pd_gravity"]["KP"], [400.0 * np.exp(0.5)] * 2, rtol=1e-6)


def test_unknown_controller_is_a_config_error_naming_the_allowed():
    with pytest.raises(ConfigError, match="allowed") as ei:
        registry.get("bogus")
    assert ei.value.field == "controller"
    with pytest.raises(ValueError, match="clashes"):
        registry.register(registry.ControllerEntry(name="learning", summary="", section={}, build=None, tuning=None))


def test_every_tuning_map_is_a_tuning_map():
    """Every registered controller's tuning map has what the tuner asks of one
    (registry.TuningMap); a map without caps gives ()."""
    for name in registry.names():
        assert isinstance(registry.get(name).tuning, registry.TuningMap), name
    assert registry.MultiplierTuning(("k",)).caps_for(None, tuner.TuneSpec()) == ()


def test_no_builder_reads_another_controllers_table():
    """Each controller builds from its own table: removing every other controller's table
    from the validated config changes nothing in its gains."""
    cfg = short_config(horizon=0.05)
    arm, theta, _ = build.make_arm(cfg)
    for name in registry.names():
        full = build.make_controller(name, cfg, arm, theta, jnp.float32)
        own = {k: v for k, v in cfg.items() if k not in set(registry.names()) - {name}}
        alone = build.make_controller(name, own, arm, theta, jnp.float32)
        assert full[0] == alone[0]
        for a, c in zip(jax.tree_util.tree_leaves(full[1]), jax.tree_util.tree_leaves(alone[1])):
            np.testing.assert_array_equal(a, c)
