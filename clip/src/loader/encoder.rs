//! The encoder: a CLIP image encoder in ONNX, run on the CPU by tract.
//!
//! The loader accepts the layouts real exporters produce: open_clip TorchScript exports (QuickGELU or exact GELU),
//! torch ≥ 2.9 dynamo exports (whose `value_info` carries a symbolic batch that would not unify with a pinned
//! batch of 1, so value_info is ignored: tract infers every intermediate shape itself), and Hugging Face
//! `CLIPVisionModelWithProjection` exports with several outputs (`image_embeds` is picked). Input resolution and
//! embedding size are read from the graph.

use crate::error::{ClipError, Result};
use crate::model_file::DEFAULT_INPUT_SIZE;
use crate::ops::dense::DenseF32;
use crate::ops::dense_i8::DenseI8;
use crate::rewrite::fuse_quick_gelus;
use image::RgbImage;
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tract_onnx::prelude::*;
use tract_onnx::tract_hir::internal::{DimLike, Factoid};

/// What ties an embedding to the model that made it: the file's name and SHA-256, and the two sizes an index must
/// agree with.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct EncoderIdentity {
    pub name: String,
    /// Of the model file, lowercase hex.
    pub sha256: String,
    /// The square input side, in pixels.
    pub input_size: u32,
    pub embedding_dim: u32,
}

/// What the loader found in a model file (`failrag-agent model info`).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct ModelInfo {
    pub path: String,
    pub sha256: String,
    pub inputs: Vec<TensorInfo>,
    pub outputs: Vec<TensorInfo>,
    /// The output the agent uses.
    pub embedding_output: String,
    pub input_size: u32,
    pub embedding_dim: u32,
    /// Set for a file written by `failrag-agent model quantize` (what it did, from the model's metadata).
    #[serde(default)]
    pub quantization: Option<String>,
    /// What the agent rewrote in the graph for speed (same function): a way to check an export takes the fast path.
    #[serde(default)]
    pub rewrites: Rewrites,
    /// The batch sizes a plan was built for (`[1]` unless [`LoadOptions::max_batch`] asked for more).
    #[serde(default)]
    pub batches: Vec<usize>,
}

/// Counts of the loader's graph rewrites (patchify.rs, int8_ops.rs, row_softmax.rs, dense.rs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Rewrites {
    /// Patch-embedding convolutions run as matmuls.
    pub patch_embeddings: usize,
    /// int8 quantization prologues and rescaling epilogues fused into one operator each (`model quantize` files).
    pub int8_quantize_fused: usize,
    pub int8_dequantize_fused: usize,
    /// Softmaxes run by the agent's row softmax (those outside an attention core).
    pub row_softmaxes: usize,
    /// Attention cores (scores, scale, softmax, weighted sum) run as one operator, heads on the pool (attention.rs).
    #[serde(default)]
    pub attention_cores: usize,
    /// Layer norms run with their scale and shift as one pass per row (layer_norm.rs).
    #[serde(default)]
    pub layer_norms: usize,
    /// f32 matmuls with a constant weight (every projection and MLP layer) run by the agent's own kernel (dense.rs).
    #[serde(default)]
    pub agent_matmuls: usize,
    /// QuickGELUs computed by the agent's matmul before them, instead of by three tract ops.
    #[serde(default)]
    pub quick_gelus_fused: usize,
    /// int8 matmuls (`model quantize` files) run by the agent's integer kernel, each with its quantize and rescale
    /// steps (dense_i8.rs).
    #[serde(default)]
    pub agent_int8_matmuls: usize,
    /// Of those, the ones on the unsigned × signed kernel (`vpmaddubsw`: every pair of weights within ±128 together,
    /// as `model quantize`'s 7-bit weights always are; with VNNI, `vpdpbusd` and every weight); the others take the
    /// i16 kernel.
    #[serde(default)]
    pub agent_int8_matmuls_u8: usize,
    /// The integer kernel those run on: `avx512-vnni`, `avx512-bw`, `avx-vnni`, `avx2` or `portable` (a VNNI kernel
    /// only once it computed a test product exactly on this CPU).
    #[serde(default)]
    pub agent_int8_kernel: Option<crate::ops::dense_i8::IsaI8>,
}

