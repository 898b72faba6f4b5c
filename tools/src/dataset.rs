//! The labelled dataset layout and `failrag-agent index build`.
//!
//! ```text
//! DATASET/
//!   <operation>/
//!     operation.toml          frames_per_window = 8   (optional: canvas_side = 448, and a
//!                             [frames_per_rate] table, e.g. "2hz" = 25, for rates whose windows hold another N)
//!     template.json           the operation's answer template
//!     <scenario>/
//!       ground_truth.json     the template filled for this scenario
//!       <rate>hz/             sampling rate, e.g. 2hz, 0.5hz, 0.05hz
//!         <instance>/         a folder of frames (.png/.jpg) sampled at that rate, in name order
//!                             (with a composite.png in it: a captured window, see [`INSTANCE_COMPOSITE`])
//!         <instance>.png      or one already composed time-sequence image
//! ```

use anyhow::{bail, Context, Result};
use failrag_index::{
    same_rate, CompositionSettings, ElementType, Embeddings, EntryRecord, IndexSettings, IndexWriter, OperationRegion,
    OperationSettings, RateComposition, Region,
};
use failrag_method::compose::{plan_composition, DEFAULT_CANVAS_SIDE};
use failrag_method::embedder::Embedder;
use failrag_method::files::{name_of, parse_rate, thumbnail_jpeg};
use failrag_vlm::AnswerTemplate;
use image::RgbImage;
use serde::Deserialize;
use std::path::{Path, PathBuf};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct OperationFile {
    frames_per_window: u32,
    #[serde(default)]
    canvas_side: Option<u32>,
    /// N for the rates named here (rate folder names), `frames_per_window` for the others.
    #[serde(default)]
    frames_per_rate: std::collections::BTreeMap<String, u32>,
}

impl OperationFile {
    /// The rates of `frames_per_rate`, parsed and checked.
    fn per_rate(&self, op: &str) -> Result<Vec<(f32, u32)>> {
        let mut out: Vec<(f32, u32)> = Vec::new();
        for (name, &n) in &self.frames_per_rate {
            let rate = parse_rate(name)
                .with_context(|| format!("operation {op}: frames_per_rate key {name:?} is not a rate like 2hz"))?;
            check_frames(op, n).with_context(|| format!("frames_per_rate.{name}"))?;
            if out.iter().any(|(r, _)| same_rate(*r, rate)) {
                bail!("operation {op}: frames_per_rate names {name} twice");
            }
            out.push((rate, n));
        }
        Ok(out)
    }
}

fn check_frames(op: &str, n: u32) -> Result<()> {
    if !(1..=failrag_method::compose::MAX_FRAMES_PER_WINDOW as u32).contains(&n) {
        bail!("operation {op}: frames per window must be 1..=25, got {n}");
    }
    Ok(())
}

/// One instance to embed.
#[derive(Debug, Clone)]
pub struct InstanceSource {
    pub record: EntryRecord,
    pub kind: InstanceKind,
}

#[derive(Debug, Clone)]
pub enum InstanceKind {
    /// A folder of frames, composed as the index composes the operation's windows.
    Frames(Vec<PathBuf>),
    /// One already composed image.
    Composed(PathBuf),
    /// A window the agent captured and was taught: a folder of its frames (as the capture store kept them, for
    /// frame vectors) and its composite exactly as the live encoder saw it, [`INSTANCE_COMPOSITE`], which a build
    /// embeds as it is rather than composing the kept frames again (they were shrunk and JPEG-encoded).
    Captured { composite: PathBuf, frames: Vec<PathBuf> },
}

/// The file in an instance folder that makes it a captured window: the composite as the live encoder saw it.
pub const INSTANCE_COMPOSITE: &str = "composite.png";

impl InstanceKind {
    /// The instance's frames, one by one (none for a composed image).
    pub fn frames(&self) -> &[PathBuf] {
        match self {
            Self::Frames(f) | Self::Captured { frames: f, .. } => f,
            Self::Composed(_) => &[],
        }
    }
}

