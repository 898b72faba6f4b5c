//! `eval` on a dataset built here, whose right answers are computable by hand: three scenarios of solid-colour
//! windows, one of which ("lookalike") is held out with the colour of another ("normal"), so that it is retrieved as
//! that other one. The bundled fixture encoder gives identical images identical embeddings and distinct colours
//! distinct ones, which is all this needs.

use failrag_clip::ClipEncoder;
use failrag_index::{Embeddings, Metric, ModelIdentity};
use failrag_method::embedder::Embedder;
use failrag_method::retrieve::RetrievalMode;
use failrag_tools::dataset::Dataset;
use failrag_tools::eval::{self, draw_split, wilson, EvalOptions, Split, SplitSet};
use image::{Rgb, RgbImage};
use std::path::{Path, PathBuf};

fn fixture_model() -> PathBuf {
    PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into()))
        .join("../tests/fixtures/models/clip-vit-tiny-untrained-random-init.onnx")
}

const TEMPLATE: &str = r#"{"payload": {"status": "normal | anomalous | unknown", "sub_failure": "none | dropped | tilted", "reason": ""},
  "overall_operation": {"status": "normal | anomalous | unknown", "sub_failure": "", "reason": ""}}"#;

fn ground_truth(status: &str, sub: &str) -> String {
    format!(
        r#"{{"payload": {{"status": "{status}", "sub_failure": "{sub}", "reason": "r"}},
            "overall_operation": {{"status": "{status}", "sub_failure": "", "reason": "r"}}}}"#
    )
}

/// `pick` at 1 Hz: each scenario has 8 composed instances `i0`..`i7`; `colours(scenario, i)` paints each.
fn make_dataset(root: &Path, colours: impl Fn(&str, usize) -> [u8; 3]) {
    let op = root.join("pick");
    std::fs::create_dir_all(&op).expect("mkdir");
    std::fs::write(op.join("operation.toml"), "frames_per_window = 1\n").expect("write");
    std::fs::write(op.join("template.json"), TEMPLATE).expect("write");
    for (scenario, status, sub) in
        [("normal", "normal", "none"), ("dropped", "anomalous", "dropped"), ("lookalike", "anomalous", "tilted")]
    {
        let dir = op.join(scenario).join("1hz");
        std::fs::create_dir_all(&dir).expect("mkdir");
        std::fs::write(op.join(scenario).join("ground_truth.json"), ground_truth(status, sub)).expect("write");
        for i in 0..8 {
            RgbImage::from_pixel(64, 64, Rgb(colours(scenario, i))).save(dir.join(format!("i{i}.png"))).expect("png");
        }
    }
}

const RED: [u8; 3] = [200, 30, 30];
const BLUE: [u8; 3] = [30, 30, 200];
const GREEN: [u8; 3] = [30, 200, 30];

/// References i0..i4, held out i5..i7, in every set.
fn fixed_split() -> Split {
    let set = |scenario: &str| SplitSet {
        operation: "pick".into(),
        scenario: scenario.into(),
        rate_hz: 1.0,
        references: (0..5).map(|i| format!("i{i}")).collect(),
        held_out: (5..8).map(|i| format!("i{i}")).collect(),
    };
    Split {
        seed: 0,
        references_per_set: 5,
        sets: vec![set("dropped"), set("lookalike"), set("normal")],
        skipped: vec![],
    }
}

fn options(split: Option<PathBuf>) -> EvalOptions {
    EvalOptions {
        references: 5,
        seed: 7,
        split_file: split,
        metrics: vec![Metric::Cosine, Metric::L2, Metric::Dot],
        ks: vec![1, 3],
        unknown_margin: 0.0,
        embeddings: Embeddings::Unit,
        modes: vec![RetrievalMode::Composite],
        frames_weight: 0.5,
        leave_out_scenario: false,
        vote_weighting: Default::default(),
        difference: false,
        alignment: failrag_method::retrieve::LIVE_ALIGNMENT,
        roi: Default::default(),
    }
}