/// How [`ClipEncoder::load_with`] builds the plan.
#[derive(Debug, Clone, Default)]
pub struct LoadOptions {
    /// NNEF cache folder (see [`ClipEncoder::load_cached`]); `None`: no cache.
    pub cache_dir: Option<PathBuf>,
    /// Leave the matmuls, f32 and int8, the attention cores and the layer norms to tract's kernels instead of the
    /// agent's (dense.rs, dense_i8.rs, attention.rs, layer_norm.rs): config `tract_matmul`, `model bench --tract-matmul`. The agent's kernels need AVX-512 or AVX2
    /// either way (or `FAILRAG_DENSE_ISA=portable` for the int8 one).
    pub tract_matmul: bool,
    /// The largest number of images one forward pass takes ([`ClipEncoder::embed_raw_batch`]): a plan is built for
    /// one image and for every power of two up to this; 0 and 1 both mean one image per pass. The int8 matmuls of a
    /// batch plan quantize each image with its own scale; a model whose batch plan would still let its images move
    /// each other's outputs (checked at load on synthetic images) runs one image per pass.
    pub max_batch: usize,
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TensorInfo {
    pub name: String,
    /// As declared in the graph; symbolic dimensions by name.
    pub shape: String,
}

/// SHA-256 of a file, lowercase hex.
pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    let mut file = std::fs::File::open(path)?;
    let mut hasher = Sha256::new();
    std::io::copy(&mut file, &mut hasher)?;
    Ok(hasher.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Sets tract's executor for `threads` matmul threads (process-wide).
pub fn configure_threads(threads: usize) {
    use tract_linalg::multithread::{set_default_executor, set_threading_panel_threshold, Executor};
    let pool = if threads > 1 {
        rayon::ThreadPoolBuilder::new().num_threads(threads).thread_name(|i| format!("embed-{i}")).build().ok()
    } else {
        None
    };
    match pool {
        Some(pool) => {
            set_default_executor(Executor::MultiThread(Arc::new(pool)));
            // The default threshold (64 panels) keeps ViT-B/32's matmuls single-threaded; 0 lets every matmul split.
            set_threading_panel_threshold(0);
        }
        None => set_default_executor(Executor::SingleThread),
    }
}

fn shape_text(fact: &InferenceFact) -> String {
    format!("{:?}", fact.shape)
}

/// A CLIP image encoder loaded and optimised for this CPU; shared between threads (`&self` everywhere).
pub struct ClipEncoder {
    /// One plan per batch size, the batch of one first, then ascending (see [`LoadOptions::max_batch`]).
    plans: Vec<(usize, Arc<TypedRunnableModel>)>,
    identity: EncoderIdentity,
    info: ModelInfo,
    /// Whether a plan has tract's matmuls: then a pass holds [`TRACT_PASS`] for its length.
    tract_matmuls: bool,
}

/// An ONNX file parsed into tract's graph, its embedding output chosen, before its input is pinned to a batch size:
/// parsed once per load however many batch sizes get a plan (each parse of ViT-B/32 takes about a second).
#[derive(Clone)]
struct ParsedOnnx {
    model: InferenceModel,
    inputs: Vec<TensorInfo>,
    outputs: Vec<TensorInfo>,
    chosen: usize,
    input_size: u32,
    quantization: Option<String>,
    rewrites: Rewrites,
}

impl ClipEncoder {
    /// Loads, pins the input to 1×3×S×S, optimises. No cache, one image per pass.
    pub fn load(path: &Path) -> Result<Self> {
        Self::load_cached(path, None)
    }

    /// Like [`load`](Self::load), with an NNEF cache of the decluttered model in `cache_dir`: parsing the ONNX
    /// protobuf and decluttering it is most of the start-up, and the cache skips both. The cache entry is found by
    /// the model file's size and modification time and then checked against its SHA-256 (computed anyway, in
    /// parallel, because it ties the model to its index), so a changed model file is never served from a stale
    /// entry. A cache that cannot be read or written is logged and ignored.
    pub fn load_cached(path: &Path, cache_dir: Option<&Path>) -> Result<Self> {
        Self::load_with(path, &LoadOptions { cache_dir: cache_dir.map(Path::to_path_buf), ..LoadOptions::default() })
    }

    /// Loads with the options given (cache, matmul kernel, batch sizes).
    pub fn load_with(path: &Path, options: &LoadOptions) -> Result<Self> {
        let t = std::time::Instant::now();
        // The digest is computed while tract reads the same file.
        let mut digest = FileDigest::start(path);
        let batches = plan_batches(options.max_batch);
        let (mut plans, mut first_info, mut reference, mut shared) = (Vec::new(), None, None, 0);
        let mut parsed = None;
        for (i, &batch) in batches.iter().enumerate() {
            let last = i + 1 == batches.len();
            let (mut model, info) = Self::substituted(path, options, batch, last, &mut parsed, &mut digest)?;
            match &reference {
                None if batches.len() > 1 => reference = Some(crate::ops::PackedByName::of(&model)),
                Some(r) => {
                    shared += crate::ops::share_weights(&mut model, r);
                    // The int8 matmuls quantize each image with its own scale, as a pass of that image alone does.
                    if let Err(why) = crate::ops::assign_images(&mut model, r, batch) {
                        tracing::warn!(model = %path.display(), batch, "{why}; this model embeds one image per pass");
                        break;
                    }
                }
                None => {}
            }
            let mut optimised = model.into_optimized().map_err(ClipError::onnx(path))?;
            let row_softmaxes = crate::ops::row_softmax::substitute(&mut optimised).map_err(ClipError::onnx(path))?;
            let plan = optimised.into_runnable().map_err(ClipError::onnx(path))?;
            match &first_info {
                None => {
                    let mut info: ModelInfo = info;
                    info.rewrites.row_softmaxes = row_softmaxes;
                    first_info = Some(info);
                }
                // A plan the rewrites did not reach alike would be slower per image than the batch of one.
                Some(one)
                    if one.rewrites.attention_cores != info.rewrites.attention_cores
                        || one.rewrites.agent_matmuls != info.rewrites.agent_matmuls
                        || one.rewrites.agent_int8_matmuls != info.rewrites.agent_int8_matmuls =>
                {
                    tracing::warn!(model = %path.display(), batch, one = ?one.rewrites, this = ?info.rewrites,
                        "the plan for this batch size took fewer of the agent's operators than the plan for one image");
                }
                Some(_) => {}
            }
            plans.push((batch, plan));
        }
        let info = first_info.ok_or_else(|| ClipError::Inference("no plan was built".into()))?;
        let tract_matmuls =
            plans.iter().flat_map(|(_, p)| p.model().nodes().iter()).any(|n| n.op().name().contains("MatMul"));
        if plans.len() > 1 {
            tracing::debug!(batches = ?batches, shared_weights = shared, load_ms = t.elapsed().as_secs_f64() * 1e3,
                "plans for batches built");
        }
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let identity = EncoderIdentity {
            name,
            sha256: info.sha256.clone(),
            input_size: info.input_size,
            embedding_dim: info.embedding_dim,
        };
        let mut encoder = Self { plans, identity, info, tract_matmuls };
        // Whatever the graph does, a batch plan is kept only if each image comes out as it does alone: a graph with
        // a statistic over the whole tensor (a per-pass quantization scale the agent did not take over, a norm over
        // the batch) would let the images of a batch move each other's embeddings.
        if let Err(why) = encoder.images_stay_apart() {
            tracing::warn!(model = %path.display(), "{why}; this model embeds one image per pass");
            encoder.plans.truncate(1);
        }
        encoder.info.batches = encoder.plans.iter().map(|(b, _)| *b).collect();
        Ok(encoder)
    }

    /// The decluttered model for `batch` images per pass (from the NNEF cache or the ONNX file, whose parse is kept
    /// in `parsed` for the next batch size unless this is the `last`), with the agent's operators put in, and what
    /// the loader found.
    fn substituted(
        path: &Path,
        options: &LoadOptions,
        batch: usize,
        last: bool,
        parsed: &mut Option<ParsedOnnx>,
        digest: &mut FileDigest,
    ) -> Result<(TypedModel, ModelInfo)> {
        let t = std::time::Instant::now();
        let entry = options.cache_dir.as_deref().and_then(|d| cache::Entry::for_model(d, path, batch).ok());
        let cached = entry.as_ref().and_then(|e| e.load());
        // Without a cache entry the ONNX parse runs while the digest is computed.
        let (model, info, from_cache) = match cached {
            Some((m, i)) => (m, i, true),
            None => {
                let (m, i) = Self::decluttered(path, parsed, options.tract_matmul, batch, last)?;
                (m, i, false)
            }
        };
        let sha256 = digest.get(path)?;
        let (model, mut info, from_cache) = if from_cache && info.sha256 != sha256 {
            // Same size and time, other bytes: never serve a stale entry.
            tracing::info!(model = %path.display(), "the NNEF cache entry is for another version of the model file; rebuilding it");
            let (m, i) = Self::decluttered(path, parsed, options.tract_matmul, batch, last)?;
            (m, i, false)
        } else {
            (model, info, from_cache)
        };
        let read_ms = t.elapsed().as_secs_f64() * 1e3;
        info.sha256 = sha256;
        info.path = path.display().to_string();
        match (&entry, from_cache) {
            // The fused int8 operators (int8_ops.rs) have no NNEF form.
            (Some(_), false) if info.quantization.is_some() => {
                tracing::info!(model = %path.display(), "int8 files are not cached; the model is read from its ONNX file")
            }
            (Some(e), false) => e.store(&model, &info),
            _ => {}
        }
        // After the cache store: the cache holds tract's graph, and the agent's operators (which have no NNEF form)
        // are put in on every load.
        let mut model = model;
        if !options.tract_matmul {
            info.rewrites.attention_cores =
                crate::ops::attention::substitute(&mut model).map_err(ClipError::onnx(path))?;
            info.rewrites.layer_norms =
                crate::ops::layer_norm::substitute(&mut model).map_err(ClipError::onnx(path))?;
            info.rewrites.agent_matmuls = crate::ops::dense::substitute(&mut model).map_err(ClipError::onnx(path))?;
            // The int8 matmuls (dense_i8.rs) have a portable kernel, so they may be there without the f32 one.
            info.rewrites.quick_gelus_fused = fuse_quick_gelus::<DenseF32>(&mut model)
                .and_then(|f32s| Ok(f32s + fuse_quick_gelus::<DenseI8>(&mut model)?))
                .map_err(ClipError::onnx(path))?;
        }
        tracing::debug!(batch, from_cache, rewrites = ?info.rewrites, read_and_digest_ms = read_ms,
            substitute_ms = t.elapsed().as_secs_f64() * 1e3 - read_ms, "model load phases");
        Ok((model, info))
    }

    /// Parses the ONNX file and picks the embedding output. The int8 matmuls of a `model quantize` file go to the
    /// agent's kernel here, unless `tract_matmul`.
    fn parsed_onnx(path: &Path, tract_matmul: bool) -> Result<ParsedOnnx> {
        // What `Onnx::model_for_path` does, in two steps, to read the metadata on the way.
        let mut onnx = tract_onnx::onnx().with_ignore_value_info(true);
        crate::ops::int8_ops::register(&mut onnx);
        let tract_error = || ClipError::onnx(path);
        let unsupported = |reason: String| ClipError::unsupported(path, reason);
        let mut proto = match crate::onnx::read::read_model_proto(path) {
            Ok(proto) => proto,
            // A file that is not there is an I/O error, not a bad model.
            Err(_) if !path.is_file() => {
                let source = std::fs::metadata(path).err().unwrap_or_else(|| std::io::ErrorKind::NotFound.into());
                return Err(ClipError::Io { path: path.to_path_buf(), source });
            }
            Err(detail) => return Err(ClipError::Onnx { path: path.to_path_buf(), detail }),
        };
        let quantization =
            proto.metadata_props.iter().find(|p| p.key == crate::model_file::METADATA_KEY).map(|p| p.value.clone());
        let mut rewrites = Rewrites {
            patch_embeddings: crate::onnx::patchify::patchify(&mut proto, DEFAULT_INPUT_SIZE.into()),
            ..Rewrites::default()
        };
        if quantization.is_some() {
            let fused = crate::ops::int8_ops::fuse(&mut proto);
            (rewrites.int8_quantize_fused, rewrites.int8_dequantize_fused) = (fused.quantize, fused.dequantize);
            if !tract_matmul && crate::ops::dense_i8::isa().is_some() {
                rewrites.agent_int8_matmuls = crate::ops::int8_ops::fuse_dense(&mut proto);
                rewrites.agent_int8_kernel = crate::ops::dense_i8::isa().filter(|_| rewrites.agent_int8_matmuls > 0);
            }
        }
        // The weights are taken out of the protobuf before tract parses the graph, and turned into tensors one at a
        // time afterwards, each initializer freed as its tensor is made: tract's own parse converts them all while
        // the whole protobuf is still held, which puts the weights in memory twice at the peak (~717 MB for
        // ViT-B/32's 335 MB).
        let initializers = proto.graph.as_mut().map(|g| std::mem::take(&mut g.initializer)).unwrap_or_default();
        // Files of IR version < 4 also list every initializer among the graph inputs, often without a type: left
        // there, tract would want a type for each; taken out, each is an undefined input until it becomes a constant.
        if let Some(g) = proto.graph.as_mut() {
            let names: std::collections::HashSet<&str> = initializers.iter().map(|t| t.name.as_str()).collect();
            g.input.retain(|i| !names.contains(i.name.as_str()));
        }
        // External tensor data is looked up beside the model file.
        let model_dir = path.parent().and_then(|d| d.to_str());
        let parsed = onnx.parse(&proto, model_dir).map_err(tract_error())?;
        drop(proto);
        let mut model = parsed.model;
        let mut unresolved = parsed.unresolved_inputs;
        constants_from_initializers(&mut model, initializers, model_dir, &mut unresolved).map_err(tract_error())?;
        if !unresolved.is_empty() {
            return Err(unsupported(format!("inputs that nothing defines: {unresolved:?}")));
        }
        let inputs: Vec<TensorInfo> = model
            .input_outlets()
            .map_err(tract_error())?
            .iter()
            .map(|o| {
                let name = model.node(o.node).name.clone();
                let shape = model.outlet_fact(*o).map(shape_text).unwrap_or_default();
                TensorInfo { name, shape }
            })
            .collect();
        if inputs.len() != 1 {
            return Err(unsupported(format!(
                "model has {} inputs ({:?}); a CLIP image encoder has one",
                inputs.len(),
                inputs
            )));
        }
        let outlets = model.output_outlets().map_err(tract_error())?.to_vec();
        let outputs: Vec<TensorInfo> = outlets
            .iter()
            .map(|o| TensorInfo {
                name: model.outlet_label(*o).map(str::to_string).unwrap_or_else(|| model.node(o.node).name.clone()),
                shape: model.outlet_fact(*o).map(shape_text).unwrap_or_default(),
            })
            .collect();
        let chosen = match outputs.iter().position(|o| o.name == "image_embeds") {
            Some(i) => i,
            None if outputs.len() == 1 => 0,
            None => {
                return Err(unsupported(format!(
                    "model has {} outputs ({}) and none is named image_embeds; export the projected image embedding",
                    outputs.len(),
                    outputs.iter().map(|o| o.name.as_str()).collect::<Vec<_>>().join(", ")
                )))
            }
        };
        model.select_output_outlets(&[outlets[chosen]]).map_err(tract_error())?;
        let input_size = Self::declared_input_size(&model).map_err(unsupported)?;
        Ok(ParsedOnnx { model, inputs, outputs, chosen, input_size, quantization, rewrites })
    }

    /// The parsed graph with its input pinned to `batch`×3×S×S, typed and decluttered. The parse is taken if `last`
    /// (no other batch size needs it, and its weights would otherwise be held beside the typed graph's), else cloned
    /// (tract's constants are shared, not copied).
    fn decluttered(
        path: &Path,
        parsed: &mut Option<ParsedOnnx>,
        tract_matmul: bool,
        batch: usize,
        last: bool,
    ) -> Result<(TypedModel, ModelInfo)> {
        let parse = match parsed.take() {
            Some(p) => p,
            None => Self::parsed_onnx(path, tract_matmul)?,
        };
        let ParsedOnnx { model, inputs, outputs, chosen, input_size, quantization, mut rewrites } = match last {
            true => parse,
            false => {
                let copy = parse.clone();
                *parsed = Some(parse);
                copy
            }
        };
        let tract_error = || ClipError::onnx(path);
        let unsupported = |reason: String| ClipError::unsupported(path, reason);
        let side = input_size as usize;
        let model = model
            .with_input_fact(0, f32::fact([batch, 3, side, side]).into())
            .and_then(|m| m.into_typed())
            .map_err(|e| {
                unsupported(format!("cannot infer the model's shapes for a {batch}x3x{side}x{side} input: {e:#}"))
            })?
            .into_decluttered()
            .map_err(tract_error())?;
        rewrites.agent_int8_matmuls_u8 = crate::ops::dense_i8::count_unsigned(&model);
        let out_fact = model.output_fact(0).map_err(tract_error())?.clone();
        let dims: Vec<usize> = out_fact
            .shape
            .iter()
            .map(|d| d.to_usize())
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| unsupported(format!("output shape {:?} is not concrete: {e}", out_fact.shape)))?;
        let embedding_dim = match dims.as_slice() {
            [b, d] if *b == batch => *d,
            [d] if batch == 1 => *d,
            other => {
                return Err(unsupported(format!(
                    "output {} has shape {other:?}; expected [{batch}, D]",
                    outputs[chosen].name
                )))
            }
        };
        let info = ModelInfo {
            batches: vec![batch],
            path: path.display().to_string(),
            sha256: String::new(),
            inputs,
            outputs: outputs.clone(),
            embedding_output: outputs[chosen].name.clone(),
            input_size,
            embedding_dim: embedding_dim as u32,
            quantization,
            rewrites,
        };
        Ok((model, info))
    }

    /// The square input side from the graph's input shape (N×3×H×W); 224 when the graph leaves it symbolic.
    fn declared_input_size(model: &InferenceModel) -> std::result::Result<u32, String> {
        let fact = model.input_fact(0).map_err(|e| format!("{e:#}"))?;
        let dims: Vec<Option<i64>> = fact.shape.dims().map(|d| d.concretize().and_then(|d| d.to_i64().ok())).collect();
        if dims.len() != 4 {
            return Err(format!("input has rank {}; a CLIP image encoder takes N x 3 x H x W", dims.len()));
        }
        if let Some(c) = dims[1] {
            if c != 3 {
                return Err(format!("input has {c} channels; expected 3 (RGB)"));
            }
        }
        match (dims[2], dims[3]) {
            (Some(h), Some(w)) if h == w && (16..=2048).contains(&h) => Ok(h as u32),
            (Some(h), Some(w)) => Err(format!("input is {h}x{w}; only square inputs of 16..=2048 px are supported")),
            _ => Ok(DEFAULT_INPUT_SIZE),
        }
    }

    pub fn info(&self) -> &ModelInfo {
        &self.info
    }

    /// The model file's name and digest, and its sizes.
    pub fn identity(&self) -> &EncoderIdentity {
        &self.identity
    }

    /// The L2-normalised embedding of `image` after CLIP's preprocessing ([`to_clip_tensor`](crate::to_clip_tensor)).
    pub fn embed(&self, image: &RgbImage) -> Result<Vec<f32>> {
        Ok(l2_normalise(self.embed_raw(image)?))
    }

    /// The model's output for `image` after CLIP's preprocessing, unscaled; an error if any value is not finite.
    pub fn embed_raw(&self, image: &RgbImage) -> Result<Vec<f32>> {
        let data = crate::loader::preprocess::to_clip_tensor(image, self.identity.input_size);
        finite(self.run_preprocessed(data)?)
    }

    /// [`embed_raw`](Self::embed_raw) of each image, in passes of as many images as the plans take (the largest
    /// batch that fits what is left, down to one): the same outputs as one image at a time, within the last bits
    /// of a different summation order, in less time per image where the batch plan is faster (BENCHMARKS.md).
    /// A pass that fails fails each of its images.
    pub fn embed_raw_batch(&self, images: &[&RgbImage]) -> Vec<Result<Vec<f32>>> {
        let side = self.identity.input_size;
        let mut results = Vec::with_capacity(images.len());
        let mut rest = images;
        while !rest.is_empty() {
            let batch = self.plans.iter().map(|(b, _)| *b).filter(|b| *b <= rest.len()).max().unwrap_or(1);
            let (now, later) = rest.split_at(batch.min(rest.len()));
            rest = later;
            let mut data = Vec::with_capacity(now.len() * 3 * (side * side) as usize);
            for image in now {
                data.extend(crate::loader::preprocess::to_clip_tensor(image, side));
            }
            match self.run_preprocessed_batch(data) {
                Ok(outputs) => results.extend(outputs.into_iter().map(finite)),
                Err(e) => results.extend(now.iter().map(|_| Err(ClipError::Inference(e.to_string())))),
            }
        }
        results
    }

    /// The agent's matmuls over every plan, and the packed weight copies they hold between them: with plans for
    /// several batch sizes, the weights are packed once and shared, so the second figure stays that of one plan.
    pub fn packed_weights(&self) -> (usize, usize) {
        let addresses: Vec<usize> =
            self.plans.iter().flat_map(|(_, p)| crate::ops::packed_weight_addresses(p.model())).collect();
        let distinct: std::collections::HashSet<&usize> = addresses.iter().collect();
        (addresses.len(), distinct.len())
    }

    /// [`TRACT_PASS`], held, where this model's plans have tract's matmuls.
    fn tract_pass(&self) -> Option<std::sync::MutexGuard<'static, ()>> {
        self.tract_matmuls.then(|| TRACT_PASS.lock().unwrap_or_else(std::sync::PoisonError::into_inner))
    }

