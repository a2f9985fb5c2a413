//! A PCK line plot as PNG, drawn into an RGB buffer with a built-in 5x7 bitmap font (no system
//! fonts exist on the target machines, and a font file would be a licensing question).

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use super::EvalError;

const W: usize = 800;
const H: usize = 600;
/// Plot area in pixels: left, right, top, bottom.
const PL: usize = 90;
const PR: usize = 770;
const PT: usize = 40;
const PB: usize = 520;
/// Glyph scale: 5x7 glyphs drawn at 2x, 12 px advance.
const S: usize = 2;
const ADVANCE: usize = 6 * S;

type Rgb = [u8; 3];
const WHITE: Rgb = [255, 255, 255];
const BLACK: Rgb = [0, 0, 0];
const GRID: Rgb = [225, 225, 225];
/// Distinguishable line colours (Tableau 10), cycled.
const PALETTE: [Rgb; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

/// Rows of 5 pixels, top to bottom; lowercase letters are drawn with the uppercase glyph.
#[rustfmt::skip]
const FONT: &[(char, [&str; 7])] = &[
    ('0', [".###.", "#...#", "#..##", "#.#.#", "##..#", "#...#", ".###."]),
    ('1', ["..#..", ".##..", "..#..", "..#..", "..#..", "..#..", ".###."]),
    ('2', [".###.", "#...#", "....#", "...#.", "..#..", ".#...", "#####"]),
    ('3', ["#####", "...#.", "..#..", "...#.", "....#", "#...#", ".###."]),
    ('4', ["...#.", "..##.", ".#.#.", "#..#.", "#####", "...#.", "...#."]),
    ('5', ["#####", "#....", "####.", "....#", "....#", "#...#", ".###."]),
    ('6', ["..##.", ".#...", "#....", "####.", "#...#", "#...#", ".###."]),
    ('7', ["#####", "....#", "...#.", "..#..", ".#...", ".#...", ".#..."]),
    ('8', [".###.", "#...#", "#...#", ".###.", "#...#", "#...#", ".###."]),
    ('9', [".###.", "#...#", "#...#", ".####", "....#", "...#.", ".##.."]),
    ('A', [".###.", "#...#", "#...#", "#####", "#...#", "#...#", "#...#"]),
    ('B', ["####.", "#...#", "#...#", "####.", "#...#", "#...#", "####."]),
    ('C', [".###.", "#...#", "#....", "#....", "#....", "#...#", ".###."]),
    ('D', ["###..", "#..#.", "#...#", "#...#", "#...#", "#..#.", "###.."]),
    ('E', ["#####", "#....", "#....", "####.", "#....", "#....", "#####"]),
    ('F', ["#####", "#....", "#....", "####.", "#....", "#....", "#...."]),
    ('G', [".###.", "#...#", "#....", "#.###", "#...#", "#...#", ".####"]),
    ('H', ["#...#", "#...#", "#...#", "#####", "#...#", "#...#", "#...#"]),
    ('I', [".###.", "..#..", "..#..", "..#..", "..#..", "..#..", ".###."]),
    ('J', ["..###", "...#.", "...#.", "...#.", "...#.", "#..#.", ".##.."]),
    ('K', ["#...#", "#..#.", "#.#..", "##...", "#.#..", "#..#.", "#...#"]),
    ('L', ["#....", "#....", "#....", "#....", "#....", "#....", "#####"]),
    ('M', ["#...#", "##.##", "#.#.#", "#.#.#", "#...#", "#...#", "#...#"]),
    ('N', ["#...#", "#...#", "##..#", "#.#.#", "#..##", "#...#", "#...#"]),
    ('O', [".###.", "#...#", "#...#", "#...#", "#...#", "#...#", ".###."]),
    ('P', ["####.", "#...#", "#...#", "####.", "#....", "#....", "#...."]),
    ('Q', [".###.", "#...#", "#...#", "#...#", "#.#.#", "#..#.", ".##.#"]),
    ('R', ["####.", "#...#", "#...#", "####.", "#.#..", "#..#.", "#...#"]),
    ('S', [".####", "#....", "#....", ".###.", "....#", "....#", "####."]),
    ('T', ["#####", "..#..", "..#..", "..#..", "..#..", "..#..", "..#.."]),
    ('U', ["#...#", "#...#", "#...#", "#...#", "#...#", "#...#", ".###."]),
    ('V', ["#...#", "#...#", "#...#", "#...#", "#...#", ".#.#.", "..#.."]),
    ('W', ["#...#", "#...#", "#...#", "#.#.#", "#.#.#", "#.#.#", ".#.#."]),
    ('X', ["#...#", "#...#", ".#.#.", "..#..", ".#.#.", "#...#", "#...#"]),
    ('Y', ["#...#", "#...#", ".#.#.", "..#..", "..#..", "..#..", "..#.."]),
    ('Z', ["#####", "....#", "...#.", "..#..", ".#...", "#....", "#####"]),
    (' ', [".....", ".....", ".....", ".....", ".....", ".....", "....."]),
    ('.', [".....", ".....", ".....", ".....", ".....", ".##..", ".##.."]),
    (',', [".....", ".....", ".....", ".....", ".##..", "..#..", ".#..."]),
    ('-', [".....", ".....", ".....", "#####", ".....", ".....", "....."]),
    ('_', [".....", ".....", ".....", ".....", ".....", ".....", "#####"]),
    (':', [".....", ".##..", ".##..", ".....", ".##..", ".##..", "....."]),
    ('(', ["...#.", "..#..", ".#...", ".#...", ".#...", "..#..", "...#."]),
    (')', [".#...", "..#..", "...#.", "...#.", "...#.", "..#..", ".#..."]),
    ('/', [".....", "....#", "...#.", "..#..", ".#...", "#....", "....."]),
    ('+', [".....", "..#..", "..#..", "#####", "..#..", "..#..", "....."]),
    ('=', [".....", ".....", "#####", ".....", "#####", ".....", "....."]),
    ('%', ["##...", "##..#", "...#.", "..#..", ".#...", "#..##", "...##"]),
];
/// Drawn for characters the font lacks.
const MISSING: [&str; 7] = [
    "#####", "#...#", "#...#", "#...#", "#...#", "#...#", "#####",
];

struct Canvas {
    px: Vec<u8>,
}

impl Canvas {
    fn new() -> Self {
        Self {
            px: vec![255; W * H * 3],
        }
    }

    fn set(&mut self, x: i64, y: i64, c: Rgb) {
        if (0..W as i64).contains(&x) && (0..H as i64).contains(&y) {
            let i = (y as usize * W + x as usize) * 3;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }

    fn rect(&mut self, x0: usize, y0: usize, x1: usize, y1: usize, c: Rgb) {
        for y in y0..=y1 {
            for x in x0..=x1 {
                self.set(x as i64, y as i64, c);
            }
        }
    }

    /// Bresenham line, `width` pixels thick (a square brush).
    fn line(&mut self, a: (f64, f64), b: (f64, f64), width: i64, c: Rgb) {
        let (mut x0, mut y0) = (a.0.round() as i64, a.1.round() as i64);
        let (x1, y1) = (b.0.round() as i64, b.1.round() as i64);
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let mut err = dx + dy;
        let r0 = -(width - 1) / 2;
        loop {
            for oy in r0..r0 + width {
                for ox in r0..r0 + width {
                    self.set(x0 + ox, y0 + oy, c);
                }
            }
            if x0 == x1 && y0 == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x0 += sx;
            }
            if e2 <= dx {
                err += dx;
                y0 += sy;
            }
        }
    }

    /// Text with its top-left corner at `(x, y)`.
    fn text(&mut self, x: usize, y: usize, s: &str, c: Rgb) {
        for (k, ch) in s.chars().enumerate() {
            let up = ch.to_ascii_uppercase();
            let glyph = FONT
                .iter()
                .find(|(g, _)| *g == up)
                .map_or(&MISSING, |(_, rows)| rows);
            let gx = x + k * ADVANCE;
            for (r, row) in glyph.iter().enumerate() {
                for (col, bit) in row.bytes().enumerate() {
                    if bit == b'#' {
                        self.rect(
                            gx + col * S,
                            y + r * S,
                            gx + col * S + S - 1,
                            y + r * S + S - 1,
                            c,
                        );
                    }
                }
            }
        }
    }
}

fn text_width(s: &str) -> usize {
    s.chars().count() * ADVANCE
}

/// Axes of a [`write_line_plot`]: labels and the data ranges mapped onto the plot area.
#[derive(Clone, Debug, PartialEq)]
pub struct Axes<'a> {
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub x_range: (f64, f64),
    pub y_range: (f64, f64),
    /// Legend in the top-right corner (falling curves) instead of the bottom-right (PCK).
    pub legend_top: bool,
}

