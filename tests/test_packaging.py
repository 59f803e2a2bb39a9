"""Packaging checks: the wheel's contents, the metadata, the dependency floors.

Two kinds of tests. Those marked ``source_tree`` read pyproject.toml, README.md, LICENSE,
CHANGELOG.md and ``.ci/run`` (and build a wheel with hatchling, ~1 s); they are skipped
where tests/ is not next to a source tree, e.g. in ``.ci/run``'s packaging step, which runs a
copy of tests/ against the installed wheel. The others inspect the installed package and
its metadata and run anywhere; two of them only where ``.ci/run`` asks for them:
``VSA_JAX_EXPECT_INSTALLED=1`` (the package under test is an installed wheel, not the
source tree) and ``VSA_JAX_EXPECT_FLOORS=1`` (every runtime dependency is installed at its
floor).
"""

from __future__ import annotations

import importlib
import importlib.metadata as md
import json
import os
import pkgutil
import re
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.version import Version

import vsa_jax

ROOT = Path(__file__).resolve().parents[1]
IN_SOURCE_TREE = (ROOT / "pyproject.toml").is_file() and (ROOT / "vsa_jax" / "__init__.py").is_file()
source_tree = pytest.mark.skipif(not IN_SOURCE_TREE, reason="needs the source tree next to tests/")

# Distribution name -> import name, where they differ.
IMPORT_NAMES: dict[str, str] = {}


def _pyproject() -> dict:
    try:
        import tomllib
    except ImportError:  # Python 3.10
        tomllib = pytest.importorskip("tomli")
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)


def floors_of(requirements) -> dict[str, Version]:
    """For each requirement whose marker holds here (extras excluded), its highest '>=' bound."""
    floors: dict[str, Version] = {}
    for text in requirements:
        req = Requirement(text)
        if req.marker is not None and not req.marker.evaluate({"extra": ""}):
            continue
        bounds = [Version(s.version) for s in req.specifier if s.operator == ">="]
        assert len(bounds) == 1, f"dependency {text!r} has no single '>=' floor"
        floors[req.name] = max(floors.get(req.name, bounds[0]), bounds[0])
    return floors


def _installed_runtime_requirements() -> list[str]:
    return [r for r in md.requires("vsa_jax") or [] if "extra ==" not in r]


# --------------------------------------------------------------------------------------
# against the source tree
# --------------------------------------------------------------------------------------


@source_tree
def test_every_runtime_dependency_has_one_floor_and_the_ci_installs_exactly_those():
    deps = _pyproject()["project"]["dependencies"]
    expected = floors_of(deps)
    assert set(expected) == {Requirement(d).name for d in deps}  # none lost to its marker
    for text in deps:
        assert all(s.operator == ">=" for s in Requirement(text).specifier), (
            f"{text!r}: only '>=' floors (an upper bound or a pin belongs in a constraints file)")
    out = subprocess.run(["bash", str(ROOT / ".ci" / "run"), "--print-floors"], capture_output=True, text=True,
                         env=dict(os.environ, PYTHON=sys.executable), timeout=60, check=True).stdout
    pins = {}
    for line in out.split():
        name, _, version = line.partition("==")
        pins[name] = Version(version)
    assert pins == expected


