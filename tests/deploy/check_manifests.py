#!/usr/bin/python3
"""Schema and consistency checks of roadcalib's deployment files (Debian's python3 + python3-yaml).

  check_manifests.py manifests NAME RENDERED.yaml   the output of `kubectl kustomize` of one overlay
  check_manifests.py compose docker-compose.yaml
  check_manifests.py dockerfile Dockerfile .dockerignore [BINARY ...]

Prints one line per check ("ok" or "FAIL") and exits 1 when any check failed.
"""
import base64
import json
import os
import re
import shutil
import subprocess
import sys

import yaml

SERVER_PORT = 50051
REGISTRY_PATH = "/var/lib/roadcalib"
DEFAULT_DRAIN_S = 20.0
SERVER_WATCHDOG_S = 2.0  # server/main.cc exits this long after the drain deadline

# apiVersion/kind pairs the manifests may use, and the ones each overlay must contain.
ALLOWED = {
    ("apps/v1", "Deployment"),
    ("v1", "Service"),
    ("v1", "PersistentVolumeClaim"),
    ("autoscaling/v2", "HorizontalPodAutoscaler"),
    ("policy/v1", "PodDisruptionBudget"),
    ("networking.k8s.io/v1", "NetworkPolicy"),
    ("v1", "Secret"),
    ("batch/v1", "CronJob"),
}


class Checker:
    def __init__(self, scope):
        self.scope = scope
        self.failures = []
        self.count = 0

    def check(self, cond, what):
        self.count += 1
        if cond:
            print(f"  ok   {self.scope}: {what}")
        else:
            print(f"  FAIL {self.scope}: {what}")
            self.failures.append(what)
        return bool(cond)

    def info(self, what):
        print(f"  --   {self.scope}: {what}")


def get(d, *path, default=None):
    for p in path:
        if isinstance(d, dict) and p in d:
            d = d[p]
        elif isinstance(d, list) and isinstance(p, int) and -len(d) <= p < len(d):
            d = d[p]
        else:
            return default
    return d


def quantity(q):
    """A Kubernetes quantity ("500m", "2", "1Gi", "256M") as a float in base units."""
    if isinstance(q, (int, float)):
        return float(q)
    m = re.fullmatch(r"([0-9.]+)(m|k|M|G|T|Ki|Mi|Gi|Ti)?", str(q))
    if not m:
        raise ValueError(f"not a quantity: {q!r}")
    scale = {None: 1, "m": 1e-3, "k": 1e3, "M": 1e6, "G": 1e9, "T": 1e12,
             "Ki": 2**10, "Mi": 2**20, "Gi": 2**30, "Ti": 2**40}[m.group(2)]
    return float(m.group(1)) * scale


def selects(selector, labels):
    """matchLabels selector (non-empty) is a subset of labels."""
    return bool(selector) and isinstance(labels, dict) and all(
        labels.get(k) == v for k, v in selector.items())


def env_of(container):
    return {e.get("name"): e.get("value") for e in container.get("env") or []}


def image_ok(image):
    """An explicit tag or digest, not :latest."""
    if not isinstance(image, str) or not image:
        return False
    if "@sha256:" in image:
        return True
    last = image.rsplit("/", 1)[-1]
    return ":" in last and not last.endswith(":latest")


def probe_ok(probe, ports):
    """A grpc probe on the server's port, or the exec alternative through `roadcalib health`."""
    if not isinstance(probe, dict):
        return False
    if "grpc" in probe:
        return get(probe, "grpc", "port") in ports
    cmd = get(probe, "exec", "command") or []
    return cmd[:2] == ["roadcalib", "health"] and "--server" in cmd


