//! The model registry over HTTP: `GET /v1/models`, the `"model"` option per request (a named
//! model, `auto`, an unknown name), and a server with one matcher that has no choice.

mod support;

use pdcmatch::learned::registry::{DEFAULT_MODEL, MODELS};
use pdcmatch::methods::MatcherOptions;
use pdcmatch::server::models::ServedModels;
use pdcmatch::server::{AppState, ServerConfig};
use prost::Message;
use serde_json::{Value, json};
use support::*;

/// k = 130: the learned models diffuse with 128 eigenpairs.
fn learned_config() -> ServerConfig {
    ServerConfig {
        k: 130,
        max_k: 200,
        workers: 1,
        ..ServerConfig::default()
    }
}

async fn post(client: &reqwest::Client, base: &str, body: &Value) -> reqwest::Response {
    client
        .post(format!("{base}/v1/match"))
        .json(body)
        .send()
        .await
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_pick_a_shipped_model_or_auto() {
    let options = MatcherOptions {
        threads: 1,
        ..Default::default()
    };
    let models = ServedModels::shipped(Default::default(), &options).expect("models");
    let state = AppState::with_models(learned_config(), models).expect("state");
    state.self_test().await.expect("self-test");
    let base = serve(state).await;
    let client = reqwest::Client::new();

    let list: Value = client
        .get(format!("{base}/v1/models"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(list["default"], DEFAULT_MODEL);
    assert_eq!(list["auto"], true);
    let listed = list["models"].as_array().unwrap();
    assert_eq!(listed.len(), MODELS.len());
    for (entry, m) in listed.iter().zip(MODELS) {
        assert_eq!(entry["name"], m.name);
        assert_eq!(entry["id"], m.id());
        assert!(
            entry["categories"]
                .as_array()
                .is_some_and(|c| !c.is_empty())
        );
    }
    assert_eq!(listed[1]["input"], "xyz");

    let (src, tgt) = (shape(24, 12, 0.3), shape(24, 12, 0.6));
    let pair = |options: Value| json!({"source": json_mesh(&src), "target": json_mesh(&tgt), "options": options});

    // No model: the default; a named model: that one.
    let a: Value = post(&client, &base, &pair(json!({})))
        .await
        .json()
        .await
        .unwrap();
    let model = a["model"].as_str().unwrap_or_else(|| panic!("{a}"));
    assert!(model.starts_with("pdcmatch_faust_scape-"), "{model}");
    assert!(a.get("model_candidates").is_none());
    let b: Value = post(&client, &base, &pair(json!({"model": "pdcmatch_smal"})))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(b["model"], MODELS[1].id());

    // auto: the kept model is the candidate with the highest quality, and the response's
    // quality is that map's.
    let res = post(&client, &base, &pair(json!({"model": "auto"}))).await;
    assert_eq!(res.status(), 200);
    let c: Value = res.json().await.unwrap();
    let candidates = c["model_candidates"].as_array().unwrap();
    assert!(!candidates.is_empty());
    let best = candidates
        .iter()
        .max_by(|x, y| {
            x["quality"]
                .as_f64()
                .unwrap()
                .total_cmp(&y["quality"].as_f64().unwrap())
        })
        .unwrap();
    assert_eq!(c["model"], best["model"]);
    let q = c["quality"]["score"].as_f64().unwrap();
    assert!(
        (q - best["quality"].as_f64().unwrap()).abs() < 1e-9,
        "{q} vs {best}"
    );

    // The protobuf response carries the candidates too.
    let res = client
        .post(format!("{base}/v1/match"))
        .header("accept", "application/x-protobuf")
        .json(&pair(json!({"model": "auto"})))
        .send()
        .await
        .unwrap();
    let pb =
        pdcmatch::server::proto::pb::MatchResponse::decode(res.bytes().await.unwrap()).unwrap();
    assert_eq!(pb.model_candidates.len(), candidates.len());
    assert_eq!(
        Some(pb.model.clone().unwrap_or_default()),
        c["model"].as_str().map(String::from)
    );

    // An unknown model is a 400 with the served names, before any work.
    let res = post(&client, &base, &pair(json!({"model": "pdcmatch_cats"}))).await;
    assert_eq!(res.status(), 400);
    let p: Value = res.json().await.unwrap();
    assert_eq!(p["code"], "unknown_model");
    let detail = p["detail"].as_str().unwrap();
    assert!(
        detail.contains("pdcmatch_smal") && detail.contains("auto"),
        "{detail}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_with_one_weight_free_matcher_refuses_model_names() {
    let base = serve(ready_state(config(), default_method()).await).await;
    let client = reqwest::Client::new();
    let list: Value = client
        .get(format!("{base}/v1/models"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(list["models"].as_array().unwrap().len(), 0);
    assert_eq!(list["auto"], false);
    let (src, tgt) = (shape(20, 10, 0.3), shape(20, 10, 0.6));
    let body = json!({"source": json_mesh(&src), "target": json_mesh(&tgt),
        "options": {"model": "pdcmatch_smal"}});
    let res = post(&client, &base, &body).await;
    assert_eq!(res.status(), 400);
    let p: Value = res.json().await.unwrap();
    assert_eq!(p["code"], "unknown_model");
    assert!(p["detail"].as_str().unwrap().contains("no model"), "{p}");
}
