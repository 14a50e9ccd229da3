"""gRPC stubs for rth/v1/policy.proto, generated with grpc_tools on first use
(never edited by hand, never committed) into a cache directory keyed by the
proto's hash. The proto ships inside the package (rth_client/proto, a link to
the repository's proto/ that a wheel build copies), so an installed wheel needs
no checkout."""

from __future__ import annotations

import hashlib
import importlib
import os
import sys
from pathlib import Path

PROTO = Path("rth/v1/policy.proto")
PACKAGED_PROTO = Path(__file__).resolve().parent / "proto"


def proto_root() -> Path:
    """The directory holding rth/v1/policy.proto: $RTH_PROTO_DIR, else the package's own copy."""
    env = os.environ.get("RTH_PROTO_DIR")
    root = Path(env) if env else PACKAGED_PROTO
    if not (root / PROTO).is_file():
        where = f"RTH_PROTO_DIR={env}" if env else f"the rth_client package ({root})"
        raise FileNotFoundError(f"cannot find {PROTO} in {where}; set RTH_PROTO_DIR to a directory holding it (the repository's proto/)")
    return root


def load():
    """Returns the generated (messages, services) modules."""
    root = proto_root()
    digest = hashlib.sha256((root / PROTO).read_bytes()).hexdigest()[:16]
    out = Path(os.environ.get("RTH_STUB_CACHE", Path.home() / ".cache" / "rth_client")) / digest
    if not (out / "rth" / "v1" / "policy_pb2_grpc.py").is_file():
        from grpc_tools import protoc

        out.mkdir(parents=True, exist_ok=True)
        args = ["protoc", f"-I{root}", f"--python_out={out}", f"--grpc_python_out={out}", str(root / PROTO)]
        if protoc.main(args) != 0:
            raise RuntimeError(f"protoc failed on {root / PROTO}")
        for pkg in (out / "rth", out / "rth" / "v1"):
            (pkg / "__init__.py").touch()
    if str(out) not in sys.path:
        sys.path.insert(0, str(out))
    return importlib.import_module("rth.v1.policy_pb2"), importlib.import_module("rth.v1.policy_pb2_grpc")