@source_tree
def test_ci_runs_exactly_the_readme_test_command():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    match = re.search(r"Run the tests:\s*```bash\n(.+?)\n```", readme)
    assert match, "README.md: no test command after 'Run the tests:'"
    command = match.group(1).strip()
    ci_lines = [line.strip() for line in (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()]
    assert command in ci_lines, f".ci/run does not run README.md's test command {command!r}"


@source_tree
def test_license_file_matches_the_license_field():
    project = _pyproject()["project"]
    assert project["license"] == "MIT"
    assert project["license-files"] == ["LICENSE"]
    text = (ROOT / "LICENSE").read_text(encoding="utf-8")
    assert text.splitlines()[0] == "MIT License"
    assert "Permission is hereby granted, free of charge" in text
    assert re.search(r"^Copyright \(c\) \d{4} ", text, re.M)


@source_tree
def test_python_classifiers_start_at_requires_python_and_have_no_gaps():
    project = _pyproject()["project"]
    lowest = re.fullmatch(r">=\s*3\.(\d+)", project["requires-python"])
    assert lowest, project["requires-python"]
    minors = sorted(int(m) for c in project["classifiers"]
                    for m in re.findall(r"^Programming Language :: Python :: 3\.(\d+)$", c))
    assert minors and minors[0] == int(lowest.group(1))
    assert minors == list(range(minors[0], minors[-1] + 1))
    # per-Python floors (markers) only for declared Pythons
    for text in project["dependencies"]:
        for minor in re.findall(r"python_version\s*>=\s*'3\.(\d+)'", text):
            assert int(minor) in minors, text


@source_tree
def test_changelog_has_an_unreleased_section_and_one_for_this_version():
    text = (ROOT / "CHANGELOG.md").read_text(encoding="utf-8")
    assert re.search(r"^## \[Unreleased\]", text, re.M)
    version = _pyproject()["project"]["version"]
    assert re.search(rf"^## \[{re.escape(version)}\]", text, re.M), f"CHANGELOG.md has no section for {version}"


@source_tree
def test_every_python_directory_of_the_package_is_a_regular_package():
    for d in sorted({p.parent for p in (ROOT / "vsa_jax").rglob("*.py")}):
        if "__pycache__" not in d.parts:
            assert (d / "__init__.py").is_file(), f"{d.relative_to(ROOT)} has modules but no __init__.py"


@source_tree
def test_wheel_contains_py_typed_every_module_and_the_metadata(tmp_path):
    pytest.importorskip("hatchling", reason="hatchling (dev extra) builds the wheel")
    subprocess.run([sys.executable, "-m", "hatchling", "build", "-t", "wheel", "-d", str(tmp_path)],
                   cwd=ROOT, check=True, capture_output=True, timeout=120)
    (wheel,) = tmp_path.glob("vsa_jax-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        (metadata,) = [n for n in names if n.endswith(".dist-info/METADATA")]
        meta = zf.read(metadata).decode()
    # every module and the shipped MJCF models
    expected = {p.relative_to(ROOT).as_posix() for pattern in ("*.py", "*.xml")
                for p in (ROOT / "vsa_jax").rglob(pattern) if "__pycache__" not in p.parts}
    assert "vsa_jax/py.typed" in names
    assert {f"{p}/__init__.py" for p in ("vsa_jax", "vsa_jax/models", "vsa_jax/learning", "vsa_jax/experiments",
                                         "vsa_jax/plotting")} <= names
    assert expected <= names, f"missing from the wheel: {sorted(expected - names)}"
    assert not [n for n in names if n.startswith(("tests/", "notebooks/", "benchmarks/"))]
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    assert "License-Expression: MIT" in meta
    project = _pyproject()["project"]
    requires = [line.removeprefix("Requires-Dist: ") for line in meta.splitlines()
                if line.startswith("Requires-Dist: ") and "extra ==" not in line]
    assert sorted(map(str, map(Requirement, requires))) == sorted(map(str, map(Requirement, project["dependencies"])))
    assert f"Requires-Python: {project['requires-python']}" in meta


# --------------------------------------------------------------------------------------
# against the installed package (anywhere)
# --------------------------------------------------------------------------------------


def test_installed_package_is_typed_and_versioned():
    assert (Path(vsa_jax.__file__).parent / "py.typed").is_file()
    assert vsa_jax.__version__ == md.version("vsa_jax")
    (script,) = [e for e in md.entry_points(group="console_scripts") if e.name == "vsa-bench"]
    assert script.value == "vsa_jax.cli:main"


def test_runtime_dependencies_import():
    # e.g. optax imports chex, which must suit the installed jax (an old chex does not).
    for name in floors_of(_installed_runtime_requirements()):
        importlib.import_module(IMPORT_NAMES.get(name, name))


def test_every_module_of_the_package_imports():
    names = [m.name for m in pkgutil.walk_packages(vsa_jax.__path__, "vsa_jax.")]
    assert {"vsa_jax.models", "vsa_jax.learning", "vsa_jax.experiments", "vsa_jax.plotting"} <= set(names)
    for name in names:
        importlib.import_module(name)


@pytest.mark.skipif(os.environ.get("VSA_JAX_EXPECT_INSTALLED") != "1",
                    reason="only where .ci/run tests the installed wheel")
def test_the_package_under_test_is_the_installed_wheel():
    here = Path(vsa_jax.__file__).resolve().parent
    site = Path(sysconfig.get_paths()["purelib"]).resolve()
    assert here == site / "vsa_jax", f"imported {here}, not the installed package in {site}"
    files = {f.as_posix() for f in md.files("vsa_jax") or []}
    assert "vsa_jax/py.typed" in files
    for sub in ("models", "learning", "experiments", "plotting"):
        assert f"vsa_jax/{sub}/__init__.py" in files
    direct_url = json.loads(md.distribution("vsa_jax").read_text("direct_url.json") or "{}")
    assert not direct_url.get("dir_info", {}).get("editable"), "an editable install"


@pytest.mark.skipif(os.environ.get("VSA_JAX_EXPECT_FLOORS") != "1",
                    reason="only in .ci/run's lowest-versions environment")
def test_runtime_dependencies_are_installed_at_their_floors():
    floors = floors_of(_installed_runtime_requirements())
    installed = {name: Version(md.version(name)) for name in floors}
    assert installed == floors
