"""The library's one TOML writer (app/io.py: to_toml) against the loader (app/config.py):
every shipped config, random configs drawn from the schema (nested tables, inf where a
field allows it, NaN and inf where it does not, strings with quotes, backslashes and
Unicode) and arbitrary nested data read back to what was written; `ncptc init`'s commented
output parses, keeps its comments and loads; a tuned config of a config with a
`[sweep.gains.<controller>]` table keeps that table."""
import copy
import math
import pathlib
import tomllib

import numpy as np
import pytest
import tomlkit
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ncptc_jax.app import config
from ncptc_jax.app.config import INF_OK, SCHEMA, ConfigError
from ncptc_jax.app.io import to_toml, toml_data
from ncptc_jax.controllers import registry

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHIPPED = sorted(p.relative_to(ROOT / "configs") for p in (ROOT / "configs").rglob("*.toml"))
BOOKKEEPING = ("_path", "_raw")


def same(a, b, where="") -> None:
    """a == b, recursively, with the types of the leaves: dicts with the same keys (in any
    order: TOML writes a table's plain keys before its sub-tables), numpy arrays equal in
    dtype, shape and values (NaN equal to NaN, -0.0 apart from 0.0), floats by their repr."""
    assert type(a) is type(b), f"{where}: {type(a).__name__} != {type(b).__name__} ({a!r}, {b!r})"
    if isinstance(a, dict):
        assert a.keys() == b.keys(), f"{where}: keys {list(a)} != {list(b)}"
        for k in a:
            same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), f"{where}: lengths {len(a)} != {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{where}[{i}]")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, f"{where}: {a.dtype}{a.shape} != {b.dtype}{b.shape}"
        assert np.array_equal(a, b, equal_nan=True) and np.array_equal(np.signbit(a), np.signbit(b)), where
    elif isinstance(a, float):
        assert repr(a) == repr(b), f"{where}: {a!r} != {b!r}"
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


def validated(cfg) -> dict:
    return {k: v for k, v in cfg.items() if k not in BOOKKEEPING}


# ----------------------------------------------------------------------------- (a) shipped configs
@pytest.mark.parametrize("name", [str(p) for p in SHIPPED])
def test_every_shipped_config_round_trips_through_the_writer(name, tmp_path):
    cfg = config.load(ROOT / "configs" / name)
    text = to_toml(cfg["_raw"])
    p = tmp_path / "written.toml"
    p.write_text(text, encoding="utf-8")
    back = config.load(p)
    same(validated(back), validated(cfg))
    same(back["_raw"], toml_data(cfg["_raw"]))
    assert to_toml(back["_raw"]) == text


# ----------------------------------------------------------------------------- (b) configs from the schema
BASE = config.read_raw(ROOT / "configs" / "case1_regulation.toml")  # the 2-link arm: n = 2
N = 2
# fields tied by relations to others (run length, the reference's shapes, the initial error
# inside the bounds, the controllers named, ...): drawn alone they would mostly be refused,
# which the property checks too, but it would leave few accepted configs to compare
RELATED = {"run.dt", "run.horizon", "run.record_every", "arm.kind", "plant.kind", "initial.e0", "ppf.chi0",
           "ppf.chi_inf", "ppf.vartheta", "controller.name", "controller.compare", "controller.theta_nominal",
           "learning.T_e", "learning.theta_hat0", "learning.Gamma", "tuning.horizon", "tuning.methods",
           "tuning.checkpoint", "tuning.surrogate_width", "excite.q_min", "excite.q_max", "excite.offset",
           "faults.payload_time", "sweep.e0", "sweep.e0_scale", "sweep.controllers", "sweep.gains"}
FIELDS = sorted((sec, key) for sec in SCHEMA for key in SCHEMA[sec]
                if f"{sec}.{key}" not in RELATED and not sec == "reference"
                and not (sec in registry.names() and sec != "nclptc")
                and SCHEMA[sec][key][0] in ("float", "int", "bool", "str", "vec_n", "float_or_vec", "vec", "mat",
                                            "any" if sec == "sweep" else "-"))
TEXT = st.text(st.characters(codec="utf-8"), max_size=12)
TRICKY = st.sampled_from(['a "quoted" name', "back\\slash\\", "C:\\arm\\model.xml", "é ü 中文 🤖", "tab\there",
                          "new\nline", "'single'", '""', "#not a comment", "[not.a.table]", "x = 1", ""])
NONFINITE = st.sampled_from([math.nan, math.inf, -math.inf])
NUMERIC = [(sec, key) for sec, key in FIELDS if SCHEMA[sec][key][0] in ("float", "vec_n", "float_or_vec")]


def _kind(sec, key):
    f = SCHEMA[sec][key]
    return f[0], f[2]


