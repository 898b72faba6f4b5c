//! The retriever and the retrieval-only verdict.

use crate::template::parse_ground_truth;
use anyhow::{Context, Result};
use failrag_index::{Hit, Index, Metric, SearchFilter};
use failrag_ipc::{ObjectVerdict, Reference};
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

/// The retrieval-only answer: the nearest reference's ground truth, object by object.
pub fn nearest_ground_truth(index: &Index, references: &[Reference]) -> Result<Option<BTreeMap<String, ObjectVerdict>>> {
    let Some(nearest) = references.first() else { return Ok(None) };
    let rec = index.records().get(nearest.entry as usize).context("reference outside the index")?;
    let op = index.meta().operation(&rec.operation).context("entry of an unknown operation")?;
    Ok(Some(parse_ground_truth(&op.template_json, &rec.ground_truth_json)?))
}

