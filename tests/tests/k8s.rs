//! The Kubernetes deployment (`deploy/k8s`, a kustomize base), rendered with `kubectl
//! kustomize` and checked object by object: what a cluster would refuse or silently get
//! wrong — Service selectors that match no pod, target ports no container exposes, mounted
//! Secrets, ConfigMaps and claims that do not exist, flags the binaries do not have, file
//! flags outside every mount, listen ports no container declares, a NetworkPolicy that lets
//! the wrong pods in. No cluster is reachable from here: rendered and checked, not run.
//! Needs `kubectl` (`.ci/run` installs it) and the built binaries (for their `--help`).

use std::collections::{BTreeMap, HashSet};
use std::path::PathBuf;
use std::process::Command;

use fairgne_tests::{ACTOR_BIN, COORDINATOR_BIN, LEARNER_BIN, bin_path};
use serde::Deserialize;
use serde_json::Value;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn render() -> Vec<Value> {
    let out = Command::new("kubectl")
        .arg("kustomize")
        .arg(repo().join("deploy/k8s"))
        .output()
        .expect("kubectl is needed to render deploy/k8s (.ci/run installs it)");
    assert!(
        out.status.success(),
        "kubectl kustomize failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    serde_yaml::Deserializer::from_str(&text)
        .map(|doc| Value::deserialize(doc).unwrap())
        .filter(|v| !v.is_null())
        .collect()
}

fn name(o: &Value) -> &str {
    o["metadata"]["name"].as_str().unwrap_or_default()
}

fn strs(v: &Value) -> Vec<String> {
    v.as_array()
        .map(|a| {
            a.iter()
                .filter_map(|x| x.as_str().map(String::from))
                .collect()
        })
        .unwrap_or_default()
}

/// A container's command line as words (a `bash -c` script split on whitespace, its
/// `exec` dropped, quotes removed).
fn words(c: &Value) -> Vec<String> {
    let mut w = strs(&c["command"]);
    w.extend(strs(&c["args"]));
    if w.first().is_some_and(|x| x == "bash") {
        let script = w.last().cloned().unwrap_or_default();
        return script
            .split_whitespace()
            .filter(|x| *x != "exec")
            .map(String::from)
            .collect();
    }
    w
}

/// The binary whose flags a command line uses (the coordinator's wrapper passes its flags on).
fn binary(words: &[String]) -> &'static str {
    match words.first().map(String::as_str) {
        Some("fairgne-learner") => LEARNER_BIN,
        Some("fairgne-actor") => ACTOR_BIN,
        Some("fairgne-coordinator-from-config") => COORDINATOR_BIN,
        other => panic!("unexpected command {other:?}"),
    }
}

fn help(bin: &str) -> String {
    let out = Command::new(bin_path(bin).unwrap())
        .arg("--help")
        .output()
        .unwrap();
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn flag_value<'a>(words: &'a [String], flag: &str) -> Option<&'a str> {
    words
        .iter()
        .find_map(|w| w.strip_prefix(&format!("{flag}=")))
}

fn labels_match(selector: &Value, labels: &Value) -> bool {
    selector
        .as_object()
        .is_some_and(|s| s.iter().all(|(k, v)| labels.get(k) == Some(v)))
}

