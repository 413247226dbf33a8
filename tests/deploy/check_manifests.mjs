// Renders every kustomize overlay, validates each object against the Kubernetes schemas (npm
// kubernetes-models) and checks the properties docs/deploy.md promises. Usage: node check_manifests.mjs REPO
import { execFileSync } from "node:child_process";
import { readFileSync, readdirSync } from "node:fs";
import { createRequire } from "node:module";
import path from "node:path";
import { pathToFileURL } from "node:url";

const repo = process.argv[2];
const require = createRequire(path.join(process.env.HVR_NPM_DIR || ".", "node_modules", "x.js"));
const YAML = require("yaml");
// kubernetes-models is ESM-only: import its files from the install folder.
const km = path.join(process.env.HVR_NPM_DIR || ".", "node_modules", "kubernetes-models");
const load = async (file, name) => (await import(pathToFileURL(path.join(km, file + ".js")).href))[name];
const models = {
  "apps/v1/Deployment": await load("apps/v1/Deployment", "Deployment"),
  "v1/Service": await load("v1/Service", "Service"),
  "v1/PersistentVolumeClaim": await load("v1/PersistentVolumeClaim", "PersistentVolumeClaim"),
  "v1/ConfigMap": await load("v1/ConfigMap", "ConfigMap"),
  "autoscaling/v2/HorizontalPodAutoscaler": await load("autoscaling/v2/HorizontalPodAutoscaler", "HorizontalPodAutoscaler"),
  "policy/v1/PodDisruptionBudget": await load("policy/v1/PodDisruptionBudget", "PodDisruptionBudget"),
  "batch/v1/Job": await load("batch/v1/Job", "Job"),
};
let failures = 0;
const check = (ok, msg) => { console.log((ok ? "ok   " : "FAIL ") + msg); if (!ok) failures++; };

// Negative control: the validator must reject a malformed object.
try {
  new models["apps/v1/Deployment"]({ apiVersion: "apps/v1", kind: "Deployment", metadata: { name: "x" }, spec: { replicas: "two" } }).validate();
  check(false, "the schema validator rejects a malformed Deployment");
} catch (e) {
  check(true, "the schema validator rejects a malformed Deployment");
}