def _float(field, c):
    """Floats inside the field's range, inf where the field allows it (INF_OK)."""
    inf_ok = field in INF_OK
    if c is not None and c[0] == "range":
        _, lo, hi, lo_open, hi_open = c
        inside = st.floats(min_value=None if math.isinf(lo) else lo, max_value=None if math.isinf(hi) else hi,
                           exclude_min=lo_open and not math.isinf(lo), exclude_max=hi_open and not math.isinf(hi),
                           allow_nan=False, allow_infinity=inf_ok and math.isinf(hi))
    else:
        inside = st.floats(allow_nan=False, allow_infinity=inf_ok)
    return st.one_of(st.just(math.inf), inside) if inf_ok else inside


def _value(sec, key):
    kind, c = _kind(sec, key)
    field = f"{sec}.{key}"
    if kind == "float":
        return _float(field, c)
    if kind == "int":
        lo, hi = (c[1], c[2]) if c is not None and c[0] == "range" else (None, None)
        return st.integers(None if lo is None or math.isinf(lo) else int(lo),
                           None if hi is None or math.isinf(hi) else int(hi))
    if kind == "bool":
        return st.booleans()
    if kind == "str":
        return st.sampled_from(c) if isinstance(c, tuple) else st.one_of(TRICKY, TEXT)
    if kind in ("vec_n", "float_or_vec"):
        x = _float(field, c)
        return st.one_of(x, st.lists(x, min_size=N, max_size=N))
    if kind == "vec":
        if sec == "sweep":  # a range [lo, hi]; multipliers are positive
            lo = 0.0 if key in ("theta_hat0_scale", "payload", "nominal") else None
            return st.lists(st.floats(min_value=lo, max_value=1e6, exclude_min=lo is not None), min_size=2,
                            max_size=2).map(sorted)
        return st.lists(_float(field, c), max_size=4)
    if kind == "mat":
        return st.integers(0, 3).flatmap(lambda k: st.lists(st.lists(_float(field, c), min_size=k, max_size=k),
                                                            max_size=3))
    if kind == "any" and sec == "sweep":  # per-joint ranges: one [lo, hi] or one per joint
        rng = st.lists(st.floats(0.0, 1e3), min_size=2, max_size=2).map(sorted)
        return st.one_of(st.just([]), rng, st.lists(rng, min_size=N, max_size=N))
    raise AssertionError(f"no strategy for {field} ({kind})")


GAIN_PATH = st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,6}(\.[A-Za-z_][A-Za-z0-9_]{0,6}){0,2}", fullmatch=True)
GAIN_RANGE = st.lists(st.floats(min_value=1e-3, max_value=1e3), min_size=2, max_size=2).map(sorted)
GAINS = st.dictionaries(st.sampled_from(registry.names()),
                        st.dictionaries(st.one_of(GAIN_PATH, st.sampled_from(["smc.k", "Tc", "learn.Gamma"])),
                                        GAIN_RANGE, min_size=1, max_size=3), max_size=3)


@st.composite
def schema_configs(draw):
    """Case 1 with a few fields of the schema drawn anew, arm.model (any string: the 2-link
    arm does not read it), often a [sweep.gains.<controller>] table, and now and then NaN or
    an infinity in a numeric field."""
    raw = copy.deepcopy(BASE)
    for sec, key in draw(st.lists(st.sampled_from(FIELDS), max_size=10, unique=True)):
        raw.setdefault(sec, {})[key] = draw(_value(sec, key))
    if draw(st.booleans()):
        raw["arm"]["model"] = draw(st.one_of(TRICKY, TEXT))
    if draw(st.booleans()):
        raw.setdefault("sweep", {})["gains"] = draw(GAINS)
    if draw(st.sampled_from((False, False, False, True))):  # refused unless INF_OK allows this infinity
        sec, key = draw(st.sampled_from(NUMERIC))
        raw.setdefault(sec, {})[key] = draw(NONFINITE)
    return raw


def _outcome(f):
    """(f(), None), or (None, (field, message)) of its ConfigError. Extreme drawn gains make
    NCLPTC's omega-bound check overflow to inf (and refuse them): numpy's warning is muted."""
    try:
        with np.errstate(over="ignore"):
            return f(), None
    except ConfigError as exc:
        return None, (exc.field, str(exc))


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    return tmp_path_factory.mktemp("roundtrip") / "drawn.toml"


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(raw=schema_configs())
def test_configs_drawn_from_the_schema_round_trip(raw, scratch):
    """write -> load gives what validating the dict gives: the same config, or the same
    ConfigError (a NaN, an infinity where none is allowed, a value out of range)."""
    scratch.write_text(to_toml(raw), encoding="utf-8")
    want, want_err = _outcome(lambda: config.validate(copy.deepcopy(raw)))
    got, got_err = _outcome(lambda: config.load(scratch))
    assert got_err == want_err
    if want is not None:
        same(validated(got), validated(want))
        same(got["_raw"], toml_data(raw))