def check_pod_security(c, spec, container, what):
    psc = spec.get("securityContext") or {}
    csc = container.get("securityContext") or {}
    uid = csc.get("runAsUser", psc.get("runAsUser"))
    c.check(csc.get("runAsNonRoot", psc.get("runAsNonRoot")) is True and uid not in (None, 0),
            f"{what}: runs as non-root (runAsNonRoot, runAsUser={uid})")
    c.check(csc.get("readOnlyRootFilesystem") is True, f"{what}: readOnlyRootFilesystem")
    c.check(csc.get("allowPrivilegeEscalation") is False, f"{what}: allowPrivilegeEscalation false")
    c.check("ALL" in (get(csc, "capabilities", "drop") or []), f"{what}: drops ALL capabilities")


def check_resources(c, container, what):
    res = container.get("resources") or {}
    req, lim = res.get("requests") or {}, res.get("limits") or {}
    if not c.check("cpu" in req and "memory" in req and "memory" in lim,
                   f"{what}: resources requests cpu/memory and limits memory"):
        return
    try:
        fits = all(quantity(req[k]) <= quantity(lim[k]) for k in ("cpu", "memory") if k in lim)
    except ValueError as e:
        fits = False
        c.info(str(e))
    c.check(fits, f"{what}: requests <= limits ({req} / {lim})")


def check_volumes(c, spec, container, what, pvcs, secrets):
    volumes = {v.get("name"): v for v in spec.get("volumes") or []}
    for m in container.get("volumeMounts") or []:
        c.check(m.get("name") in volumes, f"{what}: volumeMount {m.get('name')} has a volume")
    for name, v in volumes.items():
        if "persistentVolumeClaim" in v:
            claim = get(v, "persistentVolumeClaim", "claimName")
            c.check(claim in pvcs, f"{what}: volume {name} -> PVC {claim} is rendered")
        if "secret" in v:
            sname = get(v, "secret", "secretName")
            c.check(sname in secrets, f"{what}: volume {name} -> Secret {sname} is rendered")
    return volumes


