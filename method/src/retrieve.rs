//! The retriever and the retrieval-only verdict.

use anyhow::{Context, Result};
use failrag_index::{FrameAlignment, Hit, Index, Metric, SearchFilter};
use failrag_ipc::{ObjectVerdict, OpenSetCheck, Reference, RetrievalVote, Status};
use failrag_vlm::AnswerTemplate;
use std::collections::BTreeMap;

/// Top-k references for one composite query, restricted to the camera's operation and sampling rate.
pub fn retrieve(
    index: &Index,
    query: &[f32],
    operation: &str,
    rate_hz: f32,
    k: usize,
    metric: Metric,
) -> Vec<Reference> {
    let query = WindowQuery { composite: query, frames: &[], alignment: LIVE_ALIGNMENT };
    retrieve_window(index, &query, RetrievalMode::Composite, 0.0, operation, rate_hz, k, metric)
}

/// How a window is compared with the references: the paper's composite image, its frames one by one (time-aligned,
/// [`FRAME_SHIFT`] frames of tolerance), or both distances mixed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RetrievalMode {
    Composite,
    Frames,
    Both,
}

impl RetrievalMode {
    pub const ALL: [Self; 3] = [Self::Composite, Self::Frames, Self::Both];

    pub fn name(self) -> &'static str {
        match self {
            Self::Composite => "composite",
            Self::Frames => "frames",
            Self::Both => "both",
        }
    }

    pub fn parse(text: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == text.trim())
    }

    pub fn needs_frames(self) -> bool {
        self != Self::Composite
    }
}

/// Frames of shift the per-frame comparison tolerates either way (a window that starts one frame late).
pub const FRAME_SHIFT: usize = 1;

/// How the live agent sets a window's frames against a reference's: [`FRAME_SHIFT`] frames of shift. (Dynamic time
/// warping, `eval --alignment dtw`, aligns a pause or a slow motion away — the time-only failures — and measured
/// worse; BENCHMARKS.md.)
pub const LIVE_ALIGNMENT: FrameAlignment = FrameAlignment::Shift(FRAME_SHIFT);

/// A window as the retriever sees it: its composite embedding and its frames' embeddings (either may be empty when
/// the mode does not use it), and how its frames are aligned with a reference's.
pub struct WindowQuery<'a> {
    pub composite: &'a [f32],
    pub frames: &'a [Vec<f32>],
    pub alignment: FrameAlignment,
}

/// Top-k references for one window under `mode`; with [`RetrievalMode::Both`], the distance is
/// `(1 - frames_weight) × composite + frames_weight × frames` over the entries that have both.
#[allow(clippy::too_many_arguments)]
pub fn retrieve_window(
    index: &Index,
    query: &WindowQuery<'_>,
    mode: RetrievalMode,
    frames_weight: f32,
    operation: &str,
    rate_hz: f32,
    k: usize,
    metric: Metric,
) -> Vec<Reference> {
    let filter = SearchFilter { operation: Some(operation), rate_hz: Some(rate_hz) };
    let hits = match mode {
        RetrievalMode::Composite => index.search(query.composite, k, metric, &filter),
        RetrievalMode::Frames => index.search_frames_aligned(query.frames, k, metric, &filter, query.alignment),
        RetrievalMode::Both => {
            let w = frames_weight.clamp(0.0, 1.0);
            let mut mixed: Vec<Hit> = index
                .search(query.composite, index.len(), metric, &filter)
                .into_iter()
                .filter_map(|h| {
                    let f = index
                        .frames_distance_aligned(query.frames, h.entry, metric, query.alignment)
                        .filter(|f| f.is_finite())?;
                    Some(Hit { entry: h.entry, distance: (1.0 - w) * h.distance + w * f })
                })
                .collect();
            mixed.sort_by(|a, b| a.distance.total_cmp(&b.distance).then(a.entry.cmp(&b.entry)));
            mixed.truncate(k);
            mixed
        }
    };
    hits.iter().enumerate().filter_map(|(rank, hit)| reference(index, rank, hit)).collect()
}

