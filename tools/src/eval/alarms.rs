//! The anomaly alarm as a plant measures it: the agent's overall status taken as a detector of failed operations.
//!
//! A window *alarms* when its overall status is not `normal` (anomalous, or unknown: both make someone look), and
//! is a *failure* when its ground truth's overall status is anomalous. Per operation and over all of them, for each
//! retrieval mode, metric and k: recall of failures (1 − missed), the false-alarm rate on normal windows and what it
//! makes per hour of operation at the operation's rates (a window every N / rate seconds), precision, each with its
//! 95 % Wilson interval. The retrieval vote has no threshold of its own, so the curves run over a score that has
//! one: how much nearer the window is to an anomalous reference than to a normal one (`d_normal − d_anomalous`);
//! alarming above 0 is what top-1 retrieval does, and the vote the agent publishes is marked on the curves as its
//! own operating point.

use super::{Accuracy, InstanceResult};
use failrag_ipc::Status;
use serde::Serialize;

/// The object whose status is the verdict's overall status.
const OVERALL: &str = failrag_vlm::template::OVERALL;

/// A rate (events per hour) with its 95 % interval.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct PerHour {
    pub per_hour: f64,
    pub ci95_low: f64,
    pub ci95_high: f64,
}

/// One point of the curves: alarm when the score is above `threshold`.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct CurvePoint {
    pub threshold: f32,
    pub recall: f64,
    pub false_alarm_rate: f64,
    pub precision: f64,
}

/// The alarm's figures for one group of held-out windows.
#[derive(Debug, Clone, Serialize)]
pub struct AlarmFigures {
    pub failures: usize,
    pub normal_windows: usize,
    /// Failures alarmed; `1 − recall` of them are missed.
    pub recall: Accuracy,
    /// Normal windows alarmed.
    pub false_alarm_rate: Accuracy,
    /// Windows alarmed that were failures.
    pub precision: Accuracy,
    /// The false-alarm rate turned into false alarms per hour of operation, at the group's rates (mean of its
    /// windows' rates of windows per hour).
    pub false_alarms_per_hour: PerHour,
    /// Recall against false-alarm rate over the score's thresholds (ROC), from alarming on everything to nothing.
    pub curve: Vec<CurvePoint>,
    /// Area under the ROC curve (0.5: chance).
    pub auc: f64,
}

/// The alarm figures of one operation (or `"all"`) under one mode, metric and k.
#[derive(Debug, Clone, Serialize)]
pub struct AlarmSummary {
    pub operation: String,
    pub mode: String,
    pub metric: String,
    pub k: usize,
    #[serde(flatten)]
    pub figures: AlarmFigures,
}

/// Whether the result's window is a failure and whether the agent alarmed, if the operation has an overall object.
fn outcome(r: &InstanceResult) -> Option<(bool, bool)> {
    let (want, got, _, _) = r.objects.get(OVERALL)?;
    Some((*want == Status::Anomalous, *got != Status::Normal))
}

/// Windows per hour of operation at `rate_hz` with `frames_per_window` frames a window (one after another).
pub fn windows_per_hour(rate_hz: f32, frames_per_window: u32) -> f64 {
    3600.0 * rate_hz as f64 / frames_per_window.max(1) as f64
}

