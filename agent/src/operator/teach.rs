//! Teaching the agent a failure without a rebuild: `failrag-agent index add | remove` and the review page's labels.
//!
//! Adding embeds the one new instance and writes a new index of the old entries (copied as stored, not re-embedded)
//! plus the new one; removing writes one without an entry. Either way the file appears at the index's path by rename,
//! and a running agent takes it over between two windows (its hot replacement). With a dataset folder, the instance
//! is written into it (or taken out of it) in the dataset layout too, so a later full `index build` agrees.

use crate::operator::capture::StoredWindow;
use anyhow::{bail, Context, Result};
use failrag_index::{same_rate, CompositionSettings, EntryRecord, Index, IndexWriter, WriteLock};
use failrag_method::compose::compose_as;
use failrag_method::embedder::Embedder;
use failrag_method::files::{parse_rate, thumbnail_jpeg, write_file_atomically};
use failrag_vlm::AnswerTemplate;
use image::RgbImage;
use std::path::{Path, PathBuf};

/// How long a writer waits for another writer of the same index (a label, `index add | remove | build`).
pub const WRITER_WAIT: std::time::Duration = std::time::Duration::from_secs(60);

/// Takes the writers' lock of `index_path` (see [`WriteLock`]), logging what killed writers had left beside it.
pub fn lock_index(index_path: &Path) -> Result<WriteLock> {
    let lock = WriteLock::acquire(index_path, WRITER_WAIT)?;
    for f in lock.leftovers_removed() {
        tracing::info!(file = %f.display(), "removed what a killed writer of the index left");
    }
    Ok(lock)
}

/// Where the new instance comes from.
pub enum Source {
    /// A window of the capture store: its composite exactly as the encoder saw it, and its stored frames.
    Window(Box<StoredWindow>),
    /// A dataset-layout instance: a folder of frames (composed as the index composes the operation's windows) or one
    /// composed image, of `operation` at `rate_hz`.
    Instance { path: PathBuf, operation: String, rate_hz: f32 },
}

/// What to add.
pub struct Addition {
    pub source: Source,
    pub scenario: String,
    /// The template filled for this scenario (JSON); `None`: the ground truth the index holds for the scenario.
    pub answer_json: Option<String>,
    /// The instance's name; default from the window or the folder.
    pub instance: Option<String>,
    /// The dataset folder to write the instance into as well.
    pub dataset: Option<PathBuf>,
}

/// What was added.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Added {
    pub entry: usize,
    pub entries: usize,
    pub operation: String,
    pub scenario: String,
    pub rate_hz: f32,
    pub instance: String,
    pub new_scenario: bool,
    /// The new index's content id; empty when the file, written and in place, could not be read back.
    pub content_id: String,
    /// Where the instance went in the dataset folder, if one was given.
    pub dataset_path: Option<PathBuf>,
}

/// A scenario name usable as a folder name and in verdicts.
pub fn check_name(what: &str, name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name.len() <= 64
        && name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-' || b == b'.')
        && !name.starts_with('.');
    if !ok {
        bail!("{what} {name:?}: use 1 to 64 letters, digits, _ - or . (not first)");
    }
    Ok(())
}

/// The images of the new instance, checked against the index's composition.
struct Prepared {
    operation: String,
    rate_hz: f32,
    composite: RgbImage,
    frames: Vec<RgbImage>,
    /// The files `frames` were read from, copied into a dataset folder as they are.
    frame_files: Vec<PathBuf>,
    /// The composite is the live encoder's (a captured window), kept beside the frames rather than composed again.
    captured: bool,
    instance: String,
}

