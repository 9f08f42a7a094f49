//! The Kubernetes manifests (`deploy/k8s/`), offline: every overlay renders with
//! `deploy/k8s/render.sh`, holds the whole service (the learner StatefulSet with its
//! volume claim, Service, run config, actors, NetworkPolicy, disruption budgets) wired
//! together by name and label, puts the GPU where it belongs, and passes strict schema
//! validation (`deploy/k8s/validate.sh`: kubernetes-validate, pinned, from `.venv`);
//! manifests with schema errors are rejected by that same command. Needs kubectl and
//! the venv (deploy/bootstrap.sh), no cluster.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::{AtomicUsize, Ordering};

use serde_json::Value;

const OVERLAYS: [&str; 2] = ["cpu", "gpu"];
const GPU: &str = "nvidia.com/gpu";

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A file in the temp dir, removed when dropped.
struct TempFile(PathBuf);

impl TempFile {
    fn new(name: &str, text: &str) -> Self {
        let path = std::env::temp_dir().join(format!("delayrl-k8s-{}-{name}", std::process::id()));
        std::fs::write(&path, text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        Self(path)
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// Runs a script of deploy/k8s/ with `args`, from the repository root.
fn script(name: &str, args: &[&str]) -> Output {
    let root = repo();
    Command::new("bash")
        .arg(root.join("deploy/k8s").join(name))
        .args(args)
        .current_dir(&root)
        .output()
        .unwrap_or_else(|e| panic!("bash deploy/k8s/{name}: {e}"))
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// The overlay's manifests as one YAML stream.
fn render(overlay: &str) -> String {
    let out = script("render.sh", &[overlay]);
    assert!(
        out.status.success(),
        "render.sh {overlay} failed: {}",
        text(&out.stderr)
    );
    text(&out.stdout)
}

/// A YAML stream's documents, parsed by PyYAML (kubernetes-validate's own parser)
/// from the venv and handed over as JSON.
fn documents(stream: &str) -> Vec<Value> {
    // Tests run at once: each stream gets a file of its own.
    static STREAMS: AtomicUsize = AtomicUsize::new(0);
    let n = STREAMS.fetch_add(1, Ordering::Relaxed);
    let file = TempFile::new(&format!("stream-{n}.yaml"), stream);
    let python = repo().join(".venv/bin/python");
    let out = Command::new(&python)
        .arg("-c")
        .arg(
            "import json, sys, yaml\n\
             docs = [d for d in yaml.safe_load_all(open(sys.argv[1])) if d]\n\
             json.dump(docs, sys.stdout)",
        )
        .arg(&file.0)
        .output()
        .unwrap_or_else(|e| panic!("{} (run deploy/bootstrap.sh): {e}", python.display()));
    assert!(out.status.success(), "PyYAML: {}", text(&out.stderr));
    match serde_json::from_slice(&out.stdout).expect("PyYAML's JSON") {
        Value::Array(docs) => docs,
        other => panic!("not a list of documents: {other}"),
    }
}

fn str_at<'a>(v: &'a Value, pointer: &str) -> &'a str {
    v.pointer(pointer)
        .and_then(Value::as_str)
        .unwrap_or_else(|| panic!("no string at {pointer} in {v}"))
}

/// The one document of `kind` named `name`.
fn one<'a>(docs: &'a [Value], kind: &str, name: &str) -> &'a Value {
    let found: Vec<&Value> = docs
        .iter()
        .filter(|d| d["kind"] == kind && d["metadata"]["name"] == name)
        .collect();
    assert_eq!(found.len(), 1, "{kind}/{name}: {} documents", found.len());
    found[0]
}

/// The container `name` of a workload's pod template.
fn container<'a>(workload: &'a Value, name: &str) -> &'a Value {
    workload["spec"]["template"]["spec"]["containers"]
        .as_array()
        .expect("containers")
        .iter()
        .find(|c| c["name"] == name)
        .unwrap_or_else(|| panic!("no container {name}"))
}

fn args(container: &Value) -> Vec<&str> {
    container["args"]
        .as_array()
        .expect("args")
        .iter()
        .map(|a| a.as_str().expect("args are strings"))
        .collect()
}

/// Whether every label a selector asks for is on `labels`.
fn selects(selector: &Value, labels: &Value) -> bool {
    let wanted = selector.as_object().expect("matchLabels");
    !wanted.is_empty() && wanted.iter().all(|(k, v)| labels.get(k) == Some(v))
}

/// The GPU limit of a container, as a number (YAML may write it as 1 or "1").
fn gpu_limit(container: &Value) -> Option<u64> {
    let limit = container.pointer("/resources/limits")?.get(GPU)?;
    limit
        .as_u64()
        .or_else(|| limit.as_str().and_then(|s| s.parse().ok()))
}

