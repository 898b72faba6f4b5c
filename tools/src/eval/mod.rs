//! `failrag-agent eval`: the paper's protocol (§IV–V) on any labelled dataset, retrieval-only.
//!
//! Per {operation, scenario, rate} a seeded split puts `references` instances into an index and holds the rest out;
//! every held-out instance is then retrieved against the references exactly as a live window would be (`retrieve`
//! and `vote`), per metric and k, and scored: top-1 scenario (the paper's Fig. 4 measure), the vote's scenario, and per
//! failure object its status and sub-failure. Every accuracy carries a 95 % Wilson interval: with 3 held-out
//! instances per set a bare percentage says little.
//!
//! Each instance's composed window (composed with the N of its rate) is embedded once per model and its raw output
//! kept in `OUT/cache/embeddings.jsonl`, keyed by the model's digest, the composition and the image files' digests, so
//! another metric, k, split or embeddings setting (unit or raw vectors) costs no embedding and an interrupted run
//! resumes where it stopped.

use crate::dataset::{instance_image_as, Dataset, FramePrep, InstanceKind, InstanceSource};
use crate::splitmix::SplitMix64;
use anyhow::{bail, Context, Result};
use failrag_index::{ElementType, Embeddings, EntryRecord, Index, IndexSettings, IndexWriter, Metric};
use failrag_ipc::Status;
use failrag_method::embedder::Embedder;
use failrag_method::retrieve::{retrieve_window, vote_weighted, RetrievalMode, VoteWeighting, WindowQuery};
use failrag_vlm::AnswerTemplate;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};

pub mod alarms;
pub mod novelty;
pub mod report;
pub mod vlm;

/// What the evaluation does, besides the dataset and the model.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// Instances per {operation, scenario, rate} that go into the index; the rest are held out.
    pub references: usize,
    pub seed: u64,
    /// A split written by an earlier run, used instead of drawing one.
    pub split_file: Option<PathBuf>,
    pub metrics: Vec<Metric>,
    pub ks: Vec<usize>,
    /// As the agent's `unknown_margin`: the vote's objects the runner-up disagrees on within it become `unknown`.
    pub unknown_margin: f32,
    /// Unit-length vectors (as the agent's default index) or the encoder's raw output.
    pub embeddings: Embeddings,
    /// The retrieval modes to score side by side; `frames` and `both` embed every frame of every window once.
    pub modes: Vec<RetrievalMode>,
    /// The frames' share of the distance in `both` mode.
    pub frames_weight: f32,
    /// Also measure failures never seen before: each anomalous scenario left out of the memory in turn
    /// ([`novelty`]), at the smallest k.
    pub leave_out_scenario: bool,
    /// How the top-k references' votes count.
    pub vote_weighting: VoteWeighting,
    /// Compose each window from its frames' differences from its first frame
    /// ([`failrag_method::compose::difference_tiles`]).
    pub difference: bool,
    /// Per operation, a region of interest every frame is cropped to before it is composed or embedded alone.
    pub roi: std::collections::BTreeMap<String, failrag_index::Region>,
    /// How frames are aligned in `frames` and `both` modes (the agent's: [`failrag_method::retrieve::LIVE_ALIGNMENT`]).
    pub alignment: failrag_index::FrameAlignment,
}

/// One {operation, scenario, rate} set of the split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SplitSet {
    pub operation: String,
    pub scenario: String,
    pub rate_hz: f32,
    pub references: Vec<String>,
    pub held_out: Vec<String>,
}

/// A set left out of the evaluation, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SkippedSet {
    pub operation: String,
    pub scenario: String,
    pub rate_hz: f32,
    pub instances: usize,
    pub reason: String,
}

/// The split: which instance is a reference and which is held out (`split.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Split {
    pub seed: u64,
    pub references_per_set: usize,
    pub sets: Vec<SplitSet>,
    pub skipped: Vec<SkippedSet>,
}

type SetKey = (String, String, u32);

fn set_key(r: &EntryRecord) -> SetKey {
    (r.operation.clone(), r.scenario.clone(), r.rate_hz.to_bits())
}

