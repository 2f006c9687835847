//! What `deploy/` runs agrees with what the binaries accept: every
//! container's command (and the compose healthcheck) parses with the real
//! command lines, and the ports, probes, names and mounted paths those
//! commands use line up with the rest of each manifest. The Kubernetes
//! schemas themselves are checked by `kubernetes-validate` in `.ci/run`.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use clap::Parser;
use serde_yaml_ng::Value;

fn deploy() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().join("deploy")
}

fn yaml_docs(path: &Path) -> Vec<Value> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_yaml_ng::Deserializer::from_str(&text)
        .map(|d| serde::Deserialize::deserialize(d).unwrap_or_else(|e| panic!("{}: {e}", path.display())))
        .filter(|v: &Value| !v.is_null())
        .collect()
}

fn strings(v: &Value) -> Vec<String> {
    v.as_sequence()
        .unwrap_or_else(|| panic!("expected a list of strings, got {v:?}"))
        .iter()
        .map(|s| match s {
            Value::String(s) => s.clone(),
            other => panic!("expected a string, got {other:?}"),
        })
        .collect()
}

/// The value of `--flag=value` or `--flag value` in `args`.
fn flag(args: &[String], name: &str) -> Option<String> {
    let eq = format!("{name}=");
    args.iter().enumerate().find_map(|(i, a)| {
        a.strip_prefix(&eq).map(str::to_string).or_else(|| (a == name).then(|| args.get(i + 1).cloned()).flatten())
    })
}

fn port_of(addr: &str) -> u16 {
    addr.rsplit(':').next().and_then(|p| p.trim_end_matches('/').parse().ok()).unwrap_or_else(|| panic!("no port in {addr}"))
}

/// Parses `command` with the binary it names; panics with clap's message.
fn parses(command: &[String], where_: &str) {
    let result = match command.first().map(String::as_str) {
        Some("cpl-learner") => cpl_learner::cli::Cli::try_parse_from(command).map(|_| ()),
        Some("cpl-actor") => cpl_actor::cli::Cli::try_parse_from(command).map(|_| ()),
        other => panic!("{where_}: runs {other:?}, which is neither binary"),
    };
    if let Err(e) = result {
        panic!("{where_}: `{}` does not parse:\n{e}", command.join(" "));
    }
}

/// The config every deployment mounts is a valid training config.
#[test]
fn the_deployed_config_is_valid() {
    let path = deploy().join("k8s/cluster.toml");
    let cfg = cpl_learner::config::TrainConfig::load(&path).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
    cfg.validate().unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
}

#[test]
fn compose_commands_parse_and_agree_on_ports_names_and_mounts() {
    let file = deploy().join("docker-compose.yml");
    let doc = yaml_docs(&file).remove(0);
    let services = doc["services"].as_mapping().expect("services");
    let learner = &doc["services"]["learner"];
    let cmd = strings(&learner["command"]);
    parses(&cmd, "compose learner");
    assert_eq!(cmd[1], "serve");
    let grpc_port = port_of(&flag(&cmd, "--grpc").expect("the learner serves gRPC"));
    let shm_name = flag(&cmd, "--shm").expect("the learner serves shm");
    let published: Vec<String> = strings(&learner["ports"]);
    assert!(
        published.iter().any(|p| p.ends_with(&format!(":{grpc_port}"))),
        "the learner publishes its gRPC port {grpc_port}: {published:?}"
    );
    let health = strings(&learner["healthcheck"]["test"]);
    assert_eq!(health[0], "CMD", "exec form: the image has no shell");
    parses(&health[1..], "compose learner healthcheck");
    assert_eq!(port_of(&flag(&health, "--addr").expect("--addr")), grpc_port, "the healthcheck asks the served port");

    let mut kinds = BTreeSet::new();
    for (name, svc) in services {
        let name = name.as_str().unwrap();
        let cmd = strings(&svc["command"]);
        parses(&cmd, &format!("compose {name}"));
        let mounts: Vec<String> = svc["volumes"].as_sequence().map(|_| strings(&svc["volumes"])).unwrap_or_default();
        // `source:target[:mode]`, where the source may be `${VAR:-default}`.
        let target = |m: &str| {
            let rest = if m.starts_with("${") { &m[m.find('}').map_or(0, |i| i + 1)..] } else { m };
            // "run:/var/lib/cpl" and ":/run/secrets/cpl-token:ro" alike.
            rest.split(':').nth(1).map(str::to_string)
        };
        let mounted = |path: &str| mounts.iter().any(|m| target(m).as_deref() == Some(path));
        for (flag_name, what) in [("--token-file", "token"), ("--config", "config")] {
            if let Some(path) = flag(&cmd, flag_name) {
                assert!(mounted(&path), "compose {name}: its {what} {path} is not mounted: {mounts:?}");
            }
        }
        if cmd[0] == "cpl-actor" {
            if let Some(shm) = flag(&cmd, "--shm") {
                kinds.insert("shm");
                assert_eq!(shm, shm_name, "compose {name} joins the learner's shm run");
                assert!(mounted("/dev/shm") && mounted("/tmp/iceoryx2"), "compose {name} shares the learner's shm");
            }
            if let Some(url) = flag(&cmd, "--learner") {
                kinds.insert("grpc");
                assert!(url.contains("//learner:"), "compose {name} reaches the learner service by name: {url}");
                assert_eq!(port_of(&url), grpc_port, "compose {name} dials the served port");
                assert!(flag(&cmd, "--token-file").is_some(), "compose {name} presents the token");
            }
        }
    }
    assert_eq!(kinds, BTreeSet::from(["grpc", "shm"]), "both kinds of actor run");
}

