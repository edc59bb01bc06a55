"""Build hook only (the project is declared in pyproject.toml): a wheel carries the
repository's shipped configs, `configs/**/*.toml`, as the package data
`ncptc_jax/shipped_configs/`, so that an installed `ncptc` finds them without a checkout
(ncptc_jax/app/shipped.py). The repository keeps a single copy, in `configs/`."""
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py


class BuildPyWithConfigs(build_py):
    def run(self):
        super().run()
        src = Path(__file__).resolve().parent / "configs"
        dst = Path(self.build_lib) / "ncptc_jax" / "shipped_configs"
        if src.is_dir() and not self.editable_mode:
            shutil.copytree(src, dst, dirs_exist_ok=True)


setup(cmdclass={"build_py": BuildPyWithConfigs})
