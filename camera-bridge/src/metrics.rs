//! The bridge's Prometheus metrics (`--metrics ADDR`): what a scrape reads of the publish loop's counters, which the
//! loop copies out after every frame ([`crate::publish::PublishOptions::shared_counters`]). Named as the agent's:
//! `failrag_bridge_` first, counters ending `_total`, the camera as a label.

use crate::publish::Counters;
use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric};
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::metrics::MetricType;
use prometheus_client::registry::Registry;
use std::sync::{Arc, Mutex};

/// Reads the loop's last copy of its counters at each scrape.
#[derive(Debug)]
struct BridgeCollector {
    camera: String,
    fps: f64,
    counters: Arc<Mutex<Counters>>,
}

impl Collector for BridgeCollector {
    fn encode(&self, mut encoder: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        let c = self.counters.lock().map(|c| c.clone()).unwrap_or_else(|poisoned| poisoned.into_inner().clone());
        let camera = [("camera", self.camera.as_str())];
        type Series<'a> = Vec<(Option<(&'a str, &'a str)>, u64)>;
        let families: [(&str, &str, Series); 7] = [
            ("frames_received", "Frames the source delivered", vec![(None, c.received)]),
            ("frames_published", "Frames published into shared memory", vec![(None, c.published)]),
            (
                "frames_dropped",
                "Live frames dropped, by reason: down to the target rate, or while the loop was busy",
                vec![(Some(("reason", "rate")), c.dropped_rate), (Some(("reason", "backlog")), c.dropped_backlog)],
            ),
            ("frames_skipped", "Frames the source could not decode and skipped", vec![(None, c.skipped_by_source)]),
            ("frames_unheard", "Frames published while no subscriber (agent) was connected", vec![(None, c.unheard)]),
            ("send_errors", "Frames whose send into shared memory failed", vec![(None, c.send_errors)]),
            (
                "source_reconnects",
                "Times a live source was reconnected (stalled, dropped, not there yet)",
                vec![(None, c.reconnects)],
            ),
        ];
        for (name, help, series) in families {
            let mut family = encoder.encode_descriptor(name, help, None, MetricType::Counter)?;
            for (extra, n) in series {
                let mut labels = camera.to_vec();
                labels.extend(extra);
                ConstCounter::new(n).encode(family.encode_family(&labels)?)?;
            }
        }
        let last = c.last_published_wall_ns as f64 / 1e9;
        let mut g = encoder.encode_descriptor(
            "last_frame_timestamp_seconds",
            "Wall clock of the last frame published (0 before the first): alert on time() minus this",
            None,
            MetricType::Gauge,
        )?;
        ConstGauge::new(last).encode(g.encode_family(&camera)?)?;
        let mut g = encoder.encode_descriptor(
            "target_fps",
            "The frame rate the bridge publishes at (--fps)",
            None,
            MetricType::Gauge,
        )?;
        ConstGauge::new(self.fps).encode(g.encode_family(&camera)?)?;
        Ok(())
    }
}

/// The bridge's registry over the loop's `counters`.
pub fn registry(camera: &str, fps: f64, counters: Arc<Mutex<Counters>>) -> Registry {
    let mut registry = Registry::with_prefix("failrag_bridge");
    registry.register_collector(Box::new(BridgeCollector { camera: camera.to_string(), fps, counters }));
    registry
}

/// Encodes `registry` in the Prometheus text format 0.0.4.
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
    fn the_loops_counters_are_read_at_each_scrape() {
        let counters = Arc::new(Mutex::new(Counters::default()));
        let reg = registry("cell1", 2.5, Arc::clone(&counters));
        let page = render(&reg).expect("encodes");
        assert!(page.lines().any(|l| l == "failrag_bridge_frames_published_total{camera=\"cell1\"} 0"), "{page}");
        if let Ok(mut c) = counters.lock() {
            c.published = 7;
            c.dropped_backlog = 2;
            c.last_published_wall_ns = 1_700_000_000_500_000_000;
        }
        let page = render(&reg).expect("encodes");
        for line in [
            "# TYPE failrag_bridge_frames_dropped_total counter",
            "failrag_bridge_frames_published_total{camera=\"cell1\"} 7",
            "failrag_bridge_frames_dropped_total{camera=\"cell1\",reason=\"rate\"} 0",
            "failrag_bridge_frames_dropped_total{camera=\"cell1\",reason=\"backlog\"} 2",
            "failrag_bridge_last_frame_timestamp_seconds{camera=\"cell1\"} 1700000000.5",
            "failrag_bridge_target_fps{camera=\"cell1\"} 2.5",
        ] {
            assert!(page.lines().any(|l| l == line), "missing {line:?} in\n{page}");
        }
        assert_eq!(page.matches("# TYPE failrag_bridge_frames_dropped_total").count(), 1, "one family, two series");
    }
}