    /// Runs the largest batch plan on distinct synthetic images and each of them through the plan for one, and
    /// checks that every image's output is its own (within a summation order's last bits); the reason if not.
    fn images_stay_apart(&self) -> std::result::Result<(), String> {
        let batch = self.max_batch();
        if batch < 2 {
            return Ok(());
        }
        let side = self.identity.input_size as usize;
        let image = 3 * side * side;
        // Each image its own pattern and range, so one image's values would show in another's output.
        let pixels: Vec<Vec<f32>> = (0..batch)
            .map(|i| (0..image).map(|p| ((p * (7 + 2 * i) % 101) as f32 / 50.0 - 1.0) * (1.0 + i as f32)).collect())
            .collect();
        let together = self.run_preprocessed_batch(pixels.concat()).map_err(|e| e.to_string())?;
        for (i, (alone, mine)) in pixels.into_iter().zip(&together).enumerate() {
            let alone = self.run_preprocessed(alone).map_err(|e| e.to_string())?;
            let scale = alone.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
            // A NaN anywhere counts as the largest difference (f32::max would skip it).
            let worst = mine.iter().zip(&alone).map(|(a, b)| (a - b).abs()).fold(0f32, |m, d| match d.is_nan() {
                true => f32::INFINITY,
                false => m.max(d),
            });
            if alone.len() != mine.len() || worst > 1e-3 * scale {
                return Err(format!(
                    "image {i} of a batch of {batch} came out {worst:e} away from the same image alone (outputs up to {scale:e})"
                ));
            }
        }
        Ok(())
    }

