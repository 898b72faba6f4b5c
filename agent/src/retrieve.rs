//! The retriever and the retrieval-only verdict.

use crate::template::parse_ground_truth;
use anyhow::{Context, Result};
use failrag_index::{Hit, Index, Metric, SearchFilter};
use failrag_ipc::{ObjectVerdict, Reference, RetrievalVote, Status};
use std::collections::BTreeMap;

/// Top-k references for one query, restricted to the camera's operation and sampling rate.
pub fn retrieve(index: &Index, query: &[f32], operation: &str, rate_hz: f32, k: usize, metric: Metric) -> Vec<Reference> {
    let filter = SearchFilter { operation: Some(operation), rate_hz: Some(rate_hz) };
    index.search(query, k, metric, &filter).iter().enumerate().filter_map(|(rank, hit)| reference(index, rank, hit)).collect()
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
    let Some(last) = references.last() else { return Ok((BTreeMap::new(), None)) };
    // (scenario, votes, nearest distance, nearest reference), in rank order of first appearance.
    let mut tally: Vec<(&str, u32, f32, &Reference)> = Vec::new();
    for r in references {
        match tally.iter_mut().find(|t| t.0 == r.scenario) {
            Some(t) => t.1 += 1,
            None => tally.push((&r.scenario, 1, r.distance, r)),
        }
    }
    // Stable sort: equal votes keep rank order, so the nearer scenario wins a tie.
    tally.sort_by(|a, b| b.1.cmp(&a.1));
    let (winner, votes, winner_distance, winner_ref) = tally[0];
    let runner = tally.get(1);
    let margin = match runner {
        Some(r) => r.2 - winner_distance,
        None => last.distance - winner_distance,
    };
    let mut objects = ground_truth(index, winner_ref)?;
    let mut contested = Vec::new();
    if let Some(&(runner_name, _, _, runner_ref)) = runner {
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
    };
    Ok((objects, Some(vote)))
}

fn ground_truth(index: &Index, reference: &Reference) -> Result<BTreeMap<String, ObjectVerdict>> {
    let rec = index.records().get(reference.entry as usize).context("reference outside the index")?;
    let op = index.meta().operation(&rec.operation).context("entry of an unknown operation")?;
    parse_ground_truth(&op.template_json, &rec.ground_truth_json)
}
