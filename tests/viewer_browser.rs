//! The viewer in a real browser: `pdcmatch serve` (the built binary, default method) on a free
//! loopback port, two FAUST_r shapes uploaded through the API, and headless Chromium (software
//! WebGL2) loading `/viewer?source=..&target=..&autorun=1`, which runs the match and draws it.
//! The test reads the page's DOM (the match finished, its quality is in [0, 1]) and the
//! screenshot's canvas: not blank, a mesh in each half, many colours, and the target's colours
//! taken from the source's palette and as smooth (the map; a scrambled map fails), not grey. A
//! second load with `confidence=1` must draw the source in the heat ramp. The screenshots and
//! the DOM stay in `target/viewer/` (CI artifacts).
//!
//! Needs `../shared` (the SKIP rule of `tests/common`) and Chromium (`/usr/bin/chromium` or
//! `$PDCMATCH_CHROMIUM`): without it the test prints `SKIP`, unless `PDCMATCH_REQUIRE_BROWSER=1`
//! (set by `.ci/run`, which installs Chromium), where a missing browser fails.

mod common;
mod viewer_support;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use viewer_support::{Image, attribute, element_text};

/// The viewer's canvas clear colour (`BACKGROUND` in assets/viewer/render.js).
const BACKGROUND: [u8; 3] = [30, 33, 39];

/// The confidence ramp's stops (`HEAT` in assets/viewer/viewer.js).
const HEAT: [[f64; 3]; 6] = [
    [0.19, 0.21, 0.58],
    [0.27, 0.46, 0.71],
    [0.67, 0.85, 0.91],
    [1.0, 1.0, 0.75],
    [0.99, 0.68, 0.38],
    [0.84, 0.19, 0.15],
];

/// Every colour the heat map can draw (the ramp at several shades), as an image.
fn heat_palette() -> Image {
    let mut rgb = Vec::new();
    for i in 0..=1000 {
        let t = i as f64 / 1000.0 * (HEAT.len() - 1) as f64;
        let k = (t.floor() as usize).min(HEAT.len() - 2);
        let f = t - k as f64;
        for shade in [0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0] {
            let c =
                |a: usize| ((HEAT[k][a] * (1.0 - f) + HEAT[k + 1][a] * f) * shade * 255.0) as u8;
            rgb.push([c(0), c(1), c(2)]);
        }
    }
    Image {
        width: rgb.len(),
        height: 1,
        rgb,
    }
}

fn browser(test: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PDCMATCH_CHROMIUM")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/usr/bin/chromium"));
    if path.is_file() {
        return Some(path);
    }
    if std::env::var("PDCMATCH_REQUIRE_BROWSER").as_deref() == Ok("1") {
        panic!(
            "{test}: PDCMATCH_REQUIRE_BROWSER=1 but {} is missing: install it with \
             `apt-get install -y chromium` or point PDCMATCH_CHROMIUM at a Chromium binary",
            path.display()
        );
    }
    eprintln!(
        "SKIP {test}: {} not found (browser test; `apt-get install -y chromium`)",
        path.display()
    );
    None
}

