"""Packaging: every package folder is installed, and the built wheel holds what the CLI imports."""

from __future__ import annotations

import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from linebackend.cli import SUBCOMMAND_MODULES

ROOT = Path(__file__).resolve().parent.parent


def configured_packages() -> dict[str, Path]:
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    package_dir = setuptools["package-dir"]
    out = {}
    for name in setuptools["packages"]:
        parent = max((p for p in package_dir if name == p or name.startswith(p + ".")), key=len)
        rest = name[len(parent):].lstrip(".").replace(".", "/")
        out[name] = ROOT / package_dir[parent] / rest
    return out


def test_every_package_folder_is_listed_in_pyproject():
    packages = configured_packages()
    for name, folder in packages.items():
        assert (folder / "__init__.py").is_file(), (name, folder)
    for top in ("linebackend", "factors", "datasets"):
        for init in (ROOT / top).rglob("__init__.py"):
            assert init.parent in packages.values(), f"{init.parent} is not installed"
    for module in SUBCOMMAND_MODULES:
        assert module.rsplit(".", 1)[0] in packages


@pytest.mark.slow
def test_built_wheel_contains_the_mapped_subpackages_and_baselines(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                    "-q", "-w", str(tmp_path), str(ROOT)], check=True)
    (wheel,) = tmp_path.glob("linebackend-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for required in ("linebackend/commands/demo.py", "linebackend/factors/line_reprojection.py",
                     "linebackend/datasets/synthetic.py", "linebackend/baselines/quick.json",
                     "linebackend/py.typed"):
        assert required in names, required
    assert not any(n.startswith(("datasets/", "factors/", "tests/")) for n in names)


def test_factors_package_exports_the_public_names_of_its_submodules():
    import inspect

    import linebackend.factors as factors
    from linebackend.factors import (  # the imports a new user writes first
        LineReprojectionBatch,
        custom,
        keys,
        line_prior,
        line_prior_factor,
        line_reprojection,
        line_reprojection_factor,
    )

    assert LineReprojectionBatch is line_reprojection.LineReprojectionBatch
    assert line_reprojection_factor is line_reprojection.line_reprojection_factor
    assert line_prior_factor is line_prior.line_prior_factor

    assert len(set(factors.__all__)) == len(factors.__all__)
    for name in factors.__all__:
        assert hasattr(factors, name), name
    for module in (custom, keys, line_prior, line_reprojection):
        for name, value in vars(module).items():
            defined_here = getattr(value, "__module__", None) == module.__name__
            if name.startswith("_") or not defined_here:
                continue
            if inspect.isfunction(value) or inspect.isclass(value):
                assert name in factors.__all__, f"{module.__name__}.{name} is not exported"
                assert getattr(factors, name) is value
    namespace: dict = {}
    exec("from linebackend.factors import *", namespace)
    assert {"line_reprojection_factor", "LineReprojectionBatch", "line_prior_factor",
            "pose_key"} <= set(namespace)
