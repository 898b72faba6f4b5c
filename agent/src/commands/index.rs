//! `failrag-agent index build | add | remove | inspect | verify | query | separability`: the `.fidx` embedding index.

use anyhow::{bail, Context, Result};
use failrag_agent::operator::capture::StoredWindow;
use failrag_agent::operator::teach::{self, Addition, Selector, Source};
use failrag_clip::LoadOptions;
use failrag_index::Index;
use failrag_method::config::AgentConfig;
use failrag_method::embedder::load_encoder;
use failrag_tools::analysis;
use failrag_tools::dataset::{build_index, BuildOptions, Dataset};
use failrag_vlm::AnswerTemplate;
use std::collections::BTreeMap;
use std::path::PathBuf;

#[derive(clap::Subcommand, Debug)]
pub enum IndexCommand {
    /// Embed every instance of a labelled dataset folder into a new index (layout: docs/operator-manual.md, "Dataset layout").
    Build {
        /// The labelled dataset folder (one subfolder per operation).
        #[arg(long)]
        dataset: PathBuf,
        /// ONNX CLIP image encoder; live queries must use the same file.
        #[arg(long)]
        model: PathBuf,
        /// Output file; written atomically.
        #[arg(long)]
        out: PathBuf,
        /// Threads for the forward pass.
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Store vectors as f16 (half the size; distances change by about 1e-3).
        #[arg(long)]
        f16: bool,
        #[arg(long, default_value = "unit", value_parser = super::parse_embeddings, help = super::EMBEDDINGS_HELP)]
        embeddings: failrag_index::Embeddings,
        /// Also store each frame's embedding, for retrieval frame by frame (`failrag-agent eval --mode frames`);
        /// N times the embeddings, and N forward passes per instance to build.
        #[arg(long)]
        frame_vectors: bool,
        /// Operations (comma-separated) whose windows are composed of each frame's difference from the window's
        /// first — what moved, with the static scene, its light and palette dropped out (`failrag-agent eval
        /// --difference` measures whether it helps). The index records it; the agent composes those windows so.
        #[arg(long, value_delimiter = ',')]
        difference: Vec<String>,
        /// A region of interest of an operation, OPERATION=X,Y,W,H in fractions of the frame (repeatable): every
        /// frame of its instances is cropped to it before it is composed or embedded (`failrag-agent eval --roi`
        /// measures whether it helps). The index records it; the agent crops live frames alike, or to the camera's
        /// own `roi` where its view is framed otherwise.
        #[arg(long, value_name = "OPERATION=X,Y,W,H")]
        roi: Vec<String>,
    },
    /// Teach a new example without a rebuild: embed one window of the capture store (or one dataset-layout
    /// instance) and write the index anew with it, the old entries copied as they are. A running agent takes the new
    /// file over between two windows. Refused: another model or composition, an unknown operation or rate, a ground
    /// truth that does not fit the operation's template.
    Add {
        #[command(flatten)]
        target: Target,
        /// A captured window, as CAMERA/KEY (the review page and the capture folder name it; KEY looks like
        /// 1765895412345-17).
        #[arg(long, conflicts_with = "instance", required_unless_present = "instance")]
        window: Option<String>,
        /// The capture folder (default: the config's [capture] dir).
        #[arg(long)]
        capture_dir: Option<PathBuf>,
        /// A dataset-layout instance instead: a folder of frames or one composed image (needs --operation and --rate).
        #[arg(long, requires_all = ["operation", "rate"])]
        instance: Option<PathBuf>,
        /// The operation of that instance.
        #[arg(long)]
        operation: Option<String>,
        /// Its sampling rate in Hz (the dataset's `<rate>hz` folder).
        #[arg(long)]
        rate: Option<f32>,
        /// The scenario the example shows: one the index has, or a new one (then --answer is needed).
        #[arg(long)]
        scenario: String,
        /// The operation's template filled in for this scenario (JSON file); default: the scenario's ground truth in
        /// the index.
        #[arg(long)]
        answer: Option<PathBuf>,
        /// The instance's name (default: CAMERA-KEY, or the instance's file name).
        #[arg(long)]
        name: Option<String>,
        /// ONNX image encoder (default: the config's `model`); must be the index's model.
        #[arg(long)]
        model: Option<PathBuf>,
        /// Threads for the encoder's inference.
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    /// Take one entry out of an index (written anew, the others copied; a running agent takes it over).
    Remove {
        #[command(flatten)]
        target: Target,
        /// The entry's number (as `index query` and verdicts give it).
        #[arg(long, conflicts_with_all = ["operation", "scenario", "instance"], required_unless_present = "instance")]
        entry: Option<usize>,
        /// Or the entry by name: operation, scenario and instance.
        #[arg(long, requires_all = ["scenario", "instance"])]
        operation: Option<String>,
        /// The scenario of the entry to take out.
        #[arg(long, requires = "instance")]
        scenario: Option<String>,
        /// The instance of the entry to take out.
        #[arg(long, requires = "operation")]
        instance: Option<String>,
    },
    /// Print an index's header, model identity, sizes and entry counts per operation, scenario and rate.
    Inspect {
        /// The index file (.fidx).
        file: PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Check every checksum, offset and record of an index; exit status 0 only when the file is sound.
    Verify {
        /// The index file (.fidx).
        file: PathBuf,
        /// Print one JSON object (`file`, `ok`, `entries`, or `problem`) instead of text; the exit status is the same.
        #[arg(long)]
        json: bool,
    },
    /// Download an index built elsewhere (a central store) by digest: resumes an interrupted transfer, checks the
    /// SHA-256, checks that the file is a sound index (as `index verify`) and, with --config, one built with the
    /// config's model, then moves it into place atomically. A running agent's reloader swaps it in without a restart.
    Fetch {
        /// The agent's config: the target defaults to its `index`, and the index must match its `model`.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Where the index is served (http or https).
        #[arg(long)]
        url: String,
        /// Lower-case hex SHA-256 of the index file (never installed unchecked).
        #[arg(long)]
        sha256: String,
        /// Target path (default: the config's `index`).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Further attempts after an interrupted transfer, each resuming where the last stopped.
        #[arg(long, default_value_t = 3)]
        retries: u32,
    },
    /// Top-k entries for an image (used as the composed window) or a folder of frames (composed like a live window).
    Query {
        /// The index file (.fidx).
        file: PathBuf,
        /// The model the index was built with.
        #[arg(long)]
        model: PathBuf,
        /// An image, or a folder holding one window's frames.
        input: PathBuf,
        /// Restrict to this operation (needed to compose a folder when the index has several).
        #[arg(long)]
        operation: Option<String>,
        /// Restrict to this sampling rate.
        #[arg(long)]
        rate: Option<f32>,
        /// How many entries to print, nearest first.
        #[arg(long, default_value_t = 5)]
        k: usize,
        /// cosine, l2 or dot.
        #[arg(long, default_value = "cosine")]
        metric: String,
        /// Threads for the encoder's inference.
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Also write the composed window, as the encoder sees it, to this PNG file.
        #[arg(long, value_name = "PNG")]
        save_composite: Option<PathBuf>,
    },
    /// The paper's embedding analysis: per operation a PNG heatmap of cosine distances between all entries, the mean
    /// distance, and a warning for every scenario whose entries are nearest to another scenario.
    Separability {
        /// The index file (.fidx).
        file: PathBuf,
        /// Folder for the heatmaps (<operation>.png; in the file name, characters other than letters, digits, - and _ become _).
        #[arg(long, default_value = ".")]
        out: PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
}

/// The index `add` and `remove` rewrite, and the dataset folder they keep in step.
#[derive(clap::Args, Debug)]
pub struct Target {
    /// The index (default: the config's `index`).
    index: Option<PathBuf>,
    /// The agent's config: the index, model, capture folder and dataset it names are the defaults.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The dataset folder to write the instance into (or take it out of) as well, so a later full build agrees
    /// (default: the config's `dataset`).
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Print what was done as JSON.
    #[arg(long)]
    json: bool,
}

impl Target {
    fn resolve(&self) -> Result<(PathBuf, Option<PathBuf>, Option<AgentConfig>)> {
        let cfg = self.config.as_deref().map(AgentConfig::load).transpose()?;
        let index = match (&self.index, &cfg) {
            (Some(i), _) => i.clone(),
            (None, Some(c)) => c.index.clone(),
            (None, None) => bail!("name the index, or give --config"),
        };
        let dataset = self.dataset.clone().or_else(|| cfg.as_ref().and_then(|c| c.dataset.clone()));
        Ok((index, dataset, cfg))
    }

    fn print(&self, value: &impl serde::Serialize, text: String) -> Result<()> {
        if self.json {
            println!("{}", serde_json::to_string(value)?);
        } else {
            println!("{text}");
        }
        Ok(())
    }
}

/// `CAMERA/KEY` of a captured window.
fn split_window(id: &str) -> Result<(&str, &str)> {
    id.split_once('/').with_context(|| format!("--window {id:?}: give CAMERA/KEY, e.g. cell1/1765895412345-17"))
}

pub fn run(cmd: IndexCommand) -> Result<()> {
    match cmd {
        IndexCommand::Add {
            target,
            window,
            capture_dir,
            instance,
            operation,
            rate,
            scenario,
            answer,
            name,
            model,
            threads,
        } => {
            let (index, dataset, cfg) = target.resolve()?;
            let source = match (window, instance) {
                (Some(w), _) => {
                    let (camera, key) = split_window(&w)?;
                    let store = capture_dir
                        .or_else(|| cfg.as_ref().and_then(|c| c.capture.as_ref().map(|c| c.dir.clone())))
                        .context("a --window needs the capture folder: --capture-dir, or a --config with [capture]")?;
                    Source::Window(Box::new(StoredWindow::read(&store, camera, key)?))
                }
                (None, Some(path)) => Source::Instance {
                    path,
                    operation: operation.context("--instance needs --operation")?,
                    rate_hz: rate.context("--instance needs --rate")?,
                },
                (None, None) => bail!("give --window CAMERA/KEY or --instance PATH"),
            };
            let answer_json = match &answer {
                Some(p) => Some(std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?),
                None => None,
            };
            let model = model.or_else(|| cfg.as_ref().map(|c| c.model.clone())).context("give --model or --config")?;
            let embedder = load_encoder(&model, threads, &LoadOptions::default())?;
            let addition = Addition { source, scenario, answer_json, instance: name, dataset };
            let added = teach::add(&index, &embedder, &addition)?;
            let text = format!(
                "{}: entry {} added ({}/{}/{} at {} Hz{}), {} entries, content id {}",
                index.display(),
                added.entry,
                added.operation,
                added.scenario,
                added.instance,
                added.rate_hz,
                if added.new_scenario { ", a new scenario" } else { "" },
                added.entries,
                added.content_id
            );
            target.print(&added, text)
        }
        IndexCommand::Remove { target, entry, operation, scenario, instance } => {
            let (index, dataset, _) = target.resolve()?;
            let selector = match (entry, operation, scenario, instance) {
                (Some(e), ..) => Selector::Entry(e),
                (None, Some(operation), Some(scenario), Some(instance)) => {
                    Selector::Named { operation, scenario, instance }
                }
                _ => bail!("give --entry N, or --operation, --scenario and --instance"),
            };
            let removed = teach::remove(&index, &selector, dataset.as_deref())?;
            let r = &removed.record;
            let text = format!(
                "{}: {}/{}/{} removed, {} entries, content id {}",
                index.display(),
                r.operation,
                r.scenario,
                r.instance,
                removed.entries,
                removed.content_id
            );
            target.print(&removed, text)
        }
        IndexCommand::Build { dataset, model, out, threads, f16, embeddings, frame_vectors, difference, roi } => {
            if out.extension().and_then(|e| e.to_str()) != Some("fidx") {
                bail!("index files end in .fidx: {}", out.display());
            }
            let ds = Dataset::scan(&dataset)?;
            let embedder = load_encoder(&model, threads, &LoadOptions::default())?;
            let bar = super::progress_bar(ds.instances.len() as u64, "embedding");
            let element = if f16 { failrag_index::ElementType::F16 } else { failrag_index::ElementType::F32 };
            // A label taught while the index is rebuilt would be overwritten by the build, or the build by it.
            let _lock = teach::lock_index(&out)?;
            if let Some(unknown) = difference.iter().find(|o| !ds.operations.iter().any(|op| &op.name == *o)) {
                let known: Vec<&str> = ds.operations.iter().map(|o| o.name.as_str()).collect();
                bail!("--difference {unknown:?}: the dataset's operations are {}", known.join(", "));
            }
            let regions = roi.iter().map(|r| super::parse_operation_region("--roi", r)).collect::<Result<Vec<_>>>()?;
            if let Some(unknown) = regions.iter().find(|r| !ds.operations.iter().any(|op| op.name == r.operation)) {
                let known: Vec<&str> = ds.operations.iter().map(|o| o.name.as_str()).collect();
                bail!("--roi {:?}: the dataset's operations are {}", unknown.operation, known.join(", "));
            }
            let options =
                BuildOptions { element, embeddings, frame_vectors, difference: &difference, regions: &regions };
            build_index(&ds, &embedder, &out, &options, |rec| {
                bar.set_message(format!("{}/{}/{}", rec.operation, rec.scenario, rec.instance));
                bar.inc(1);
            })?;
            bar.finish_and_clear();
            let idx = Index::open(&out)?;
            tracing::info!(out = %out.display(), entries = idx.len(), bytes = idx.file_len(),
                embeddings = idx.embeddings().name(), per_rate_compositions = idx.settings().rate_compositions.len(), "index written");
            Ok(())
        }
        IndexCommand::Inspect { file, json } => {
            let idx = Index::open(&file)?;
            let mut counts: BTreeMap<(String, String, String), usize> = BTreeMap::new();
            for e in idx.records() {
                *counts.entry((e.operation.clone(), e.scenario.clone(), format!("{}hz", e.rate_hz))).or_default() += 1;
            }
            let thumbnails = (0..idx.len()).filter(|&i| idx.thumbnail(i).is_some()).count();
            let report = serde_json::json!({
                "file": file.display().to_string(),
                "format_version": format!("{}.{}", failrag_index::FORMAT_MAJOR, idx.minor_version()),
                "bytes": idx.file_len(),
                "entries": idx.len(),
                "dimension": idx.dimension(),
                "element_type": idx.element_type().name(),
                "embeddings": idx.embeddings().name(),
                "compositor": idx.compositor_version().unwrap_or(1),
                "difference": idx.difference_operations(),
                "regions": idx.regions().iter().map(|r| {
                    // As written (0.2, not the f32's 0.20000000298…), like window.json's.
                    let n = |v: f32| v.to_string().parse::<f64>().unwrap_or(f64::NAN);
                    let g = r.region;
                    serde_json::json!({"operation": r.operation,
                        "region": {"x": n(g.x), "y": n(g.y), "width": n(g.width), "height": n(g.height)}})
                }).collect::<Vec<_>>(),
                "frame_vectors": (0..idx.len()).map(|i| idx.frame_count(i)).sum::<usize>(),
                "rate_compositions": idx.settings().rate_compositions,
                "thumbnails": thumbnails,
                "content_id": idx.content_id(),
                "model": idx.meta().model,
                "operations": idx.meta().operations.iter().map(|o| serde_json::json!({
                    "name": o.name, "composition": o.composition,
                    "objects": AnswerTemplate::parse(&o.template_json).map(|t| t.names().iter().map(|n| n.to_string()).collect::<Vec<_>>()).unwrap_or_default(),
                })).collect::<Vec<_>>(),
                "counts": counts.iter().map(|((o, s, r), n)| serde_json::json!({"operation": o, "scenario": s, "rate": r, "entries": n})).collect::<Vec<_>>(),
            });
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
                return Ok(());
            }
            let m = &idx.meta().model;
            println!(
                "{}: .fidx {}.{}, {} bytes",
                file.display(),
                failrag_index::FORMAT_MAJOR,
                idx.minor_version(),
                idx.file_len()
            );
            println!(
                "  entries {}  dimension {} ({}, {} vectors)  thumbnails {}  content id {}",
                idx.len(),
                idx.dimension(),
                idx.element_type().name(),
                idx.embeddings().name(),
                thumbnails,
                idx.content_id()
            );
            println!(
                "  compositor version {}{}",
                idx.compositor_version().unwrap_or(1),
                if idx.compositor_version().is_none() { " (not recorded: made before format 1.2)" } else { "" }
            );
            if idx.has_frame_vectors() {
                let frames: usize = (0..idx.len()).map(|i| idx.frame_count(i)).sum();
                println!("  frame vectors {frames} (retrieval frame by frame possible)");
            }
            println!(
                "  model {} (sha256 {}), input {} px, embedding {}",
                m.name, m.sha256, m.input_size, m.embedding_dim
            );
            for o in &idx.meta().operations {
                let c = &o.composition;
                println!(
                    "  operation {}: {} frames, grid {}x{} of {}x{} tiles on a {} px canvas",
                    o.name, c.frames_per_window, c.columns, c.rows, c.tile_width, c.tile_height, c.canvas_side
                );
                if let Some(r) = idx.region_of(&o.name) {
                    println!("    frames cropped to the region {r} (x,y,width,height of the frame)");
                }
                if idx.composes_difference(&o.name) {
                    println!("    composed of frame differences");
                }
                for rc in idx.settings().rate_compositions.iter().filter(|rc| rc.operation == o.name) {
                    let c = &rc.composition;
                    println!(
                        "    at {} Hz: {} frames, grid {}x{} of {}x{} tiles",
                        rc.rate_hz, c.frames_per_window, c.columns, c.rows, c.tile_width, c.tile_height
                    );
                }
            }
            println!("  {:<20} {:<24} {:>8} {:>7}", "operation", "scenario", "rate", "entries");
            for ((o, s, r), n) in &counts {
                println!("  {o:<20} {s:<24} {r:>8} {n:>7}");
            }
            Ok(())
        }
        IndexCommand::Verify { file, json } => match verify_sound(&file) {
            Ok(entries) if json => {
                println!("{}", serde_json::json!({ "file": file, "ok": true, "entries": entries }));
                Ok(())
            }
            Ok(entries) => {
                println!("{}: ok ({entries} entries, all checksums and records valid)", file.display());
                Ok(())
            }
            Err(e) => {
                if json {
                    println!("{}", serde_json::json!({ "file": file, "ok": false, "problem": format!("{e:#}") }));
                }
                Err(e)
            }
        },
        IndexCommand::Fetch { config, url, sha256, out, retries } => {
            let cfg = config.as_deref().map(AgentConfig::load).transpose()?;
            let target =
                out.or_else(|| cfg.as_ref().map(|c| c.index.clone())).context("no target: give --out or --config")?;
            let model_sha256 = match &cfg {
                Some(c) => Some(
                    failrag_clip::sha256_file(&c.model).with_context(|| format!("reading {}", c.model.display()))?,
                ),
                None => None,
            };
            let check = |part: &std::path::Path| -> Result<()> {
                verify_sound(part)?;
                if let Some(sha) = &model_sha256 {
                    Index::open(part)?.check_model(sha).context("not built with the config's model")?;
                }
                Ok(())
            };
            let req = failrag_tools::fetch::FetchRequest {
                url,
                sha256,
                target: target.clone(),
                retries,
                show_progress: std::io::IsTerminal::is_terminal(&std::io::stderr()),
            };
            match failrag_tools::fetch::fetch_checked(&req, &check)? {
                failrag_tools::fetch::Fetched::AlreadyPresent => {
                    tracing::info!(index = %target.display(), "index already present with the expected checksum")
                }
                failrag_tools::fetch::Fetched::Downloaded { bytes, resumed_from, attempts } => {
                    tracing::info!(index = %target.display(), bytes, resumed_from, attempts,
                        "index downloaded, verified and moved into place")
                }
            }
            Ok(())
        }
        IndexCommand::Query { file, model, input, operation, rate, k, metric, threads, save_composite } => {
            let idx = Index::open(&file)?;
            let metric = failrag_index::Metric::parse(&metric)
                .with_context(|| format!("unknown metric {metric:?}; use cosine, l2 or dot"))?;
            let m = load_encoder(&model, threads, &LoadOptions::default())?;
            idx.check_model(&m.identity().sha256)?;
            let image = if input.is_dir() {
                let op = match (&operation, idx.meta().operations.as_slice()) {
                    (Some(name), _) => {
                        idx.meta().operation(name).with_context(|| format!("operation {name:?} is not in the index"))?
                    }
                    (None, [only]) => only,
                    (None, _) => bail!("the index has several operations; say which with --operation"),
                };
                let per_rate = idx.settings().rate_compositions.iter().any(|rc| rc.operation == op.name);
                let composition = match rate {
                    Some(r) => idx.composition(&op.name, r).unwrap_or(&op.composition),
                    None if per_rate => {
                        bail!("operation {} composes each rate its own way; say which rate with --rate", op.name)
                    }
                    None => &op.composition,
                };
                let frames =
                    failrag_process::list_images(&input).with_context(|| format!("listing {}", input.display()))?;
                let n = composition.frames_per_window as usize;
                if frames.len() < n {
                    bail!("{} holds {} frames; a {} window has {n}", input.display(), frames.len(), op.name);
                }
                // Cropped as the index's entries of the operation were, if they were.
                let region = idx.region_of(&op.name);
                let decoded = frames
                    .iter()
                    .take(n)
                    .map(|p| {
                        let frame = failrag_process::read_image(p)?;
                        Ok(match &region {
                            Some(r) => failrag_method::compose::crop(&frame, r),
                            None => frame,
                        })
                    })
                    .collect::<Result<Vec<_>>>()?;
                let refs: Vec<&image::RgbImage> = decoded.iter().collect();
                failrag_method::compose::compose_as(&refs, composition, idx.composes_difference(&op.name))
            } else {
                failrag_process::read_image(&input)?
            };
            if let Some(png) = &save_composite {
                image.save(png).with_context(|| format!("writing {}", png.display()))?;
            }
            let q = idx.embeddings().prepare(m.embed_raw(&image)?);
            let filter = failrag_index::SearchFilter { operation: operation.as_deref(), rate_hz: rate };
            for (rank, hit) in idx.search(&q, k, metric, &filter).iter().enumerate() {
                let r = &idx.records()[hit.entry];
                println!(
                    "{}",
                    serde_json::json!({"rank": rank, "entry": hit.entry, "distance": hit.distance, "metric": metric.name(),
                    "operation": r.operation, "scenario": r.scenario, "rate_hz": r.rate_hz, "instance": r.instance})
                );
            }
            Ok(())
        }
        IndexCommand::Separability { file, out, json } => {
            let idx = Index::open(&file)?;
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let analyses = analysis::separability(&idx);
            let mut stems = std::collections::BTreeSet::new();
            for s in &analyses {
                // The operation's name comes from the file: never a path of its own.
                let png = out.join(format!("{}.png", analysis::file_stem_for(&s.operation, &mut stems)));
                analysis::draw_heatmap(s, &png)?;
                if !json {
                    println!(
                        "{}: {} entries, {} scenarios, mean cosine distance {:.5} (heatmap {})",
                        s.operation,
                        s.entries.len(),
                        s.scenarios.len(),
                        s.mean_distance,
                        png.display()
                    );
                }
                for (from, to, count) in &s.confusions {
                    tracing::warn!(operation = %s.operation, "{count} {from} entries are nearer to a {to} entry than to their own scenario: retrieval will mix up {from} and {to}");
                }
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&analyses)?);
            }
            Ok(())
        }
    }
}