/// The hand-made dataset of the module text with its fixed split written beside it, and the fixture encoder: the
/// lookalike's references are green, its held-out instances red like every normal instance.
fn lookalike_dataset() -> (tempfile::TempDir, Dataset, ClipEncoder, PathBuf) {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    make_dataset(&data, |scenario, i| match (scenario, i) {
        ("normal", _) => RED,
        ("dropped", _) => BLUE,
        (_, 0..=4) => GREEN,
        _ => RED,
    });
    let split_path = tmp.path().join("split.json");
    std::fs::write(&split_path, serde_json::to_vec(&fixed_split()).expect("json")).expect("write");
    let dataset = Dataset::scan(&data).expect("scan");
    let model = ClipEncoder::load(&fixture_model()).expect("model");
    (tmp, dataset, model, split_path)
}

#[test]
fn the_accuracies_intervals_and_rows_are_the_ones_computed_by_hand() {
    let (tmp, dataset, model, split_path) = lookalike_dataset();
    let out = tmp.path().join("out");
    let mut calls = 0;
    let run = eval::run(&dataset, &model, &options(Some(split_path.clone())), &out, |_, _| calls += 1).expect("eval");
    // Identical images are one window to embed: red (normal and the held-out lookalikes), blue, green.
    assert_eq!((run.embedded, run.from_cache, calls), (3, 21, 24));
    assert_eq!((run.summary.held_out, run.summary.references), (9, 15));
    // 9 held-out instances × 3 metrics × 2 values of k.
    assert_eq!(run.results.len(), 54);
    for m in &run.summary.macro_averages {
        assert!((m.top1_scenario - 6.0 / 9.0).abs() < 1e-12, "{m:?}");
        assert!((m.vote_scenario - 6.0 / 9.0).abs() < 1e-12, "{m:?}");
        // payload 6/9 (the lookalike's "anomalous" read as "normal"), overall_operation 6/9 likewise.
        assert!((m.status - 6.0 / 9.0).abs() < 1e-12, "{m:?}");
    }
    let (lo, hi) = wilson(6, 9);
    for op in &run.summary.operations {
        let a = op.all_rates.top1_scenario;
        assert_eq!((a.hits, a.n), (6, 9), "{} k={}", op.metric, op.k);
        assert_eq!((a.ci95_low, a.ci95_high), (lo, hi));
        assert_eq!(op.confusion["lookalike"]["normal"], 3, "{:?}", op.confusion);
        assert_eq!(op.confusion["normal"]["normal"], 3);
        assert_eq!(op.confusion["dropped"]["dropped"], 3);
        let sub = op.all_rates.sub_failure["payload"];
        assert_eq!((sub.hits, sub.n), (6, 9));
        assert_eq!(op.per_rate.len(), 1);
    }
    let csv = std::fs::read_to_string(out.join("results.csv")).expect("csv");
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows.len(), 1 + 54 * 2, "a row per result and failure object");
    let lookalike_payload = rows
        .iter()
        .find(|r| r.starts_with("pick,1,1,lookalike,i5,composite,cosine,1,") && r.contains(",payload,"))
        .expect("the lookalike's row");
    let fields: Vec<&str> = lookalike_payload.split(',').collect();
    assert_eq!(fields[2], "1", "frames per window");
    assert_eq!(fields[8], "normal", "top-1 scenario");
    assert_eq!(fields[10], "normal", "vote");
    assert!(fields[11].parse::<f32>().is_ok(), "the alarm score");
    assert_eq!(&fields[12..], ["payload", "anomalous", "normal", "tilted", "none"]);
    for f in ["split.json", "summary.json"] {
        assert!(out.join(f).is_file(), "{f}");
    }

    // The alarm: 6 failures (dropped, caught; lookalike, voted normal: missed), 3 normal windows, none alarmed.
    for a in &run.summary.alarms {
        let f = &a.figures;
        assert_eq!((f.failures, f.normal_windows), (6, 3), "{} {} k={}", a.operation, a.metric, a.k);
        assert_eq!((f.recall.hits, f.recall.n), (3, 6));
        assert_eq!((f.false_alarm_rate.hits, f.false_alarm_rate.n), (0, 3));
        assert_eq!(f.false_alarms_per_hour.per_hour, 0.0);
        assert_eq!((f.precision.hits, f.precision.n), (3, 3));
    }
    assert_eq!(run.summary.alarms.len(), 3 * 2 * 2, "pick and all, three metrics, two k");
    assert!(run.summary.novelty.is_empty(), "only with --leave-out-scenario");

    // The report: Fig. 4 for the operation, one heatmap per operation × rate, the alarm's ROC, Fig. 7, and the page
    // naming the untrained model.
    let report = failrag_tools::eval::report::write(&run, None, "clip-vit-tiny-untrained-random-init.onnx", true, &out)
        .expect("report");
    assert_eq!(report.figures.len(), 4, "{:?}", report.figures);
    for f in &report.figures {
        let png = image::open(f).expect("a PNG");
        assert!(png.width() > 100 && png.height() > 100);
    }
    assert_eq!(report.points.len(), 1);
    assert!((report.points[0].top1.accuracy - 6.0 / 9.0).abs() < 1e-12);
    let html = std::fs::read_to_string(&report.html).expect("html");
    assert!(html.contains("UNTRAINED") && html.contains("data:image/png;base64,"), "self-contained, says untrained");
    assert!(html.contains("66.7 %"), "the top-1 accuracy is in the tables");

    // A second run embeds nothing: every window comes from the cache.
    let again = eval::run(&dataset, &model, &options(Some(split_path)), &out, |_, _| {}).expect("again");
    assert_eq!((again.embedded, again.from_cache), (0, 24));
    assert_eq!(again.summary.macro_averages.len(), run.summary.macro_averages.len());
}

