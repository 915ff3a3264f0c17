"""What the wheel ships: our packages, no test doubles; benchmarks import no test module."""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

from setuptools import find_packages

REPO_ROOT = Path(__file__).resolve().parent.parent
TEST_DOUBLE_MARKERS = ("test double", "for protocol-level tests", "pytest")


def shipped_modules() -> list[Path]:
    config = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())
    include = config["tool"]["setuptools"]["packages"]["find"]["include"]
    packages = find_packages(where=REPO_ROOT, include=include)
    assert {"client", "server", "model", "retrieval_store"} <= set(packages)
    return [
        path
        for package in packages
        for path in (REPO_ROOT / package.replace(".", "/")).glob("*.py")
    ]


def test_no_test_doubles_in_the_wheel() -> None:
    doubles = [
        str(path.relative_to(REPO_ROOT))
        for path in shipped_modules()
        if any(
            marker in (ast.get_docstring(ast.parse(path.read_text())) or "").lower()
            for marker in TEST_DOUBLE_MARKERS
        )
        or path.stem in ("testing", "conftest", "live_server")
    ]
    assert doubles == [], f"test doubles in installed packages: {doubles}"


def test_benchmarks_import_no_test_module() -> None:
    test_modules = {path.stem for path in (REPO_ROOT / "tests").glob("*.py")}
    offenders = []
    for script in sorted((REPO_ROOT / "benchmarks").glob("*.py")):
        source = script.read_text()
        if '"tests"' in source:  # a sys.path entry pointing into tests/
            offenders.append(f"{script.name}: adds tests/ to sys.path")
        for node in ast.walk(ast.parse(source)):
            names = []
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            offenders += [
                f"{script.name}: imports {name}"
                for name in names
                if name.split(".")[0] in test_modules or name.startswith("tests")
            ]
    assert offenders == []
