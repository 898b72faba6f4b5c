//! What must hold before a camera is served, checked the same way by `run`, `config check` and the index reloader:
//! the model and the index belong together, the index has every camera's operation and rate, and each operation's
//! answer template is the index's (or a config template naming the same failure objects).

use crate::config::{AgentConfig, CameraConfig, OperationConfig};
use crate::retrieve::RetrievalMode;
use anyhow::{bail, Context, Result};
use failrag_index::{same_rate, CompositionSettings, Index};
use failrag_vlm::AnswerTemplate;
use std::path::Path;

/// Checks that the index can serve `camera` and returns the composition of its operation at its rate.
pub fn composition_for(index: &Index, camera: &CameraConfig) -> Result<CompositionSettings> {
    if index.meta().operation(&camera.operation).is_none() {
        let known: Vec<&str> = index.meta().operations.iter().map(|o| o.name.as_str()).collect();
        bail!(
            "camera {}: operation {:?} is not in the index (it has: {})",
            camera.name,
            camera.operation,
            known.join(", ")
        );
    }
    let rates: Vec<f32> =
        index.records().iter().filter(|e| e.operation == camera.operation).map(|e| e.rate_hz).collect();
    if !rates.iter().any(|r| same_rate(*r, camera.rate_hz)) {
        let mut distinct: Vec<f32> = Vec::new();
        rates.iter().for_each(|r| {
            if !distinct.iter().any(|d| same_rate(*d, *r)) {
                distinct.push(*r)
            }
        });
        bail!(
            "camera {}: the index has no {:?} entries at {} Hz (it has {:?})",
            camera.name,
            camera.operation,
            camera.rate_hz,
            distinct
        );
    }
    index
        .composition(&camera.operation, camera.rate_hz)
        .cloned()
        .with_context(|| format!("camera {}: no composition for {:?}", camera.name, camera.operation))
}

/// Checks that the index can serve `camera` in `mode`: frame by frame needs every entry of the camera's operation and
/// rate to carry frame vectors.
pub fn check_retrieval(index: &Index, camera: &CameraConfig, mode: RetrievalMode) -> Result<()> {
    if !mode.needs_frames() {
        return Ok(());
    }
    let entries: Vec<usize> = (0..index.len())
        .filter(|&i| {
            let r = &index.records()[i];
            r.operation == camera.operation && same_rate(r.rate_hz, camera.rate_hz)
        })
        .collect();
    let without = entries.iter().filter(|&&i| index.frame_count(i) == 0).count();
    if without > 0 {
        bail!(
            "camera {}: operation {:?} is configured retrieval = {:?}, but {without} of its {} entries at {} Hz have no \
             frame vectors; rebuild the index with `failrag-agent index build --frame-vectors`",
            camera.name,
            camera.operation,
            mode.name(),
            entries.len(),
            camera.rate_hz
        );
    }
    Ok(())
}

/// The answer template of `operation`: the config's, else the index's. A config template must name the same failure
/// objects as the index's, whose ground truths are the references' answers.
pub fn answer_template(index: &Index, operation: &str, configured: Option<&OperationConfig>) -> Result<AnswerTemplate> {
    let op =
        index.meta().operation(operation).with_context(|| format!("operation {operation:?} is not in the index"))?;
    let from_index =
        AnswerTemplate::parse(&op.template_json).map_err(|e| anyhow::anyhow!("index template of {operation}: {e}"))?;
    let Some(json) = configured.and_then(|c| c.template_json()) else { return Ok(from_index) };
    let from_config =
        AnswerTemplate::parse(&json).map_err(|e| anyhow::anyhow!("operation.{operation}.template: {e}"))?;
    if from_config.names() != from_index.names() {
        bail!(
            "operation.{operation}.template names the failure objects {:?}, the index's template {:?}: they must be the same",
            from_config.names(),
            from_index.names()
        );
    }
    Ok(from_config)
}

/// The index's windows were composed as this agent composes live ones (the same resampling), or it is refused:
/// live windows would then differ from every entry by a rounding, which retrieval would take for a difference.
pub fn check_compositor(index: &Index) -> Result<()> {
    let theirs = index.compositor_version().unwrap_or(1);
    if theirs != crate::compose::COMPOSITOR_VERSION {
        bail!(
            "{} was composed by compositor version {theirs}, this agent composes with version {}: rebuild it with this              agent's `failrag-agent index build` (the dataset folder is all it needs)",
            index.path().display(),
            crate::compose::COMPOSITOR_VERSION
        );
    }
    Ok(())
}

