//! The agent's Prometheus metrics (`[metrics] listen`): what the publisher records of every verdict it publishes
//! (verdicts by status and mode, the VLM's outcome, stage latencies as histograms), and what a scrape reads of the
//! counters the stages keep anyway (frames, windows, drops, index entries, the VLM host's state). Nothing here is
//! on the hot path but one label lookup per published revision.
//!
//! Names follow Prometheus' conventions: `failrag_agent_` first, base units (`_seconds`), counters ending `_total`
//! (prometheus-client adds it), identity as an `_info` metric; labels only of bounded sets (camera, stage, status,
//! mode, state), never a window id.

use super::reload::IndexSlot;
use super::stage::PipelineCounters;
use failrag_ipc::{Mode, Verdict};
use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric};
use prometheus_client::metrics::counter::{ConstCounter, Counter};
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::metrics::info::Info;
use prometheus_client::metrics::MetricType;
use prometheus_client::registry::Registry;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

type Labels = Vec<(String, String)>;

/// Latency buckets: 1 ms to 32 s, doubling (a composite's stages take ms, a VLM answer seconds).
fn latency_histogram() -> Histogram {
    Histogram::new(exponential_buckets(0.001, 2.0, 16))
}

/// What the publisher records of every verdict it publishes.
#[derive(Debug)]
pub struct VerdictMetrics {
    verdicts: Family<Labels, Counter>,
    vlm_outcomes: Family<Labels, Counter>,
    stage_seconds: Family<Labels, Histogram>,
    verdict_latency_seconds: Family<Labels, Histogram>,
}

pub(crate) fn mode_name(mode: Mode) -> &'static str {
    match mode {
        Mode::RetrievalOnly => "retrieval_only",
        Mode::Vlm => "vlm",
    }
}

impl VerdictMetrics {
    /// Creates the families and registers them in `registry`.
    pub fn register(registry: &mut Registry) -> Arc<Self> {
        let m = Arc::new(Self {
            verdicts: Family::default(),
            vlm_outcomes: Family::default(),
            stage_seconds: Family::new_with_constructor(latency_histogram),
            verdict_latency_seconds: Family::new_with_constructor(latency_histogram),
        });
        registry.register(
            "verdicts",
            "Verdict revisions published, by camera, overall status, mode and whether the revision is the window's final one",
            m.verdicts.clone(),
        );
        registry.register(
            "vlm_outcomes",
            "Windows by the VLM stage's outcome in their final revision (answered, timeout, refused, circuit_open, disabled, ...)",
            m.vlm_outcomes.clone(),
        );
        registry.register(
            "stage_duration_seconds",
            "Time of each stage of a window: compose, embed and retrieve (revision 1), vlm (the final revision's call)",
            m.stage_seconds.clone(),
        );
        registry.register(
            "verdict_latency_seconds",
            "From the capture of a window's last frame to the publishing of a revision, by revision",
            m.verdict_latency_seconds.clone(),
        );
        m
    }

    /// Records one published revision.
    pub fn record(&self, v: &Verdict) {
        let camera = || ("camera".to_string(), v.camera.clone());
        self.verdicts
            .get_or_create(&vec![
                camera(),
                ("status".into(), v.overall_status.name().into()),
                ("mode".into(), mode_name(v.mode).into()),
                ("final".into(), v.is_final.to_string()),
            ])
            .inc();
        let seconds = |ms: f32| f64::from(ms.max(0.0)) / 1000.0;
        self.verdict_latency_seconds
            .get_or_create(&vec![camera(), ("revision".into(), v.revision.to_string())])
            .observe(seconds(v.latency.total_ms));
        let stage = |name: &str, ms: f32| {
            self.stage_seconds.get_or_create(&vec![camera(), ("stage".into(), name.into())]).observe(seconds(ms));
        };
        if v.revision == 1 {
            stage("compose", v.latency.compose_ms);
            stage("embed", v.latency.embed_ms);
            stage("retrieve", v.latency.retrieve_ms);
        }
        if v.is_final {
            if let Some(ms) = v.latency.vlm_ms {
                stage("vlm", ms);
            }
            let state = v.vlm.as_ref().map(|o| o.state.name()).unwrap_or("disabled");
            self.vlm_outcomes.get_or_create(&vec![camera(), ("state".into(), state.into())]).inc();
        }
    }
}