/// Never-seen failures on the hand-made dataset: with `dropped` left out, its blue windows are farther from every
/// reference left than any reference lies from its own kind (identical images: 0), so all three are flagged; with
/// `lookalike` left out, its red held-out windows sit on the normal references and are called normal (missed); the
/// normal windows meet their references at 0 and are never flagged.
#[test]
fn never_seen_failures_are_flagged_or_missed_as_computed_by_hand() {
    let (tmp, dataset, model, split_path) = lookalike_dataset();
    let options = EvalOptions {
        leave_out_scenario: true,
        vote_weighting: Default::default(),
        difference: false,
        alignment: failrag_method::retrieve::LIVE_ALIGNMENT,
        roi: Default::default(),
        metrics: vec![Metric::Cosine],
        ks: vec![1],
        ..options(Some(split_path))
    };
    let run = eval::run(&dataset, &model, &options, &tmp.path().join("out"), |_, _| {}).expect("eval");
    let by = |scenario: &str| run.summary.novelty.iter().find(|n| n.scenario == scenario).expect(scenario);
    let dropped = by("dropped");
    assert_eq!((dropped.flagged.hits, dropped.windows), (3, 3), "{dropped:?}");
    let lookalike = by("lookalike");
    assert_eq!((lookalike.called_normal.hits, lookalike.flagged.hits, lookalike.windows), (3, 0, 3), "{lookalike:?}");
    let all = by("all");
    assert_eq!((all.flagged.hits, all.misnamed.hits, all.called_normal.hits, all.windows), (3, 0, 3, 6));
    assert_eq!((all.normal_flagged.hits, all.normal_flagged.n), (0, 3));
    assert_eq!(run.summary.novelty_thresholds.len(), 1, "one operation and rate: {:?}", run.summary.novelty_thresholds);
    assert!(run.summary.novelty_thresholds[0].4.abs() < 1e-6, "identical references: a threshold of 0");
}

#[test]
fn the_split_is_determined_by_its_seed_and_small_sets_are_reported() {
    let tmp = tempfile::tempdir().expect("tempdir");
    make_dataset(tmp.path(), |_, i| [i as u8 * 20, 90, 90]);
    // A set of 4 instances: 5 references leave none to hold out.
    for i in 4..8 {
        std::fs::remove_file(tmp.path().join(format!("pick/dropped/1hz/i{i}.png"))).expect("rm");
    }
    let dataset = Dataset::scan(tmp.path()).expect("scan");
    let a = draw_split(&dataset, 5, 42);
    assert_eq!(a, draw_split(&dataset, 5, 42), "same seed, same split");
    assert_eq!(a.sets.len(), 2);
    assert!(a.sets.iter().all(|s| s.references.len() == 5 && s.held_out.len() == 3));
    assert_eq!(a.skipped.len(), 1);
    assert_eq!((a.skipped[0].scenario.as_str(), a.skipped[0].instances), ("dropped", 4));
    let seeds: std::collections::HashSet<Vec<String>> =
        (0..8).map(|seed| draw_split(&dataset, 5, seed).sets[0].held_out.clone()).collect();
    assert!(seeds.len() > 1, "the seed changes the split");
}