/// What `run` checks of the whole config before it plans the cameras (`crate::plan::plan_cameras`, which runs the
/// per-camera checks above), given the model's digest and the opened index; `config` is the file the keys come from,
/// for the messages.
pub fn check(config: &Path, cfg: &AgentConfig, model_sha256: &str, index: &Index) -> Result<()> {
    let at = config.display();
    index.check_model(model_sha256).with_context(|| {
        format!(
            "{at}: keys `model` and `index` do not belong together: {} cannot serve {}; rebuild the index with this model \
             or point the config at the index's model",
            cfg.index.display(),
            cfg.model.display()
        )
    })?;
    check_compositor(index).with_context(|| format!("{at}: key `index`"))?;
    if let Some(t) = cfg.vlm.as_ref().and_then(|v| v.token_file.as_ref()) {
        failrag_vlm::secret::Secret::from_file(t)
            .map_err(anyhow::Error::from)
            .with_context(|| format!("{at}: key `vlm.token_file`"))?;
    }
    Ok(())
}

/// The camera's window stride: `stride` from its config, or the index's frames per window (tumbling windows).
pub fn stride_for(camera: &CameraConfig, composition: &CompositionSettings) -> Result<usize> {
    let n = composition.frames_per_window as usize;
    match camera.stride {
        None => Ok(n),
        Some(s) if (1..=n).contains(&s) => Ok(s),
        Some(s) => bail!("stride {s} must be 1..={n} (the index composes {n} frames per window at this rate)"),
    }
}

/// Reads the config's index into the agent's own memory (see [`Index::read`]: the file may be replaced in place while
/// it is served), naming the key on failure.
pub fn open_index(config: &Path, cfg: &AgentConfig) -> Result<Index> {
    Index::read(&cfg.index).with_context(|| format!("{}: key `index` ({})", config.display(), cfg.index.display()))
}

/// What one camera asks of the (shared) encoder.
#[derive(Debug, Clone)]
pub struct EncoderLoad {
    pub camera: String,
    pub rate_hz: f32,
    pub frames_per_window: u32,
    /// A window every `stride` sampled frames (N: tumbling windows).
    pub stride: usize,
    pub mode: RetrievalMode,
}

/// What one embedding costs the encoder, as the start-up check measures it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EncoderTime {
    /// One image alone (a window's composite).
    pub image_ms: f64,
    /// One frame of frame-by-frame retrieval: where frames are embedded in batches (`embed_batch`), a full batch's
    /// time per image, since an encoder near saturation has frames queued and runs full batches; else `image_ms`.
    pub frame_ms: f64,
}

impl From<f64> for EncoderTime {
    /// Every image one at a time.
    fn from(ms: f64) -> Self {
        Self { image_ms: ms, frame_ms: ms }
    }
}

impl std::fmt::Display for EncoderTime {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "one embedding takes {:.0} ms here", self.image_ms)?;
        if self.frame_ms < self.image_ms {
            write!(f, " ({:.0} ms a frame in batches)", self.frame_ms)?;
        }
        Ok(())
    }
}

impl EncoderLoad {
    /// The share of the encoder's time this camera needs: a composite per window — and a window closes every
    /// `stride` sampled frames, so stride 1 embeds a composite per frame — and in `frames`/`both` mode an embedding
    /// per sampled frame as well (`frames`: the frames only).
    pub fn share(&self, time: EncoderTime) -> f64 {
        let rate = self.rate_hz as f64;
        let windows_per_second = rate / self.stride.clamp(1, self.frames_per_window.max(1) as usize) as f64;
        let (composites, frames) = match self.mode {
            RetrievalMode::Composite => (windows_per_second, 0.0),
            RetrievalMode::Frames => (0.0, rate),
            RetrievalMode::Both => (windows_per_second, rate),
        };
        (composites * time.image_ms + frames * time.frame_ms) / 1000.0
    }
}

/// The most of the encoder's time the cameras may need together: the rest absorbs jitter and the VLM stage's image
/// encoding, so windows are not dropped in steady state.
pub const ENCODER_BUDGET: f64 = 0.8;

