//! The paper's embedding analysis (`failrag-agent index separability`): per operation, the matrix of cosine
//! distances between all entries as a PNG heatmap, the mean distance, and the scenarios retrieval will confuse.
//!
//! A confusion is an entry whose nearest other entry (by cosine distance) belongs to another scenario: a live
//! window resembling that entry would be labelled with the wrong scenario. The paper found retrieval quality rises
//! with the mean cosine distance between entries; confusions name the failure modes at risk before deployment.

use anyhow::{Context, Result};
use failrag_index::{Index, Metric};
use std::collections::BTreeMap;
use std::path::Path;

/// The analysis of one operation.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Separability {
    pub operation: String,
    /// Entries in matrix order (sorted by scenario, rate, instance).
    pub entries: Vec<usize>,
    pub labels: Vec<String>,
    pub scenarios: Vec<String>,
    /// Row-major `entries.len()²` cosine distances.
    #[serde(skip)]
    pub distances: Vec<f32>,
    /// Mean over all pairs i ≠ j.
    pub mean_distance: f32,
    /// (scenario, scenario its entries are nearest to, how many of its entries).
    pub confusions: Vec<(String, String, usize)>,
}

/// Computes the analysis for every operation of the index.
pub fn separability(index: &Index) -> Vec<Separability> {
    let records = index.records();
    index
        .meta()
        .operations
        .iter()
        .map(|op| {
            let mut entries: Vec<usize> = (0..records.len()).filter(|&i| records[i].operation == op.name).collect();
            entries.sort_by(|&a, &b| {
                let (ra, rb) = (&records[a], &records[b]);
                ra.scenario
                    .cmp(&rb.scenario)
                    .then(ra.rate_hz.total_cmp(&rb.rate_hz))
                    .then(ra.instance.cmp(&rb.instance))
            });
            let vectors: Vec<Vec<f32>> = entries.iter().map(|&i| index.vector(i).unwrap_or_default()).collect();
            let n = entries.len();
            let (distances, mean_distance) = cosine_matrix(&vectors);
            let scenario_of = |k: usize| records[entries[k]].scenario.clone();
            let mut confused: BTreeMap<(String, String), usize> = BTreeMap::new();
            for i in 0..n {
                let nearest =
                    (0..n).filter(|&j| j != i).min_by(|&a, &b| distances[i * n + a].total_cmp(&distances[i * n + b]));
                if let Some(j) = nearest {
                    if scenario_of(j) != scenario_of(i) {
                        *confused.entry((scenario_of(i), scenario_of(j))).or_default() += 1;
                    }
                }
            }
            let mut scenarios: Vec<String> = entries.iter().map(|&i| records[i].scenario.clone()).collect();
            scenarios.dedup();
            Separability {
                operation: op.name.clone(),
                labels: entries
                    .iter()
                    .map(|&i| format!("{}/{}hz/{}", records[i].scenario, records[i].rate_hz, records[i].instance))
                    .collect(),
                entries,
                scenarios,
                distances,
                mean_distance,
                confusions: confused.into_iter().map(|((a, b), c)| (a, b, c)).collect(),
            }
        })
        .collect()
}

/// The row-major matrix of cosine distances between all `vectors` (0 on the diagonal), and its mean over the pairs
/// i ≠ j (0 with fewer than two vectors).
pub fn cosine_matrix<V: AsRef<[f32]>>(vectors: &[V]) -> (Vec<f32>, f32) {
    let n = vectors.len();
    let mut distances = vec![0f32; n * n];
    for i in 0..n {
        for j in 0..n {
            if i != j {
                distances[i * n + j] = Metric::Cosine.distance(vectors[i].as_ref(), vectors[j].as_ref());
            }
        }
    }
    let pairs = n * n.saturating_sub(1);
    let mean = if pairs == 0 { 0.0 } else { distances.iter().sum::<f32>() / pairs as f32 };
    (distances, mean)
}

/// DejaVu Sans 2.37 (Debian's fonts-dejavu-core), cut down to Latin-1, Greek, punctuation, arrows and maths signs
/// with fontTools' pyftsubset (81 KB; licence in tools/fonts/LICENSE-DejaVu.txt): bundled, so every caption, axis and
/// legend is drawn on any machine, whatever fonts it has.
const BUNDLED_FONT: &[u8] = include_bytes!("../fonts/DejaVuSans-subset.ttf");

/// Registers the bundled font for plot labels; false only if plotters refused it (then plots have no text).
pub(crate) fn register_font() -> bool {
    static DONE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *DONE.get_or_init(|| {
        plotters::style::register_font("sans-serif", plotters::style::FontStyle::Normal, BUNDLED_FONT).is_ok()
    })
}

/// The drawing area [`render_png`] hands its closure.
pub(crate) type Canvas<'a> = plotters::drawing::DrawingArea<
    plotters::backend::BitMapBackend<'a, plotters::backend::RGBPixel>,
    plotters::coord::Shift,
>;

/// Draws a `w` × `h` picture on a white canvas with `draw` and writes it to `out` as PNG.
pub(crate) fn render_png(w: u32, h: u32, out: &Path, draw: impl FnOnce(&Canvas<'_>) -> Result<()>) -> Result<()> {
    use plotters::prelude::*;
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        draw(&root)?;
        root.present().map_err(plot_err)?;
    }
    let img = image::RgbImage::from_raw(w, h, buf).context("plot buffer size")?;
    img.save(out).with_context(|| format!("writing {}", out.display()))
}

/// plotters' errors, as ours.
pub(crate) fn plot_err(e: impl std::fmt::Debug) -> anyhow::Error {
    anyhow::anyhow!("plot: {e:?}")
}

