//! Failures never seen before (`eval --leave-out-scenario`): each anomalous scenario in turn is taken out of the
//! memory, and its held-out windows are retrieved against what is left, as a failure nobody has labelled yet would
//! be. Each is then **flagged** (its nearest reference is farther than anything in memory is from its own kind: the
//! open-set threshold below), **misnamed** (within reach of a known scenario, and called that one's failure: an alarm,
//! but the wrong reason) or **called normal** (missed). The normal windows are retrieved against the whole memory to
//! count how often the threshold flags them (false flags).
//!
//! The threshold is calibrated from the references alone, per operation and rate: the largest distance from a
//! reference to the nearest other reference of its own scenario — how far apart the memory's own examples of one
//! thing lie. A window farther than that from every reference is unlike anything in memory.

use super::Accuracy;
use serde::Serialize;

/// What became of one held-out window.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Called {
    /// Farther than the threshold from every reference left: nothing in memory matched.
    Flagged,
    /// Within reach of a known scenario and called a failure (not normal).
    Misnamed,
    /// Within reach and called normal.
    Normal,
}

/// One held-out window under one mode and metric.
#[derive(Debug, Clone, Serialize)]
pub struct NoveltyResult {
    pub operation: String,
    pub rate_hz: f32,
    pub scenario: String,
    pub mode: String,
    pub metric: String,
    /// True for a window of an anomalous scenario retrieved without its scenario; false for a normal window against
    /// the whole memory.
    pub left_out: bool,
    pub nearest_distance: f32,
    pub threshold: f32,
    pub called: Called,
}

/// The never-seen figures of one anomalous scenario (or `"all"` of them) of an operation, under one mode and metric.
#[derive(Debug, Clone, Serialize)]
pub struct NoveltySummary {
    pub operation: String,
    /// The scenario left out, or `"all"`.
    pub scenario: String,
    pub mode: String,
    pub metric: String,
    pub windows: usize,
    pub flagged: Accuracy,
    pub misnamed: Accuracy,
    pub called_normal: Accuracy,
    /// Normal windows of the operation flagged by the threshold against the whole memory.
    pub normal_flagged: Accuracy,
}

/// The threshold of one operation and rate: the largest of `nearest_same` (each reference's distance to the nearest
/// other reference of its scenario, `None` where it is alone), over the references not of `without`.
pub fn threshold<'a>(references: impl Iterator<Item = (&'a str, Option<f32>)>, without: Option<&str>) -> f32 {
    references
        .filter(|(scenario, _)| Some(*scenario) != without)
        .filter_map(|(_, d)| d.filter(|d| d.is_finite()))
        .fold(0.0, f32::max)
}

/// What a window is called: flagged beyond the threshold (the agent's rule,
/// [`failrag_method::retrieve::is_unmatched`]), else by the vote's overall status.
pub fn call(nearest_distance: f32, threshold: f32, voted_normal: bool) -> Called {
    if failrag_method::retrieve::is_unmatched(nearest_distance, threshold) {
        Called::Flagged
    } else if voted_normal {
        Called::Normal
    } else {
        Called::Misnamed
    }
}

/// Name of the file `eval --leave-out-scenario` writes the thresholds to, in the agent config's form.
pub const OPEN_SET_FILE: &str = "open-set.toml";

/// One calibrated threshold: (mode, metric, operation, rate, distance), as `summary.json` lists them.
pub type Threshold = (String, String, String, f32, f32);

/// The thresholds as `[[operation.<name>.open_set]]` sections of `agent.toml`, under a comment saying where they come
/// from (`provenance`, one line per entry) and what to do with them.
pub fn open_set_toml(thresholds: &[Threshold], provenance: &[String]) -> String {
    let mut out = String::from(
        "# Open-set thresholds calibrated by `failrag-agent eval --leave-out-scenario` from the references alone: for each\n\
         # operation, rate, metric and retrieval mode, the farthest any reference lies from the nearest other reference\n\
         # of its own scenario. A live window farther than max_distance from every reference matches nothing in memory:\n\
         # its verdict names no scenario (every object unknown, sub-failure \"unmatched\", retrieval.open_set.matched\n\
         # false). Copy the sections of the operations you serve into agent.toml; a camera takes the one of its rate,\n\
         # metric and its operation's mode. Calibrate again after teaching many new examples.\n",
    );
    for line in provenance {
        out.push_str(&format!("# {line}\n"));
    }
    for (mode, metric, operation, rate_hz, max_distance) in thresholds {
        // `{:?}` of a float keeps every digit: the agent compares exactly the distance eval measured.
        out.push_str(&format!(
            "\n[[operation.{}.open_set]]\nrate_hz = {rate_hz:?}\nmetric = {metric:?}\nmode = {mode:?}\nmax_distance = {max_distance:?}\n",
            toml_key(operation)
        ));
    }
    out
}

/// An operation name as a TOML key: bare when it can be, quoted otherwise.
fn toml_key(name: &str) -> String {
    if !name.is_empty() && name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-') {
        name.to_string()
    } else {
        format!("{name:?}")
    }
}