/// What a scrape reads of the counters the stages keep: per camera, and the index and VLM host they share.
pub struct PipelineCollector {
    pub cameras: Vec<(String, Arc<PipelineCounters>)>,
    pub index: Arc<IndexSlot>,
    pub vlm: Option<Arc<failrag_vlm::host::VlmHost>>,
}

impl std::fmt::Debug for PipelineCollector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let cameras: Vec<&str> = self.cameras.iter().map(|(c, _)| c.as_str()).collect();
        f.debug_struct("PipelineCollector").field("cameras", &cameras).field("vlm", &self.vlm.is_some()).finish()
    }
}

impl PipelineCollector {
    fn counter(
        &self,
        encoder: &mut DescriptorEncoder,
        name: &str,
        help: &str,
        value: impl Fn(&PipelineCounters) -> Vec<(Option<(&'static str, &'static str)>, u64)>,
    ) -> Result<(), std::fmt::Error> {
        let mut family = encoder.encode_descriptor(name, help, None, MetricType::Counter)?;
        for (camera, c) in &self.cameras {
            for (extra, n) in value(c) {
                let mut labels = vec![("camera", camera.as_str())];
                labels.extend(extra);
                ConstCounter::new(n).encode(family.encode_family(&labels)?)?;
            }
        }
        Ok(())
    }
}

fn read(a: &AtomicU64) -> u64 {
    a.load(Ordering::Relaxed)
}

impl Collector for PipelineCollector {
    fn encode(&self, mut encoder: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        let e = &mut encoder;
        self.counter(e, "frames_received", "Frames received from the camera bridge", |c| {
            vec![(None, read(&c.intake.received))]
        })?;
        self.counter(e, "frames_sampled", "Frames taken into windows at the operation's rate", |c| {
            vec![(None, read(&c.intake.sampled))]
        })?;
        self.counter(
            e,
            "frames_rejected",
            "Frames refused: a header at odds with its payload, another camera's, a receive error",
            |c| {
                vec![
                    (Some(("reason", "invalid")), read(&c.intake.rejected_invalid)),
                    (Some(("reason", "wrong_camera")), read(&c.intake.rejected_camera)),
                    (Some(("reason", "receive_error")), read(&c.intake.receive_errors)),
                ]
            },
        )?;
        self.counter(e, "windows", "Windows closed and sent on to be composed", |c| vec![(None, read(&c.windows))])?;
        self.counter(e, "windows_discarded", "Windows given up (too few frames, a gap)", |c| {
            vec![(None, read(&c.windows_discarded))]
        })?;
        self.counter(e, "dropped", "Items dropped because the next stage was behind, by item", |c| {
            vec![
                (Some(("item", "frame")), read(&c.dropped_frames)),
                (Some(("item", "window")), read(&c.dropped_windows)),
                (Some(("item", "image")), read(&c.dropped_images)),
                (Some(("item", "embedding")), read(&c.dropped_embeddings)),
                (Some(("item", "verdict")), read(&c.dropped_verdicts)),
            ]
        })?;
        self.counter(e, "stage_errors", "Items a stage could not process (logged with the reason)", |c| {
            vec![(None, read(&c.stage_errors))]
        })?;
        let index = self.index.current();
        let entries = i64::try_from(index.len()).unwrap_or(i64::MAX);
        let g =
            e.encode_descriptor("index_entries", "Labelled windows in the index in use", None, MetricType::Gauge)?;
        ConstGauge::new(entries).encode(g)?;
        if let Some(host) = &self.vlm {
            let now = match host.summary() {
                failrag_vlm::host::HostSummary::Unverified => "unverified",
                failrag_vlm::host::HostSummary::Ready => "ready",
                failrag_vlm::host::HostSummary::Open(_) => "circuit_open",
            };
            let mut g = e.encode_descriptor(
                "vlm_host_state",
                "The VLM host as the circuit breaker sees it: 1 for its current state",
                None,
                MetricType::Gauge,
            )?;
            for state in ["unverified", "ready", "circuit_open"] {
                ConstGauge::new(i64::from(state == now)).encode(g.encode_family(&[("state", state)])?)?;
            }
        }
        Ok(())
    }
}

