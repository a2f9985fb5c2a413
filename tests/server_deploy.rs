//! The container and Kubernetes files parse, and every probe, healthcheck and scrape path they
//! name is a real route of `app()` on the port the image listens on.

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
