//! `failrag-agent eval`: how well retrieval identifies the failures of a labelled dataset.

use anyhow::{Context, Result};
use failrag_clip::LoadOptions;
use failrag_index::Metric;
use failrag_method::embedder::load_encoder;
use failrag_method::retrieve::{RetrievalMode, VoteWeighting};
use failrag_tools::dataset::Dataset;
use failrag_tools::eval::vlm::{VlmEval, EVAL_CONTEXT_TOKENS};
use failrag_tools::eval::{self, EvalOptions};
use failrag_vlm::backend::{Generation, Timeouts};
use failrag_vlm::ollama::OllamaBackend;
use failrag_vlm::secret::Secret;
use std::path::PathBuf;
use std::time::Duration;

/// How long the VLM server keeps the model loaded between the evaluation's requests.
const EVAL_KEEP_ALIVE: &str = "10m";

/// Evaluate retrieval on a labelled dataset (the layout `index build` reads), as the paper does: per operation,
/// scenario and rate a seeded split into references and held-out instances; each held-out instance retrieved
/// against the references per metric and k; top-1 and vote scenario accuracy, per-object status and sub-failure
/// accuracy, confusion matrices, all with 95 % Wilson intervals. Writes split.json, results.csv, summary.json,
/// manifest.json, the figures (figures/*.png) and report.html into --out; embeddings are cached there, so a rerun (other metrics, k, split) embeds nothing twice.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// The labelled dataset folder (layout: docs/operator-manual.md, "Dataset layout").
    #[arg(long)]
    dataset: PathBuf,
    /// The encoder (ONNX).
    #[arg(long)]
    model: PathBuf,
    /// Output folder (created; an earlier run's cache in it is reused).
    #[arg(long)]
    out: PathBuf,
    /// Instances per {operation, scenario, rate} that become references; the rest are held out (the paper: 5 of 8).
    #[arg(long, default_value_t = 5)]
    references: usize,
    /// Seed of the split.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Use the split of an earlier run (its split.json) instead of drawing one.
    #[arg(long)]
    split: Option<PathBuf>,
    /// Values of k, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,3,5")]
    k: Vec<usize>,
    /// Metrics, comma-separated: cosine, l2, dot.
    #[arg(long, value_delimiter = ',', default_value = "cosine,l2,dot")]
    metric: Vec<String>,
    /// As the agent's `unknown_margin`.
    #[arg(long, default_value_t = 0.0)]
    unknown_margin: f32,
    #[arg(long, default_value = "unit", value_parser = super::parse_embeddings, help = super::EMBEDDINGS_HELP)]
    embeddings: failrag_index::Embeddings,
    /// Retrieval modes to compare, comma-separated: composite (the paper's one tiled image), frames (each frame
    /// embedded alone, compared time-aligned with one frame of shift), both (the distances mixed by
    /// --frames-weight). frames and both embed every frame once (cached).
    #[arg(long, value_delimiter = ',', default_value = "composite")]
    mode: Vec<String>,
    /// The frames' share of the distance in `both` mode (0..=1).
    #[arg(long, default_value_t = 0.5)]
    frames_weight: f32,
    /// Also measure failures never seen before: each anomalous scenario in turn left out of the memory, its
    /// windows flagged (farther than the open-set threshold calibrated from the references), misnamed as a known
    /// failure, or called normal; and how often the threshold flags normal windows.
    #[arg(long)]
    leave_out_scenario: bool,
    /// How the top-k references' votes count: majority (one each, the paper's) or dudani (weighted by distance, from
    /// 1 for the nearest to 0 for the k-th).
    #[arg(long, default_value = "majority", value_parser = ["majority", "dudani"])]
    vote: String,
    /// Compose each window from its frames' differences from its first frame (what moved; the static scene drops
    /// out): a retrieval lever measured here, not yet in the index format or the agent.
    #[arg(long)]
    difference: bool,
    /// How frames are aligned in frames and both modes: shift (the agent's: one frame either way) or dtw (dynamic
    /// time warping, which aligns a pause or a slow motion away).
    #[arg(long, default_value = "shift", value_parser = ["shift", "dtw"])]
    alignment: String,
    /// A region of interest of an operation, OPERATION=X,Y,W,H as fractions of the frame (repeatable): its frames are
    /// cropped to it before they are composed or embedded (`index build --roi` writes it into an index, the agent then crops alike).
    #[arg(long, value_name = "OPERATION=X,Y,W,H")]
    roi: Vec<String>,
    /// Threads for the encoder's inference.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Also compare plain VLM with VLM-RAG on the held-out instances: the Ollama host's URL (fixed settings:
    /// temperature 0, 512 answer tokens, num_ctx 8192). For the live settings, give --config instead.
    #[arg(long, requires = "vlm_model", conflicts_with = "config")]
    vlm: Option<String>,
    /// Compare plain VLM with VLM-RAG through the `[vlm]` host of an agent config, as the running agent talks to it:
    /// its api (ollama or openai), model, token, CA, timeouts, num_ctx, temperature and num_predict.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// The vision model on that host (e.g. qwen2.5vl:7b).
    #[arg(long, requires = "vlm", conflicts_with = "config")]
    vlm_model: Option<String>,
    /// References sent to VLM-RAG.
    #[arg(long, default_value_t = 3)]
    vlm_k: usize,
    /// Seconds one answer may take.
    #[arg(long, default_value_t = 300.0)]
    vlm_timeout: f64,
}

