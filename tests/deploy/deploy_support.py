"""Reads the deployment files (Dockerfiles, Compose files, docs/deployment.md) and runs a
Compose project's services as local processes on loopback.

No container engine runs on the test machines, so :class:`LocalStack` starts the same
processes a ``docker compose up`` would: each service's command (the image's ENTRYPOINT plus
the service's ``command``, else the image's CMD) with the image's ENV and the service's
``environment``, in ``depends_on`` order, waiting for each ``healthcheck`` to pass. What differs
is translated, nothing else:

- service host names (``policy:50052``) and wildcard listens (``0.0.0.0:50052``) become
  ``127.0.0.1`` with each container port mapped to a free local port (every container port of
  the project is distinct, as it must be to share one host);
- the image's programs become the local ones: ``ata`` -> ``$ATA_BIN`` (default
  ``target/debug/ata``), ``python`` -> this interpreter (the ``.venv``);
- paths inside the images become the repository's: ``/opt/ata/...`` -> the checkout,
  ``/opt/onnxruntime/...`` -> the onnxruntime wheel's ``capi`` folder, ``/out`` -> a temporary
  folder.
"""

from __future__ import annotations

import copy
import json
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"


# --- Dockerfiles ------------------------------------------------------------------------------


@dataclass
class Image:
    """What a Dockerfile's final stage runs and declares."""

    path: Path
    entrypoint: list[str] = field(default_factory=list)
    cmd: list[str] = field(default_factory=list)
    healthcheck: list[str] = field(default_factory=list)
    env: dict[str, str] = field(default_factory=dict)
    expose: list[int] = field(default_factory=list)
    user: str = ""
    copies: list[str] = field(default_factory=list)
    stages: list[str] = field(default_factory=list)


def dockerfile_instructions(path: Path) -> list[tuple[str, str]]:
    """``(INSTRUCTION, arguments)`` pairs: comments dropped, continuation lines joined."""
    out: list[tuple[str, str]] = []
    pending = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if pending and line.startswith("#"):
            continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        line = pending + line
        pending = ""
        word, _, rest = line.partition(" ")
        out.append((word.upper(), rest.strip()))
    if pending:
        raise ValueError(f"{path}: the last instruction ends with a line continuation")
    return out


def _exec_form(text: str, where: str) -> list[str]:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{where}: must use the exec (JSON array) form, got {text!r}") from e
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ValueError(f"{where}: must be a JSON array of strings, got {text!r}")
    return value


def parse_dockerfile(path: Path) -> Image:
    """The final stage's ENTRYPOINT, CMD, HEALTHCHECK, ENV, EXPOSE, USER and COPY sources."""
    image = Image(path=path)
    for word, rest in dockerfile_instructions(path):
        if word == "FROM":
            image.stages.append(rest)
            # A new stage: only the last one's settings matter.
            image.entrypoint, image.cmd, image.healthcheck = [], [], []
            image.env, image.expose, image.user, image.copies = {}, [], "", []
        elif word == "ENTRYPOINT":
            image.entrypoint = _exec_form(rest, f"{path.name}: ENTRYPOINT")
        elif word == "CMD":
            image.cmd = _exec_form(rest, f"{path.name}: CMD")
        elif word == "HEALTHCHECK":
            _, sep, command = rest.partition("CMD ")
            if not sep:
                raise ValueError(f"{path.name}: HEALTHCHECK without CMD: {rest!r}")
            image.healthcheck = _exec_form(command.strip(), f"{path.name}: HEALTHCHECK CMD")
        elif word == "ENV":
            for item in shlex.split(rest):
                key, eq, value = item.partition("=")
                if not eq:
                    raise ValueError(f"{path.name}: ENV {item!r}: use KEY=value")
                image.env[key] = value
        elif word == "EXPOSE":
            image.expose += [int(p.split("/")[0]) for p in rest.split()]
        elif word == "USER":
            image.user = rest
        elif word == "COPY":
            args = [a for a in shlex.split(rest) if not a.startswith("--")]
            if not any(a.startswith("--from=") for a in shlex.split(rest)):
                image.copies += args[:-1]
    return image


# --- Compose files ----------------------------------------------------------------------------


def load_yaml(path: Path) -> Any:
    """One YAML document."""
    with path.open() as f:
        return yaml.safe_load(f)