/// `index verify`'s checks: every checksum, offset and record, the ground truths against their templates, finite
/// vectors, decodable thumbnails. Returns the number of entries.
fn verify_sound(file: &std::path::Path) -> Result<usize> {
    let idx = Index::open(file).with_context(|| format!("{} is not sound", file.display()))?;
    idx.check_padding().with_context(|| format!("{} is not sound", file.display()))?;
    for (i, e) in idx.records().iter().enumerate() {
        let op = idx.meta().operation(&e.operation).context("entry of an unknown operation")?;
        let entry = || format!("entry {i} ({}/{}/{})", e.operation, e.scenario, e.instance);
        let template = AnswerTemplate::parse(&op.template_json)
            .with_context(|| format!("{}: the template of its operation", entry()))?;
        template.parse_ground_truth(&e.ground_truth_json).with_context(|| format!("{}: ground truth", entry()))?;
    }
    if let Some(i) = (0..idx.len()).find(|&i| idx.vector(i).is_none_or(|v| v.iter().any(|x| !x.is_finite()))) {
        bail!("entry {i} has a non-finite vector");
    }
    for i in 0..idx.len() {
        if let Some(jpeg) = idx.thumbnail(i) {
            failrag_process::decode_image(jpeg, &format!("entry {i}'s thumbnail"))
                .map_err(|e| anyhow::anyhow!("{e}: not a decodable JPEG"))?;
        }
    }
    Ok(idx.len())
}
