"""deploy/k8s validates against the Kubernetes schemas (kubernetes-validate ships
them; no cluster needed) and agrees with the server it deploys."""

from __future__ import annotations

import copy
import re
import subprocess
from pathlib import Path

import kubernetes_validate
import pytest
import yaml

from rth_client.testing import server_binary

K8S = Path(__file__).resolve().parents[1] / "k8s"
VERSION = "1.31.0"
FILES = sorted([*K8S.glob("*.yaml"), K8S / "secret.yaml.example"])


def documents():
    return [(f.name, doc) for f in FILES for doc in yaml.safe_load_all(f.read_text()) if doc]


def by_kind(kind: str) -> dict:
    [doc] = [d for _, d in documents() if d["kind"] == kind and d["metadata"].get("namespace") is None]
    return doc


@pytest.mark.parametrize("name, doc", documents(), ids=lambda x: x if isinstance(x, str) else "")
def test_each_manifest_is_valid_kubernetes(name, doc):
    kubernetes_validate.validate(doc, VERSION, strict=True)


def test_the_validator_rejects_a_misspelt_field():
    broken = copy.deepcopy(by_kind("Deployment"))
    broken["spec"]["template"]["spec"]["containers"][0]["readinesProbe"] = {"httpGet": {"path": "/readyz", "port": 8080}}
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(broken, VERSION, strict=True)


def test_the_deployment_matches_the_server():
    server_help = subprocess.run([str(server_binary()), "--help"], check=True, capture_output=True, text=True).stdout
    known = set(re.findall(r"RTH_[A-Z_]+", server_help))
    config = by_kind("ConfigMap")["data"]
    assert {k for k in config if k.startswith("RTH_")} <= known
    container = by_kind("Deployment")["spec"]["template"]["spec"]["containers"][0]
    assert {e["name"] for e in container["env"]} <= known
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    assert config["RTH_GRPC_ADDR"].endswith(f":{ports['grpc']}") and config["RTH_HTTP_ADDR"].endswith(f":{ports['http']}")
    mounts = {m["name"]: m["mountPath"] for m in container["volumeMounts"]}
    assert config["RTH_CORRECTIONS"].startswith(mounts["data"] + "/")
    assert [e["value"] for e in container["env"] if e["name"] == "RTH_AUTH_TOKENS_FILE"] == [mounts["tokens"] + "/tokens"]


def test_the_autoscaler_uses_a_metric_the_server_exports_and_the_adapter_serves():
    hpa_metric = by_kind("HorizontalPodAutoscaler")["spec"]["metrics"][0]["pods"]["metric"]["name"]
    metrics_rs = (Path(__file__).resolve().parents[2] / "server" / "src" / "metrics.rs").read_text()
    assert f'"{hpa_metric}"' in metrics_rs
    [adapter] = [d for _, d in documents() if d["metadata"]["name"] == "adapter-config"]
    rules = yaml.safe_load(adapter["data"]["config.yaml"])["rules"]
    assert any(r["name"]["as"] == hpa_metric and r["seriesQuery"].startswith(hpa_metric) for r in rules)


def test_the_example_secret_is_not_applied_with_the_directory():
    applied = [f.name for f in K8S.iterdir() if f.suffix in (".yaml", ".yml", ".json")]
    assert not any(yaml.safe_load((K8S / n).read_text())["kind"] == "Secret" for n in applied)


# The merge keys kubectl's strategic merge uses for the lists the TLS patch touches.
MERGE_KEYS = {"containers": "name", "env": "name", "volumes": "name", "volumeMounts": "mountPath"}


def strategic_merge(base, patch, key=None):
    """`patch` merged into `base` as `kubectl patch` merges a Deployment: maps key by
    key, the lists above item by item on their merge key, anything else replaced."""
    if isinstance(base, dict) and isinstance(patch, dict):
        merged = dict(base)
        for k, v in patch.items():
            merged[k] = strategic_merge(base[k], v, k) if k in base else v
        return merged
    if isinstance(base, list) and key in MERGE_KEYS:
        field = MERGE_KEYS[key]
        merged = list(base)
        for item in patch:
            at = next((i for i, b in enumerate(merged) if b[field] == item[field]), None)
            if at is None:
                merged.append(item)
            else:
                merged[at] = strategic_merge(merged[at], item)
        return merged
    return patch


def test_the_tls_patch_gives_a_valid_deployment_with_https_probes():
    patch = yaml.safe_load((K8S / "tls" / "deployment-tls.patch.yaml").read_text())
    deployment = strategic_merge(by_kind("Deployment"), patch)
    kubernetes_validate.validate(deployment, VERSION, strict=True)
    [container] = deployment["spec"]["template"]["spec"]["containers"]
    for probe in ("readinessProbe", "livenessProbe", "startupProbe"):
        assert container[probe]["httpGet"]["scheme"] == "HTTPS", probe
        assert container[probe]["periodSeconds"] == by_kind("Deployment")["spec"]["template"]["spec"]["containers"][0][probe]["periodSeconds"]
    env = {e["name"]: e["value"] for e in container["env"]}
    server_help = subprocess.run([str(server_binary()), "--help"], check=True, capture_output=True, text=True).stdout
    assert {"RTH_TLS_CERT", "RTH_TLS_KEY", "RTH_AUTH_TOKENS_FILE"} <= set(env) <= set(re.findall(r"RTH_[A-Z_]+", server_help))
    mounts = {m["name"]: m["mountPath"] for m in container["volumeMounts"]}
    assert env["RTH_TLS_CERT"] == mounts["tls"] + "/tls.crt" and env["RTH_TLS_KEY"] == mounts["tls"] + "/tls.key"
    volumes = {v["name"]: v for v in deployment["spec"]["template"]["spec"]["volumes"]}
    assert volumes["tls"]["secret"]["secretName"] == "rth-tls" and "tokens" in volumes