    /// The largest batch a plan was built for.
    pub fn max_batch(&self) -> usize {
        self.plans.iter().map(|(b, _)| *b).max().unwrap_or(1)
    }

    /// Runs the model on an already preprocessed 1×3×S×S tensor and returns the raw (unnormalised) output.
    pub fn run_preprocessed(&self, data: Vec<f32>) -> Result<Vec<f32>> {
        let (plan, tensor) = self.plan_and_input(data)?;
        // The whole inference runs on a pool thread, not only its matmuls. Why: called from outside, the caller
        // thread would do the ops between matmuls while the pool's N threads, done with the last matmul, still
        // spin waiting for work, so N + 1 threads compete for N cores and the second core bought almost nothing
        // (BENCHMARKS.md). Inside the pool, a matmul's split runs on the calling worker and one other.
        let run = move || plan.run(tvec!(tensor.into()));
        let out = {
            let _pass = self.tract_pass();
            in_pool(run)
        }
        .map_err(|e| ClipError::Inference(format!("{e:#}")))?;
        let view = out[0].to_plain_array_view::<f32>().map_err(|e| ClipError::Inference(format!("{e:#}")))?;
        Ok(view.iter().copied().collect())
    }

    /// Runs the model on B preprocessed images, their 3×S×S tensors one after another in `data`, B one of the
    /// batch sizes a plan was built for ([`ModelInfo::batches`]); returns each image's raw output.
    pub fn run_preprocessed_batch(&self, data: Vec<f32>) -> Result<Vec<Vec<f32>>> {
        let dim = self.identity.embedding_dim as usize;
        let out = self.run_preprocessed(data)?;
        if dim == 0 || out.len() % dim != 0 {
            return Err(ClipError::Inference(format!("{} output values for embeddings of {dim}", out.len())));
        }
        Ok(out.chunks_exact(dim).map(<[f32]>::to_vec).collect())
    }