fn prepare(index: &Index, source: &Source, name: Option<&str>) -> Result<Prepared> {
    let (operation, rate_hz) = match source {
        Source::Window(w) => (w.meta.operation.clone(), w.meta.rate_hz),
        Source::Instance { operation, rate_hz, .. } => (operation.clone(), *rate_hz),
    };
    let Some(op) = index.meta().operation(&operation) else {
        let known: Vec<&str> = index.meta().operations.iter().map(|o| o.name.as_str()).collect();
        bail!("operation {operation:?} is not in the index (it holds {}); build one that has it", known.join(", "));
    };
    let rates: Vec<f32> = index.records().iter().filter(|r| r.operation == operation).map(|r| r.rate_hz).collect();
    if !rates.iter().any(|r| same_rate(*r, rate_hz)) {
        let mut listed: Vec<String> = rates.iter().map(|r| format!("{r} Hz")).collect();
        listed.dedup();
        bail!(
            "operation {operation:?} has no entries at {rate_hz} Hz (it has {}); a new rate needs a new index build",
            listed.join(", ")
        );
    }
    let settings = index.composition(&operation, rate_hz).unwrap_or(&op.composition).clone();
    match source {
        Source::Window(w) => {
            if w.meta.composition != settings {
                bail!(
                    "window {} was composed {} (another composition than the index's {} for {operation} at {rate_hz} Hz): \
                     it was captured with another index; capture a window with this one",
                    w.key,
                    describe(&w.meta.composition),
                    describe(&settings)
                );
            }
            if w.meta.difference != index.composes_difference(&operation) {
                bail!(
                    "window {} was composed {} frame differences and the index composes {operation} {}: it was \
                     captured with another index; capture a window with this one",
                    w.key,
                    if w.meta.difference { "of" } else { "without" },
                    if w.meta.difference { "without" } else { "of them" }
                );
            }
            // The camera may crop to its own region (its `roi`) where the index has one: then both crop. Whole
            // frames against cropped references, or the other way round, are never alike.
            let region = index.region_of(&operation);
            if w.meta.region.is_some() != region.is_some() {
                bail!(
                    "window {} was {} and the index's {operation} references {}: it was captured with another \
                     index; capture a window with this one",
                    w.key,
                    if w.meta.region.is_some() { "cropped to a region of interest" } else { "of whole frames" },
                    if region.is_some() { "are cropped" } else { "are whole frames" }
                );
            }
            let composite = failrag_process::read_image(&w.composite_path())?;
            check_canvas(&composite, &settings)?;
            let frame_files = w.frame_paths();
            // The store keeps whole frames (the review page shows the region on them): crop them as the live frame
            // embedder did.
            let frames = frame_files
                .iter()
                .map(|p| Ok(crop_to(failrag_process::read_image(p)?, w.meta.region.as_ref())))
                .collect::<Result<Vec<_>>>()?;
            let instance = name.map(str::to_string).unwrap_or_else(|| format!("{}-{}", w.meta.camera, w.key));
            Ok(Prepared { operation, rate_hz, composite, frames, frame_files, captured: true, instance })
        }
        Source::Instance { path, .. } => {
            let stem = path.file_stem().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            let instance = name.map(str::to_string).unwrap_or(stem);
            if path.is_dir() {
                let paths =
                    failrag_process::list_images(path).with_context(|| format!("listing {}", path.display()))?;
                let n = settings.frames_per_window as usize;
                if paths.len() < n {
                    bail!(
                        "{}: {} frames, windows of {operation} at {rate_hz} Hz hold {n}",
                        path.display(),
                        paths.len()
                    );
                }
                let frame_files: Vec<PathBuf> = paths.into_iter().take(n).collect();
                let region = index.region_of(&operation);
                let frames = frame_files
                    .iter()
                    .map(|p| Ok(crop_to(failrag_process::read_image(p)?, region.as_ref())))
                    .collect::<Result<Vec<_>>>()?;
                let refs: Vec<&RgbImage> = frames.iter().collect();
                let composite = compose_as(&refs, &settings, index.composes_difference(&operation));
                Ok(Prepared { operation, rate_hz, composite, frames, frame_files, captured: false, instance })
            } else {
                if index.composes_difference(&operation) {
                    bail!(
                        "{}: the index composes {operation} of frame differences; give the window's frames (a folder), \
                         not a composed image",
                        path.display()
                    );
                }
                if index.region_of(&operation).is_some() {
                    bail!(
                        "{}: the index crops {operation}'s frames to a region of interest; give the window's frames \
                         (a folder), not a composed image",
                        path.display()
                    );
                }
                let composite = failrag_process::read_image(path)?;
                check_canvas(&composite, &settings)?;
                let (frames, frame_files) = (Vec::new(), Vec::new());
                Ok(Prepared { operation, rate_hz, composite, frames, frame_files, captured: false, instance })
            }
        }
    }
}

