"""Generate ``clients/python/ride_client/_gen`` from ``proto/ride/v1/*.proto`` with ``python -m grpc_tools.protoc``.

    python -m service.gen_proto           # regenerate the committed files
    python -m service.gen_proto --check   # regenerate into a temp dir; exit 1 if they differ

protoc names the generated modules after the proto path (``ride/v1/ride_pb2.py``), which would
shadow the ``ride`` package; the modules are flattened into ``clients/python/ride_client/_gen/`` and the one
cross-module import of the gRPC stubs is rewritten to a relative import. The output depends on
the grpcio-tools version, which the ``test`` extra pins.
"""

from __future__ import annotations

import argparse
import filecmp
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PROTO_ROOT = REPO / "proto"
PROTOS = ("ride/v1/ride.proto",)
GEN_DIR = REPO / "clients" / "python" / "ride_client" / "_gen"
INIT = '"""Generated from proto/ by service/gen_proto.py; do not edit."""\n'


def generate(out_dir: Path) -> list[str]:
    """Run protoc for every proto into ``out_dir``; returns the names of the files written."""
    with tempfile.TemporaryDirectory() as raw:
        cmd = [
            sys.executable,
            "-m",
            "grpc_tools.protoc",
            f"-I{PROTO_ROOT}",
            f"--python_out={raw}",
            f"--pyi_out={raw}",
            f"--grpc_python_out={raw}",
            *PROTOS,
        ]
        subprocess.run(cmd, check=True, cwd=REPO)
        out_dir.mkdir(parents=True, exist_ok=True)
        names = ["__init__.py"]
        (out_dir / "__init__.py").write_text(INIT)
        for proto in PROTOS:
            stem = Path(proto).with_suffix("")
            dotted = "_dot_".join(stem.parts).replace("_pb2", "") + "__pb2"  # protoc's alias scheme
            for suffix in ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py"):
                src = Path(raw) / f"{stem}{suffix}"
                text = src.read_text()
                text = text.replace(
                    f"from {'.'.join(stem.parent.parts)} import {stem.name}_pb2 as {dotted}",
                    f"from . import {stem.name}_pb2 as {dotted}",
                )
                (out_dir / src.name).write_text(text)
                names.append(src.name)
    return names


def check() -> list[str]:
    """Files of ``clients/python/ride_client/_gen`` that differ from a fresh generation (empty when up to date)."""
    with tempfile.TemporaryDirectory() as tmp:
        names = generate(Path(tmp))
        stale = [
            n
            for n in names
            if not (GEN_DIR / n).is_file() or not filecmp.cmp(Path(tmp) / n, GEN_DIR / n, shallow=False)
        ]
        extra = sorted(p.name for p in GEN_DIR.glob("*.py*") if p.name not in names)
    return stale + extra


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--check", action="store_true", help="fail if clients/python/ride_client/_gen differs from a fresh generation"
    )
    a = p.parse_args(argv)
    if a.check:
        stale = check()
        if stale:
            sys.stderr.write(
                f"clients/python/ride_client/_gen is stale ({', '.join(stale)}); run python -m service.gen_proto\n"
            )
            return 1
        return 0
    generate(GEN_DIR)
    return 0


if __name__ == "__main__":
    sys.exit(main())
