//! Helpers of `tests/viewer_browser.rs`: reading a screenshot (PNG) and measuring what a
//! region of it shows, and reading values out of a dumped DOM.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::Path;

/// An 8-bit RGB image.
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<[u8; 3]>,
}

/// What a region shows, relative to a background colour.
#[derive(Debug)]
pub struct Stats {
    /// Share of pixels that differ from the background.
    pub drawn_share: f64,
    /// Chromaticity bins (r/(r+g+b), g/(r+g+b) in steps of 0.05) holding at least 10 drawn
    /// pixels: shading changes brightness, not the bin, so this counts colours of the mesh.
    pub colour_bins: usize,
    /// Share of drawn pixels that are grey (channels within 6 % of each other).
    pub grey_share: f64,
    /// Mean chromaticity change between horizontally adjacent drawn pixels: small for a smooth
    /// colour field (position colours, a continuous map), large for a scrambled one.
    pub roughness: f64,
}

fn drawn(p: [u8; 3], bg: [u8; 3]) -> bool {
    (0..3).any(|a| p[a].abs_diff(bg[a]) > 10)
}

fn bin(p: [u8; 3]) -> (i32, i32) {
    let s = (p[0] as f64 + p[1] as f64 + p[2] as f64).max(1.0);
    let q = |v: u8| (v as f64 / s * 20.0).round() as i32;
    (q(p[0]), q(p[1]))
}

fn chroma(p: [u8; 3]) -> [f64; 2] {
    let s = (p[0] as f64 + p[1] as f64 + p[2] as f64).max(1.0);
    [p[0] as f64 / s, p[1] as f64 / s]
}

fn grey(p: [u8; 3]) -> bool {
    let (lo, hi) = (p.iter().min().copied(), p.iter().max().copied());
    let (lo, hi) = (lo.unwrap_or(0) as f64, hi.unwrap_or(0) as f64);
    hi - lo <= 0.06 * hi.max(1.0)
}

impl Image {
    pub fn read(path: &Path) -> Self {
        let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
        decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
        let mut reader = decoder
            .read_info()
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let mut buf = vec![0; reader.output_buffer_size().expect("PNG buffer size")];
        let info = reader
            .next_frame(&mut buf)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let channels = info.color_type.samples();
        let rgb = buf[..info.buffer_size()]
            .chunks_exact(channels)
            .map(|c| match channels {
                1 | 2 => [c[0]; 3],
                _ => [c[0], c[1], c[2]],
            })
            .collect();
        Self {
            width: info.width as usize,
            height: info.height as usize,
            rgb,
        }
    }

    fn at(&self, x: usize, y: usize) -> [u8; 3] {
        self.rgb[y * self.width + x]
    }

    /// The `w x h` region at `(x, y)`, clipped to the image.
    pub fn crop(&self, x: usize, y: usize, w: usize, h: usize) -> Image {
        let (x1, y1) = ((x + w).min(self.width), (y + h).min(self.height));
        let (x0, y0) = (x.min(x1), y.min(y1));
        let mut rgb = Vec::with_capacity((x1 - x0) * (y1 - y0));
        for yy in y0..y1 {
            for xx in x0..x1 {
                rgb.push(self.at(xx, yy));
            }
        }
        Image {
            width: x1 - x0,
            height: y1 - y0,
            rgb,
        }
    }

    /// The left and the right half.
    pub fn halves(&self) -> (Image, Image) {
        let half = self.width / 2;
        (
            self.crop(0, 0, half, self.height),
            self.crop(half, 0, self.width - half, self.height),
        )
    }

    fn bins(&self, bg: [u8; 3]) -> HashMap<(i32, i32), usize> {
        let mut bins = HashMap::new();
        for &p in self.rgb.iter().filter(|&&p| drawn(p, bg)) {
            *bins.entry(bin(p)).or_insert(0) += 1;
        }
        bins
    }

    pub fn stats(&self, bg: [u8; 3]) -> Stats {
        let drawn_px: Vec<[u8; 3]> = self.rgb.iter().copied().filter(|&p| drawn(p, bg)).collect();
        let n = drawn_px.len().max(1) as f64;
        let (mut change, mut pairs) = (0.0, 0usize);
        for y in 0..self.height {
            for x in 1..self.width {
                let (a, b) = (self.at(x - 1, y), self.at(x, y));
                if drawn(a, bg) && drawn(b, bg) {
                    let (ca, cb) = (chroma(a), chroma(b));
                    change += (ca[0] - cb[0]).abs() + (ca[1] - cb[1]).abs();
                    pairs += 1;
                }
            }
        }
        Stats {
            roughness: change / pairs.max(1) as f64,
            drawn_share: drawn_px.len() as f64 / self.rgb.len().max(1) as f64,
            colour_bins: self.bins(bg).values().filter(|&&c| c >= 10).count(),
            grey_share: drawn_px.iter().filter(|&&p| grey(p)).count() as f64 / n,
        }
    }

    /// Share of this region's drawn pixels whose chromaticity bin (or a neighbouring one) holds
    /// at least 5 drawn pixels of `other`.
    pub fn share_in_palette_of(&self, other: &Image, bg: [u8; 3]) -> f64 {
        let palette = other.bins(bg);
        let known = |(r, g): (i32, i32)| {
            (-1..=1).any(|dr| {
                (-1..=1).any(|dg| palette.get(&(r + dr, g + dg)).is_some_and(|&c| c >= 5))
            })
        };
        let mine = self.bins(bg);
        let total: usize = mine.values().sum();
        let hit: usize = mine
            .iter()
            .filter(|(b, _)| known(**b))
            .map(|(_, c)| c)
            .sum();
        hit as f64 / total.max(1) as f64
    }
}

/// The value of `attr` in the tag that contains `marker` (`<body`, `id="view"`, ...).
pub fn attribute(dom: &str, marker: &str, attr: &str) -> Option<String> {
    let at = dom.find(marker)?;
    let start = dom[..=at].rfind('<')?;
    let end = at + dom[at..].find('>')?;
    let tag = &dom[start..end];
    let key = format!(" {attr}=\"");
    let from = tag.find(&key)? + key.len();
    let len = tag[from..].find('"')?;
    Some(unescape(&tag[from..from + len]))
}

/// The text of the element with `id` (up to its first child tag).
pub fn element_text(dom: &str, id: &str) -> Option<String> {
    let at = dom.find(&format!("id=\"{id}\""))?;
    let open = at + dom[at..].find('>')? + 1;
    let len = dom[open..].find('<')?;
    Some(unescape(dom[open..open + len].trim()))
}

fn unescape(s: &str) -> String {
    s.replace("&lt;", "<")
        .replace("&gt;", ">")
        .replace("&quot;", "\"")
        .replace("&amp;", "&")
}