    /// The plan for as many images as `data` holds, and `data` as its B×3×S×S input tensor (without a copy).
    fn plan_and_input(&self, data: Vec<f32>) -> Result<(&Arc<TypedRunnableModel>, Tensor)> {
        let side = self.identity.input_size as usize;
        let len = data.len();
        let image = 3 * side * side;
        let batch = len / image.max(1);
        let plan = self.plans.iter().find(|(b, _)| *b == batch && batch * image == len).map(|(_, p)| p);
        let Some(plan) = plan else {
            let sizes: Vec<usize> = self.plans.iter().map(|(b, _)| *b).collect();
            return Err(ClipError::Input(format!(
                "{len} input values: not B x 3 x {side} x {side} for a batch size B the plans take ({sizes:?})"
            )));
        };
        let array = tract_ndarray::Array4::from_shape_vec((batch, 3, side, side), data)
            .map_err(|_| ClipError::Input(format!("{len} input values for a {batch}x3x{side}x{side} tensor")))?;
        Ok((plan, array.into_tensor()))
    }

    /// Runs once like [`run_preprocessed`](Self::run_preprocessed), timing every node; returns the time per operator
    /// kind, slowest first. Why: the forward pass is a few hundred nodes, and where the time goes decides what to
    /// optimise.
    pub fn profile_preprocessed(&self, data: Vec<f32>) -> Result<Vec<OpTime>> {
        let (plan, tensor) = self.plan_and_input(data)?;
        let run = move || -> TractResult<Vec<OpTime>> {
            let mut state = TypedSimpleState::new(plan)?;
            let mut by_op: std::collections::BTreeMap<String, (usize, f64)> = Default::default();
            state.run_plan_with_eval(tvec!(tensor.into()), |ctx, op_state, node, inputs| {
                let t = std::time::Instant::now();
                let out = tract_onnx::tract_core::plan::eval(ctx, op_state, node, inputs);
                let e = by_op.entry(node.op().name().into_owned()).or_default();
                e.0 += 1;
                e.1 += t.elapsed().as_secs_f64() * 1e3;
                out
            })?;
            let mut times: Vec<OpTime> = by_op.into_iter().map(|(op, (nodes, ms))| OpTime { op, nodes, ms }).collect();
            times.sort_by(|a, b| b.ms.total_cmp(&a.ms));
            Ok(times)
        };
        let _pass = self.tract_pass();
        in_pool(run).map_err(|e| ClipError::Inference(format!("{e:#}")))
    }
}

