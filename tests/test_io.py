"""Results are written atomically: a failed write leaves nothing behind."""


def test_atomic_write_leaves_no_partial_file(tmp_path):
    from ncptc_jax.app.io import atomic_write_json

    target = tmp_path / "metrics.json"

    class Boom:
        pass

    try:
        atomic_write_json(target, {"x": Boom()})
    except TypeError:
        pass
    assert not target.exists() and not list(tmp_path.iterdir())
    atomic_write_json(target, {"x": 1})
    assert target.read_text().strip().startswith("{")


# ----------------------------------------------------------------------------- refresh = "block"


# ----------------------------------------------------------------------------- the TOML writer
def test_to_toml_writes_nested_tables_nan_and_top_level_keys_in_order():
    import math
    import tomllib

    from ncptc_jax.app.io import to_toml

    d = {"run": {"dt": 0.001}, "base": "case1_regulation.toml", "title": "x",
         "sweep": {"n": 4, "gains": {"nclptc": {"smc.k": [0.5, 2.0], "Tc": [0.8, 1.25]}}},
         "faults": {"payload_time": math.inf, "d_bias": -math.inf, "w": math.nan}}
    text = to_toml(d)
    assert text.startswith('base = "case1_regulation.toml"\ntitle = "x"\n')
    assert "[sweep.gains.nclptc]" in text and '"smc.k" = [' in text and "{" not in text
    assert "payload_time = inf" in text and "d_bias = -inf" in text and "w = nan" in text
    back = tomllib.loads(text)
    assert back["sweep"]["gains"] == d["sweep"]["gains"]
    assert back["faults"]["payload_time"] == math.inf and back["faults"]["d_bias"] == -math.inf
    assert math.isnan(back["faults"]["w"])


def test_to_toml_converts_numpy_and_tuples_and_leaves_out_none():
    import tomllib

    import jax.numpy as jnp
    import numpy as np
    import pytest

    from ncptc_jax.app.io import to_toml

    d = {"t": {"f": np.float32(0.1), "i": np.int64(3), "b": np.bool_(True), "v": np.arange(3.0),
               "m": np.eye(2, dtype=np.float32), "j": jnp.asarray([1.0, 2.0]), "s": np.str_("a"),
               "tup": (1, 2.5), "none": None, "x": 0.0}}
    back = tomllib.loads(to_toml(d))["t"]
    assert back == {"f": float(np.float32(0.1)), "i": 3, "b": True, "v": [0.0, 1.0, 2.0],
                    "m": [[1.0, 0.0], [0.0, 1.0]], "j": [1.0, 2.0], "s": "a", "tup": [1, 2.5], "x": 0.0}
    assert type(back["i"]) is int and "none" not in back
    with pytest.raises(ValueError, match=r"t\.v\[1\]"):
        to_toml({"t": {"v": [1.0, None]}})
    with pytest.raises(TypeError, match="key must be a string"):
        to_toml({"t": {1: 2}})
    with pytest.raises(TypeError, match=r"t\.o: object"):
        to_toml({"t": {"o": object()}})


# ----------------------------------------------------------------------------- ncptc tune's summary
def _tune_result(heldout):
    """A tune's result as cmd_tune prints it: the random search's best candidate diverged
    on the held-out batch (cost None), the gradient tuner's did not."""
    return {"controller": "nclptc", "initial": {"heldout": {"cost": 2.5}},
            "methods": {"gradient": {"heldout": {"cost": 1.25, "ppb_violations": 0}, "train_cost": 1.0,
                                     "spent": 24.0, "wall_s": 3.0},
                        "random": {"heldout": {"cost": None, "ppb_violations": 7}, "train_cost": None,
                                   "spent": 24.0, "wall_s": 2.0}},
            "selected_method": "random", "selected": {"heldout": {"cost": heldout}}}


def test_tune_prints_a_diverged_heldout_cost_as_a_dash(tmp_path, monkeypatch, capsys):
    """`ncptc tune` exits 0 where a method's held-out cost is None (the outputs are already
    written when it prints)."""
    from ncptc_jax import cli
    from ncptc_jax.tune import loop

    cli._print_tuning(_tune_result(None), tmp_path)
    out = capsys.readouterr().out
    assert "gradient  held-out 2.5 -> 1.25 (train 1;" in out
    assert "random    held-out 2.5 -> - (train -;" in out and "violations 7" in out
    assert "tuned.toml: random (held-out -)" in out
    written = []
    monkeypatch.setattr(loop, "run_tuning", lambda cfg, **kw: _tune_result(None))
    monkeypatch.setattr(loop, "write_tuning", lambda out, res, title="": written.append(out))
    assert cli.main(["tune", "case1_regulation", "--out", str(tmp_path / "t")]) == 0
    assert written == [tmp_path / "t"] and "(held-out -)" in capsys.readouterr().out