/// `frame` cropped to `region`, or as it is.
fn crop_to(frame: RgbImage, region: Option<&failrag_index::Region>) -> RgbImage {
    match region {
        Some(r) => failrag_method::compose::crop(&frame, r),
        None => frame,
    }
}

fn describe(c: &CompositionSettings) -> String {
    format!(
        "{} frames as {}x{} tiles of {}x{} on a {} px canvas",
        c.frames_per_window, c.columns, c.rows, c.tile_width, c.tile_height, c.canvas_side
    )
}

fn check_canvas(img: &RgbImage, settings: &CompositionSettings) -> Result<()> {
    if img.dimensions() != (settings.canvas_side, settings.canvas_side) {
        bail!(
            "a composed image of {}x{} px, the index composes {}x{} (another composition): give the frames instead",
            img.width(),
            img.height(),
            settings.canvas_side,
            settings.canvas_side
        );
    }
    Ok(())
}

/// The ground truth of the new entry: the one given (checked against the operation's template) or the one the
/// index holds for the scenario.
fn ground_truth(index: &Index, operation: &str, scenario: &str, answer: Option<&str>) -> Result<(String, bool)> {
    let existing = index.records().iter().find(|r| r.operation == operation && r.scenario == scenario);
    let template_json = index.meta().operation(operation).map(|o| o.template_json.as_str()).unwrap_or("{}");
    let template = AnswerTemplate::parse(template_json)?;
    match (answer, existing) {
        (Some(json), _) => {
            template
                .parse_ground_truth(json)
                .map_err(|e| anyhow::anyhow!("the answer does not fit {operation}'s template: {e}"))?;
            if let Some(e) = existing {
                let same = serde_json::from_str::<serde_json::Value>(json).ok()
                    == serde_json::from_str::<serde_json::Value>(&e.ground_truth_json).ok();
                if !same {
                    bail!(
                        "scenario {scenario:?} of {operation} already has another ground truth in the index; \
                         name a new scenario, or leave out the answer to use the one it has"
                    );
                }
            }
            Ok((json.to_string(), existing.is_none()))
        }
        (None, Some(e)) => Ok((e.ground_truth_json.clone(), false)),
        (None, None) => bail!(
            "scenario {scenario:?} is new to {operation}: give its ground truth (the template filled in) with --answer FILE; \
             the template is {template_json}"
        ),
    }
}