#[test]
fn every_overlay_renders_the_whole_service_wired_together() {
    for overlay in OVERLAYS {
        let stream = render(overlay);
        let docs = documents(&stream);
        let kinds: Vec<&str> = docs.iter().map(|d| str_at(d, "/kind")).collect();
        for kind in [
            "StatefulSet",
            "Deployment",
            "Service",
            "ConfigMap",
            "NetworkPolicy",
            "PodDisruptionBudget",
        ] {
            assert!(kinds.contains(&kind), "{overlay}: no {kind} in {kinds:?}");
        }
        // Key material is the user's: nothing renders a Secret.
        assert!(!kinds.contains(&"Secret"), "{overlay}: renders a Secret");
        for d in &docs {
            assert_eq!(
                str_at(d, "/metadata/namespace"),
                "delayrl",
                "{overlay}: {}",
                d["metadata"]["name"]
            );
        }

        // The learner: one replica, its run directory on a claim from the template.
        let learner = one(&docs, "StatefulSet", "delayrl-learner");
        assert_eq!(learner["spec"]["replicas"], 1, "{overlay}");
        let claims = learner["spec"]["volumeClaimTemplates"]
            .as_array()
            .expect("volumeClaimTemplates");
        assert_eq!(claims.len(), 1, "{overlay}: volume claim templates");
        assert_eq!(claims[0]["kind"], "PersistentVolumeClaim", "{overlay}");
        let claim = str_at(&claims[0], "/metadata/name");
        let pod = &learner["spec"]["template"];
        let c = container(learner, "learner");
        let mounts = c["volumeMounts"].as_array().expect("volumeMounts");
        let state = mounts
            .iter()
            .find(|m| m["name"] == claim)
            .unwrap_or_else(|| panic!("{overlay}: the claim {claim} is not mounted"));
        let a = args(c);
        let run_dir = a
            .iter()
            .position(|x| *x == "--run-dir")
            .map(|i| a[i + 1])
            .expect("--run-dir");
        assert!(
            run_dir.starts_with(str_at(state, "/mountPath")),
            "{overlay}: run dir {run_dir} is not on the claim"
        );
        for flag in [
            "serve",
            "--auto-resume",
            "--keep-serving",
            "--no-shm",
            "--health-listen",
            "--token-file",
            "--tls-cert",
            "--tls-key",
        ] {
            assert!(
                a.contains(&flag),
                "{overlay}: learner args lack {flag}: {a:?}"
            );
        }
        for probe in ["startupProbe", "readinessProbe", "livenessProbe"] {
            assert_eq!(
                c[probe]["grpc"]["port"], 50052,
                "{overlay}: {probe} is not the gRPC health port"
            );
        }
        for res in ["cpu", "memory"] {
            assert!(
                c["resources"]["requests"].get(res).is_some(),
                "{overlay}: learner requests no {res}"
            );
        }
        let security = &pod["spec"]["securityContext"];
        assert_eq!(security["fsGroup"], 10001, "{overlay}");
        assert_eq!(security["runAsNonRoot"], true, "{overlay}");

        // The run config: the (hash-suffixed) ConfigMap the learner mounts exists.
        let volumes = pod["spec"]["volumes"].as_array().expect("volumes");
        let config = volumes
            .iter()
            .find_map(|v| v.pointer("/configMap/name").and_then(Value::as_str))
            .expect("a ConfigMap volume");
        let map = one(&docs, "ConfigMap", config);
        let toml = str_at(map, "/data/run.toml");
        assert!(toml.contains("[env]"), "{overlay}: run.toml: {toml}");
        for secret in ["delayrl-token", "delayrl-tls"] {
            assert!(
                volumes.iter().any(
                    |v| v.pointer("/secret/secretName").and_then(Value::as_str) == Some(secret)
                ),
                "{overlay}: the learner does not mount {secret}"
            );
        }

        // The Service governs the StatefulSet and selects its pod.
        let service = one(&docs, "Service", str_at(learner, "/spec/serviceName"));
        let learner_labels = &pod["metadata"]["labels"];
        assert!(
            selects(&service["spec"]["selector"], learner_labels),
            "{overlay}: the Service does not select the learner"
        );
        let ports: Vec<&Value> = service["spec"]["ports"]
            .as_array()
            .expect("ports")
            .iter()
            .map(|p| &p["port"])
            .collect();
        assert!(ports.contains(&&Value::from(50051)), "{overlay}: {ports:?}");
        assert!(ports.contains(&&Value::from(9100)), "{overlay}: {ports:?}");

        // The actors dial that Service over TLS.
        let actors = one(&docs, "Deployment", "delayrl-actor");
        assert!(actors["spec"]["replicas"].as_u64().is_some(), "{overlay}");
        let actor_labels = &actors["spec"]["template"]["metadata"]["labels"];
        let actor = container(actors, "actor");
        let want = format!("grpcs://{}:50051", str_at(service, "/metadata/name"));
        assert!(
            args(actor).contains(&want.as_str()),
            "{overlay}: actors do not dial {want}: {:?}",
            args(actor)
        );

        // Only actors (and clients) reach gRPC.
        let policy = one(&docs, "NetworkPolicy", "delayrl-learner");
        assert!(
            selects(
                &policy["spec"]["podSelector"]["matchLabels"],
                learner_labels
            ),
            "{overlay}: the NetworkPolicy does not select the learner"
        );
        let grpc_rules: Vec<&Value> = policy["spec"]["ingress"]
            .as_array()
            .expect("ingress")
            .iter()
            .filter(|r| {
                r["ports"]
                    .as_array()
                    .is_some_and(|ps| ps.iter().any(|p| p["port"] == 50051))
            })
            .collect();
        assert_eq!(grpc_rules.len(), 1, "{overlay}: gRPC ingress rules");
        let from = grpc_rules[0]["from"].as_array().expect("gRPC from");
        assert!(
            from.iter()
                .any(|f| selects(&f["podSelector"]["matchLabels"], actor_labels)),
            "{overlay}: actors may not reach gRPC"
        );
        assert!(
            from.iter().all(|f| f.get("podSelector").is_some()),
            "{overlay}: gRPC is open beyond labelled pods: {from:?}"
        );

        // The learner's disruption budget.
        assert!(
            docs.iter().any(|d| d["kind"] == "PodDisruptionBudget"
                && selects(&d["spec"]["selector"]["matchLabels"], learner_labels)),
            "{overlay}: no PodDisruptionBudget for the learner"
        );

        // The GPU: the learner's, in the gpu overlay only; actors never.
        let image = str_at(c, "/image");
        assert!(
            !str_at(actor, "/image").ends_with("-cuda"),
            "{overlay}: actors run the CUDA image"
        );
        assert_eq!(gpu_limit(actor), None, "{overlay}: actors ask for a GPU");
        if overlay == "gpu" {
            assert_eq!(
                gpu_limit(c),
                Some(1),
                "gpu: learner limits {}",
                c["resources"]
            );
            assert!(image.ends_with("-cuda"), "gpu: learner image {image}");
            assert!(a.contains(&"--set=agent.device=cuda"), "gpu: {a:?}");
        } else {
            assert!(!stream.contains(GPU), "{overlay}: mentions {GPU}");
            assert!(
                !image.ends_with("-cuda"),
                "{overlay}: learner image {image}"
            );
            assert!(!a.iter().any(|x| x.contains("cuda")), "{overlay}: {a:?}");
        }
    }
}