/// Draws the split: per set, the instances in name order, shuffled by the seed (Fisher–Yates), the first
/// `references` are references. A set with no instance left to hold out is skipped and reported.
pub fn draw_split(dataset: &Dataset, references: usize, seed: u64) -> Split {
    let mut groups: BTreeMap<SetKey, Vec<String>> = BTreeMap::new();
    for inst in &dataset.instances {
        groups.entry(set_key(&inst.record)).or_default().push(inst.record.instance.clone());
    }
    let (mut sets, mut skipped) = (Vec::new(), Vec::new());
    for ((operation, scenario, rate_bits), mut names) in groups {
        names.sort();
        let rate_hz = f32::from_bits(rate_bits);
        if names.len() <= references {
            skipped.push(SkippedSet {
                operation,
                scenario,
                rate_hz,
                instances: names.len(),
                reason: format!("{} instances: {references} references leave none to hold out", names.len()),
            });
            continue;
        }
        // The set's own stream: the seed mixed with the set's name, so adding a set never reshuffles another.
        let mut digest = Sha256::new();
        digest.update(seed.to_le_bytes());
        digest.update(format!("{operation}/{scenario}/{rate_hz}").as_bytes());
        let d = digest.finalize();
        let mut rng = SplitMix64(u64::from_le_bytes([d[0], d[1], d[2], d[3], d[4], d[5], d[6], d[7]]));
        for i in (1..names.len()).rev() {
            let j = (rng.next() % (i as u64 + 1)) as usize;
            names.swap(i, j);
        }
        let mut held_out = names.split_off(references);
        names.sort();
        held_out.sort();
        sets.push(SplitSet { operation, scenario, rate_hz, references: names, held_out });
    }
    Split { seed, references_per_set: references, sets, skipped }
}

/// Reads a split file and checks that every instance it names is in the dataset.
pub fn read_split(path: &Path, dataset: &Dataset) -> Result<Split> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let split: Split = serde_json::from_str(&text).with_context(|| format!("{}: not a split file", path.display()))?;
    for set in &split.sets {
        for name in set.references.iter().chain(&set.held_out) {
            let known = dataset.instances.iter().any(|i| {
                i.record.operation == set.operation
                    && i.record.scenario == set.scenario
                    && i.record.rate_hz == set.rate_hz
                    && &i.record.instance == name
            });
            if !known {
                bail!(
                    "{}: instance {}/{}/{}hz/{name} is not in the dataset",
                    path.display(),
                    set.operation,
                    set.scenario,
                    set.rate_hz
                );
            }
        }
    }
    Ok(split)
}

/// The Wilson score interval of `hits` out of `n` at 95 % (z = 1.96): unlike the normal approximation it stays
/// inside [0, 1] and says something at n = 3.
pub fn wilson(hits: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (z, n_f) = (1.959_963_984_540_054_f64, n as f64);
    let p = hits as f64 / n_f;
    let denom = 1.0 + z * z / n_f;
    let centre = (p + z * z / (2.0 * n_f)) / denom;
    let half = z * (p * (1.0 - p) / n_f + z * z / (4.0 * n_f * n_f)).sqrt() / denom;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// An accuracy with its interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Accuracy {
    pub hits: usize,
    pub n: usize,
    pub accuracy: f64,
    pub ci95_low: f64,
    pub ci95_high: f64,
}

impl Accuracy {
    /// `hits` of `n`, with its Wilson interval.
    pub fn of(hits: usize, n: usize) -> Self {
        let (ci95_low, ci95_high) = wilson(hits, n);
        Self { hits, n, accuracy: if n == 0 { 0.0 } else { hits as f64 / n as f64 }, ci95_low, ci95_high }
    }
}

/// One held-out instance retrieved under one metric and k (a row of `results.csv`).
#[derive(Debug, Clone, Serialize)]
pub struct InstanceResult {
    pub operation: String,
    pub rate_hz: f32,
    pub scenario: String,
    pub instance: String,
    /// N, the frames of the window at this rate.
    pub frames_per_window: u32,
    /// `composite`, `frames` or `both`.
    pub mode: String,
    pub metric: String,
    pub k: usize,
    pub top1_scenario: String,
    pub top1_distance: f32,
    pub vote_scenario: String,
    /// How much nearer the window is to an anomalous reference than to a normal one (`d_normal − d_anomalous`, over
    /// every reference of its operation and rate; not a number when either kind is missing): the alarm curves'
    /// score ([`alarms`]).
    pub alarm_score: f32,
    /// Per failure object: (true status, predicted status, true sub-failure, predicted sub-failure).
    pub objects: BTreeMap<String, (Status, Status, String, String)>,
}

/// The scores of one group of results.
#[derive(Debug, Clone, Serialize)]
pub struct Scores {
    pub top1_scenario: Accuracy,
    pub vote_scenario: Accuracy,
    /// Per failure object, over the group's instances.
    pub status: BTreeMap<String, Accuracy>,
    pub sub_failure: BTreeMap<String, Accuracy>,
}