/// Adds one instance to the index at `index_path` (see the module text). Refuses another model, another
/// composition, an unknown operation or rate, a ground truth that does not fit the template, a duplicate name.
pub fn add(index_path: &Path, embedder: &dyn Embedder, addition: &Addition) -> Result<Added> {
    check_name("scenario", &addition.scenario)?;
    // Held from the read to the rename: another writer's change in between would be lost.
    let _lock = lock_index(index_path)?;
    let index = Index::read(index_path).with_context(|| format!("index {}", index_path.display()))?;
    let model = embedder.identity();
    if index.meta().model.sha256 != model.sha256 {
        bail!(
            "the index was built with model {} ({}), this is {} ({}): another model's vectors cannot be mixed in",
            index.meta().model.name,
            short(&index.meta().model.sha256),
            model.name,
            short(&model.sha256)
        );
    }
    failrag_method::preflight::check_compositor(&index)?;
    let p = prepare(&index, &addition.source, addition.instance.as_deref())?;
    check_name("instance", &p.instance)?;
    let (ground_truth_json, new_scenario) =
        ground_truth(&index, &p.operation, &addition.scenario, addition.answer_json.as_deref())?;
    let record = EntryRecord {
        operation: p.operation.clone(),
        scenario: addition.scenario.clone(),
        rate_hz: p.rate_hz,
        instance: p.instance.clone(),
        ground_truth_json,
    };
    // A captured window is one instance whatever it is labelled: taught once, under one scenario (a dataset's
    // instance names are per scenario folder, so there only the same scenario clashes).
    let window = matches!(addition.source, Source::Window(_));
    if let Some(taught) = index.records().iter().find(|r| {
        window
            && r.operation == record.operation
            && same_rate(r.rate_hz, record.rate_hz)
            && r.instance == record.instance
            && r.scenario != record.scenario
    }) {
        bail!(
            "{}/{}: this window is already taught as {:?}; remove that entry first to label it {:?}",
            record.operation,
            record.instance,
            taught.scenario,
            record.scenario
        );
    }
    if index.records().iter().any(|r| {
        r.operation == record.operation
            && r.scenario == record.scenario
            && same_rate(r.rate_hz, record.rate_hz)
            && r.instance == record.instance
    }) {
        bail!(
            "{}/{}/{}: the index already has an instance of that name",
            record.operation,
            record.scenario,
            record.instance
        );
    }
    let dataset_target = match &addition.dataset {
        Some(d) => Some(dataset_target(d, &record)?),
        None => None,
    };
    let embeddings = index.embeddings();
    let vector = embedder.embed(&p.composite, embeddings).context("embedding the new instance")?;
    let frames = if index.has_frame_vectors() {
        p.frames.iter().map(|f| embedder.embed(f, embeddings)).collect::<Result<Vec<_>>>()?
    } else {
        Vec::new()
    };
    // The dataset first: if the index cannot be written, the instance (and whatever folder and ground truth it
    // needed) is taken out of it again.
    let dataset_written = match &dataset_target {
        Some(t) => Some(write_dataset_instance(t, &record, &p)?),
        None => None,
    };
    let written = (|| -> Result<()> {
        let mut w = IndexWriter::like(&index, index_path)?;
        for i in 0..index.len() {
            w.copy_entry(&index, i)?;
        }
        w.push_with_frames(record.clone(), &vector, &frames, Some(&thumbnail_jpeg(&p.composite)?))?;
        w.finish()?;
        Ok(())
    })();
    if let Err(e) = written {
        if let Some(d) = &dataset_written {
            d.undo();
        }
        return Err(e.context(format!("writing {}", index_path.display())));
    }
    // The new file is in place: the entry is taught whatever follows. Reading it back only tells its content id; a
    // failure there is logged, not reported as a failed label.
    let (entries, content_id) = match Index::read(index_path) {
        Ok(out) => (out.len(), out.content_id()),
        Err(e) => {
            tracing::warn!(index = %index_path.display(), error = %e, "entry added, but the new index could not be read back");
            (index.len() + 1, String::new())
        }
    };
    tracing::info!(index = %index_path.display(), operation = %record.operation, scenario = %record.scenario,
        rate_hz = record.rate_hz, instance = %record.instance, entries, content_id = %content_id,
        "entry added to the index");
    let dataset_path = dataset_written.map(|d| d.instance);
    Ok(Added {
        entry: index.len(),
        entries,
        operation: record.operation,
        scenario: record.scenario,
        rate_hz: record.rate_hz,
        instance: record.instance,
        new_scenario,
        content_id,
        dataset_path,
    })
}

fn short(sha: &str) -> &str {
    sha.get(..12).unwrap_or(sha)
}

/// Where an instance goes in the dataset layout, after checking the operation is there and the scenario's ground
/// truth (if the folder has one) is the same.
struct DatasetTarget {
    scenario_dir: PathBuf,
    rate_dir: PathBuf,
    write_ground_truth: bool,
}

fn dataset_target(dataset: &Path, record: &EntryRecord) -> Result<DatasetTarget> {
    let op_dir = dataset.join(&record.operation);
    if !op_dir.join("template.json").is_file() {
        bail!("dataset {}: no operation {} (its template.json is missing)", dataset.display(), record.operation);
    }
    let scenario_dir = op_dir.join(&record.scenario);
    let gt = scenario_dir.join("ground_truth.json");
    let write_ground_truth = match std::fs::read_to_string(&gt) {
        Ok(text) => {
            let same = serde_json::from_str::<serde_json::Value>(&text).ok()
                == serde_json::from_str::<serde_json::Value>(&record.ground_truth_json).ok();
            if !same {
                bail!("{}: another ground truth than the index's for this scenario", gt.display());
            }
            false
        }
        Err(_) => true,
    };
    // An existing rate folder of the same rate keeps its spelling (2hz, 2.0hz).
    let rate_dir = std::fs::read_dir(&scenario_dir)
        .ok()
        .and_then(|d| {
            d.filter_map(|e| e.ok().map(|e| e.path())).find(|p| {
                p.is_dir()
                    && p.file_name()
                        .and_then(|n| n.to_str())
                        .and_then(parse_rate)
                        .is_some_and(|r| same_rate(r, record.rate_hz))
            })
        })
        .unwrap_or_else(|| scenario_dir.join(format!("{}hz", record.rate_hz)));
    let target = rate_dir.join(format!("{}.png", record.instance));
    if target.exists() || rate_dir.join(&record.instance).exists() {
        bail!("{}: the dataset already has an instance of that name", target.display());
    }
    Ok(DatasetTarget { scenario_dir, rate_dir, write_ground_truth })
}

