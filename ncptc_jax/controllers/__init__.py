"""Controllers behind one interface (base.Controller), each registered with its config
table, gains builder and tuning map (registry). Importing this package registers the
library's controllers; the order here is the default comparison order.

To add a controller: write its module (the controller, its gains NamedTuple, its `Field`
table, a builder and a `registry.register(...)` call) and import it below.
"""
from ncptc_jax.controllers import nclptc  # noqa: F401  (registers nclptc)
from ncptc_jax.controllers import baselines  # noqa: F401  (registers ftsmc, ftsmppc, gclftc, slotine_li, composite_learning)
from ncptc_jax.controllers.registry import ConfigError, ControllerEntry, get, names, register

__all__ = ["ConfigError", "ControllerEntry", "get", "names", "register"]
