//! `failrag-agent`: the Fail-RAG agent and its tools.

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use failrag_agent::config::AgentConfig;
use failrag_agent::dataset::{build_index, Dataset};
use failrag_agent::embed::{configure_threads, Embedder, LoadOptions, TractClipEmbedder};
use failrag_agent::{pipeline, template, watch};
use failrag_camera_bridge::process::sd_notify;
use failrag_index::Index;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Watches robot cells through their cameras and says, per window of frames, whether the operation looks normal or
/// anomalous, which part failed and why: frames are tiled into a time-sequence image, embedded with a CLIP image
/// encoder, and matched against an index of labelled failure scenarios.
#[derive(Parser, Debug)]
#[command(version, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run the agent: subscribe to the cameras in the config, publish a verdict per window.
    Run {
        /// The agent's TOML config (see deploy/agent.example.toml).
        #[arg(long)]
        config: PathBuf,
    },
    /// Build, inspect and verify .fidx embedding indexes.
    #[command(subcommand)]
    Index(IndexCommand),
    /// Print each verdict of a camera as one JSON line, as it arrives.
    Watch {
        /// Camera id whose verdicts to print.
        #[arg(long)]
        camera: String,
        /// Exit after this many verdicts.
        #[arg(long)]
        count: Option<u64>,
        /// Exit after this many seconds; an error if --count was given and not reached.
        #[arg(long, value_name = "SECONDS")]
        timeout: Option<f64>,
        /// Also print up to this many verdicts published before watch started (at most 4).
        #[arg(long, default_value_t = 0)]
        history: usize,
        /// iceoryx2 prefix of the deployment (the agent config's ipc_prefix).
        #[arg(long, env = "FAILRAG_IPC_PREFIX")]
        ipc_prefix: Option<String>,
    },
    /// Inspect an ONNX CLIP image encoder and embed images with it.
    #[command(subcommand)]
    Model(ModelCommand),
    /// Check a config file, or print a documented example.
    #[command(subcommand)]
    Config(ConfigCommand),
}

#[derive(Subcommand, Debug)]
enum ConfigCommand {
    /// Parse and validate a config: every key, the model and index files, and that the index serves every camera.
    /// Exit status 0 only when the agent would start with it.
    Check { file: PathBuf },
    /// Print the documented example config (deploy/agent.example.toml).
    Example,
}

