//! Bad input over a real connection: each gets the right status and problem `code`, never a
//! 500, and the server keeps answering valid requests correctly afterwards.

mod support;

use std::path::Path;

use pdcmatch::mesh::{ReadLimits, read_mesh, validate};
use pdcmatch::server::{AppError, ServerConfig};
use serde_json::{Value, json};
use support::*;

async fn problem(res: reqwest::Response) -> (u16, String) {
    let status = res.status().as_u16();
    let ct = res.headers()["content-type"].to_str().unwrap().to_string();
    assert_eq!(ct, "application/problem+json", "status {status}");
    let v: Value = res.json().await.unwrap();
    assert_eq!(v["status"], status);
    (status, v["code"].as_str().unwrap().to_string())
}

/// The code the library's own error maps to, for a corpus file, under the server's limits.
fn expected(name: &str, bytes: &[u8]) -> &'static str {
    let limits = ReadLimits {
        max_vertices: 5_000,
        max_faces: 20_000,
        max_bytes: 1 << 20,
    };
    let e = read_mesh(bytes, Some(name), &limits).and_then(|(m, i)| validate(m, &i).map(|_| ()));
    match e {
        Err(e) => AppError::from(e).code,
        Ok(()) => "ok",
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_inputs_get_the_right_problem_and_the_server_keeps_serving() {
    let cfg = ServerConfig {
        body_limit: 1 << 20,
        max_vertices: 5_000,
        ..config()
    };
    let state = ready_state(cfg, default_method()).await;
    let base = serve(state).await;
    let client = reqwest::Client::new();
    let good = shape(16, 10, 0.3);
    let url = format!("{base}/v1/match");

    let valid = || async {
        let res = client
            .post(&url)
            .multipart(form(off(&good), "a.off", off(&good), "b.off"))
            .send()
            .await
            .unwrap();
        assert_eq!(res.status(), 200);
        let v: Value = res.json().await.unwrap();
        assert_eq!(
            v["target_from_source"].as_array().unwrap().len(),
            good.n_vertices()
        );
    };

    // Every malformed mesh of the geometry tests, as the source part.
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/corpus/malformed");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    assert!(files.len() > 20);
    let mut seen = std::collections::BTreeMap::new();
    for path in &files {
        let name = path.file_name().unwrap().to_str().unwrap().to_string();
        let bytes = std::fs::read(path).unwrap();
        let want = expected(&name, &bytes);
        let res = client
            .post(&url)
            .multipart(form(bytes, &name, off(&good), "b.off"))
            .send()
            .await
            .unwrap();
        if want == "ok" {
            // A few corpus files are readable (e.g. with dropped faces) or fail later.
            assert!(res.status() != 500, "{name}: {}", res.status());
            continue;
        }
        let (status, code) = problem(res).await;
        assert_eq!(code, want, "{name}");
        assert!((400..500).contains(&status), "{name}: {status}");
        *seen.entry(code).or_insert(0) += 1;
    }
    eprintln!("corpus codes: {seen:?}");
    assert!(seen.contains_key("invalid_mesh") && seen.contains_key("mesh_too_large"));
    assert!(seen.contains_key("unsupported_format"));
    valid().await;

    // Request-level mistakes.
    let cases: Vec<(reqwest::RequestBuilder, u16, &str)> = vec![
        (
            client.post(&url).header("content-type", "text/plain").body("hello"),
            415,
            "unsupported_media_type",
        ),
        (client.post(&url).body("no content type"), 415, "unsupported_media_type"),
        (
            client.post(&url).multipart(
                reqwest::multipart::Form::new().part("source", part(off(&good), "a.off")),
            ),
            400,
            "bad_request",
        ),
        (
            client.post(&url).header("content-type", "application/json").body("{not json"),
            400,
            "bad_request",
        ),
        (
            client.post(&url).json(&json!({"source": {"vertices": [[0,0,0]]}, "target": {"mesh_id": "x"}})),
            400,
            "bad_request",
        ),
        (
            client.post(&url).json(&json!({"source": {"mesh_id": "0".repeat(64)}, "target": {"mesh_id": "1"}})),
            404,
            "not_found",
        ),
        (
            client.post(&url).json(&json!({"source": json_mesh(&good), "target": json_mesh(&good), "options": {"k": 100000}})),
            400,
            "bad_request",
        ),
        (
            client.post(&url).json(&json!({"source": json_mesh(&good), "target": json_mesh(&good), "options": {"method": "nope"}})),
            400,
            "bad_request",
        ),
        (
            client.post(&url).json(&json!({"source": json_mesh(&good), "target": json_mesh(&good), "options": {"bogus": 1}})),
            400,
            "bad_request",
        ),
        (
            client.post(&url).multipart(form(vec![b'x'; 2 << 20], "big.off", off(&good), "b.off")),
            413,
            "payload_too_large",
        ),
        (
            client.post(&url).header("content-type", "application/json").body(vec![b' '; 2 << 20]),
            413,
            "payload_too_large",
        ),
        (
            client.post(&url).json(&json!({"source": json_mesh(&shape(100, 60, 0.1)), "target": json_mesh(&good)})),
            413,
            "mesh_too_large",
        ),
        (
            client.post(&url).json(&json!({"source": {"vertices": [[0,0,0],[1,0,0],[0,1,0]], "faces": [[0,1,7]]}, "target": json_mesh(&good)})),
            422,
            "invalid_mesh",
        ),
        (
            client.post(&url).multipart(form(b"OFF\n99999999 99999999 0\n1 2 3\n".to_vec(), "h.off", off(&good), "b.off")),
            413,
            "mesh_too_large",
        ),
        (client.get(format!("{base}/v1/jobs/nope")), 404, "not_found"),
        (client.get(format!("{base}/no/such/route")), 404, "not_found"),
        (
            client.post(format!("{base}/v1/meshes")).header("content-type", "text/csv").body("1,2"),
            415,
            "unsupported_media_type",
        ),
    ];
    for (i, (req, status, code)) in cases.into_iter().enumerate() {
        match req.send().await {
            Ok(res) => {
                let (s, c) = problem(res).await;
                assert_eq!((s, c.as_str()), (status, code), "case {i}");
            }
            // The server answers a body it refuses by size (payload or mesh too large) with 413
            // before reading all of it and closes the connection; a client still writing can see
            // the reset before it reads the answer (a transport race, not a server failure:
            // `valid()` below proves the server kept serving).
            Err(e) if status == 413 => eprintln!("case {i}: connection reset ({e})"),
            Err(e) => panic!("case {i}: {e}"),
        }
    }
    valid().await;
}