impl Axes<'_> {
    /// Ranges covering every finite point of `curves` (y from 0 unless negative values exist).
    pub fn fit<'a>(
        x_label: &'a str,
        y_label: &'a str,
        curves: &[(&str, &[f64], &[f64])],
    ) -> Axes<'a> {
        let span = |xs: bool| {
            curves
                .iter()
                .flat_map(|c| if xs { c.1 } else { c.2 }.iter().copied())
                .filter(|v| v.is_finite())
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
                    (lo.min(v), hi.max(v))
                })
        };
        let (x0, x1) = span(true);
        let (y0, y1) = span(false);
        let fix = |(lo, hi): (f64, f64), from_zero: bool| {
            let lo = if from_zero && lo >= 0.0 { 0.0 } else { lo };
            if !(lo.is_finite() && hi.is_finite()) {
                (0.0, 1.0)
            } else if hi > lo {
                (lo, hi)
            } else {
                (lo, lo + 1.0)
            }
        };
        Axes {
            x_label,
            y_label,
            x_range: fix((x0, x1), false),
            y_range: fix((y0, y1), true),
            legend_top: true,
        }
    }
}

/// Tick label with as many decimals as the axis span needs.
fn tick_label(v: f64, span: f64) -> String {
    let decimals = if span >= 50.0 {
        0
    } else if span >= 5.0 {
        1
    } else {
        2
    };
    format!("{v:.decimals$}")
}