/// What writing an instance into the dataset made, so that a label whose index write fails can take all of it out
/// again: a scenario or rate folder left behind without its instance would make the next `index build` refuse the
/// dataset.
struct DatasetWritten {
    /// The instance: its composed image, or its folder of frames.
    instance: PathBuf,
    /// The new scenario's ground truth, when this write made it.
    ground_truth: Option<PathBuf>,
    /// The folders this write made, deepest first.
    made_dirs: Vec<PathBuf>,
}

impl DatasetWritten {
    /// Takes out what the write made (and only that), deepest first.
    fn undo(&self) {
        if self.instance.is_dir() {
            // A folder this write made (the name was free: `dataset_target`).
            let _ = std::fs::remove_dir_all(&self.instance);
        } else {
            let _ = std::fs::remove_file(&self.instance);
        }
        if let Some(gt) = &self.ground_truth {
            let _ = std::fs::remove_file(gt);
        }
        for dir in &self.made_dirs {
            // Only if empty: another instance written meanwhile keeps its folder.
            let _ = std::fs::remove_dir(dir);
        }
    }
}

/// Writes the instance in the dataset layout, and a new scenario's ground truth. An instance with frames becomes a
/// folder `<rate>hz/<instance>/` of its frame files, copied as they are, so that a later `index build
/// --frame-vectors` gives the entry frame vectors (frames mode retrieves it); a captured window's folder also keeps
/// its composite as the live encoder saw it (`composite.png`, which the build embeds as it is). One without frames is
/// `<rate>hz/<instance>.png`. A failure part-way takes out what it had made.
fn write_dataset_instance(t: &DatasetTarget, record: &EntryRecord, p: &Prepared) -> Result<DatasetWritten> {
    let made_dirs: Vec<PathBuf> = [&t.rate_dir, &t.scenario_dir].into_iter().filter(|d| !d.exists()).cloned().collect();
    let instance = match p.frame_files.is_empty() {
        true => t.rate_dir.join(format!("{}.png", record.instance)),
        false => t.rate_dir.join(&record.instance),
    };
    let mut written = DatasetWritten { instance, ground_truth: None, made_dirs };
    let result = (|| -> Result<()> {
        std::fs::create_dir_all(&t.rate_dir).with_context(|| format!("creating {}", t.rate_dir.display()))?;
        if t.write_ground_truth {
            let text =
                serde_json::to_string_pretty(&serde_json::from_str::<serde_json::Value>(&record.ground_truth_json)?)?;
            let path = t.scenario_dir.join("ground_truth.json");
            write_file_atomically(&path, text.as_bytes()).with_context(|| format!("writing {}", path.display()))?;
            written.ground_truth = Some(path);
        }
        let png = |img: &RgbImage| -> Result<Vec<u8>> {
            let mut png = Vec::new();
            img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
            Ok(png)
        };
        if p.frame_files.is_empty() {
            return write_file_atomically(&written.instance, &png(&p.composite)?)
                .with_context(|| format!("writing {}", written.instance.display()));
        }
        // Made whole beside the rate folder's instances, then renamed into place: a build never sees half of it.
        let partial = t.rate_dir.join(format!(".{}.partial-{}", record.instance, std::process::id()));
        let _ = std::fs::remove_dir_all(&partial);
        let made = (|| -> Result<()> {
            std::fs::create_dir(&partial).with_context(|| format!("creating {}", partial.display()))?;
            for (i, f) in p.frame_files.iter().enumerate() {
                // The frames' order is their names' order, whatever the source called them.
                let ext = f.extension().and_then(|e| e.to_str()).unwrap_or("png");
                let to = partial.join(format!("frame-{i:02}.{ext}"));
                std::fs::copy(f, &to).with_context(|| format!("copying {} to {}", f.display(), to.display()))?;
            }
            if p.captured {
                let to = partial.join(failrag_tools::dataset::INSTANCE_COMPOSITE);
                std::fs::write(&to, png(&p.composite)?).with_context(|| format!("writing {}", to.display()))?;
            }
            std::fs::rename(&partial, &written.instance)
                .with_context(|| format!("renaming {} to {}", partial.display(), written.instance.display()))
        })();
        if made.is_err() {
            let _ = std::fs::remove_dir_all(&partial);
        }
        made
    })();
    match result {
        Ok(()) => Ok(written),
        Err(e) => {
            written.undo();
            Err(e)
        }
    }
}