const overlays = readdirSync(path.join(repo, "deploy/k8s/overlays"));
for (const o of overlays) {
  const text = execFileSync("kubectl", ["kustomize", path.join(repo, "deploy/k8s/overlays", o)], { encoding: "utf8" });
  const objs = YAML.parseAllDocuments(text).map((d) => d.toJSON()).filter(Boolean);
  const by = (kind) => objs.filter((x) => x.kind === kind);
  for (const obj of objs) {
    const M = models[`${obj.apiVersion}/${obj.kind}`];
    if (!M) { check(false, `${o}: no schema for ${obj.apiVersion}/${obj.kind}`); continue; }
    try { new M(obj).validate(); check(true, `${o}: ${obj.kind} ${obj.metadata.name} is valid`); }
    catch (e) { check(false, `${o}: ${obj.kind} ${obj.metadata.name}: ${e.message}`); }
  }
  const dep = by("Deployment")[0], job = by("Job")[0], hpa = by("HorizontalPodAutoscaler")[0];
  const c = dep.spec.template.spec.containers[0], jc = job.spec.template.spec.containers[0];
  const tls = c.args.some((a) => a.startsWith("--tls-cert="));
  const healthPort = tls ? Number((c.args.find((a) => a.startsWith("--health-listen=")) || ":0").split(":").pop()) : 50051;
  check(c.livenessProbe?.grpc?.port === healthPort,
        `${o}: native gRPC liveness probe on port ${healthPort}${tls ? " (plaintext health-only port beside TLS)" : ""}`);
  // Readiness and metrics: the HTTP side port (plaintext, /readyz turns 503 when a drain starts).
  const http = c.args.find((a) => a.startsWith("--http="));
  const httpPort = http ? Number(http.split(":").pop()) : 0;
  const httpNamed = c.ports.find((p) => p.name === "http");
  check(http && httpNamed && httpNamed.containerPort === httpPort && c.readinessProbe?.httpGet?.path === "/readyz" &&
          c.readinessProbe?.httpGet?.port === "http",
        `${o}: readiness from /readyz on the HTTP side port ${httpPort}`);
  const ann = dep.spec.template.metadata.annotations || {};
  check(ann["prometheus.io/scrape"] === "true" && Number(ann["prometheus.io/port"]) === httpPort && ann["prometheus.io/path"] === "/metrics",
        `${o}: pods annotated for scraping /metrics on port ${httpPort}`);
  check(c.args.some((a) => a.startsWith("--listen=0.0.0.0:")), `${o}: the server listens on every interface explicitly`);
  if (tls) {
    const vol = dep.spec.template.spec.volumes.find((v) => v.secret?.secretName);
    check(vol && c.volumeMounts.some((m) => m.name === vol.name && m.readOnly && m.mountPath === "/etc/hvr/tls") &&
          c.args.includes("--tls-key=/etc/hvr/tls/tls.key"), `${o}: TLS certificate mounted read-only from Secret ${vol?.secret?.secretName}`);
    check(jc.env.some((e) => e.name === "HVR_TLS_CA") && jc.volumeMounts.some((m) => m.mountPath === "/etc/hvr/tls"), `${o}: batch pods verify the servers (HVR_TLS_CA)`);
  }
  check(c.resources?.limits?.cpu && c.resources?.limits?.memory && c.resources?.requests?.cpu, `${o}: server requests and limits`);
  const th = c.env.find((e) => e.name === "HVR_THREADS");
  check(th?.valueFrom?.resourceFieldRef?.resource === "limits.cpu" && c.args.includes("--threads-per-render=$(HVR_THREADS)"), `${o}: threads per render from the CPU limit`);
  const grace = Number((c.args.find((a) => a.startsWith("--grace=")) || "--grace=30").split("=")[1]);
  check(dep.spec.template.spec.terminationGracePeriodSeconds > grace, `${o}: termination grace ${dep.spec.template.spec.terminationGracePeriodSeconds} s > drain ${grace} s`);
  check(c.volumeMounts.some((m) => m.mountPath === "/avatars" && m.readOnly), `${o}: avatars mounted read-only`);
  for (const [n, spec] of [["server", dep.spec.template.spec], ["batch", job.spec.template.spec]])
    check(spec.securityContext?.runAsNonRoot === true && spec.securityContext?.runAsUser > 0, `${o}: ${n} pods run as non-root`);
  check(by("Service").some((s) => s.spec.clusterIP === "None") && by("Service").some((s) => s.spec.type === "ClusterIP"), `${o}: headless and ClusterIP Services`);
  check(hpa.spec.metrics.some((m) => m.resource?.name === "cpu"), `${o}: HPA on CPU`);
  check(by("PodDisruptionBudget").length === 1, `${o}: a PodDisruptionBudget`);
  check(job.spec.completionMode === "Indexed" && job.spec.backoffLimitPerIndex > 0, `${o}: Indexed Job with per-index retries`);
  const cnt = jc.env.find((e) => e.name === "JOB_COMPLETION_COUNT");
  check(cnt && Number(cnt.value) === job.spec.completions, `${o}: JOB_COMPLETION_COUNT (${cnt?.value}) = completions (${job.spec.completions})`);
  check(jc.command.join(" ").includes("hvr batch /job/job.json"), `${o}: the pods run hvr batch on the job`);
  check(jc.resources?.limits?.cpu && jc.volumeMounts.some((m) => m.mountPath === "/output"), `${o}: batch limits and the shared output volume`);
  check(c.image === jc.image && !c.image.endsWith(":latest"), `${o}: one pinned image tag (${c.image})`);
}
const df = readFileSync(path.join(repo, "deploy/Dockerfile"), "utf8");
check(/tools\/setup\.sh build/.test(df), "Dockerfile builds with the README's set-up script");
check(/^USER 10001/m.test(df) && /^EXPOSE 50051/m.test(df), "Dockerfile: non-root user, gRPC port exposed");
check(/HVR_ISA=x86-64-v3/.test(df) && !/march=native/.test(df), "Dockerfile: pinned ISA baseline");
check((df.match(/^FROM /gm) || []).length === 2, "Dockerfile: multi-stage");
console.log(`${failures} failure(s)`);
process.exit(failures ? 1 : 0);
