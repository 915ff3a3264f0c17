"""The checked-in gRPC code in client/rpc/ is what scripts/gen_grpc.py makes of the .proto,
and the installed runtimes are ones that code accepts."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import grpc
from google.protobuf import __version__ as protobuf_version

REPO_ROOT = Path(__file__).resolve().parent.parent
CHECKED_IN = REPO_ROOT / "client" / "rpc"


def test_checked_in_code_matches_the_proto(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "scripts/gen_grpc.py", "--out", str(tmp_path)],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    generated = sorted(p.name for p in tmp_path.iterdir())
    assert generated == ["ricl_pb2.py", "ricl_pb2.pyi", "ricl_pb2_grpc.py"]
    stale = [
        name
        for name in generated
        if (tmp_path / name).read_text() != (CHECKED_IN / name).read_text()
    ]
    assert stale == [], (
        f"client/rpc/{stale} differ from proto/ricl/v1/ricl.proto: run "
        "`.venv/bin/python scripts/gen_grpc.py` and commit the result"
    )


def test_generated_code_imports_from_the_client_package() -> None:
    source = (CHECKED_IN / "ricl_pb2_grpc.py").read_text()
    assert "from client.rpc import ricl_pb2" in source
    assert "from ricl.v1" not in source


def test_runtimes_are_ones_the_generated_code_accepts() -> None:
    from client.rpc import ricl_pb2, ricl_pb2_grpc

    assert ricl_pb2.DESCRIPTOR.package == "ricl.v1"
    assert int(protobuf_version.split(".")[0]) == 7  # the gencode's major version
    major, minor = (int(part) for part in grpc.__version__.split(".")[:2])
    wanted = tuple(int(part) for part in ricl_pb2_grpc.GRPC_GENERATED_VERSION.split(".")[:2])
    assert (major, minor) >= wanted
