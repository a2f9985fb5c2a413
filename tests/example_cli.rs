//! `pdcmatch example` and `pdcmatch match` on the pair it writes: the files are byte-identical
//! across runs and equal the library's `shapes::example_pair`, both methods find the known
//! answer (scan vertex i is template vertex n - 1 - i), and the three output formats carry the
//! same map. Needs nothing from ../shared.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use pdcmatch::mesh::format::{ReadLimits, read_mesh_file};
use pdcmatch::server::proto::pb;
use prost::Message;

fn pdcmatch(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pdcmatch"))
        .args(args)
        .output()
        .expect("running pdcmatch")
}

fn ok(out: Output) -> Output {
    assert!(
        out.status.success(),
        "exit {:?}: {}",
        out.status.code(),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pdcmatch-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    dir
}

fn write_example(dir: &Path) {
    ok(pdcmatch(&["example", "--out", &dir.display().to_string()]));
}

fn run_match(dir: &Path, extra: &[&str]) -> Output {
    let (scan, template) = (dir.join("scan.ply"), dir.join("template.off"));
    let mut args = vec![
        "match".to_string(),
        scan.display().to_string(),
        template.display().to_string(),
        "--threads".into(),
        "2".into(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    ok(pdcmatch(&args))
}

#[test]
fn example_writes_the_same_bytes_every_run() {
    let (a, b) = (temp_dir("example-a"), temp_dir("example-b"));
    write_example(&a);
    write_example(&b);
    for name in ["template.off", "scan.ply"] {
        let (x, y) = (
            std::fs::read(a.join(name)).unwrap(),
            std::fs::read(b.join(name)).unwrap(),
        );
        assert!(x.len() > 10_000, "{name}: {} bytes", x.len());
        assert!(x == y, "{name} differs between two runs");
    }
    // The files are the library's pair, as read back.
    let pair = pdcmatch::shapes::example_pair();
    let limits = ReadLimits::default();
    let (template, _) = read_mesh_file(&a.join("template.off"), &limits).unwrap();
    let (scan, _) = read_mesh_file(&a.join("scan.ply"), &limits).unwrap();
    assert_eq!(template, pair.template);
    assert_eq!(scan, pair.scan);
    std::fs::remove_dir_all(&a).ok();
    std::fs::remove_dir_all(&b).ok();
}

/// Mean over scan vertices of the Euclidean distance on the template between the matched
/// vertex and the true one, over the template's bounding-box diagonal.
/// The share of source vertices whose match lies within `radius` (Euclidean) of the known
/// answer, on the template scaled to unit area.
fn share_within(template: &pdcmatch::TriMesh, target_from_source: &[u64], radius: f64) -> f64 {
    let p = &template.positions;
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let norm = |v: [f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    let area: f64 = template
        .faces
        .iter()
        .map(|f| {
            let (a, b, c) = (p[f[0] as usize], p[f[1] as usize], p[f[2] as usize]);
            let (u, v) = (sub(b, a), sub(c, a));
            0.5 * norm([
                u[1] * v[2] - u[2] * v[1],
                u[2] * v[0] - u[0] * v[2],
                u[0] * v[1] - u[1] * v[0],
            ])
        })
        .sum();
    let n = template.n_vertices();
    let within = target_from_source
        .iter()
        .enumerate()
        .filter(|&(i, &j)| norm(sub(p[j as usize], p[n - 1 - i])) / area.sqrt() < radius)
        .count();
    within as f64 / n as f64
}

fn relative_error(template: &pdcmatch::TriMesh, target_from_source: &[u64]) -> f64 {
    let n = template.n_vertices();
    assert_eq!(target_from_source.len(), n);
    let (mut lo, mut hi) = ([f64::MAX; 3], [f64::MIN; 3]);
    for p in &template.positions {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let dist = |p: [f64; 3], q: [f64; 3]| {
        ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
    };
    let diagonal = dist(lo, hi);
    let total: f64 = target_from_source
        .iter()
        .enumerate()
        .map(|(i, &j)| {
            dist(
                template.positions[j as usize],
                template.positions[n - 1 - i],
            )
        })
        .sum();
    total / n as f64 / diagonal
}

/// Both methods find the creature's known correspondence, and their confidences say how much of
/// it is right. Measured (bounding-box diagonal 5.6 units, median edge about 1 % of it): mean
/// error 0.0208 of the diagonal for `learned` (the embedded model), 0.0106 for `axiomatic`; a
/// map with the legs swapped left to right (what both methods return on a mirror-symmetric
/// variant of the creature) scores about 0.17. The share of vertices matched within 0.05 of
/// their truth (Euclidean, on the template scaled to unit area; the confidence's criterion is
/// geodesic, which is never shorter) is 0.84 for `learned` with mean confidence 0.75, 0.98 for
/// `axiomatic` with 0.99. Tolerances: errors 0.04 and 0.03; mean confidence within 0.15 of
/// that share.
#[test]
fn both_methods_find_the_example_pairs_known_answer() {
    let dir = temp_dir("example-match");
    write_example(&dir);
    let (template, _) = read_mesh_file(&dir.join("template.off"), &ReadLimits::default()).unwrap();
    for (method, max_error) in [("learned", 0.04), ("axiomatic", 0.03)] {
        let out = run_match(&dir, &["--method", method]);
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
        let map: Vec<u64> = v["target_from_source"]
            .as_array()
            .expect("map")
            .iter()
            .map(|j| j.as_u64().expect("index"))
            .collect();
        let conf: Vec<f64> = v["confidence"]
            .as_array()
            .expect("confidence")
            .iter()
            .map(|c| c.as_f64().expect("number"))
            .collect();
        let error = relative_error(&template, &map);
        let mean_conf = conf.iter().sum::<f64>() / conf.len() as f64;
        let right = share_within(&template, &map, 0.05);
        assert!(
            error < max_error,
            "{method}: mean error {error:.4} of the diagonal"
        );
        assert!(
            (mean_conf - right).abs() <= 0.15,
            "{method}: mean confidence {mean_conf:.3}, share matched within 0.05 {right:.3}"
        );
        let timings = v["timings_ms"].as_object().expect("timings");
        if method == "learned" {
            // Without --refine the learned method's EM only scores the map: that stage is
            // `confidence_em`, never `pdc_refine`.
            assert!(timings.contains_key("confidence_em"), "{timings:?}");
            assert!(!timings.contains_key("pdc_refine"), "{timings:?}");
        } else {
            assert!(timings.contains_key("pdc_refine"), "{timings:?}");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// `--format json|protobuf|csv` write the same map; `--full` is refused for CSV.
#[test]
fn match_formats_carry_the_same_map() {
    let dir = temp_dir("example-formats");
    write_example(&dir);
    let axiomatic = ["--method", "axiomatic"];
    let json = run_match(&dir, &axiomatic);
    let v: serde_json::Value = serde_json::from_slice(&json.stdout).expect("json");
    let map: Vec<u32> = v["target_from_source"]
        .as_array()
        .expect("map")
        .iter()
        .map(|j| j.as_u64().expect("index") as u32)
        .collect();

    let pb_path = dir.join("match.pb");
    let pb_out = pb_path.display().to_string();
    run_match(
        &dir,
        &[
            axiomatic[0],
            axiomatic[1],
            "--format",
            "protobuf",
            "--full",
            "--out",
            &pb_out,
        ],
    );
    let m = pb::MatchResponse::decode(std::fs::read(&pb_path).unwrap().as_slice()).expect("pb");
    assert_eq!(m.target_from_source, map);
    assert_eq!(m.confidence.len(), map.len());
    assert_eq!((m.n_source, m.n_target, m.k), (4482, 4482, 200));
    assert_eq!(m.method, "axiomatic");
    assert!(m.fmap_rows > 0 && m.fmap.len() == (m.fmap_rows * m.fmap_cols) as usize);
    assert_eq!(m.deformed_source.len(), 3 * map.len());
    assert!(m.timings_ms.iter().any(|t| t.stage == "pdc_refine"));

    let csv = run_match(&dir, &[axiomatic[0], axiomatic[1], "--format", "csv"]);
    let text = String::from_utf8(csv.stdout).expect("utf-8");
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("source,target,confidence"));
    let mut n = 0;
    for (i, line) in lines.enumerate() {
        let cols: Vec<&str> = line.split(',').collect();
        assert_eq!(cols.len(), 3, "{line}");
        assert_eq!(cols[0].parse::<usize>().unwrap(), i);
        assert_eq!(cols[1].parse::<u32>().unwrap(), map[i]);
        let c: f64 = cols[2].parse().unwrap();
        assert!((0.0..=1.0).contains(&c), "{line}");
        n += 1;
    }
    assert_eq!(n, map.len());

    let scan = dir.join("scan.ply").display().to_string();
    let template = dir.join("template.off").display().to_string();
    let refused = pdcmatch(&["match", &scan, &template, "--format", "csv", "--full"]);
    assert_eq!(refused.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--full"));
    std::fs::remove_dir_all(&dir).ok();
}

/// A missing data folder or set says where the benchmark data comes from and how to point at
/// it.
#[test]
fn missing_benchmark_data_says_where_it_comes_from() {
    let missing = temp_dir("no-data");
    let missing = missing.display().to_string();
    for args in [
        vec!["eval", "--data", &missing, "--set", "FAUST_r"],
        vec![
            "train", "--data", &missing, "--sets", "FAUST_r", "--out", &missing,
        ],
    ] {
        let out = pdcmatch(&args);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        for needle in [
            missing.as_str(),
            "../shared/data",
            "--data DIR",
            "not redistributed",
        ] {
            assert!(err.contains(needle), "{args:?}: {needle:?} not in {err}");
        }
    }
}