/// The dataset, read and checked, before any embedding.
#[derive(Debug)]
pub struct Dataset {
    /// Each operation with the composition of its `frames_per_window`.
    pub operations: Vec<OperationSettings>,
    /// The compositions of the rates that `frames_per_rate` gives another N.
    pub rate_compositions: Vec<RateComposition>,
    pub instances: Vec<InstanceSource>,
}

/// A digest of a dataset folder as it is on disk: every file below `root` (its path relative to `root`, its length
/// and its bytes' SHA-256), in path order, and how many files that is. Two evaluations with the same digest read the
/// same images, labels and templates; eval's `manifest.json` records it, so a figure can be traced to its data.
pub fn dataset_digest(root: &Path) -> Result<(String, usize)> {
    use sha2::{Digest, Sha256};
    let mut files = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).with_context(|| format!("reading {}", dir.display()))? {
            let e = e.with_context(|| format!("reading {}", dir.display()))?;
            let kind = e.file_type().with_context(|| format!("reading {}", e.path().display()))?;
            if kind.is_dir() {
                stack.push(e.path());
            } else {
                files.push(e.path());
            }
        }
    }
    files.sort();
    let mut h = Sha256::new();
    for f in &files {
        let bytes = std::fs::read(f).with_context(|| format!("reading {}", f.display()))?;
        let rel = f.strip_prefix(root).unwrap_or(f);
        h.update(rel.to_string_lossy().as_bytes());
        h.update([0]);
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(Sha256::digest(&bytes));
    }
    Ok((h.finalize().iter().map(|b| format!("{b:02x}")).collect(), files.len()))
}

fn sorted_dirs(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    v.sort();
    Ok(v)
}

fn read_image(p: &Path) -> Result<RgbImage> {
    failrag_process::read_image(p).map_err(anyhow::Error::from)
}

