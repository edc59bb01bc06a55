"""Bad input everywhere: seeded mutations of every shipped config (configs/**/*.toml) and
unreadable files end `ncptc validate` (run in this process) in exit 0 or in exit 2 with one
line `config error: FIELD: ...`, never in a traceback; each remedy of docs/robustness.md,
with the shipped Case 1 [sweep] table, validates and builds its sweep, as does a sweep of
the nominal model with infinite gains (no rollout)."""
import copy
import math
import random
import re

import numpy as np
import tomli_w

from ncptc_jax import cli
from ncptc_jax.app.config import read_raw

from helpers import ROOT

SHIPPED = sorted((ROOT / "configs").rglob("*.toml"))
SEED = 20240611
PER_CONFIG = 40  # random mutations of each shipped config (about 30 configs), one to three changes each
ERROR_LINE = re.compile(r"config error: [^\s:][^:]*: \S")


def _leaves(raw, prefix=()):
    """The key path of every value of a config's tables, nested tables included (the
    top-level tables themselves are left to the table mutations)."""
    out = []
    for k, v in raw.items():
        if isinstance(v, dict):
            out += ([prefix + (k,)] if prefix else []) + _leaves(v, prefix + (k,))
        elif prefix:
            out.append(prefix + (k,))
    return out


def _at(raw, path):
    """(the table holding path's value, its key)."""
    for k in path[:-1]:
        raw = raw[k]
    return raw, path[-1]


# a wrong value of each kind: types, then numbers out of any range
WRONG_TYPES = ["text", [1.0, 2.0, 3.0], {"x": 1.0}, True, [], [[1.0], [2.0]], ["a", "b"]]
WRONG_NUMBERS = [-1, 0, -1.0, 0.0, 1e300, -1e300, math.nan, math.inf, -math.inf, 2**62, 0.5, 1e-300]


def _mutate(raw, rnd):
    """(description, mutated copy) of a merged config, one change drawn by `rnd`."""
    raw = copy.deepcopy(raw)
    leaves = _leaves(raw)
    path = rnd.choice(leaves)
    tab, k = _at(raw, path)
    v, s = tab[k], ".".join(path[:-1])
    kind = rnd.choice(["type", "number", "number", "length", "element", "missing_key", "unknown_key",
                       "missing_table", "unknown_table", "table_value"])
    if kind == "type":
        new = rnd.choice(WRONG_TYPES)
        tab[k] = new
        return f"{s}.{k} = {new!r}", raw
    if kind == "number":
        new = rnd.choice(WRONG_NUMBERS)
        tab[k] = new
        return f"{s}.{k} = {new!r}", raw
    if kind == "length":  # a list one too short, one too long, or a scalar as a list
        if isinstance(v, list) and v:
            new = v[:-1] if rnd.random() < 0.5 else v + [v[-1]]
        else:
            new = [v, v, v] if not isinstance(v, dict) else []
        tab[k] = new
        return f"{s}.{k} = {new!r} (length)", raw
    if kind == "element":  # one element of a list (or a row of a matrix) wrong
        if isinstance(v, list) and v:
            new = copy.deepcopy(v)
            i = rnd.randrange(len(v))
            row, at = (new[i], f"[{i}]") if isinstance(new[i], list) and new[i] else (new, "")
            j = rnd.randrange(len(row)) if at else i
            row[j] = rnd.choice(["text", math.nan, -math.inf, [], {"x": 1}, -1.0, 0.0, 1e300])
            tab[k] = new
            return f"{s}.{k}{at}[{j}] = {row[j]!r}", raw
        tab[k] = rnd.choice(WRONG_NUMBERS)
        return f"{s}.{k} = {tab[k]!r}", raw
    if kind == "missing_key":
        del tab[k]
        return f"{s}.{k} removed", raw
    if kind == "unknown_key":
        tab[k + "_x"] = 1.0
        return f"{s}.{k}_x added", raw
    s = path[0]
    if kind == "missing_table":
        del raw[s]
        return f"[{s}] removed", raw
    if kind == "unknown_table":
        raw[s + "_x"] = {"a": 1}
        return f"[{s}_x] added", raw
    raw[s] = rnd.choice([1.0, "text", [1, 2]])  # a table replaced by a value
    return f"[{s}] = {raw[s]!r}", raw


