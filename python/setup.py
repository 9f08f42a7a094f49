"""Build hooks: the gRPC stubs are generated from the wire schema at build time.

``delayrl/_proto/delayrl/v1/`` (``delayrl_pb2.py``, its ``.pyi``, ``delayrl_pb2_grpc.py``)
is made by grpcio-tools from ``proto/delayrl/v1/delayrl.proto`` — the repository's
``../proto`` in a checkout, ``proto/`` inside an sdist (``sdist`` copies it there) — and
is never committed. A regular build writes the stubs into the build folder; an editable
install (``pip install -e``) writes them beside the sources, where the editable package
imports them from. The generated ``delayrl_pb2_grpc.py`` imports its messages as
``from delayrl.v1 import …``; that line is rewritten to a relative import so the stubs
live inside this package.
"""

from __future__ import annotations

import re
import shutil
import tempfile
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.command.sdist import sdist

HERE = Path(__file__).resolve().parent
SCHEMA = Path("delayrl") / "v1" / "delayrl.proto"
STUBS = ("delayrl_pb2.py", "delayrl_pb2.pyi", "delayrl_pb2_grpc.py")
INIT = '"""Generated from proto/delayrl/v1/delayrl.proto at build time; do not edit."""\n'


def proto_root() -> Path:
    """The folder holding ``delayrl/v1/delayrl.proto``: an sdist's copy, else the
    checkout's ``proto/``."""
    for root in (HERE / "proto", HERE.parent / "proto"):
        if (root / SCHEMA).is_file():
            return root
    raise FileNotFoundError(
        f"{SCHEMA} not found under {HERE / 'proto'} or {HERE.parent / 'proto'}: "
        "build the package from a delayrl checkout or from its sdist"
    )


def generate_stubs(package_dir: Path) -> None:
    """Generates the stubs into ``package_dir/_proto/delayrl/v1/`` (``package_dir`` is
    the ``delayrl`` package's folder), replacing what is there."""
    from grpc_tools import protoc  # a build requirement (pyproject.toml)

    root = proto_root()
    out = package_dir / "_proto" / "delayrl" / "v1"
    with tempfile.TemporaryDirectory() as tmp:
        args = [
            "grpc_tools.protoc",
            f"-I{root}",
            f"--python_out={tmp}",
            f"--pyi_out={tmp}",
            f"--grpc_python_out={tmp}",
            str(root / SCHEMA),
        ]
        if protoc.main(args) != 0:
            raise RuntimeError(f"grpc_tools.protoc failed on {root / SCHEMA}")
        generated = Path(tmp) / "delayrl" / "v1"
        grpc_stub = generated / "delayrl_pb2_grpc.py"
        text, n = re.subn(
            r"^from delayrl\.v1 import delayrl_pb2 as ",
            "from . import delayrl_pb2 as ",
            grpc_stub.read_text(encoding="utf-8"),
            flags=re.MULTILINE,
        )
        if n != 1:
            raise RuntimeError(f"{grpc_stub.name}: the import of delayrl_pb2 was not found")
        grpc_stub.write_text(text, encoding="utf-8")
        out.mkdir(parents=True, exist_ok=True)
        for name in STUBS:
            shutil.copyfile(generated / name, out / name)
    for folder in (out.parent, out):
        (folder / "__init__.py").write_text(INIT, encoding="utf-8")


class BuildPyWithStubs(build_py):
    """``build_py`` that also generates the gRPC stubs (beside the sources when
    editable)."""

    def run(self) -> None:
        super().run()
        if self.editable_mode:
            generate_stubs(HERE / "delayrl")
        else:
            generate_stubs(Path(self.build_lib) / "delayrl")


class SdistWithSchema(sdist):
    """``sdist`` that carries the wire schema, so the sdist builds on its own."""

    def make_release_tree(self, base_dir: str, files: list[str]) -> None:
        super().make_release_tree(base_dir, files)
        target = Path(base_dir) / "proto" / SCHEMA
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(proto_root() / SCHEMA, target)


setup(cmdclass={"build_py": BuildPyWithStubs, "sdist": SdistWithSchema})
