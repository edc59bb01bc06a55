import os

# 4 host devices for the sharding tests; LLVM at -O0: the suite is bound by XLA's compile
# time (most tests compile a program and run it for a few steps), which -O0 shortens, and
# the tests compare values, never speed (benchmarks/ measures that)
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4 --xla_backend_optimization_level=0")
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import pathlib  # noqa: E402

import pytest  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture
def case1_path():
    return ROOT / "configs" / "case1_regulation.toml"


@pytest.fixture
def case2_path():
    return ROOT / "configs" / "case2_tracking.toml"


@pytest.fixture(autouse=True, scope="module")
def _fresh_jax_caches():
    """Drop compiled executables after each test module: under the full suite, jaxlib
    0.10.2's CPU compiler segfaulted late in the run (after hundreds of compilations in one
    process) while each module passes alone."""
    yield
    jax.clear_caches()