fn score(results: &[&InstanceResult]) -> Scores {
    let n = results.len();
    let top1 = results.iter().filter(|r| r.top1_scenario == r.scenario).count();
    let voted = results.iter().filter(|r| r.vote_scenario == r.scenario).count();
    let mut status: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    let mut sub: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    for r in results {
        for (name, (want, got, want_sub, got_sub)) in &r.objects {
            let s = status.entry(name.clone()).or_default();
            s.1 += 1;
            s.0 += usize::from(want == got);
            let f = sub.entry(name.clone()).or_default();
            f.1 += 1;
            f.0 += usize::from(want_sub == got_sub);
        }
    }
    let acc = |m: BTreeMap<String, (usize, usize)>| m.into_iter().map(|(k, (h, n))| (k, Accuracy::of(h, n))).collect();
    Scores {
        top1_scenario: Accuracy::of(top1, n),
        vote_scenario: Accuracy::of(voted, n),
        status: acc(status),
        sub_failure: acc(sub),
    }
}

/// Scores of one operation under one metric and k: over all its rates, per rate, and the confusion of the vote.
#[derive(Debug, Clone, Serialize)]
pub struct OperationSummary {
    pub operation: String,
    pub mode: String,
    pub metric: String,
    pub k: usize,
    pub all_rates: Scores,
    pub per_rate: Vec<(f32, Scores)>,
    /// `confusion[true scenario][voted scenario]` = count.
    pub confusion: BTreeMap<String, BTreeMap<String, usize>>,
}

/// Macro averages of one metric and k over the operations (each operation weighs the same).
#[derive(Debug, Clone, Serialize)]
pub struct MacroSummary {
    pub mode: String,
    pub metric: String,
    pub k: usize,
    pub top1_scenario: f64,
    pub vote_scenario: f64,
    pub status: f64,
}

/// `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub model: String,
    pub model_sha256: String,
    /// `unit` (L2-normalised, on which cosine, L2 and dot rank alike) or `raw` (the encoder's output).
    pub embeddings: &'static str,
    /// The frames per window of each operation's rates.
    pub frames_per_window: Vec<(String, f32, u32)>,
    /// With more than one mode: per operation the mode whose vote accuracy (best metric, smallest k) has the highest
    /// lower 95 % bound, and that bound.
    pub recommended_modes: Vec<(String, String, f64)>,
    pub held_out: usize,
    pub references: usize,
    pub skipped: Vec<SkippedSet>,
    pub operations: Vec<OperationSummary>,
    pub macro_averages: Vec<MacroSummary>,
    /// The anomaly alarm as a detector, per operation and over all ([`alarms`]).
    pub alarms: Vec<alarms::AlarmSummary>,
    /// Failures never seen before, with `--leave-out-scenario` ([`novelty`]).
    pub novelty: Vec<novelty::NoveltySummary>,
    /// The open-set thresholds calibrated from the references: (mode, metric, operation, rate, distance).
    pub novelty_thresholds: Vec<novelty::Threshold>,
}

/// One window of the evaluation.
#[derive(Debug, Clone)]
pub struct Window {
    /// Its position in `Dataset::instances`.
    pub instance: usize,
    pub record: EntryRecord,
    pub is_reference: bool,
    pub vector: Vec<f32>,
    /// The frames' embeddings, when a mode needs them (none for a composed-image instance).
    pub frames: Vec<Vec<f32>>,
}

/// What a run produced.
pub struct EvalRun {
    pub split: Split,
    /// Every window used, in the dataset's order.
    pub windows: Vec<Window>,
    /// Entry i of `OUT/cache/references.fidx` is `dataset.instances[reference_instances[i]]`.
    pub reference_instances: Vec<usize>,
    pub results: Vec<InstanceResult>,
    pub summary: Summary,
    pub embedded: usize,
    pub from_cache: usize,
}

/// A cache in the output folder: one JSON line per entry, appended as entries are made, so that an interrupted run
/// keeps what it had. Used for the windows' embeddings and for the VLM's answers.
pub(crate) struct JsonlCache<V> {
    path: PathBuf,
    entries: HashMap<String, V>,
}

#[derive(Serialize, Deserialize)]
struct CacheLine<V> {
    key: String,
    value: V,
}

