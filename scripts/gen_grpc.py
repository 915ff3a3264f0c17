"""Regenerate the protobuf and gRPC code of proto/ricl/v1/ricl.proto into client/rpc/.

    .venv/bin/python scripts/gen_grpc.py [--out DIR]

The generated modules are checked in (robots need grpcio and protobuf, not grpcio-tools);
tests/test_grpc_codegen.py regenerates them into a temporary folder and fails when the
checked-in ones differ. protoc names the import of the messages after the proto's package
(`from ricl.v1 import ricl_pb2`); it is rewritten to `client.rpc`, where they live.
"""

from __future__ import annotations

import argparse
import tempfile
from importlib import resources
from pathlib import Path

from grpc_tools import protoc

REPO_ROOT = Path(__file__).resolve().parent.parent
PROTO_ROOT = REPO_ROOT / "proto"
PROTO = "ricl/v1/ricl.proto"
OUT = REPO_ROOT / "client" / "rpc"
GENERATED = ("ricl_pb2.py", "ricl_pb2.pyi", "ricl_pb2_grpc.py")
PROTOC_IMPORT = "from ricl.v1 import ricl_pb2"
PACKAGE_IMPORT = "from client.rpc import ricl_pb2"


def generate(out: Path) -> list[Path]:
    """Write the generated modules into ``out``; returns their paths."""
    well_known = resources.files("grpc_tools") / "_proto"
    with tempfile.TemporaryDirectory() as scratch:
        status = protoc.main(
            [
                "grpc_tools.protoc",
                f"-I{PROTO_ROOT}",
                f"-I{well_known}",
                f"--python_out={scratch}",
                f"--pyi_out={scratch}",
                f"--grpc_python_out={scratch}",
                str(PROTO_ROOT / PROTO),
            ]
        )
        if status != 0:
            raise SystemExit(f"protoc failed with status {status}")
        out.mkdir(parents=True, exist_ok=True)
        written = []
        for name in GENERATED:
            source = Path(scratch, "ricl", "v1", name).read_text()
            target = out / name
            target.write_text(source.replace(PROTOC_IMPORT, PACKAGE_IMPORT))
            written.append(target)
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=OUT, help="where to write (%(default)s)")
    args = parser.parse_args()
    for path in generate(args.out):
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
