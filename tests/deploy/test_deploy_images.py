"""The Dockerfiles: their ENTRYPOINT/CMD and HEALTHCHECK are the commands docs/deployment.md
documents, those commands exist locally, and what the images copy and point at exists."""

from __future__ import annotations

import importlib.util
import subprocess
from pathlib import Path

import pytest

from deploy_support import (
    DEPLOY, REPO, Image, ata_bin, code_lines, deployment_doc_section, ort_dir, parse_dockerfile,
)

ATA = DEPLOY / "ata.Dockerfile"
POLICY = DEPLOY / "policy.Dockerfile"


def documented() -> list[str]:
    """The commands in the code blocks of docs/deployment.md's "Container images" section."""
    return code_lines(deployment_doc_section("Container images"))


@pytest.mark.parametrize("path", [ATA, POLICY], ids=lambda p: p.name)
def test_image_commands_are_the_documented_ones(path: Path) -> None:
    image = parse_dockerfile(path)
    run = " ".join(image.entrypoint + image.cmd)
    check = " ".join(image.healthcheck)
    assert run and check, f"{path.name}: needs a command and a HEALTHCHECK"
    assert run in documented(), f"{path.name} runs `{run}`; docs/deployment.md documents {documented()}"
    assert check in documented(), f"{path.name} checks `{check}`; docs/deployment.md documents {documented()}"


def test_the_ata_image() -> None:
    image = parse_dockerfile(ATA)
    assert len(image.stages) == 3, "builder, onnxruntime wheel, runtime"
    assert image.stages[-1] == "${RUNTIME_IMAGE}"
    assert image.entrypoint == ["ata"] and image.cmd == ["serve"]
    assert image.healthcheck[:2] == ["ata", "health"]
    assert image.user == "10001:10001"
    assert set(image.expose) == {50051, 9464}
    # The library the image points ORT_DYLIB_PATH at is the wheel's (same file name as the
    # .venv's onnxruntime==1.23.2).
    lib = Path(image.env["ORT_DYLIB_PATH"])
    assert (ort_dir() / lib.name).exists(), f"{lib.name} is not in the onnxruntime wheel"
    assert "onnxruntime==1.23.2" in ATA.read_text()
    assert image.env["ATA_LISTEN"].startswith("0.0.0.0:")


def test_the_policy_image() -> None:
    image = parse_dockerfile(POLICY)
    assert image.user == "10001:10001"
    assert image.expose == [50052]
    text = POLICY.read_text()
    for arg in ("ARG BASE_IMAGE=", "ARG TORCH_INDEX_URL=", "ARG WITH_SIM="):
        assert arg in text, arg
    for source in image.copies:
        assert (REPO / source).exists(), f"COPY {source}: not in the repository"
    assert image.healthcheck[1] == "/opt/ata/deploy/healthcheck.py"


def test_documented_commands_exist_locally() -> None:
    """`ata serve` / `ata health` are real subcommands; the Python modules are importable."""
    if not ata_bin().exists():
        pytest.skip(f"{ata_bin()} not built")
    for sub in ("serve", "health"):
        r = subprocess.run([str(ata_bin()), sub, "--help"], capture_output=True, text=True, timeout=30)
        assert r.returncode == 0, r.stderr
    assert importlib.util.find_spec("ata_client.mock_server") is not None
    assert (REPO / "clients" / "sim" / "src" / "ata_sim" / "serve.py").exists()
    assert (REPO / "deploy" / "healthcheck.py").exists()


def test_ata_health_exit_codes() -> None:
    if not ata_bin().exists():
        pytest.skip(f"{ata_bin()} not built")
    from deploy_support import free_port

    r = subprocess.run([str(ata_bin()), "health", "--addr", f"127.0.0.1:{free_port()}", "--timeout-ms", "500"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 1 and "unhealthy" in r.stderr, r.stderr
    r = subprocess.run([str(ata_bin()), "health", "--addr", "ftp://x:1"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "--addr" in r.stderr, r.stderr


def test_parser_reads_exec_forms_only(tmp_path: Path) -> None:
    bad = tmp_path / "Dockerfile"
    bad.write_text("FROM scratch\nCMD ata serve\n")
    with pytest.raises(ValueError, match="exec"):
        parse_dockerfile(bad)
    ok = tmp_path / "Dockerfile2"
    ok.write_text('FROM a AS b\nCMD ["x"]\nFROM c\nENV A=1 \\\n    B="two words"\nCMD ["y", "z"]\n')
    image: Image = parse_dockerfile(ok)
    assert image.cmd == ["y", "z"] and image.env == {"A": "1", "B": "two words"}


def test_the_policy_health_check_speaks_grpc_and_ipc(tmp_path: Path) -> None:
    """deploy/healthcheck.py: 0 for a serving policy over gRPC or ata IPC, 1 when nothing (or
    something else) listens."""
    import socket
    import sys

    from ata_client.backend import BackendServer
    from ata_client.ipc import IpcServer
    from ata_client.mock_server import MockPolicy

    def probe(address: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, str(DEPLOY / "healthcheck.py"), address, "--timeout", "2"],
                              capture_output=True, text=True, timeout=30)

    sock = tmp_path / "policy.sock"
    with IpcServer(MockPolicy(record=False), sock) as ipc, BackendServer(MockPolicy(record=False)) as grpc_server:
        for address in (ipc.target, grpc_server.target):
            r = probe(address)
            assert r.returncode == 0 and "SERVING" in r.stderr, (address, r.stderr)
    r = probe(f"ipc://{sock}")
    assert r.returncode == 1 and "unhealthy" in r.stderr, r.stderr
    other = tmp_path / "other.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as listener:
        listener.bind(str(other))
        listener.listen(1)
        r = probe(f"ipc://{other}")  # accepts, never answers: no answer within the timeout
    assert r.returncode == 1 and "unhealthy" in r.stderr, r.stderr
