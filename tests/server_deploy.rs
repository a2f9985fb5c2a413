//! The container and Kubernetes files parse, every probe, healthcheck and scrape path they name
//! is a real route of `app()` on the port the image listens on, and the metric the HPA scales on
//! is exported by the service and selected by the prometheus-adapter rule.

mod support;

use std::path::Path;

use axum::body::Body;
use axum::http::{Request, StatusCode};
use pdcmatch::server::app;
use serde_norway::Value;
use support::*;
use tower::ServiceExt;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn yaml(rel: &str) -> Value {
    let text = std::fs::read_to_string(root().join(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"));
    serde_norway::from_str(&text).unwrap_or_else(|e| panic!("{rel}: {e}"))
}

fn s<'a>(v: &'a Value, path: &[&str]) -> &'a Value {
    path.iter().fold(v, |v, k| match k.parse::<usize>() {
        Ok(i) => &v[i],
        Err(_) => &v[*k],
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn manifests_point_at_real_routes_and_ports() {
    let state = ready_state(config(), default_method()).await;
    let routed = |path: String| {
        let state = state.clone();
        async move {
            let req = Request::get(&path).body(Body::empty()).unwrap();
            let res = app(state).oneshot(req).await.unwrap();
            assert!(
                res.status() == StatusCode::OK,
                "{path}: {} (expected a live route)",
                res.status()
            );
        }
    };

    // Dockerfile: the port it exposes and binds.
    let docker = std::fs::read_to_string(root().join("Dockerfile")).unwrap();
    assert!(docker.contains("FROM rust:1.95"));
    assert!(docker.contains("USER 10001"));
    assert!(docker.contains("EXPOSE 8080"));
    assert!(docker.contains("PDCMATCH_BIND=0.0.0.0:8080"));
    assert!(docker.contains("ENTRYPOINT [\"/usr/local/bin/pdcmatch\", \"serve\"]"));
    let hc = docker.lines().find(|l| l.contains("CMD curl")).unwrap();
    let hc_path = hc
        .split("127.0.0.1:8080")
        .nth(1)
        .unwrap()
        .split_whitespace()
        .next()
        .unwrap();
    routed(hc_path.to_string()).await;

    // Kubernetes Deployment: probes on the named port, which is the image's port.
    let dep = yaml("deploy/k8s/deployment.yaml");
    assert_eq!(dep["kind"], Value::from("Deployment"));
    let c = s(&dep, &["spec", "template", "spec", "containers", "0"]);
    let port = s(c, &["ports", "0"]);
    assert_eq!(port["containerPort"], Value::from(8080));
    let port_name = port["name"].as_str().unwrap();
    for probe in ["startupProbe", "readinessProbe", "livenessProbe"] {
        let g = s(c, &[probe, "httpGet"]);
        assert_eq!(g["port"].as_str(), Some(port_name), "{probe}");
        routed(g["path"].as_str().unwrap().to_string()).await;
    }
    assert!(c["resources"]["requests"]["cpu"].is_string());
    assert!(c["resources"]["limits"]["memory"].is_string());
    let labels = s(&dep, &["spec", "template", "metadata", "labels"]).clone();
    let grace = s(
        &dep,
        &["spec", "template", "spec", "terminationGracePeriodSeconds"],
    );
    assert!(
        grace.as_u64().unwrap() > 30,
        "grace must exceed the drain bound"
    );

    let svc = yaml("deploy/k8s/service.yaml");
    assert_eq!(
        s(&svc, &["spec", "ports", "0", "targetPort"]).as_str(),
        Some(port_name)
    );
    assert_eq!(s(&svc, &["spec", "selector"]), &labels);

    let hpa = yaml("deploy/k8s/hpa.yaml");
    assert_eq!(hpa["kind"], Value::from("HorizontalPodAutoscaler"));
    assert_eq!(
        s(&hpa, &["spec", "scaleTargetRef", "name"]),
        &dep["metadata"]["name"]
    );

    let pdb = yaml("deploy/k8s/pdb.yaml");
    assert_eq!(pdb["kind"], Value::from("PodDisruptionBudget"));
    assert_eq!(s(&pdb, &["spec", "selector", "matchLabels"]), &labels);

    // Compose: Redis, two replicas sharing it behind nginx, Prometheus scraping both.
    let mut compose = yaml("deploy/compose.yaml");
    compose.apply_merge().expect("compose merge keys");
    let services = &compose["services"];
    let replicas: Vec<&str> = ["pdcmatch-a", "pdcmatch-b"].to_vec();
    let redis_url = "redis://redis:6379/0";
    assert!(
        services["redis"]["image"]
            .as_str()
            .unwrap()
            .starts_with("redis:")
    );
    for name in &replicas {
        let svc = &services[*name];
        assert_eq!(svc["image"].as_str(), Some("pdcmatch:latest"), "{name}");
        let env = &svc["environment"];
        assert_eq!(
            env["PDCMATCH_REDIS_URL"].as_str(),
            Some(redis_url),
            "{name}"
        );
        assert_eq!(
            env["PDCMATCH_BIND"].as_str(),
            Some("0.0.0.0:8080"),
            "{name}"
        );
        let test = svc["healthcheck"]["test"].as_sequence().unwrap();
        let url = test.last().unwrap().as_str().unwrap();
        routed(url.split("8080").nth(1).unwrap().to_string()).await;
        // Each replica has its own cache volume, on the directory the image creates for it.
        let cache = env["PDCMATCH_CACHE_DIR"].as_str().unwrap();
        let vol = svc["volumes"][0].as_str().unwrap();
        assert_eq!(vol.split(':').nth(1), Some(cache), "{name}");
        assert!(docker.contains(&format!(
            "install -d -o pdcmatch -g pdcmatch -m 0750 {cache}"
        )));
        let grace: u64 = svc["stop_grace_period"]
            .as_str()
            .unwrap()
            .trim_end_matches('s')
            .parse()
            .unwrap();
        let drain: u64 = env["PDCMATCH_DRAIN_TIMEOUT_S"]
            .as_str()
            .unwrap()
            .parse()
            .unwrap();
        assert!(
            grace > drain,
            "{name}: stop_grace_period {grace} s <= drain {drain} s"
        );
    }
    let volumes: Vec<&str> = replicas
        .iter()
        .map(|n| {
            services[*n]["volumes"][0]
                .as_str()
                .unwrap()
                .split(':')
                .next()
                .unwrap()
        })
        .collect();
    assert_ne!(
        volumes[0], volumes[1],
        "replicas must not share a cache volume"
    );
    let proxy = &services["proxy"];
    assert_eq!(proxy["ports"][0].as_str(), Some("8080:8080"));
    assert!(
        proxy["volumes"][0]
            .as_str()
            .unwrap()
            .starts_with("./nginx.conf:"),
        "the proxy mounts deploy/nginx.conf"
    );
    let nginx = std::fs::read_to_string(root().join("deploy/nginx.conf")).unwrap();
    for name in &replicas {
        assert!(
            nginx.contains(&format!("server {name}:8080")),
            "nginx upstream lacks {name}"
        );
    }
    assert!(nginx.contains("listen 8080;"));
    let prom = yaml("deploy/prometheus.yml");
    let job = &prom["scrape_configs"][0];
    routed(job["metrics_path"].as_str().unwrap().to_string()).await;
    let targets: Vec<&str> = job["static_configs"][0]["targets"]
        .as_sequence()
        .unwrap()
        .iter()
        .filter_map(Value::as_str)
        .collect();
    assert_eq!(targets, ["pdcmatch-a:8080", "pdcmatch-b:8080"]);

    // Kubernetes: an in-cluster Redis (or a managed one) and the API keys as a Secret.
    let text = std::fs::read_to_string(root().join("deploy/k8s/redis.yaml")).unwrap();
    let docs: Vec<Value> = serde_norway::Deserializer::from_str(&text)
        .map(|d| serde::Deserialize::deserialize(d).unwrap())
        .collect();
    let kinds: Vec<&str> = docs.iter().filter_map(|d| d["kind"].as_str()).collect();
    assert_eq!(kinds, ["StatefulSet", "Service"]);
    let redis_svc = docs[1]["metadata"]["name"].as_str().unwrap();
    assert!(
        text.contains(&format!("redis://{redis_svc}:6379/0")),
        "the redis.yaml note names another host"
    );
    let env = c["env"].as_sequence().unwrap();
    let by_name = |n: &str| {
        env.iter()
            .find(|e| e["name"].as_str() == Some(n))
            .unwrap_or_else(|| panic!("{n}"))
    };
    assert_eq!(
        by_name("PDCMATCH_REDIS_URL")["valueFrom"]["secretKeyRef"]["name"].as_str(),
        Some("pdcmatch-redis")
    );
    let keys_file = by_name("PDCMATCH_API_KEYS_FILE")["value"].as_str().unwrap();
    let drain: u64 = by_name("PDCMATCH_DRAIN_TIMEOUT_S")["value"]
        .as_str()
        .unwrap()
        .parse()
        .unwrap();
    assert!(grace.as_u64().unwrap() > drain);
    let secret = yaml("deploy/k8s/api-keys-secret.yaml");
    assert_eq!(secret["kind"], Value::from("Secret"));
    let secret_name = secret["metadata"]["name"].as_str().unwrap();
    let pod = s(&dep, &["spec", "template", "spec"]);
    let vol = pod["volumes"]
        .as_sequence()
        .unwrap()
        .iter()
        .find(|v| v["secret"]["secretName"].as_str() == Some(secret_name))
        .expect("a volume of the API keys Secret");
    let mount = c["volumeMounts"]
        .as_sequence()
        .unwrap()
        .iter()
        .find(|m| m["name"] == vol["name"])
        .expect("the API keys volume is mounted");
    let (dir, file) = keys_file.rsplit_once('/').unwrap();
    assert_eq!(mount["mountPath"].as_str(), Some(dir));
    let example = secret["stringData"][file]
        .as_str()
        .expect("the Secret's key is the file name");
    pdcmatch::server::auth::KeyTable::parse(example).expect("the example keys file parses");
}

/// True when `text` names the metric `name` itself (not a longer name it is a prefix of).
fn names_metric(text: &str, name: &str) -> bool {
    let ident = |c: char| c.is_ascii_alphanumeric() || c == '_' || c == ':';
    text.match_indices(name).any(|(i, _)| {
        let before = text[..i].chars().next_back();
        let after = text[i + name.len()..].chars().next();
        !before.is_some_and(ident) && !after.is_some_and(ident)
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hpa_scales_on_a_gauge_the_service_exports_through_the_adapter_rule() {
    let hpa = yaml("deploy/k8s/hpa.yaml");
    let metrics = hpa["spec"]["metrics"].as_sequence().expect("spec.metrics");
    // CPU stays: it is the fallback when the adapter is missing.
    assert!(
        metrics
            .iter()
            .any(|m| m["type"].as_str() == Some("Resource")
                && m["resource"]["name"].as_str() == Some("cpu")),
        "the HPA no longer scales on CPU"
    );
    let pods = metrics
        .iter()
        .find(|m| m["type"].as_str() == Some("Pods"))
        .expect("a Pods metric in the HPA");
    let name = pods["pods"]["metric"]["name"]
        .as_str()
        .expect("metric name");
    let target = &pods["pods"]["target"];
    assert_eq!(target["type"].as_str(), Some("AverageValue"));
    let avg: f64 = match &target["averageValue"] {
        Value::String(s) => s.parse().expect("averageValue is a plain number"),
        v => v.as_f64().expect("averageValue"),
    };
    // Below the per-pod queue bound, or the HPA would only act once clients get 503s.
    let dep = yaml("deploy/k8s/deployment.yaml");
    let env = s(
        &dep,
        &["spec", "template", "spec", "containers", "0", "env"],
    );
    let queue: f64 = env
        .as_sequence()
        .into_iter()
        .flatten()
        .find(|e| e["name"].as_str() == Some("PDCMATCH_QUEUE_SIZE"))
        .and_then(|e| e["value"].as_str()?.parse().ok())
        .expect("PDCMATCH_QUEUE_SIZE in the Deployment");
    assert!(
        avg > 0.0 && avg < queue,
        "averageValue {avg} vs queue {queue}"
    );

    // The service exports that metric, as a gauge (a Pods metric is a per-pod current value).
    let state = ready_state(config(), default_method()).await;
    let req = Request::get("/metrics").body(Body::empty()).unwrap();
    let res = app(state).oneshot(req).await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    let bytes = axum::body::to_bytes(res.into_body(), usize::MAX)
        .await
        .unwrap();
    let text = String::from_utf8(bytes.to_vec()).unwrap();
    let sample = text.lines().any(|l| {
        l.strip_prefix(name)
            .is_some_and(|rest| rest.starts_with(' ') || rest.starts_with('{'))
    });
    assert!(sample, "/metrics has no sample of {name}:\n{text}");
    assert!(
        text.lines().any(|l| l == format!("# TYPE {name} gauge")),
        "{name} is not exported as a gauge"
    );

    // The adapter rule selects that series and serves it under the same name.
    let cm = yaml("deploy/k8s/prometheus-adapter-rules.yaml");
    assert_eq!(cm["kind"], Value::from("ConfigMap"));
    let config = cm["data"]["config.yaml"]
        .as_str()
        .expect("data.config.yaml");
    let config: Value = serde_norway::from_str(config).expect("config.yaml parses");
    let rules = config["rules"].as_sequence().expect("rules");
    let rule = rules
        .iter()
        .find(|r| {
            r["seriesQuery"]
                .as_str()
                .is_some_and(|q| names_metric(q, name))
        })
        .unwrap_or_else(|| panic!("no adapter rule whose seriesQuery selects {name}"));
    let query = rule["metricsQuery"].as_str().expect("metricsQuery");
    assert!(
        names_metric(query, name),
        "metricsQuery {query:?} does not read {name}"
    );
    assert!(query.contains("<<.LabelMatchers>>") && query.contains("<<.GroupBy>>"));
    let exposed = rule["name"]["as"].as_str().unwrap_or(name);
    assert_eq!(
        exposed, name,
        "the adapter serves the metric under another name"
    );
    let overrides = &rule["resources"]["overrides"];
    assert_eq!(overrides["pod"]["resource"].as_str(), Some("pod"));
    assert_eq!(
        overrides["namespace"]["resource"].as_str(),
        Some("namespace")
    );
    assert!(!names_metric(
        "pdcmatch_queue_depth_total",
        "pdcmatch_queue_depth"
    ));
}

/// The sources of the builder stage's `COPY` lines (paths in the build context).
fn docker_copies(docker: &str) -> Vec<String> {
    let builder = docker.split("\nFROM ").nth(1).expect("a builder stage");
    let mut copied = Vec::new();
    for line in builder.lines().map(str::trim) {
        let Some(rest) = line.strip_prefix("COPY ") else {
            continue;
        };
        let words: Vec<&str> = rest
            .split_whitespace()
            .filter(|w| !w.starts_with("--"))
            .collect();
        if let Some((_dest, sources)) = words.split_last() {
            copied.extend(
                sources
                    .iter()
                    .map(|s| s.trim_start_matches("./").trim_end_matches('/').to_string()),
            );
        }
    }
    copied
}

/// Every `include_bytes!` / `include_str!` target under `dir`, relative to the repository.
fn included_files(dir: &Path, out: &mut Vec<String>) {
    for entry in std::fs::read_dir(dir).unwrap().map(Result::unwrap) {
        let path = entry.path();
        if path.is_dir() {
            included_files(&path, out);
            continue;
        }
        if path.extension().is_none_or(|e| e != "rs") {
            continue;
        }
        let text = std::fs::read_to_string(&path).unwrap();
        for mac in ["include_bytes!(", "include_str!("] {
            for (i, _) in text.match_indices(mac) {
                let args = &text[i + mac.len()..];
                let args = &args[..args.find(')').unwrap_or(args.len())];
                let lit = args
                    .split('"')
                    .nth(1)
                    .unwrap_or_else(|| panic!("{}: {mac} without a literal", path.display()));
                let target = if args.contains("CARGO_MANIFEST_DIR") {
                    root().join(lit.trim_start_matches('/'))
                } else {
                    path.parent().unwrap().join(lit)
                };
                let target = target
                    .canonicalize()
                    .unwrap_or_else(|e| panic!("{}: {lit}: {e}", path.display()));
                let rel = target.strip_prefix(root().canonicalize().unwrap()).unwrap();
                out.push(rel.to_string_lossy().into_owned());
            }
        }
    }
}

#[test]
fn the_image_build_copies_every_file_the_build_reads() {
    let docker = std::fs::read_to_string(root().join("Dockerfile")).unwrap();
    let copied = docker_copies(&docker);
    let ignored: Vec<String> = std::fs::read_to_string(root().join(".dockerignore"))
        .unwrap_or_default()
        .lines()
        .map(|l| {
            l.trim()
                .trim_start_matches('/')
                .trim_end_matches('/')
                .to_string()
        })
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .collect();
    let under =
        |file: &str, prefix: &str| file == prefix || file.starts_with(&format!("{prefix}/"));

    let mut needed = vec![
        "Cargo.toml".to_string(),
        "Cargo.lock".to_string(),
        "build.rs".to_string(),
        // The code-generation target: without it the image's binary is built for the v1
        // baseline, slower than the one the README measures.
        ".cargo/config.toml".to_string(),
    ];
    needed.push("src/main.rs".into());
    included_files(&root().join("src"), &mut needed);
    // build.rs inputs: every string literal of build.rs that names a path in the repository.
    let build = std::fs::read_to_string(root().join("build.rs")).unwrap();
    let mut inputs = 0;
    for lit in build.split('"').skip(1).step_by(2) {
        let lit = lit.trim_start_matches("cargo:rerun-if-changed=");
        if !lit.is_empty() && root().join(lit).exists() {
            needed.push(lit.to_string());
            inputs += 1;
        }
    }
    assert!(
        inputs > 0,
        "no build.rs input found: has build.rs changed how it names them?"
    );
    assert!(
        needed.iter().any(|f| f.starts_with("assets/models/")),
        "the embedded model is not found by the scan"
    );
    for file in &needed {
        assert!(
            copied.iter().any(|c| under(file, c)),
            "the Dockerfile's builder stage does not COPY {file} (copies {copied:?})"
        );
        assert!(
            !ignored.iter().any(|i| under(file, i)),
            ".dockerignore excludes {file}, which the build reads"
        );
    }
}