pub fn run(args: EvalArgs) -> Result<()> {
    let metrics = args
        .metric
        .iter()
        .map(|m| Metric::parse(m).with_context(|| format!("unknown metric {m:?}; use cosine, l2 or dot")))
        .collect::<Result<Vec<_>>>()?;
    if !args.unknown_margin.is_finite() || args.unknown_margin < 0.0 {
        anyhow::bail!("--unknown-margin {}: must be a finite distance ≥ 0", args.unknown_margin);
    }
    let modes = args
        .mode
        .iter()
        .map(|m| RetrievalMode::parse(m).with_context(|| format!("unknown mode {m:?}; use composite, frames or both")))
        .collect::<Result<Vec<_>>>()?;
    if !(0.0..=1.0).contains(&args.frames_weight) {
        anyhow::bail!("--frames-weight {}: must be within 0..=1", args.frames_weight);
    }
    let dataset = Dataset::scan(&args.dataset)?;
    let (dataset_sha256, dataset_files) = failrag_tools::dataset::dataset_digest(&args.dataset)?;
    let embedder = load_encoder(&args.model, args.threads, &LoadOptions::default())?;
    let options = EvalOptions {
        references: args.references,
        seed: args.seed,
        split_file: args.split.clone(),
        metrics,
        ks: args.k.clone(),
        unknown_margin: args.unknown_margin,
        embeddings: args.embeddings,
        modes,
        frames_weight: args.frames_weight,
        leave_out_scenario: args.leave_out_scenario,
        vote_weighting: VoteWeighting::parse(&args.vote).context("--vote: majority or dudani")?,
        difference: args.difference,
        roi: args
            .roi
            .iter()
            .map(|r| super::parse_operation_region("--roi", r).map(|o| (o.operation, o.region)))
            .collect::<Result<_>>()?,
        alignment: match args.alignment.as_str() {
            "dtw" => failrag_index::FrameAlignment::Dtw,
            _ => failrag_method::retrieve::LIVE_ALIGNMENT,
        },
    };
    let bar = super::progress_bar(0, "embedding");
    let result = eval::run(&dataset, &embedder, &options, &args.out, |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })?;
    bar.finish_and_clear();
    let identity = embedder.identity();
    // The fixtures' and the bench's random-weight encoders say so in their file names.
    let is_untrained = identity.name.contains("untrained");
    let manifest = serde_json::json!({
        "command": std::env::args().collect::<Vec<_>>(),
        "version": env!("CARGO_PKG_VERSION"),
        "dataset": args.dataset.display().to_string(),
        "dataset_sha256": dataset_sha256, "dataset_files": dataset_files,
        "model": identity.name, "model_sha256": identity.sha256,
        "untrained": is_untrained,
        "seed": args.seed, "references_per_set": args.references,
        "split": args.split.as_ref().map(|p| p.display().to_string()),
        "k": args.k, "metrics": args.metric, "modes": args.mode, "frames_weight": args.frames_weight, "unknown_margin": args.unknown_margin, "vote": args.vote, "difference": args.difference, "alignment": args.alignment, "roi": args.roi,
        "embeddings": result.summary.embeddings,
        "frames_per_window": result.summary.frames_per_window,
        "embedded": result.embedded, "from_cache": result.from_cache,
    });
    failrag_method::files::write_file_atomically(
        &args.out.join("manifest.json"),
        &serde_json::to_vec_pretty(&manifest)?,
    )
    .with_context(|| format!("writing {}", args.out.join("manifest.json").display()))?;
    let vlm = match (&args.vlm, &args.vlm_model, &args.config) {
        (_, _, Some(path)) => Some(vlm_from_config(path, args.vlm_k)?),
        (Some(url), Some(model), None) => {
            let timeout = Duration::try_from_secs_f64(args.vlm_timeout)
                .ok()
                .filter(|d| !d.is_zero())
                .with_context(|| format!("--vlm-timeout {}: not a positive number of seconds", args.vlm_timeout))?;
            let timeouts = Timeouts {
                connect: Duration::from_secs(5),
                first_byte: timeout,
                between_chunks: timeout,
                metadata: Duration::from_secs(10),
            };
            let token = Secret::from_credentials().transpose()?;
            let backend = OllamaBackend::new(url, token, timeouts, None, EVAL_KEEP_ALIVE.into())
                .map_err(|e| anyhow::anyhow!("--vlm: {e}"))?;
            Some(VlmEval {
                backend: std::sync::Arc::new(backend),
                model: model.clone(),
                k: args.vlm_k.max(1),
                timeout,
                generation: Generation { temperature: 0.0, max_tokens: 512, seed: 0 },
                context_tokens: EVAL_CONTEXT_TOKENS,
            })
        }
        _ => None,
    };
    let vlm = match vlm {
        Some(v) => {
            let bar = super::progress_bar(0, "asking the VLM");
            let summary = failrag_tools::eval::vlm::compare(&dataset, &result, &v, &args.out, |done, total| {
                bar.set_length(total as u64);
                bar.set_position(done as u64);
            })?;
            bar.finish_and_clear();
            Some(summary)
        }
        _ => None,
    };
    let report = failrag_tools::eval::report::write(&result, vlm.as_ref(), &identity.name, is_untrained, &args.out)?;
    let untrained = if is_untrained { " (UNTRAINED model: a baseline, not CLIP)" } else { "" };
    println!(
        "{}: {} held-out instances against {} references, model {}{untrained}; {} embedded, {} from the cache",
        args.out.display(),
        result.summary.held_out,
        result.summary.references,
        identity.name,
        result.embedded,
        result.from_cache
    );
    println!("{:<10} {:<8} {:>3}  {:>10}  {:>10}  {:>10}", "mode", "metric", "k", "top-1", "vote", "status");
    for m in &result.summary.macro_averages {
        println!(
            "{:<10} {:<8} {:>3}  {:>9.1}%  {:>9.1}%  {:>9.1}%",
            m.mode,
            m.metric,
            m.k,
            100.0 * m.top1_scenario,
            100.0 * m.vote_scenario,
            100.0 * m.status
        );
    }
    println!(
        "report: {} ({} figures in {})",
        report.html.display(),
        report.figures.len(),
        args.out.join("figures").display()
    );
    if let Some(v) = &vlm {
        println!(
            "VLM {} (k = {}): {} asked, {} from the cache, {} failed",
            v.model,
            v.k,
            v.asked,
            v.from_cache,
            v.failures.len()
        );
        for o in &v.operations {
            println!(
                "  {}: status plain VLM {:.1} %, VLM-RAG {:.1} % ({:+.1} pp)",
                o.operation,
                100.0 * o.plain.status_mean,
                100.0 * o.rag.status_mean,
                o.difference_pp
            );
        }
    }
    for n in result.summary.novelty.iter().filter(|n| n.scenario == "all") {
        println!(
            "never seen ({} {} {}): {:.1} % flagged, {:.1} % misnamed, {:.1} % called normal of {} windows; {:.1} % of normal windows flagged",
            n.operation,
            n.mode,
            n.metric,
            100.0 * n.flagged.accuracy,
            100.0 * n.misnamed.accuracy,
            100.0 * n.called_normal.accuracy,
            n.windows,
            100.0 * n.normal_flagged.accuracy
        );
    }
    if !result.summary.novelty_thresholds.is_empty() {
        println!(
            "open-set thresholds for agent.toml: {}",
            args.out.join(failrag_tools::eval::novelty::OPEN_SET_FILE).display()
        );
    }
    for (op, mode, low) in &result.summary.recommended_modes {
        println!("recommended for {op}: retrieval = {mode:?} (vote accuracy at least {:.1} % at 95 %)", 100.0 * low);
    }
    for s in &result.summary.skipped {
        println!("skipped {}/{}/{}hz: {}", s.operation, s.scenario, s.rate_hz, s.reason);
    }
    Ok(())
}

