#!/usr/bin/python3
"""Checks the Kubernetes manifests under deploy/k8s without a cluster (kubectl needs an API server).

Every file must pass yamllint and parse as YAML documents with apiVersion, kind and metadata.name. For the distributed
training Job (an Indexed Job whose container sets MASTER_ADDR) the launch must be consistent:
completions == parallelism == WORLD_SIZE, RANK taken from the completion index, MASTER_ADDR naming
pod 0 through a headless Service of the Job's subdomain, and MASTER_PORT exposed by the container.
Usage: scripts/check_k8s.py [deploy/k8s]
"""
import pathlib
import shutil
import subprocess
import sys

import yaml


def env_of(container):
    return {e["name"]: e.get("value") for e in container.get("env", [])}


def check_training_job(job, services, errors, where):
    spec = job["spec"]
    pod = spec["template"]["spec"]
    name = job["metadata"]["name"]
    for container in pod["containers"]:
        env = env_of(container)
        if "MASTER_ADDR" not in env:
            continue
        world = int(env.get("WORLD_SIZE", "0"))
        if not (spec.get("completions") == spec.get("parallelism") == world and world > 0):
            errors.append(f"{where}: completions {spec.get('completions')}, parallelism {spec.get('parallelism')} "
                          f"and WORLD_SIZE {world} must be equal")
        command = " ".join(container.get("command", []) + container.get("args", []))
        if "RANK=$JOB_COMPLETION_INDEX" not in command and "RANK" not in env:
            errors.append(f"{where}: RANK is not set from the completion index")
        subdomain = pod.get("subdomain")
        expected = f"{name}-0.{subdomain}"
        if env["MASTER_ADDR"] != expected:
            errors.append(f"{where}: MASTER_ADDR {env['MASTER_ADDR']} should be {expected} (pod 0 of the Job)")
        service = services.get(subdomain)
        if service is None or service["spec"].get("clusterIP") != "None":
            errors.append(f"{where}: no headless Service named {subdomain} for the rendezvous")
        ports = [p["containerPort"] for p in container.get("ports", [])]
        if int(env.get("MASTER_PORT", "0")) not in ports:
            errors.append(f"{where}: MASTER_PORT {env.get('MASTER_PORT')} is not a container port")
        if "depth_trainer" not in command:
            errors.append(f"{where}: the container does not run depth_trainer")


def main():
    root = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else pathlib.Path(__file__).parent.parent / "deploy/k8s")
    files = sorted(root.glob("*.yaml"))
    if not files:
        print(f"check_k8s: no manifests under {root}")
        return 1
    errors = []
    yamllint = shutil.which("yamllint")
    if yamllint is None:
        errors.append("yamllint is not installed (scripts/install-deps.sh)")
    else:
        rules = "{extends: default, rules: {line-length: {max: 120}, document-start: disable}}"
        lint = subprocess.run([yamllint, "-f", "parsable", "-d", rules] + [str(f) for f in files],
                              capture_output=True, text=True)
        errors += [line for line in lint.stdout.splitlines() if line.strip()]
    for path in files:
        try:
            docs = [d for d in yaml.safe_load_all(path.read_text()) if d is not None]
        except yaml.YAMLError as e:
            errors.append(f"{path}: {e}")
            continue
        services = {}
        for i, doc in enumerate(docs):
            for key in ("apiVersion", "kind", "metadata"):
                if key not in doc:
                    errors.append(f"{path} document {i}: no {key}")
            if doc.get("kind") == "Service":
                services[doc["metadata"]["name"]] = doc
        for i, doc in enumerate(docs):
            if doc.get("kind") == "Job" and doc["spec"].get("completionMode") == "Indexed":
                check_training_job(doc, services, errors, f"{path} document {i}")
        print(f"check_k8s: {path}: {len(docs)} documents")
    for e in errors:
        print("check_k8s: " + e)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