def check_manifests(name, path):
    c = Checker(name)
    with open(path, encoding="utf-8") as f:
        docs = [d for d in yaml.safe_load_all(f) if d is not None]
    c.check(len(docs) > 0, f"{path} holds {len(docs)} documents")
    by_kind = {}
    for d in docs:
        if not c.check(isinstance(d, dict), "document is a mapping"):
            continue
        pair = (d.get("apiVersion"), d.get("kind"))
        dname = get(d, "metadata", "name")
        c.check(pair in ALLOWED, f"{pair[0]} {pair[1]} {dname}: an expected apiVersion/kind")
        c.check(isinstance(dname, str) and re.fullmatch(r"[a-z0-9]([-a-z0-9.]*[a-z0-9])?", dname or "")
                and len(dname) <= 253, f"{pair[1]} {dname}: metadata.name is a valid name")
        by_kind.setdefault(pair[1], []).append(d)
    for _, kind in sorted(ALLOWED, key=lambda p: p[1]):
        c.check(kind in by_kind, f"renders at least one {kind}")
    for kind, items in by_kind.items():
        names = [get(d, "metadata", "name") for d in items]
        c.check(len(names) == len(set(names)), f"{kind} names are unique: {names}")
    namespaces = {get(d, "metadata", "namespace") for d in docs if isinstance(d, dict)}
    c.check(len(namespaces) == 1, f"one namespace for every object: {sorted(map(str, namespaces))}")

    pvcs = {get(d, "metadata", "name"): d for d in by_kind.get("PersistentVolumeClaim", [])}
    secrets = {get(d, "metadata", "name"): d for d in by_kind.get("Secret", [])}
    services = {get(d, "metadata", "name"): d for d in by_kind.get("Service", [])}
    deployments = {get(d, "metadata", "name"): d for d in by_kind.get("Deployment", [])}
    images = set()

    for dname, d in deployments.items():
        what = f"Deployment {dname}"
        spec = d.get("spec") or {}
        tspec = get(spec, "template", "spec") or {}
        tlabels = get(spec, "template", "metadata", "labels") or {}
        replicas = spec.get("replicas", 1)
        c.check(isinstance(replicas, int) and replicas >= 2, f"{what}: replicas {replicas} >= 2")
        c.check(selects(get(spec, "selector", "matchLabels"), tlabels),
                f"{what}: spec.selector matches the template labels {tlabels}")
        containers = tspec.get("containers") or []
        c.check(len(containers) >= 1, f"{what}: has containers")
        for ct in containers:
            cw = f"{what}/{ct.get('name')}"
            images.add(ct.get("image"))
            c.check(image_ok(ct.get("image")), f"{cw}: image {ct.get('image')} has a tag, not latest")
            ports = {p.get("containerPort") for p in ct.get("ports") or []}
            c.check(SERVER_PORT in ports, f"{cw}: exposes containerPort {SERVER_PORT}")
            env = env_of(ct)
            c.check(str(env.get("ROADCALIB_LISTEN", "")).endswith(f":{SERVER_PORT}"),
                    f"{cw}: ROADCALIB_LISTEN {env.get('ROADCALIB_LISTEN')} on port {SERVER_PORT}")
            c.check(env.get("ROADCALIB_REGISTRY") == REGISTRY_PATH,
                    f"{cw}: ROADCALIB_REGISTRY {REGISTRY_PATH}")
            for probe in ("readinessProbe", "livenessProbe"):
                c.check(probe_ok(ct.get(probe), ports),
                        f"{cw}: {probe} through grpc health on port {SERVER_PORT}")
            check_resources(c, ct, cw)
            check_pod_security(c, tspec, ct, cw)
            volumes = check_volumes(c, tspec, ct, cw, pvcs, secrets)
            reg = [m for m in ct.get("volumeMounts") or [] if m.get("mountPath") == REGISTRY_PATH]
            claim = get(volumes.get(reg[0].get("name")) if reg else {}, "persistentVolumeClaim",
                        "claimName")
            c.check(claim in pvcs and "ReadWriteMany" in (get(pvcs.get(claim), "spec", "accessModes")
                                                          or []),
                    f"{cw}: {REGISTRY_PATH} is the ReadWriteMany PVC {claim}")
            c.check(not (reg and reg[0].get("readOnly")), f"{cw}: registry mounted read-write")
            drain = float(env.get("ROADCALIB_DRAIN_SECONDS") or DEFAULT_DRAIN_S)
            pre = get(ct, "lifecycle", "preStop", "exec", "command") or []
            pre_s = float(pre[1]) if len(pre) == 2 and pre[0] == "sleep" else 0.0
            tgp = tspec.get("terminationGracePeriodSeconds", 30)
            need = pre_s + drain + SERVER_WATCHDOG_S
            c.check(isinstance(tgp, int) and tgp > 20 and tgp > need,
                    f"{cw}: terminationGracePeriodSeconds {tgp} > preStop {pre_s:g} + drain "
                    f"{drain:g} + watchdog {SERVER_WATCHDOG_S:g} s")
            c.info(f"{cw}: replicas {replicas}, image {ct.get('image')}, resources "
                   f"{json.dumps(ct.get('resources'), sort_keys=True)}")

    def deployment_labels():
        return [get(d, "spec", "template", "metadata", "labels") or {} for d in deployments.values()]

    for sname, s in services.items():
        what = f"Service {sname}"
        c.check(any(selects(get(s, "spec", "selector"), l) for l in deployment_labels()),
                f"{what}: selector matches a Deployment's pods")
        ports = get(s, "spec", "ports") or []
        c.check(any(p.get("port") == SERVER_PORT and p.get("targetPort") in (SERVER_PORT, "grpc")
                    for p in ports), f"{what}: port {SERVER_PORT} -> the grpc container port")

    for pname, p in pvcs.items():
        what = f"PersistentVolumeClaim {pname}"
        c.check("ReadWriteMany" in (get(p, "spec", "accessModes") or []),
                f"{what}: accessModes contains ReadWriteMany")
        req = get(p, "spec", "resources", "requests", "storage")
        c.check(req is not None, f"{what}: requests storage ({req})")

    for h in by_kind.get("HorizontalPodAutoscaler", []):
        what = f"HorizontalPodAutoscaler {get(h, 'metadata', 'name')}"
        ref = get(h, "spec", "scaleTargetRef") or {}
        c.check(ref.get("kind") == "Deployment" and ref.get("apiVersion") == "apps/v1"
                and ref.get("name") in deployments,
                f"{what}: scaleTargetRef names the Deployment {ref.get('name')}")
        lo, hi = get(h, "spec", "minReplicas", default=1), get(h, "spec", "maxReplicas")
        c.check(isinstance(lo, int) and isinstance(hi, int) and 2 <= lo <= hi,
                f"{what}: 2 <= minReplicas {lo} <= maxReplicas {hi}")
        dep = deployments.get(ref.get("name"))
        if dep is not None and isinstance(lo, int) and isinstance(hi, int):
            r = get(dep, "spec", "replicas", default=1)
            c.check(lo <= r <= hi, f"{what}: Deployment replicas {r} within [{lo}, {hi}]")
        c.check(len(get(h, "spec", "metrics") or []) >= 1, f"{what}: has metrics")

    for p in by_kind.get("PodDisruptionBudget", []):
        what = f"PodDisruptionBudget {get(p, 'metadata', 'name')}"
        spec = p.get("spec") or {}
        c.check(any(selects(get(spec, "selector", "matchLabels"), l) for l in deployment_labels()),
                f"{what}: selector matches a Deployment's pods")
        c.check(("minAvailable" in spec) != ("maxUnavailable" in spec),
                f"{what}: exactly one of minAvailable / maxUnavailable")
        if isinstance(spec.get("minAvailable"), int):
            r = min(get(d, "spec", "replicas", default=1) for d in deployments.values())
            c.check(spec["minAvailable"] < r, f"{what}: minAvailable < replicas {r} (drains possible)")

    for n in by_kind.get("NetworkPolicy", []):
        what = f"NetworkPolicy {get(n, 'metadata', 'name')}"
        spec = n.get("spec") or {}
        c.check(any(selects(get(spec, "podSelector", "matchLabels"), l) for l in deployment_labels()),
                f"{what}: podSelector matches a Deployment's pods")
        c.check("Ingress" in (spec.get("policyTypes") or []), f"{what}: policyTypes has Ingress")
        rules = spec.get("ingress") or []
        ports = [p for r in rules for p in (r.get("ports") or [])]
        c.check(rules and all(r.get("ports") for r in rules)
                and all(p.get("port") in (SERVER_PORT, "grpc") and p.get("protocol", "TCP") == "TCP"
                        for p in ports),
                f"{what}: ingress only on TCP {SERVER_PORT} ({ports})")

    for sname, s in secrets.items():
        what = f"Secret {sname}"
        data = dict(s.get("stringData") or {})
        for k, v in (s.get("data") or {}).items():
            try:
                data[k] = base64.b64decode(v).decode("utf-8", "replace")
            except ValueError:
                c.check(False, f"{what}: data.{k} is base64")
        c.check(len(data) > 0, f"{what}: has keys {sorted(data)}")
        if s.get("type") == "kubernetes.io/tls":
            c.check({"tls.crt", "tls.key"} <= set(data), f"{what}: kubernetes.io/tls with tls.crt, tls.key")
        c.check(not any("-----BEGIN" in v for v in data.values()),
                f"{what}: placeholders only (no PEM material committed)")

    for cj in by_kind.get("CronJob", []):
        what = f"CronJob {get(cj, 'metadata', 'name')}"
        spec = cj.get("spec") or {}
        c.check(len(str(spec.get("schedule", "")).split()) == 5, f"{what}: schedule {spec.get('schedule')!r}")
        c.check(spec.get("concurrencyPolicy") == "Forbid", f"{what}: concurrencyPolicy Forbid")
        pspec = get(spec, "jobTemplate", "spec", "template", "spec") or {}
        c.check(pspec.get("restartPolicy") in ("Never", "OnFailure"),
                f"{what}: restartPolicy {pspec.get('restartPolicy')}")
        containers = pspec.get("containers") or []
        c.check(len(containers) >= 1, f"{what}: has containers")
        for ct in containers:
            cw = f"{what}/{ct.get('name')}"
            images.add(ct.get("image"))
            c.check(image_ok(ct.get("image")), f"{cw}: image {ct.get('image')} has a tag, not latest")
            cmd = (ct.get("command") or []) + (ct.get("args") or [])
            c.check(cmd[:2] in (["roadcalib", "batch"], ["roadcalib", "prune"]),
                    f"{cw}: runs roadcalib batch or prune")
            server = cmd[cmd.index("--server") + 1] if "--server" in cmd[:-1] else ""
            host, _, port = server.rpartition(":")
            c.check(host in services and port.isdigit() and any(
                p.get("port") == int(port) for p in get(services[host], "spec", "ports") or []),
                f"{cw}: --server {server} is a rendered Service and port")
            if cmd[1:2] == ["batch"]:
                c.check("--bundles" in cmd[:-1], f"{cw}: --bundles given")
            else:
                c.check("--keep_versions" in cmd[:-1] or "--trash_min_age_days" in cmd[:-1],
                        f"{cw}: says what to prune")
            check_resources(c, ct, cw)
            check_pod_security(c, pspec, ct, cw)
            check_volumes(c, pspec, ct, cw, pvcs, secrets)
    c.check(len(images) == 1, f"one image for the server and the jobs: {sorted(map(str, images))}")
    return c