/// The agent's registry: the verdict families, the collector, and the model's identity as an info metric.
pub fn agent_registry(model: &failrag_ipc::verdict::ModelIdentity) -> (Registry, Arc<VerdictMetrics>) {
    let mut registry = Registry::with_prefix("failrag_agent");
    let verdicts = VerdictMetrics::register(&mut registry);
    let labels: Labels = vec![
        ("name".into(), model.name.clone()),
        ("sha256".into(), model.sha256.clone()),
        ("input_size".into(), model.input_size.to_string()),
        ("embedding_dim".into(), model.embedding_dim.to_string()),
        ("version".into(), env!("CARGO_PKG_VERSION").into()),
    ];
    registry.register(
        "model",
        "The image encoder in use (its file's SHA-256) and the agent's version",
        Info::new(labels),
    );
    (registry, verdicts)
}

/// Encodes `registry` in the Prometheus text format 0.0.4 (what `prometheus_client`'s Python parser and every
/// Prometheus server read).
pub fn render(registry: &Registry) -> Result<String, String> {
    let mut page = String::new();
    prometheus_client::encoding::prometheus_text::encode(&mut page, registry)
        .map_err(|_| "the metrics could not be encoded".to_string())?;
    Ok(page)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_verdict_is_counted_by_status_mode_and_finality_and_its_stages_observed() {
        let model = failrag_ipc::verdict::ModelIdentity {
            name: "m.onnx".into(),
            sha256: "ab".repeat(32),
            input_size: 224,
            embedding_dim: 512,
        };
        let (registry, m) = agent_registry(&model);
        let mut v = super::super::stage::test_verdict(1);
        v.revision = 1;
        v.is_final = false;
        v.latency.embed_ms = 30.0;
        v.latency.total_ms = 250.0;
        m.record(&v);
        v.revision = 2;
        v.is_final = true;
        v.mode = Mode::Vlm;
        v.overall_status = failrag_ipc::Status::Anomalous;
        v.latency.vlm_ms = Some(4000.0);
        m.record(&v);
        let page = render(&registry).expect("encodes");
        for line in [
            "failrag_agent_verdicts_total{camera=\"cell1\",status=\"normal\",mode=\"retrieval_only\",final=\"false\"} 1",
            "failrag_agent_verdicts_total{camera=\"cell1\",status=\"anomalous\",mode=\"vlm\",final=\"true\"} 1",
            "failrag_agent_vlm_outcomes_total{camera=\"cell1\",state=\"disabled\"} 1",
            "failrag_agent_stage_duration_seconds_bucket{camera=\"cell1\",stage=\"embed\",le=\"0.032\"} 1",
            "failrag_agent_stage_duration_seconds_bucket{camera=\"cell1\",stage=\"embed\",le=\"0.016\"} 0",
            "failrag_agent_stage_duration_seconds_count{camera=\"cell1\",stage=\"vlm\"} 1",
            "failrag_agent_verdict_latency_seconds_sum{camera=\"cell1\",revision=\"1\"} 0.25",
            "# TYPE failrag_agent_verdicts_total counter",
        ] {
            assert!(page.lines().any(|l| l == line), "missing {line:?} in\n{page}");
        }
        assert!(page.contains("failrag_agent_model_info{name=\"m.onnx\",sha256=\"abab"), "{page}");
    }
}
