//! Exact top-k search over an [`Index`], with the paper's three metrics.

use crate::kernels::{self, Kernel};
use crate::reader::{Index, Vectors};
use std::cmp::Ordering;
use std::collections::BinaryHeap;

/// How query and entry are compared. Every metric is turned into a distance (smaller is nearer) so results sort
/// the same way whatever the metric.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Metric {
    /// `1 - cos(q, e)`: 0 for the same direction, 1 for orthogonal, 2 for opposite.
    Cosine,
    /// Euclidean distance `|q - e|`.
    L2,
    /// Negated dot product `-(q · e)`.
    Dot,
}

impl Metric {
    pub const ALL: [Metric; 3] = [Metric::Cosine, Metric::L2, Metric::Dot];

    pub fn name(self) -> &'static str {
        match self {
            Self::Cosine => "cosine",
            Self::L2 => "l2",
            Self::Dot => "dot",
        }
    }

    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "cosine" => Some(Self::Cosine),
            "l2" => Some(Self::L2),
            "dot" => Some(Self::Dot),
            _ => None,
        }
    }

    /// Distance between `q` and `e` (plain code, for callers outside the index scan).
    pub fn distance(self, q: &[f32], e: &[f32]) -> f32 {
        let norm = |v: &[f32]| kernels::dot(v, v).sqrt();
        match self {
            Self::Cosine => cosine_distance(kernels::dot(q, e), norm(q), norm(e)),
            Self::L2 => q.iter().zip(e).map(|(a, b)| (a - b) * (a - b)).sum::<f32>().sqrt(),
            Self::Dot => -kernels::dot(q, e),
        }
    }
}

fn cosine_distance(dot: f32, q_norm: f32, e_norm: f32) -> f32 {
    let denom = q_norm * e_norm;
    if denom > 0.0 {
        1.0 - dot / denom
    } else {
        1.0
    }
}

/// One result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    pub entry: usize,
    pub distance: f32,
}

/// Restricts a search to entries of one operation and, optionally, one sampling rate.
#[derive(Debug, Clone, Default)]
pub struct SearchFilter<'a> {
    pub operation: Option<&'a str>,
    pub rate_hz: Option<f32>,
}

/// Orders hits by distance, then entry (so ties are deterministic); a max-heap of these keeps the k nearest.
struct ByDistance(Hit);

impl PartialEq for ByDistance {
    fn eq(&self, other: &Self) -> bool {
        self.cmp(other) == Ordering::Equal
    }
}
impl Eq for ByDistance {}
impl PartialOrd for ByDistance {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for ByDistance {
    fn cmp(&self, other: &Self) -> Ordering {
        self.0.distance.total_cmp(&other.0.distance).then(self.0.entry.cmp(&other.0.entry))
    }
}

impl Index {
    /// The `k` nearest entries to `query` that pass `filter`, nearest first; ties keep index order. A query of
    /// the wrong dimension, or one with non-finite values, finds nothing.
    pub fn search(&self, query: &[f32], k: usize, metric: Metric, filter: &SearchFilter<'_>) -> Vec<Hit> {
        if query.len() != self.dimension() || query.iter().any(|v| !v.is_finite()) || k == 0 {
            return Vec::new();
        }
        let op = match filter.operation {
            Some(name) => match self.meta().operations.iter().position(|o| o.name == name) {
                Some(i) => Some(i as u32),
                None => return Vec::new(),
            },
            None => None,
        };
        let rate = filter.rate_hz;
        let (ops, rates) = (&self.entry_operation, &self.entry_rate);
        let keep =
            |i: usize| op.is_none_or(|o| ops[i] == o) && rate.is_none_or(|r| crate::format::same_rate(rates[i], r));
        let q_norm = kernels::dot(query, query).sqrt();
        let norms = self.norms();
        let kernel = if metric == Metric::L2 { Kernel::L2Squared } else { Kernel::Dot };
        let mut heap: BinaryHeap<ByDistance> = BinaryHeap::with_capacity(k + 1);
        let mut visit = |entry: usize, v: f32| {
            let distance = match metric {
                Metric::Cosine => cosine_distance(v, q_norm, norms[entry]),
                Metric::L2 => v.max(0.0).sqrt(),
                Metric::Dot => -v,
            };
            let hit = ByDistance(Hit { entry, distance });
            if heap.len() < k {
                heap.push(hit);
            } else if heap.peek().is_some_and(|worst| hit < *worst) {
                heap.pop();
                heap.push(hit);
            }
        };
        match self.vectors() {
            Vectors::F32(rows) => kernels::scan_f32(query, rows, self.dimension(), kernel, &keep, &mut visit),
            Vectors::F16(rows) => kernels::scan_f16(query, rows, self.dimension(), kernel, &keep, &mut visit),
        }
        let mut hits: Vec<Hit> = heap.into_iter().map(|h| h.0).collect();
        hits.sort_by_key(|h| ByDistance(*h));
        hits
    }
}
