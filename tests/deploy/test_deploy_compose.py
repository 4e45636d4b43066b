"""The Compose project: valid against the Compose Specification's JSON schema, consistent
with the images, and working: its three services run as local processes on loopback (see
``deploy_support.LocalStack``) and the controller's command completes through them."""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from deploy_support import DEPLOY, LocalStack, load_yaml, merge_compose, parse_dockerfile, service_images, start_order

SCHEMA = DEPLOY / "schema" / "compose_spec.json"
COMPOSE = DEPLOY / "docker-compose.yml"
MOCK = DEPLOY / "docker-compose.mock.yml"
IPC = DEPLOY / "docker-compose.ipc.yml"


def validator() -> jsonschema.Draft201909Validator:
    schema = json.loads(SCHEMA.read_text())
    jsonschema.Draft201909Validator.check_schema(schema)
    return jsonschema.Draft201909Validator(schema)


def errors(doc: Any) -> list[str]:
    return [f"{'/'.join(map(str, e.absolute_path))}: {e.message}" for e in validator().iter_errors(doc)]


def project(mock: bool = False, ipc: bool = False) -> dict[str, Any]:
    """``docker compose -f docker-compose.yml [-f ...mock.yml] [-f ...ipc.yml]``."""
    doc = load_yaml(COMPOSE)
    for override, wanted in ((MOCK, mock), (IPC, ipc)):
        if wanted:
            doc = merge_compose(doc, load_yaml(override))
    return doc


@pytest.mark.parametrize("path", [COMPOSE, MOCK, IPC], ids=lambda p: p.name)
def test_compose_files_validate_against_the_compose_schema(path: Path) -> None:
    assert errors(load_yaml(path)) == []


@pytest.mark.parametrize(("mock", "ipc"), [(True, False), (False, True), (True, True)], ids=["mock", "ipc", "mock+ipc"])
def test_the_merged_projects_validate_too(mock: bool, ipc: bool) -> None:
    assert errors(project(mock=mock, ipc=ipc)) == []


def test_the_ipc_override_shares_one_socket_volume() -> None:
    p = project(mock=True, ipc=True)
    policy, ata = p["services"]["policy"], p["services"]["ata"]
    socket = policy["environment"]["ATA_POLICY_LISTEN"]
    assert socket.startswith("ipc:///run/ata/") and ata["environment"]["ATA_BACKEND"] == socket
    assert policy["volumes"] == ata["volumes"] == ["policy-socket:/run/ata"]
    assert set(p["volumes"]) == {"eval-out", "policy-socket"}, "the base project's volumes are kept"
    assert policy["healthcheck"]["test"][-1] == socket and policy["healthcheck"]["interval"] == "5s"
    assert p["services"]["controller"]["command"][1].endswith("run_episode.py"), "the mock override still applies"
    for dockerfile in ("ata.Dockerfile", "policy.Dockerfile"):
        assert "/run/ata" in (DEPLOY / dockerfile).read_text(), f"{dockerfile}: ships /run/ata for the volume"


def test_the_schema_rejects_what_compose_would() -> None:
    """The shipped schema is strict: a misspelt key or a bad condition fails validation."""
    doc = project()
    doc["services"]["ata"]["restart_policy"] = "always"
    assert any("restart_policy" in e for e in errors(doc))
    doc = project()
    doc["services"]["controller"]["depends_on"]["ata"]["condition"] = "service_ready"
    assert errors(doc)


def test_services_have_health_checks_restart_policies_and_env_configuration() -> None:
    p = project()
    services = p["services"]
    assert set(services) == {"policy", "ata", "controller"}
    images = service_images(p)
    for name in ("policy", "ata"):
        s = services[name]
        assert s["restart"] == "unless-stopped", name
        test = s["healthcheck"]["test"]
        assert test[0] == "CMD" and test[1:] == images[name].healthcheck, f"{name}: same check as the image"
    assert services["controller"]["restart"] == "no", "a one-shot job is not restarted"
    assert services["ata"]["depends_on"] == {"policy": {"condition": "service_healthy"}}
    assert services["controller"]["depends_on"] == {"ata": {"condition": "service_healthy"}}
    env = services["ata"]["environment"]
    assert env["ATA_BACKEND"] == "grpc://policy:50052"
    assert all(k.startswith("ATA_") for k in env), "the middleware is configured by ATA_* only"
    # Every ATA_* variable is one `ata serve` reads (its --help lists each as [env: ...]).
    config_rs = (DEPLOY.parent / "crates" / "ata-server" / "src" / "config.rs").read_text()
    known = set(re.findall(r'env = "(ATA_[A-Z_]+)"', config_rs))
    assert set(env) <= known, f"unknown variables: {set(env) - known}"
    # Published on the host's loopback only.
    assert all(str(port).startswith("127.0.0.1:") for port in services["ata"]["ports"])