impl Dataset {
    /// Reads the layout and checks every template and ground truth, without decoding frames.
    pub fn scan(root: &Path) -> Result<Self> {
        let mut operations = Vec::new();
        let mut rate_compositions = Vec::new();
        let mut instances = Vec::new();
        for op_dir in sorted_dirs(root)? {
            let op = name_of(&op_dir);
            let op_file: OperationFile = toml::from_str(
                &std::fs::read_to_string(op_dir.join("operation.toml"))
                    .with_context(|| format!("operation {op}: reading operation.toml"))?,
            )
            .with_context(|| format!("operation {op}: parsing operation.toml"))?;
            check_frames(&op, op_file.frames_per_window).context("frames_per_window")?;
            let per_rate = op_file.per_rate(&op)?;
            let frames_at = |rate: f32| {
                per_rate.iter().find(|(r, _)| same_rate(*r, rate)).map_or(op_file.frames_per_window, |(_, n)| *n)
            };
            let mut rates_seen: Vec<f32> = Vec::new();
            let template_json = std::fs::read_to_string(op_dir.join("template.json"))
                .with_context(|| format!("operation {op}: reading template.json"))?;
            let template = AnswerTemplate::parse(&template_json)
                .map_err(anyhow::Error::from)
                .with_context(|| format!("operation {op}: template.json"))?;
            let mut first_frame: Option<PathBuf> = None;
            for sc_dir in sorted_dirs(&op_dir)? {
                let scenario = name_of(&sc_dir);
                let gt_path = sc_dir.join("ground_truth.json");
                let ground_truth_json = std::fs::read_to_string(&gt_path)
                    .with_context(|| format!("{op}/{scenario}: reading ground_truth.json"))?;
                template
                    .parse_ground_truth(&ground_truth_json)
                    .map_err(anyhow::Error::from)
                    .with_context(|| format!("{op}/{scenario}/ground_truth.json"))?;
                for rate_dir in sorted_dirs(&sc_dir)? {
                    let rate_name = name_of(&rate_dir);
                    let rate_hz = parse_rate(&rate_name).with_context(|| {
                        format!("{op}/{scenario}/{rate_name}: rate folders are named like 2hz or 0.5hz")
                    })?;
                    let n = frames_at(rate_hz) as usize;
                    if !rates_seen.iter().any(|r| same_rate(*r, rate_hz)) {
                        rates_seen.push(rate_hz);
                    }
                    let mut entries: Vec<PathBuf> =
                        std::fs::read_dir(&rate_dir)?.filter_map(|e| e.ok().map(|e| e.path())).collect();
                    entries.sort();
                    let mut in_rate = 0usize;
                    for inst in entries {
                        // Hidden names are not instances: a writer's folder being made, an editor's backup.
                        if inst.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.')) {
                            continue;
                        }
                        let instance = inst.file_stem().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                        let kind = if inst.is_dir() {
                            let (composite, frames): (Vec<PathBuf>, Vec<PathBuf>) = failrag_process::list_images(&inst)
                                .with_context(|| format!("listing {}", inst.display()))?
                                .into_iter()
                                .partition(|p| p.file_name().is_some_and(|n| n == INSTANCE_COMPOSITE));
                            if frames.len() < n {
                                bail!(
                                    "{}: {} frames, the operation needs {n} per window",
                                    inst.display(),
                                    frames.len()
                                );
                            }
                            if frames.len() > n {
                                tracing::warn!(instance = %inst.display(), frames = frames.len(), used = n,
                                    "instance has more frames than a window; using the first");
                            }
                            let frames: Vec<PathBuf> = frames.into_iter().take(n).collect();
                            first_frame.get_or_insert_with(|| frames[0].clone());
                            match composite.into_iter().next() {
                                Some(composite) => InstanceKind::Captured { composite, frames },
                                None => InstanceKind::Frames(frames),
                            }
                        } else if failrag_process::is_image(&inst) {
                            InstanceKind::Composed(inst.clone())
                        } else {
                            continue;
                        };
                        let record = EntryRecord {
                            operation: op.clone(),
                            scenario: scenario.clone(),
                            rate_hz,
                            instance,
                            ground_truth_json: ground_truth_json.clone(),
                        };
                        instances.push(InstanceSource { record, kind });
                        in_rate += 1;
                    }
                    if in_rate == 0 {
                        bail!(
                            "{}: a rate folder without instances (frame folders or composed images)",
                            rate_dir.display()
                        );
                    }
                }
            }
            // The grid is planned from the operation's frame size, so live frames of the same camera tile alike.
            let (w, h) = match &first_frame {
                Some(p) => read_image(p)?.dimensions(),
                None => (4, 3),
            };
            let canvas_side = op_file.canvas_side.unwrap_or(DEFAULT_CANVAS_SIDE);
            for &(rate_hz, n) in &per_rate {
                if !rates_seen.iter().any(|r| same_rate(*r, rate_hz)) {
                    bail!("operation {op}: operation.toml gives frames_per_rate for {rate_hz} Hz, but no scenario has that rate");
                }
                if n != op_file.frames_per_window {
                    let composition = plan_composition(n, w, h, canvas_side);
                    rate_compositions.push(RateComposition { operation: op.clone(), rate_hz, composition });
                }
            }
            let composition = plan_composition(op_file.frames_per_window, w, h, canvas_side);
            operations.push(OperationSettings { name: op, template_json, composition });
        }
        if instances.is_empty() {
            bail!("dataset {} holds no instances (see 'Dataset layout' in docs/operator-manual.md)", root.display());
        }
        Ok(Self { operations, rate_compositions, instances })
    }

    /// How windows of `operation` at `rate_hz` are composed: as [`failrag_index::Index::composition`] will say.
    pub fn composition(&self, operation: &str, rate_hz: f32) -> Option<&CompositionSettings> {
        let per_rate =
            self.rate_compositions.iter().find(|rc| rc.operation == operation && same_rate(rc.rate_hz, rate_hz));
        per_rate
            .map(|rc| &rc.composition)
            .or_else(|| self.operations.iter().find(|o| o.name == operation).map(|o| &o.composition))
    }

    /// The composition of an instance's window.
    pub fn composition_of(&self, record: &EntryRecord) -> Result<&CompositionSettings> {
        self.composition(&record.operation, record.rate_hz).context("instance of an operation without settings")
    }
}

/// The composed image of an instance, exactly as live windows are composed.
pub fn instance_image(inst: &InstanceSource, settings: &CompositionSettings) -> Result<RgbImage> {
    instance_image_as(inst, settings, &FramePrep::default())
}