impl<V: Serialize + serde::de::DeserializeOwned + Clone> JsonlCache<V> {
    /// Reads the file if there is one; lines that do not parse or that `keep` refuses are dropped, and their entries
    /// made again. A last line without its newline (cut by a killed run) is cut off the file first: appended to, it
    /// would swallow the next entry into one line that never parses.
    pub(crate) fn open(path: PathBuf, keep: impl Fn(&V) -> bool) -> Result<Self> {
        let mut entries = HashMap::new();
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
        };
        let whole = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
        if whole < bytes.len() {
            tracing::warn!(cache = %path.display(), bytes = bytes.len() - whole,
                "the cache's last line was cut (an interrupted run); dropping it, its entry is made again");
            let file = std::fs::OpenOptions::new()
                .write(true)
                .open(&path)
                .with_context(|| format!("opening {}", path.display()))?;
            file.set_len(whole as u64).with_context(|| format!("cutting {}", path.display()))?;
        }
        for line in bytes[..whole].split(|&b| b == b'\n') {
            if let Ok(l) = serde_json::from_slice::<CacheLine<V>>(line) {
                if keep(&l.value) {
                    entries.insert(l.key, l.value);
                }
            }
        }
        Ok(Self { path, entries })
    }

    pub(crate) fn get(&self, key: &str) -> Option<&V> {
        self.entries.get(key)
    }

    pub(crate) fn store(&mut self, key: String, value: V) -> Result<()> {
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.path)
            .with_context(|| format!("opening {}", self.path.display()))?;
        let line = serde_json::to_string(&CacheLine { key: key.clone(), value: value.clone() })?;
        writeln!(file, "{line}").with_context(|| format!("writing {}", self.path.display()))?;
        self.entries.insert(key, value);
        Ok(())
    }
}

/// Each operation's answer template, parsed once.
pub(crate) fn templates(dataset: &Dataset) -> Result<HashMap<&str, AnswerTemplate>> {
    dataset.operations.iter().map(|o| Ok((o.name.as_str(), AnswerTemplate::parse(&o.template_json)?))).collect()
}

