//! The figures and the report of `failrag-agent eval`, after the paper's: accuracy against sampling rate per metric
//! (its Fig. 4), the cosine distances of each operation × rate over references and held-out instances on one shared
//! colour scale (Fig. 6), and mean distance against accuracy with a least-squares line (Fig. 7); the anomaly alarm's
//! ROC per operation with the vote's operating point marked; and `report.html`,
//! one self-contained page (the PNGs inlined) with the tables.

use crate::analysis::{cosine_matrix, draw_heatmap_scaled, plot_err, register_font, render_png, Separability};
use crate::eval::alarms::AlarmSummary;
use crate::eval::{Accuracy, EvalRun, Scores};
use anyhow::{Context, Result};
use base64::Engine;
use failrag_index::Metric;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// One (operation, rate) group of windows: its mean pairwise cosine distance, and top-1 accuracy (cosine, smallest k).
#[derive(Debug, Clone, serde::Serialize)]
pub struct SetPoint {
    pub operation: String,
    pub rate_hz: f32,
    pub mean_distance: f32,
    pub top1: Accuracy,
}

/// The distance matrix of one operation × rate, in the order of `analysis::separability` (scenario, role, instance).
fn distance_matrix(run: &EvalRun, operation: &str, rate_hz: f32) -> Separability {
    let mut rows: Vec<(String, String, &Vec<f32>)> = run
        .windows
        .iter()
        .filter(|w| w.record.operation == operation && w.record.rate_hz == rate_hz)
        .map(|w| {
            let role = if w.is_reference { "ref" } else { "held" };
            (w.record.scenario.clone(), format!("{role}/{}", w.record.instance), &w.vector)
        })
        .collect();
    rows.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.cmp(&b.1)));
    let vectors: Vec<&Vec<f32>> = rows.iter().map(|r| r.2).collect();
    let (distances, mean_distance) = cosine_matrix(&vectors);
    let n = rows.len();
    let mut scenarios: Vec<String> = rows.iter().map(|r| r.0.clone()).collect();
    scenarios.dedup();
    Separability {
        operation: operation.to_string(),
        entries: (0..n).collect(),
        labels: rows.iter().map(|r| format!("{}/{}", r.0, r.1)).collect(),
        scenarios,
        distances,
        mean_distance,
        confusions: Vec::new(),
    }
}

/// Least squares `y = a + b x` and Pearson's r; `None` with fewer than two distinct x.
pub fn least_squares(points: &[(f64, f64)]) -> Option<(f64, f64, f64)> {
    let n = points.len() as f64;
    if points.len() < 2 {
        return None;
    }
    let (mx, my) = (points.iter().map(|p| p.0).sum::<f64>() / n, points.iter().map(|p| p.1).sum::<f64>() / n);
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let syy: f64 = points.iter().map(|p| (p.1 - my).powi(2)).sum();
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    if sxx <= 0.0 {
        return None;
    }
    let b = sxy / sxx;
    let r = if syy > 0.0 { sxy / (sxx * syy).sqrt() } else { 0.0 };
    Some((my - b * mx, b, r))
}

/// The x-axis labels of a chart whose categories sit at 0, 1, 2, …: `names[i]` at i, nothing between.
fn category_label(names: &[String]) -> impl Fn(&f64) -> String + '_ {
    move |x: &f64| {
        let i = x.round();
        if (x - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < names.len() {
            names[i as usize].clone()
        } else {
            String::new()
        }
    }
}

