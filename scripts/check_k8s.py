#!/usr/bin/python3
"""Checks the Kubernetes manifests under deploy/k8s without a cluster (kubectl needs an API server).

Every file must pass yamllint and parse as YAML documents with apiVersion, kind and metadata.name. For the distributed
training Job (an Indexed Job whose container sets MASTER_ADDR) the launch must be consistent:
completions == parallelism == WORLD_SIZE, RANK taken from the completion index, MASTER_ADDR naming
pod 0 through a headless Service of the Job's subdomain, and MASTER_PORT exposed by the container.
For serving (the depth-server Deployment): the server config in its ConfigMap parses as a
depth.v1.ServerConfig text proto (protoc), and the references between the manifests, the config, the
image (Dockerfile) and the proxies (deploy/proxy: nginx as rendered, Envoy) hold: ports, probe ports,
mounted config and secret paths, the drain deadline against the termination grace, the Redis
Service the session store names, the session-id header the client library sets.
Usage: scripts/check_k8s.py [deploy/k8s]
"""
import pathlib
import re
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


def port_of(address):
    return int(address.rsplit(":", 1)[1])


def text_field(textproto, name):
    m = re.search(rf'^\s*{name}:\s*"?([^"\n]*)"?', textproto, re.M)
    return m.group(1) if m else None


def mounted(container, volumes, path, kind):
    """The volume of `kind` (configMap / secret) whose mount holds `path`, or None."""
    for m in container.get("volumeMounts", []):
        if path.startswith(m["mountPath"].rstrip("/") + "/"):
            volume = volumes.get(m["name"], {})
            if kind in volume:
                return volume[kind], path[len(m["mountPath"].rstrip("/")) + 1:]
    return None