/// Writes an 800x600 RGB PNG of PCK curves: x = geodesic error threshold (0 to the largest
/// threshold, 0.20 for the reference's), y = PCK from 0 to 1, one coloured line per curve and a
/// legend with the labels (drawn in uppercase). Each curve is `(label, thresholds, pck)` with
/// equal lengths; non-finite points are skipped.
pub fn write_pck_plot(path: &Path, curves: &[(&str, &[f64], &[f64])]) -> Result<(), EvalError> {
    let x_max = curves
        .iter()
        .flat_map(|(_, t, _)| t.iter().copied())
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max);
    let x_max = if x_max > 0.0 { x_max } else { 0.20 };
    let axes = Axes {
        x_label: "geodesic error",
        y_label: "PCK",
        x_range: (0.0, x_max),
        y_range: (0.0, 1.0),
        legend_top: false,
    };
    write_line_plot(path, &axes, curves)
}

/// Line plot of `curves` (`(label, x, y)`, one colour each) as an 800 x 600 PNG.
pub fn write_line_plot(
    path: &Path,
    axes: &Axes<'_>,
    curves: &[(&str, &[f64], &[f64])],
) -> Result<(), EvalError> {
    for (label, t, p) in curves {
        if t.len() != p.len() {
            return Err(EvalError::InvalidInput(format!(
                "curve {label}: {} x values but {} y values",
                t.len(),
                p.len()
            )));
        }
    }
    let ((x0, x1), (y0, y1)) = (axes.x_range, axes.y_range);
    let to_px = |x: f64, y: f64| {
        let u = (x - x0) / (x1 - x0);
        let v = ((y - y0) / (y1 - y0)).clamp(0.0, 1.0);
        (
            PL as f64 + u * (PR - PL) as f64,
            PB as f64 - v * (PB - PT) as f64,
        )
    };
    let mut c = Canvas::new();

    // Grid, ticks and tick labels: 5 x intervals, 5 y intervals.
    for i in 0..=5 {
        let xv = x0 + (x1 - x0) * i as f64 / 5.0;
        let yv = y0 + (y1 - y0) * i as f64 / 5.0;
        let (gx, _) = to_px(xv, y0);
        let gx = gx.round() as usize;
        c.line((gx as f64, PT as f64), (gx as f64, PB as f64), 1, GRID);
        c.line(
            (gx as f64, PB as f64),
            (gx as f64, PB as f64 + 6.0),
            2,
            BLACK,
        );
        let label = tick_label(xv, x1 - x0);
        c.text(
            gx.saturating_sub(text_width(&label) / 2),
            PB + 12,
            &label,
            BLACK,
        );

        let (_, gy) = to_px(x0, yv);
        let gy = gy.round() as usize;
        c.line((PL as f64, gy as f64), (PR as f64, gy as f64), 1, GRID);
        c.line(
            (PL as f64 - 6.0, gy as f64),
            (PL as f64, gy as f64),
            2,
            BLACK,
        );
        let label = tick_label(yv, y1 - y0);
        c.text(
            PL - 12 - text_width(&label),
            gy.saturating_sub(7),
            &label,
            BLACK,
        );
    }
    // Axes.
    c.line((PL as f64, PT as f64), (PL as f64, PB as f64), 2, BLACK);
    c.line((PL as f64, PB as f64), (PR as f64, PB as f64), 2, BLACK);
    // Axis labels.
    let xl = axes.x_label;
    c.text((PL + PR) / 2 - text_width(xl) / 2, PB + 40, xl, BLACK);
    c.text(
        PL.saturating_sub(12 + text_width(axes.y_label)).max(4),
        PT - 30,
        axes.y_label,
        BLACK,
    );

    // Curves.
    for (k, (_, t, p)) in curves.iter().enumerate() {
        let colour = PALETTE[k % PALETTE.len()];
        let pts: Vec<(f64, f64)> = t
            .iter()
            .zip(p.iter())
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .map(|(&x, &y)| to_px(x, y))
            .collect();
        for w in pts.windows(2) {
            c.line(w[0], w[1], 3, colour);
        }
        if let [only] = pts[..] {
            c.line(only, only, 5, colour);
        }
    }

    // Legend, bottom right inside the plot (PCK curves rise to the top left).
    if !curves.is_empty() {
        let longest = curves
            .iter()
            .map(|(l, _, _)| text_width(l))
            .max()
            .unwrap_or(0);
        let (row_h, swatch) = (22, 30);
        let box_w = 10 + swatch + 8 + longest + 10;
        let box_h = 8 + row_h * curves.len();
        let x0 = PR.saturating_sub(box_w + 10);
        let y0 = if axes.legend_top {
            PT + 10
        } else {
            PB.saturating_sub(box_h + 10)
        };
        c.rect(x0, y0, x0 + box_w, y0 + box_h, WHITE);
        c.line(
            (x0 as f64, y0 as f64),
            ((x0 + box_w) as f64, y0 as f64),
            1,
            BLACK,
        );
        c.line(
            (x0 as f64, (y0 + box_h) as f64),
            ((x0 + box_w) as f64, (y0 + box_h) as f64),
            1,
            BLACK,
        );
        c.line(
            (x0 as f64, y0 as f64),
            (x0 as f64, (y0 + box_h) as f64),
            1,
            BLACK,
        );
        c.line(
            ((x0 + box_w) as f64, y0 as f64),
            ((x0 + box_w) as f64, (y0 + box_h) as f64),
            1,
            BLACK,
        );
        for (k, (label, _, _)) in curves.iter().enumerate() {
            let colour = PALETTE[k % PALETTE.len()];
            let y = y0 + 8 + k * row_h;
            let ly = (y + 7) as f64;
            c.line(
                ((x0 + 10) as f64, ly),
                ((x0 + 10 + swatch) as f64, ly),
                3,
                colour,
            );
            c.text(x0 + 10 + swatch + 8, y, label, BLACK);
        }
    }

    let file = File::create(path).map_err(|e| EvalError::io(path, e))?;
    let mut enc = png::Encoder::new(BufWriter::new(file), W as u32, H as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc.write_header().map_err(|e| EvalError::io(path, e))?;
    writer
        .write_image_data(&c.px)
        .map_err(|e| EvalError::io(path, e))?;
    writer.finish().map_err(|e| EvalError::io(path, e))
}