def merge_compose(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """``docker compose -f base -f override``: mappings merge key by key (top-level ones such
    as ``volumes`` too), sequences that replace (``command``, ``entrypoint``,
    ``healthcheck.test``) are replaced, ``environment`` entries are overridden one by one."""
    out = copy.deepcopy(base)
    for name, service in override.get("services", {}).items():
        target = out.setdefault("services", {}).setdefault(name, {})
        for key, value in service.items():
            if isinstance(value, dict) and isinstance(target.get(key), dict):
                target[key] = {**target[key], **copy.deepcopy(value)}
            else:
                target[key] = copy.deepcopy(value)
    for key, value in override.items():
        if key == "services":
            continue
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = {**out[key], **copy.deepcopy(value)}  # e.g. top-level `volumes`
        else:
            out[key] = copy.deepcopy(value)
    return out


def environment(service: dict[str, Any]) -> dict[str, str]:
    """A service's ``environment`` (mapping or ``KEY=value`` list) as strings."""
    env = service.get("environment", {})
    if isinstance(env, list):
        return dict(item.split("=", 1) for item in env)
    return {k: "" if v is None else str(v) for k, v in env.items()}


def service_images(project: dict[str, Any]) -> dict[str, Image]:
    """The Dockerfile behind each service's image (a service may use an image another
    service builds)."""
    built: dict[str, Path] = {}
    for service in project["services"].values():
        if "build" in service:
            built[service["image"]] = REPO / "deploy" / Path(service["build"]["dockerfile"]).name
    out = {}
    for name, service in project["services"].items():
        if service["image"] not in built:
            raise ValueError(f"services.{name}.image {service['image']!r}: no service builds it")
        out[name] = parse_dockerfile(built[service["image"]])
    return out


def container_ports(project: dict[str, Any]) -> dict[str, list[int]]:
    """Each service's container ports (``expose`` and the container side of ``ports``)."""
    out: dict[str, list[int]] = {}
    for name, service in project["services"].items():
        ports = [int(p) for p in service.get("expose", [])]
        for p in service.get("ports", []):
            ports.append(int(str(p).rsplit(":", 1)[-1].split("/")[0]))
        out[name] = ports
    return out


def start_order(project: dict[str, Any]) -> list[str]:
    """Services in ``depends_on`` order (a cycle is an error)."""
    services = project["services"]
    order: list[str] = []
    visiting: set[str] = set()

    def visit(name: str) -> None:
        if name in order:
            return
        if name in visiting:
            raise ValueError(f"depends_on cycle through {name!r}")
        visiting.add(name)
        deps = services[name].get("depends_on", {})
        for dep in deps if isinstance(deps, list) else deps.keys():
            visit(dep)
        visiting.discard(name)
        order.append(name)

    for name in services:
        visit(name)
    return order


# --- docs/deployment.md -----------------------------------------------------------------------

#: The deployment guide: what the images run is documented there.
DEPLOYMENT_DOC = REPO / "docs" / "deployment.md"


def deployment_doc_section(title: str) -> str:
    """The text of section ``## title`` of ``docs/deployment.md`` (up to the next ``## ``)."""
    text = DEPLOYMENT_DOC.read_text()
    m = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", text, flags=re.M | re.S)
    if m is None:
        raise AssertionError(f"docs/deployment.md has no section '## {title}'")
    return m.group(1)


def code_lines(markdown: str) -> list[str]:
    """Every line inside the fenced code blocks of ``markdown``, comments after `` # `` cut,
    continuation lines joined."""
    lines: list[str] = []
    inside = False
    pending = ""
    for raw in markdown.splitlines():
        if raw.strip().startswith("```"):
            inside = not inside
            continue
        if not inside:
            continue
        line = raw.split("  # ", 1)[0].rstrip()
        if line.endswith("\\"):
            pending += line[:-1].strip() + " "
            continue
        lines.append(" ".join((pending + line.strip()).split()))
        pending = ""
    return lines


# --- Running a project locally ----------------------------------------------------------------


def free_port() -> int:
    """A free loopback port (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def ata_bin() -> Path:
    """The local `ata` binary."""
    return Path(os.environ.get("ATA_BIN", REPO / "target" / "debug" / "ata"))


def ort_dir() -> Path:
    """The onnxruntime wheel's ``capi`` folder in this interpreter's environment."""
    import onnxruntime

    return Path(onnxruntime.__file__).parent / "capi"


class LocalStack:
    """A Compose project's services as local processes (see the module docstring)."""

    def __init__(self, project: dict[str, Any], workdir: Path) -> None:
        self.project = project
        self.workdir = workdir
        self.images = service_images(project)
        self.ports = container_ports(project)
        all_ports = [p for ports in self.ports.values() for p in ports]
        if len(all_ports) != len(set(all_ports)):
            raise ValueError(f"container ports collide across services: {self.ports}")
        self.port_map = {p: free_port() for p in all_ports}
        self.out = workdir / "out"
        self.out.mkdir(parents=True, exist_ok=True)
        # The containers' shared /run/ata volume (docker-compose.ipc.yml's socket).
        self.run_dir = workdir / "run"
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.logs: dict[str, Path] = {}

    def translate(self, text: str) -> str:
        """Host names, ports and image paths in one argument or value, made local."""
        services = "|".join(re.escape(s) for s in self.project["services"])

        def address(m: re.Match[str]) -> str:
            host, port = m.group(1), int(m.group(2))
            if host in self.project["services"] and port not in self.ports[host]:
                raise ValueError(f"{m.group(0)!r}: service {host!r} listens on {self.ports[host]}")
            if port not in self.port_map:
                raise ValueError(f"{m.group(0)!r}: port {port} is not a container port of the project")
            return f"127.0.0.1:{self.port_map[port]}"

        text = re.sub(rf"\b({services}|0\.0\.0\.0|127\.0\.0\.1|localhost):(\d+)\b", address, text)
        if text.startswith("ipc://"):  # a socket in a shared volume: a local path too
            return "ipc://" + self.translate(text[len("ipc://") :])
        mounts = (("/opt/ata", REPO), ("/opt/onnxruntime", ort_dir()), ("/out", self.out), ("/run/ata", self.run_dir))
        for prefix, local in mounts:
            if text == prefix or text.startswith(prefix + "/"):
                return f"{local}{text[len(prefix):]}"
        return text

    def argv(self, command: list[str]) -> list[str]:
        """A container command as a local one."""
        programs = {"ata": str(ata_bin()), "python": sys.executable, "python3": sys.executable}
        return [programs.get(command[0], command[0])] + [self.translate(a) for a in command[1:]]

    def command(self, name: str) -> list[str]:
        """What the container of service ``name`` runs: ENTRYPOINT + (command or CMD)."""
        image = self.images[name]
        service = self.project["services"][name]
        command = service.get("command", image.cmd)
        if isinstance(command, str):
            command = shlex.split(command)
        return image.entrypoint + list(command)

    def healthcheck(self, name: str) -> list[str] | None:
        """The service's health check command (the service's, else the image's)."""
        test = self.project["services"][name].get("healthcheck", {}).get("test")
        if test is None:
            return self.images[name].healthcheck or None
        if test[0] == "CMD":
            return list(test[1:])
        raise ValueError(f"services.{name}.healthcheck.test: use the [\"CMD\", ...] form")

    def env(self, name: str) -> dict[str, str]:
        """The process environment: ours, then the image's ENV, then the service's."""
        env = dict(os.environ)
        declared = {**self.images[name].env, **environment(self.project["services"][name])}
        for key, value in declared.items():
            if key != "PATH":
                env[key] = self.translate(value)
        return env

    def start(self, name: str) -> None:
        """Starts service ``name`` and waits for its health check, if it has one."""
        log = self.workdir / f"{name}.log"
        self.logs[name] = log
        with log.open("wb") as f:
            self.procs[name] = subprocess.Popen(
                self.argv(self.command(name)), env=self.env(name), cwd=self.workdir,
                stdout=f, stderr=subprocess.STDOUT,
            )
        check = self.healthcheck(name)
        if check is not None:
            self.wait_healthy(name, check)

    def wait_healthy(self, name: str, check: list[str], timeout: float = 60.0) -> None:
        """Runs the health check until it exits 0 (fails if the service exits first)."""
        deadline = time.monotonic() + timeout
        argv = self.argv(check)
        while True:
            if self.procs[name].poll() is not None:
                raise AssertionError(f"{name} exited with {self.procs[name].returncode}:\n{self.log(name)}")
            r = subprocess.run(argv, env=self.env(name), capture_output=True, timeout=30)
            if r.returncode == 0:
                return
            if time.monotonic() > deadline:
                raise AssertionError(f"{name}: health check {argv} never passed: {r.stderr.decode()}\n"
                                     f"{self.log(name)}")
            time.sleep(0.2)

    def run(self, name: str, timeout: float) -> subprocess.CompletedProcess[str]:
        """Runs service ``name`` to completion (a one-shot job such as the controller)."""
        return subprocess.run(self.argv(self.command(name)), env=self.env(name), cwd=self.workdir,
                              capture_output=True, text=True, timeout=timeout)

    def log(self, name: str) -> str:
        """What service ``name`` printed so far."""
        path = self.logs.get(name)
        return path.read_text(errors="replace") if path and path.exists() else ""

    def stop(self, grace: float = 20.0) -> dict[str, int]:
        """SIGTERM in reverse start order (as ``docker compose down``), SIGKILL after
        ``grace``; the exit codes."""
        codes: dict[str, int] = {}
        for name in reversed(list(self.procs)):
            p = self.procs[name]
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(grace)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
            codes[name] = p.returncode
        return codes
