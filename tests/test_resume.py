"""The resume contract (app/resume.py): `ncptc tune`, `ncptc compare --tuned` and `ncptc
sweep` continue only a state of the same key (library version, the config's content hash,
the seed and stream layout, the budget, the cost weights, the decision variables) and refuse
any other with a ConfigError on --resume naming each differing item, before anything is
compiled; a sweep's replay works after the checkout has moved."""
import copy
import json
import shutil

import pytest

from ncptc_jax import cli
from ncptc_jax.app import resume as app_resume
from ncptc_jax.app import sweep as app_sweep
from ncptc_jax.app import sweep_io
from ncptc_jax.app.config import ConfigError, load
from ncptc_jax.app.io import JsonCheckpoint, to_toml
from ncptc_jax.sim import sweep as sim_sweep
from ncptc_jax.tune import fair, loop

from helpers import ROOT, raw_config


def _tiny_file(tmp_path, controller="nclptc", **tun):
    """A config file of Case 1 whose tune is a few rollouts: random search alone (nothing
    but a forward rollout and the held-out cost compile), two-rollout batches, 0.05 s."""
    raw = copy.deepcopy(raw_config())
    raw["run"]["dtype"] = "float64"
    raw["controller"]["name"] = controller
    raw["tuning"] = {"budget": 4.0, "batch": 2, "heldout": 2, "horizon": 0.05, "grad_cost": 3.0,
                     "methods": ["random"], **tun}
    path = tmp_path / "tiny.toml"
    path.write_text(to_toml(raw))
    return path


def _not_built(*a, **k):
    raise AssertionError("built after the resume check")


def _refused(parts, f, *a, **k):
    with pytest.raises(ConfigError) as e:
        f(*a, **k)
    msg = str(e.value)
    assert msg.startswith("--resume: ") and all(p in msg for p in parts), msg
    return msg


def _edited(path, edit):
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))


def test_tune_refuses_a_checkpoint_of_another_key(tmp_path, monkeypatch, capsys):
    path = _tiny_file(tmp_path, "ftsmc")  # a controller that estimates nothing: no identification check
    out = tmp_path / "t"
    ck = JsonCheckpoint(out / "checkpoint.json")
    loop.run_tuning(load(path), checkpoint=ck)
    state = ck.load()
    assert state["version"] == loop.STATE_VERSION
    assert state["key"] == {**loop.resume_key(load(path), 4.0), "variables": state["variables"]}
    assert {"library_version", "config_sha256", "tuning.seed", "tuning.distribution", "tuning.batch",
            "tuning.heldout", "budget", "tuning.w_ise", "tuning.w_effort", "controller", "variables"} <= set(state["key"])
    saved = ck.path.read_text()

    monkeypatch.setattr(loop, "setup", _not_built)  # a refusal comes before the run is built
    with pytest.raises(AssertionError, match="built after"):  # the same key: accepted
        loop.run_tuning(load(path), checkpoint=ck, resume=True)
    _refused(["budget = 6.0 differs from the checkpoint's 4.0"], loop.run_tuning, load(path), checkpoint=ck,
             resume=True, budget=6.0)
    for over, parts in (({"tuning.seed": 7}, ["tuning.seed = 7 differs from the checkpoint's 1", "config_sha256 = "]),
                        ({"tuning.heldout": 4}, ["tuning.heldout = 4 differs", "config_sha256"]),
                        ({"tuning.w_effort": 1e-3}, ["tuning.w_effort = 0.001 differs", "config_sha256"]),
                        ({"controller.name": "nclptc"}, ["controller = 'nclptc' differs from the checkpoint's 'ftsmc'"])):
        _refused(parts, loop.run_tuning, load(path, over), checkpoint=ck, resume=True)
    with monkeypatch.context() as m:
        m.setattr(app_sweep, "library_version", lambda: "0.0.0+elsewhere")
        _refused(["library_version = '0.0.0+elsewhere' differs"], loop.run_tuning, load(path), checkpoint=ck,
                 resume=True)
    # the command: exit 2 with the message, the checkpoint left as it was
    assert cli.main(["tune", str(path), "--out", str(out), "--resume", "--budget", "6"]) == 2
    assert "config error: --resume: budget = 6.0 differs" in capsys.readouterr().err
    assert ck.path.read_text() == saved
    # a checkpoint of another library version, another state version, or none (an older one)
    for edit, part in ((lambda s: s["key"].update(library_version="0.0.1"), "differs from the checkpoint's '0.0.1'"),
                       (lambda s: s.update(version=1), f"state_version = {loop.STATE_VERSION} differs from the "
                                                       "checkpoint's 1"),
                       (lambda s: s.pop("key"), "the checkpoint records no resume key")):
        ck.path.write_text(saved)
        _edited(ck.path, edit)
        _refused([part], loop.run_tuning, load(path), checkpoint=ck, resume=True)