/// The figures of `results` (one mode, metric and k; any operations).
pub fn figures(results: &[&InstanceResult]) -> Option<AlarmFigures> {
    let scored: Vec<(&InstanceResult, bool, bool)> =
        results.iter().filter_map(|r| outcome(r).map(|(f, a)| (*r, f, a))).collect();
    if scored.is_empty() {
        return None;
    }
    let failures = scored.iter().filter(|s| s.1).count();
    let normal_windows = scored.len() - failures;
    let caught = scored.iter().filter(|s| s.1 && s.2).count();
    let false_alarms = scored.iter().filter(|s| !s.1 && s.2).count();
    let alarms = caught + false_alarms;
    let false_alarm_rate = Accuracy::of(false_alarms, normal_windows);
    let normals: Vec<&InstanceResult> = scored.iter().filter(|s| !s.1).map(|s| s.0).collect();
    let per_hour = if normals.is_empty() {
        0.0
    } else {
        normals.iter().map(|r| windows_per_hour(r.rate_hz, r.frames_per_window)).sum::<f64>() / normals.len() as f64
    };
    let (curve, auc) = roc(&scored.iter().map(|s| (s.0.alarm_score, s.1)).collect::<Vec<_>>());
    Some(AlarmFigures {
        failures,
        normal_windows,
        recall: Accuracy::of(caught, failures),
        precision: Accuracy::of(caught, alarms),
        false_alarms_per_hour: PerHour {
            per_hour: false_alarm_rate.accuracy * per_hour,
            ci95_low: false_alarm_rate.ci95_low * per_hour,
            ci95_high: false_alarm_rate.ci95_high * per_hour,
        },
        false_alarm_rate,
        curve,
        auc,
    })
}

/// The ROC points of (score, is failure) pairs, thresholds from above the highest score (nothing alarms) down to
/// below the lowest (everything does), and the area under them. A score that is not a number (no normal or no
/// anomalous reference to compare with) counts as the lowest.
fn roc(scored: &[(f32, bool)]) -> (Vec<CurvePoint>, f64) {
    let score = |s: f32| if s.is_nan() { f32::NEG_INFINITY } else { s };
    let mut sorted: Vec<(f32, bool)> = scored.iter().map(|&(s, f)| (score(s), f)).collect();
    sorted.sort_by(|a, b| b.0.total_cmp(&a.0));
    let positives = sorted.iter().filter(|s| s.1).count();
    let negatives = sorted.len() - positives;
    let rate = |n: usize, of: usize| if of == 0 { 0.0 } else { n as f64 / of as f64 };
    let point = |threshold: f32, tp: usize, fp: usize| CurvePoint {
        threshold,
        recall: rate(tp, positives),
        false_alarm_rate: rate(fp, negatives),
        precision: if tp + fp == 0 { 1.0 } else { tp as f64 / (tp + fp) as f64 },
    };
    let first = sorted.first().map_or(0.0, |s| s.0);
    let mut curve = vec![point(if first.is_finite() { first } else { 0.0 }, 0, 0)];
    let (mut tp, mut fp, mut auc) = (0usize, 0usize, 0.0f64);
    let mut i = 0;
    while i < sorted.len() {
        // Equal scores cross the threshold together.
        let s = sorted[i].0;
        let (tp0, fp0) = (tp, fp);
        while i < sorted.len() && sorted[i].0 == s {
            if sorted[i].1 {
                tp += 1;
            } else {
                fp += 1;
            }
            i += 1;
        }
        // Trapezoid between the previous point and this one.
        auc += (rate(fp, negatives) - rate(fp0, negatives)) * (rate(tp, positives) + rate(tp0, positives)) / 2.0;
        let below = sorted.get(i).map_or(f32::NEG_INFINITY, |n| n.0);
        let threshold = if s.is_finite() && below.is_finite() { (s + below) / 2.0 } else { s.min(0.0) - 1.0 };
        curve.push(point(threshold, tp, fp));
    }
    if positives == 0 || negatives == 0 {
        auc = f64::NAN;
    }
    (curve, auc)
}