# the known crashes and a few values the random draw may miss
TARGETED = [
    ("controller", "compare", -1), ("controller", "compare", "nclptc"), ("controller", "compare", []),
    ("controller", "compare", [1, 2]), ("controller", "compare", ["nclptc", "nclptc"]),
    ("controller", "compare", {"a": 1}), ("controller", "name", -1), ("controller", "name", "nope"),
    ("sweep", "controllers", -1), ("sweep", "controllers", "nclptc"), ("sweep", "controllers", [{"a": 1}]),
    ("sweep", "gains", {"nclptc": {"smc.k": "x"}}), ("sweep", "gains", {"nclptc": []}),
    ("sweep", "gains", {"nclptc": {"": [1, 2]}}), ("sweep", "gains", [1]), ("sweep", "gains", {"nope": {}}),
    ("sweep", "nominal", [0.0, 1.0]), ("sweep", "nominal", [2.0, 1.0]), ("sweep", "nominal", [1.0, math.inf]),
    ("sweep", "nominal", [[0.7, 1.3]]), ("sweep", "d_amp", [[0.0, 1.0]]), ("sweep", "d_amp", [[0.0], [1.0]]),
    ("sweep", "d_amp", [["a", 1.0], [0.0, 1.0]]), ("sweep", "d_amp", {"a": 1}), ("sweep", "d_bias", 1.0),
    ("sweep", "e0", "scale"), ("sweep", "e0_scale", [0.0, 100.0]), ("sweep", "e0_box", 1.5),
    ("tuning", "methods", -1), ("tuning", "methods", "gradient"), ("tuning", "methods", [[1]]),
    ("tuning", "checkpoint", 2.5), ("tuning", "checkpoint", True), ("tuning", "checkpoint", [1]),
    ("tuning", "surrogate_width", []), ("tuning", "surrogate_width", [0.5] * 9),
    ("learning", "Gamma", []), ("learning", "Gamma", [[1.0]]), ("learning", "theta_hat0", [[1.0]]),
    ("learning", "freeze", "never"), ("learning", "T_e", 1e9), ("learning", "T_e", -1.0),
    ("reference", "levels", [[0.0, 0.0]]), ("reference", "levels", [1.0, 2.0]), ("reference", "times", [[1.0]]),
    ("reference", "kind", "circle"), ("reference", "kind", "fourier"), ("reference", "kind", "sines"),
    ("run", "horizon", 1e-9), ("run", "dt", 0.1), ("run", "record_every", 7), ("run", "seed", -1),
    ("initial", "e0", [10.0, 10.0]), ("initial", "e0", []), ("initial", "e0", [[0.1], [0.1]]),
    ("ppf", "chi_inf", [10.0, 10.0]), ("arm", "kind", "mjcf"), ("arm", "model", "no_such_model"),
    ("arm", "model", "<mujoco><worldbody></mujoco>"), ("arm", "model", 1), ("arm", "kind", 3),
    ("excite", "q_min", [1.0, 1.0]), ("controller", "theta_nominal", [1.0]),
    ("controller", "compare", [{"x": 1.0}]), ("controller", "compare", [[1]]),
]
# an MJCF arm's model source: names, paths and inline text that are no model
TARGETED_MODEL = ["no_such_model", "x" * 5000, ".", "/", "nope.xml", "nope.urdf", "<", "<mujoco/>",
                  "<robot name='x'></robot>", "<mujoco><worldbody><body><joint/></body></worldbody></mujoco>",
                  "\x00", "two_link", "panda", "", "a/b/c.xml"]