/// Which entry to take out.
pub enum Selector {
    Entry(usize),
    /// operation, scenario, instance name.
    Named {
        operation: String,
        scenario: String,
        instance: String,
    },
}

/// What was removed.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Removed {
    pub record: EntryRecord,
    pub entries: usize,
    pub content_id: String,
    pub dataset_path: Option<PathBuf>,
}

/// Writes the index at `index_path` without one entry (the others copied as stored). Refuses to take out the last
/// entry of an operation at a rate: cameras sampling at that rate would have nothing to retrieve.
pub fn remove(index_path: &Path, selector: &Selector, dataset: Option<&Path>) -> Result<Removed> {
    let _lock = lock_index(index_path)?;
    let index = Index::read(index_path).with_context(|| format!("index {}", index_path.display()))?;
    let at = match selector {
        Selector::Entry(i) if *i < index.len() => *i,
        Selector::Entry(i) => bail!("the index has entries 0..{}, not {i}", index.len()),
        Selector::Named { operation, scenario, instance } => index
            .records()
            .iter()
            .position(|r| &r.operation == operation && &r.scenario == scenario && &r.instance == instance)
            .with_context(|| format!("no entry {operation}/{scenario}/{instance} in the index"))?,
    };
    let record = index.records()[at].clone();
    let others_at_rate = index
        .records()
        .iter()
        .enumerate()
        .filter(|(i, r)| *i != at && r.operation == record.operation && same_rate(r.rate_hz, record.rate_hz))
        .count();
    if others_at_rate == 0 {
        bail!(
            "entry {at} is the last of {} at {} Hz: cameras at that rate would have nothing to retrieve",
            record.operation,
            record.rate_hz
        );
    }
    let mut w = IndexWriter::like(&index, index_path)?;
    for i in (0..index.len()).filter(|&i| i != at) {
        w.copy_entry(&index, i)?;
    }
    w.finish().with_context(|| format!("writing {}", index_path.display()))?;
    let dataset_path = match dataset {
        Some(d) => remove_dataset_instance(d, &record)?,
        None => None,
    };
    let (entries, content_id) = match Index::read(index_path) {
        Ok(out) => (out.len(), out.content_id()),
        Err(e) => {
            tracing::warn!(index = %index_path.display(), error = %e, "entry removed, but the new index could not be read back");
            (index.len() - 1, String::new())
        }
    };
    tracing::info!(index = %index_path.display(), operation = %record.operation, scenario = %record.scenario,
        instance = %record.instance, entries, "entry removed from the index");
    Ok(Removed { record, entries, content_id, dataset_path })
}

/// Takes the instance out of the dataset folder (a composed image or a frame folder), and then empty rate and
/// scenario folders, which `index build` would refuse.
fn remove_dataset_instance(dataset: &Path, record: &EntryRecord) -> Result<Option<PathBuf>> {
    let scenario_dir = dataset.join(&record.operation).join(&record.scenario);
    let Ok(rates) = std::fs::read_dir(&scenario_dir) else { return Ok(None) };
    for rate_dir in rates.filter_map(|e| e.ok().map(|e| e.path())) {
        let Some(r) = rate_dir.file_name().and_then(|n| n.to_str()).and_then(parse_rate) else { continue };
        if !same_rate(r, record.rate_hz) {
            continue;
        }
        let Ok(entries) = std::fs::read_dir(&rate_dir) else { continue };
        for p in entries.filter_map(|e| e.ok().map(|e| e.path())) {
            let stem = p.file_stem().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            if stem != record.instance || !(p.is_dir() || failrag_process::is_image(&p)) {
                continue;
            }
            if p.is_dir() {
                std::fs::remove_dir_all(&p)?;
            } else {
                std::fs::remove_file(&p)?;
            }
            remove_if_empty(&rate_dir, &[]);
            remove_if_empty(&scenario_dir, &["ground_truth.json"]);
            return Ok(Some(p));
        }
    }
    Ok(None)
}