#[test]
fn bad_datasets_name_the_file() {
    let tmp = tempfile::tempdir().expect("tempdir");
    make_dataset(tmp.path(), |_, _| RED);
    let gt = tmp.path().join("pick/dropped/ground_truth.json");
    std::fs::remove_file(&gt).expect("rm");
    let err = format!("{:#}", Dataset::scan(tmp.path()).expect_err("no ground truth"));
    assert!(err.contains("dropped") && err.contains("ground_truth.json"), "{err}");
    std::fs::write(&gt, ground_truth("anomalous", "dropped")).expect("write");

    let empty = tmp.path().join("pick/dropped/2hz");
    std::fs::create_dir_all(&empty).expect("mkdir");
    let err = format!("{:#}", Dataset::scan(tmp.path()).expect_err("empty rate folder"));
    assert!(err.contains("2hz") && err.contains("without instances"), "{err}");
    std::fs::remove_dir(&empty).expect("rmdir");

    let broken = tmp.path().join("pick/normal/1hz/i3.png");
    std::fs::write(&broken, b"not a png").expect("write");
    let dataset = Dataset::scan(tmp.path()).expect("scan does not decode");
    let model = ClipEncoder::load(&fixture_model()).expect("model");
    let err = format!(
        "{:#}",
        eval::run(&dataset, &model, &options(None), &tmp.path().join("out"), |_, _| {}).err().expect("undecodable")
    );
    assert!(err.contains("i3.png"), "{err}");
}

/// A test encoder whose raw output is known: the image's mean colour, each channel in 0..=1. Not a stand-in for the
/// CLIP engine (whose own tests are in `clip/`): it lets these tests design vectors whose lengths differ, which is
/// what the raw-embeddings setting is about.
struct MeanColour;

impl Embedder for MeanColour {
    fn embed_raw(&self, image: &RgbImage) -> anyhow::Result<Vec<f32>> {
        let n = (image.width() * image.height()).max(1) as f64;
        let mut sum = [0f64; 3];
        for p in image.pixels() {
            (0..3).for_each(|c| sum[c] += p[c] as f64);
        }
        Ok(sum.iter().map(|s| (s / n / 255.0) as f32).collect())
    }

    fn identity(&self) -> ModelIdentity {
        ModelIdentity { name: "mean-colour-test".into(), sha256: "0f".repeat(32), input_size: 224, embedding_dim: 3 }
    }
}