fn reference(index: &Index, rank: usize, hit: &Hit) -> Option<Reference> {
    let rec = index.records().get(hit.entry)?;
    Some(Reference {
        rank: rank as u32,
        entry: hit.entry as u32,
        operation: rec.operation.clone(),
        scenario: rec.scenario.clone(),
        rate_hz: rec.rate_hz,
        instance: rec.instance.clone(),
        distance: hit.distance,
    })
}

/// The retrieval-only answer: a vote over the top-k references.
///
/// Each reference votes for its scenario. The winner has the most votes; a tie goes to the scenario whose nearest
/// reference is nearer. The answer is the winner's ground truth, object by object — except that an object on which
/// the runner-up scenario's ground truth has another status becomes `unknown` when the margin (runner-up's nearest
/// distance minus the winner's) is below `unknown_margin`: without the VLM the agent never claims more certainty than
/// its neighbours give.
pub fn vote(
    index: &Index,
    references: &[Reference],
    unknown_margin: f32,
) -> Result<(BTreeMap<String, ObjectVerdict>, Option<RetrievalVote>)> {
    vote_weighted(index, references, unknown_margin, VoteWeighting::Majority)
}

/// How the top-k references' votes count.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VoteWeighting {
    /// One vote each (the paper's).
    #[default]
    Majority,
    /// Dudani's distance-weighted k-NN: the reference at distance d votes (d_k − d) / (d_k − d_1), from 1 for the
    /// nearest to 0 for the k-th (all 1 when they are equally far). Shift-invariant, so it suits every metric.
    Dudani,
}

impl VoteWeighting {
    pub fn name(self) -> &'static str {
        match self {
            Self::Majority => "majority",
            Self::Dudani => "dudani",
        }
    }

    pub fn parse(text: &str) -> Option<Self> {
        [Self::Majority, Self::Dudani].into_iter().find(|w| w.name() == text.trim())
    }
}

/// [`vote`] with the votes counted by `weighting`.
pub fn vote_weighted(
    index: &Index,
    references: &[Reference],
    unknown_margin: f32,
    weighting: VoteWeighting,
) -> Result<(BTreeMap<String, ObjectVerdict>, Option<RetrievalVote>)> {
    let (Some(first), Some(last)) = (references.first(), references.last()) else {
        return Ok((BTreeMap::new(), None));
    };
    let span = last.distance - first.distance;
    let weight = |d: f32| match weighting {
        VoteWeighting::Majority => 1.0,
        VoteWeighting::Dudani if span > 0.0 && span.is_finite() => (last.distance - d) / span,
        VoteWeighting::Dudani => 1.0,
    };
    // (scenario, votes, nearest distance, nearest reference, weight), in rank order of first appearance.
    let mut tally: Vec<(&str, u32, f32, &Reference, f32)> = Vec::new();
    for r in references {
        match tally.iter_mut().find(|t| t.0 == r.scenario) {
            Some(t) => {
                t.1 += 1;
                t.4 += weight(r.distance);
            }
            None => tally.push((&r.scenario, 1, r.distance, r, weight(r.distance))),
        }
    }
    // Stable sort: equal weights keep rank order, so the nearer scenario wins a tie.
    tally.sort_by(|a, b| b.4.total_cmp(&a.4));
    let (winner, votes, winner_distance, winner_ref, _) = tally[0];
    let runner = tally.get(1);
    let margin = match runner {
        Some(r) => r.2 - winner_distance,
        None => last.distance - winner_distance,
    };
    let mut objects = ground_truth(index, winner_ref)?;
    let mut contested = Vec::new();
    if let Some(&(runner_name, _, _, runner_ref, _)) = runner {
        if margin < unknown_margin {
            let other = ground_truth(index, runner_ref)?;
            for (name, verdict) in objects.iter_mut() {
                let Some(theirs) = other.get(name) else { continue };
                if theirs.status != verdict.status {
                    contested.push(name.clone());
                    verdict.reason = format!(
                        "neighbours disagree: {winner} says {:?}, {runner_name} says {:?}, margin {margin:.4} < {unknown_margin}",
                        verdict.status, theirs.status
                    );
                    verdict.status = Status::Unknown;
                    verdict.sub_failure = "unknown".into();
                }
            }
        }
    }
    let vote = RetrievalVote {
        winner: winner.to_string(),
        votes,
        runner_up: runner.map(|r| r.0.to_string()),
        margin,
        contested,
        // The caller that knows the mode sets it; `vote` alone is the composite's.
        mode: RetrievalMode::Composite.name().to_string(),
        open_set: None,
    };
    Ok((objects, Some(vote)))
}

