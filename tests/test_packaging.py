"""The Makefile and pyproject.toml agree with each other and with the environment CI tests."""

import re
import shutil
import subprocess
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]
MAKEFILE = (ROOT / "Makefile").read_text()
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def _requirements() -> dict[str, Requirement]:
    reqs = list(PROJECT["dependencies"])
    for extra in PROJECT["optional-dependencies"].values():
        reqs += extra
    return {Requirement(r).name: Requirement(r) for r in reqs}


def test_the_torch_that_setup_installs_meets_the_pin():
    (version,) = re.findall(r"pip install -q torch==(\S+)", MAKEFILE)
    assert _requirements()["torch"].specifier.contains(version)


def test_the_installed_packages_meet_the_pins():
    """The environment the tests run in is one the pins allow (the tested range)."""
    outside = []
    for name, req in _requirements().items():
        try:
            version = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue  # an extra not installed here
        if not req.specifier.contains(version.split("+")[0], prereleases=True):
            outside.append(f"{name} {version} not in {req.specifier}")
    assert not outside, outside


def test_rerun_has_an_upper_bound():
    assert any(spec.operator == "<" for spec in _requirements()["rerun-sdk"].specifier)


def test_setup_installs_the_extras_it_names():
    (extras,) = re.findall(r"pip install -q -e '\.\[([^\]]+)\]'", MAKEFILE)
    assert set(extras.split(",")) == set(PROJECT["optional-dependencies"])


def _targets() -> list[str]:
    return re.findall(r"^([a-z][a-z0-9-]*):(?!=)", MAKEFILE, re.M)


def test_every_phony_target_is_defined_once():
    phony = re.search(r"^\.PHONY:((?:.*\\\n)*.*)", MAKEFILE, re.M)[1].replace("\\\n", " ").split()
    targets = _targets()
    assert len(targets) == len(set(targets)), "a target is defined twice"
    assert set(phony) <= set(targets), set(phony) - set(targets)


def test_no_copying_between_sweep_folders_in_make():
    assert "cp -rn" not in MAKEFILE  # cross-sweep reuse is `gatelord sweep --reuse DIR`


@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_make_bench_runs_every_benchmark():
    dry = subprocess.run(["make", "-n", "bench", "STAMP=/dev/null"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout
    for script in sorted((ROOT / "benchmarks").glob("bench_*.py")):
        assert f"benchmarks/{script.name}" in dry
