"""Throw-away certificates for TLS tests, made with the openssl command (tests skip without it)."""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path

import pytest


def certificates(folder: Path, names: Sequence[str] = ("server", "client")) -> dict[str, Path]:
    """A CA and, per name, NAME.pem/NAME.key signed by it (CN=NAME, SAN DNS:localhost, IP:127.0.0.1)."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed; it makes the test certificates")

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=folder)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "1",
        "-subj", "/CN=roboeye-test-ca")  # fmt: skip
    (folder / "san.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    for name in names:
        run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr",
            "-subj", f"/CN={name}")  # fmt: skip
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "1", "-extfile", "san.ext")  # fmt: skip
    return {p.name: p for p in folder.iterdir()}