#[test]
fn raw_embeddings_make_the_metrics_differ_as_computed_by_hand() {
    // "bright": references (240, 0, 0), held out (60, 0, 0): the same direction, a quarter of the length.
    // "dim": every instance (40, 40, 0).
    // Unit vectors: every metric ranks by angle, so all 6 held-out windows are right under each.
    // Raw: cosine still 6/6; L2 puts the short red query nearer the short "dim" vector (3/6); dot prefers the long
    // "bright" vector for the "dim" queries (3/6).
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    let op = data.join("pick");
    std::fs::create_dir_all(&op).expect("mkdir");
    std::fs::write(op.join("operation.toml"), "frames_per_window = 1\n").expect("write");
    std::fs::write(op.join("template.json"), TEMPLATE).expect("write");
    for (scenario, refs, held) in [("bright", [240, 0, 0], [60, 0, 0]), ("dim", [40, 40, 0], [40, 40, 0])] {
        let dir = op.join(scenario).join("1hz");
        std::fs::create_dir_all(&dir).expect("mkdir");
        std::fs::write(op.join(scenario).join("ground_truth.json"), ground_truth("normal", "none")).expect("write");
        for i in 0..8 {
            let colour = if i < 5 { refs } else { held };
            RgbImage::from_pixel(16, 16, Rgb(colour)).save(dir.join(format!("i{i}.png"))).expect("png");
        }
    }
    let split = Split {
        seed: 0,
        references_per_set: 5,
        sets: ["bright", "dim"]
            .iter()
            .map(|s| SplitSet {
                operation: "pick".into(),
                scenario: s.to_string(),
                rate_hz: 1.0,
                references: (0..5).map(|i| format!("i{i}")).collect(),
                held_out: (5..8).map(|i| format!("i{i}")).collect(),
            })
            .collect(),
        skipped: vec![],
    };
    let split_path = tmp.path().join("split.json");
    std::fs::write(&split_path, serde_json::to_vec(&split).expect("json")).expect("write");
    let dataset = Dataset::scan(&data).expect("scan");
    let out = tmp.path().join("out");
    let top1 = |run: &eval::EvalRun, metric: Metric| {
        let o = run.summary.operations.iter().find(|o| o.metric == metric.name() && o.k == 1).expect("summary");
        (o.all_rates.top1_scenario.hits, o.all_rates.top1_scenario.n)
    };
    let unit = eval::run(&dataset, &MeanColour, &options(Some(split_path.clone())), &out, |_, _| {}).expect("unit");
    assert_eq!(unit.summary.embeddings, "unit");
    for metric in Metric::ALL {
        assert_eq!(top1(&unit, metric), (6, 6), "{metric:?} on unit vectors");
    }
    let raw_options = EvalOptions { embeddings: Embeddings::Raw, ..options(Some(split_path)) };
    let raw = eval::run(&dataset, &MeanColour, &raw_options, &out, |_, _| {}).expect("raw");
    assert_eq!(raw.summary.embeddings, "raw");
    assert_eq!((raw.embedded, raw.from_cache), (0, 16), "the cache holds raw output: switching costs no embedding");
    assert_eq!(top1(&raw, Metric::Cosine), (6, 6));
    assert_eq!(top1(&raw, Metric::L2), (3, 6));
    assert_eq!(top1(&raw, Metric::Dot), (3, 6));
    let index = failrag_index::Index::open(&out.join("cache/references.fidx")).expect("references");
    assert_eq!(index.embeddings(), Embeddings::Raw, "the references index records the setting");
    assert!((index.norms()[0] - 240.0 / 255.0).abs() < 1e-6, "bright's raw length kept");
    let report = failrag_tools::eval::report::write(&raw, None, "mean-colour-test", false, &out).expect("report");
    let html = std::fs::read_to_string(&report.html).expect("html");
    assert!(html.contains("embeddings <b>raw</b>"), "the report says which vectors it ranked");
}

#[test]
fn each_rate_is_composed_with_its_own_frames_per_window() {
    // "dropped" shows its failure only in the third frame. At 2 Hz the operation's windows hold 3 frames
    // (frames_per_rate), so it is told apart from "normal"; at 1 Hz they hold 2 and its windows equal normal's.
    let tmp = tempfile::tempdir().expect("tempdir");
    let op = tmp.path().join("pick");
    std::fs::create_dir_all(&op).expect("mkdir");
    std::fs::write(op.join("operation.toml"), "frames_per_window = 2\n[frames_per_rate]\n\"2hz\" = 3\n")
        .expect("write");
    std::fs::write(op.join("template.json"), TEMPLATE).expect("write");
    for (scenario, third) in [("normal", RED), ("dropped", BLUE)] {
        let (status, sub) = if scenario == "normal" { ("normal", "none") } else { ("anomalous", "dropped") };
        for rate in ["1hz", "2hz"] {
            for i in 0..8 {
                let dir = op.join(scenario).join(rate).join(format!("i{i}"));
                std::fs::create_dir_all(&dir).expect("mkdir");
                for (f, colour) in [RED, RED, third].iter().enumerate() {
                    RgbImage::from_pixel(16, 12, Rgb(*colour)).save(dir.join(format!("f{f}.png"))).expect("png");
                }
            }
            std::fs::write(op.join(scenario).join("ground_truth.json"), ground_truth(status, sub)).expect("write");
        }
    }
    let dataset = Dataset::scan(tmp.path()).expect("scan");
    let run = eval::run(&dataset, &MeanColour, &options(None), &tmp.path().join("out"), |_, _| {}).expect("eval");
    let cosine1 = run.summary.operations.iter().find(|o| o.metric == "cosine" && o.k == 1).expect("summary");
    let at = |rate: f32| cosine1.per_rate.iter().find(|(r, _)| *r == rate).map(|(_, s)| s.vote_scenario).expect("rate");
    assert_eq!((at(2.0).hits, at(2.0).n), (6, 6), "3 frames see the failure");
    assert!(at(1.0).hits < 6, "2 frames cannot tell the scenarios apart: {:?}", at(1.0));
    assert_eq!(run.summary.frames_per_window, vec![("pick".to_string(), 1.0, 2), ("pick".to_string(), 2.0, 3)]);
    for r in &run.results {
        assert_eq!(r.frames_per_window, if r.rate_hz == 2.0 { 3 } else { 2 }, "{r:?}");
    }
    let index = failrag_index::Index::open(&tmp.path().join("out/cache/references.fidx")).expect("references");
    assert_eq!(index.composition("pick", 2.0).map(|c| c.frames_per_window), Some(3));
    assert_eq!(index.composition("pick", 1.0).map(|c| c.frames_per_window), Some(2));
}