/// The cache key of an instance: the model, the composition, and the bytes of every image it is made of. The cache
/// holds the encoder's raw output (the tag keeps lines of the earlier, normalised cache from matching).
fn cache_key(model_sha256: &str, composition: &impl Serialize, inst: &InstanceSource) -> Result<String> {
    let mut h = Sha256::new();
    h.update(b"raw encoder output\0");
    h.update(model_sha256.as_bytes());
    h.update(serde_json::to_vec(composition)?);
    let files: Vec<&PathBuf> = match &inst.kind {
        InstanceKind::Frames(paths) => paths.iter().collect(),
        InstanceKind::Composed(p) | InstanceKind::Captured { composite: p, .. } => vec![p],
    };
    for f in files {
        let bytes = std::fs::read(f).with_context(|| format!("reading {}", f.display()))?;
        h.update(Sha256::digest(&bytes));
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// The cache key of one frame's embedding: the model and the frame file's bytes.
fn frame_key(model_sha256: &str, frame: &Path) -> Result<String> {
    let bytes = std::fs::read(frame).with_context(|| format!("reading {}", frame.display()))?;
    let mut h = Sha256::new();
    h.update(b"raw encoder output of one frame\0");
    h.update(model_sha256.as_bytes());
    h.update(Sha256::digest(&bytes));
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Runs the evaluation; writes `split.json`, `results.csv`, `summary.json` and `manifest.json` into `out`.
/// `progress(done, total)` is called after each instance's embedding.
pub fn run(
    dataset: &Dataset,
    embedder: &dyn Embedder,
    options: &EvalOptions,
    out: &Path,
    mut progress: impl FnMut(usize, usize),
) -> Result<EvalRun> {
    if options.ks.is_empty() || options.ks.contains(&0) {
        bail!("--k needs one or more values of at least 1");
    }
    std::fs::create_dir_all(out.join("cache")).with_context(|| format!("creating {}", out.display()))?;
    let split = match &options.split_file {
        Some(p) => read_split(p, dataset)?,
        None => draw_split(dataset, options.references, options.seed),
    };
    if split.sets.is_empty() {
        bail!(
            "no {{operation, scenario, rate}} set has more than {} instances: nothing to hold out (lower --references)",
            options.references
        );
    }
    for s in &split.skipped {
        tracing::warn!(operation = %s.operation, scenario = %s.scenario, rate_hz = s.rate_hz, "set skipped: {}", s.reason);
    }
    std::fs::write(out.join("split.json"), serde_json::to_vec_pretty(&split)?)?;

    let identity = embedder.identity();
    let mut cache: JsonlCache<Vec<f32>> =
        JsonlCache::open(out.join("cache/embeddings.jsonl"), |v: &Vec<f32>| v.iter().all(|x| x.is_finite()))?;
    // (operation, scenario, rate, instance) -> whether it is a reference; instances the split does not name are unused.
    let mut role: HashMap<(&str, &str, u32, &str), bool> = HashMap::new();
    for s in &split.sets {
        for (names, is_ref) in [(&s.references, true), (&s.held_out, false)] {
            for name in names {
                role.insert((&s.operation, &s.scenario, s.rate_hz.to_bits(), name), is_ref);
            }
        }
    }
    let used: Vec<(usize, &InstanceSource, bool)> = dataset
        .instances
        .iter()
        .enumerate()
        .filter_map(|(n, i)| {
            let r = &i.record;
            role.get(&(r.operation.as_str(), r.scenario.as_str(), r.rate_hz.to_bits(), r.instance.as_str()))
                .map(|&is_ref| (n, i, is_ref))
        })
        .collect();
    let (mut embedded, mut from_cache) = (0, 0);
    let mut vectors: Vec<Vec<f32>> = Vec::with_capacity(used.len());
    let mut frame_vectors: Vec<Vec<Vec<f32>>> = Vec::with_capacity(used.len());
    for (done, (_, inst, _)) in used.iter().enumerate() {
        let settings = dataset.composition_of(&inst.record)?;
        let prep =
            FramePrep { difference: options.difference, region: options.roi.get(&inst.record.operation).copied() };
        let key = cache_key(&identity.sha256, settings, inst)? + &prep.cache_tag(false);
        let raw = match cache.get(&key) {
            Some(v) => {
                from_cache += 1;
                v.clone()
            }
            None => {
                let r = &inst.record;
                let img = instance_image_as(inst, settings, &prep)?;
                let v = embedder.embed_raw(&img).with_context(|| {
                    format!("embedding {}/{}/{}hz/{}", r.operation, r.scenario, r.rate_hz, r.instance)
                })?;
                cache.store(key, v.clone())?;
                embedded += 1;
                v
            }
        };
        vectors.push(options.embeddings.prepare(raw));
        let mut frames = Vec::new();
        if options.modes.iter().any(|m| m.needs_frames()) {
            for p in inst.kind.frames() {
                let key = frame_key(&identity.sha256, p)? + &prep.cache_tag(true);
                let raw = match cache.get(&key) {
                    Some(v) => v.clone(),
                    None => {
                        let img = prep.frame(failrag_process::read_image(p)?);
                        let v = embedder.embed_raw(&img).with_context(|| format!("embedding {}", p.display()))?;
                        cache.store(key, v.clone())?;
                        v
                    }
                };
                frames.push(options.embeddings.prepare(raw));
            }
        }
        frame_vectors.push(frames);
        progress(done + 1, used.len());
    }

    // The references as an index file, searched exactly as the agent searches its index.
    let index_path = out.join("cache/references.fidx");
    let settings =
        IndexSettings { embeddings: options.embeddings, rate_compositions: dataset.rate_compositions.clone() };
    let mut writer = IndexWriter::create(&index_path, identity.clone(), dataset.operations.clone(), ElementType::F32)?
        .with_settings(settings)?;
    let mut reference_instances = Vec::new();
    for (((n, inst, is_ref), v), frames) in used.iter().zip(&vectors).zip(&frame_vectors) {
        if *is_ref {
            writer.push_with_frames(inst.record.clone(), v, frames, None)?;
            reference_instances.push(*n);
        }
    }
    writer.finish()?;
    let index = Index::open(&index_path).with_context(|| format!("opening {}", index_path.display()))?;

    let templates = templates(dataset)?;
    let k_max = options.ks.iter().copied().max().unwrap_or(1);
    // Whether each reference's overall status is anomalous, for the alarm score.
    let anomalous_entry: Vec<bool> = index
        .records()
        .iter()
        .map(|rec| {
            let template = templates.get(rec.operation.as_str()).context("reference of an unknown operation")?;
            let truth = template.parse_ground_truth(&rec.ground_truth_json)?;
            Ok(failrag_vlm::overall_status(&truth) == Status::Anomalous)
        })
        .collect::<Result<_>>()?;
    let mut results = Vec::new();
    if options.modes.is_empty() {
        bail!("no retrieval mode to evaluate");
    }
    let k_min = options.ks.iter().copied().min().unwrap_or(1);
    // Per mode and metric, each reference's distance to the nearest other reference of its scenario (the open-set
    // threshold's calibration, from the references alone).
    let mut nearest_same: HashMap<(&str, &str), Vec<Option<f32>>> = HashMap::new();
    if options.leave_out_scenario {
        let references = used.iter().zip(&vectors).zip(&frame_vectors).filter(|(((_, _, r), _), _)| *r);
        for (&mode, &metric) in options.modes.iter().flat_map(|m| options.metrics.iter().map(move |x| (m, x))) {
            let per_entry = references
                .clone()
                .enumerate()
                .map(|(entry, (((_, inst, _), v), frames))| {
                    let rec = &inst.record;
                    let query = WindowQuery { composite: v, frames, alignment: options.alignment };
                    let hits = retrieve_window(
                        &index,
                        &query,
                        mode,
                        options.frames_weight,
                        &rec.operation,
                        rec.rate_hz,
                        index.len(),
                        metric,
                    );
                    hits.iter().find(|h| h.entry as usize != entry && h.scenario == rec.scenario).map(|h| h.distance)
                })
                .collect();
            nearest_same.insert((mode.name(), metric.name()), per_entry);
        }
    }
    // The open-set threshold of one operation and rate, from the references' distances to their own kind
    // (`nearest_same`, by entry), without the scenario left out if one is.
    let set_threshold = |per_entry: &[Option<f32>], operation: &str, rate_hz: f32, without: Option<&str>| {
        let in_set = index
            .records()
            .iter()
            .zip(per_entry)
            .filter(|(rec, _)| rec.operation == operation && failrag_index::same_rate(rec.rate_hz, rate_hz));
        novelty::threshold(in_set.map(|(rec, d)| (rec.scenario.as_str(), *d)), without)
    };
    let mut novel = Vec::new();
    for (((_, inst, is_ref), v), frames) in used.iter().zip(&vectors).zip(&frame_vectors) {
        if *is_ref {
            continue;
        }
        let r = &inst.record;
        let template = templates.get(r.operation.as_str()).context("instance of an unknown operation")?;
        let truth = template.parse_ground_truth(&r.ground_truth_json)?;
        let frames_per_window = dataset.composition_of(r)?.frames_per_window;
        let query = WindowQuery { composite: v, frames, alignment: options.alignment };
        for (&mode, &metric) in options.modes.iter().flat_map(|m| options.metrics.iter().map(move |x| (m, x))) {
            if mode.needs_frames() && frames.is_empty() {
                bail!(
                    "{}/{}/{}hz/{}: mode {} compares frames, but this instance is one composed image",
                    r.operation,
                    r.scenario,
                    r.rate_hz,
                    r.instance,
                    mode.name()
                );
            }
            // Every reference of the operation and rate, nearest first: the first k_max vote, all give the score.
            let every = retrieve_window(
                &index,
                &query,
                mode,
                options.frames_weight,
                &r.operation,
                r.rate_hz,
                index.len(),
                metric,
            );
            let nearest = |anomalous: bool| {
                every.iter().find(|h| anomalous_entry.get(h.entry as usize) == Some(&anomalous)).map(|h| h.distance)
            };
            let alarm_score = match (nearest(false), nearest(true)) {
                (Some(normal), Some(anomalous)) => normal - anomalous,
                _ => f32::NAN,
            };
            if let Some(nearest_same) = nearest_same.get(&(mode.name(), metric.name())) {
                // As if the window's scenario had never been labelled: the memory without it, the threshold from the
                // references that are left. A normal window meets the whole memory.
                let left_out = truth.get(failrag_vlm::OVERALL).is_some_and(|o| o.status == Status::Anomalous);
                let without = left_out.then_some(r.scenario.as_str());
                let remaining: Vec<failrag_ipc::Reference> =
                    every.iter().filter(|h| Some(h.scenario.as_str()) != without).cloned().collect();
                let threshold = set_threshold(nearest_same, &r.operation, r.rate_hz, without);
                let nearest_k = &remaining[..k_min.min(remaining.len())];
                let (objects, _) = vote_weighted(&index, nearest_k, options.unknown_margin, options.vote_weighting)?;
                let voted_normal = failrag_vlm::overall_status(&objects) == Status::Normal;
                let nearest_distance = remaining.first().map_or(f32::NAN, |h| h.distance);
                novel.push(novelty::NoveltyResult {
                    operation: r.operation.clone(),
                    rate_hz: r.rate_hz,
                    scenario: r.scenario.clone(),
                    mode: mode.name().to_string(),
                    metric: metric.name().to_string(),
                    left_out,
                    nearest_distance,
                    threshold,
                    called: novelty::call(nearest_distance, threshold, voted_normal && !remaining.is_empty()),
                });
            }
            let all = &every[..k_max.min(every.len())];
            for &k in &options.ks {
                let refs = &all[..k.min(all.len())];
                let (objects, ballot) = vote_weighted(&index, refs, options.unknown_margin, options.vote_weighting)?;
                let top1 = refs.first();
                let objects = truth
                    .iter()
                    .map(|(name, want)| {
                        let got = objects.get(name);
                        let (status, sub) =
                            got.map(|g| (g.status, g.sub_failure.clone())).unwrap_or((Status::Unknown, String::new()));
                        (name.clone(), (want.status, status, want.sub_failure.clone(), sub))
                    })
                    .collect();
                results.push(InstanceResult {
                    operation: r.operation.clone(),
                    rate_hz: r.rate_hz,
                    scenario: r.scenario.clone(),
                    instance: r.instance.clone(),
                    frames_per_window,
                    mode: mode.name().to_string(),
                    metric: metric.name().to_string(),
                    k,
                    top1_scenario: top1.map(|t| t.scenario.clone()).unwrap_or_default(),
                    top1_distance: top1.map(|t| t.distance).unwrap_or(f32::NAN),
                    vote_scenario: ballot.map(|b| b.winner).unwrap_or_default(),
                    alarm_score,
                    objects,
                });
            }
        }
    }
    let mut summary =
        summarise(&identity.name, &identity.sha256, &split, &results, &options.modes, &options.metrics, &options.ks);
    summary.embeddings = options.embeddings.name();
    summary.novelty = novelty::summarise(&novel);
    let mut thresholds: Vec<novelty::Threshold> = Vec::new();
    for ((mode, metric), per_entry) in &nearest_same {
        for set in &split.sets {
            let t = set_threshold(per_entry, &set.operation, set.rate_hz, None);
            thresholds.push((mode.to_string(), metric.to_string(), set.operation.clone(), set.rate_hz, t));
        }
    }
    thresholds.sort_by(|a, b| (&a.0, &a.1, &a.2).cmp(&(&b.0, &b.1, &b.2)).then(a.3.total_cmp(&b.3)));
    thresholds.dedup_by(|a, b| a.0 == b.0 && a.1 == b.1 && a.2 == b.2 && a.3 == b.3);
    if !thresholds.is_empty() {
        let provenance = [
            format!("model {} (sha256 {})", identity.name, identity.sha256),
            format!(
                "{} references of the split (seed {}, {} per scenario and rate)",
                reference_instances.len(),
                split.seed,
                split.references_per_set
            ),
        ];
        std::fs::write(out.join(novelty::OPEN_SET_FILE), novelty::open_set_toml(&thresholds, &provenance))?;
    }
    summary.novelty_thresholds = thresholds;
    summary.frames_per_window = split
        .sets
        .iter()
        .filter_map(|s| {
            Some((s.operation.clone(), s.rate_hz, dataset.composition(&s.operation, s.rate_hz)?.frames_per_window))
        })
        .collect();
    summary.frames_per_window.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
    summary.frames_per_window.dedup();
    write_csv(&out.join("results.csv"), &results)?;
    std::fs::write(out.join("summary.json"), serde_json::to_vec_pretty(&summary)?)?;
    let windows = used
        .iter()
        .zip(vectors)
        .zip(frame_vectors)
        .map(|(((n, inst, is_ref), vector), frames)| Window {
            instance: *n,
            record: inst.record.clone(),
            is_reference: *is_ref,
            vector,
            frames,
        })
        .collect();
    Ok(EvalRun { split, windows, reference_instances, results, summary, embedded, from_cache })
}

/// `items` grouped by `key`: the groups in key order, each group's items in their order.
pub(crate) fn group_by<'a, T: 'a, K: Ord>(
    items: impl IntoIterator<Item = &'a T>,
    key: impl Fn(&'a T) -> K,
) -> Vec<(K, Vec<&'a T>)> {
    let mut groups: BTreeMap<K, Vec<&'a T>> = BTreeMap::new();
    for item in items {
        groups.entry(key(item)).or_default().push(item);
    }
    groups.into_iter().collect()
}

fn summarise(
    model: &str,
    sha: &str,
    split: &Split,
    results: &[InstanceResult],
    modes: &[RetrievalMode],
    metrics: &[Metric],
    ks: &[usize],
) -> Summary {
    let mut operations = Vec::new();
    let mut macro_averages = Vec::new();
    let op_names: std::collections::BTreeSet<&str> = results.iter().map(|r| r.operation.as_str()).collect();
    for (mode, metric) in modes.iter().flat_map(|m| metrics.iter().map(move |x| (m.name(), x))) {
        for &k in ks {
            let group: Vec<&InstanceResult> =
                results.iter().filter(|r| r.mode == mode && r.metric == metric.name() && r.k == k).collect();
            let mut per_op = Vec::new();
            for &op in &op_names {
                let in_op: Vec<&InstanceResult> = group.iter().copied().filter(|r| r.operation == op).collect();
                let mut rates: Vec<f32> = in_op.iter().map(|r| r.rate_hz).collect();
                rates.sort_by(f32::total_cmp);
                rates.dedup();
                let per_rate = rates
                    .iter()
                    .map(|&rate| {
                        let at: Vec<&InstanceResult> = in_op.iter().copied().filter(|r| r.rate_hz == rate).collect();
                        (rate, score(&at))
                    })
                    .collect();
                let mut confusion: BTreeMap<String, BTreeMap<String, usize>> = BTreeMap::new();
                for r in &in_op {
                    *confusion.entry(r.scenario.clone()).or_default().entry(r.vote_scenario.clone()).or_default() += 1;
                }
                per_op.push(OperationSummary {
                    operation: op.to_string(),
                    mode: mode.to_string(),
                    metric: metric.name().to_string(),
                    k,
                    all_rates: score(&in_op),
                    per_rate,
                    confusion,
                });
            }
            let mean = |f: &dyn Fn(&OperationSummary) -> f64| {
                if per_op.is_empty() {
                    0.0
                } else {
                    per_op.iter().map(f).sum::<f64>() / per_op.len() as f64
                }
            };
            let status_mean = |o: &OperationSummary| {
                let s = &o.all_rates.status;
                if s.is_empty() {
                    0.0
                } else {
                    s.values().map(|a| a.accuracy).sum::<f64>() / s.len() as f64
                }
            };
            macro_averages.push(MacroSummary {
                mode: mode.to_string(),
                metric: metric.name().to_string(),
                k,
                top1_scenario: mean(&|o| o.all_rates.top1_scenario.accuracy),
                vote_scenario: mean(&|o| o.all_rates.vote_scenario.accuracy),
                status: mean(&status_mean),
            });
            operations.extend(per_op);
        }
    }
    let mut recommended_modes = Vec::new();
    let k_min = ks.iter().copied().min().unwrap_or(1);
    if modes.len() > 1 {
        for &op in &op_names {
            let best = |mode: &str| {
                operations
                    .iter()
                    .filter(|o: &&OperationSummary| o.operation == op && o.mode == mode && o.k == k_min)
                    .map(|o| o.all_rates.vote_scenario.ci95_low)
                    .fold(f64::NEG_INFINITY, f64::max)
            };
            let pick =
                modes.iter().map(|m| (m.name(), best(m.name()))).fold(None, |acc: Option<(&str, f64)>, c| match acc {
                    Some(a) if a.1 >= c.1 => Some(a),
                    _ => Some(c),
                });
            if let Some((mode, low)) = pick {
                recommended_modes.push((op.to_string(), mode.to_string(), low));
            }
        }
    }
    let held_out = split.sets.iter().map(|s| s.held_out.len()).sum();
    let references = split.sets.iter().map(|s| s.references.len()).sum();
    Summary {
        model: model.to_string(),
        model_sha256: sha.to_string(),
        embeddings: Embeddings::Unit.name(),
        frames_per_window: Vec::new(),
        held_out,
        references,
        skipped: split.skipped.clone(),
        recommended_modes,
        alarms: alarms::summarise(results),
        novelty: Vec::new(),
        novelty_thresholds: Vec::new(),
        operations,
        macro_averages,
    }
}

/// Quotes a CSV field when it needs it (RFC 4180).
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

fn write_csv(path: &Path, results: &[InstanceResult]) -> Result<()> {
    let mut out = String::from(
        "operation,rate_hz,frames_per_window,scenario,instance,mode,metric,k,top1_scenario,top1_distance,vote_scenario,alarm_score,object,true_status,predicted_status,true_sub_failure,predicted_sub_failure\n",
    );
    for r in results {
        for (name, (want, got, want_sub, got_sub)) in &r.objects {
            let row = [
                r.operation.clone(),
                r.rate_hz.to_string(),
                r.frames_per_window.to_string(),
                r.scenario.clone(),
                r.instance.clone(),
                r.mode.clone(),
                r.metric.clone(),
                r.k.to_string(),
                r.top1_scenario.clone(),
                r.top1_distance.to_string(),
                r.vote_scenario.clone(),
                r.alarm_score.to_string(),
                name.clone(),
                want.name().to_string(),
                got.name().to_string(),
                want_sub.clone(),
                got_sub.clone(),
            ];
            out.push_str(&row.iter().map(|f| csv_field(f)).collect::<Vec<_>>().join(","));
            out.push('\n');
        }
    }
    std::fs::write(path, out).with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_the_formula_and_stays_in_range() {
        let (lo, hi) = wilson(6, 9);
        assert!((lo - 0.354_202).abs() < 1e-5 && (hi - 0.879_416).abs() < 1e-5, "{lo} {hi}");
        assert_eq!(wilson(0, 0), (0.0, 1.0));
        let (lo, hi) = wilson(3, 3);
        assert!(lo > 0.43 && lo < 0.44 && (hi - 1.0).abs() < 1e-12, "{lo} {hi}");
        let (lo, hi) = wilson(0, 3);
        assert!(lo.abs() < 1e-12 && (hi - 0.561_497).abs() < 1e-5, "{lo} {hi}");
    }

    #[test]
    fn csv_fields_are_quoted_when_needed() {
        assert_eq!(csv_field("plain"), "plain");
        assert_eq!(csv_field("a,b"), "\"a,b\"");
        assert_eq!(csv_field("say \"hi\""), "\"say \"\"hi\"\"\"");
    }
}