/// Time spent in one kind of operator during a profiled run (`failrag-agent model bench --profile`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct OpTime {
    /// tract's name of the operator (after optimisation: fused and lowered ops have their own names).
    pub op: String,
    pub nodes: usize,
    pub ms: f64,
}

/// Runs `work` on a worker of tract's pool (see [`ClipEncoder::run_preprocessed`] for why), with the pool's
/// other workers kept awake until it returns.
///
/// Why awake: between two matmuls the pass runs single-threaded ops (layer norms, attention) for a few hundred
/// microseconds, long enough for an idle rayon worker to go to sleep, and waking a sleeping vCPU for each of the 74
/// matmuls cost ViT-B/32 about 9 % (59.8 → 54.1 ms on 2 threads, BENCHMARKS.md). So each other worker runs a task
/// that yields to pool work (the matmuls' panels) and spins in between, until the pass is over. The second core is
/// busy for the length of a pass, as it would mostly be anyway; between passes it sleeps.
fn in_pool<T: Send>(work: impl FnOnce() -> T + Send) -> T {
    match tract_linalg::multithread::current_tract_executor() {
        tract_linalg::multithread::Executor::MultiThread(pool) => with_workers_awake(&pool, &SPINNING, work),
        _ => work(),
    }
}

/// Held for the length of every pass of a plan with tract's matmuls, process-wide (the pool is): one such pass at a
/// time. Why: two at once let a pool worker, waiting inside one pass's matmul, take up the other pass and run it
/// nested on the same thread, where tract's matmul finds its per-thread scratch space still borrowed and panics
/// (two cameras on `tract_matmul = true`, found by bench/capacity.py). The agent's own operators are safe nested,
/// and their passes side by side serve more cameras (5 against 4 at 2.5 Hz in frames mode on the AVX2 EPYC), so
/// plans without tract's matmuls run unlocked.
static TRACT_PASS: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Workers spinning for [`in_pool`] now.
static SPINNING: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// `pool.install(work)`, with the pool's other workers spinning (and running pool jobs) until `work` returns;
/// `spinning` counts the workers doing so.
fn with_workers_awake<T: Send>(
    pool: &rayon::ThreadPool,
    spinning: &'static std::sync::atomic::AtomicUsize,
    work: impl FnOnce() -> T + Send,
) -> T {
    use std::sync::atomic::{AtomicBool, Ordering};
    /// Ends the spinning however `work` ends (a panic included).
    struct Release(Arc<AtomicBool>);
    impl Drop for Release {
        fn drop(&mut self) {
            self.0.store(true, Ordering::Release);
        }
    }
    let done = Arc::new(AtomicBool::new(false));
    pool.install(|| {
        let _release = Release(done.clone());
        let owner = rayon::current_thread_index();
        for _ in 1..rayon::current_num_threads() {
            let done = done.clone();
            rayon::spawn(move || {
                // This task sits in the queue of the worker running `work` until another worker steals it. Rayon's
                // thieves take the oldest task first, so that worker should never run it while it waits inside
                // `work`; if it ever did, spinning there would wait on itself.
                if rayon::current_thread_index() == owner {
                    return;
                }
                spinning.fetch_add(1, Ordering::Relaxed);
                while !done.load(Ordering::Acquire) {
                    if let Some(rayon::Yield::Idle) = rayon::yield_now() {
                        std::hint::spin_loop();
                    }
                }
                spinning.fetch_sub(1, Ordering::Relaxed);
            });
        }
        work()
    })
}