/// How an instance's frames are prepared before they are composed: cropped to a region of interest, composed of
/// their differences from the first.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FramePrep {
    /// Compose each frame's difference from the window's first ([`failrag_method::compose::difference_tiles`]).
    pub difference: bool,
    /// Crop every frame to this region of interest before it is tiled or embedded alone.
    pub region: Option<Region>,
}

impl FramePrep {
    /// One frame as it is prepared before it is tiled or embedded alone: cropped to the region of interest, if any.
    pub fn frame(&self, img: RgbImage) -> RgbImage {
        match &self.region {
            Some(region) => failrag_method::compose::crop(&img, region),
            None => img,
        }
    }

    /// What an embedding cache key adds for this preparation (empty for none), so that two preparations of the same
    /// files never share a cached vector. A single frame is never differenced: only its region counts for it.
    pub fn cache_tag(&self, single_frame: bool) -> String {
        let mut tag = String::new();
        if self.difference && !single_frame {
            tag.push_str("/difference");
        }
        if let Some(r) = self.region {
            tag.push_str(&format!("/roi={r}"));
        }
        tag
    }
}

/// [`instance_image`] with its frames prepared as `prep` says. A captured window's composite is embedded as it is
/// (it is what the live encoder saw, differences or not); one stored as a composed image alone has no frames to
/// prepare, so it is refused when `prep` asks for anything.
pub fn instance_image_as(inst: &InstanceSource, settings: &CompositionSettings, prep: &FramePrep) -> Result<RgbImage> {
    match &inst.kind {
        InstanceKind::Captured { composite: p, .. } => read_image(p),
        InstanceKind::Composed(p) if *prep == FramePrep::default() => read_image(p),
        InstanceKind::Composed(p) => {
            bail!("{}: one composed image has no frames to crop or take differences of", p.display())
        }
        InstanceKind::Frames(paths) => {
            let frames = paths.iter().map(|p| Ok(prep.frame(read_image(p)?))).collect::<Result<Vec<_>>>()?;
            let refs: Vec<&RgbImage> = frames.iter().collect();
            Ok(failrag_method::compose::compose_as(&refs, settings, prep.difference))
        }
    }
}

/// How `index build` writes the index.
#[derive(Debug, Clone, Copy)]
pub struct BuildOptions<'a> {
    pub element: ElementType,
    pub embeddings: Embeddings,
    /// Also store each frame's embedding.
    pub frame_vectors: bool,
    /// Operations whose windows are composed of frame differences.
    pub difference: &'a [String],
    /// Operations whose frames are cropped to a region of interest before they are tiled or embedded alone.
    pub regions: &'a [OperationRegion],
}

