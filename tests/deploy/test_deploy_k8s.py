"""The Kubernetes manifests, checked structurally: they parse, every object has what the API
requires, selectors match pod labels, Service ports reach container ports, probes are native
gRPC probes on the gRPC port, the middleware runs several replicas, and its ConfigMap is a
configuration `ata serve` accepts that points at the policy Service."""

from __future__ import annotations

import subprocess
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml

from deploy_support import DEPLOY, ata_bin

K8S = DEPLOY / "k8s"


def objects() -> list[dict[str, Any]]:
    kustomization = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    assert kustomization["kind"] == "Kustomization"
    out = []
    for name in kustomization["resources"]:
        out += [d for d in yaml.safe_load_all((K8S / name).read_text()) if d is not None]
    return out


def by_kind(kind: str) -> dict[str, dict[str, Any]]:
    return {o["metadata"]["name"]: o for o in objects() if o["kind"] == kind}


def test_every_manifest_file_is_listed_and_every_object_is_well_formed() -> None:
    listed = set(yaml.safe_load((K8S / "kustomization.yaml").read_text())["resources"])
    assert listed == {p.name for p in K8S.glob("*.yaml")} - {"kustomization.yaml"}
    api = {"Deployment": "apps/v1", "Service": "v1", "ConfigMap": "v1", "PodDisruptionBudget": "policy/v1",
           "NetworkPolicy": "networking.k8s.io/v1"}
    seen = set()
    for o in objects():
        assert o["kind"] in api, o["kind"]
        assert o["apiVersion"] == api[o["kind"]], o["metadata"]
        key = (o["kind"], o["metadata"]["name"])
        assert key not in seen, f"duplicate {key}"
        seen.add(key)


def containers(deployment: dict[str, Any]) -> list[dict[str, Any]]:
    return deployment["spec"]["template"]["spec"]["containers"]


def test_deployments_select_their_pods_and_probe_grpc_health() -> None:
    deployments = by_kind("Deployment")
    assert set(deployments) == {"ata", "ata-policy"}
    for name, d in deployments.items():
        spec = d["spec"]
        labels = spec["template"]["metadata"]["labels"]
        assert spec["selector"]["matchLabels"].items() <= labels.items(), name
        pod = spec["template"]["spec"]
        assert pod["securityContext"]["runAsNonRoot"] is True
        for c in containers(d):
            ports = {p["containerPort"] for p in c["ports"]}
            for probe in ("readinessProbe", "livenessProbe"):
                assert set(c[probe]) & {"grpc", "httpGet", "tcpSocket", "exec"} == {"grpc"}, f"{name}.{probe}"
                assert c[probe]["grpc"]["port"] in ports, f"{name}.{probe} probes a port the container has"
            assert c["securityContext"]["allowPrivilegeEscalation"] is False
    mw = containers(deployments["ata"])[0]
    assert deployments["ata"]["spec"]["replicas"] >= 2, "several stateless replicas"
    assert mw["readinessProbe"]["grpc"].get("service", "") == "", "ready while the backend answers"
    assert mw["livenessProbe"]["grpc"]["service"] == "liveness", "alive while the process serves"
    grace = deployments["ata"]["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
    config = tomllib.loads(by_kind("ConfigMap")["ata-config"]["data"]["ata.toml"])
    assert config["shutdown_grace_s"] < grace, "the pod outlives the drain"


def test_services_reach_container_ports() -> None:
    deployments = by_kind("Deployment")
    services = by_kind("Service")
    assert {"ata", "ata-headless", "ata-policy"} <= set(services)
    for name, s in services.items():
        selected = [d for d in deployments.values()
                    if s["spec"]["selector"].items() <= d["spec"]["template"]["metadata"]["labels"].items()]
        assert len(selected) == 1, f"service {name} selects {len(selected)} deployments"
        ports = [p for c in containers(selected[0]) for p in c["ports"]]
        for sp in s["spec"]["ports"]:
            target = sp.get("targetPort", sp["port"])
            match = [p for p in ports if target in (p.get("name"), p["containerPort"])]
            assert match, f"service {name} port {sp['name']}: no container port {target!r}"
            if sp["name"] == "grpc":
                assert sp["appProtocol"] == "kubernetes.io/h2c"
    for name in ("ata-policy", "ata-headless"):
        assert services[name]["spec"]["clusterIP"] == "None", f"{name} is headless (one address per pod)"
    netpol = by_kind("NetworkPolicy")["ata-policy"]["spec"]
    assert netpol["podSelector"]["matchLabels"] == deployments["ata-policy"]["spec"]["selector"]["matchLabels"]
    allowed = netpol["ingress"][0]
    assert allowed["from"][0]["podSelector"]["matchLabels"] == deployments["ata"]["spec"]["selector"]["matchLabels"]
    assert [p["port"] for p in allowed["ports"]] == [services["ata-policy"]["spec"]["ports"][0]["port"]]
    pdb = by_kind("PodDisruptionBudget")["ata"]
    assert pdb["spec"]["selector"]["matchLabels"] == deployments["ata"]["spec"]["selector"]["matchLabels"]


def test_the_configmap_is_a_valid_ata_configuration_pointing_at_the_policy_service(tmp_path: Path) -> None:
    text = by_kind("ConfigMap")["ata-config"]["data"]["ata.toml"]
    config = tomllib.loads(text)
    policy = by_kind("Service")["ata-policy"]
    port = policy["spec"]["ports"][0]["port"]
    members = config.get("backends") or [config["backend"]]
    assert all(f"ata-policy:{port}" in m for m in members), members
    mw = containers(by_kind("Deployment")["ata"])[0]
    mount = next(m for m in mw["volumeMounts"] if m["name"] == "config")["mountPath"]
    assert mw["args"] == ["serve", "--config", f"{mount}/ata.toml"]
    listen_port = int(config["listen"].rsplit(":", 1)[1])
    assert listen_port == next(p["containerPort"] for p in mw["ports"] if p["name"] == "grpc")
    if not ata_bin().exists():
        pytest.skip(f"{ata_bin()} not built")
    path = tmp_path / "ata.toml"
    path.write_text(text)
    r = subprocess.run([str(ata_bin()), "serve", "--config", str(path), "--print-config"],
                       capture_output=True, text=True, timeout=30, env={"PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    resolved = tomllib.loads(r.stdout)
    assert resolved["backends"] == members and resolved["listen"] == config["listen"]
