"""The package as users get it: a wheel built from a tree without roboeye/v1 carries the generated
stubs, installs into a fresh virtual environment, and serves an Identify end to end from there."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# What a build needs (the Dockerfiles copy the same); roboeye/v1 is left out on purpose.
SOURCES = ["pyproject.toml", "setup.py", "MANIFEST.in", "README.md", "proto", "roboeye", "roboeye_cli",
           "services", "indexer"]  # fmt: skip
STUBS = {"roboeye/v1/__init__.py", "roboeye/v1/roboeye_pb2.py", "roboeye/v1/roboeye_pb2_grpc.py"}
SERVING_LINE = re.compile(r"serving .* on (\S+):(\d+)")


def _floor(requirements: list[str], name: str) -> tuple[int, ...]:
    (spec,) = [r for r in requirements if re.match(rf"{re.escape(name)}\s*[><=]", r)]
    version = re.search(r">=\s*([\d.]+)", spec).group(1)
    return tuple(int(part) for part in version.split("."))


def test_build_pin_and_runtime_floors_agree():
    """Stubs refuse a grpcio older than the grpcio-tools that wrote them: the floors follow the pin."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    tools = _floor(project["build-system"]["requires"], "grpcio-tools")
    assert _floor(project["project"]["dependencies"], "grpcio")[:2] >= tools[:2]
    assert _floor(project["project"]["optional-dependencies"]["dev"], "grpcio-tools") == tools


def _copy_sources(destination: Path) -> Path:
    junk = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")

    def ignore(folder: str, names: list[str]) -> set[str]:
        stubs = {"v1"} if Path(folder) == REPO / "roboeye" else set()  # the generated package only
        return set(junk(folder, names)) | stubs

    destination.mkdir()
    for name in SOURCES:
        source = REPO / name
        if source.is_dir():
            shutil.copytree(source, destination / name, ignore=ignore)
        else:
            shutil.copy2(source, destination / name)
    assert not (destination / "roboeye" / "v1").exists()
    return destination


def _isolated_env(venv: Path) -> dict[str, str]:
    """Environment for the new venv's commands: nothing points back at this checkout or the user site."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env.update(PYTHONNOUSERSITE="1", VIRTUAL_ENV=str(venv), PATH=f"{venv / 'bin'}{os.pathsep}{env['PATH']}")
    return env


def _run(command: list[str], cwd: Path, env: dict[str, str] | None = None, timeout: float = 300):
    result = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, f"{command} exited {result.returncode}:\n{result.stdout}\n{result.stderr}"
    return result


class _Service:
    """`roboeye serve ...` from the new venv on port 0; the bound port comes from its serving line."""

    def __init__(self, venv: Path, args: list[str], cwd: Path, env: dict[str, str]) -> None:
        command = [str(venv / "bin" / "roboeye"), "serve", *args, "--host", "127.0.0.1", "--port", "0"]
        self.process = subprocess.Popen(command, cwd=cwd, env=env, stdout=subprocess.PIPE, text=True)
        self.target = None
        for line in self.process.stdout:
            match = SERVING_LINE.search(line)
            if match:
                self.target = f"{match.group(1)}:{match.group(2)}"
                break
        assert self.target, f"{args[0]} exited with {self.process.wait()} before serving"

    def stop(self) -> None:
        self.process.send_signal(signal.SIGTERM)
        try:
            self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


def test_wheel_has_stubs_installs_and_serves_identify(tmp_path: Path):
    """`pip wheel` on a tree without stubs, install into a fresh venv, then both services and one Identify.

    The venv has no site packages of its own but torch & co. from this interpreter's site-packages
    (a .pth path line, written after the install so pip never sees this checkout's editable roboeye;
    path lines do not run that site's own .pth files, so its editable finder stays out).
    """
    source = _copy_sources(tmp_path / "src")
    dist = tmp_path / "dist"
    build = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(dist)]
    _run([*build, "."], cwd=source)
    (wheel,) = dist.glob("roboeye-*.whl")
    assert STUBS <= set(zipfile.ZipFile(wheel).namelist())

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=tmp_path)
    python = venv / "bin" / "python"
    _run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", "--no-index",
         str(wheel)],
        cwd=tmp_path,
    )  # fmt: skip
    site = Path(_run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                     cwd=tmp_path).stdout.strip())  # fmt: skip
    parent = {sysconfig.get_path("purelib"), sysconfig.get_path("platlib")}
    (site / "_roboeye_test_parent.pth").write_text("".join(f"{p}\n" for p in sorted(parent)))

    work, env = tmp_path / "work", _isolated_env(venv)
    work.mkdir()
    where = _run(
        [str(python), "-c", "import roboeye, roboeye.v1.roboeye_pb2_grpc as s; print(roboeye.__file__); "
         "print(s.__file__)"],
        cwd=work, env=env,
    ).stdout.split()  # fmt: skip
    assert all(Path(p).is_relative_to(site) for p in where), f"roboeye not from the wheel: {where}"

    roboeye = str(venv / "bin" / "roboeye")
    assert "--reranker-ca" in _run([roboeye, "serve", "embed-gate", "--help"], cwd=work, env=env).stdout
    assert "--allow-client" in _run([roboeye, "serve", "rerank", "--help"], cwd=work, env=env).stdout

    _run([roboeye, "demo", "generate", "--out", str(work / "demo"), "--items", "4"], cwd=work, env=env)
    root = work / "catalog"
    _run([roboeye, "index", "build", "--catalog", str(work / "demo" / "catalog.csv"), "--out", str(root)],
         cwd=work, env=env)  # fmt: skip
    reranker = _Service(venv, ["rerank", "--bundle", str(root)], work, env)
    try:
        embed_gate = _Service(
            venv, ["embed-gate", "--bundle", str(root), "--reranker", reranker.target], work, env
        )
        try:
            view = work / "demo" / "queries" / "test-SKU-0000-0.jpg"
            answer = _run(
                [roboeye, "identify", "--server", embed_gate.target, "--policy", "always", str(view)],
                cwd=work, env=env, timeout=60,
            ).stdout  # fmt: skip
        finally:
            embed_gate.stop()
    finally:
        reranker.stop()
    assert "reranked=True" in answer and "degraded=False" in answer, answer
    assert re.search(r"^\s+1\s+SKU-\d{4}\s", answer, re.M), answer