#[test]
fn kubernetes_commands_parse_and_agree_on_ports_probes_names_and_mounts() {
    let dir = deploy().join("k8s");
    let kustomization = yaml_docs(&dir.join("kustomization.yaml")).remove(0);
    for generated in ["configMapGenerator", "secretGenerator"] {
        for g in kustomization[generated].as_sequence().expect(generated) {
            for f in strings(&g["files"]) {
                let file = f.split('=').next_back().unwrap();
                // The token is each user's own (see deploy/README.md).
                if file != "token" {
                    assert!(dir.join(file).exists(), "{generated} reads {file}, which is missing");
                }
            }
        }
    }
    let docs: Vec<Value> =
        strings(&kustomization["resources"]).iter().flat_map(|r| yaml_docs(&dir.join(r))).collect();
    let of_kind = |k: &'static str| docs.iter().filter(move |d| d["kind"] == Value::String(k.into()));
    let service = of_kind("Service").find(|s| s["spec"]["clusterIP"] != Value::String("None".into())).expect("a Service");
    let service_name = service["metadata"]["name"].as_str().unwrap().to_string();
    let service_port = service["spec"]["ports"][0]["port"].as_u64().unwrap() as u16;
    let target = service["spec"]["ports"][0]["targetPort"].clone();

    let (mut learner_port, mut shm_name, mut actor_urls, mut actor_shm) = (None, None, Vec::new(), Vec::new());
    for workload in of_kind("StatefulSet").chain(of_kind("Deployment")) {
        let wname = workload["metadata"]["name"].as_str().unwrap();
        let pod = &workload["spec"]["template"]["spec"];
        let volumes: BTreeSet<String> =
            pod["volumes"].as_sequence().unwrap().iter().map(|v| v["name"].as_str().unwrap().to_string()).collect();
        let claims: BTreeSet<String> = workload["spec"]["volumeClaimTemplates"]
            .as_sequence()
            .map(|c| c.iter().map(|v| v["metadata"]["name"].as_str().unwrap().to_string()).collect())
            .unwrap_or_default();
        for c in pod["containers"].as_sequence().unwrap() {
            let where_ = format!("{wname}/{}", c["name"].as_str().unwrap());
            let cmd = strings(&c["command"]);
            parses(&cmd, &where_);
            assert!(c["resources"]["requests"].is_mapping(), "{where_} has resource requests");
            let mounts: Vec<(String, String)> = c["volumeMounts"]
                .as_sequence()
                .map(|m| {
                    m.iter()
                        .map(|m| (m["name"].as_str().unwrap().to_string(), m["mountPath"].as_str().unwrap().to_string()))
                        .collect()
                })
                .unwrap_or_default();
            for (name, _) in &mounts {
                assert!(volumes.contains(name) || claims.contains(name), "{where_} mounts {name}, which is not defined");
            }
            let under_mount = |path: &str| mounts.iter().any(|(_, m)| Path::new(path).starts_with(m));
            for f in ["--token-file", "--config", "--out"] {
                if let Some(path) = flag(&cmd, f) {
                    assert!(under_mount(&path), "{where_}: {f} {path} is on no mounted volume");
                }
            }
            if cmd[0] == "cpl-learner" {
                let port = port_of(&flag(&cmd, "--grpc").expect("the learner serves gRPC"));
                let ports = c["ports"].as_sequence().expect("the learner's ports");
                let declared = ports.iter().find(|p| p["containerPort"].as_u64() == Some(port.into()));
                let declared = declared.unwrap_or_else(|| panic!("{where_} serves {port} but does not declare it"));
                assert!(
                    target == declared["name"] || target.as_u64() == Some(port.into()),
                    "the Service targets {target:?}, not the learner's port {port}"
                );
                for probe in ["startupProbe", "readinessProbe", "livenessProbe"] {
                    assert_eq!(c[probe]["grpc"]["port"].as_u64(), Some(port.into()), "{where_}: {probe} asks gRPC health on {port}");
                }
                assert!(under_mount("/dev/shm") && under_mount("/tmp/iceoryx2"), "{where_} mounts the shared memory");
                learner_port = Some(port);
                shm_name = flag(&cmd, "--shm");
            } else {
                if let Some(url) = flag(&cmd, "--learner") {
                    actor_urls.push((where_.clone(), url));
                }
                if let Some(shm) = flag(&cmd, "--shm") {
                    assert_eq!(wname, "cpl-learner", "{where_}: shm actors live in the learner's pod");
                    assert!(under_mount("/dev/shm") && under_mount("/tmp/iceoryx2"), "{where_} shares the shared memory");
                    actor_shm.push((where_.clone(), shm));
                }
            }
        }
    }
    let learner_port = learner_port.expect("a learner container");
    assert_eq!(service_port, learner_port, "the Service's port is the learner's");
    assert!(!actor_urls.is_empty() && !actor_shm.is_empty(), "both kinds of actor run");
    for (w, url) in actor_urls {
        assert!(url.contains(&format!("//{service_name}:")), "{w} dials the Service {service_name}: {url}");
        assert_eq!(port_of(&url), service_port, "{w} dials the Service's port");
    }
    for (w, shm) in actor_shm {
        assert_eq!(Some(shm), shm_name.clone(), "{w} joins the learner's shm run");
    }
}