/// Refuses a config whose cameras would need more of the (shared) encoder than [`ENCODER_BUDGET`], given the
/// measured embedding time. Every config is judged: composite cameras with a short stride, or many cameras, can
/// need as much as frame-by-frame ones.
pub fn check_encoder_budget(cameras: &[EncoderLoad], time: EncoderTime) -> Result<()> {
    let shares: Vec<(&str, f64)> = cameras.iter().map(|c| (c.camera.as_str(), c.share(time))).collect();
    let total: f64 = shares.iter().map(|s| s.1).sum();
    if total > ENCODER_BUDGET {
        let each: Vec<String> = shares.iter().map(|(n, s)| format!("{n} {:.0} %", 100.0 * s)).collect();
        bail!(
            "the cameras need {:.0} % of the encoder's time ({}), more than {:.0} %: {time}, a composite is embedded \
             every `stride` sampled frames and retrieval frame by frame embeds every sampled frame. Lower rate_hz, raise stride, use retrieval = \"composite\" for some operations, give the \
             agent more threads or a faster (quantized) model",
            100.0 * total,
            each.join(", "),
            100.0 * ENCODER_BUDGET
        );
    }
    Ok(())
}

/// [`check_encoder_budget`] under the config's `encoder_budget`: `Ok(None)` within budget, `Ok(Some(why))` over it
/// when the policy is to warn (the caller logs `why` and serves), the refusal otherwise.
pub fn judge_encoder_budget(
    cameras: &[EncoderLoad],
    time: EncoderTime,
    policy: crate::config::EncoderBudgetPolicy,
) -> Result<Option<String>> {
    match (check_encoder_budget(cameras, time), policy) {
        (Ok(()), _) => Ok(None),
        (Err(over), crate::config::EncoderBudgetPolicy::Warn) => Ok(Some(format!("{over:#}"))),
        (Err(over), crate::config::EncoderBudgetPolicy::Refuse) => Err(over),
    }
}

#[cfg(test)]
mod budget_tests {
    use super::*;
    use crate::config::EncoderBudgetPolicy;

    #[test]
    fn warn_serves_an_overload_with_the_reason_and_refuse_refuses_it() {
        let three: Vec<EncoderLoad> = ["a", "b", "c"].iter().map(|n| cam(n, 25, RetrievalMode::Frames)).collect();
        assert_eq!(
            judge_encoder_budget(&three, 100.0.into(), EncoderBudgetPolicy::Refuse).expect("75 %: within"),
            None
        );
        assert_eq!(judge_encoder_budget(&three, 100.0.into(), EncoderBudgetPolicy::Warn).expect("75 %: within"), None);
        let why = judge_encoder_budget(&three, 120.0.into(), EncoderBudgetPolicy::Warn).expect("warn serves");
        assert!(why.as_deref().is_some_and(|w| w.contains("90 %")), "{why:?}");
        assert!(judge_encoder_budget(&three, 120.0.into(), EncoderBudgetPolicy::Refuse).is_err());
    }

    fn cam(name: &str, stride: usize, mode: RetrievalMode) -> EncoderLoad {
        EncoderLoad { camera: name.into(), rate_hz: 2.5, frames_per_window: 25, stride, mode }
    }

    #[test]
    fn frame_by_frame_costs_an_embedding_per_frame_and_an_overload_is_refused_with_the_numbers() {
        // 2.5 Hz, N = 25, tumbling, 100 ms per embedding: composite 1 % of the encoder, frames 25 %, both 26 %.
        assert!((cam("a", 25, RetrievalMode::Composite).share(100.0.into()) - 0.01).abs() < 1e-12);
        assert!((cam("a", 25, RetrievalMode::Frames).share(100.0.into()) - 0.25).abs() < 1e-12);
        assert!((cam("a", 25, RetrievalMode::Both).share(100.0.into()) - 0.26).abs() < 1e-12);
        // Three frame-by-frame cameras at 100 ms: 75 %, accepted; at 120 ms: 90 %, refused, with each share named.
        let three = [
            cam("a", 25, RetrievalMode::Frames),
            cam("b", 25, RetrievalMode::Frames),
            cam("c", 25, RetrievalMode::Frames),
        ];
        assert!(check_encoder_budget(&three, 100.0.into()).is_ok());
        let err = format!("{:#}", check_encoder_budget(&three, 120.0.into()).expect_err("over budget"));
        assert!(err.contains("90 %") && err.contains("a 30 %") && err.contains("120 ms"), "{err}");
    }

