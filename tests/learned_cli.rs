//! `pdcmatch match --weights a,b`: comma-separated weights files run as one ensemble, whose
//! model id names both members; an ensemble cannot be adapted. Needs nothing from ../shared.

use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use pdcmatch::features::{DiffusionNet, DiffusionNetConfig};
use pdcmatch::mesh::write::write_off;
use pdcmatch::shapes::{bend, icosphere};

fn random_weights(path: &Path) {
    let vm = VarMap::new();
    DiffusionNet::new(
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
        &DiffusionNetConfig::pdcmatch(128),
    )
    .expect("net");
    vm.save(path).expect("save");
}

fn run(dir: &Path, weights: &str, extra: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_pdcmatch"))
        .arg("match")
        .arg(dir.join("a.off"))
        .arg(dir.join("b.off"))
        .args([
            "--method",
            "learned",
            "--k",
            "140",
            "--threads",
            "1",
            "--weights",
            weights,
        ])
        .args(extra)
        .output()
        .expect("running pdcmatch match")
}

#[test]
fn comma_separated_weights_run_as_one_ensemble() {
    let dir: PathBuf =
        std::env::temp_dir().join(format!("pdcmatch-ens-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("a.off"), write_off(&icosphere(3, 1.0))).unwrap();
    std::fs::write(dir.join("b.off"), write_off(&bend(&icosphere(3, 1.0), 0.4))).unwrap();
    let (wa, wb) = (dir.join("net_a.safetensors"), dir.join("net_b.safetensors"));
    random_weights(&wa);
    random_weights(&wb);
    let both = format!("{},{}", wa.display(), wb.display());

    let out = run(&dir, &both, &[]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let model = v["model"].as_str().expect("model id");
    let ids: Vec<&str> = model.split('+').collect();
    assert_eq!(ids.len(), 2, "{model}");
    assert!(
        ids[0].starts_with("net_a-") && ids[1].starts_with("net_b-"),
        "{model}"
    );
    assert_eq!(
        v["target_from_source"].as_array().map(Vec::len),
        Some(icosphere(3, 1.0).n_vertices())
    );

    let adapt = run(&dir, &both, &["--adapt", "1"]);
    assert_eq!(adapt.status.code(), Some(2));
    let err = String::from_utf8_lossy(&adapt.stderr);
    assert!(err.contains("ensemble"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
