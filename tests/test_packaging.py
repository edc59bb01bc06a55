"""The wheel: only `ncptc_jax` as a top-level package, with the shipped MJCF and URDF models and
configs inside it, so that an installed `ncptc` needs no checkout; importing the package leaves
matplotlib's backend alone; every third-party import is a declared dependency."""
import ast
import os
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_installs_only_ncptc_jax_with_its_data(tmp_path):
    # built from a copy, so that the checkout gets no build/ folder
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv", "build", "*.egg-info", "__pycache__",
                                                             "out", ".pytest_cache", ".hypothesis", ".whl", "notebooks"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w",
                        str(tmp_path), str(src)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    (whl,) = tmp_path.glob("ncptc_jax-*.whl")
    names = zipfile.ZipFile(whl).namelist()
    top = {n.split("/")[0] for n in names}
    assert {t for t in top if not t.endswith(".dist-info")} == {"ncptc_jax"}, sorted(top)
    for layer in ("laws", "models", "controllers", "sim", "app", "tune", "bench"):
        assert f"ncptc_jax/{layer}/__init__.py" in names
    shipped = sorted(p.relative_to(ROOT / "configs").as_posix() for p in (ROOT / "configs").rglob("*.toml"))
    assert shipped and all(f"ncptc_jax/shipped_configs/{s}" in names for s in shipped)
    assert all(f"ncptc_jax/models/{m}.xml" in names for m in ("two_link", "vp6242", "panda"))
    assert "ncptc_jax/models/three_link.urdf" in names  # the URDF example (`ncptc init three_link`)
    (top_level,) = [n for n in names if n.endswith("top_level.txt")] or [None]
    if top_level:
        assert zipfile.ZipFile(whl).read(top_level).decode().split() == ["ncptc_jax"]


# ----------------------------------------------------------------------------- imports
PKG = ROOT / "ncptc_jax"


def _modules():
    """(dotted name, path) of every module of ncptc_jax."""
    out = []
    for p in sorted(PKG.rglob("*.py")):
        parts = p.relative_to(ROOT).with_suffix("").parts
        out.append((".".join(parts[:-1] if parts[-1] == "__init__" else parts), p))
    return out


def _imports(path):
    """(the tree, [(modules, lazy, line)]) of a file's absolute imports: `import a.b` gives
    [a.b], `from a import b` gives [a, a.b] (b may be a module); lazy: inside a function
    or a try block (an optional feature's import)."""
    tree = ast.parse(path.read_text(), str(path))
    out = []

    def visit(node, lazy):
        for ch in ast.iter_child_nodes(node):
            if isinstance(ch, ast.Import):
                out.extend(([a.name], lazy, ch.lineno) for a in ch.names)
            elif isinstance(ch, ast.ImportFrom) and ch.level == 0 and ch.module:
                out.append(([ch.module, *(f"{ch.module}.{a.name}" for a in ch.names)], lazy, ch.lineno))
            visit(ch, lazy or isinstance(ch, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda, ast.Try)))

    visit(tree, False)
    return tree, out


def test_no_module_switches_the_matplotlib_backend_or_imports_pyplot():
    """Figures are standalone matplotlib Figures (app/figures.py): importing the library
    must not change a notebook's backend, so no module calls matplotlib.use or imports
    pyplot / pylab (which picks and may switch a backend)."""
    bad = []
    for name, path in _modules():
        tree, imports = _imports(path)
        for mods, _, line in imports:
            if any(m in ("matplotlib.pyplot", "pylab") or m.startswith("matplotlib.pyplot.") for m in mods):
                bad.append(f"{name}:{line}: imports pyplot")
        for node in ast.walk(tree):
            if isinstance(node, ast.Call):
                f = node.func
                if (isinstance(f, ast.Attribute) and f.attr in ("use", "switch_backend")) \
                        and isinstance(f.value, ast.Name) and f.value.id in ("matplotlib", "mpl", "plt"):
                    bad.append(f"{name}:{node.lineno}: {f.value.id}.{f.attr}(...)")
    assert not bad, bad


def test_importing_the_package_and_drawing_leaves_the_matplotlib_backend_alone(tmp_path):
    """In a fresh interpreter with MPLBACKEND = svg (a backend without a display, not
    Agg): importing every module of ncptc_jax and writing a PNG figure keeps the backend
    and never loads pyplot."""
    code = f"""
import importlib, sys
import matplotlib
before = matplotlib.rcParams["backend"]
for name in {[n for n, _ in _modules()]!r}:
    importlib.import_module(name)
from ncptc_jax.app import figures
figures.latency_figure([10.0, 20.0, 900.0], 1000.0, {str(tmp_path / "latency.png")!r})
print(before, matplotlib.rcParams["backend"], matplotlib.get_backend(), "matplotlib.pyplot" in sys.modules)
"""
    env = {**os.environ, "MPLBACKEND": "svg", "JAX_PLATFORMS": "cpu"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.split()[-4:] == ["svg", "svg", "svg", "False"], r.stdout
    assert (tmp_path / "latency.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# the import names that are not their distribution's name; every other import name is its
# distribution's (PEP 503-normalised)
DISTRIBUTION = {"mujoco.mjx": "mujoco-mjx", "pinocchio": "pin", "yaml": "pyyaml", "tomli_w": "tomli-w",
                "PIL": "pillow", "sklearn": "scikit-learn"}


def _norm(name):
    return re.sub(r"[-_.]+", "-", name).lower()


def _requirement_names(reqs):
    return {_norm(re.match(r"[A-Za-z0-9][A-Za-z0-9._-]*", r.strip()).group(0)) for r in reqs}


def test_every_third_party_import_is_a_declared_dependency():
    """Every third-party module ncptc_jax imports is declared in pyproject.toml: in
    [project] dependencies, or, for an import inside a function or a try block (an
    optional feature loaded when used), in an extra of [project.optional-dependencies]."""
    proj = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = _requirement_names(proj["dependencies"])
    extras = set().union(*(_requirement_names(v) for k, v in proj.get("optional-dependencies", {}).items()
                           if k not in ("test", "docs")))
    bad, seen = [], set()
    for name, path in _modules():
        for mods, lazy, line in _imports(path)[1]:
            for m in mods:
                top = m.split(".")[0]
                if top in sys.stdlib_module_names or top in ("ncptc_jax", "__future__"):
                    continue
                key = next((k for k in sorted(DISTRIBUTION, key=len, reverse=True)
                            if m == k or m.startswith(k + ".")), None)
                if key is None and m is not mods[0]:
                    continue  # `from a import b`: a's distribution, unless DISTRIBUTION names a.b
                dist = _norm(DISTRIBUTION.get(key, DISTRIBUTION.get(top, top)))
                seen.add(dist)
                if dist in core or (lazy and dist in extras):
                    continue
                where = "[project] dependencies" if not lazy else "dependencies or an extra"
                bad.append(f"{name}:{line}: imports {m} (distribution {dist}), not in {where}")
    assert not bad, "\n".join(bad)
    assert {"jax", "numpy", "mujoco", "mujoco-mjx", "matplotlib", "pyarrow", "scipy"} <= seen, seen