    /// A composite camera with stride 1 embeds a composite per sampled frame: it costs what frames mode costs, and a
    /// config of only such cameras is judged and refused like one of frame-by-frame cameras.
    #[test]
    fn the_stride_counts_and_composite_only_configs_are_judged() {
        assert!((cam("a", 1, RetrievalMode::Composite).share(100.0.into()) - 0.25).abs() < 1e-12);
        assert!((cam("a", 5, RetrievalMode::Composite).share(100.0.into()) - 0.05).abs() < 1e-12);
        assert!((cam("a", 1, RetrievalMode::Both).share(100.0.into()) - 0.50).abs() < 1e-12);
        let four: Vec<EncoderLoad> = ["a", "b", "c", "d"].iter().map(|n| cam(n, 1, RetrievalMode::Composite)).collect();
        let err = format!("{:#}", check_encoder_budget(&four, 100.0.into()).expect_err("four stride-1 cameras: 100 %"));
        assert!(err.contains("100 %") && err.contains("stride"), "{err}");
        assert!(check_encoder_budget(&four[..3], 100.0.into()).is_ok(), "three: 75 %");
        // Tumbling composite windows at the paper's rates stay a small share, even on a slow encoder.
        assert!(check_encoder_budget(&[cam("a", 25, RetrievalMode::Composite)], 2000.0.into()).is_ok());
    }

    /// Frames embedded in batches cost the batch's time per image; composites still one image's.
    #[test]
    fn frames_in_batches_cost_the_batch_time_per_frame_and_composites_one_image() {
        let time = EncoderTime { image_ms: 100.0, frame_ms: 60.0 };
        // 2.5 Hz, N = 25: composite 0.1 window/s × 100 ms, frames 2.5/s × 60 ms, both the sum.
        assert!((cam("a", 25, RetrievalMode::Composite).share(time) - 0.01).abs() < 1e-12);
        assert!((cam("a", 25, RetrievalMode::Frames).share(time) - 0.15).abs() < 1e-12);
        assert!((cam("a", 25, RetrievalMode::Both).share(time) - 0.16).abs() < 1e-12);
        // Five frame-by-frame cameras: 125 % one by one, 75 % in batches.
        let five: Vec<EncoderLoad> =
            ["a", "b", "c", "d", "e"].iter().map(|n| cam(n, 25, RetrievalMode::Frames)).collect();
        assert!(check_encoder_budget(&five, 100.0.into()).is_err());
        assert!(check_encoder_budget(&five, time).is_ok());
        let err = format!(
            "{:#}",
            check_encoder_budget(&five, EncoderTime { image_ms: 200.0, frame_ms: 120.0 }).expect_err("150 %")
        );
        assert!(err.contains("200 ms") && err.contains("120 ms a frame in batches"), "{err}");
    }
}

#[cfg(test)]
mod compositor_tests {
    use super::*;
    use failrag_index::{ElementType, EntryRecord, IndexWriter, ModelIdentity, OperationSettings};

    fn write(path: &Path, version: Option<u32>) -> Index {
        let model = ModelIdentity { name: "m".into(), sha256: "ab".repeat(32), input_size: 224, embedding_dim: 2 };
        let op = OperationSettings {
            name: "pick".into(),
            template_json: "{}".into(),
            composition: crate::compose::plan_composition(4, 64, 48, 64),
        };
        let mut w = IndexWriter::create(path, model, vec![op], ElementType::F32).expect("create");
        if let Some(v) = version {
            w = w.with_compositor(v);
        }
        let record = EntryRecord {
            operation: "pick".into(),
            scenario: "normal".into(),
            rate_hz: 1.0,
            instance: "i0".into(),
            ground_truth_json: "{}".into(),
        };
        w.push(record, &[1.0, 0.0], None).expect("push");
        w.finish().expect("finish");
        Index::open(path).expect("open")
    }

    /// An index composed by another compositor (or one that does not say, from before the version was recorded) is
    /// refused with what to do; one of this compositor is served.
    #[test]
    fn an_index_of_another_compositor_is_refused_with_the_way_out() {
        let dir = tempfile::tempdir().expect("tempdir");
        assert!(
            check_compositor(&write(&dir.path().join("now.fidx"), Some(crate::compose::COMPOSITOR_VERSION))).is_ok()
        );
        for (name, version) in [("old.fidx", None), ("other.fidx", Some(crate::compose::COMPOSITOR_VERSION + 1))] {
            let err = format!("{:#}", check_compositor(&write(&dir.path().join(name), version)).expect_err(name));
            assert!(err.contains("rebuild it") && err.contains("compositor version"), "{name}: {err}");
        }
    }
}