/// `raw`, or an error if any value is not finite.
fn finite(raw: Vec<f32>) -> Result<Vec<f32>> {
    if raw.iter().any(|v| !v.is_finite()) {
        return Err(ClipError::Inference("the model produced a non-finite embedding".into()));
    }
    Ok(raw)
}

/// The batch sizes plans are built for: 1, then each power of two up to `max_batch`.
fn plan_batches(max_batch: usize) -> Vec<usize> {
    std::iter::successors(Some(1usize), |b| b.checked_mul(2)).take_while(|b| *b == 1 || *b <= max_batch).collect()
}

/// The model file's SHA-256, computed on a thread of its own from the start of the load.
struct FileDigest {
    thread: Option<std::thread::JoinHandle<std::io::Result<String>>>,
    value: Option<String>,
}

impl FileDigest {
    fn start(path: &Path) -> Self {
        let path = path.to_path_buf();
        Self { thread: Some(std::thread::spawn(move || sha256_file(&path))), value: None }
    }

    /// The digest (waiting for it the first time).
    fn get(&mut self, path: &Path) -> Result<String> {
        if let Some(thread) = self.thread.take() {
            let digest = thread
                .join()
                .map_err(|_| ClipError::Inference("the digest thread panicked".into()))?
                .map_err(ClipError::io(path))?;
            self.value = Some(digest);
        }
        self.value.clone().ok_or_else(|| ClipError::Inference("the digest was not computed".into()))
    }
}

/// Scales `v` to unit length (a zero vector stays zero).
pub fn l2_normalise(mut v: Vec<f32>) -> Vec<f32> {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm > 0.0 {
        v.iter_mut().for_each(|x| *x /= norm);
    }
    v
}

/// The NNEF cache of decluttered models.
mod cache {
    use super::ModelInfo;
    use std::path::{Path, PathBuf};
    use tract_onnx::prelude::*;
    use tract_onnx::WithOnnx;
    use tract_transformers::WithTractTransformers;

    /// Bumped when what is cached changes meaning (the agent's version is part of the key too).
    const CACHE_VERSION: u32 = 3;

    fn nnef() -> tract_nnef::framework::Nnef {
        tract_nnef::nnef().with_onnx().with_tract_transformers()
    }

    pub struct Entry {
        tar: PathBuf,
        info: PathBuf,
    }

    impl Entry {
        /// The entry for `model` as it is on disk now (size and modification time in the name).
        pub fn for_model(dir: &Path, model: &Path, batch: usize) -> std::io::Result<Self> {
            let meta = std::fs::metadata(model)?;
            let mtime = meta.modified()?.duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
            let stem = model.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            // The agent's version stands for tract's: the workspace pins tract to one exact version per release.
            let batch = if batch > 1 { format!(".batch{batch}") } else { String::new() };
            let key =
                format!("{stem}.{}-{mtime}{batch}.v{CACHE_VERSION}-agent{}", meta.len(), env!("CARGO_PKG_VERSION"));
            Ok(Self { tar: dir.join(format!("{key}.nnef.tar")), info: dir.join(format!("{key}.json")) })
        }

        pub fn load(&self) -> Option<(TypedModel, ModelInfo)> {
            let info: ModelInfo = serde_json::from_slice(&std::fs::read(&self.info).ok()?).ok()?;
            match nnef().model_for_path(&self.tar) {
                Ok(model) => Some((model, info)),
                Err(e) => {
                    tracing::warn!(cache = %self.tar.display(), "ignoring an unreadable NNEF cache entry: {e:?}");
                    self.remove();
                    None
                }
            }
        }