# every value of these configs replaced by each of EVERY in turn (and removed): the 2-link
# case with every common table, and an MJCF arm
SYSTEMATIC = ["case1_regulation.toml", "vp6242_tracking.toml"]
EVERY = ["text", [], {"x": 1.0}, [1.0, 2.0, 3.0], -1.0, 0, 1e300, math.nan, math.inf, True]


def _cases():
    rnd = random.Random(SEED)
    cases = []
    for rel in SYSTEMATIC:
        raw = read_raw(ROOT / "configs" / rel)
        for path in _leaves(raw):
            for v in EVERY + [None]:
                mut = copy.deepcopy(raw)
                tab, k = _at(mut, path)
                if v is None:
                    del tab[k]
                else:
                    tab[k] = v
                cases.append((f"{rel}: {'.'.join(path)} = {'<removed>' if v is None else repr(v)}", mut))
    for path in SHIPPED:
        raw = read_raw(path)  # base configs merged, model paths resolved
        name = path.relative_to(ROOT / "configs").as_posix()
        for _ in range(PER_CONFIG):
            mut, whats = raw, []
            for _ in range(rnd.choice([1, 1, 2, 3])):
                what, mut = _mutate(mut, rnd)
                whats.append(what)
            cases.append((f"{name}: {'; '.join(whats)}", mut))
    base = read_raw(ROOT / "configs" / "case1_regulation.toml")
    for s, k, v in TARGETED:
        mut = copy.deepcopy(base)
        mut.setdefault(s, {})[k] = v
        cases.append((f"case1_regulation.toml: {s}.{k} = {v!r}", mut))
    base = read_raw(ROOT / "configs" / "vp6242_tracking.toml")
    for v in TARGETED_MODEL:
        mut = copy.deepcopy(base)
        mut["arm"]["model"] = v
        cases.append((f"vp6242_tracking.toml: arm.model = {v[:40]!r}", mut))
    return cases


def _validate(tmp_path, i, raw, capsys):
    """(exit code, stderr) of `ncptc validate` on `raw` written as a file, in this process."""
    path = tmp_path / f"case{i}.toml"
    path.write_text(tomli_w.dumps(raw))
    capsys.readouterr()
    try:
        rc = cli.main(["validate", str(path)])
    except SystemExit as exc:
        rc = exc.code
    return rc, capsys.readouterr().err


def test_mutated_shipped_configs_end_in_ok_or_a_config_error(tmp_path, capsys):
    cases = _cases()
    assert len(SHIPPED) >= 20 and len(cases) >= 200
    bad, refused = [], 0
    for i, (what, raw) in enumerate(cases):
        try:
            rc, err = _validate(tmp_path, i, raw, capsys)
        except Exception as exc:  # noqa: BLE001 - every escape is a finding
            bad.append(f"{what}: {type(exc).__name__}: {exc}")
            continue
        if rc == 2:
            refused += 1
            lines = [ln for ln in err.splitlines() if not ln.startswith("warning: ")]
            if len(lines) != 1 or not ERROR_LINE.match(lines[0]):
                bad.append(f"{what}: exit 2 with stderr {err!r}")
        elif rc != 0:
            bad.append(f"{what}: exit {rc!r}, stderr {err[-500:]!r}")
    assert not bad, f"{len(bad)} of {len(cases)} mutations escaped:\n" + "\n".join(bad)
    assert refused > len(cases) // 2  # the mutations are mostly wrong, so mostly refused


