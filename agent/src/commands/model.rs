//! `failrag-agent model info | embed | fetch | quantize | spatial | bench`: the CLIP image encoder.

use anyhow::{bail, Context, Result};
use failrag_clip::{ClipEncoder, LoadOptions};
use failrag_method::config::AgentConfig;
use failrag_method::embedder::load_encoder;
use failrag_tools::fetch;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Subcommand, Debug)]
pub enum ModelCommand {
    /// Print the model's inputs, outputs, chosen embedding output, input size and embedding size (JSON).
    Info {
        /// The ONNX image encoder.
        model: PathBuf,
    },
    /// For each image, print the L2-normalised embedding after the agent's own preprocessing (one JSON array per line).
    Embed {
        /// The ONNX image encoder.
        model: PathBuf,
        /// Images to embed (PNG or JPEG).
        #[arg(required = true)]
        images: Vec<PathBuf>,
        /// Threads for the encoder's inference.
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    /// Download a model: resumes an interrupted transfer, checks the SHA-256, moves the file into place atomically.
    /// Takes the URL, checksum and target path from the config (`model_url`, `model_sha256`, `model`), or from the
    /// flags, which override it.
    Fetch {
        /// The agent's config: `model_url`, `model_sha256` and `model` (the flags override them).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Where the model is served (http or https).
        #[arg(long)]
        url: Option<String>,
        /// Lower-case hex SHA-256 of the model file (never installed unchecked).
        #[arg(long)]
        sha256: Option<String>,
        /// Target path (default: the config's `model`).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Further attempts after an interrupted transfer, each resuming where the last stopped.
        #[arg(long, default_value_t = 3)]
        retries: u32,
        /// Print one JSON object (target, outcome, bytes, resumed_from, attempts) instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Write a copy of an ONNX image encoder with int8 weights: every MatMul whose weight is a 2-D f32 tensor in
    /// the file, and the ViT patch embedding's convolution (written as the matmul it is), runs as an int8 product
    /// (weights per output column, activations per tensor, both symmetric and the activations' scale computed per
    /// run). Faster in tract and ~4x smaller, at a small numerical cost: compare
    /// `model embed` of both files on your own images before deploying, and build the index with the quantized file
    /// (it is a different model, with its own SHA-256).
    Quantize {
        /// The ONNX image encoder to quantize.
        model: PathBuf,
        /// Where to write the quantized model (replaced atomically).
        #[arg(long, short)]
        output: PathBuf,
        /// Bits of the weights' range: 8 (±127); 7 (±63) lets the agent's int8 kernel use its faster instruction
        /// on CPUs without VNNI (most industrial PCs), exactly: 0.77-0.79x the pass there, level with onnxruntime's
        /// int8, at ~2.8x the embedding's error (BENCHMARKS.md). On a CPU with VNNI both run on the VNNI kernel.
        /// Check retrieval on your own windows either way.
        #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u8).range(7..=8))]
        weight_bits: u8,
        /// Print the summary as one JSON object (matmuls, quantized, what was left in f32, weight bytes) instead of
        /// text.
        #[arg(long)]
        json: bool,
    },
    /// Write a copy of a convolutional image encoder whose embedding is its last feature map pooled on a GRID x
    /// GRID grid instead of globally (the cells side by side): spatial features, which compare the same region of
    /// two windows (`failrag-agent eval --model` of both files measures it; on the synthetic set a 3 x 3 grid raised
    /// every operation). An encoder ending in GlobalAveragePool -> Flatten only (a ViT is refused). It is a
    /// different model, with its own SHA-256 and GRID² times the embedding: build the index with it.
    Spatial {
        /// The convolutional ONNX image encoder to rewrite.
        model: PathBuf,
        /// Where to write the spatial encoder (replaced atomically).
        #[arg(long, short)]
        output: PathBuf,
        /// Cells each way.
        #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..=16))]
        grid: u32,
    },
    /// Time the forward pass (for bench/embed_vs_onnxruntime.py): prints one JSON object with per-run times.
    Bench {
        /// The ONNX image encoder to time.
        model: PathBuf,
        /// Preprocessed input, 1x3xSxS float32 little-endian; default: a synthetic frame through the agent's
        /// preprocessing.
        #[arg(long)]
        input_f32le: Option<PathBuf>,
        /// Timed runs.
        #[arg(long, default_value_t = 10)]
        runs: usize,
        /// Untimed runs before them.
        #[arg(long, default_value_t = 2)]
        warmup: usize,
        /// Threads for the encoder's inference.
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// NNEF cache directory for the decluttered model (as the agent's `model_cache_dir`); default: no cache.
        #[arg(long)]
        cache_dir: Option<PathBuf>,
        /// After the timed runs, run once more timing every node and print the time per operator kind to stderr.
        #[arg(long)]
        profile: bool,
        /// Run the constant-weight matmuls (f32 and int8), attention cores and layer norms on tract's kernels
        /// instead of the agent's own (config `tract_matmul`), e.g. to compare the two.
        #[arg(long)]
        tract_matmul: bool,
        /// Images per forward pass: the plan is built for this batch and each run embeds that many copies of the
        /// input (`runs_ms` is per pass; divide by the batch for the time per image).
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=64))]
        batch: u32,
    },
}

