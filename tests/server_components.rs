//! The service on real meshes: a mesh of several components and a partial mesh get a full map,
//! a components section, a pair-level quality and per-component mesh reports, in JSON and in
//! protobuf.

mod support;

use pdcmatch::mesh::TriMesh;
use pdcmatch::shapes;
use prost::Message;
use serde_json::{Value, json};
use support::*;

/// `mesh` with two small spheres floating above it (eyeballs).
fn with_eyes(mesh: &TriMesh) -> TriMesh {
    let mut m = mesh.clone();
    for v in [0usize, 200] {
        let c = mesh.positions[v];
        let ball = shapes::icosphere(1, 0.08);
        let off = m.positions.len() as u32;
        m.positions.extend(
            ball.positions
                .iter()
                .map(|p| [p[0] + c[0], p[1] + c[1], p[2] + c[2] + 0.45]),
        );
        m.faces
            .extend(ball.faces.iter().map(|f| f.map(|i| i + off)));
    }
    m
}

/// `mesh` without the faces that touch the ball of radius `r` around vertex 0 (a hole; the
/// vertices stay, so the caller's indexing is kept and some become unreferenced).
fn with_hole(mesh: &TriMesh, r: f64) -> TriMesh {
    let c = mesh.positions[0];
    let near = |i: u32| {
        let p = mesh.positions[i as usize];
        (0..3).map(|a| (p[a] - c[a]).powi(2)).sum::<f64>() < r * r
    };
    let faces = mesh
        .faces
        .iter()
        .copied()
        .filter(|f| !f.iter().any(|&i| near(i)))
        .collect();
    TriMesh::new(mesh.positions.clone(), faces)
}

async fn post(client: &reqwest::Client, base: &str, body: &Value, pb: bool) -> reqwest::Response {
    let mut req = client.post(format!("{base}/v1/match")).json(body);
    if pb {
        req = req.header("accept", "application/x-protobuf");
    }
    req.send().await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn multi_component_and_partial_meshes_get_components_and_quality() {
    let base = serve(ready_state(config(), default_method()).await).await;
    let client = reqwest::Client::new();
    let (src, tgt) = (shape(30, 14, 0.3), shape(28, 15, 0.6));

    // Several components on the source: every input vertex is matched, two islands carried.
    let eyes = with_eyes(&src);
    let body = json!({"source": json_mesh(&eyes), "target": json_mesh(&tgt)});
    let res = post(&client, &base, &body, false).await;
    assert_eq!(res.status(), 200);
    let a: Value = res.json().await.unwrap();
    let n = eyes.n_vertices();
    assert_eq!(a["n_source"], n);
    assert_eq!(a["target_from_source"].as_array().unwrap().len(), n);
    let conf = a["confidence"].as_array().unwrap();
    assert_eq!(conf.len(), n);
    assert!(
        conf.iter()
            .all(|c| (0.0..=1.0).contains(&c.as_f64().unwrap()))
    );
    let c = &a["components"];
    assert_eq!(c["source_main_vertices"], src.n_vertices());
    assert_eq!(c["source_carried_vertices"], n - src.n_vertices());
    assert_eq!(c["source_carried_components"], 2);
    assert_eq!(c["target_other_vertices"], 0);
    let report = &a["source_report"];
    assert_eq!(report["connected_components"], 3);
    let listed = report["components"].as_array().unwrap();
    assert_eq!(listed.len(), 3);
    assert_eq!(listed[0]["main"], true);
    assert_eq!(listed[0]["vertices"], src.n_vertices());
    let q = a["quality"]["score"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&q), "{q}");
    for s in ["mean_confidence", "coverage", "orthogonality_residual"] {
        assert!(a["quality"][s].as_f64().unwrap().is_finite(), "{s}");
    }

    // The same request as protobuf carries the same verdict.
    let res = post(&client, &base, &body, true).await;
    let pb =
        pdcmatch::server::proto::pb::MatchResponse::decode(res.bytes().await.unwrap()).unwrap();
    assert!((pb.quality - q).abs() < 1e-12);
    let pc: Value = serde_json::from_str(&pb.components_json).unwrap();
    assert_eq!(pc, *c);

    // A source with a hole: a map of what is there; the cut-off vertices have no surface.
    let holed = with_hole(&src, 0.3);
    let body = json!({"source": json_mesh(&holed), "target": json_mesh(&tgt)});
    let res = post(&client, &base, &body, false).await;
    assert_eq!(res.status(), 200);
    let b: Value = res.json().await.unwrap();
    assert_eq!(b["n_source"], holed.n_vertices());
    assert!(b["source_report"]["boundary_loops"].as_u64().unwrap() >= 1);
    let unreferenced = b["source_report"]["unreferenced_vertices"]
        .as_u64()
        .unwrap() as usize;
    assert!(unreferenced > 0);
    assert_eq!(
        b["components"]["source_unreferenced_vertices"],
        unreferenced
    );
    assert_eq!(
        b["components"]["source_main_vertices"],
        holed.n_vertices() - unreferenced
    );
    let conf: Vec<f64> = b["confidence"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_f64().unwrap())
        .collect();
    assert!(conf.iter().all(|c| (0.0..=1.0).contains(c)));
    assert!(conf.iter().filter(|&&c| c == 0.0).count() >= unreferenced);
    assert!(b["quality"]["score"].as_f64().unwrap().is_finite());

    // A mesh whose largest component is too small for the basis: a 422 that says so.
    let mut specks = TriMesh::default();
    for t in 0..20u32 {
        let x = f64::from(t);
        specks
            .positions
            .extend([[x, 0.0, 0.0], [x + 0.5, 0.0, 0.0], [x, 0.5, 0.0]]);
        specks.faces.push([3 * t, 3 * t + 1, 3 * t + 2]);
    }
    let body = json!({"source": json_mesh(&specks), "target": json_mesh(&tgt)});
    let res = post(&client, &base, &body, false).await;
    assert_eq!(res.status(), 422);
    let e: Value = res.json().await.unwrap();
    let text = e.to_string();
    assert!(text.contains("largest connected component"), "{text}");
}