def test_compare_tuned_refuses_a_comparison_or_checkpoint_of_another_key(tmp_path, monkeypatch):
    cfg = load(_tiny_file(tmp_path))
    out = tmp_path / "c"
    doc = fair.compare_tuned(cfg, out, budget=2, names=["ftsmc"])  # one batch: CMA-ES has no generation to run
    assert doc["version"] == fair.DOC_VERSION and doc["key"] == app_resume.run_key(cfg, 2)
    ck = JsonCheckpoint(out / "checkpoint_ftsmc.json").load()
    assert ck["key"]["controller"] == "ftsmc" and ck["key"]["budget"] == 2.0
    saved = (out / "comparison_tuned.json").read_text()

    monkeypatch.setattr(loop, "run_tuning", _not_built)  # a refusal comes before any controller is tuned
    again = fair.compare_tuned(cfg, out, budget=2, names=["ftsmc"], resume=True)  # the same key: kept
    assert again["controllers"] == doc["controllers"]
    where = str(out / "comparison_tuned.json")
    _refused([f"budget = 4.0 differs from {where}'s 2.0"], fair.compare_tuned, cfg, out, budget=4, names=["ftsmc"],
             resume=True)
    _refused(["tuning.seed = 3 differs", "config_sha256"], fair.compare_tuned, load(tmp_path / "tiny.toml",
             {"tuning.seed": 3}), out, budget=2, names=["ftsmc"], resume=True)
    with monkeypatch.context() as m:
        m.setattr(app_sweep, "library_version", lambda: "0.0.0+elsewhere")
        _refused(["library_version = '0.0.0+elsewhere' differs"], fair.compare_tuned, cfg, out, budget=2,
                 names=["ftsmc"], resume=True)
    for edit, part in ((lambda d: d.update(version=0), f"state_version = {fair.DOC_VERSION} differs"),
                       (lambda d: d.pop("key"), "records no resume key")):
        _edited(out / "comparison_tuned.json", edit)
        _refused([part], fair.compare_tuned, cfg, out, budget=2, names=["ftsmc"], resume=True)
        (out / "comparison_tuned.json").write_text(saved)
    # killed while tuning a controller (no comparison_tuned.json yet): its checkpoint is checked
    # before the first controller (nclptc) is tuned
    (out / "comparison_tuned.json").unlink()
    _refused([f"budget = 4.0 differs from {out / 'checkpoint_ftsmc.json'}'s 2.0"], fair.compare_tuned, cfg, out,
             budget=4, names=["nclptc", "ftsmc"], resume=True)
    # without --resume the earlier comparison is removed before anything is tuned, never merged
    (out / "comparison_tuned.json").write_text(saved)
    with pytest.raises(AssertionError, match="built after"):
        fair.compare_tuned(cfg, out, budget=4, names=["nclptc"])
    assert not list(out.glob("checkpoint_*.json")) and not list(out.glob("tuned_*.toml"))
    assert not (out / "comparison_tuned.json").exists()


