//! Exact top-k search over an [`Index`], with the paper's three metrics.

use crate::reader::Index;
use std::cmp::Ordering;

/// How query and entry are compared. Every metric is turned into a distance (smaller is nearer) so results sort
/// the same way whatever the metric.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Metric {
    /// `1 - cos(q, e)`.
    Cosine,
    /// Euclidean distance `|q - e|`.
    L2,
    /// Negated dot product `-(q · e)`.
    Dot,
}

impl Metric {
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

    /// Distance between `q` (with precomputed norm `q_norm`) and `e`.
    pub fn distance(self, q: &[f32], q_norm: f32, e: &[f32]) -> f32 {
        match self {
            Self::Cosine => {
                let (dot, e_norm2) = q.iter().zip(e).fold((0.0f32, 0.0f32), |(d, n), (a, b)| (d + a * b, n + b * b));
                let denom = q_norm * e_norm2.sqrt();
                if denom > 0.0 { 1.0 - dot / denom } else { 1.0 }
            }
            Self::L2 => q.iter().zip(e).map(|(a, b)| (a - b) * (a - b)).sum::<f32>().sqrt(),
            Self::Dot => -q.iter().zip(e).map(|(a, b)| a * b).sum::<f32>(),
        }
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

impl Index {
    /// The `k` nearest entries to `query` that pass `filter`, nearest first; ties keep index order. A query of
    /// the wrong dimension, or one with non-finite values, finds nothing.
    pub fn search(&self, query: &[f32], k: usize, metric: Metric, filter: &SearchFilter<'_>) -> Vec<Hit> {
        if query.len() != self.dimension() || query.iter().any(|v| !v.is_finite()) || k == 0 {
            return Vec::new();
        }
        let q_norm = query.iter().map(|v| v * v).sum::<f32>().sqrt();
        let entries = &self.meta().entries;
        let mut hits: Vec<Hit> = self
            .vectors()
            .chunks_exact(self.dimension())
            .enumerate()
            .filter(|(i, _)| {
                let rec = &entries[*i];
                filter.operation.is_none_or(|op| rec.operation == op)
                    && filter.rate_hz.is_none_or(|r| (rec.rate_hz - r).abs() <= 1e-4 * r.abs().max(1.0))
            })
            .map(|(entry, e)| Hit { entry, distance: metric.distance(query, q_norm, e) })
            .collect();
        hits.sort_by(|a, b| a.distance.partial_cmp(&b.distance).unwrap_or(Ordering::Equal).then(a.entry.cmp(&b.entry)));
        hits.truncate(k);
        hits
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn index() -> (tempfile::TempDir, Index) {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("a.fidx");
        crate::reader::tests::small_writer().write(&p).expect("write");
        let idx = Index::open(&p).expect("open");
        (dir, idx)
    }

    #[test]
    fn nearest_first_for_every_metric() {
        let (_d, idx) = index();
        let q = [0.1, 0.9, 0.05, 0.0];
        for m in [Metric::Cosine, Metric::L2, Metric::Dot] {
            let hits = idx.search(&q, 2, m, &SearchFilter::default());
            assert_eq!(hits.len(), 2);
            assert_eq!(hits[0].entry, 1, "{m:?}");
            assert_eq!(hits[1].entry, 0, "{m:?}");
            assert!(hits[0].distance <= hits[1].distance);
        }
    }

    #[test]
    fn filters_and_bad_queries() {
        let (_d, idx) = index();
        let q = [1.0, 0.0, 0.0, 0.0];
        let none = SearchFilter { operation: Some("other"), rate_hz: None };
        assert!(idx.search(&q, 3, Metric::Cosine, &none).is_empty());
        let wrong_rate = SearchFilter { operation: Some("pick"), rate_hz: Some(1.0) };
        assert!(idx.search(&q, 3, Metric::Cosine, &wrong_rate).is_empty());
        let right = SearchFilter { operation: Some("pick"), rate_hz: Some(2.0) };
        assert_eq!(idx.search(&q, 3, Metric::Cosine, &right).len(), 3);
        assert!(idx.search(&[1.0, 0.0], 3, Metric::Cosine, &right).is_empty());
        assert!(idx.search(&[f32::NAN, 0.0, 0.0, 0.0], 3, Metric::Cosine, &right).is_empty());
        let exact = idx.search(&q, 1, Metric::Cosine, &right);
        assert!(exact[0].distance.abs() < 1e-6);
    }
}
