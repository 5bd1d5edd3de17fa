"""Build hook: generate the gRPC stubs (roboeye/v1/*_pb2*.py) from proto/ whenever the package is built.

Everything else about the package is in pyproject.toml. `pip install .` and `pip wheel .` write the
stubs into the build directory, so the wheel carries them; an editable install (`pip install -e .`)
writes them into the source tree, as `make proto` does. grpcio-tools is a build requirement
([build-system] requires); the stubs it writes need a grpcio and protobuf at least as new as it,
which is why pyproject.toml pins its minor release and the runtime floors to match.
"""

from __future__ import annotations

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent
PROTO_ROOT = HERE / "proto"
PROTOS = ["roboeye/v1/roboeye.proto"]  # relative to PROTO_ROOT; stubs land at the same package path
STUB_PACKAGE = Path("roboeye", "v1")


def generate_stubs(out: Path) -> list[Path]:
    """Run protoc (grpcio-tools) on PROTOS into ``out``; returns the files of the stub package."""
    from grpc_tools import protoc  # a build requirement, imported only when a build runs

    include = Path(protoc.__file__).resolve().parent / "_proto"  # the well-known types
    out.mkdir(parents=True, exist_ok=True)
    args = [
        "grpc_tools.protoc",
        f"-I{PROTO_ROOT}",
        f"-I{include}",
        f"--python_out={out}",
        f"--pyi_out={out}",
        f"--grpc_python_out={out}",
        *(str(PROTO_ROOT / p) for p in PROTOS),
    ]
    if protoc.main(args) != 0:
        raise RuntimeError(f"protoc failed on {', '.join(PROTOS)} (arguments: {args[1:]})")
    package = out / STUB_PACKAGE
    (package / "__init__.py").touch()
    return sorted(package.glob("*.py*"))


class BuildPyWithStubs(build_py):
    """build_py, then the stubs: into build_lib, or into the source tree for an editable install."""

    def run(self) -> None:
        super().run()
        editable = getattr(self, "editable_mode", False)  # setuptools >= 64 sets it for `pip install -e`
        out = HERE if editable else Path(self.build_lib)
        self._stubs = [str(p) for p in generate_stubs(out)]

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        outputs = super().get_outputs(include_bytecode)
        if getattr(self, "editable_mode", False):
            return outputs
        return outputs + [s for s in getattr(self, "_stubs", []) if s not in outputs]


setup(cmdclass={"build_py": BuildPyWithStubs})
