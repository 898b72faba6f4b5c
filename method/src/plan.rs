//! One camera's plan: everything about how it is served, resolved once from the config and the index by the
//! preflight, and then used as it is by `run`, `config check`, the pipeline and the index reloader — so that no two of
//! them can read a camera's configuration differently.

use crate::config::{AgentConfig, CameraConfig};
use crate::preflight::{answer_template, check_retrieval, composition_for, stride_for};
use crate::retrieve::RetrievalMode;
use anyhow::{Context, Result};
use failrag_index::{CompositionSettings, Index};
use failrag_vlm::AnswerTemplate;
use std::path::Path;

/// How one camera is served.
#[derive(Debug, Clone)]
pub struct CameraPlan {
    /// The camera's own `[[camera]]` section.
    pub camera: CameraConfig,
    /// How its windows are composed: N frames at its rate, the grid and the canvas (the index's).
    pub composition: CompositionSettings,
    /// A window every `stride` sampled frames (N: tumbling windows).
    pub stride: usize,
    /// Its operation's retrieval mode and the frames' weight in `both`.
    pub retrieval: RetrievalMode,
    pub frames_weight: f32,
    /// Its operation's answer template: the config's, else the index's.
    pub template: AnswerTemplate,
    /// Its operation's VLM prompt (empty when none is configured).
    pub prompt: String,
    /// Whether its windows go to the VLM: the config has a `[vlm]` section and the camera has `vlm = true`.
    pub vlm: bool,
    /// Its open-set threshold (`[[operation.<name>.open_set]]` for its rate, metric and mode), if calibrated.
    pub open_set: Option<f32>,
    /// Whether the index composes its operation's windows of frame differences (the index's `difference` section).
    pub difference: bool,
    /// The region every frame is cropped to before it is tiled or embedded: the camera's `roi`, else the index's
    /// region of its operation (the `region` section); `None`: whole frames.
    pub region: Option<failrag_index::Region>,
}

impl CameraPlan {
    /// Resolves `camera` of `cfg` against `index`; an error names what does not hold.
    pub fn resolve(cfg: &AgentConfig, index: &Index, camera: &CameraConfig) -> Result<Self> {
        let key = || format!("[[camera]] {}", camera.name);
        let composition = composition_for(index, camera).with_context(key)?;
        let stride = stride_for(camera, &composition).with_context(key)?;
        let (retrieval, frames_weight) = cfg.retrieval_of(&camera.operation);
        check_retrieval(index, camera, retrieval)
            .with_context(|| format!("[operation.{}] retrieval", camera.operation))?;
        let operation = cfg.operations.get(&camera.operation);
        let template = answer_template(index, &camera.operation, operation)
            .with_context(|| format!("[operation.{}]", camera.operation))?;
        let open_set = cfg.open_set_of(camera)?;
        let region = region_for(index, camera).with_context(key)?;
        Ok(Self {
            camera: camera.clone(),
            composition,
            stride,
            retrieval,
            frames_weight,
            template,
            prompt: operation.map(|o| o.prompt.clone()).unwrap_or_default(),
            vlm: cfg.vlm.is_some() && camera.vlm,
            open_set,
            difference: index.composes_difference(&camera.operation),
            region,
        })
    }

    /// The camera's name.
    pub fn name(&self) -> &str {
        &self.camera.name
    }

    /// Checks that `index` (a replacement) still serves this plan as it is: the camera's operation and rate, its
    /// retrieval mode, and the same composition (a different one needs a restart).
    pub fn still_served_by(&self, index: &Index) -> Result<()> {
        check_retrieval(index, &self.camera, self.retrieval)?;
        let now = composition_for(index, &self.camera)?;
        if index.composes_difference(&self.camera.operation) != self.difference {
            anyhow::bail!(
                "camera {}: the new index composes {:?} windows {} frame differences; that needs a restart",
                self.camera.name,
                self.camera.operation,
                if self.difference { "without" } else { "of" }
            );
        }
        if region_for(index, &self.camera)? != self.region {
            anyhow::bail!(
                "camera {}: the new index crops {:?} frames to another region of interest; that needs a restart",
                self.camera.name,
                self.camera.operation
            );
        }
        if now != self.composition {
            anyhow::bail!(
                "camera {}: the new index composes {:?} windows differently; that needs a restart",
                self.camera.name,
                self.camera.operation
            );
        }
        Ok(())
    }
}

/// The region `camera`'s frames are cropped to: its own `roi`, else its operation's in `index`. A camera `roi`
/// over references of whole frames is refused: its windows would never look like them.
fn region_for(index: &Index, camera: &CameraConfig) -> Result<Option<failrag_index::Region>> {
    match (camera.roi, index.region_of(&camera.operation)) {
        (Some(_), None) => anyhow::bail!(
            "roi is set, but the index's references of {:?} are whole frames: build the index with \
             `failrag-agent index build --roi {}=X,Y,W,H` (or remove roi)",
            camera.operation,
            camera.operation
        ),
        (own, of_index) => Ok(own.or(of_index)),
    }
}

/// Every camera's plan, in config order; `config` is the file the keys come from, for the messages.
pub fn plan_cameras(config: &Path, cfg: &AgentConfig, index: &Index) -> Result<Vec<CameraPlan>> {
    cfg.cameras
        .iter()
        .map(|camera| CameraPlan::resolve(cfg, index, camera).with_context(|| config.display().to_string()))
        .collect()
}