#[test]
fn every_overlay_passes_strict_schema_validation() {
    for overlay in OVERLAYS {
        let n = documents(&render(overlay)).len();
        let out = script("validate.sh", &[overlay]);
        let (stdout, stderr) = (text(&out.stdout), text(&out.stderr));
        assert!(
            out.status.success(),
            "validate.sh {overlay} failed:\n{stdout}{stderr}"
        );
        let want = format!("overlay {overlay}: {n} resources valid");
        assert!(stdout.contains(&want), "{want:?} not in {stdout}");
    }
}

#[test]
fn an_unknown_overlay_is_refused_with_the_known_ones() {
    let out = script("render.sh", &["tpu"]);
    assert!(!out.status.success(), "render.sh tpu succeeded");
    let stderr = text(&out.stderr);
    assert!(
        stderr.contains("unknown overlay 'tpu'") && stderr.contains("cpu gpu"),
        "{stderr}"
    );
}

/// A valid Deployment with `replicas` and `kind` as given, and `extra` spec lines.
fn deployment(kind: &str, replicas: &str, extra: &str) -> String {
    format!(
        "apiVersion: apps/v1\n\
         kind: {kind}\n\
         metadata:\n  name: broken\n\
         spec:\n  replicas: {replicas}\n{extra}\
         \x20 selector:\n    matchLabels: {{app: broken}}\n\
         \x20 template:\n    metadata:\n      labels: {{app: broken}}\n\
         \x20   spec:\n      containers: [{{name: c, image: delayrl:0.1.0}}]\n"
    )
}

#[test]
fn manifests_with_schema_errors_are_rejected() {
    // The manifest the cases break passes: what fails below is the error put in.
    let good = TempFile::new("good.yaml", &deployment("Deployment", "3", ""));
    let out = script(
        "validate.sh",
        &["--file", good.0.to_str().expect("utf-8 path")],
    );
    assert!(
        out.status.success(),
        "the unbroken manifest fails: {}{}",
        text(&out.stdout),
        text(&out.stderr)
    );

    let cases = [
        // A wrong type.
        (
            "type.yaml",
            deployment("Deployment", "\"three\"", ""),
            "'three' is not of type 'integer'",
        ),
        // An unknown field (rejected only with --strict).
        (
            "field.yaml",
            deployment("Deployment", "3", "  replica: 3\n"),
            "'replica' was unexpected",
        ),
        // A misspelt kind: kubernetes-validate only warns, validate.sh fails it.
        (
            "kind.yaml",
            deployment("Deploymnet", "3", ""),
            "Couldn't find schema for kind Deploymnet",
        ),
    ];
    for (name, manifest, why) in cases {
        let file = TempFile::new(name, &manifest);
        let out = script(
            "validate.sh",
            &["--file", file.0.to_str().expect("utf-8 path")],
        );
        let said = format!("{}{}", text(&out.stdout), text(&out.stderr));
        assert!(
            !out.status.success(),
            "{name} was accepted:\n{manifest}\n{said}"
        );
        assert!(said.contains("REJECTED"), "{name}: {said}");
        assert!(said.contains(why), "{name}: {why:?} not in {said}");
    }
}