def seconds(v):
    """A compose duration ("30s", "1m30s", 45) in seconds."""
    if isinstance(v, (int, float)):
        return float(v)
    total, rest = 0.0, str(v)
    for num, unit in re.findall(r"([0-9.]+)(us|ms|s|m|h)", rest):
        total += float(num) * {"us": 1e-6, "ms": 1e-3, "s": 1, "m": 60, "h": 3600}[unit]
    return total


def check_compose(path):
    c = Checker("compose")
    with open(path, encoding="utf-8") as f:
        doc = yaml.safe_load(f)
    c.check(isinstance(doc, dict) and isinstance(doc.get("services"), dict), f"{path} parses, has services")
    svc = get(doc, "services", "roadcalib") or {}
    c.check(bool(svc), "service roadcalib")
    ctx = os.path.join(os.path.dirname(os.path.abspath(path)), get(svc, "build", "context", default="."))
    dockerfile = get(svc, "build", "dockerfile", default="Dockerfile")
    c.check(os.path.isfile(os.path.join(ctx, dockerfile)), f"build context {ctx} holds {dockerfile}")
    test = get(svc, "healthcheck", "test") or []
    c.check(isinstance(test, list) and test[:1] == ["CMD"] and test[1:3] == ["roadcalib", "health"]
            and "--server" in test, f"healthcheck: {test}")
    env = svc.get("environment") or {}
    if isinstance(env, list):
        env = dict(e.split("=", 1) for e in env)
    listen_port = str(env.get("ROADCALIB_LISTEN", "0.0.0.0:50051")).rpartition(":")[2]
    hc_server = test[test.index("--server") + 1] if "--server" in test[:-1] else ""
    c.check(hc_server.endswith(f":{listen_port}"), f"healthcheck --server {hc_server} on the listen port")
    c.check(env.get("ROADCALIB_REGISTRY", REGISTRY_PATH) == REGISTRY_PATH, f"registry at {REGISTRY_PATH}")
    vols = svc.get("volumes") or []
    named = [v.split(":")[0] for v in vols if isinstance(v, str) and v.split(":")[1:2] == [REGISTRY_PATH]]
    c.check(len(named) == 1 and named[0] in (doc.get("volumes") or {}),
            f"the registry is the named volume {named} declared under volumes:")
    c.check(any(str(p).endswith(f":{listen_port}") for p in svc.get("ports") or []),
            f"publishes port {listen_port}: {svc.get('ports')}")
    drain = float(env.get("ROADCALIB_DRAIN_SECONDS", DEFAULT_DRAIN_S))
    grace = seconds(svc.get("stop_grace_period", "10s"))
    c.check(grace > drain + SERVER_WATCHDOG_S, f"stop_grace_period {grace:g} s > drain {drain:g} + 2 s")
    c.check(str(svc.get("user", "")).split(":")[0] not in ("", "0", "root"), f"user {svc.get('user')}")
    batch = get(doc, "services", "batch")
    if batch is not None:
        cmd = (batch.get("entrypoint") or []) + (batch.get("command") or [])
        c.check(cmd[:2] == ["roadcalib", "batch"], f"service batch runs roadcalib batch: {cmd}")
    compose = shutil.which("docker-compose")
    if compose:
        r = subprocess.run([compose, "-f", path, "config", "-q"], capture_output=True, text=True)
        c.check(r.returncode == 0, f"docker-compose config: {r.stderr.strip() or 'valid'}")
    else:
        c.info("docker-compose not installed: schema validation by docker-compose skipped")
    return c


