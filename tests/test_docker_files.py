"""Lint of docker/ (no Docker engine runs here): what the images copy exists, the entry
point is `python -m server` on the exposed port, health checks hit /healthz, the
torch pin matches pyproject.toml, and compose parses and points at these files.
"""

from __future__ import annotations

import fnmatch
import re
import shlex
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml

REPO_ROOT = Path(__file__).resolve().parent.parent
DOCKER = REPO_ROOT / "docker"
DOCKERFILES = ["Dockerfile.cpu", "Dockerfile.cuda"]
PORT = 8000
GRPC_PORT = 50051  # server.settings' default RICL_GRPC_PORT


def instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with line continuations joined and comments dropped."""
    lines, current = [], ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not current and (not line or line.startswith("#")):
            continue
        if line.startswith("#"):
            continue
        current += line[:-1] + " " if line.endswith("\\") else line
        if not line.endswith("\\"):
            lines.append(current)
            current = ""
    result = []
    for line in lines:
        keyword, _, rest = line.partition(" ")
        result.append((keyword.upper(), rest.strip()))
    return result


def args(path: Path) -> dict[str, str]:
    found = {}
    for keyword, rest in instructions(path):
        if keyword == "ARG" and "=" in rest:
            name, _, value = rest.partition("=")
            found[name] = value.strip('"')
    return found


def dockerignore_patterns() -> list[str]:
    path = REPO_ROOT / ".dockerignore"
    if not path.exists():
        return []
    return [
        line.strip()
        for line in path.read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]


def ignored(relative: str, patterns: list[str]) -> bool:
    return any(
        fnmatch.fnmatch(relative, p) or fnmatch.fnmatch(relative.split("/")[0], p)
        for p in patterns
        if not p.startswith("!")
    )


def pyproject() -> dict[str, Any]:
    return tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())


@pytest.mark.parametrize("name", DOCKERFILES)
def test_copied_paths_exist_and_are_in_the_build_context(name: str) -> None:
    patterns = dockerignore_patterns()
    copies = [rest for keyword, rest in instructions(DOCKER / name) if keyword in ("COPY", "ADD")]
    assert copies, f"{name} copies nothing"
    for rest in copies:
        parts = [p for p in shlex.split(rest) if not p.startswith("--")]
        if any(p.startswith("--from") for p in shlex.split(rest)):
            continue  # from another stage or image, not the build context
        for source in parts[:-1]:
            assert (REPO_ROOT / source).exists(), f"{name}: COPY {source}: not in the repo"
            assert not ignored(source.rstrip("/").removeprefix("./"), patterns), (
                f"{name}: COPY {source} is excluded by .dockerignore"
            )


@pytest.mark.parametrize("name", DOCKERFILES)
def test_every_python_package_is_copied(name: str) -> None:
    """pip install . needs every package pyproject.toml lists."""
    copied = {
        shlex.split(rest)[0].rstrip("/").removeprefix("./")
        for keyword, rest in instructions(DOCKER / name)
        if keyword == "COPY"
    }
    packages = [
        p.rstrip("*") for p in pyproject()["tool"]["setuptools"]["packages"]["find"]["include"]
    ]
    assert set(packages) <= copied, set(packages) - copied
    assert "pyproject.toml" in copied


@pytest.mark.parametrize("name", DOCKERFILES)
def test_entry_point_port_volume_and_healthcheck(name: str) -> None:
    steps = instructions(DOCKER / name)
    cmd = [rest for keyword, rest in steps if keyword == "CMD"]
    assert len(cmd) == 1
    command = yaml.safe_load(cmd[0])  # the exec (JSON array) form
    assert isinstance(command, list), "use the exec form so uvicorn gets the signals"
    # server/serve.py: plain `uvicorn server.app:app` lacks the slow-client deadlines
    assert command[:3] == ["python", "-m", "server"]
    assert command[command.index("--host") + 1] == "0.0.0.0"
    assert int(command[command.index("--port") + 1]) == PORT
    assert [rest for keyword, rest in steps if keyword == "EXPOSE"] == [f"{PORT} {GRPC_PORT}"]
    env = " ".join(rest for keyword, rest in steps if keyword == "ENV")
    assert "RICL_DATA_DIR=/data" in env
    assert "RICL_GRPC_HOST=0.0.0.0" in env, "the gRPC face binds 127.0.0.1 unless told"
    assert any(keyword == "VOLUME" and "/data" in rest for keyword, rest in steps)
    health = [rest for keyword, rest in steps if keyword == "HEALTHCHECK"]
    assert len(health) == 1 and f"127.0.0.1:{PORT}/healthz" in health[0]
    installs = " ".join(rest for keyword, rest in steps if keyword == "RUN")
    assert "curl" in installs, "the health check runs curl: install it"


def test_cpu_base_image_and_index() -> None:
    steps = instructions(DOCKER / "Dockerfile.cpu")
    assert steps[0] == ("FROM", "python:3.11-slim")
    assert args(DOCKER / "Dockerfile.cpu")["TORCH_INDEX"] == "https://download.pytorch.org/whl/cpu"


def test_cuda_base_image_and_index() -> None:
    steps = instructions(DOCKER / "Dockerfile.cuda")
    base = steps[0][1]
    assert steps[0][0] == "FROM" and re.match(r"nvidia/cuda:[\d.]+-(cudnn-)?runtime-", base)
    index = args(DOCKER / "Dockerfile.cuda")["TORCH_INDEX"]
    assert re.fullmatch(r"https://download\.pytorch\.org/whl/cu\d+", index)
    assert "python3.11" in " ".join(rest for keyword, rest in steps if keyword == "RUN")


@pytest.mark.parametrize("name", DOCKERFILES)
def test_torch_pin_matches_pyproject(name: str) -> None:
    pins = [d for d in pyproject()["project"]["dependencies"] if d.startswith("torch")]
    assert len(pins) == 1 and pins[0].startswith("torch==")
    assert args(DOCKER / name)["TORCH_VERSION"] == pins[0].removeprefix("torch==")
    runs = " ".join(rest for keyword, rest in instructions(DOCKER / name) if keyword == "RUN")
    torch_install = runs.index("torch==${TORCH_VERSION}")
    project_install = re.search(r"pip install \"?\.", runs)
    assert project_install, "the image installs the project"
    assert torch_install < project_install.start(), "torch (pinned build) goes in first"


def compose() -> dict[str, Any]:
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


def test_compose_parses_and_builds_from_existing_dockerfiles() -> None:
    services = compose()["services"]
    assert {"server", "sim-client"} <= set(services)
    for name, service in services.items():
        build = service["build"]
        context = (DOCKER / build["context"]).resolve()
        assert context == REPO_ROOT, f"{name}: build context must be the repo root"
        dockerfile = re.sub(r"\$\{[A-Z_]+:-([^}]+)\}", r"\1", build["dockerfile"])
        assert (context / dockerfile).exists(), f"{name}: {dockerfile} does not exist"


def test_compose_server_health_volume_and_port() -> None:
    config = compose()
    server = config["services"]["server"]
    assert f"{PORT}:{PORT}" in server["ports"]
    assert f"{GRPC_PORT}:{GRPC_PORT}" in server["ports"]
    assert server["environment"]["RICL_DATA_DIR"] == "/data"
    assert server["environment"]["RICL_GRPC_HOST"] == "0.0.0.0"
    volume, _, mount = server["volumes"][0].partition(":")
    assert mount == "/data" and volume in config["volumes"], "data on a named volume"
    test = server["healthcheck"]["test"]
    assert test[0] == "CMD" and f"http://127.0.0.1:{PORT}/healthz" in test


def test_compose_sim_client_waits_for_a_healthy_server() -> None:
    sim = compose()["services"]["sim-client"]
    assert sim["depends_on"]["server"]["condition"] == "service_healthy"
    shell, flag, script = sim["command"]
    assert (shell, flag) == ("sh", "-c")
    collect, run = (shlex.split(part) for part in script.split("&&"))
    assert collect[:3] == ["python", "-m", "sim_client.collect"], "teach the task first"
    assert collect[collect.index("--upload") + 1] == f"http://server:{PORT}"
    assert run[:3] == ["python", "-m", "sim_client.run"]
    assert run[run.index("--server") + 1] == f"http://server:{PORT}"
    assert collect[collect.index("--task") + 1] == run[run.index("--task") + 1]
    for command in (collect, run):
        module = REPO_ROOT / "sim_client" / f"{command[2].split('.')[1]}.py"
        assert module.exists(), f"compose runs {command[2]}: the module must exist"
        source = module.read_text()
        for option in (c for c in command if c.startswith("--")):
            assert f'"{option}"' in source, f"{command[2]} has no {option} option"
    assert sim["build"]["args"]["EXTRAS"] == "sim"
    assert "sim" in pyproject()["project"]["optional-dependencies"]
