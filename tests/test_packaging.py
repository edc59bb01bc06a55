"""The wheel: only `ncptc_jax` as a top-level package, with the shipped MJCF and URDF models and
configs inside it, so that an installed `ncptc` needs no checkout."""
import shutil
import subprocess
import sys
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