pub fn run(cmd: ModelCommand) -> Result<()> {
    match cmd {
        ModelCommand::Fetch { config, url, sha256, out, retries, json } => {
            let cfg = config.as_deref().map(AgentConfig::load).transpose()?;
            let from_cfg = |f: fn(&AgentConfig) -> Option<String>| cfg.as_ref().and_then(f);
            let url = url
                .or_else(|| from_cfg(|c| c.model_url.clone()))
                .context("no URL: give --url or model_url in the config")?;
            let sha256 = sha256.or_else(|| from_cfg(|c| c.model_sha256.clone())).context(
                "no checksum: give --sha256 or model_sha256 in the config (a model is never installed unchecked)",
            )?;
            let target =
                out.or_else(|| cfg.as_ref().map(|c| c.model.clone())).context("no target: give --out or --config")?;
            let req = fetch::FetchRequest {
                url,
                sha256,
                target: target.clone(),
                retries,
                show_progress: std::io::IsTerminal::is_terminal(&std::io::stderr()),
            };
            let fetched = fetch::fetch(&req)?;
            let (outcome, bytes, resumed_from, attempts) = match fetched {
                fetch::Fetched::AlreadyPresent => {
                    tracing::info!(model = %target.display(), "model already present with the expected checksum");
                    ("already-present", 0, 0, 0)
                }
                fetch::Fetched::Downloaded { bytes, resumed_from, attempts } => {
                    tracing::info!(model = %target.display(), bytes, resumed_from, attempts, "model downloaded and verified");
                    ("downloaded", bytes, resumed_from, attempts)
                }
            };
            if json {
                let line = serde_json::json!({
                    "target": target, "sha256": req.sha256, "outcome": outcome, "bytes": bytes,
                    "resumed_from": resumed_from, "attempts": attempts,
                });
                println!("{line}");
            } else {
                println!("{}: {outcome}, SHA-256 {} verified", target.display(), req.sha256);
            }
            Ok(())
        }
        ModelCommand::Quantize { model, output, weight_bits, json } => {
            if model == output {
                anyhow::bail!("the output would replace the model it is made from; give another path");
            }
            let options = failrag_clip::QuantizeOptions { weight_bits };
            // A ViT-B/32 file is read, rewritten and written in several seconds on an industrial PC: show the step.
            let bar = super::progress_bar(failrag_clip::QUANTIZE_STEPS.len() as u64, "quantizing");
            let mut started = 0;
            let summary = failrag_clip::quantize_file_reporting(&model, &output, &options, &mut |step| {
                bar.set_position(started);
                bar.set_message(step);
                started += 1;
            });
            bar.finish_and_clear();
            let summary = summary?;
            tracing::info!(
                input = %model.display(),
                output = %output.display(),
                quantized = summary.quantized,
                matmuls = summary.matmuls,
                patch_embeddings = summary.patch_embeddings,
                left_f32_dynamic = summary.dynamic_operand,
                left_f32_unsupported = summary.unsupported_weight,
                weight_mb_f32 = summary.weight_bytes_f32 as f64 / 1e6,
                weight_mb_int8 = summary.weight_bytes_int8 as f64 / 1e6,
                weight_bits,
                "model quantized"
            );
            if json {
                println!("{}", serde_json::to_string(&summary)?);
            } else {
                println!(
                    "{}: {} of {} MatMuls int8 ({} patch embedding), weights {:.1} MB -> {:.1} MB ({weight_bits}-bit); \
                     left in f32: {} computed at run time, {} unsupported",
                    output.display(),
                    summary.quantized,
                    summary.matmuls,
                    summary.patch_embeddings,
                    summary.weight_bytes_f32 as f64 / 1e6,
                    summary.weight_bytes_int8 as f64 / 1e6,
                    summary.dynamic_operand,
                    summary.unsupported_weight
                );
            }
            Ok(())
        }
        ModelCommand::Spatial { model, output, grid } => {
            if model == output {
                anyhow::bail!("the output would replace the model it is made from; give another path");
            }
            let input_size = ClipEncoder::load(&model)?.identity().input_size as usize;
            let s = failrag_clip::spatial_grid_file(&model, &output, grid as usize, input_size)?;
            tracing::info!(input = %model.display(), output = %output.display(), grid, map_side = s.map_side,
                channels = s.channels, kernel = s.kernel, stride = s.stride, embedding_dim = s.embedding_dim,
                "spatial encoder written");
            println!(
                "{}",
                serde_json::json!({"grid": grid, "map_side": s.map_side, "channels": s.channels,
                "kernel": s.kernel, "stride": s.stride, "embedding_dim": s.embedding_dim})
            );
            Ok(())
        }
        ModelCommand::Info { model } => {
            let m = ClipEncoder::load(&model)?;
            println!("{}", serde_json::to_string_pretty(m.info())?);
            Ok(())
        }
        ModelCommand::Embed { model, images, threads } => {
            let m = load_encoder(&model, threads, &LoadOptions::default())?;
            for p in &images {
                let img = failrag_process::read_image(p)?;
                let v = m.embed(&img).with_context(|| format!("embedding {}", p.display()))?;
                println!("{}", serde_json::to_string(&v)?);
            }
            Ok(())
        }
        ModelCommand::Bench { model, input_f32le, runs, warmup, threads, cache_dir, profile, tract_matmul, batch } => {
            let t = Instant::now();
            let batch = batch as usize;
            let m = load_encoder(&model, threads, &LoadOptions { cache_dir, tract_matmul, max_batch: batch })?;
            let load_ms = t.elapsed().as_secs_f64() * 1e3;
            let side = m.info().input_size;
            // Preprocessing cost of a full-HD composed grid, the largest image the agent resizes.
            let grid = image::RgbImage::from_fn(1920, 1080, |x, y| {
                image::Rgb([(x % 251) as u8, (y % 241) as u8, ((x + y) % 239) as u8])
            });
            let t = Instant::now();
            let synthetic = failrag_clip::to_clip_tensor(&grid, side);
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
            let input = input.repeat(batch);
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
            println!(
                "{}",
                serde_json::json!({
                    "engine": "failrag-agent (tract)", "threads": threads, "batch": batch, "load_ms": load_ms,
                    "preprocess_1080p_ms": preprocess_1080p_ms, "runs_ms": runs_ms,
                    "peak_rss_mb": kb("VmHWM:").map(|k| k as f64 / 1024.0), "rss_mb": kb("VmRSS:").map(|k| k as f64 / 1024.0),
                    "model_file_mb": model_bytes as f64 / 1048576.0,
                })
            );
            Ok(())
        }
    }
}