def test_unreadable_files_and_bases_are_config_errors(tmp_path, capsys):
    """The file itself: missing, a folder, not UTF-8, not TOML; a base that is a folder, a
    number, a name too long or itself; an MJCF arm's model file that is binary or a folder."""
    (tmp_path / "bin.xml").write_bytes(bytes(range(256)))
    (tmp_path / "folder.xml").mkdir()
    files = {"utf.toml": b"\xff\xfe[run]\n", "toml.toml": b"[run\n", "dirbase.toml": b'base = "."\n',
             "onebase.toml": b"base = 1\n", "longbase.toml": b'base = "' + b"x" * 5000 + b'.toml"\n',
             "selfbase.toml": b'base = "selfbase.toml"\n', "empty.toml": b"", "arm.toml": b"arm = 1\n"}
    vp = read_raw(ROOT / "configs" / "vp6242_tracking.toml")
    for name, model in (("binmodel.toml", "bin.xml"), ("dirmodel.toml", "folder.xml")):
        raw = copy.deepcopy(vp)
        raw["arm"]["model"] = str(tmp_path / model)
        files[name] = tomli_w.dumps(raw).encode()
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    paths = [str(tmp_path / n) for n in files] + [str(tmp_path), str(tmp_path / "missing.toml"), ""]
    bad = []
    for p in paths:
        capsys.readouterr()
        try:
            rc = cli.main(["validate", p])
        except SystemExit as exc:
            rc = exc.code
        except Exception as exc:  # noqa: BLE001
            bad.append(f"{p[-40:]}: {type(exc).__name__}: {exc}")
            continue
        err = capsys.readouterr().err
        if rc != 2 or not ERROR_LINE.match(err.splitlines()[-1] if err else ""):
            bad.append(f"{p[-40:]}: exit {rc}, stderr {err[-300:]!r}")
    assert not bad, "\n".join(bad)


# ----------------------------------------------------------------------------- the remedies
# docs/robustness.md, "The fault matrix and its remedies": the robust term at its design bound
# with a window never frozen, a window never frozen after a payload change, bias torques
REMEDIES = ["faults/case1_disturbance_robust.toml", "faults/case1_payload_relearn.toml",
            "faults/case2_disturbance_robust.toml", "faults/case2_payload_relearn.toml",
            "excitation/two_link_disturbance.toml"]


def test_remedy_configs_validate_with_the_shipped_sweep_and_build_their_sweep(tmp_path, capsys):
    from ncptc_jax.app import sweep as app_sweep
    from ncptc_jax.app.config import load

    doc = (ROOT / "docs" / "robustness.md").read_text()
    assert all(r.removesuffix(".toml") in doc for r in REMEDIES)
    sweep = read_raw(ROOT / "configs" / "case1_regulation.toml")["sweep"]
    built = []
    for i, rel in enumerate(REMEDIES):
        raw = read_raw(ROOT / "configs" / rel)
        raw["sweep"] = copy.deepcopy(sweep)
        if raw["arm"].get("kind", "two_link") != "two_link" or len(raw["initial"]["e0"]) != 2:
            continue  # the Case 1 table is for the 2-link arm
        rc, err = _validate(tmp_path, i, raw, capsys)
        assert rc in (0, 2), (rel, err)
        if rc == 2:
            assert ERROR_LINE.match(err.splitlines()[-1]), (rel, err)
            continue
        cfg = load(tmp_path / f"case{i}.toml")
        plan = app_sweep.make_plan(cfg, "nclptc")
        assert plan.spec.nominal is not None, rel
        built.append(rel)
    # the two-link remedies (the window never frozen among them) all combine with the table
    assert len(built) >= 4 and any("robust" in r for r in built), built


def test_a_nominal_sweep_builds_where_a_gain_is_infinite():
    """Gains that are inf in every build (controller.tau_max left out: no torque limit;
    learn.T_e with learning.freeze = "never") do not scale with the nominal model, so the
    shipped [sweep].nominal range can perturb the others (app/sweep.py: nominal_degrees)."""
    from ncptc_jax.app import sweep as app_sweep
    from ncptc_jax.app.config import validate

    raw = read_raw(ROOT / "configs" / "case1_regulation.toml")
    del raw["controller"]["tau_max"]
    cfg = validate(raw)
    assert math.isinf(cfg["controller"]["tau_max"][0]) and cfg["sweep"]["nominal"] is not None
    plan = app_sweep.make_plan(cfg, "nclptc")
    assert not np.any(plan.base.deg.tau_max) and not np.any(plan.base.deg.learn.T_e)  # degree 0