        /// Writes the entry atomically (temporary files, then renames; the info file last, as the entry's commit).
        pub fn store(&self, model: &TypedModel, info: &ModelInfo) {
            let result = (|| -> Result<(), Box<dyn std::error::Error>> {
                if let Some(dir) = self.tar.parent() {
                    std::fs::create_dir_all(dir)?;
                }
                let tmp = self.tar.with_extension("tar.tmp");
                let file = std::fs::File::create(&tmp)?;
                let w = nnef().write_to_tar(model, std::io::BufWriter::new(file)).map_err(|e| format!("{e:#}"))?;
                w.into_inner().map_err(|e| e.into_error())?.sync_all()?;
                std::fs::rename(&tmp, &self.tar)?;
                let tmp = self.info.with_extension("json.tmp");
                std::fs::write(&tmp, serde_json::to_vec(info)?)?;
                std::fs::rename(&tmp, &self.info)?;
                Ok(())
            })();
            match result {
                Ok(()) => tracing::info!(cache = %self.tar.display(), "NNEF cache of the decluttered model written"),
                Err(e) => {
                    tracing::warn!(cache = %self.tar.display(), "cannot write the NNEF cache (start-up stays slower): {e}")
                }
            }
        }

        pub fn remove(&self) {
            let _ = std::fs::remove_file(&self.info);
            let _ = std::fs::remove_file(&self.tar);
        }
    }
}

/// Turns the graph inputs that stand for `initializers` (tract parsed the graph without them, so each became a
/// source) into constants, one initializer at a time, freeing each one's bytes as its tensor is made. What tract's
/// parse would have built, without holding the protobuf's copy of every weight beside tract's.
fn constants_from_initializers(
    model: &mut tract_onnx::prelude::InferenceModel,
    initializers: Vec<tract_onnx::pb::TensorProto>,
    model_dir: Option<&str>,
    unresolved: &mut Vec<String>,
) -> tract_onnx::prelude::TractResult<()> {
    use tract_onnx::prelude::*;
    let sources: std::collections::HashMap<String, usize> =
        model.inputs.iter().map(|o| (model.node(o.node).name.clone(), o.node)).collect();
    let mut converted = std::collections::HashSet::new();
    for init in initializers {
        let Some(&id) = sources.get(&init.name) else { continue }; // an initializer nothing uses
        let tensor = tract_onnx::tensor::load_tensor(&tract_onnx::data_resolver::FopenDataResolver, &init, model_dir)?;
        converted.insert(init.name.clone());
        drop(init);
        let tensor = tensor.into_arc_tensor();
        let fact = TypedFact::try_from(tensor.clone())?;
        let node = model.node_mut(id);
        node.op = Box::new(tract_onnx::tract_core::ops::konst::Const::new(tensor)?);
        node.outputs[0].fact = fact.into();
        model.inputs.retain(|o| o.node != id);
    }
    unresolved.retain(|name| !converted.contains(name));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    static STRESS: AtomicUsize = AtomicUsize::new(0);
    static PANICKING: AtomicUsize = AtomicUsize::new(0);

    /// A forward pass's shape of pool use: shared-counter scopes (dense.rs) and rayon's own splits (tract's matmul),
    /// many times over, with 2 to 4 workers. A worker spinning where it should be working would hang it.
    #[test]
    fn workers_kept_awake_never_block_the_work() {
        for threads in [2usize, 3, 4] {
            let pool = Arc::new(rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool"));
            let (tx, rx) = std::sync::mpsc::channel();
            let p = pool.clone();
            std::thread::spawn(move || {
                let totals: Vec<usize> = (0..300usize)
                    .map(|round| {
                        with_workers_awake(&p, &STRESS, || {
                            let (next, sum) = (AtomicUsize::new(0), AtomicUsize::new(0));
                            let take = || {
                                while next.fetch_add(1, Ordering::Relaxed) < 64 {
                                    sum.fetch_add(round, Ordering::Relaxed);
                                }
                            };
                            rayon::in_place_scope(|s| {
                                for _ in 1..threads {
                                    s.spawn(|_| take());
                                }
                                take();
                            });
                            sum.load(Ordering::Relaxed)
                                + (0..100usize).into_par_iter().map(|i| i * round).sum::<usize>()
                        })
                    })
                    .collect();
                let _ = tx.send(totals);
            });
            let totals = rx.recv_timeout(std::time::Duration::from_secs(60)).expect("the passes finish");
            for (round, total) in totals.iter().enumerate() {
                assert_eq!(*total, 64 * round + 4950 * round, "{threads} threads, round {round}");
            }
        }
    }

    #[test]
    fn a_panicking_pass_releases_the_workers() {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().expect("pool");
        let caught = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            with_workers_awake(&pool, &PANICKING, || {
                // Until the other two workers spin.
                let t = std::time::Instant::now();
                while PANICKING.load(Ordering::Relaxed) < 2 && t.elapsed().as_secs() < 20 {
                    std::hint::spin_loop();
                }
                assert_eq!(PANICKING.load(Ordering::Relaxed), 2, "both other workers spin during the pass");
                panic!("boom")
            })
        }));
        assert!(caught.is_err());
        let t = std::time::Instant::now();
        while PANICKING.load(Ordering::Relaxed) > 0 && t.elapsed().as_secs() < 20 {
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        assert_eq!(PANICKING.load(Ordering::Relaxed), 0, "no worker spins after the pass");
    }
}
