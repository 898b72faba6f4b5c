//! The embedding stage's view of the CLIP engine (`failrag-clip`): one trait, so pipelines and the index builder
//! take any encoder, and the agent's conversions between the engine's identity and the index's.

use anyhow::{Context, Result};
use failrag_clip::{ClipEncoder, EncoderIdentity, LoadOptions};
use failrag_index::{Embeddings, ModelIdentity};
use image::RgbImage;
use std::path::Path;
use std::time::Instant;

/// Turns one image into one embedding. Implementations are shared between camera pipelines.
pub trait Embedder: Send + Sync {
    /// The encoder's output, unscaled.
    fn embed_raw(&self, image: &RgbImage) -> Result<Vec<f32>>;
    /// The model as the index records it.
    fn identity(&self) -> ModelIdentity;
    /// The embedding prepared as an index with `embeddings` stores it (unit length, or raw).
    fn embed(&self, image: &RgbImage, embeddings: Embeddings) -> Result<Vec<f32>> {
        Ok(embeddings.prepare(self.embed_raw(image)?))
    }
    /// [`embed_raw`](Self::embed_raw) of each image, in passes of up to [`max_batch`](Self::max_batch) images
    /// where the encoder takes several at once.
    fn embed_raw_batch(&self, images: &[&RgbImage]) -> Vec<Result<Vec<f32>>> {
        images.iter().map(|image| self.embed_raw(image)).collect()
    }
    /// The most images one pass of [`embed_raw_batch`](Self::embed_raw_batch) takes.
    fn max_batch(&self) -> usize {
        1
    }
}

impl Embedder for ClipEncoder {
    fn embed_raw(&self, image: &RgbImage) -> Result<Vec<f32>> {
        Ok(ClipEncoder::embed_raw(self, image)?)
    }

    fn identity(&self) -> ModelIdentity {
        index_identity(ClipEncoder::identity(self))
    }

    fn embed_raw_batch(&self, images: &[&RgbImage]) -> Vec<Result<Vec<f32>>> {
        ClipEncoder::embed_raw_batch(self, images).into_iter().map(|r| r.map_err(anyhow::Error::from)).collect()
    }

    fn max_batch(&self) -> usize {
        ClipEncoder::max_batch(self)
    }
}

/// The engine's identity of a model as the index stores it.
pub fn index_identity(id: &EncoderIdentity) -> ModelIdentity {
    ModelIdentity {
        name: id.name.clone(),
        sha256: id.sha256.clone(),
        input_size: id.input_size,
        embedding_dim: id.embedding_dim,
    }
}

/// The index's record of a model as a verdict reports it (the IPC contract has its own type, versioned with the
/// verdict body).
pub fn verdict_identity(id: &ModelIdentity) -> failrag_ipc::ModelIdentity {
    failrag_ipc::ModelIdentity {
        name: id.name.clone(),
        sha256: id.sha256.clone(),
        input_size: id.input_size,
        embedding_dim: id.embedding_dim,
    }
}

/// Loads an encoder for `threads` matmul threads, logs what was loaded, and hands the parser's freed heap back.
pub fn load_encoder(path: &Path, threads: usize, options: &LoadOptions) -> Result<ClipEncoder> {
    failrag_clip::configure_threads(threads);
    let t = Instant::now();
    let model = ClipEncoder::load_with(path, options).with_context(|| format!("model {}", path.display()))?;
    release_freed_memory();
    tracing::info!(model = %path.display(), input_size = model.info().input_size,
        embedding_dim = model.info().embedding_dim, load_ms = t.elapsed().as_millis() as u64, "model loaded");
    Ok(model)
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