/// Fig. 4 of one operation: top-1 accuracy against rate, one line per metric, with 95 % intervals.
fn draw_accuracy_vs_rate(
    operation: &str,
    lines: &[(String, Vec<(f32, Accuracy)>)],
    title: &str,
    out: &Path,
) -> Result<()> {
    use plotters::prelude::*;
    let rates: Vec<f32> = {
        let mut r: Vec<f32> = lines.iter().flat_map(|l| l.1.iter().map(|p| p.0)).collect();
        r.sort_by(f32::total_cmp);
        r.dedup();
        r
    };
    let (w, h) = (900u32, 440u32);
    let text = register_font();
    render_png(w, h, out, |root| {
        let x_max = rates.len().max(1) as f64 - 0.5;
        let mut builder = ChartBuilder::on(root);
        builder.margin(20);
        if text {
            builder
                .caption(format!("{title}: {operation}"), ("sans-serif", 16))
                .x_label_area_size(40)
                .y_label_area_size(50);
        }
        let mut chart = builder.build_cartesian_2d(-0.5f64..x_max, 0f64..1.05f64).map_err(plot_err)?;
        if text {
            let names: Vec<String> = rates.iter().map(|r| format!("{r} Hz")).collect();
            let rate_label = category_label(&names);
            chart
                .configure_mesh()
                .x_labels(rates.len().max(1) * 2 + 1)
                .x_label_formatter(&rate_label)
                .y_desc("top-1 scenario accuracy")
                .x_desc("sampling rate")
                .draw()
                .map_err(plot_err)?;
        }
        let colours = [RGBColor(31, 119, 180), RGBColor(214, 39, 40), RGBColor(44, 160, 44)];
        for (li, (metric, points)) in lines.iter().enumerate() {
            let colour = colours[li % colours.len()];
            // Side by side, so that equal accuracies of the metrics stay visible.
            let shift = (li as f64 - 1.0) * 0.08;
            let xy: Vec<(f64, f64)> = points
                .iter()
                .filter_map(|(rate, a)| rates.iter().position(|r| r == rate).map(|i| (i as f64 + shift, a.accuracy)))
                .collect();
            let series = chart
                .draw_series(std::iter::once(PathElement::new(xy.clone(), colour.stroke_width(2))))
                .map_err(plot_err)?;
            if text {
                series
                    .label(metric.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
            }
            chart.draw_series(xy.iter().map(|&p| Circle::new(p, 4, colour.filled()))).map_err(plot_err)?;
            for ((_, a), (x, _)) in points.iter().zip(&xy) {
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        vec![(*x, a.ci95_low), (*x, a.ci95_high)],
                        colour.stroke_width(1),
                    )))
                    .map_err(plot_err)?;
            }
        }
        if text {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(plot_err)?;
        }
        Ok(())
    })
}

/// Fig. 7: mean cosine distance of each operation × rate against its top-1 accuracy, with the least-squares line.
fn draw_distance_vs_accuracy(points: &[SetPoint], title: &str, out: &Path) -> Result<Option<(f64, f64, f64)>> {
    use plotters::prelude::*;
    let xy: Vec<(f64, f64)> = points.iter().map(|p| (p.mean_distance as f64, p.top1.accuracy)).collect();
    let fit = least_squares(&xy);
    let x_max = xy.iter().map(|p| p.0).fold(1e-6, f64::max) * 1.1;
    let (w, h) = (900u32, 440u32);
    let text = register_font();
    render_png(w, h, out, |root| {
        let mut builder = ChartBuilder::on(root);
        builder.margin(20);
        if text {
            let r = fit.map(|f| format!(", r = {:.2}", f.2)).unwrap_or_default();
            builder.caption(format!("{title}{r}"), ("sans-serif", 14)).x_label_area_size(40).y_label_area_size(50);
        }
        let mut chart = builder.build_cartesian_2d(0f64..x_max, 0f64..1.05f64).map_err(plot_err)?;
        if text {
            chart
                .configure_mesh()
                .x_desc("mean cosine distance (operation x rate)")
                .y_desc("top-1 accuracy")
                .draw()
                .map_err(plot_err)?;
        }
        chart.draw_series(xy.iter().map(|&p| Circle::new(p, 5, BLUE.filled()))).map_err(plot_err)?;
        if let Some((a, b, _)) = fit {
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![(0.0, a), (x_max, a + b * x_max)],
                    RED.stroke_width(2),
                )))
                .map_err(plot_err)?;
        }
        Ok(())
    })?;
    Ok(fit)
}