def test_the_drawn_configs_are_mostly_valid_and_reach_every_case():
    """The strategy is useful: most drawn configs load; the accepted ones hold nested gains
    tables, infinities written where INF_OK allows them and strings with a quote, a
    backslash or non-ASCII text; some are refused for a NaN or an infinity."""
    seen = {"valid": 0, "gains": 0, "inf": 0, "tricky": 0, "nonfinite_refused": 0}

    @settings(max_examples=120, deadline=None, database=None)
    @given(raw=schema_configs())
    def count(raw):
        cfg, err = _outcome(lambda: config.validate(copy.deepcopy(raw)))
        if cfg is None:
            seen["nonfinite_refused"] += "not a finite number" in err[1]
            return
        seen["valid"] += 1
        seen["gains"] += bool(cfg["sweep"]["gains"])
        seen["inf"] += any(np.any(np.isinf(np.asarray(raw.get(s, {}).get(k, 0.0), float))) for s, k in
                           (f.split(".") for f in INF_OK))
        seen["tricky"] += any(ch in cfg["arm"]["model"] for ch in '"\\') or not cfg["arm"]["model"].isascii()

    count()
    assert seen["valid"] >= 60 and all(seen[k] > 0 for k in ("gains", "inf", "tricky", "nonfinite_refused")), seen


# ----------------------------------------------------------------------------- (c) the raw writer
KEYS = st.text(st.characters(codec="utf-8"), max_size=8)
SCALARS = st.one_of(st.booleans(), st.integers(-(2**63), 2**63 - 1), st.floats(), st.text(st.characters(codec="utf-8")))
DATA = st.recursive(SCALARS, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                     st.dictionaries(KEYS, inner, max_size=4)), max_leaves=20)


@settings(max_examples=200, deadline=None)
@given(d=st.dictionaries(KEYS, DATA, max_size=6))
def test_the_writer_round_trips_arbitrary_nested_data(d):
    same(tomllib.loads(to_toml(d)), d)


# ----------------------------------------------------------------------------- ncptc init
def test_init_output_parses_keeps_its_comments_and_loads(tmp_path):
    from ncptc_jax.cli import main

    out = tmp_path / "arm.toml"
    assert main(["init", "three_link", "--out", str(out)]) == 0
    text = out.read_text(encoding="utf-8")
    data = tomllib.loads(text)
    assert text.startswith("# Written by `ncptc init")
    assert sum(ln.lstrip().startswith("#") for ln in text.splitlines()) >= 20
    assert "dt = 0.001  # SHIPPED: 1 kHz control and integration step" in text.splitlines()
    assert tomlkit.dumps(tomlkit.parse(text)) == text  # a comment-keeping editor keeps it all
    cfg = config.load(out)
    assert cfg["arm"]["model"] == "three_link" and data["learning"]["eps_gain"] == 1e10
    # init's values read back as the data writer's do
    p = tmp_path / "rewritten.toml"
    p.write_text(to_toml(data), encoding="utf-8")
    same(validated(config.load(p)), validated(cfg))


# ----------------------------------------------------------------------------- [sweep.gains] through the tuner
def test_a_tuned_config_keeps_the_sweep_gains_table(tmp_path):
    from ncptc_jax.tune import loop, tuner

    src = tmp_path / "case1_gains.toml"
    src.write_text((ROOT / "configs" / "case1_regulation.toml").read_text(encoding="utf-8")
                   + '\n[sweep.gains.nclptc]\n"smc.k" = [0.5, 2.0]\nTc = [0.8, 1.25]\n'
                   + '\n[sweep.gains.ftsmc]\n"k" = [0.9, 1.1]\n', encoding="utf-8")
    cfg = config.load(src)
    assert cfg["sweep"]["gains"] == {"nclptc": {"smc.k": (0.5, 2.0), "Tc": (0.8, 1.25)}, "ftsmc": {"k": (0.9, 1.1)}}
    cfg["tuning"].update(batch=2, heldout=2, horizon=0.05)
    s = loop.setup(cfg)
    u = tuner.init_u(s.built.params.gains, s.spec, s.name)
    tuned = loop.tuned_config(cfg["_raw"], u, s.spec, s.name)
    text = to_toml(tuned)
    assert "[sweep.gains.nclptc]" in text and "{" not in text
    p = tmp_path / "tuned.toml"
    p.write_text(text, encoding="utf-8")
    back = config.load(p)
    same(back["sweep"]["gains"], cfg["sweep"]["gains"])
    same(back["_raw"]["sweep"], toml_data(cfg["_raw"]["sweep"]))
    assert "tuning" not in back["_raw"]
    # and the written config runs (`ncptc run` of it, shortened)
    from ncptc_jax.app import api

    short = config.load(p, {"run.horizon": 0.05})
    b, traj, _ = api.simulate(short, "nclptc")
    met = api.run_metrics(short, b, traj)
    assert not met["diverged"] and met["ppb_violations"] == 0