/// Per group of mode, metric and k: each operation's figures, then `"all"` over every operation.
pub fn summarise(results: &[InstanceResult]) -> Vec<AlarmSummary> {
    let mut out = Vec::new();
    for ((mode, metric, k), group) in super::group_by(results, |r| (r.mode.as_str(), r.metric.as_str(), r.k)) {
        let named = super::group_by(group.iter().copied(), |r| r.operation.as_str())
            .into_iter()
            .map(|(op, in_op)| (op.to_string(), in_op));
        for (operation, in_op) in named.chain(std::iter::once(("all".to_string(), group.clone()))) {
            if let Some(figures) = figures(&in_op) {
                out.push(AlarmSummary { operation, mode: mode.into(), metric: metric.into(), k, figures });
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn result(truth: Status, said: Status, score: f32, rate_hz: f32) -> InstanceResult {
        let objects: BTreeMap<String, (Status, Status, String, String)> =
            [(OVERALL.to_string(), (truth, said, String::new(), String::new()))].into();
        InstanceResult {
            operation: "pick_place".into(),
            rate_hz,
            scenario: if truth == Status::Anomalous { "box_dropped".into() } else { "normal".into() },
            instance: "i".into(),
            frames_per_window: 10,
            mode: "composite".into(),
            metric: "cosine".into(),
            k: 1,
            top1_scenario: String::new(),
            top1_distance: 0.0,
            vote_scenario: String::new(),
            alarm_score: score,
            objects,
        }
    }

    /// 4 failures (3 caught), 6 normal windows (1 false alarm, 1 unknown: both alarms) at 1 Hz, 10 frames a window:
    /// 360 windows an hour, 2 of 6 alarmed, 120 false alarms an hour.
    #[test]
    fn figures_count_missed_failures_and_false_alarms_per_hour() {
        use Status::*;
        let rs = [
            result(Anomalous, Anomalous, 0.3, 1.0),
            result(Anomalous, Anomalous, 0.2, 1.0),
            result(Anomalous, Unknown, 0.1, 1.0),
            result(Anomalous, Normal, -0.1, 1.0),
            result(Normal, Anomalous, 0.05, 1.0),
            result(Normal, Unknown, -0.05, 1.0),
            result(Normal, Normal, -0.2, 1.0),
            result(Normal, Normal, -0.3, 1.0),
            result(Normal, Normal, -0.4, 1.0),
            result(Normal, Normal, f32::NAN, 1.0),
        ];
        let refs: Vec<&InstanceResult> = rs.iter().collect();
        let f = figures(&refs).expect("figures");
        assert_eq!((f.failures, f.normal_windows), (4, 6));
        assert_eq!((f.recall.hits, f.recall.n), (3, 4));
        assert_eq!((f.false_alarm_rate.hits, f.false_alarm_rate.n), (2, 6));
        assert_eq!((f.precision.hits, f.precision.n), (3, 5));
        assert!((f.false_alarms_per_hour.per_hour - 120.0).abs() < 1e-9, "{:?}", f.false_alarms_per_hour);
        assert!(f.false_alarms_per_hour.ci95_low < 120.0 && f.false_alarms_per_hour.ci95_high > 120.0);
        // The curve runs from nothing alarmed to everything, monotone, and its area counts the pairs a failure
        // outscores: 3 failures above all 6 normals, the fourth (−0.1) above 4 of 6 (NaN counts lowest): 22 of 24.
        let (first, last) = (f.curve.first().expect("first"), f.curve.last().expect("last"));
        assert_eq!((first.recall, first.false_alarm_rate), (0.0, 0.0));
        assert_eq!((last.recall, last.false_alarm_rate), (1.0, 1.0));
        assert!(f
            .curve
            .windows(2)
            .all(|w| w[0].recall <= w[1].recall && w[0].false_alarm_rate <= w[1].false_alarm_rate));
        assert!((f.auc - 22.0 / 24.0).abs() < 1e-9, "auc {}", f.auc);
        // A threshold between 0.1 and 0.05 catches three failures and no normal window.
        assert!(f.curve.iter().any(|p| p.recall == 0.75 && p.false_alarm_rate == 0.0 && p.threshold > 0.05));
    }

    #[test]
    fn an_operation_without_an_overall_object_has_no_alarm_figures() {
        let mut r = result(Status::Normal, Status::Normal, 0.0, 1.0);
        r.objects.clear();
        assert!(figures(&[&r]).is_none());
        assert!(summarise(&[r]).is_empty());
    }
}