/// The alarm's ROC: per operation (and over all), recall of failures against the false-alarm rate on normal windows
/// as the score's threshold moves; a filled dot marks where the agent's vote stands.
fn draw_alarm_roc(curves: &[&AlarmSummary], title: &str, out: &Path) -> Result<()> {
    use plotters::prelude::*;
    let (w, h) = (900u32, 600u32);
    let text = register_font();
    render_png(w, h, out, |root| {
        let mut builder = ChartBuilder::on(root);
        builder.margin(20);
        if text {
            builder.caption(title, ("sans-serif", 14)).x_label_area_size(40).y_label_area_size(50);
        }
        let mut chart = builder.build_cartesian_2d(0f64..1.0f64, 0f64..1.02f64).map_err(plot_err)?;
        if text {
            chart
                .configure_mesh()
                .x_desc("false-alarm rate (normal windows alarmed)")
                .y_desc("recall (failures alarmed)")
                .draw()
                .map_err(plot_err)?;
        }
        chart
            .draw_series(std::iter::once(PathElement::new(vec![(0.0, 0.0), (1.0, 1.0)], BLACK.mix(0.3))))
            .map_err(plot_err)?;
        for (i, a) in curves.iter().enumerate() {
            let colour = Palette99::pick(i).to_rgba();
            let line: Vec<(f64, f64)> = a.figures.curve.iter().map(|p| (p.false_alarm_rate, p.recall)).collect();
            let auc = if a.figures.auc.is_finite() { format!(", AUC {:.2}", a.figures.auc) } else { String::new() };
            let series =
                chart.draw_series(std::iter::once(PathElement::new(line, colour.stroke_width(2)))).map_err(plot_err)?;
            if text {
                series
                    .label(format!("{}{auc}", a.operation))
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
            }
            let vote = (a.figures.false_alarm_rate.accuracy, a.figures.recall.accuracy);
            chart.draw_series(std::iter::once(Circle::new(vote, 6, colour.filled()))).map_err(plot_err)?;
        }
        if text {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::LowerRight)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(plot_err)?;
        }
        Ok(())
    })
}

/// Fig. 5: per operation and failure object, status accuracy of plain VLM and VLM-RAG side by side, with intervals.
fn draw_vlm_comparison(v: &crate::eval::vlm::VlmSummary, title: &str, out: &Path) -> Result<()> {
    use plotters::prelude::*;
    let groups: Vec<(String, Accuracy, Accuracy)> = v
        .operations
        .iter()
        .flat_map(|o| {
            o.plain.status.iter().filter_map(move |(object, plain)| {
                o.rag.status.get(object).map(|rag| (format!("{}/{object}", o.operation), *plain, *rag))
            })
        })
        .collect();
    let (w, h) = (900u32, 460u32);
    let text = register_font();
    render_png(w, h, out, |root| {
        let mut builder = ChartBuilder::on(root);
        builder.margin(20);
        if text {
            builder.caption(title, ("sans-serif", 14)).x_label_area_size(50).y_label_area_size(50);
        }
        let n = groups.len().max(1) as f64;
        let mut chart = builder.build_cartesian_2d(-0.5f64..n - 0.5, 0f64..1.05f64).map_err(plot_err)?;
        if text {
            let names: Vec<String> = groups.iter().map(|g| g.0.clone()).collect();
            let label = category_label(&names);
            chart
                .configure_mesh()
                .x_labels(groups.len().max(1) * 2 + 1)
                .x_label_formatter(&label)
                .y_desc("status accuracy")
                .draw()
                .map_err(plot_err)?;
        }
        let plain_colour = RGBColor(150, 150, 150);
        let rag_colour = RGBColor(31, 119, 180);
        for (i, (_, plain, rag)) in groups.iter().enumerate() {
            for (a, colour, x0) in [(plain, plain_colour, i as f64 - 0.35), (rag, rag_colour, i as f64 + 0.02)] {
                chart
                    .draw_series(std::iter::once(Rectangle::new([(x0, 0.0), (x0 + 0.33, a.accuracy)], colour.filled())))
                    .map_err(plot_err)?;
                let xm = x0 + 0.165;
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        vec![(xm, a.ci95_low), (xm, a.ci95_high)],
                        BLACK.stroke_width(1),
                    )))
                    .map_err(plot_err)?;
            }
        }
        if text {
            let style = ("sans-serif", 13).into_font();
            root.draw(&Rectangle::new([(w as i32 - 220, 40), (w as i32 - 205, 52)], plain_colour.filled()))
                .map_err(plot_err)?;
            root.draw(&Text::new("plain VLM", (w as i32 - 200, 40), style.clone())).map_err(plot_err)?;
            root.draw(&Rectangle::new([(w as i32 - 220, 60), (w as i32 - 205, 72)], rag_colour.filled()))
                .map_err(plot_err)?;
            root.draw(&Text::new("VLM-RAG", (w as i32 - 200, 60), style)).map_err(plot_err)?;
        }
        Ok(())
    })
}

