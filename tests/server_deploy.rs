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

    // Compose: healthcheck route and Prometheus scraping the service's /metrics.
    let compose = yaml("deploy/compose.yaml");
    let svc = &compose["services"]["pdcmatch"];
    assert_eq!(svc["ports"][0].as_str(), Some("8080:8080"));
    let test = svc["healthcheck"]["test"].as_sequence().unwrap();
    let url = test.last().unwrap().as_str().unwrap();
    routed(url.split("8080").nth(1).unwrap().to_string()).await;
    let prom = yaml("deploy/prometheus.yml");
    let job = &prom["scrape_configs"][0];
    routed(job["metrics_path"].as_str().unwrap().to_string()).await;
    assert_eq!(
        job["static_configs"][0]["targets"][0].as_str(),
        Some("pdcmatch:8080")
    );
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
