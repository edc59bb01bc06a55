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


# ----------------------------------------------------------------------------- the import graph
def _module_name(path: pathlib.Path, pkg: pathlib.Path) -> str:
    parts = list(path.relative_to(pkg.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules(pkg: pathlib.Path = PKG) -> dict:
    """{module name: its parsed AST} of every module of the package."""
    return {_module_name(p, pkg): ast.parse(p.read_text()) for p in sorted(pkg.rglob("*.py"))}


def _bindings(tree, modules) -> tuple[set, dict]:
    """(the package's modules that `tree` imports anywhere, module level or in a function;
    {local name: the package module it names}). `from a import b` imports the module a.b
    where that is one, else a; `import a.b.c` imports a.b.c and binds `a`."""
    deps, names = set(), {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "ncptc_jax":
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                if sub in modules:
                    deps.add(sub)
                    names[a.asname or a.name] = sub
                elif node.module in modules:
                    deps.add(node.module)
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name in modules:
                    deps.add(a.name)
                    names[a.asname or "ncptc_jax"] = a.name if a.asname else "ncptc_jax"
    return deps, names


def _graph(modules) -> dict:
    """{module: the package modules it imports}, the package root included."""
    return {m: _bindings(tree, modules)[0] - {m} for m, tree in modules.items()}


def _cycles(graph) -> list:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = set()
                    while True:
                        x = stack.pop()
                        on.discard(x)
                        comp.add(x)
                        if x == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
            elif w not in graph:
                continue
            elif w not in index:
                index[w] = low[w] = len(index)
                stack.append(w)
                on.add(w)
                work.append((w, iter(sorted(graph[w]))))
            elif w in on:
                low[v] = min(low[v], index[w])
    return sorted(out)


def _private_imports(modules) -> list:
    """Every use of another package module's private member (a name with one leading
    underscore): `from ncptc_jax.x import _name`, or `mod._name` where `mod` names a module
    of the package (by any alias, or a dotted path from `import ncptc_jax.x`). A private
    module alias of a public module (`from ncptc_jax.app import build as _build`) is not one."""
    private = lambda n: n.startswith("_") and not (n.startswith("__") and n.endswith("__"))
    bad = []
    for m, tree in modules.items():
        _, names = _bindings(tree, modules)

        def target(node):
            if isinstance(node, ast.Name):
                return names.get(node.id)
            if isinstance(node, ast.Attribute):
                base = target(node.value)
                return f"{base}.{node.attr}" if base and f"{base}.{node.attr}" in modules else None
            return None

        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "ncptc_jax":
                bad += [f"{m}:{node.lineno}: from {node.module} import {a.name}" for a in node.names
                        if private(a.name) and f"{node.module}.{a.name}" not in modules and node.module != m]
            elif isinstance(node, ast.Attribute) and private(node.attr):
                mod = target(node.value)
                if mod and mod != m and f"{mod}.{node.attr}" not in modules:
                    bad.append(f"{m}:{node.lineno}: {mod}.{node.attr}")
    return bad


def test_no_import_cycle():
    """No module reaches itself through the modules it imports (at module level or in a
    function): the import graph of the package, its root included, has no cycle."""
    floor = lambda m: FLOORS.get(m.split(".")[1], "root") if "." in m else "root"
    cycles = _cycles(_graph(_modules()))
    assert not cycles, "\n".join(" <-> ".join(f"{m} ({floor(m)})" for m in c) for c in cycles)


def test_no_module_imports_a_private_member_of_another():
    bad = _private_imports(_modules())
    assert not bad, "\n".join(bad)


def test_the_leaves_import_nothing_of_the_package():
    """app/io.py (atomic files, TOML) and models/numbers.py (plain-number helpers) are
    imported from every floor and import no module of the package."""
    modules = _modules()
    for leaf in ("ncptc_jax.app.io", "ncptc_jax.models.numbers"):
        assert _graph(modules)[leaf] == set(), leaf


def test_the_graph_rules_themselves():
    """The cycle search and the private-member scan on small made-up modules."""
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set(), "c": {"a", "b"}}) == []
    src = {
        "ncptc_jax": "",
        "ncptc_jax.sim": "",
        "ncptc_jax.sim.rollout": "def _step(): pass\ndef step(): _step()\n",
        "ncptc_jax.tune": "",
        "ncptc_jax.tune.a": "from ncptc_jax.sim import rollout\nrollout._step()\n",
        "ncptc_jax.tune.b": "def f():\n    from ncptc_jax.sim.rollout import _step\n",
        "ncptc_jax.tune.c": "import ncptc_jax.sim.rollout\nncptc_jax.sim.rollout._step()\n",
        "ncptc_jax.tune.d": "from ncptc_jax.sim import rollout as _r\n_r.step()\nx = []\nx._y = 1\n",
        "ncptc_jax.tune.e": "from ncptc_jax import sim\nsim.rollout.__name__\n",
    }
    modules = {m: ast.parse(s) for m, s in src.items()}
    bad = _private_imports(modules)
    assert [b.split(":")[0] for b in bad] == ["ncptc_jax.tune.a", "ncptc_jax.tune.b", "ncptc_jax.tune.c"], bad
    assert _graph(modules)["ncptc_jax.tune.b"] == {"ncptc_jax.sim.rollout"}
    assert _graph(modules)["ncptc_jax.tune.e"] == {"ncptc_jax.sim"}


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