/// Removes `dir` if it holds nothing but the files named in `besides`.
fn remove_if_empty(dir: &Path, besides: &[&str]) {
    let Ok(d) = std::fs::read_dir(dir) else { return };
    let names: Vec<String> = d.filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().into_owned()).collect();
    if names.iter().all(|n| besides.contains(&n.as_str())) {
        let _ = std::fs::remove_dir_all(dir);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture(rel: &str) -> PathBuf {
        PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into()))
            .join("../tests/fixtures")
            .join(rel)
    }

    /// An encoder of the index's model whose vectors have the wrong length: the index write fails after the
    /// dataset write, the fault a full disk or a bad model file would cause at that point.
    struct WrongLength(failrag_clip::ClipEncoder);

    impl Embedder for WrongLength {
        fn embed_raw(&self, image: &RgbImage) -> Result<Vec<f32>> {
            let mut v = Embedder::embed_raw(&self.0, image)?;
            v.pop();
            Ok(v)
        }
        fn identity(&self) -> failrag_index::ModelIdentity {
            Embedder::identity(&self.0)
        }
    }

    /// A label whose index write fails leaves the dataset as it was: no image, and no new scenario folder, rate
    /// folder or ground truth that would make the next `index build` refuse the dataset.
    #[test]
    fn a_label_that_fails_leaves_the_dataset_as_it_was() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (index_path, encoder) = fixture_index(dir.path());
        let dataset = dir.path().join("dataset");
        copy_dir(&fixture("dataset"), &dataset);
        let before = listing(&dataset);
        let answer =
            std::fs::read_to_string(fixture("dataset/pick_place/box_dropped/ground_truth.json")).expect("ground truth");
        let addition = Addition {
            source: Source::Instance {
                path: fixture("dataset/pick_place/normal/2.5hz/i0"),
                operation: "pick_place".into(),
                rate_hz: 2.5,
            },
            scenario: "pallet_tipped".into(),
            answer_json: Some(answer),
            instance: Some("taught".into()),
            dataset: Some(dataset.clone()),
        };
        let index_before = std::fs::read(&index_path).expect("index");
        let err = format!("{:#}", add(&index_path, &WrongLength(encoder), &addition).expect_err("write fails"));
        assert!(err.contains("dimensions"), "{err}");
        assert_eq!(listing(&dataset), before, "the dataset changed");
        assert_eq!(std::fs::read(&index_path).expect("index"), index_before, "the index changed");
        failrag_tools::dataset::Dataset::scan(&dataset).expect("the dataset still builds");
    }

    fn fixture_index(dir: &Path) -> (PathBuf, failrag_clip::ClipEncoder) {
        let index_path = dir.join("cell.fidx");
        let embedder = failrag_method::embedder::load_encoder(
            &fixture("models/clip-vit-tiny-untrained-random-init.onnx"),
            1,
            &failrag_clip::LoadOptions::default(),
        )
        .expect("fixture model");
        let dataset = failrag_tools::dataset::Dataset::scan(&fixture("dataset")).expect("fixture dataset");
        failrag_tools::dataset::build_index(
            &dataset,
            &embedder,
            &index_path,
            &failrag_tools::dataset::BuildOptions {
                element: failrag_index::ElementType::F32,
                embeddings: failrag_index::Embeddings::Unit,
                frame_vectors: false,
                difference: &[],
                regions: &[],
            },
            |_| {},
        )
        .expect("build");
        (index_path, embedder)
    }

    fn copy_dir(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).expect("mkdir");
        for e in std::fs::read_dir(from).expect("dir").flatten() {
            let target = to.join(e.file_name());
            if e.path().is_dir() {
                copy_dir(&e.path(), &target);
            } else {
                std::fs::copy(e.path(), target).expect("copy");
            }
        }
    }

    /// Every path below `dir` with its size, sorted.
    fn listing(dir: &Path) -> Vec<(PathBuf, u64)> {
        let mut out = Vec::new();
        let mut stack = vec![dir.to_path_buf()];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).expect("dir").flatten() {
                let p = e.path();
                let len = e.metadata().map(|m| m.len()).unwrap_or(0);
                if p.is_dir() {
                    stack.push(p.clone());
                }
                out.push((p, len));
            }
        }
        out.sort();
        out
    }

    /// Writers of one index at the same moment — labels on the page, `index add`, `index remove` — each read the
    /// index, write a copy with their change and rename it into place; without the writers' lock the last rename
    /// wins and the others' changes are lost while each reports success. With it, every change survives.
    #[test]
    fn concurrent_writers_of_one_index_all_keep_their_change() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (index_path, embedder) = fixture_index(dir.path());
        let before = Index::read(&index_path).expect("read").len();
        let embedder: std::sync::Arc<dyn Embedder> = std::sync::Arc::new(embedder);
        let writers: Vec<_> = (0..4)
            .map(|i| {
                let (index_path, embedder) = (index_path.clone(), std::sync::Arc::clone(&embedder));
                let source = fixture(&format!("dataset/pick_place/normal/2.5hz/i{}", i % 3));
                std::thread::spawn(move || {
                    let addition = Addition {
                        source: Source::Instance { path: source, operation: "pick_place".into(), rate_hz: 2.5 },
                        scenario: "normal".into(),
                        answer_json: None,
                        instance: Some(format!("taught{i}")),
                        dataset: None,
                    };
                    add(&index_path, embedder.as_ref(), &addition).map(|_| ())
                })
            })
            .collect();
        for w in writers {
            w.join().expect("writer thread").expect("added");
        }
        let after = Index::read(&index_path).expect("read");
        assert_eq!(after.len(), before + 4, "every writer's entry survives");
        for i in 0..4 {
            assert!(after.records().iter().any(|r| r.instance == format!("taught{i}")), "taught{i} lost");
        }
        // A remove beside another add: both changes stay.
        let remover = {
            let index_path = index_path.clone();
            std::thread::spawn(move || {
                let selector = Selector::Named {
                    operation: "pick_place".into(),
                    scenario: "normal".into(),
                    instance: "taught0".into(),
                };
                remove(&index_path, &selector, None).map(|_| ())
            })
        };
        let addition = Addition {
            source: Source::Instance {
                path: fixture("dataset/pick_place/box_dropped/2.5hz/i0"),
                operation: "pick_place".into(),
                rate_hz: 2.5,
            },
            scenario: "box_dropped".into(),
            answer_json: None,
            instance: Some("taught4".into()),
            dataset: None,
        };
        add(&index_path, embedder.as_ref(), &addition).expect("added");
        remover.join().expect("remover thread").expect("removed");
        let last = Index::read(&index_path).expect("read");
        let names: Vec<&str> = last.records().iter().map(|r| r.instance.as_str()).collect();
        assert!(!names.contains(&"taught0") && names.contains(&"taught4"), "{names:?}");
        assert_eq!(last.len(), before + 4);
    }

    /// Entries go one by one until one is left of the operation at its rate: that one stays, the refusal names the
    /// rate, and the index file is not touched.
    #[test]
    fn the_last_entry_of_a_rate_is_not_removed() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (index_path, _) = fixture_index(dir.path());
        let start = Index::read(&index_path).expect("read").len();
        assert!(start >= 2, "the fixture has {start} entries");
        for left in (2..=start).rev() {
            let removed = remove(&index_path, &Selector::Entry(0), None).expect("not the last yet");
            assert_eq!(removed.entries, left - 1);
        }
        let before = std::fs::read(&index_path).expect("index");
        let err = format!("{:#}", remove(&index_path, &Selector::Entry(0), None).expect_err("the last one"));
        assert!(err.contains("is the last of pick_place at 2.5 Hz"), "{err}");
        assert_eq!(std::fs::read(&index_path).expect("index"), before, "a refused remove wrote the index");
        assert_eq!(Index::read(&index_path).expect("read").len(), 1);
    }

    #[test]
    fn names_are_folder_safe() {
        for ok in ["box_dropped", "stack-slid.2", "A1"] {
            assert!(check_name("scenario", ok).is_ok(), "{ok}");
        }
        for bad in ["", "../x", "a/b", ".hidden", "with space", &"x".repeat(65)] {
            assert!(check_name("scenario", bad).is_err(), "{bad}");
        }
    }
}