def check_serving(all_docs, repo, errors):
    by_kind = {}
    for where, doc in all_docs:
        by_kind.setdefault(doc["kind"], {})[doc["metadata"]["name"]] = (where, doc)
    deployment = by_kind.get("Deployment", {}).get("depth-server")
    if deployment is None:
        errors.append("no depth-server Deployment")
        return
    where, dep = deployment
    pod = dep["spec"]["template"]["spec"]
    labels = dep["spec"]["template"]["metadata"]["labels"]
    container = pod["containers"][0]
    volumes = {v["name"]: v for v in pod.get("volumes", [])}
    args = dict(a.lstrip("-").split("=", 1) for a in container.get("args", []) if "=" in a)
    config_path = args.get("config")
    found = mounted(container, volumes, config_path or "", "configMap")
    if found is None:
        errors.append(f"{where}: --config={config_path} is not in a mounted ConfigMap")
        return
    cm_ref, key = found
    cm = by_kind.get("ConfigMap", {}).get(cm_ref["name"])
    if cm is None or key not in cm[1].get("data", {}):
        errors.append(f"{where}: ConfigMap {cm_ref['name']} has no key {key}")
        return
    config = cm[1]["data"][key]
    proto = repo / "proto"
    encoded = subprocess.run(["protoc", f"-I{proto}", "--encode=depth.v1.ServerConfig",
                              "depth/v1/server_config.proto"], input=config.encode(), capture_output=True)
    if encoded.returncode != 0:
        errors.append(f"{cm[0]}: {key} is not a valid ServerConfig: {encoded.stderr.decode().strip()}")
    ports = {p["containerPort"] for p in container.get("ports", [])}
    named = {p["name"]: p["containerPort"] for p in container.get("ports", [])}
    listen = port_of(text_field(config, "listen") or ":0")
    metrics = port_of(text_field(config, "metrics_listen") or ":0")
    for port, what in ((listen, "listen"), (metrics, "metrics_listen")):
        if port not in ports:
            errors.append(f"{where}: the config's {what} port {port} is not a container port")
    for probe in ("readinessProbe", "livenessProbe"):
        grpc = container.get(probe, {}).get("grpc")
        if grpc is None or grpc.get("port") != listen:
            errors.append(f"{where}: {probe} is not a gRPC probe on the listen port {listen}")
    for path, what in ((args.get("tokens_file", ""), "--tokens_file"),
                       (text_field(config, "snapshot_key_files") or "", "snapshot_key_files")):
        if not path or mounted(container, volumes, path, "secret") is None:
            errors.append(f"{where}: {what} {path!r} is not in a mounted Secret")
    drain = int(text_field(config, "drain_deadline_s") or 20)
    pre_stop = container.get("lifecycle", {}).get("preStop", {}).get("exec", {}).get("command", [])
    sleep = int(pre_stop[1]) if len(pre_stop) == 2 and pre_stop[0] == "sleep" else 0
    grace = pod.get("terminationGracePeriodSeconds", 30)
    if grace < drain + sleep:
        errors.append(f"{where}: terminationGracePeriodSeconds {grace} < preStop {sleep} s + drain_deadline_s {drain}")
    dockerfile = (repo / "Dockerfile").read_text()
    exposed = {int(p) for line in re.findall(r"^EXPOSE (.*)$", dockerfile, re.M) for p in line.split()}
    if not {listen, metrics} <= exposed:
        errors.append(f"Dockerfile: EXPOSE {sorted(exposed)} lacks the ports {listen}, {metrics}")
    uid = re.search(r"--uid (\d+)", dockerfile)
    if uid is None or pod.get("securityContext", {}).get("runAsUser") != int(uid.group(1)):
        errors.append(f"{where}: runAsUser is not the image's user ({uid.group(1) if uid else '?'})")
    # The headless Service the proxies resolve, and the autoscaler and the disruption budget.
    services = by_kind.get("Service", {})
    pods_svc = services.get("depth-server-pods")
    if pods_svc is None or pods_svc[1]["spec"].get("clusterIP") != "None":
        errors.append("no headless Service depth-server-pods for the proxies")
    else:
        if pods_svc[1]["spec"]["selector"].items() - labels.items():
            errors.append(f"{pods_svc[0]}: selector does not match the depth-server pods")
        for p in pods_svc[1]["spec"]["ports"]:
            target = p.get("targetPort", p["port"])
            if (named.get(target) if isinstance(target, str) else target) is None:
                errors.append(f"{pods_svc[0]}: targetPort {target} is not a container port")
    hpa = by_kind.get("HorizontalPodAutoscaler", {}).get("depth-server")
    if hpa is None or hpa[1]["spec"]["scaleTargetRef"]["name"] != "depth-server":
        errors.append("no HorizontalPodAutoscaler for the depth-server Deployment")
    elif hpa[1]["spec"].get("minReplicas", 1) < 2:
        errors.append(f"{hpa[0]}: fewer than 2 replicas leave no one to resume a draining replica's sessions")
    pdb = by_kind.get("PodDisruptionBudget", {}).get("depth-server")
    if pdb is None or pdb[1]["spec"]["selector"]["matchLabels"].items() - labels.items():
        errors.append("no PodDisruptionBudget selecting the depth-server pods")
    store = text_field(config, "session_store") or ""
    m = re.match(r"redis://([^:/]+):(\d+)", store)
    if m is None:
        errors.append(f"{cm[0]}: replicas need a shared redis:// session_store, not {store!r}")
    else:
        redis = services.get(m.group(1))
        if redis is None or int(m.group(2)) not in [p["port"] for p in redis[1]["spec"]["ports"]]:
            errors.append(f"{cm[0]}: session_store {store} names no Service port")
    # The proxies: the header the client library sets, the upstream the headless Service serves.
    header = re.search(r'kSessionIdHeader\[\] = "([^"]+)"', (repo / "client/depth_stream.h").read_text()).group(1)
    proxy_cm = by_kind.get("ConfigMap", {}).get("depth-proxy-config")
    if proxy_cm is None:
        errors.append("no depth-proxy-config ConfigMap")
    else:
        rendered = subprocess.run([str(repo / "deploy/proxy/render_nginx.sh"), f"0.0.0.0:{listen}", "/tmp/nginx",
                                   f"depth-server-pods:{listen}"], capture_output=True, text=True).stdout
        if proxy_cm[1]["data"].get("nginx.conf") != rendered:
            errors.append(f"{proxy_cm[0]}: nginx.conf differs from deploy/proxy/render_nginx.sh's output")
        if f"$http_{header.replace('-', '_')}" not in rendered:
            errors.append(f"deploy/proxy/nginx.conf.template does not hash on the client's {header} header")
    envoy = yaml.safe_load((repo / "deploy/proxy/envoy.yaml").read_text())
    cluster = envoy["static_resources"]["clusters"][0]
    if cluster.get("lb_policy") not in ("RING_HASH", "MAGLEV"):
        errors.append("deploy/proxy/envoy.yaml: the cluster does not hash consistently")
    routes = [r for l in envoy["static_resources"]["listeners"] for fc in l["filter_chains"] for f in fc["filters"]
              for vh in f["typed_config"]["route_config"]["virtual_hosts"] for r in vh["routes"]]
    if not any(h.get("header", {}).get("header_name") == header for r in routes
               for h in r["route"].get("hash_policy", [])):
        errors.append(f"deploy/proxy/envoy.yaml: no route hashes on {header}")
    addresses = [e["endpoint"]["address"]["socket_address"] for ep in cluster["load_assignment"]["endpoints"]
                 for e in ep["lb_endpoints"]]
    if not any(a["address"] == "depth-server-pods" and a["port_value"] == listen for a in addresses):
        errors.append(f"deploy/proxy/envoy.yaml: no endpoint depth-server-pods:{listen}")
    print(f"check_k8s: serving: config, {len(by_kind)} kinds, nginx and Envoy proxies consistent" if not errors
          else "check_k8s: serving: inconsistencies found")


def main():
    root = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else pathlib.Path(__file__).parent.parent / "deploy/k8s")
    files = sorted(root.glob("*.yaml"))
    if not files:
        print(f"check_k8s: no manifests under {root}")
        return 1
    errors = []
    all_docs = []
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
            all_docs.append((f"{path} document {i}", doc))
            if doc.get("kind") == "Job" and doc["spec"].get("completionMode") == "Indexed":
                check_training_job(doc, services, errors, f"{path} document {i}")
        print(f"check_k8s: {path}: {len(docs)} documents")
    check_serving(all_docs, root.resolve().parent.parent, errors)
    for e in errors:
        print("check_k8s: " + e)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
