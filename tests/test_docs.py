"""The documentation site (mkdocs.yml, docs/): it builds in strict mode (a broken link,
anchor or docstring fails), its API reference covers every name of ncptc_jax.__all__, the
results pages and the README's headline table are what docs/gen_results.py makes of the
committed result files, and no page speaks of rounds or sessions."""
import ast
import importlib.util
import os
import pathlib
import re
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
# the words a library's documentation has no use for (the same pattern as the repository's hook)
NOTEBOOK_WORDS = re.compile(r"\b(this|last|previous|earlier|next) (round|session)\b|\bsession [0-9]|\bround[ _]?[0-9]")


def _public_names() -> list[str]:
    """ncptc_jax.__all__, read from the source (no import)."""
    tree = ast.parse((ROOT / "ncptc_jax" / "__init__.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "__all__" for t in node.targets):
            return list(ast.literal_eval(node.value))
    raise AssertionError("ncptc_jax/__init__.py has no __all__")


def _generator():
    spec = importlib.util.spec_from_file_location("gen_results", ROOT / "docs" / "gen_results.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    out = tmp_path_factory.mktemp("site")
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=900,
                          env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    return proc, out


def test_the_site_builds_in_strict_mode(site):
    proc, out = site
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-6000:]
    for page in ("index.html", "method/index.html", "api/index.html", "results/index.html",
                 "notebooks/01_reproduce_paper/index.html"):
        assert (out / page).is_file(), page


def test_the_notebooks_are_rendered_with_their_outputs(site):
    proc, out = site
    assert proc.returncode == 0
    for nb in sorted((ROOT / "notebooks").glob("*.ipynb")):
        html = (out / "notebooks" / nb.stem / "index.html").read_text()
        assert "data:image/png" in html, f"{nb.name}: no figure in the rendered page"


def test_the_api_reference_documents_every_public_name(site):
    proc, out = site
    assert proc.returncode == 0
    ids = set(re.findall(r'id="([^"]+)"', (out / "api" / "index.html").read_text()))
    missing = [n for n in _public_names() if f"ncptc_jax.{n}" not in ids]
    assert not missing, f"ncptc_jax.__all__ names without an entry in docs/api.md: {missing}"


def test_public_functions_do_not_shadow_subpackages():
    """A public name of `ncptc_jax` that is also a subpackage's name is replaced by the
    module as soon as the subpackage is imported (and the API reference cannot tell them
    apart): no such name."""
    import pkgutil

    import ncptc_jax

    subs = {m.name for m in pkgutil.iter_modules(ncptc_jax.__path__) if m.ispkg}
    assert not subs & set(ncptc_jax.__all__)


def test_results_pages_are_generated():
    """The committed docs/results/*.md pages and the README's headline table equal what the
    generator makes of benchmarks/results/ now (`python docs/gen_results.py` rewrites them)."""
    gen = _generator()
    files = gen.build(ROOT)
    assert "README.md" in files and any(k.startswith("docs/results/") for k in files)
    stale = [rel for rel, text in files.items() if not (ROOT / rel).exists() or (ROOT / rel).read_text() != text]
    assert not stale, f"out of date (run `python docs/gen_results.py`): {stale}"
    assert gen.build(ROOT) == files  # a pure function of the files


def test_every_results_page_names_its_sources():
    gen = _generator()
    manifest = (ROOT / "benchmarks" / "results" / "MANIFEST.toml").read_text()
    for rel, text in gen.build(ROOT).items():
        if rel.startswith("docs/results/") and not rel.endswith("index.md"):
            assert "## Source files" in text, rel
            cited = re.findall(r"^\* `([^`]+)`", text.split("## Source files", 1)[1], re.M)
            assert cited and all(f'["{c}"]' in manifest for c in cited), rel


def test_no_page_speaks_of_rounds_or_sessions():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    bad = [f"{p.relative_to(ROOT)}:{i}: {line.strip()[:100]}" for p in pages
           for i, line in enumerate(p.read_text().splitlines(), 1) if NOTEBOOK_WORDS.search(line)]
    assert not bad, "\n".join(bad)
