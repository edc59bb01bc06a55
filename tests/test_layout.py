"""The package layout: floors whose imports all point down (README, Developer guide), and
a repository that stands alone (no file refers to a path outside it)."""
import ast
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
PKG = ROOT / "ncptc_jax"
# from the ground up; a module may import its own subpackage and any lower floor
FLOORS = {"laws": 0, "models": 0, "controllers": 1, "sim": 1, "app": 2, "tune": 3, "bench": 4, "cli": 5}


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


def test_every_import_points_down():
    bad = []
    for path in PKG.rglob("*.py"):
        rel = path.relative_to(PKG)
        if rel.name == "__init__.py" and len(rel.parts) == 1:
            continue  # the public API re-exports from every floor
        own = rel.parts[0] if len(rel.parts) > 1 else rel.stem
        for mod, names in _imports(path):
            lay = _layer(mod)
            if mod == "ncptc_jax":  # `from ncptc_jax import app` and the like
                targets = [n for n in names if n in FLOORS]
            else:
                targets = [lay] if lay else []
            for t in targets:
                if t != own and not FLOORS[t] < FLOORS[own]:
                    bad.append(f"{rel}: imports {mod} (floor {t}={FLOORS[t]} from {own}={FLOORS[own]})")
    assert not bad, "\n".join(bad)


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
    bad = []
    for path in ROOT.rglob("*"):
        if any(p in {".git", ".venv", "__pycache__", ".pytest_cache"} or p.endswith(".egg-info") for p in path.parts):
            continue
        if path.is_file() and path.suffix in {".py", ".md", ".toml", ".ipynb", ".sh", ".txt", ""} and path.stat().st_size < 2_000_000:
            try:
                text = path.read_text()
            except UnicodeDecodeError:
                continue
            if path.name == "test_layout.py":
                continue
            for i, line in enumerate(text.splitlines(), 1):
                if pat.search(line):
                    bad.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()[:100]}")
    assert not bad, "\n".join(bad)