/// The open-set rule: a window whose nearest reference is farther than `max_distance` (or that has none) matches
/// nothing in memory. The one definition, used by the agent and by `eval --leave-out-scenario`.
pub fn is_unmatched(nearest_distance: f32, max_distance: f32) -> bool {
    !nearest_distance.is_finite() || nearest_distance > max_distance
}

/// Applies the open-set rule to a retrieval-only answer: records the check in the vote, and when nothing matched sets
/// every object to `unknown` (sub-failure `unmatched`) with a reason naming the nearest scenario — without the VLM,
/// the agent never names a scenario it has not seen.
pub fn apply_open_set(
    references: &[Reference],
    max_distance: f32,
    objects: &mut BTreeMap<String, ObjectVerdict>,
    vote: Option<&mut RetrievalVote>,
) -> OpenSetCheck {
    let nearest = references.first();
    let distance = nearest.map_or(f32::NAN, |r| r.distance);
    let check = OpenSetCheck {
        matched: !is_unmatched(distance, max_distance),
        max_distance,
        nearest_distance: nearest.map(|r| r.distance),
        nearest_scenario: nearest.map(|r| r.scenario.clone()).unwrap_or_default(),
    };
    if !check.matched {
        let reason = match nearest {
            Some(r) => format!(
                "nothing in memory matched: the nearest labelled scenario, {}, is at distance {:.4}, beyond the \
                 open-set threshold {max_distance:.4}",
                r.scenario, r.distance
            ),
            None => "nothing in memory to compare with".to_string(),
        };
        for verdict in objects.values_mut() {
            verdict.status = Status::Unknown;
            verdict.sub_failure = UNMATCHED.into();
            verdict.reason = reason.clone();
        }
    }
    if let Some(vote) = vote {
        vote.open_set = Some(check.clone());
    }
    check
}

/// The sub-failure of every object of a window that matched nothing in memory.
pub const UNMATCHED: &str = "unmatched";

fn ground_truth(index: &Index, reference: &Reference) -> Result<BTreeMap<String, ObjectVerdict>> {
    let rec = index.records().get(reference.entry as usize).context("reference outside the index")?;
    let op = index.meta().operation(&rec.operation).context("entry of an unknown operation")?;
    let template = AnswerTemplate::parse(&op.template_json)?;
    template.parse_ground_truth(&rec.ground_truth_json).map_err(anyhow::Error::from)
}

#[cfg(test)]
mod tests {
    use super::*;
    use failrag_index::{CompositionSettings, ElementType, EntryRecord, IndexWriter, ModelIdentity, OperationSettings};

    const TEMPLATE: &str =
        r#"{"payload": {"status": "", "sub_failure": "", "reason": ""}, "overall_operation": {"status": ""}}"#;

    fn gt(payload: &str, overall: &str) -> String {
        format!(
            r#"{{"payload": {{"status": "{payload}", "sub_failure": "x", "reason": "r"}}, "overall_operation": {{"status": "{overall}"}}}}"#
        )
    }