# ----------------------------------------------------------------------------- sweeps
@pytest.fixture(scope="module")
def moved_sweep(tmp_path_factory):
    """A sweep (2 rows, 0.02 s) of a config in base/a whose MJCF arm is a file beside it, by
    relative path (the 2-link arm, closed-form plant), after base/a was moved to base/b."""
    base = tmp_path_factory.mktemp("checkout")
    a = base / "a"
    a.mkdir()
    shutil.copy(ROOT / "ncptc_jax" / "models" / "two_link.xml", a / "arm.xml")
    text = (ROOT / "configs" / "case1_regulation.toml").read_text()
    text = text.replace('kind = "two_link"', 'kind = "mjcf"\nmodel = "arm.xml"').replace("horizon = 7.0", "horizon = 0.02")
    text = text.replace('dtype = "float32"', 'dtype = "float64"')  # the replay equals the row to rounding
    text = text.replace('lower = "zero"', 'lower = "symmetric"').replace("T_e = 0.3", "T_e = 0.02")
    # the library's Jacobi eigensolver: with LAPACK's, this arm's sweep over the 4 host devices of
    # the tests hung in jaxlib 0.10's CPU backend (docs/sweeps.md, device_batch)
    text = text.replace("[learning]", '[learning]\neigh = "jacobi"', 1)
    (a / "case.toml").write_text(text)
    assert cli.main(["sweep", str(a / "case.toml"), "--n", "2", "--out", str(a / "sweep"), "--no-progress",
                     "--no-figures"]) == 0
    shutil.move(str(a), str(base / "b"))
    return base / "b"


def test_a_sweeps_replay_works_after_the_checkout_moved(moved_sweep, tmp_path):
    b = moved_sweep
    assert not (b.parent / "a").exists()
    man = json.loads((b / "sweep" / "sweep.json").read_text())
    assert man["config_raw"]["arm"]["model"] == "arm.xml" and man["library_version"] == app_sweep.library_version()
    row = {k: v[1] for k, v in sweep_io.read_table(b / "sweep").sort_by("index").to_pydict().items()}
    # without CONFIG: the config the sweep records, its model found beside the moved sweep
    r1 = tmp_path / "r1"
    assert cli.main(["run", "--from-sweep", str(b / "sweep"), "--row", "1", "--out", str(r1), "--no-figures"]) == 0
    met = json.loads((r1 / "metrics.json").read_text())
    assert met["from_sweep"]["row"] == 1
    assert met["ppb_violations"] == row["ppb_violations"]
    assert met["rmse"][0] == pytest.approx(row["rmse_0"], rel=1e-9)
    # the moved config has the sweep's content hash, so CONFIG is accepted
    assert app_sweep.config_sha256(load(b / "case.toml")) == man["config_sha256"]
    r2 = tmp_path / "r2"
    assert cli.main(["run", str(b / "case.toml"), "--from-sweep", str(b / "sweep"), "--row", "1", "--out", str(r2),
                     "--no-figures"]) == 0
    met2 = json.loads((r2 / "metrics.json").read_text())
    assert met2["from_sweep"]["row"] == 1 and met2["rmse"] == met["rmse"]


def test_sweep_refuses_a_resume_of_another_key(moved_sweep, monkeypatch):
    b = moved_sweep
    cfg = load(b / "case.toml")
    monkeypatch.setattr(sim_sweep, "chunk_runner", _not_built)
    kw = dict(n=2, resume=True, progress=False, figures=False)
    with pytest.raises(ConfigError, match="--resume: seed = 5 differs"):
        app_sweep.run_sweep(cfg, b / "sweep", seed=5, **kw)
    with pytest.raises(ConfigError, match="--resume: config_sha256 = .* differs"):
        app_sweep.run_sweep(load(b / "case.toml", {"sweep.noise_q": [0.0, 2e-4]}), b / "sweep", **kw)
    with monkeypatch.context() as m:
        m.setattr(app_sweep, "library_version", lambda: "0.0.0+elsewhere")
        with pytest.raises(ConfigError, match="--resume: library_version = '0.0.0\\+elsewhere' differs"):
            app_sweep.run_sweep(cfg, b / "sweep", **kw)
    # the same study in the moved folder: continued (every chunk is done, nothing is compiled)
    assert app_sweep.run_sweep(cfg, b / "sweep", **kw)["rows"] == 2
