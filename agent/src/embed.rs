//! The embedder: a CLIP image encoder in ONNX, run on the CPU by tract.
//!
//! The loader accepts the layouts real exporters produce: open_clip TorchScript exports (QuickGELU or exact GELU),
//! torch ≥ 2.9 dynamo exports (whose `value_info` carries a symbolic batch that would not unify with a pinned
//! batch of 1, so value_info is ignored: tract infers every intermediate shape itself), and Hugging Face
//! `CLIPVisionModelWithProjection` exports with several outputs (`image_embeds` is picked). Input resolution and
//! embedding size are read from the graph.

use anyhow::{bail, Context, Result};
use failrag_index::ModelIdentity;
use image::RgbImage;
use sha2::{Digest, Sha256};
use std::path::Path;
use std::sync::Arc;
use tract_onnx::prelude::*;
use tract_onnx::tract_hir::internal::{DimLike, Factoid};

/// Turns one image into one L2-normalised embedding. Implementations are shared between camera pipelines.
pub trait Embedder: Send + Sync {
    fn embed(&self, image: &RgbImage) -> Result<Vec<f32>>;
    fn identity(&self) -> &ModelIdentity;
}

/// What the loader found in a model file (`failrag-agent model info`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct ModelInfo {
    pub path: String,
    pub sha256: String,
    pub inputs: Vec<TensorInfo>,
    pub outputs: Vec<TensorInfo>,
    /// The output the agent uses.
    pub embedding_output: String,
    pub input_size: u32,
    pub embedding_dim: u32,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct TensorInfo {
    pub name: String,
    /// As declared in the graph; symbolic dimensions by name.
    pub shape: String,
}

/// SHA-256 of a file, lowercase hex.
pub fn sha256_file(path: &Path) -> Result<String> {
    let mut file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut hasher = Sha256::new();
    std::io::copy(&mut file, &mut hasher).with_context(|| format!("reading {}", path.display()))?;
    Ok(hasher.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Sets tract's executor for `threads` matmul threads (process-wide).
pub fn configure_threads(threads: usize) {
    use tract_linalg::multithread::{set_default_executor, set_threading_panel_threshold, Executor};
    if threads > 1 {
        set_default_executor(Executor::multithread(threads));
        // The default threshold (64 panels) keeps ViT-B/32's matmuls single-threaded; 0 lets every matmul split.
        set_threading_panel_threshold(0);
    } else {
        set_default_executor(Executor::SingleThread);
    }
}

fn shape_text(fact: &InferenceFact) -> String {
    format!("{:?}", fact.shape)
}

/// The tract CLIP image encoder.
pub struct TractClipEmbedder {
    plan: Arc<TypedRunnableModel>,
    identity: ModelIdentity,
    info: ModelInfo,
}

impl TractClipEmbedder {
    /// Loads, pins the input to 1×3×S×S, optimises.
    pub fn load(path: &Path) -> Result<Self> {
        let sha256 = sha256_file(path)?;
        let mut model = tract_onnx::onnx()
            .with_ignore_value_info(true)
            .model_for_path(path)
            .map_err(|e| anyhow::anyhow!("{e:?}"))
            .with_context(|| format!("cannot load ONNX model {}", path.display()))?;

        let inputs: Vec<TensorInfo> = model
            .input_outlets()?
            .iter()
            .map(|o| {
                let name = model.node(o.node).name.clone();
                let shape = model.outlet_fact(*o).map(shape_text).unwrap_or_default();
                TensorInfo { name, shape }
            })
            .collect();
        if inputs.len() != 1 {
            bail!("model has {} inputs ({:?}); a CLIP image encoder has one", inputs.len(), inputs);
        }
        let outlets = model.output_outlets()?.to_vec();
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
            None => bail!(
                "model has {} outputs ({}) and none is named image_embeds; export the projected image embedding",
                outputs.len(),
                outputs.iter().map(|o| o.name.as_str()).collect::<Vec<_>>().join(", ")
            ),
        };
        model.select_output_outlets(&[outlets[chosen]])?;

        let input_size = Self::declared_input_size(&model)?;
        let side = input_size as usize;
        let model = model
            .with_input_fact(0, f32::fact([1, 3, side, side]).into())?
            .into_typed()
            .map_err(|e| anyhow::anyhow!("{e:?}"))
            .context("cannot infer the model's shapes for a 1x3xSxS input")?
            .into_decluttered()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let out_fact = model.output_fact(0)?.clone();
        let dims: Vec<usize> = out_fact
            .shape
            .iter()
            .map(|d| d.to_usize())
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| anyhow::anyhow!("output shape {:?} is not concrete: {e}", out_fact.shape))?;
        let embedding_dim = match dims.as_slice() {
            [1, d] | [d] => *d,
            other => bail!("output {} has shape {other:?}; expected [1, D]", outputs[chosen].name),
        };
        let plan = model
            .into_optimized()
            .map_err(|e| anyhow::anyhow!("{e:?}"))
            .context("tract cannot optimise the model")?
            .into_runnable()?;

        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let identity = ModelIdentity { name, sha256: sha256.clone(), input_size, embedding_dim: embedding_dim as u32 };
        let info = ModelInfo {
            path: path.display().to_string(),
            sha256,
            inputs,
            outputs: outputs.clone(),
            embedding_output: outputs[chosen].name.clone(),
            input_size,
            embedding_dim: embedding_dim as u32,
        };
        Ok(Self { plan, identity, info })
    }

    /// The square input side from the graph's input shape (N×3×H×W); 224 when the graph leaves it symbolic.
    fn declared_input_size(model: &InferenceModel) -> Result<u32> {
        let fact = model.input_fact(0)?;
        let dims: Vec<Option<i64>> = fact.shape.dims().map(|d| d.concretize().and_then(|d| d.to_i64().ok())).collect();
        if dims.len() != 4 {
            bail!("input has rank {}; a CLIP image encoder takes N x 3 x H x W", dims.len());
        }
        if let Some(c) = dims[1] {
            if c != 3 {
                bail!("input has {c} channels; expected 3 (RGB)");
            }
        }
        match (dims[2], dims[3]) {
            (Some(h), Some(w)) if h == w && (16..=2048).contains(&h) => Ok(h as u32),
            (Some(h), Some(w)) => bail!("input is {h}x{w}; only square inputs of 16..=2048 px are supported"),
            _ => Ok(224),
        }
    }

    pub fn info(&self) -> &ModelInfo {
        &self.info
    }

    /// Runs the model on an already preprocessed 1×3×S×S tensor and returns the raw (unnormalised) output.
    pub fn run_preprocessed(&self, data: Vec<f32>) -> Result<Vec<f32>> {
        let side = self.identity.input_size as usize;
        let tensor = Tensor::from_shape(&[1, 3, side, side], &data)?;
        let out = self.plan.run(tvec!(tensor.into())).map_err(|e| anyhow::anyhow!("inference failed: {e:?}"))?;
        let view = out[0].to_plain_array_view::<f32>()?;
        Ok(view.iter().copied().collect())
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

impl Embedder for TractClipEmbedder {
    fn embed(&self, image: &RgbImage) -> Result<Vec<f32>> {
        let data = crate::preprocess::to_clip_tensor(image, self.identity.input_size);
        let raw = self.run_preprocessed(data)?;
        if raw.iter().any(|v| !v.is_finite()) {
            bail!("model produced a non-finite embedding");
        }
        Ok(l2_normalise(raw))
    }

    fn identity(&self) -> &ModelIdentity {
        &self.identity
    }
}
