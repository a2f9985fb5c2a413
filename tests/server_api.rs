//! The service end to end on a real loopback server with a real HTTP client: every way to ask
//! for a match gives the same answer, and protobuf decodes to the JSON result.

mod common;
mod support;

use std::time::Duration;

use prost::Message;
use serde_json::{Value, json};
use support::*;

/// Element-wise equal within 1e-9 (the PLY writer rounds positions, so shapes differ slightly).
fn close(a: &Value, b: &Value) -> bool {
    let (a, b) = (a.as_array().unwrap(), b.as_array().unwrap());
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|(x, y)| (x.as_f64().unwrap() - y.as_f64().unwrap()).abs() < 1e-9)
}

async fn wait_ready_mesh(client: &reqwest::Client, base: &str, id: &str) -> Value {
    for _ in 0..500 {
        let v: Value = client
            .get(format!("{base}/v1/meshes/{id}"))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        if v["status"] != "preparing" {
            return v;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    panic!("mesh {id} never finished preparing");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_request_form_gives_the_same_match() {
    let state = ready_state(config(), default_method()).await;
    let base = serve(state).await;
    let client = reqwest::Client::new();
    let (src, tgt) = (shape(30, 14, 0.3), shape(28, 15, 0.6));
    let n = src.n_vertices();

    // 1. Multipart files (OFF and PLY).
    let res = client
        .post(format!("{base}/v1/match"))
        .multipart(form(off(&src), "s.off", ply(&tgt), "t.ply"))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    assert!(res.headers().contains_key("x-request-id"));
    let a: Value = res.json().await.unwrap();
    let map = a["target_from_source"].as_array().unwrap().clone();
    assert_eq!(map.len(), n);
    assert_eq!(a["n_source"], n);
    assert_eq!(a["n_target"], tgt.n_vertices());
    assert_eq!(a["method"], "axiomatic");
    assert_eq!(a["source_report"]["n_vertices"], n);
    assert!(
        a["fmap_source_from_target"].is_null(),
        "fmap only on request"
    );
    assert!(a["timings_ms"]["total"].as_f64().unwrap() > 0.0);

    // 2. Inline JSON, asking for the fmap too: same map. The source is sent as the positions
    // the OFF file holds (the writer rounds), so it is the same canonical mesh.
    let limits = pdcmatch::mesh::ReadLimits::default();
    let (src_off, _) = pdcmatch::mesh::read_mesh(&off(&src), None, &limits).unwrap();
    let body = json!({"source": json_mesh(&src_off), "target": json_mesh(&tgt),
                      "options": {"return": ["map", "confidence", "fmap"]}});
    let b: Value = client
        .post(format!("{base}/v1/match"))
        .json(&body)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(b["target_from_source"].as_array().unwrap(), &map);
    assert!(
        close(&b["confidence"], &a["confidence"]),
        "confidences differ"
    );
    let fmap = b["fmap_source_from_target"].as_array().unwrap();
    assert_eq!(fmap.len(), 12);
    assert_eq!(fmap[0].as_array().unwrap().len(), 12);
    // Same canonical mesh as the OFF part, so the JSON request hit the cache.
    assert_eq!(b["cache"]["source"], "memory");

    // 3. Upload both, then match by id.
    let mut ids = Vec::new();
    for m in [&src, &tgt] {
        let res = client
            .post(format!("{base}/v1/meshes"))
            .header("content-type", "application/octet-stream")
            .body(off(m))
            .send()
            .await
            .unwrap();
        assert!(
            res.status() == 202 || res.status() == 200,
            "{}",
            res.status()
        );
        let v: Value = res.json().await.unwrap();
        let id = v["mesh_id"].as_str().unwrap().to_string();
        let done = wait_ready_mesh(&client, &base, &id).await;
        assert_eq!(done["status"], "ready", "{done}");
        assert_eq!(done["report"]["n_vertices"], m.n_vertices());
        ids.push(id);
    }
    // Re-uploading the same mesh as inline JSON gives the same content id.
    let again: Value = client
        .post(format!("{base}/v1/meshes"))
        .json(&json_mesh(&src))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(again["mesh_id"], ids[0].as_str());
    let body = json!({"source": {"mesh_id": ids[0]}, "target": {"mesh_id": ids[1]}});
    let c: Value = client
        .post(format!("{base}/v1/match"))
        .json(&body)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(c["target_from_source"].as_array().unwrap(), &map);
    assert_eq!(c["cache"]["target"], "memory");

    // 4. Through a job.
    let res = client
        .post(format!("{base}/v1/jobs"))
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 202);
    assert!(res.headers().contains_key("retry-after"));
    let loc = res.headers()["location"].to_str().unwrap().to_string();
    assert!(loc.starts_with("/v1/jobs/"));
    let mut job = Value::Null;
    for _ in 0..500 {
        job = client
            .get(format!("{base}{loc}"))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        if job["status"] == "succeeded" || job["status"] == "failed" {
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert_eq!(job["status"], "succeeded", "{job}");
    assert!(job["created_at"].as_str().unwrap().ends_with('Z'));
    assert!(job["finished_at"].is_string());
    assert_eq!(
        job["result"]["target_from_source"].as_array().unwrap(),
        &map
    );

    // 5. Protobuf decodes to the same result as JSON.
    let bytes = client
        .post(format!("{base}/v1/match"))
        .header("accept", "application/x-protobuf")
        .json(&body)
        .send()
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    let pb = pdcmatch::server::proto::pb::MatchResponse::decode(bytes).unwrap();
    let json_map: Vec<u32> = map.iter().map(|v| v.as_u64().unwrap() as u32).collect();
    assert_eq!(pb.target_from_source, json_map);
    let json_conf: Vec<f64> = a["confidence"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let c_conf: Vec<f64> = c["confidence"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(
        pb.confidence, c_conf,
        "protobuf and JSON of the same request"
    );
    assert!(
        json_conf
            .iter()
            .zip(&pb.confidence)
            .all(|(x, y)| (x - y).abs() < 1e-9)
    );
    assert_eq!(pb.n_source as usize, n);

    // DELETE forgets the mesh.
    let res = client
        .delete(format!("{base}/v1/meshes/{}", ids[0]))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 204);
    let res = client
        .get(format!("{base}/v1/meshes/{}", ids[0]))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 404);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idempotency_key_returns_the_same_job_and_refuses_a_different_body() {
    let state = ready_state(config(), default_method()).await;
    let base = serve(state).await;
    let client = reqwest::Client::new();
    let (src, tgt) = (shape(20, 10, 0.3), shape(20, 10, 0.5));
    let body = json!({"source": json_mesh(&src), "target": json_mesh(&tgt)});
    let post = |b: Value| {
        client
            .post(format!("{base}/v1/jobs"))
            .header("idempotency-key", "abc-123")
            .json(&b)
            .send()
    };
    let r1 = post(body.clone()).await.unwrap();
    assert_eq!(r1.status(), 202);
    let j1: Value = r1.json().await.unwrap();
    let r2 = post(body.clone()).await.unwrap();
    assert_eq!(r2.status(), 200);
    let j2: Value = r2.json().await.unwrap();
    assert_eq!(j1["id"], j2["id"]);
    let other = json!({"source": json_mesh(&tgt), "target": json_mesh(&src)});
    let r3 = post(other).await.unwrap();
    assert_eq!(r3.status(), 422);
    let p: Value = r3.json().await.unwrap();
    assert_eq!(p["code"], "idempotency_key_reused");
}

/// A FAUST_r pair (5000 vertices each) matched over HTTP equals the library's own result.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn faust_pair_over_http_equals_the_library() {
    let Some(shared) = common::shared_dir("faust_pair_over_http_equals_the_library") else {
        return;
    };
    let dir = shared.join("data/FAUST_r/off");
    let (a, b) = (dir.join("tr_reg_080.off"), dir.join("tr_reg_081.off"));
    if !a.exists() || !b.exists() {
        common::skip(
            "faust_pair_over_http_equals_the_library",
            &format!("{} missing", a.display()),
        );
        return;
    }
    let (sa, sb) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    let cfg = pdcmatch::server::ServerConfig { k: 30, ..config() };
    let state = ready_state(cfg.clone(), default_method()).await;
    let base = serve(state.clone()).await;
    let res = reqwest::Client::new()
        .post(format!("{base}/v1/match"))
        .multipart(form(sa.clone(), "a.off", sb.clone(), "b.off"))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    let v: Value = res.json().await.unwrap();
    let params = pdcmatch::server::work::prepare_params(&state, state.matcher.as_ref(), 30)
        .expect("k = 30 is valid");
    let flag = pdcmatch::CancelFlag::new();
    let pa = pdcmatch::prepare::prepare_bytes(&sa, Some("a.off"), &params, &flag).unwrap();
    let pb = pdcmatch::prepare::prepare_bytes(&sb, Some("b.off"), &params, &flag).unwrap();
    let direct = pdcmatch::server::matcher_by_name("axiomatic")
        .unwrap()
        .match_shapes(&pa, &pb, &flag)
        .unwrap();
    let http: Vec<u32> = v["target_from_source"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as u32)
        .collect();
    assert_eq!(http, direct.target_from_source);
    eprintln!(
        "FAUST pair over HTTP: prepare {:.0}+{:.0} ms, total {:.0} ms",
        v["timings_ms"]["prepare_source"],
        v["timings_ms"]["prepare_target"],
        v["timings_ms"]["total"]
    );
}