/// What the report wrote.
pub struct Report {
    pub figures: Vec<PathBuf>,
    pub html: PathBuf,
    pub points: Vec<SetPoint>,
    pub fit: Option<(f64, f64, f64)>,
}

fn pct(a: &Accuracy) -> String {
    format!("{:.1} % [{:.1}, {:.1}] ({}/{})", 100.0 * a.accuracy, 100.0 * a.ci95_low, 100.0 * a.ci95_high, a.hits, a.n)
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// Draws the figures into `out/figures/` and writes `out/report.html`. `untrained` names the model so in every title.
pub fn write(
    run: &EvalRun,
    vlm: Option<&crate::eval::vlm::VlmSummary>,
    model_name: &str,
    untrained: bool,
    out: &Path,
) -> Result<Report> {
    let dir = out.join("figures");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let model_label =
        if untrained { format!("{model_name} (UNTRAINED: a baseline, not CLIP)") } else { model_name.to_string() };
    let mut figures = Vec::new();
    let k_min = run.summary.operations.iter().map(|o| o.k).min().unwrap_or(1);
    let ops: Vec<String> = {
        let mut v: Vec<String> = run.summary.operations.iter().map(|o| o.operation.clone()).collect();
        v.sort();
        v.dedup();
        v
    };
    // Fig. 4: top-1 per rate and metric (top-1 does not depend on k; the smallest k's rows are used).
    for op in &ops {
        let lines: Vec<(String, Vec<(f32, Accuracy)>)> = run
            .summary
            .operations
            .iter()
            .filter(|o| &o.operation == op && o.k == k_min)
            .map(|o| (label(o), o.per_rate.iter().map(|(r, s)| (*r, s.top1_scenario)).collect()))
            .collect();
        let path = dir.join(format!("accuracy-vs-rate-{op}.png"));
        draw_accuracy_vs_rate(op, &lines, &format!("top-1 accuracy vs rate, {model_label}"), &path)?;
        figures.push(path);
    }
    // Fig. 6: one heatmap per operation × rate on one colour scale.
    let mut matrices = Vec::new();
    let mut sets: Vec<(String, f32)> =
        run.windows.iter().map(|w| (w.record.operation.clone(), w.record.rate_hz)).collect();
    sets.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
    sets.dedup();
    for (op, rate) in &sets {
        matrices.push((op.clone(), *rate, distance_matrix(run, op, *rate)));
    }
    let shared_max = matrices.iter().flat_map(|m| m.2.distances.iter().copied()).fold(f32::MIN_POSITIVE, f32::max);
    for (op, rate, m) in &matrices {
        let path = dir.join(format!("distances-{op}-{rate}hz.png"));
        let marker = if untrained { ", UNTRAINED model" } else { "" };
        draw_heatmap_scaled(m, shared_max, &format!("{op} at {rate} Hz, cosine distance{marker}"), &path)?;
        figures.push(path);
    }
    // Fig. 7: mean distance vs top-1 accuracy (cosine, smallest k).
    let cosine = Metric::Cosine.name();
    let points: Vec<SetPoint> = matrices
        .iter()
        .filter_map(|(op, rate, m)| {
            let first_mode = run.summary.operations.first().map(|o| o.mode.as_str()).unwrap_or("composite");
            let o = run
                .summary
                .operations
                .iter()
                .find(|o| &o.operation == op && o.mode == first_mode && o.metric == cosine && o.k == k_min)?;
            let (_, s) = o.per_rate.iter().find(|(r, _)| r == rate)?;
            Some(SetPoint {
                operation: op.clone(),
                rate_hz: *rate,
                mean_distance: m.mean_distance,
                top1: s.top1_scenario,
            })
        })
        .collect();
    // The alarm's ROC per operation, at the first mode, cosine and the smallest k, with the vote's operating point.
    let first_mode = run.summary.operations.first().map(|o| o.mode.clone()).unwrap_or_else(|| "composite".into());
    let curves: Vec<&AlarmSummary> = run
        .summary
        .alarms
        .iter()
        .filter(|a| a.mode == first_mode && a.metric == Metric::Cosine.name() && a.k == k_min)
        .collect();
    if !curves.is_empty() {
        let path = dir.join("alarm-roc.png");
        let title = format!("Anomaly alarm, {first_mode} cosine k={k_min}: recall vs false alarms, {model_label}");
        draw_alarm_roc(&curves, &title, &path)?;
        figures.push(path);
    }
    let fit_path = dir.join("distance-vs-accuracy.png");
    let fit = draw_distance_vs_accuracy(&points, &format!("Mean distance vs accuracy, {model_label}"), &fit_path)?;
    figures.push(fit_path);
    if let Some(v) = vlm {
        let path = dir.join("vlm-vs-vlm-rag.png");
        let title = format!("Plain VLM vs VLM-RAG ({}, k = {}), retrieval by {model_label}", v.model, v.k);
        draw_vlm_comparison(v, &title, &path)?;
        figures.push(path);
    }

    let html = out.join("report.html");
    std::fs::write(&html, render_html(run, vlm, &model_label, untrained, &figures, &points, fit)?)
        .with_context(|| format!("writing {}", html.display()))?;
    Ok(Report { figures, html, points, fit })
}

/// What the report says about the vectors it ranked.
fn embeddings_sentence(embeddings: &str) -> &'static str {
    if embeddings == failrag_index::Embeddings::Raw.name() {
        "embeddings <b>raw</b> (the encoder's output, unscaled): cosine, L2 and dot rank differently, as in the paper"
    } else {
        "embeddings <b>unit</b> (scaled to length 1, the agent's default): cosine, L2 and dot rank alike (L2² = 2 − 2·cos), \
         so their rows agree by construction; run with <code>--embeddings raw</code> to compare the metrics"
    }
}

