//! Prepared-shape caches: the second request with the same template is served from memory and
//! counted as a hit; the disk cache survives a restart; a corrupted entry is recomputed.

mod support;

use pdcmatch::server::ServerConfig;
use serde_json::Value;
use support::*;

async fn match_files(client: &reqwest::Client, base: &str, a: &[u8], b: &[u8]) -> Value {
    let res = client
        .post(format!("{base}/v1/match"))
        .multipart(form(a.to_vec(), "a.off", b.to_vec(), "b.off"))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    res.json().await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn second_request_is_a_memory_hit_and_faster() {
    let state = ready_state(ServerConfig { k: 30, ..config() }, default_method()).await;
    let base = serve(state).await;
    let client = reqwest::Client::new();
    let template = off(&shape(60, 24, 0.3));
    let hits_before =
        support::metric_sum(&metrics(&client, &base).await, "pdcmatch_cache_hits_total");
    let first = match_files(&client, &base, &off(&shape(40, 20, 0.5)), &template).await;
    let second = match_files(&client, &base, &off(&shape(40, 20, 0.7)), &template).await;
    assert_eq!(first["cache"]["target"], "computed");
    assert_eq!(second["cache"]["target"], "memory");
    let (t1, t2) = (
        first["timings_ms"]["prepare_target"].as_f64().unwrap(),
        second["timings_ms"]["prepare_target"].as_f64().unwrap(),
    );
    assert!(t2 * 10.0 < t1, "cached template took {t2} ms vs {t1} ms");
    let text = metrics(&client, &base).await;
    let hits_after = support::metric_sum(&text, "pdcmatch_cache_hits_total");
    assert!(
        hits_after >= hits_before + 1.0,
        "{hits_before} -> {hits_after}"
    );
    assert!(support::metric_sum(&text, "pdcmatch_cache_bytes") > 0.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn disk_cache_survives_restart_and_recomputes_corrupt_entries() {
    let dir = std::env::temp_dir().join(format!("pdcm-cache-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let cfg = ServerConfig {
        cache_dir: Some(dir.clone()),
        ..config()
    };
    let (a, b) = (off(&shape(30, 14, 0.3)), off(&shape(30, 14, 0.6)));
    let client = reqwest::Client::new();

    let base = serve(ready_state(cfg.clone(), default_method()).await).await;
    let first = match_files(&client, &base, &a, &b).await;
    assert_eq!(first["cache"]["source"], "computed");
    let entries: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "safetensors"))
        .collect();
    // The two shapes plus the two self-test shapes; no temp files left behind.
    assert_eq!(entries.len(), 4, "{entries:?}");
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 4);

    // "Restart": a fresh state (empty memory cache) over the same directory.
    let base2 = serve(ready_state(cfg.clone(), default_method()).await).await;
    let second = match_files(&client, &base2, &a, &b).await;
    assert_eq!(second["cache"]["source"], "disk");
    assert_eq!(second["cache"]["target"], "disk");
    assert_eq!(second["target_from_source"], first["target_from_source"]);

    // Corrupt every entry: detected, recomputed, same answer, entries rewritten.
    for p in &entries {
        let mut bytes = std::fs::read(p).unwrap();
        let n = bytes.len();
        bytes[n - 20] ^= 0xff;
        std::fs::write(p, &bytes).unwrap();
    }
    let base3 = serve(ready_state(cfg, default_method()).await).await;
    let third = match_files(&client, &base3, &a, &b).await;
    assert_eq!(third["cache"]["source"], "computed");
    assert_eq!(third["target_from_source"], first["target_from_source"]);
    let text = metrics(&client, &base3).await;
    assert!(support::metric_sum(&text, "pdcmatch_disk_cache_corrupt_total") >= 2.0);
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 4);
    let _ = std::fs::remove_dir_all(&dir);
}
