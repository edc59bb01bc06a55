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
