"""The package layout: floors whose imports all point down (README, Developer guide), and
a repository that stands alone (no file refers to a path outside it)."""
import ast
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
PKG = ROOT / "ncptc_jax"
# from the ground up; a module may import its own subpackage and any lower floor
FLOORS = {"laws": 0, "models": 0, "controllers": 1, "sim": 1, "app": 2, "tune": 3, "realtime": 3, "bench": 4,
          "cli": 5}


def _layer(mod: str) -> str | None:
    parts = mod.split(".")
    if parts[0] != "ncptc_jax" or len(parts) < 2:
        return None
    return parts[1]


def _imports(path: pathlib.Path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            assert node.level == 0, f"{path}: relative import (use the full module name)"
            yield node.module, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, []


def _violations(rel: pathlib.PurePath, imports) -> list:
    """The imports of the module at `rel` (relative to the package) that do not point down:
    a module may import its own subpackage and any lower floor."""
    own = rel.parts[0] if len(rel.parts) > 1 else pathlib.PurePath(rel.parts[0]).stem
    bad = []
    for mod, names in imports:
        lay = _layer(mod)
        if mod == "ncptc_jax":  # `from ncptc_jax import app` and the like
            targets = [n for n in names if n in FLOORS]
        else:
            targets = [lay] if lay else []
        for t in targets:
            if t != own and not FLOORS[t] < FLOORS[own]:
                bad.append(f"{rel}: imports {mod} (floor {t}={FLOORS[t]} from {own}={FLOORS[own]})")
    return bad


def test_every_import_points_down():
    bad = []
    for path in PKG.rglob("*.py"):
        rel = path.relative_to(PKG)
        if rel.name == "__init__.py" and len(rel.parts) == 1:
            continue  # the public API re-exports from every floor
        bad += _violations(rel, _imports(path))
    assert not bad, "\n".join(bad)


def test_every_subpackage_has_a_floor():
    subpackages = {p.parent.name for p in PKG.glob("*/__init__.py")}
    assert subpackages <= set(FLOORS), sorted(subpackages - set(FLOORS))


def test_the_floor_rule_allows_the_own_subpackage_and_lower_floors_only():
    """The rule itself: a module of a subpackage may import its own subpackage (by either
    import form) and lower floors; not a floor at its level or above."""
    rt = pathlib.PurePath("realtime/loop.py")
    ok = [("ncptc_jax.realtime.controller", ["RealTimeController"]), ("ncptc_jax", ["realtime"]),
          ("ncptc_jax.realtime", ["packing"]), ("ncptc_jax.app.api", ["run_metrics"]),
          ("ncptc_jax.sim", ["rollout"]), ("ncptc_jax.laws.learning", []), ("numpy", [])]
    assert _violations(rt, ok) == []
    for mod, names in (("ncptc_jax.tune.loop", []), ("ncptc_jax.bench", ["bench"]), ("ncptc_jax", ["cli"])):
        assert len(_violations(rt, [(mod, names)])) == 1, mod
    assert _violations(pathlib.PurePath("cli.py"), [("ncptc_jax", ["realtime"]), ("ncptc_jax.cli", [])]) == []
    assert len(_violations(pathlib.PurePath("app/api.py"), [("ncptc_jax.realtime", [])])) == 1


def test_no_one_letter_module_aliases():
    bad = []
    for path in list(PKG.rglob("*.py")) + list((ROOT / "tests").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                mod = getattr(node, "module", "") or ""
                for a in node.names:
                    if a.asname and len(a.asname) <= 2 and (mod.startswith("ncptc_jax") or a.name.startswith("ncptc_jax")):
                        bad.append(f"{path.relative_to(ROOT)}: {a.name} as {a.asname}")
    assert not bad, "\n".join(bad)


def test_the_repository_stands_alone():
    """No tracked text file points outside the repository (the paper is cited by its full
    reference, the method by docs/method.md)."""
    # the working material the method was written from lived in a folder beside the
    # repository; the pattern is assembled so that this file does not itself name it
    folder = "sha" + "red"
    pat = re.compile(r"\.\./" + folder + "|" + folder + r"/(paper|spec)|" + "spec" + " §")
    bad, scanned = [], set()
    for path in ROOT.rglob("*"):
        if any(p in {".git", ".venv", "__pycache__", ".pytest_cache", "site"} or p.endswith(".egg-info")
               for p in path.relative_to(ROOT).parts):
            continue
        if path.is_file() and path.suffix in {".py", ".md", ".toml", ".ipynb", ".sh", ".txt", ".yml", ".yaml", ""} \
                and path.stat().st_size < 2_000_000:
            try:
                text = path.read_text()
            except UnicodeDecodeError:
                continue
            if path.name == "test_layout.py":
                continue
            scanned.add(path.relative_to(ROOT).as_posix())
            for i, line in enumerate(text.splitlines(), 1):
                if pat.search(line):
                    bad.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()[:100]}")
    assert not bad, "\n".join(bad)
    # the documentation is scanned too: its pages, the results pages, the generator and mkdocs.yml
    assert {"mkdocs.yml", "docs/method.md", "docs/results/index.md", "docs/gen_results.py"} <= scanned
