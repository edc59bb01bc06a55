"""The configs shipped with the library, found the same way from a checkout and from an
installed wheel.

The repository keeps one copy of them, in its top-level `configs/` folder. A wheel built
from it carries them as package data, `ncptc_jax/shipped_configs/` (copied there at build
time by `setup.py`), so that `ncptc bench` and `ncptc run case1_regulation` work without
a checkout; an editable install or a plain checkout reads `configs/` itself.
"""
from __future__ import annotations

from pathlib import Path

_PACKAGE = Path(__file__).resolve().parents[1]


def shipped_dir() -> Path:
    """The folder of the shipped configs (package data first, then the checkout's)."""
    for d in (_PACKAGE / "shipped_configs", _PACKAGE.parent / "configs"):
        if (d / "case1_regulation.toml").is_file():
            return d
    raise FileNotFoundError("the shipped configs are missing: neither ncptc_jax/shipped_configs (an installed "
                            "wheel) nor the checkout's configs/ folder holds case1_regulation.toml")


def shipped_names() -> list[str]:
    """Names of the shipped configs, e.g. 'case1_regulation', 'faults/case1_disturbance'."""
    d = shipped_dir()
    return sorted(str(p.relative_to(d).with_suffix("")) for p in d.rglob("*.toml"))


def shipped_config(name: str) -> Path:
    """Path of the shipped config `name` (with or without '.toml')."""
    d = shipped_dir()
    p = d / (name if name.endswith(".toml") else f"{name}.toml")
    if not p.is_file():
        raise FileNotFoundError(f"no shipped config {name!r}; shipped: {shipped_names()}")
    return p