/// Embeds every instance (and, with `frame_vectors`, each of its frames, for retrieval frame by frame; the
/// operations in `difference` composed of frame differences, every frame of those in `regions` cropped) and writes the index atomically (nothing appears at `out` unless every instance
/// succeeded). `progress` is called after each instance.
pub fn build_index(
    dataset: &Dataset,
    embedder: &dyn Embedder,
    out: &Path,
    options: &BuildOptions<'_>,
    mut progress: impl FnMut(&EntryRecord),
) -> Result<()> {
    let BuildOptions { element, embeddings, frame_vectors, difference, regions } = *options;
    let settings = IndexSettings { embeddings, rate_compositions: dataset.rate_compositions.clone() };
    let mut writer = IndexWriter::create(out, embedder.identity(), dataset.operations.clone(), element)?
        .with_settings(settings)?
        .with_compositor(failrag_method::compose::COMPOSITOR_VERSION)
        .with_difference(difference)?
        .with_regions(regions)?;
    for inst in &dataset.instances {
        let composition = dataset.composition_of(&inst.record)?;
        let region = regions.iter().find(|r| r.operation == inst.record.operation).map(|r| r.region);
        let plain = FramePrep { difference: false, region };
        let img = instance_image_as(inst, composition, &plain)?;
        // The VLM's example is the window as a person sees it; the encoder sees what the index says.
        let differences = match difference.contains(&inst.record.operation) {
            true => Some(instance_image_as(inst, composition, &FramePrep { difference: true, region })?),
            false => None,
        };
        let v = embedder.embed(differences.as_ref().unwrap_or(&img), embeddings).with_context(|| {
            format!("embedding {}/{}/{}", inst.record.operation, inst.record.scenario, inst.record.instance)
        })?;
        let mut frames = Vec::new();
        if frame_vectors {
            for p in inst.kind.frames() {
                let v = embedder
                    .embed(&plain.frame(read_image(p)?), embeddings)
                    .with_context(|| format!("embedding {}", p.display()))?;
                frames.push(v);
            }
        }
        writer.push_with_frames(inst.record.clone(), &v, &frames, Some(&thumbnail_jpeg(&img)?))?;
        progress(&inst.record);
    }
    writer.finish()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scan_explains_what_is_missing() {
        let dir = tempfile::tempdir().expect("tempdir");
        let op = dir.path().join("pick");
        std::fs::create_dir_all(op.join("normal/2hz/i0")).expect("mkdir");
        std::fs::write(op.join("operation.toml"), "frames_per_window = 2\n").expect("write");
        let err = format!("{:#}", Dataset::scan(dir.path()).expect_err("no template"));
        assert!(err.contains("template.json"), "{err}");
        std::fs::write(
            op.join("template.json"),
            r#"{"overall_operation": {"status": "normal | anomalous | unknown"}}"#,
        )
        .expect("write");
        std::fs::write(op.join("normal/ground_truth.json"), r#"{"overall_operation": {"status": "normal"}}"#)
            .expect("write");
        RgbImage::new(8, 6).save(op.join("normal/2hz/i0/f0.png")).expect("save");
        let err = format!("{:#}", Dataset::scan(dir.path()).expect_err("too few frames"));
        assert!(err.contains("needs 2"), "{err}");
        RgbImage::new(8, 6).save(op.join("normal/2hz/i0/f1.png")).expect("save");
        let ds = Dataset::scan(dir.path()).expect("valid");
        assert_eq!(ds.instances.len(), 1);
        assert_eq!(ds.instances[0].record.rate_hz, 2.0);
        assert_eq!(ds.composition("pick", 2.0).expect("settings").frames_per_window, 2);

        // Another N at one rate: that rate's instances need that many frames, the others keep the default.
        std::fs::create_dir_all(op.join("normal/0.5hz/i0")).expect("mkdir");
        for f in 0..2 {
            RgbImage::new(8, 6).save(op.join(format!("normal/0.5hz/i0/f{f}.png"))).expect("save");
        }
        std::fs::write(op.join("operation.toml"), "frames_per_window = 2\n[frames_per_rate]\n\"2hz\" = 3\n")
            .expect("write");
        let err = format!("{:#}", Dataset::scan(dir.path()).expect_err("2 Hz needs 3"));
        assert!(err.contains("2hz/i0") && err.contains("needs 3"), "{err}");
        RgbImage::new(8, 6).save(op.join("normal/2hz/i0/f2.png")).expect("save");
        let ds = Dataset::scan(dir.path()).expect("valid");
        assert_eq!(ds.composition("pick", 2.0).map(|c| c.frames_per_window), Some(3));
        assert_eq!(ds.composition("pick", 0.5).map(|c| c.frames_per_window), Some(2));
        assert_eq!(ds.rate_compositions.len(), 1);
        for (toml, want) in [
            ("frames_per_window = 2\n[frames_per_rate]\n\"3hz\" = 4\n", "no scenario has that rate"),
            ("frames_per_window = 2\n[frames_per_rate]\n\"fast\" = 4\n", "not a rate"),
            ("frames_per_window = 2\n[frames_per_rate]\n\"2hz\" = 40\n", "1..=25"),
            ("frames_per_window = 2\n[frames_per_rate]\n\"2hz\" = 3\n\"2.0hz\" = 3\n", "twice"),
        ] {
            std::fs::write(op.join("operation.toml"), toml).expect("write");
            let err = format!("{:#}", Dataset::scan(dir.path()).expect_err(toml));
            assert!(err.contains(want), "{toml}: {err}");
        }
    }
}