#[derive(Subcommand, Debug)]
enum IndexCommand {
    /// Embed every instance of a labelled dataset folder into a new index (layout: README.md, "Dataset layout").
    Build {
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
    },
    /// Print an index's header, model identity, sizes and entry counts per operation, scenario and rate.
    Inspect {
        file: PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Check every checksum, offset and record of an index; exit status 0 only when the file is sound.
    Verify { file: PathBuf },
    /// Top-k entries for an image (used as the composed window) or a folder of frames (composed like a live window).
    Query {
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
        #[arg(long, default_value_t = 5)]
        k: usize,
        /// cosine, l2 or dot.
        #[arg(long, default_value = "cosine")]
        metric: String,
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    /// The paper's embedding analysis: per operation a PNG heatmap of cosine distances between all entries, the mean
    /// distance, and a warning for every scenario whose entries are nearest to another scenario.
    Separability {
        file: PathBuf,
        /// Folder for the heatmaps (<operation>.png).
        #[arg(long, default_value = ".")]
        out: PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand, Debug)]
enum ModelCommand {
    /// Print the model's inputs, outputs, chosen embedding output, input size and embedding size (JSON).
    Info { model: PathBuf },
    /// For each image, print the L2-normalised embedding after the agent's own preprocessing (one JSON array per line).
    Embed {
        model: PathBuf,
        #[arg(required = true)]
        images: Vec<PathBuf>,
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    /// Download a model: resumes an interrupted transfer, checks the SHA-256, moves the file into place atomically.
    /// Takes the URL, checksum and target path from the config (`model_url`, `model_sha256`, `model`), or from the
    /// flags, which override it.
    Fetch {
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        url: Option<String>,
        #[arg(long)]
        sha256: Option<String>,
        /// Target path (default: the config's `model`).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Further attempts after an interrupted transfer, each resuming where the last stopped.
        #[arg(long, default_value_t = 3)]
        retries: u32,
    },
    /// Write a copy of an ONNX image encoder with int8 weights: every MatMul whose weight is a 2-D f32 tensor in
    /// the file runs as an int8 product (weights per output column, activations per tensor, both symmetric and the
    /// activations' scale computed per run). Faster in tract and ~4x smaller, at a small numerical cost: compare
    /// `model embed` of both files on your own images before deploying, and build the index with the quantized file
    /// (it is a different model, with its own SHA-256).
    Quantize {
        model: PathBuf,
        /// Where to write the quantized model (replaced atomically).
        #[arg(long, short)]
        output: PathBuf,
    },
    /// Time the forward pass (for bench/embed_vs_onnxruntime.py): prints one JSON object with per-run times.
    Bench {
        model: PathBuf,
        /// Preprocessed input, 1x3xSxS float32 little-endian; default: a synthetic frame through the agent's
        /// preprocessing.
        #[arg(long)]
        input_f32le: Option<PathBuf>,
        #[arg(long, default_value_t = 10)]
        runs: usize,
        #[arg(long, default_value_t = 2)]
        warmup: usize,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// NNEF cache directory for the decluttered model (as the agent's `model_cache_dir`); default: no cache.
        #[arg(long)]
        cache_dir: Option<PathBuf>,
        /// After the timed runs, run once more timing every node and print the time per operator kind to stderr.
        #[arg(long)]
        profile: bool,
        /// Run the constant-weight matmuls on tract's kernel instead of the agent's own (config
        /// `tract_matmul`), e.g. to compare the two.
        #[arg(long)]
        tract_matmul: bool,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    failrag_camera_bridge::process::init_logging();
    let result = match cli.command {
        Command::Run { config } => run(&config),
        Command::Index(cmd) => index_command(cmd),
        Command::Watch { camera, count, timeout, history, ipc_prefix } => (|| {
            let stop = failrag_camera_bridge::process::install_stop_flag()?;
            let opts = watch::WatchOptions {
                camera,
                ipc_prefix,
                count,
                timeout: timeout.map(Duration::from_secs_f64),
                history,
            };
            watch::run(&opts, &stop).map(|_| ())
        })(),
        Command::Model(cmd) => model_command(cmd),
        Command::Config(ConfigCommand::Example) => {
            print!("{}", include_str!("../../deploy/agent.example.toml"));
            Ok(())
        }
        Command::Config(ConfigCommand::Check { file }) => config_check(&file),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Loading parses the whole ONNX protobuf next to the tensors made from it; once they are freed, glibc keeps the
/// pages in its heap unless asked. Returning them keeps the agent's resident memory near the weights' size for the
/// years it runs.
fn release_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only releases free heap memory back to the kernel; it touches no live allocation.
    unsafe {
        libc::malloc_trim(0);
    }
}

fn load_model(path: &Path, threads: usize) -> Result<TractClipEmbedder> {
    load_model_with(path, threads, &LoadOptions::default())
}

fn load_model_with(path: &Path, threads: usize, options: &LoadOptions) -> Result<TractClipEmbedder> {
    configure_threads(threads);
    let t = Instant::now();
    let model = TractClipEmbedder::load_with(path, options)?;
    release_freed_memory();
    tracing::info!(model = %path.display(), input_size = model.info().input_size,
        embedding_dim = model.info().embedding_dim, load_ms = t.elapsed().as_millis() as u64, "model loaded");
    Ok(model)
}

fn run(config_path: &Path) -> Result<()> {
    let cfg = AgentConfig::load(config_path)?;
    let stop = failrag_camera_bridge::process::install_stop_flag()?;
    let options = LoadOptions { cache_dir: cfg.model_cache_dir(), tract_matmul: cfg.tract_matmul };
    let embedder = load_model_with(&cfg.model, cfg.threads, &options)?;
    let index = Index::open(&cfg.index).with_context(|| format!("index {}", cfg.index.display()))?;
    index.check_model(&embedder.identity().sha256).with_context(|| {
        format!(
            "{} cannot serve {}: rebuild the index with this model or point the config at the index's model",
            cfg.index.display(),
            cfg.model.display()
        )
    })?;
    tracing::info!(index = %cfg.index.display(), entries = index.len(), content_id = %index.content_id(), "index loaded");
    let model_sha256 = embedder.identity().sha256.clone();
    let slot = Arc::new(failrag_agent::reload::IndexSlot::new(index));
    let mut reloader =
        failrag_agent::reload::IndexReloader::new(&cfg.index, Arc::clone(&slot), cfg.cameras.clone(), model_sha256);
    let reload = failrag_camera_bridge::process::install_reload_flag()?;
    let vlm = vlm_shared(&cfg, &slot.current())?;
    if let Some(v) = &vlm {
        failrag_agent::vlm::host::spawn_monitor(Arc::clone(&v.host), Arc::clone(&stop)).context("starting the VLM monitor")?;
    }
    let host = vlm.as_ref().map(|v| Arc::clone(&v.host));
    let shared = pipeline::Shared {
        embedder: Arc::new(embedder),
        index: slot,
        ipc: failrag_ipc::services::ipc_config(cfg.ipc_prefix.as_deref())?,
        stop: Arc::clone(&stop),
        vlm,
    };
    let mut pipelines = Vec::new();
    for camera in &cfg.cameras {
        match pipeline::start(camera.clone(), &shared) {
            Ok(p) => pipelines.push(p),
            Err(e) => {
                stop.store(true, Ordering::Relaxed);
                pipelines.into_iter().for_each(pipeline::CameraPipeline::join);
                return Err(e);
            }
        }
    }
    tracing::info!(cameras = pipelines.len(), "agent running");
    let started = Instant::now();
    let status = |pipelines: &[pipeline::CameraPipeline]| {
        let cams = pipelines.iter().map(|p| p.status_line(started)).collect::<Vec<_>>().join("; ");
        match host.as_ref().map(|h| h.summary()) {
            None => format!("{cams}; VLM off"),
            Some(failrag_agent::vlm::host::HostSummary::Ready) => format!("{cams}; VLM ready"),
            Some(failrag_agent::vlm::host::HostSummary::Unverified) => format!("{cams}; VLM connecting"),
            Some(failrag_agent::vlm::host::HostSummary::Open(why)) => format!("{cams}; VLM down ({why}), retrieval-only"),
        }
    };
    sd_notify::notify(&format!("READY=1\nSTATUS={}", status(&pipelines)));
    let watchdog = sd_notify::watchdog_interval();
    let mut progress: Vec<(u64, Instant)> = pipelines.iter().map(|_| (0, Instant::now())).collect();
    let stats_every = Duration::from_secs_f64(cfg.stats_every_s.max(1.0));
    let mut last = Instant::now();
    let mut last_check = Instant::now();
    let mut last_status = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(100));
        if let Some(interval) = watchdog {
            // Only a pipeline that makes progress keeps systemd's watchdog fed; a wedged one gets the agent restarted.
            let limit = interval.max(Duration::from_secs(2));
            let healthy = pipelines.iter().zip(progress.iter_mut()).all(|(p, seen)| p.healthy(limit, seen));
            if healthy {
                sd_notify::watchdog_ping();
            }
        }
        if last_status.elapsed() >= Duration::from_secs(5) {
            last_status = Instant::now();
            sd_notify::notify(&format!("STATUS={}", status(&pipelines)));
        }
        let forced = reload.swap(false, Ordering::Relaxed);
        if forced || last_check.elapsed() >= Duration::from_secs(1) {
            last_check = Instant::now();
            reloader.poll(forced);
        }
        if last.elapsed() >= stats_every {
            last = Instant::now();
            pipelines.iter().for_each(pipeline::CameraPipeline::log_counters);
        }
    }
    tracing::info!("stop requested; finishing windows in flight");
    sd_notify::notify("STOPPING=1");
    for p in &pipelines {
        p.log_counters();
    }
    pipelines.into_iter().for_each(pipeline::CameraPipeline::join);
    tracing::info!("agent stopped");
    Ok(())
}

/// The VLM host of a config with a `[vlm]` section: the client, its token, and the context budget of the largest
/// camera's chat.
fn vlm_shared(cfg: &AgentConfig, index: &Index) -> Result<Option<pipeline::VlmShared>> {
    use failrag_agent::vlm::{client::OllamaClient, host, prompt::ContextBudget, secret::Secret};
    let (Some(v), Some(timeouts)) = (cfg.vlm.as_ref(), cfg.vlm_timeouts()) else { return Ok(None) };
    let token = match &v.token_file {
        Some(path) => Some(Secret::from_file(path).map_err(anyhow::Error::msg)?),
        None => Secret::from_credentials().transpose().map_err(anyhow::Error::msg)?,
    };
    let ca = match &v.ca_file {
        Some(p) => Some(std::fs::read(p).with_context(|| format!("vlm.ca_file {}", p.display()))?),
        None => None,
    };
    let client = OllamaClient::new(&v.url, token.clone(), timeouts, ca.as_deref()).map_err(|e| anyhow::anyhow!("vlm: {e}"))?;
    let mut budget = ContextBudget::default();
    for cam in cfg.cameras.iter().filter(|c| c.vlm) {
        let settings = pipeline::composition_for(index, cam)?;
        let op = cfg.operations.get(&cam.operation);
        let template = pipeline::vlm_template(index, &cam.operation, op)?;
        let longest_answer = index.records().iter().filter(|r| r.operation == cam.operation).map(|r| r.ground_truth_json.len()).max().unwrap_or(0);
        let references = if v.with_context { cam.top_k } else { 0 };
        let prompt_chars = op.map(|o| o.prompt.len()).unwrap_or(0);
        // System text ~1 kB + the template twice (as given and as schema) + per reference its answer and a line.
        let text_chars = 1200 + prompt_chars + 3 * template.text.len() + references * (longest_answer + 250);
        let side = settings.canvas_side.max(if v.with_context { 336 } else { 0 });
        budget = budget.max(ContextBudget {
            image_size: (side, side),
            images: references as u32 + 1,
            text_chars,
            num_predict: v.num_predict,
        });
    }
    let breaker = host::BreakerSettings {
        failures_to_open: v.failures_to_open,
        retry_initial: Duration::from_secs_f64(v.retry_initial_s),
        retry_max: Duration::from_secs_f64(v.retry_max_s.max(v.retry_initial_s)),
    };
    tracing::info!(url = %client.base_url(), model = %v.model, token = token.is_some(), with_context = v.with_context,
        deadline_s = v.deadline_s, "VLM stage configured; probing the host");
    let host = host::VlmHost::new(client, v.model.clone(), v.keep_alive.clone(), v.num_ctx, budget, breaker);
    Ok(Some(pipeline::VlmShared { host: Arc::new(host), config: v.clone(), operations: cfg.operations.clone() }))
}

fn config_check(path: &Path) -> Result<()> {
    let cfg = AgentConfig::load(path)?;
    let sha = failrag_agent::embed::sha256_file(&cfg.model).with_context(|| format!("{}: key `model`", path.display()))?;
    let index = Index::open(&cfg.index).with_context(|| format!("{}: key `index` ({})", path.display(), cfg.index.display()))?;
    index.check_model(&sha).with_context(|| format!("{}: keys `model` and `index` do not belong together", path.display()))?;
    for camera in &cfg.cameras {
        pipeline::composition_for(&index, camera).with_context(|| format!("{}: [[camera]] {}", path.display(), camera.name))?;
        pipeline::vlm_template(&index, &camera.operation, cfg.operations.get(&camera.operation))
            .with_context(|| format!("{}: [operation.{}]", path.display(), camera.operation))?;
    }
    if let Some(v) = &cfg.vlm {
        if let Some(t) = &v.token_file {
            failrag_agent::vlm::secret::Secret::from_file(t).map_err(anyhow::Error::msg).with_context(|| format!("{}: key `vlm.token_file`", path.display()))?;
        }
    }
    println!("{}: ok ({} cameras, model {}, index {} with {} entries)", path.display(), cfg.cameras.len(),
        cfg.model.display(), cfg.index.display(), index.len());
    Ok(())
}

fn index_command(cmd: IndexCommand) -> Result<()> {
    match cmd {
        IndexCommand::Build { dataset, model, out, threads, f16 } => {
            if out.extension().and_then(|e| e.to_str()) != Some("fidx") {
                bail!("index files end in .fidx: {}", out.display());
            }
            let ds = Dataset::scan(&dataset)?;
            let embedder = load_model(&model, threads)?;
            let bar = indicatif::ProgressBar::new(ds.instances.len() as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template("{spinner} embedding [{bar:30}] {pos}/{len} {msg} ({eta})")
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
                    .progress_chars("=> "),
            );
            let element = if f16 { failrag_index::ElementType::F16 } else { failrag_index::ElementType::F32 };
            build_index(&ds, &embedder, &out, element, |rec| {
                bar.set_message(format!("{}/{}/{}", rec.operation, rec.scenario, rec.instance));
                bar.inc(1);
            })?;
            bar.finish_and_clear();
            let idx = Index::open(&out)?;
            tracing::info!(out = %out.display(), entries = idx.len(), bytes = idx.file_len(), "index written");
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
                "thumbnails": thumbnails,
                "content_id": idx.content_id(),
                "model": idx.meta().model,
                "operations": idx.meta().operations.iter().map(|o| serde_json::json!({
                    "name": o.name, "composition": o.composition,
                    "objects": template::template_objects(&o.template_json).unwrap_or_default(),
                })).collect::<Vec<_>>(),
                "counts": counts.iter().map(|((o, s, r), n)| serde_json::json!({"operation": o, "scenario": s, "rate": r, "entries": n})).collect::<Vec<_>>(),
            });
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
                return Ok(());
            }
            let m = &idx.meta().model;
            println!("{}: .fidx {}.{}, {} bytes", file.display(), failrag_index::FORMAT_MAJOR, idx.minor_version(), idx.file_len());
            println!(
                "  entries {}  dimension {} ({})  thumbnails {}  content id {}",
                idx.len(),
                idx.dimension(),
                idx.element_type().name(),
                thumbnails,
                idx.content_id()
            );
            println!("  model {} (sha256 {}), input {} px, embedding {}", m.name, m.sha256, m.input_size, m.embedding_dim);
            for o in &idx.meta().operations {
                let c = &o.composition;
                println!(
                    "  operation {}: {} frames, grid {}x{} of {}x{} tiles on a {} px canvas",
                    o.name, c.frames_per_window, c.columns, c.rows, c.tile_width, c.tile_height, c.canvas_side
                );
            }
            println!("  {:<20} {:<24} {:>8} {:>7}", "operation", "scenario", "rate", "entries");
            for ((o, s, r), n) in &counts {
                println!("  {o:<20} {s:<24} {r:>8} {n:>7}");
            }
            Ok(())
        }
        IndexCommand::Verify { file } => {
            let idx = Index::open(&file).with_context(|| format!("{} is not sound", file.display()))?;
            for (i, e) in idx.records().iter().enumerate() {
                let op = idx.meta().operation(&e.operation).context("entry of an unknown operation")?;
                template::parse_ground_truth(&op.template_json, &e.ground_truth_json)
                    .with_context(|| format!("entry {i} ({}/{}/{}): ground truth", e.operation, e.scenario, e.instance))?;
            }
            if let Some(i) = (0..idx.len()).find(|&i| idx.vector(i).is_none_or(|v| v.iter().any(|x| !x.is_finite()))) {
                bail!("entry {i} has a non-finite vector");
            }
            for i in 0..idx.len() {
                if let Some(jpeg) = idx.thumbnail(i) {
                    image::load_from_memory_with_format(jpeg, image::ImageFormat::Jpeg)
                        .with_context(|| format!("entry {i}: thumbnail is not a decodable JPEG"))?;
                }
            }
            println!("{}: ok ({} entries, all checksums and records valid)", file.display(), idx.len());
            Ok(())
        }
        IndexCommand::Query { file, model, input, operation, rate, k, metric, threads } => {
            let idx = Index::open(&file)?;
            let metric = failrag_index::Metric::parse(&metric).with_context(|| format!("unknown metric {metric:?}; use cosine, l2 or dot"))?;
            let m = load_model(&model, threads)?;
            idx.check_model(&m.identity().sha256)?;
            let image = if input.is_dir() {
                let op = match (&operation, idx.meta().operations.as_slice()) {
                    (Some(name), _) => idx.meta().operation(name).with_context(|| format!("operation {name:?} is not in the index"))?,
                    (None, [only]) => only,
                    (None, _) => bail!("the index has several operations; say which with --operation"),
                };
                let frames = failrag_camera_bridge::source::list_images(&input)?;
                let n = op.composition.frames_per_window as usize;
                if frames.len() < n {
                    bail!("{} holds {} frames; a {} window has {n}", input.display(), frames.len(), op.name);
                }
                let decoded = frames.iter().take(n).map(|p| Ok(image::open(p).with_context(|| format!("decoding {}", p.display()))?.to_rgb8())).collect::<Result<Vec<_>>>()?;
                let refs: Vec<&image::RgbImage> = decoded.iter().collect();
                failrag_agent::compose::compose(&refs, &op.composition)
            } else {
                image::open(&input).with_context(|| format!("decoding {}", input.display()))?.to_rgb8()
            };
            let q = m.embed(&image)?;
            let filter = failrag_index::SearchFilter { operation: operation.as_deref(), rate_hz: rate };
            for (rank, hit) in idx.search(&q, k, metric, &filter).iter().enumerate() {
                let r = &idx.records()[hit.entry];
                println!("{}", serde_json::json!({"rank": rank, "entry": hit.entry, "distance": hit.distance, "metric": metric.name(),
                    "operation": r.operation, "scenario": r.scenario, "rate_hz": r.rate_hz, "instance": r.instance}));
            }
            Ok(())
        }
        IndexCommand::Separability { file, out, json } => {
            let idx = Index::open(&file)?;
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let analyses = failrag_agent::analysis::separability(&idx);
            for s in &analyses {
                let png = out.join(format!("{}.png", s.operation));
                failrag_agent::analysis::draw_heatmap(s, &png)?;
                if !json {
                    println!("{}: {} entries, {} scenarios, mean cosine distance {:.5} (heatmap {})",
                        s.operation, s.entries.len(), s.scenarios.len(), s.mean_distance, png.display());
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

fn model_command(cmd: ModelCommand) -> Result<()> {
    match cmd {
        ModelCommand::Fetch { config, url, sha256, out, retries } => {
            let cfg = config.as_deref().map(AgentConfig::load).transpose()?;
            let from_cfg = |f: fn(&AgentConfig) -> Option<String>| cfg.as_ref().and_then(f);
            let url = url.or_else(|| from_cfg(|c| c.model_url.clone())).context("no URL: give --url or model_url in the config")?;
            let sha256 = sha256
                .or_else(|| from_cfg(|c| c.model_sha256.clone()))
                .context("no checksum: give --sha256 or model_sha256 in the config (a model is never installed unchecked)")?;
            let target = out.or_else(|| cfg.as_ref().map(|c| c.model.clone())).context("no target: give --out or --config")?;
            let req = failrag_agent::fetch::FetchRequest {
                url,
                sha256,
                target: target.clone(),
                retries,
                show_progress: std::io::IsTerminal::is_terminal(&std::io::stderr()),
            };
            match failrag_agent::fetch::fetch(&req)? {
                failrag_agent::fetch::Fetched::AlreadyPresent => {
                    tracing::info!(model = %target.display(), "model already present with the expected checksum")
                }
                failrag_agent::fetch::Fetched::Downloaded { bytes, resumed_from, attempts } => {
                    tracing::info!(model = %target.display(), bytes, resumed_from, attempts, "model downloaded and verified")
                }
            }
            Ok(())
        }
        ModelCommand::Quantize { model, output } => {
            if model == output {
                anyhow::bail!("the output would replace the model it is made from; give another path");
            }
            let summary = failrag_agent::quantize::quantize_file(&model, &output)?;
            tracing::info!(
                input = %model.display(),
                output = %output.display(),
                quantized = summary.quantized,
                matmuls = summary.matmuls,
                left_f32_dynamic = summary.dynamic_operand,
                left_f32_unsupported = summary.unsupported_weight,
                weight_mb_f32 = summary.weight_bytes_f32 as f64 / 1e6,
                weight_mb_int8 = summary.weight_bytes_int8 as f64 / 1e6,
                "model quantized"
            );
            println!("{}", serde_json::to_string(&summary)?);
            Ok(())
        }
        ModelCommand::Info { model } => {
            let m = TractClipEmbedder::load(&model)?;
            println!("{}", serde_json::to_string_pretty(m.info())?);
            Ok(())
        }
        ModelCommand::Embed { model, images, threads } => {
            let m = load_model(&model, threads)?;
            for p in &images {
                let img = image::open(p).with_context(|| format!("decoding {}", p.display()))?.to_rgb8();
                let v = m.embed(&img).with_context(|| format!("embedding {}", p.display()))?;
                println!("{}", serde_json::to_string(&v)?);
            }
            Ok(())
        }
        ModelCommand::Bench { model, input_f32le, runs, warmup, threads, cache_dir, profile, tract_matmul } => {
            let t = Instant::now();
            let m = load_model_with(&model, threads, &LoadOptions { cache_dir, tract_matmul })?;
            let load_ms = t.elapsed().as_secs_f64() * 1e3;
            let side = m.info().input_size;
            // Preprocessing cost of a full-HD composed grid, the largest image the agent resizes.
            let grid = image::RgbImage::from_fn(1920, 1080, |x, y| image::Rgb([(x % 251) as u8, (y % 241) as u8, ((x + y) % 239) as u8]));
            let t = Instant::now();
            let synthetic = failrag_agent::preprocess::to_clip_tensor(&grid, side);
            let preprocess_1080p_ms = t.elapsed().as_secs_f64() * 1e3;
            let input = match input_f32le {
                Some(p) => {
                    let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
                    let want = 3 * side as usize * side as usize * 4;
                    if bytes.len() != want {
                        bail!("{} has {} bytes; a 1x3x{side}x{side} f32 tensor has {want}", p.display(), bytes.len());
                    }
                    bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
                }
                None => synthetic,
            };
            for _ in 0..warmup {
                m.run_preprocessed(input.clone())?;
            }
            let mut runs_ms = Vec::with_capacity(runs);
            for _ in 0..runs.max(1) {
                let data = input.clone();
                let t = Instant::now();
                m.run_preprocessed(data)?;
                runs_ms.push(t.elapsed().as_secs_f64() * 1e3);
            }
            if profile {
                let ops = m.profile_preprocessed(input.clone())?;
                let total: f64 = ops.iter().map(|o| o.ms).sum();
                eprintln!("{:>9} {:>6} {:>6}  operator", "ms", "share", "nodes");
                for o in &ops {
                    eprintln!("{:>9.2} {:>5.1}% {:>6}  {}", o.ms, 100.0 * o.ms / total, o.nodes, o.op);
                }
                eprintln!("{total:>9.2} 100.0% {:>6}  (sum of nodes)", ops.iter().map(|o| o.nodes).sum::<usize>());
            }
            // Peak resident memory of this process with the model loaded and run (VmHWM), and the model file's size,
            // for the "weights + 100 MB" budget.
            let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
            let kb = |key: &str| -> Option<u64> {
                status.lines().find(|l| l.starts_with(key))?.split_whitespace().nth(1)?.parse().ok()
            };
            let model_bytes = std::fs::metadata(&model).map(|m| m.len()).unwrap_or(0);
            println!("{}", serde_json::json!({
                "engine": "failrag-agent (tract)", "threads": threads, "load_ms": load_ms,
                "preprocess_1080p_ms": preprocess_1080p_ms, "runs_ms": runs_ms,
                "peak_rss_mb": kb("VmHWM:").map(|k| k as f64 / 1024.0), "rss_mb": kb("VmRSS:").map(|k| k as f64 / 1024.0),
                "model_file_mb": model_bytes as f64 / 1048576.0,
            }));
            Ok(())
        }
    }
}
