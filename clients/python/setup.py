"""Builds hvr_client with its gRPC stubs generated from proto/hvr/v1/hvr.proto (the same file the
server is built from): grpc_tools when installed (python3-grpc-tools / grpcio-tools), else protoc +
grpc_python_plugin (Debian protobuf-compiler, protobuf-compiler-grpc). The stubs go into
hvr_client/_gen, under their own package path, so nothing named `hvr` lands on sys.path.

    pip install --no-build-isolation ./clients/python     # with pip (offline: Debian's setuptools)
    python3 clients/python/setup.py build                # Debian only: then PYTHONPATH=clients/python/build/lib
"""
import os
import shutil
import subprocess
import sys
import tempfile

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = os.path.dirname(os.path.abspath(__file__))
PROTO = os.path.join(HERE, "..", "..", "proto", "hvr", "v1", "hvr.proto")


def generate(out_dir):
    """hvr.proto -> OUT_DIR/hvr_client/_gen/hvr/v1/hvr_pb2{,_grpc}.py with package-relative imports."""
    with tempfile.TemporaryDirectory() as tmp:
        rel = os.path.join("hvr_client", "_gen", "hvr", "v1", "hvr.proto")
        os.makedirs(os.path.dirname(os.path.join(tmp, rel)))
        shutil.copy(PROTO, os.path.join(tmp, rel))
        try:
            from grpc_tools import protoc  # noqa: F401
            cmd = [sys.executable, "-m", "grpc_tools.protoc"]
        except ImportError:
            plugin = shutil.which("grpc_python_plugin")
            if not shutil.which("protoc") or not plugin:
                raise SystemExit("hvr_client: needs grpc_tools or protoc + grpc_python_plugin to generate its stubs "
                                 "(Debian: apt-get install protobuf-compiler protobuf-compiler-grpc)")
            cmd = ["protoc", f"--plugin=protoc-gen-grpc_python={plugin}"]
        subprocess.run(cmd + ["-I", tmp, f"--python_out={out_dir}", f"--grpc_python_out={out_dir}", rel], check=True)
    d = os.path.join(out_dir, "hvr_client", "_gen")
    for sub in ("", "hvr", os.path.join("hvr", "v1")):
        open(os.path.join(d, sub, "__init__.py"), "a").close()


class BuildWithStubs(build_py):
    def run(self):
        super().run()
        generate(self.build_lib)


setup(cmdclass={"build_py": BuildWithStubs})