/// The name of a summary's retrieval: its metric, preceded by its mode when that is not the paper's composite.
fn label(o: &crate::eval::OperationSummary) -> String {
    if o.mode == "composite" {
        o.metric.clone()
    } else {
        format!("{} {}", o.mode, o.metric)
    }
}

fn scores_row(label: &str, s: &Scores) -> String {
    let status: Vec<String> = s.status.iter().map(|(o, a)| format!("{}: {}", esc(o), pct(a))).collect();
    format!(
        "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
        esc(label),
        pct(&s.top1_scenario),
        pct(&s.vote_scenario),
        status.join("<br>")
    )
}

fn render_html(
    run: &EvalRun,
    vlm: Option<&crate::eval::vlm::VlmSummary>,
    model_label: &str,
    untrained: bool,
    figures: &[PathBuf],
    points: &[SetPoint],
    fit: Option<(f64, f64, f64)>,
) -> Result<String> {
    let s = &run.summary;
    let mut h = String::new();
    let _ = write!(
        h,
        "<!doctype html><html><head><meta charset=\"utf-8\"><title>Fail-RAG evaluation</title><style>\
         body{{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}}table{{border-collapse:collapse;margin:1em 0}}\
         td,th{{border:1px solid #bbb;padding:4px 8px;text-align:left;vertical-align:top}}th{{background:#eee}}\
         .warn{{background:#fee;border:2px solid #c00;padding:1em}}img{{max-width:100%;border:1px solid #ddd;margin:4px 0}}</style></head><body>"
    );
    let _ = write!(h, "<h1>Fail-RAG evaluation: {}</h1>", esc(model_label));
    if untrained {
        let _ = write!(
            h,
            "<p class=\"warn\">The model's file says it is <b>untrained</b> (random weights). These figures are a \
             baseline of what retrieval does with an encoder that knows nothing; they say nothing about CLIP.</p>"
        );
    }
    let _ = write!(
        h,
        "<p>Model SHA-256 <code>{}</code>. {} held-out instances retrieved against {} references; {}. Every accuracy \
         is given with its 95&nbsp;% Wilson interval and hits/n.</p>",
        esc(&s.model_sha256),
        s.held_out,
        s.references,
        embeddings_sentence(s.embeddings)
    );
    let n_per_rate: Vec<String> =
        s.frames_per_window.iter().map(|(op, rate, n)| format!("{} at {rate} Hz: N = {n}", esc(op))).collect();
    if !n_per_rate.is_empty() {
        let _ = write!(h, "<p>Frames per window: {}.</p>", n_per_rate.join("; "));
    }
    if !s.skipped.is_empty() {
        let _ = write!(h, "<p>Skipped sets:</p><ul>");
        for k in &s.skipped {
            let _ =
                write!(h, "<li>{}/{}/{} Hz: {}</li>", esc(&k.operation), esc(&k.scenario), k.rate_hz, esc(&k.reason));
        }
        let _ = write!(h, "</ul>");
    }
    if !s.recommended_modes.is_empty() {
        let _ = write!(h, "<h2>Recommended retrieval mode</h2><p>Per operation, the mode whose vote accuracy (best metric, smallest k) has the highest lower 95&nbsp;% bound: set it as <code>retrieval</code> of the operation.</p><ul>");
        for (op, mode, low) in &s.recommended_modes {
            let _ = write!(h, "<li>{}: <b>{}</b> (at least {:.1} %)</li>", esc(op), esc(mode), 100.0 * low);
        }
        let _ = write!(h, "</ul>");
    }
    let _ = write!(h, "<h2>Macro averages over operations</h2><table><tr><th>mode</th><th>metric</th><th>k</th><th>top-1</th><th>vote</th><th>status (mean over objects)</th></tr>");
    for m in &s.macro_averages {
        let _ = write!(
            h,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{:.1} %</td><td>{:.1} %</td><td>{:.1} %</td></tr>",
            esc(&m.mode),
            esc(&m.metric),
            m.k,
            100.0 * m.top1_scenario,
            100.0 * m.vote_scenario,
            100.0 * m.status
        );
    }
    let _ = write!(h, "</table>");
    let mut by_op: BTreeMap<&str, Vec<&crate::eval::OperationSummary>> = BTreeMap::new();
    for o in &s.operations {
        by_op.entry(o.operation.as_str()).or_default().push(o);
    }
    for (op, summaries) in by_op {
        let _ = write!(h, "<h2>Operation {}</h2><table><tr><th>metric, k, rate</th><th>top-1 scenario</th><th>vote scenario</th><th>status per object</th></tr>", esc(op));
        for o in &summaries {
            h.push_str(&scores_row(&format!("{} k={} all rates", label(o), o.k), &o.all_rates));
            for (rate, sc) in &o.per_rate {
                h.push_str(&scores_row(&format!("{} k={} {rate} Hz", label(o), o.k), sc));
            }
        }
        let _ = write!(h, "</table>");
        if let Some(o) = summaries.first() {
            let predicted: std::collections::BTreeSet<&String> = o.confusion.values().flat_map(|m| m.keys()).collect();
            let _ = write!(
                h,
                "<p>Confusion of the vote ({} k={}; rows: true scenario, columns: voted)</p><table><tr><th></th>",
                esc(&o.metric),
                o.k
            );
            for p in &predicted {
                let _ = write!(h, "<th>{}</th>", esc(if p.is_empty() { "(none)" } else { p }));
            }
            let _ = write!(h, "</tr>");
            for (truth, row) in &o.confusion {
                let _ = write!(h, "<tr><th>{}</th>", esc(truth));
                for p in &predicted {
                    let _ = write!(h, "<td>{}</td>", row.get(*p).copied().unwrap_or(0));
                }
                let _ = write!(h, "</tr>");
            }
            let _ = write!(h, "</table>");
        }
    }
    if !s.alarms.is_empty() {
        let _ = write!(
            h,
            "<h2>The anomaly alarm</h2><p>The verdict's overall status as a detector of failed operations: a window \
             alarms when it is not <code>normal</code> (anomalous or unknown), and is a failure when its ground truth \
             is anomalous. False alarms per hour: the false-alarm rate times the windows an hour at the operation's \
             rates (a window every N / rate seconds). AUC: area under recall against false-alarm rate as the score \
             <code>d_normal − d_anomalous</code> (nearest normal minus nearest anomalous reference) moves past a \
             threshold; the figure marks the vote's own point.</p><table><tr><th>operation</th><th>mode, metric, k</th>\
             <th>failures caught (recall)</th><th>false-alarm rate</th><th>false alarms per hour</th><th>precision</th>\
             <th>AUC</th></tr>"
        );
        for a in &s.alarms {
            let f = &a.figures;
            let _ = write!(
                h,
                "<tr><td>{}</td><td>{} {} k={}</td><td>{}</td><td>{}</td><td>{:.1} [{:.1}, {:.1}]</td><td>{}</td><td>{}</td></tr>",
                esc(&a.operation),
                esc(&a.mode),
                esc(&a.metric),
                a.k,
                pct(&f.recall),
                pct(&f.false_alarm_rate),
                f.false_alarms_per_hour.per_hour,
                f.false_alarms_per_hour.ci95_low,
                f.false_alarms_per_hour.ci95_high,
                pct(&f.precision),
                if f.auc.is_finite() { format!("{:.3}", f.auc) } else { "–".into() }
            );
        }
        let _ = write!(h, "</table>");
    }
    if !s.novelty.is_empty() {
        let _ = write!(
            h,
            "<h2>Failures never seen before</h2><p>Each anomalous scenario in turn taken out of the memory, its held-out \
             windows retrieved against what is left (smallest k): <b>flagged</b> when the nearest reference is farther \
             than the open-set threshold (the largest distance from a reference to the nearest other of its own \
             scenario, from the references alone), <b>misnamed</b> when called a known failure, <b>called normal</b> \
             when missed. The last column: normal windows the threshold flags against the whole memory.</p><table>\
             <tr><th>operation</th><th>left out</th><th>mode, metric</th><th>flagged</th><th>misnamed</th>\
             <th>called normal</th><th>normal windows flagged</th></tr>"
        );
        for n in &s.novelty {
            let _ = write!(
                h,
                "<tr><td>{}</td><td>{}</td><td>{} {}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                esc(&n.operation),
                esc(&n.scenario),
                esc(&n.mode),
                esc(&n.metric),
                pct(&n.flagged),
                pct(&n.misnamed),
                pct(&n.called_normal),
                pct(&n.normal_flagged)
            );
        }
        let _ = write!(h, "</table>");
    }
    let _ = write!(h, "<h2>Mean distance and accuracy</h2><table><tr><th>operation</th><th>rate</th><th>mean cosine distance</th><th>top-1 (cosine)</th></tr>");
    for p in points {
        let _ = write!(
            h,
            "<tr><td>{}</td><td>{} Hz</td><td>{:.5}</td><td>{}</td></tr>",
            esc(&p.operation),
            p.rate_hz,
            p.mean_distance,
            pct(&p.top1)
        );
    }
    let _ = write!(h, "</table>");
    if let Some((a, b, r)) = fit {
        let _ = write!(h, "<p>Least squares: accuracy = {a:.3} + {b:.3} × distance, r = {r:.3}.</p>");
    }
    if let Some(v) = vlm {
        let _ = write!(
            h,
            "<h2>Plain VLM vs VLM-RAG ({}, {} references)</h2><p>{} requests asked, {} from the cache; a failed or invalid \
             answer counts as wrong ({} of them).</p><table><tr><th>operation</th><th>object</th><th>plain VLM status</th>\
             <th>VLM-RAG status</th><th>plain sub-failure</th><th>VLM-RAG sub-failure</th></tr>",
            esc(&v.model),
            v.k,
            v.asked,
            v.from_cache,
            v.failures.len()
        );
        for o in &v.operations {
            for (object, plain) in &o.plain.status {
                let rag = o.rag.status.get(object);
                let (ps, rs) = (o.plain.sub_failure.get(object), o.rag.sub_failure.get(object));
                let _ = write!(
                    h,
                    "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                    esc(&o.operation),
                    esc(object),
                    pct(plain),
                    rag.map(pct).unwrap_or_default(),
                    ps.map(pct).unwrap_or_default(),
                    rs.map(pct).unwrap_or_default()
                );
            }
            let _ = write!(
                h,
                "<tr><th colspan=\"6\">{}: VLM-RAG {:+.1} percentage points over plain VLM (mean status accuracy)</th></tr>",
                esc(&o.operation),
                o.difference_pp
            );
        }
        let _ = write!(h, "</table>");
        for f in &v.failures {
            let _ = write!(h, "<p>failed: {} ({}): {}</p>", esc(&f.instance), f.mode, esc(&f.error));
        }
    }
    let _ = write!(h, "<h2>Figures</h2>");
    for f in figures {
        let bytes = std::fs::read(f).with_context(|| format!("reading {}", f.display()))?;
        let name = f.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let _ = write!(
            h,
            "<p>{}</p><img alt=\"{}\" src=\"data:image/png;base64,{}\">",
            esc(&name),
            esc(&name),
            base64::engine::general_purpose::STANDARD.encode(bytes)
        );
    }
    h.push_str("</body></html>\n");
    Ok(h)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn least_squares_recovers_a_line() {
        let pts = [(0.0, 1.0), (1.0, 3.0), (2.0, 5.0)];
        let (a, b, r) = least_squares(&pts).expect("fit");
        assert!((a - 1.0).abs() < 1e-12 && (b - 2.0).abs() < 1e-12 && (r - 1.0).abs() < 1e-12);
        assert!(least_squares(&[(1.0, 1.0), (1.0, 2.0)]).is_none(), "no spread in x");
        let (_, _, r) = least_squares(&[(0.0, 1.0), (1.0, 0.0), (2.0, -1.0)]).expect("fit");
        assert!((r + 1.0).abs() < 1e-12);
    }

    #[test]
    fn html_is_escaped() {
        assert_eq!(esc("<a & \"b\">"), "&lt;a &amp; &quot;b&quot;&gt;");
    }
}