/// Draws the distance matrix of one operation as a PNG heatmap (viridis: dark = similar, yellow = distinct).
pub fn draw_heatmap(s: &Separability, out: &Path) -> Result<()> {
    let max = s.distances.iter().copied().fold(f32::MIN_POSITIVE, f32::max);
    draw_heatmap_scaled(s, max, &format!("{}: cosine distance", s.operation), out)
}

/// [`draw_heatmap`] on a colour scale from 0 to `max` (shared by several heatmaps), titled `title` (the mean and the
/// number of entries are added).
pub fn draw_heatmap_scaled(s: &Separability, max: f32, title: &str, out: &Path) -> Result<()> {
    use plotters::prelude::*;
    let n = s.entries.len().max(1);
    let (cell, margin_left, margin_top, legend) = ((560 / n).clamp(4, 40) as u32, 170u32, 60u32, 90u32);
    let side = cell * n as u32;
    let (w, h) = (margin_left + side + legend, margin_top + side + 20);
    let text = register_font();
    let max = max.max(f32::MIN_POSITIVE);
    render_png(w, h, out, |root| {
        let colour = |v: f32| ViridisRGB::get_color_normalized(v, 0.0, max);
        for i in 0..s.entries.len() {
            for j in 0..s.entries.len() {
                let (x, y) = ((margin_left + j as u32 * cell) as i32, (margin_top + i as u32 * cell) as i32);
                root.draw(&Rectangle::new(
                    [(x, y), (x + cell as i32, y + cell as i32)],
                    colour(s.distances[i * n + j]).filled(),
                ))
                .map_err(plot_err)?;
            }
        }
        // Legend: the colour scale from 0 to the largest distance.
        for k in 0..side {
            let v = max * (1.0 - k as f32 / side as f32);
            let (x, y) = ((margin_left + side + 20) as i32, (margin_top + k) as i32);
            root.draw(&Rectangle::new([(x, y), (x + 20, y + 1)], colour(v).filled())).map_err(plot_err)?;
        }
        if text {
            let style = ("sans-serif", 14).into_font().color(&BLACK);
            root.draw(&Text::new(title.to_string(), (10, 8), style.clone())).map_err(plot_err)?;
            let mean = format!("mean {:.4} over {} entries", s.mean_distance, s.entries.len());
            root.draw(&Text::new(mean, (10, 28), style.clone())).map_err(plot_err)?;
            // One label per scenario band, at the band's first row.
            let mut prev = None;
            for (i, label) in s.labels.iter().enumerate() {
                let scenario = label.split('/').next().unwrap_or("");
                if prev != Some(scenario) {
                    let y = (margin_top + i as u32 * cell) as i32;
                    root.draw(&Text::new(scenario.to_string(), (5, y), style.clone())).map_err(plot_err)?;
                    prev = Some(scenario);
                }
            }
            let small = ("sans-serif", 12).into_font().color(&BLACK);
            let lx = (margin_left + side + 44) as i32;
            root.draw(&Text::new(format!("{max:.3}"), (lx, margin_top as i32), small.clone())).map_err(plot_err)?;
            root.draw(&Text::new("0", (lx, (margin_top + side) as i32 - 12), small)).map_err(plot_err)?;
        }
        Ok(())
    })
}

/// A file name stem for a name read from an index file (an operation's): the file is not trusted, so anything but
/// ASCII letters, digits, `-` and `_` becomes `_` (no `/`, no `..`, no hidden file), cut to 64 bytes; a stem already
/// in `taken` gets `-2`, `-3`, … so two names never write one file.
pub fn file_stem_for(name: &str, taken: &mut std::collections::BTreeSet<String>) -> String {
    let mut stem: String = name
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' })
        .take(64)
        .collect();
    if stem.is_empty() {
        stem.push('_');
    }
    let mut candidate = stem.clone();
    let mut n = 2;
    while !taken.insert(candidate.clone()) {
        candidate = format!("{stem}-{n}");
        n += 1;
    }
    candidate
}

#[cfg(test)]
mod file_stem_tests {
    #[test]
    fn names_from_the_file_never_become_paths() {
        let mut taken = std::collections::BTreeSet::new();
        assert_eq!(super::file_stem_for("pick_place", &mut taken), "pick_place");
        assert_eq!(super::file_stem_for("../../etc/cron.d/x", &mut taken), "______etc_cron_d_x");
        assert_eq!(super::file_stem_for("/abs", &mut taken), "_abs");
        assert_eq!(super::file_stem_for("", &mut taken), "_");
        assert_eq!(super::file_stem_for("pick/place", &mut taken), "pick_place-2", "a collision gets a suffix");
        assert_eq!(super::file_stem_for(&"x".repeat(500), &mut taken).len(), 64);
        assert_eq!(super::file_stem_for("..", &mut taken), "__");
    }
}

#[cfg(test)]
mod font_tests {
    use plotters::prelude::*;

    /// The labels never depend on the machine's fonts: the bundled font registers, and a caption drawn with it puts
    /// dark pixels where it is written (a plot without a usable font would leave that band white).
    #[test]
    fn captions_are_drawn_with_the_bundled_font() {
        assert!(super::register_font(), "the bundled font is refused");
        let dir = tempfile::tempdir().expect("tempdir");
        let out = dir.path().join("caption.png");
        super::render_png(200, 40, &out, |root| {
            root.draw_text("ROC 0.93 ≥ µ±σ", &("sans-serif", 20).into_font().color(&BLACK), (5, 10))
                .map_err(super::plot_err)
        })
        .expect("render");
        let img = image::open(&out).expect("png").to_rgb8();
        let dark = img.pixels().filter(|p| p.0.iter().all(|c| *c < 128)).count();
        assert!(dark > 100, "only {dark} dark pixels: the caption was not drawn");
    }
}