    /// Entries: two `normal`, one `dropped`, one `tilted` (payload anomalous but overall normal).
    fn index(dir: &std::path::Path) -> Index {
        let path = dir.join("v.fidx");
        let model = ModelIdentity { name: "m".into(), sha256: "ab".repeat(32), input_size: 224, embedding_dim: 2 };
        let comp = CompositionSettings {
            frames_per_window: 4,
            columns: 2,
            rows: 2,
            tile_width: 8,
            tile_height: 8,
            canvas_side: 16,
            background: [0; 3],
        };
        let ops = vec![OperationSettings { name: "op".into(), template_json: TEMPLATE.into(), composition: comp }];
        let mut w = IndexWriter::create(&path, model, ops, ElementType::F32).expect("create");
        for (scenario, g) in [
            ("normal", gt("normal", "normal")),
            ("normal", gt("normal", "normal")),
            ("dropped", gt("anomalous", "anomalous")),
            ("tilted", gt("anomalous", "normal")),
        ] {
            let rec = EntryRecord {
                operation: "op".into(),
                scenario: scenario.into(),
                rate_hz: 1.0,
                instance: "i".into(),
                ground_truth_json: g,
            };
            w.push(rec, &[1.0, 0.0], None).expect("push");
        }
        w.finish().expect("finish");
        Index::open(&path).expect("open")
    }

    fn r(rank: u32, entry: u32, scenario: &str, distance: f32) -> Reference {
        Reference {
            rank,
            entry,
            operation: "op".into(),
            scenario: scenario.into(),
            rate_hz: 1.0,
            instance: "i".into(),
            distance,
        }
    }

    #[test]
    fn the_majority_wins_and_a_close_disagreement_is_unknown() {
        let dir = tempfile::tempdir().expect("tempdir");
        let idx = index(dir.path());
        // Two normal votes beat one nearer dropped; the margin is negative, so the objects they disagree on are unknown.
        let refs = [r(0, 2, "dropped", 0.10), r(1, 0, "normal", 0.11), r(2, 1, "normal", 0.12)];
        let (objects, v) = vote(&idx, &refs, 0.01).expect("vote");
        let v = v.expect("vote record");
        assert_eq!((v.winner.as_str(), v.votes, v.runner_up.as_deref()), ("normal", 2, Some("dropped")));
        assert!((v.margin - (0.10 - 0.11)).abs() < 1e-6);
        assert_eq!(v.contested, vec!["overall_operation".to_string(), "payload".to_string()]);
        assert_eq!(objects["payload"].status, Status::Unknown);
        assert!(objects["payload"].reason.contains("neighbours disagree"));

        // A clear margin: the winner's answer stands.
        let refs = [r(0, 0, "normal", 0.01), r(1, 1, "normal", 0.02), r(2, 2, "dropped", 0.30)];
        let (objects, v) = vote(&idx, &refs, 0.01).expect("vote");
        assert!(v.expect("vote").contested.is_empty());
        assert_eq!(objects["payload"].status, Status::Normal);

        // Within the margin, only the objects the two scenarios disagree on become unknown.
        let refs = [r(0, 0, "normal", 0.010), r(1, 3, "tilted", 0.015)];
        let (objects, v) = vote(&idx, &refs, 0.01).expect("vote");
        let v = v.expect("vote");
        assert_eq!(v.winner, "normal", "a tie goes to the nearer scenario");
        assert_eq!(v.contested, vec!["payload".to_string()]);
        assert_eq!(objects["overall_operation"].status, Status::Normal);

        // All neighbours agree: no runner-up, the margin is a lower bound from the k-th distance.
        let refs = [r(0, 0, "normal", 0.01), r(1, 1, "normal", 0.05)];
        let (_, v) = vote(&idx, &refs, 0.01).expect("vote");
        let v = v.expect("vote");
        assert!(v.runner_up.is_none() && (v.margin - 0.04).abs() < 1e-6);
        assert!(vote(&idx, &[], 0.01).expect("empty").1.is_none());
    }