def _summary(text: str) -> tuple[int, int]:
    m = re.search(r"summary: (\d+) steps, (\d+) guided", text)
    assert m, text
    return int(m.group(1)), int(m.group(2))


@pytest.mark.parametrize("ipc", [False, True], ids=["grpc", "ipc"])
def test_smoke_project_runs_on_loopback(tmp_path: Path, ipc: bool) -> None:
    """docker-compose.yml + docker-compose.mock.yml (+ docker-compose.ipc.yml): mock policy,
    ata, run_episode.py."""
    stack = LocalStack(project(mock=True, ipc=ipc), tmp_path)
    try:
        for name in start_order(stack.project):
            if name != "controller":
                stack.start(name)
        done = stack.run("controller", timeout=60)
        assert done.returncode == 0, f"{done.stdout}\n{done.stderr}\n{stack.log('ata')}"
        steps, guided = _summary(done.stdout)
        assert steps == 12 and guided >= 3, done.stdout
        # The env configuration took: metrics on the mapped ATA_METRICS_LISTEN port.
        metrics_port = stack.port_map[9464]
        body = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5).read().decode()
        assert "ata_" in body
        assert re.search(r"ata_\w*backend_up\w* 1", body), body[:2000]

        # The policy server dies: the middleware's readiness (its Compose health check) goes
        # NOT_SERVING while its liveness stays SERVING; restarted (what `restart:` does), the
        # middleware is ready again by itself.
        ready = stack.argv(stack.healthcheck("ata") or [])
        alive = [*ready, "--service", "liveness"]
        stack.procs["policy"].kill()
        stack.procs["policy"].wait()
        assert _eventually(lambda: _rc(stack, ready) == 1), "readiness never dropped"
        assert _rc(stack, alive) == 0
        stack.start("policy")
        assert _eventually(lambda: _rc(stack, ready) == 0), "readiness never came back"
    finally:
        codes = stack.stop()
    # SIGTERM drains and exits cleanly (what `docker compose down` / a restart does).
    assert codes["ata"] == 0, stack.log("ata")


def _rc(stack: LocalStack, argv: list[str]) -> int:
    return subprocess.run(argv, env=stack.env("ata"), capture_output=True, timeout=30).returncode


def _eventually(check: Callable[[], bool], timeout: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if check():
            return True
        time.sleep(0.1)
    return False


def _sim_missing(stack: LocalStack) -> str | None:
    for module in ("ata_sim", "mujoco", "torch"):
        if importlib.util.find_spec(module) is None:
            return f"python module {module} is not installed"
    for name in ("policy", "controller"):
        for arg in stack.argv(stack.command(name)):
            if arg.endswith((".safetensors", ".onnx")) and not Path(arg).exists():
                return f"{arg} does not exist (train the benchmark policy first)"
    return None


def test_benchmark_project_runs_on_loopback(tmp_path: Path) -> None:
    """docker-compose.yml as shipped: ata_sim policy server, ata, the quick evaluation."""
    stack = LocalStack(project(), tmp_path)
    missing = _sim_missing(stack)
    if missing:
        pytest.skip(f"benchmark not available here: {missing}")
    try:
        for name in start_order(stack.project):
            if name != "controller":
                stack.start(name)
        done = stack.run("controller", timeout=85)
        assert done.returncode == 0, f"{done.stdout}\n{done.stderr}\n{stack.log('ata')}"
        assert (stack.out / "eval" / "results.md").exists(), done.stderr
        episodes = [json.loads(line) for line in (stack.out / "eval" / "episodes.jsonl").read_text().splitlines()]
        assert episodes and all(e["errors"] == 0 for e in episodes), episodes
        guided = [e for e in episodes if e["arm"] == "ata"]
        assert guided and all(e["attention_applied"] > 0 for e in guided), "guidance fired in every ATA episode"
    finally:
        codes = stack.stop()
    assert codes["ata"] == 0, stack.log("ata")


def test_the_images_named_by_the_project_are_built_by_it() -> None:
    p = project()
    built = {s["image"]: s["build"]["dockerfile"] for s in p["services"].values() if "build" in s}
    assert built == {"ata-policy:latest": "deploy/policy.Dockerfile", "ata:latest": "deploy/ata.Dockerfile"}
    for dockerfile in built.values():
        assert parse_dockerfile(DEPLOY.parent / dockerfile).user, f"{dockerfile}: runs as non-root"