/// The `[vlm]` host of an agent config, probed and warmed up as the running agent does (so an OpenAI server's
/// `json_schema` dialect is learned before the first question), with the live settings.
fn vlm_from_config(path: &std::path::Path, k: usize) -> Result<VlmEval> {
    let cfg = failrag_method::config::AgentConfig::load(path)?;
    let v = cfg.vlm.clone().with_context(|| format!("{}: no [vlm] section", path.display()))?;
    let client = cfg.vlm_client()?.with_context(|| format!("{}: no [vlm] section", path.display()))?;
    let server = client.backend.probe(&v.model).map_err(|e| anyhow::anyhow!("{}: {e}", client.backend.base_url()))?;
    let context_tokens = if v.num_ctx > 0 { v.num_ctx } else { EVAL_CONTEXT_TOKENS };
    client.backend.warm_up(&v.model, context_tokens).map_err(|e| anyhow::anyhow!("warm-up: {e}"))?;
    tracing::info!(host = %client.backend.base_url(), protocol = client.backend.protocol(), version = %server.version,
        model = %v.model, "VLM host ready for the evaluation");
    Ok(VlmEval {
        backend: client.backend,
        model: v.model.clone(),
        k: k.max(1),
        timeout: Duration::from_secs_f64(v.deadline_s.clamp(0.001, 1e6)),
        generation: Generation { temperature: v.temperature, max_tokens: v.num_predict, seed: 0 },
        context_tokens,
    })
}
