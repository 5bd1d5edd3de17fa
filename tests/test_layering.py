"""Imports run downward only: the domain (``roboeye/``) knows no service, offline job, command or
benchmark, the services know no offline job or command, and the offline jobs (``indexer/``) know no
service or command. Read from the source (ast), so an import inside a function counts too; and a
client command, run, loads no backend."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FORBIDDEN = {  # package -> the top-level packages none of its modules may import
    "roboeye": {"services", "indexer", "roboeye_cli", "bench"},
    "services": {"indexer", "roboeye_cli", "bench"},
    "indexer": {"services", "roboeye_cli", "bench"},
}


def imported_packages(source: str, filename: str) -> list[tuple[int, str]]:
    """(line, top-level package) of every absolute import in ``source``."""
    found = []
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name.split(".")[0]) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module.split(".")[0]))
    return found


def upward_imports(package: str) -> list[str]:
    """``path:line imports X`` for each import of ``package``'s modules that runs upward."""
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for line, imported in imported_packages(path.read_text(), str(path)):
            if imported in FORBIDDEN[package]:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {imported}")
    return bad


def test_the_walker_sees_every_kind_of_import() -> None:
    lines = ["import services.x", "from indexer import build", "def f():", "    from bench.common import y"]
    source = "\n".join([*lines, "from . import z"])
    assert imported_packages(source, "<test>") == [(1, "services"), (2, "indexer"), (4, "bench")]


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_no_upward_import(package: str) -> None:
    assert list((ROOT / package).rglob("*.py")), f"no modules found under {package}/"
    assert upward_imports(package) == []


CLIENT_RUN = """
import sys
from concurrent import futures

import grpc

from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from roboeye_cli.main import main


class Identifier(pb_grpc.IdentifierServicer):
    def Identify(self, request, context):
        return pb.IdentifyResponse(matches=[pb.Match(item_id="cup", score=0.9)], catalog_version="v1")


server = grpc.server(futures.ThreadPoolExecutor(1))
pb_grpc.add_IdentifierServicer_to_server(Identifier(), server)
port = server.add_insecure_port("127.0.0.1:0")
server.start()
assert main(["identify", "--server", f"127.0.0.1:{port}", sys.argv[1]]) == 0
server.stop(0)
heavy = ("cv2", "faiss", "torch", "roboeye.backends")
print(sorted(m for m in sys.modules if m.split(".")[0] in heavy or m.startswith("roboeye.backends")))
"""


def test_a_client_imports_no_backend(tmp_path: Path) -> None:
    """``roboeye identify --server`` (IdentifierClient and the wire layer) prints an answer without
    loading cv2, FAISS, torch or any backend."""
    view = tmp_path / "view.jpg"
    view.write_bytes(b"not decoded by the client")
    run = subprocess.run(
        [sys.executable, "-c", CLIENT_RUN, str(view)], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 0, run.stderr
    assert "cup" in run.stdout  # the answer was printed
    assert run.stdout.splitlines()[-1] == "[]"
