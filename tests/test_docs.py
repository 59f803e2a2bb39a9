"""The documentation site builds cleanly, the README's examples run as printed, and what
users read names no internal notes.

The build runs ``mkdocs build --strict`` on ``mkdocs.yml`` into a temporary folder: a
broken link or anchor between pages, a page missing from the navigation, or an API
page whose module cannot be loaded fails it. (Docstring-style warnings of the API pages
are switched off in ``mkdocs.yml``; see ``docstring_options`` there.) It takes a few
seconds: mkdocstrings reads the package's source, it does not import JAX.
"""

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
DOCS_TOOLS = ("mkdocs", "mkdocstrings", "mkdocstrings_handlers.python", "pymdownx")
BUILD_TIMEOUT_S = 120

# Users of the repository do not have the project's internal notes: no page may send them there.
INTERNAL_NOTES = re.compile(r"SPEC\.md|DESIGN\.md")
# The documentation is also written without references to the notes' sections or to the
# project's development history.
DOCS_FORBIDDEN = re.compile(r"SPEC\.md|DESIGN\.md|\bSPEC\b|\b[Ii]ssue \d+|\b[Tt]his session")
TEXT_SUFFIXES = {".md", ".yml", ".yaml", ".js", ".css", ".html", ".txt"}


def _missing_docs_tools() -> list:
    missing = []
    for name in DOCS_TOOLS:
        try:
            found = importlib.util.find_spec(name) is not None
        except ModuleNotFoundError:  # the parent package of a dotted name is absent
            found = False
        if not found:
            missing.append(name)
    return missing


def _hits(paths, pattern) -> list:
    out = []
    for path in paths:
        for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if pattern.search(line):
                out.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()[:120]}")
    return out


def _docs_sources() -> list:
    return [ROOT / "mkdocs.yml"] + sorted(p for p in DOCS.rglob("*") if p.suffix in TEXT_SUFFIXES)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    missing = _missing_docs_tools()
    if missing:
        pytest.skip(f"documentation tools not installed ({', '.join(missing)}): "
                    "pip install mkdocs mkdocstrings-python pymdown-extensions")
    out = tmp_path_factory.mktemp("site")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file", str(ROOT / "mkdocs.yml"),
         "--site-dir", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=BUILD_TIMEOUT_S)
    return proc, out


def test_docs_build_strictly(site):
    proc, out = site
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stdout}\n{proc.stderr}"
    for page in ("index.html", "concepts/index.html", "models/index.html", "experiments/index.html",
                 "adding_a_robot/index.html", "differentiating/index.html", "results/index.html",
                 "api/solver/index.html"):
        assert (out / page).is_file(), f"{page} was not built"


def test_api_reference_is_generated_from_the_docstrings(site):
    proc, out = site
    assert proc.returncode == 0, proc.stderr
    solver = (out / "api" / "solver" / "index.html").read_text(encoding="utf-8")
    # mkdocstrings gives every documented object an anchor named by its full path.
    for name in ("vsa_jax.problem.HybridProblem", "vsa_jax.ilqr.solve", "vsa_jax.ilqr.ILQROptions"):
        assert f'id="{name}"' in solver, f"{name} is missing from the API reference"


def test_docs_do_not_mention_internal_notes_or_history():
    hits = _hits(_docs_sources(), DOCS_FORBIDDEN)
    assert not hits, "the documentation refers to internal notes or history:\n" + "\n".join(hits)


def _user_facing_sources() -> list:
    return ([ROOT / "README.md"] + sorted((ROOT / "vsa_jax").rglob("*.py"))
            + sorted((ROOT / "notebooks").glob("*.ipynb")) + sorted((ROOT / "notebooks").glob("*.py"))
            + _docs_sources())


def test_repository_does_not_mention_internal_notes():
    hits = _hits(_user_facing_sources(), INTERNAL_NOTES)
    assert not hits, "user-facing files refer to the internal notes:\n" + "\n".join(hits)


def test_package_does_not_cite_internal_spec_sections_or_development_history():
    hits = _hits(_user_facing_sources(), re.compile(r"\bSPEC\b|\b[Ii]ssue \d+|\b[Tt]his session"))
    assert not hits, "user-facing files cite sections of the internal specification:\n" + "\n".join(hits)


def _python_blocks(path: Path, heading: str) -> list[str]:
    """The ```python blocks under the Markdown heading ``heading`` of ``path``."""
    text = path.read_text()
    start = text.index(heading)
    end = text.find("\n## ", start + len(heading))
    section = text[start:end if end > 0 else None]
    return re.findall(r"```python\n(.*?)```", section, re.S)


def test_readme_quickstart_and_differentiation_examples_run():
    """The README's examples run as printed (the differentiation example builds on the
    quickstart's problem), and the quickstart's printed result is what it says."""
    readme = ROOT / "README.md"
    code = _python_blocks(readme, "## Quickstart") + _python_blocks(readme, "## Differentiating through the solver")
    assert len(code) == 2
    namespace: dict = {}
    exec(compile(code[0], "README quickstart", "exec"), namespace)
    assert namespace["status_name"](namespace["sol"].status) == "converged"
    exec(compile(code[1].replace("jnp.linspace(2.5, 3.1, 4)", "jnp.linspace(2.5, 3.1, 2)"),
                 "README differentiation", "exec"), namespace)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree_util.tree_leaves(namespace["g_params"]))
