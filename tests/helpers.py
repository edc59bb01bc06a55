"""Shared test helpers: small configs built from the shipped ones."""
import copy
import pathlib
import tomllib

from ncptc_jax.config import validate

ROOT = pathlib.Path(__file__).resolve().parents[1]


def raw_config(name="case1_regulation"):
    with open(ROOT / "configs" / f"{name}.toml", "rb") as fh:
        return tomllib.load(fh)


def short_config(name="case1_regulation", horizon=1.0, **overrides):
    """A validated config with a short horizon; overrides: {'section.key': value}."""
    raw = copy.deepcopy(raw_config(name))
    raw["run"]["horizon"] = horizon
    raw["learning"]["T_e"] = min(raw["learning"]["T_e"], horizon)
    for k, v in overrides.items():
        sec, key = k.split(".")
        raw.setdefault(sec, {})[key] = v
    cfg = validate(raw)
    cfg["_path"] = name
    return cfg