/// Per operation, mode and metric: each left-out scenario, then `"all"` of them.
pub fn summarise(results: &[NoveltyResult]) -> Vec<NoveltySummary> {
    let mut out = Vec::new();
    for ((op, mode, metric), group) in
        super::group_by(results, |r| (r.operation.as_str(), r.mode.as_str(), r.metric.as_str()))
    {
        let (left_out, normals): (Vec<&NoveltyResult>, Vec<&NoveltyResult>) = group.iter().partition(|r| r.left_out);
        let normal_flagged =
            Accuracy::of(normals.iter().filter(|r| r.called == Called::Flagged).count(), normals.len());
        let named = super::group_by(left_out.iter().copied(), |r| r.scenario.as_str());
        let named = named.into_iter().map(|(scenario, of)| (scenario.to_string(), of));
        for (scenario, of) in named.chain(std::iter::once(("all".to_string(), left_out.clone()))) {
            if of.is_empty() {
                continue;
            }
            let count = |c: Called| Accuracy::of(of.iter().filter(|r| r.called == c).count(), of.len());
            out.push(NoveltySummary {
                operation: op.to_string(),
                scenario,
                mode: mode.to_string(),
                metric: metric.to_string(),
                windows: of.len(),
                flagged: count(Called::Flagged),
                misnamed: count(Called::Misnamed),
                called_normal: count(Called::Normal),
                normal_flagged,
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_threshold_is_the_farthest_a_reference_lies_from_its_own_kind_without_the_left_out_one() {
        let refs = [("normal", Some(0.1)), ("normal", Some(0.3)), ("dropped", Some(0.5)), ("alone", None)];
        assert_eq!(threshold(refs.iter().copied(), None), 0.5);
        assert_eq!(threshold(refs.iter().copied(), Some("dropped")), 0.3);
        assert_eq!(threshold(std::iter::empty(), None), 0.0);
    }

    #[test]
    fn windows_are_flagged_beyond_the_threshold_and_counted_per_scenario_and_over_all() {
        assert_eq!(call(0.6, 0.5, true), Called::Flagged);
        assert_eq!(call(f32::NAN, 0.5, false), Called::Flagged, "nothing left to compare with");
        assert_eq!(call(0.4, 0.5, true), Called::Normal);
        assert_eq!(call(0.4, 0.5, false), Called::Misnamed);
        let r = |scenario: &str, left_out: bool, called: Called| NoveltyResult {
            operation: "pick_place".into(),
            rate_hz: 1.0,
            scenario: scenario.into(),
            mode: "composite".into(),
            metric: "cosine".into(),
            left_out,
            nearest_distance: 0.0,
            threshold: 0.0,
            called,
        };
        let results = [
            r("dropped", true, Called::Flagged),
            r("dropped", true, Called::Misnamed),
            r("upside_down", true, Called::Normal),
            r("normal", false, Called::Normal),
            r("normal", false, Called::Flagged),
        ];
        let s = summarise(&results);
        let names: Vec<&str> = s.iter().map(|x| x.scenario.as_str()).collect();
        assert_eq!(names, ["dropped", "upside_down", "all"]);
        assert_eq!((s[0].flagged.hits, s[0].misnamed.hits, s[0].called_normal.hits, s[0].windows), (1, 1, 0, 2));
        assert_eq!((s[2].flagged.hits, s[2].called_normal.hits, s[2].windows), (1, 1, 3));
        assert_eq!((s[2].normal_flagged.hits, s[2].normal_flagged.n), (1, 2));
    }

    /// What eval writes is what the agent's config takes: each camera finds the threshold of its rate, metric and
    /// mode, with every digit.
    #[test]
    fn the_written_thresholds_are_a_config_the_agent_takes() {
        let thresholds: Vec<Threshold> = vec![
            ("composite".into(), "cosine".into(), "pick_place".into(), 2.5, 0.013_179_898),
            ("composite".into(), "cosine".into(), "pick_place".into(), 1.0, 0.25),
            ("frames".into(), "l2".into(), "moma transport".into(), 0.5, 1.5),
        ];
        let text = open_set_toml(&thresholds, &["model m.onnx (sha256 ab…)".into()]);
        assert!(text.contains("# model m.onnx"), "{text}");
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("agent.toml");
        let cameras = "model = \"m\"\nindex = \"i\"\n\
            [[camera]]\nname = \"a\"\noperation = \"pick_place\"\nrate_hz = 2.5\n\
            [[camera]]\nname = \"b\"\noperation = \"moma transport\"\nrate_hz = 0.5\nmetric = \"l2\"\n\
            [operation.\"moma transport\"]\nretrieval = \"frames\"\n";
        std::fs::write(&path, format!("{cameras}{text}")).expect("write");
        let cfg = failrag_method::config::AgentConfig::load(&path).expect("the agent takes it");
        assert_eq!(cfg.open_set_of(&cfg.cameras[0]).expect("fits"), Some(0.013_179_898));
        assert_eq!(cfg.open_set_of(&cfg.cameras[1]).expect("fits"), Some(1.5));
    }
}