def dockerfile_instructions(path):
    """(INSTRUCTION, arguments) of a Dockerfile, continuation lines joined, comments dropped."""
    out, cur = [], ""
    with open(path, encoding="utf-8") as f:
        for raw in f:
            line = raw.rstrip("\n")
            if line.strip().startswith("#"):
                continue
            if line.endswith("\\"):
                cur += line[:-1] + " "
                continue
            cur += line
            if cur.strip():
                word, _, rest = cur.strip().partition(" ")
                out.append((word.upper(), rest.strip()))
            cur = ""
    return out


def needed_packages(binaries, c):
    """Debian packages of the shared libraries the binaries link directly."""
    pkgs = {}
    for b in binaries:
        dyn = subprocess.run(["readelf", "-d", b], capture_output=True, text=True, check=True).stdout
        needed = re.findall(r"\(NEEDED\)\s+Shared library: \[([^\]]+)\]", dyn)
        ldd = subprocess.run(["ldd", b], capture_output=True, text=True, check=True).stdout
        where = dict(re.findall(r"^\s*(\S+) => (\S+)", ldd, re.M))
        for so in needed:
            path = where.get(so)
            if path is None and so.startswith("ld-linux"):
                pkgs.setdefault("libc6", set()).add(so)
                continue
            owner = ""
            for p in (path, os.path.realpath(path) if path else None):
                if not p:
                    continue
                r = subprocess.run(["dpkg", "-S", p], capture_output=True, text=True)
                if r.returncode == 0:
                    owner = r.stdout.split(":")[0]
                    break
            c.check(owner, f"{os.path.basename(b)}: {so} belongs to a Debian package ({owner or '?'})")
            if owner:
                pkgs.setdefault(owner, set()).add(so)
    return pkgs