#[test]
fn the_rendered_deployment_is_consistent_with_itself_and_the_binaries() {
    let objects = render();
    let by_kind =
        |kind: &str| -> Vec<&Value> { objects.iter().filter(|o| o["kind"] == kind).collect() };
    let names = |kind: &str| -> HashSet<String> {
        by_kind(kind).iter().map(|o| name(o).to_string()).collect()
    };
    // Every object names its type and itself; every container its name and image.
    for o in &objects {
        assert!(
            o["apiVersion"].is_string() && o["kind"].is_string() && !name(o).is_empty(),
            "an object without apiVersion, kind or name: {o}"
        );
    }
    let (secrets, configmaps, claims) = (
        names("Secret"),
        names("ConfigMap"),
        names("PersistentVolumeClaim"),
    );
    assert!(
        objects
            .iter()
            .all(|o| o["metadata"]["namespace"] == "fairgne" || o["kind"] == "Namespace")
    );
    let workloads: Vec<&Value> = by_kind("Deployment")
        .into_iter()
        .chain(by_kind("StatefulSet"))
        .collect();
    assert_eq!(workloads.len(), 3, "coordinator, learner, remote actors");
    let helps: BTreeMap<&str, String> = [LEARNER_BIN, ACTOR_BIN, COORDINATOR_BIN]
        .into_iter()
        .map(|b| (b, help(b)))
        .collect();

    for w in &workloads {
        let wname = name(w);
        let tpl = &w["spec"]["template"];
        let labels = &tpl["metadata"]["labels"];
        assert!(
            labels_match(&w["spec"]["selector"]["matchLabels"], labels),
            "{wname}: its selector does not match its pods"
        );
        let spec = &tpl["spec"];
        let templates: HashSet<String> = w["spec"]["volumeClaimTemplates"]
            .as_array()
            .map(|a| a.iter().map(|t| name(t).to_string()).collect())
            .unwrap_or_default();
        let mut volumes = templates.clone();
        for v in spec["volumes"].as_array().unwrap() {
            let vname = v["name"].as_str().unwrap();
            volumes.insert(vname.to_string());
            if let Some(s) = v["secret"]["secretName"].as_str() {
                assert!(
                    secrets.contains(s),
                    "{wname}: volume {vname} mounts missing Secret {s}"
                );
            }
            if let Some(c) = v["configMap"]["name"].as_str() {
                assert!(
                    configmaps.contains(c),
                    "{wname}: volume {vname} mounts missing ConfigMap {c}"
                );
            }
            if let Some(c) = v["persistentVolumeClaim"]["claimName"].as_str() {
                assert!(
                    claims.contains(c),
                    "{wname}: volume {vname} needs missing claim {c}"
                );
            }
        }
        for c in spec["containers"].as_array().unwrap() {
            let cname = format!("{wname}/{}", c["name"].as_str().unwrap());
            assert!(c["image"].is_string(), "{cname}: no image");
            let req = &c["resources"]["requests"];
            assert!(
                req["cpu"].is_string() && req["memory"].is_string(),
                "{cname}: no resource requests"
            );
            let mounts: Vec<String> = c["volumeMounts"]
                .as_array()
                .unwrap()
                .iter()
                .map(|m| {
                    let v = m["name"].as_str().unwrap();
                    assert!(volumes.contains(v), "{cname}: mounts undefined volume {v}");
                    m["mountPath"].as_str().unwrap().to_string()
                })
                .collect();
            let words = words(c);
            let bin = binary(&words);
            let ports: HashSet<u64> = c["ports"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|p| p["containerPort"].as_u64())
                        .collect()
                })
                .unwrap_or_default();
            for word in &words[1..] {
                let Some(flag) = word.strip_prefix("--") else {
                    // A path argument (the wrapper's config file) must be mounted too.
                    if word.starts_with('/') {
                        assert!(
                            mounts.iter().any(|m| word.starts_with(m.as_str())),
                            "{cname}: {word} is in no mount"
                        );
                    }
                    continue;
                };
                let (flag, value) = flag.split_once('=').unwrap_or((flag, ""));
                assert!(
                    helps[bin].contains(&format!("--{flag}")),
                    "{cname}: {bin} has no flag --{flag}"
                );
                let value = value.trim_matches('"');
                if value.starts_with("/etc/") {
                    assert!(
                        mounts.iter().any(|m| value.starts_with(m.as_str())),
                        "{cname}: --{flag}={value} is in no mount"
                    );
                }
                if let Some(port) = value.strip_prefix("0.0.0.0:") {
                    let port: u64 = port.parse().unwrap();
                    assert!(
                        ports.contains(&port),
                        "{cname}: --{flag} listens on {port}, no containerPort says so"
                    );
                }
            }
        }
    }

    // Services select exactly one workload's pods and target ports they declare.
    for s in by_kind("Service") {
        let sname = name(s);
        let pods: Vec<&&Value> = workloads
            .iter()
            .filter(|w| {
                labels_match(
                    &s["spec"]["selector"],
                    &w["spec"]["template"]["metadata"]["labels"],
                )
            })
            .collect();
        assert_eq!(
            pods.len(),
            1,
            "Service {sname} selects {} workloads",
            pods.len()
        );
        let named: HashSet<String> = pods[0]["spec"]["template"]["spec"]["containers"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|c| c["ports"].as_array().cloned().unwrap_or_default())
            .filter_map(|p| p["name"].as_str().map(String::from))
            .collect();
        for p in s["spec"]["ports"].as_array().unwrap() {
            let t = p["targetPort"].as_str().unwrap();
            assert!(
                named.contains(t),
                "Service {sname}: target port {t} is no container's"
            );
        }
    }

    // The learner's pod: local actors share its memory-backed /dev/shm and /tmp/iceoryx2.
    let learner = workloads
        .iter()
        .find(|w| name(w) == "fairgne-learner")
        .unwrap();
    let spec = &learner["spec"]["template"]["spec"];
    let memory: HashSet<&str> = spec["volumes"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|v| v["emptyDir"]["medium"] == "Memory")
        .map(|v| v["name"].as_str().unwrap())
        .collect();
    let containers = spec["containers"].as_array().unwrap();
    assert!(
        containers.len() >= 2,
        "the learner's pod holds local actors"
    );
    for c in containers {
        for path in ["/dev/shm", "/tmp/iceoryx2"] {
            assert!(
                c["volumeMounts"].as_array().unwrap().iter().any(|m| m["mountPath"] == path
                    && memory.contains(m["name"].as_str().unwrap())),
                "{}: no memory-backed {path}",
                c["name"]
            );
        }
    }

    // Remote actors reach the learner's Service over TLS, and the coordinator's by name.
    let remote = workloads
        .iter()
        .find(|w| name(w) == "fairgne-remote-actor")
        .unwrap();
    let rw = words(&remote["spec"]["template"]["spec"]["containers"][0]);
    assert_eq!(flag_value(&rw, "--transport"), Some("grpc"));
    assert_eq!(
        flag_value(&rw, "--learner"),
        Some("https://fairgne-learner:9300")
    );
    for f in ["--tls-ca", "--tls-cert", "--tls-key", "--auth-token-file"] {
        assert!(flag_value(&rw, f).is_some(), "remote actors lack {f}");
    }
    let service_port = |svc: &str, port: u64| {
        by_kind("Service").iter().any(|s| {
            name(s) == svc
                && s["spec"]["ports"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|p| p["port"] == port)
        })
    };
    assert!(service_port("fairgne-learner", 9300));
    assert_eq!(
        flag_value(&rw, "--coordinator"),
        Some("http://fairgne-dual-coordinator:50051")
    );
    assert!(service_port("fairgne-dual-coordinator", 50051));

    // Only the learner and the actors may reach the coordinator.
    let policy = by_kind("NetworkPolicy")
        .into_iter()
        .find(|p| name(p) == "fairgne-coordinator-ingress")
        .unwrap();
    let coord = workloads
        .iter()
        .find(|w| name(w) == "fairgne-dual-coordinator")
        .unwrap();
    assert!(labels_match(
        &policy["spec"]["podSelector"]["matchLabels"],
        &coord["spec"]["template"]["metadata"]["labels"]
    ));
    let from: Vec<&Value> = policy["spec"]["ingress"][0]["from"]
        .as_array()
        .unwrap()
        .iter()
        .collect();
    let admitted = |w: &Value| {
        from.iter().any(|f| {
            labels_match(
                &f["podSelector"]["matchLabels"],
                &w["spec"]["template"]["metadata"]["labels"],
            )
        })
    };
    assert!(admitted(learner) && admitted(remote) && !admitted(coord));
    assert_eq!(policy["spec"]["ingress"][0]["ports"][0]["port"], 50051);

    // The config every pod reads is the built-in default, byte for byte.
    let cm = by_kind("ConfigMap")[0];
    let builtin =
        std::fs::read_to_string(repo().join("deploy/configs/fair-gne-tau-0.85.toml")).unwrap();
    assert_eq!(cm["data"]["config.toml"].as_str().unwrap(), builtin);
}