    #[test]
    fn distance_weighted_votes_let_a_near_reference_outweigh_two_far_ones() {
        let dir = tempfile::tempdir().expect("tempdir");
        let idx = index(dir.path());
        let refs = [r(0, 2, "dropped", 0.10), r(1, 0, "normal", 0.19), r(2, 1, "normal", 0.20), r(3, 3, "tilted", 0.4)];
        let (_, majority) = vote(&idx, &refs, 0.0).expect("vote");
        assert_eq!(majority.expect("vote").winner, "normal", "two votes beat one");
        let (objects, dudani) = vote_weighted(&idx, &refs, 0.0, VoteWeighting::Dudani).expect("vote");
        let dudani = dudani.expect("vote");
        // Weights (0.4 − d) / 0.3: dropped 1.0, normal 0.7 + 0.67 = 1.37 — the two still win here…
        assert_eq!((dudani.winner.as_str(), dudani.votes), ("normal", 2));
        assert_eq!(objects["payload"].status, Status::Unknown, "the runner-up is nearer: a negative margin");
        // …but not when they lie near the k-th.
        let refs = [r(0, 2, "dropped", 0.10), r(1, 0, "normal", 0.35), r(2, 1, "normal", 0.36), r(3, 3, "tilted", 0.4)];
        let (objects, dudani) = vote_weighted(&idx, &refs, 0.0, VoteWeighting::Dudani).expect("vote");
        assert_eq!(dudani.expect("vote").winner, "dropped");
        assert_eq!(objects["payload"].status, Status::Anomalous);
        // Equally far: every vote counts 1, as the majority.
        let refs = [r(0, 0, "normal", 0.2), r(1, 2, "dropped", 0.2), r(2, 1, "normal", 0.2)];
        let (_, v) = vote_weighted(&idx, &refs, 0.0, VoteWeighting::Dudani).expect("vote");
        assert_eq!(v.expect("vote").winner, "normal");
        assert_eq!(VoteWeighting::parse("dudani"), Some(VoteWeighting::Dudani));
    }

    #[test]
    fn a_window_beyond_the_threshold_matches_nothing_and_names_the_nearest_scenario() {
        let dir = tempfile::tempdir().expect("tempdir");
        let idx = index(dir.path());
        let refs = [r(0, 2, "dropped", 0.30), r(1, 0, "normal", 0.31)];
        let (mut objects, mut v) = vote(&idx, &refs, 0.0).expect("vote");
        let check = apply_open_set(&refs, 0.25, &mut objects, v.as_mut());
        assert!(!check.matched);
        assert_eq!((check.nearest_scenario.as_str(), check.nearest_distance), ("dropped", Some(0.30)));
        assert_eq!(v.expect("vote").open_set, Some(check));
        for (name, o) in &objects {
            assert_eq!((o.status, o.sub_failure.as_str()), (Status::Unknown, UNMATCHED), "{name}");
            assert!(o.reason.contains("nothing in memory matched") && o.reason.contains("dropped"), "{}", o.reason);
        }

        // Within the threshold (and exactly at it) the vote's answer stands.
        for max in [0.30, 0.5] {
            let (mut objects, mut v) = vote(&idx, &refs, 0.0).expect("vote");
            let check = apply_open_set(&refs, max, &mut objects, v.as_mut());
            assert!(check.matched, "{max}");
            assert_eq!(objects["payload"].status, Status::Anomalous);
        }

        // Nothing retrieved at all matches nothing.
        let mut none = BTreeMap::new();
        let check = apply_open_set(&[], 1.0, &mut none, None);
        assert!(!check.matched && check.nearest_distance.is_none() && check.nearest_scenario.is_empty());
        assert!(is_unmatched(f32::NAN, 1.0) && is_unmatched(0.5, 0.4) && !is_unmatched(0.4, 0.4));
    }
}