#[test]
fn frame_by_frame_retrieval_tells_apart_what_the_composite_cannot() {
    // "forward" shows red, green, blue; "backward" the same frames in reverse. The mean colour of the composite is
    // the same for both (every reference is at distance 0 from every query), so the composite can only guess;
    // compared frame by frame, in time order, every window is named right.
    let tmp = tempfile::tempdir().expect("tempdir");
    let op = tmp.path().join("pick");
    std::fs::create_dir_all(&op).expect("mkdir");
    std::fs::write(op.join("operation.toml"), "frames_per_window = 3\n").expect("write");
    std::fs::write(op.join("template.json"), TEMPLATE).expect("write");
    for (scenario, order) in [("forward", [RED, GREEN, BLUE]), ("backward", [BLUE, GREEN, RED])] {
        let (status, sub) = if scenario == "forward" { ("normal", "none") } else { ("anomalous", "tilted") };
        std::fs::create_dir_all(op.join(scenario)).expect("mkdir");
        std::fs::write(op.join(scenario).join("ground_truth.json"), ground_truth(status, sub)).expect("write");
        for i in 0..8 {
            let dir = op.join(scenario).join("1hz").join(format!("i{i}"));
            std::fs::create_dir_all(&dir).expect("mkdir");
            for (f, colour) in order.iter().enumerate() {
                RgbImage::from_pixel(16, 12, Rgb(*colour)).save(dir.join(format!("f{f}.png"))).expect("png");
            }
        }
    }
    let dataset = Dataset::scan(tmp.path()).expect("scan");
    let modes = vec![RetrievalMode::Composite, RetrievalMode::Frames, RetrievalMode::Both];
    let options = EvalOptions { modes, metrics: vec![Metric::Cosine], ks: vec![1], ..options(None) };
    let out = tmp.path().join("out");
    let run = eval::run(&dataset, &MeanColour, &options, &out, |_, _| {}).expect("eval");
    let top1 = |mode: &str| {
        let o = run.summary.operations.iter().find(|o| o.mode == mode).expect("summary");
        (o.all_rates.top1_scenario.hits, o.all_rates.top1_scenario.n)
    };
    assert_eq!(top1("composite"), (3, 6), "a tie among all references: the first entry's scenario every time");
    assert_eq!(top1("frames"), (6, 6));
    assert_eq!(top1("both"), (6, 6));
    assert_eq!(run.summary.recommended_modes.len(), 1);
    assert_eq!(run.summary.recommended_modes[0].1, "frames", "the first of the best lower bounds");
    assert!(run.windows.iter().all(|w| w.frames.len() == 3), "every window's frames were embedded");
    let index = failrag_index::Index::open(&out.join("cache/references.fidx")).expect("references");
    assert!(index.has_frame_vectors() && index.frame_count(0) == 3);
    // 3 distinct frames (red, green, blue) and 2 distinct composites were embedded; the rest came from the cache.
    let cached = std::fs::read_to_string(out.join("cache/embeddings.jsonl")).expect("cache").lines().count();
    assert_eq!(cached, 5);
    let csv = std::fs::read_to_string(out.join("results.csv")).expect("csv");
    assert!(csv.lines().any(|l| l.contains(",frames,cosine,1,")), "rows per mode");
    let report = failrag_tools::eval::report::write(&run, None, "mean-colour-test", false, &out).expect("report");
    let html = std::fs::read_to_string(&report.html).expect("html");
    assert!(html.contains("Recommended retrieval mode") && html.contains("<b>frames</b>"));
}