def check_dockerfile(path, dockerignore, binaries):
    c = Checker("Dockerfile")
    ins = dockerfile_instructions(path)
    froms = [i for i, (k, _) in enumerate(ins) if k == "FROM"]
    c.check(len(froms) == 2, f"two stages ({len(froms)})")
    if len(froms) != 2:
        return c
    c.check(re.fullmatch(r"debian:12 AS build", ins[froms[0]][1], re.I), f"build stage: FROM {ins[froms[0]][1]}")
    c.check(ins[froms[1]][1] == "debian:12-slim", f"runtime stage: FROM {ins[froms[1]][1]}")
    build, run = ins[froms[0]:froms[1]], ins[froms[1]:]
    build_runs = " ".join(a for k, a in build if k == "RUN")
    c.check("scripts/bootstrap.sh" in build_runs, "build stage installs with scripts/bootstrap.sh")
    c.check("-DCMAKE_BUILD_TYPE=Release" in build_runs
            and re.search(r"--target roadcalib-server roadcalib\b", build_runs),
            "build stage: cmake Release, targets roadcalib-server roadcalib")
    last = {}
    for k, a in run:
        last.setdefault(k, []).append(a)
    c.check(any(a.split(":")[0] == "10001" for a in last.get("USER", [])), f"USER {last.get('USER')}")
    c.check(any(REGISTRY_PATH in a for a in last.get("VOLUME", [])), f"VOLUME {last.get('VOLUME')}")
    c.check(any(str(SERVER_PORT) in a.split() for a in last.get("EXPOSE", [])), f"EXPOSE {last.get('EXPOSE')}")
    env = " ".join(last.get("ENV", []))
    c.check(f"ROADCALIB_LISTEN=0.0.0.0:{SERVER_PORT}" in env and f"ROADCALIB_REGISTRY={REGISTRY_PATH}" in env,
            "ENV ROADCALIB_LISTEN, ROADCALIB_REGISTRY")
    hc = (last.get("HEALTHCHECK") or [""])[-1]
    m = re.search(r"\bCMD\s+(\[.*\])\s*$", hc)
    hc_cmd = json.loads(m.group(1)) if m else []
    c.check(hc_cmd[:4] == ["roadcalib", "health", "--server", f"127.0.0.1:{SERVER_PORT}"],
            f"HEALTHCHECK {hc_cmd}")
    ep = json.loads((last.get("ENTRYPOINT") or ["[]"])[-1])
    c.check(ep == ["roadcalib-server"], f"ENTRYPOINT {ep}")
    installs = [a for k, a in run if k == "RUN" and "apt-get install" in a]
    listed = set()
    for a in installs:
        seg = a.split("apt-get install", 1)[1].split("&&")[0]
        listed |= {w for w in seg.split() if not w.startswith("-")}
    c.check(listed and all(not p.endswith("-dev") for p in listed),
            f"runtime installs {len(listed)} packages, no -dev: {' '.join(sorted(listed))}")
    c.check(all("--no-install-recommends" in a for a in installs), "apt-get install --no-install-recommends")
    if binaries and all(os.path.isfile(b) for b in binaries) and shutil.which("dpkg"):
        pkgs = needed_packages(binaries, c)
        base = {"libc6", "libgcc-s1"}  # in debian:12-slim
        missing = sorted(set(pkgs) - listed - base)
        extra = sorted(listed - set(pkgs))
        c.check(not missing, f"runtime list covers every directly linked library (missing: {missing})")
        c.check(not extra, f"runtime list has nothing the binaries do not link (extra: {extra})")
    else:
        c.info(f"no build tree ({' '.join(binaries) or 'no binaries given'}): runtime library list "
               "not compared with the binaries")
    with open(dockerignore, encoding="utf-8") as f:
        ignored = {l.strip().rstrip("/") for l in f if l.strip() and not l.startswith("#")}
    c.check({"build", ".git"} <= ignored, ".dockerignore keeps build/ and .git out of the context")
    return c


def main(argv):
    if len(argv) >= 3 and argv[1] == "manifests" and len(argv) == 4:
        c = check_manifests(argv[2], argv[3])
    elif len(argv) == 3 and argv[1] == "compose":
        c = check_compose(argv[2])
    elif len(argv) >= 4 and argv[1] == "dockerfile":
        c = check_dockerfile(argv[2], argv[3], argv[4:])
    else:
        print(__doc__, file=sys.stderr)
        return 2
    status = "FAILED" if c.failures else "passed"
    print(f"{c.scope}: {c.count} checks, {len(c.failures)} failed: {status}")
    return 1 if c.failures else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