/// A child process killed when the test ends, however it ends.
struct Killed(Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `pdcmatch serve` on a free port and waits until it is ready; returns its base URL.
async fn serve() -> (Killed, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_pdcmatch"))
        .args(["serve", "--bind", "127.0.0.1:0", "--log-format", "text"])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn pdcmatch serve");
    let mut line = String::new();
    BufReader::new(child.stdout.take().expect("stdout"))
        .read_line(&mut line)
        .expect("read the listening line");
    let server = Killed(child);
    let base = line
        .trim()
        .strip_prefix("pdcmatch listening on ")
        .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
        .to_string();
    let client = reqwest::Client::new();
    let t = Instant::now();
    loop {
        let r = client.get(format!("{base}/health/ready")).send().await;
        if r.is_ok_and(|r| r.status() == 200) {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(180), "never ready");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    (server, base)
}

async fn upload(base: &str, path: &Path) -> String {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let res = reqwest::Client::new()
        .post(format!("{base}/v1/meshes"))
        .header("content-type", "application/octet-stream")
        .body(bytes)
        .send()
        .await
        .expect("upload");
    assert!(res.status().is_success(), "upload: {}", res.status());
    let v: serde_json::Value = res.json().await.expect("upload JSON");
    v["mesh_id"].as_str().expect("mesh_id").to_string()
}

/// Loads `url` in headless Chromium, saves the screenshot at `png`, returns the DOM.
fn chromium(browser: &Path, url: &str, png: &Path) -> String {
    let profile = std::env::temp_dir().join(format!("pdcmatch-viewer-{}", std::process::id()));
    let _ = std::fs::remove_file(png);
    let child = Command::new(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--hide-scrollbars",
            "--window-size=1200,700",
            // Virtual time stands still while requests are pending, so the match finishes
            // first; the budget only bounds the page's own timers.
            "--virtual-time-budget=120000",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg(format!("--screenshot={}", png.display()))
        .arg("--dump-dom")
        .arg(url)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("start {}: {e}", browser.display()));
    let mut child = Killed(child);
    let t = Instant::now();
    while child.0.try_wait().expect("wait for chromium").is_none() {
        assert!(
            t.elapsed() < Duration::from_secs(300),
            "chromium ran for over 300 s"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let mut out = String::new();
    let mut err = String::new();
    use std::io::Read;
    if let Some(mut s) = child.0.stdout.take() {
        let _ = s.read_to_string(&mut out);
    }
    if let Some(mut s) = child.0.stderr.take() {
        let _ = s.read_to_string(&mut err);
    }
    let _ = std::fs::remove_dir_all(&profile);
    assert!(
        png.is_file() && !out.is_empty(),
        "chromium wrote no screenshot or DOM; its stderr:\n{err}"
    );
    out
}

/// The viewer's canvas in a screenshot, where the page says it is (`#view`'s `data-rect`).
fn canvas_of(dom: &str, png: &Path) -> Image {
    let rect: Vec<f64> = attribute(dom, "id=\"view\"", "data-rect")
        .expect("#view data-rect")
        .split(',')
        .filter_map(|v| v.parse().ok())
        .collect();
    let dpr: f64 = attribute(dom, "id=\"view\"", "data-dpr")
        .and_then(|v| v.parse().ok())
        .unwrap_or(1.0);
    assert_eq!(rect.len(), 4, "{rect:?}");
    let px = |v: f64| (v * dpr).round() as usize;
    Image::read(png).crop(px(rect[0]), px(rect[1]), px(rect[2]), px(rect[3]))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn viewer_draws_a_faust_match_in_headless_chromium() {
    let test = "viewer_browser";
    let Some(shared) = common::shared_dir(test) else {
        return;
    };
    let Some(browser) = browser(test) else {
        return;
    };
    let off = shared.join("data/FAUST_r/off");
    let (_server, base) = serve().await;
    let source = upload(&base, &off.join("tr_reg_081.off")).await;
    let target = upload(&base, &off.join("tr_reg_080.off")).await;
    let out = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/viewer");
    std::fs::create_dir_all(&out).expect("create target/viewer");
    let png = out.join("screenshot.png");
    let url = format!("{base}/viewer?source={source}&target={target}&autorun=1");
    let t = Instant::now();
    let browser_path = browser.clone();
    let dom = tokio::task::spawn_blocking({
        let png = png.clone();
        move || chromium(&browser, &url, &png)
    })
    .await
    .expect("chromium thread");
    std::fs::write(out.join("dom.html"), &dom).expect("write dom.html");
    eprintln!(
        "viewer: chromium took {:.1} s; screenshot {}",
        t.elapsed().as_secs_f64(),
        png.display()
    );

    // The page ran the match: its state, the quality and the sizes it shows.
    let state = attribute(&dom, "<body", "data-state");
    let status = element_text(&dom, "status").unwrap_or_default();
    assert_eq!(state.as_deref(), Some("done"), "page status: {status}");
    let quality: f64 = element_text(&dom, "quality")
        .and_then(|q| q.parse().ok())
        .expect("a numeric #quality");
    assert!((0.0..=1.0).contains(&quality), "quality {quality}");
    let n_source = element_text(&dom, "n-source").unwrap_or_default();
    assert!(n_source.starts_with("5001 vertices"), "{n_source}");
    let covered = element_text(&dom, "covered").unwrap_or_default();
    let view = attribute(&dom, "id=\"view\"", "data-drawn");
    assert_eq!(view.as_deref(), Some("2"), "meshes drawn");

    let canvas = canvas_of(&dom, &png);
    let (left, right) = canvas.halves();
    let (l, r) = (left.stats(BACKGROUND), right.stats(BACKGROUND));
    eprintln!(
        "viewer: quality {quality}, target hit {covered}; canvas {}x{}; source half {l:?}; \
         target half {r:?}",
        canvas.width, canvas.height
    );
    for (name, s) in [("source", &l), ("target", &r)] {
        assert!(
            s.drawn_share > 0.03,
            "{name} half is (nearly) blank: {:.3} drawn",
            s.drawn_share
        );
        assert!(
            s.colour_bins >= 30,
            "{name} half has only {} colours",
            s.colour_bins
        );
    }
    // Grey is where the target would be without the map (and where no source vertex lands).
    assert!(
        r.grey_share <= l.grey_share + 0.1,
        "the target is greyer than the source: {:.3} vs {:.3}",
        r.grey_share,
        l.grey_share
    );
    // Colours from the map: the target's are the source's (the palette) and vary as smoothly
    // (a scrambled map would give speckle).
    let from_source = right.share_in_palette_of(&left, BACKGROUND);
    eprintln!("viewer: {from_source:.3} of the target's pixels in the source's palette");
    assert!(
        r.roughness < 2.0 * l.roughness + 0.01,
        "the target's colours are speckled: roughness {:.4} vs the source's {:.4}",
        r.roughness,
        l.roughness
    );
    assert!(
        from_source > 0.9,
        "only {from_source:.3} of the target's pixels have a colour of the source's"
    );

    // The confidence toggle (`confidence=1` checks it): the source is drawn in the heat ramp.
    let heat_png = out.join("screenshot_confidence.png");
    let url = format!("{base}/viewer?source={source}&target={target}&autorun=1&confidence=1");
    let dom = tokio::task::spawn_blocking({
        let png = heat_png.clone();
        move || chromium(&browser_path, &url, &png)
    })
    .await
    .expect("chromium thread");
    assert_eq!(
        attribute(&dom, "<body", "data-state").as_deref(),
        Some("done"),
        "page status: {}",
        element_text(&dom, "status").unwrap_or_default()
    );
    let heat_left = canvas_of(&dom, &heat_png).halves().0;
    let palette = heat_palette();
    let (in_ramp, before) = (
        heat_left.share_in_palette_of(&palette, BACKGROUND),
        left.share_in_palette_of(&palette, BACKGROUND),
    );
    eprintln!(
        "viewer: source pixels in the heat ramp: {in_ramp:.3} with the toggle, {before:.3} \
         without; screenshot {}",
        heat_png.display()
    );
    assert!(
        in_ramp > 0.95 && heat_left.stats(BACKGROUND).drawn_share > 0.03,
        "with confidence=1 the source is not drawn in the heat ramp ({in_ramp:.3})"
    );
}
