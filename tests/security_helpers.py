"""Certificates for the transport-security tests, made with the openssl command line the way
docs/security.md tells a deployment to make them: one CA, the backend's certificate (for
127.0.0.1), one client certificate per sensor (common name edgemap-sensor-<id>), and a rogue
certificate with a sensor's name signed by another CA."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

EC = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]


def openssl(*args, cwd: Path) -> None:
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is not installed")
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_ca(folder: Path, name: str) -> None:
    openssl("req", "-x509", *EC, "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2",
            "-subj", f"/CN={name}", cwd=folder)


def make_cert(folder: Path, name: str, common_name: str, ca: str = "ca") -> tuple[str, str]:
    """A key and a certificate signed by `ca`, good for server and client use on 127.0.0.1."""
    openssl("req", *EC, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={common_name}", cwd=folder)
    (folder / f"{name}.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n"
                                        "extendedKeyUsage=serverAuth,clientAuth\nbasicConstraints=CA:FALSE\n")
    openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext", cwd=folder)
    return str(folder / f"{name}.pem"), str(folder / f"{name}.key")


def make_deployment_certs(folder: Path, sensors=(0, 1)) -> dict:
    """{'ca': CA.pem, 'backend': (cert, key), 0: (cert, key), ..., 'rogue': (cert, key)}."""
    folder.mkdir(parents=True, exist_ok=True)
    make_ca(folder, "ca")
    make_ca(folder, "rogue-ca")
    out = {"ca": str(folder / "ca.pem"), "backend": make_cert(folder, "backend", "edgemap-backend")}
    for s in sensors:
        out[s] = make_cert(folder, f"sensor-{s}", f"edgemap-sensor-{s}")
    out["rogue"] = make_cert(folder, "rogue", f"edgemap-sensor-{sensors[-1]}", ca="rogue-ca")
    return out
