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

/// The k nearest hits pushed so far.
struct TopK {
    k: usize,
    heap: BinaryHeap<ByDistance>,
}

impl TopK {
    fn new(k: usize) -> Self {
        Self { k, heap: BinaryHeap::with_capacity(k + 1) }
    }
    fn push(&mut self, hit: Hit) {
        // A distance that overflowed is no evidence of nearness: it never becomes a reference.
        if !hit.distance.is_finite() {
            return;
        }
        let hit = ByDistance(hit);
        if self.heap.len() < self.k {
            self.heap.push(hit);
        } else if self.heap.peek().is_some_and(|worst| hit < *worst) {
            self.heap.pop();
            self.heap.push(hit);
        }
    }
    fn into_sorted(self) -> Vec<Hit> {
        let mut hits: Vec<Hit> = self.heap.into_iter().map(|h| h.0).collect();
        hits.sort_by_key(|h| ByDistance(*h));
        hits
    }
}

impl Index {
    /// Whether entry `i` passes `filter`; `None` when the filter names an operation the index does not have.
    fn entry_filter<'f>(&'f self, filter: &SearchFilter<'_>) -> Option<impl Fn(usize) -> bool + 'f> {
        let op = match filter.operation {
            Some(name) => Some(self.meta().operations.iter().position(|o| o.name == name)? as u32),
            None => None,
        };
        let rate = filter.rate_hz;
        let (ops, rates) = (&self.entry_operation, &self.entry_rate);
        Some(move |i: usize| {
            op.is_none_or(|o| ops[i] == o) && rate.is_none_or(|r| crate::format::same_rate(rates[i], r))
        })
    }

    /// The time-aligned distance of a window's frame embeddings to entry `entry`'s: for each shift of at most
    /// `max_shift` frames either way, the mean distance over the frames both sequences have at that shift; the
    /// smallest over the shifts (a window that starts a frame late still matches). `None` when the entry has no
    /// frames or no shift overlaps.
    pub fn frames_distance(&self, query: &[Vec<f32>], entry: usize, metric: Metric, max_shift: usize) -> Option<f32> {
        self.frames_distance_aligned(query, entry, metric, FrameAlignment::Shift(max_shift))
    }

    /// [`Index::frames_distance`] under `alignment`: the best of the whole-window shifts, or dynamic time warping.
    pub fn frames_distance_aligned(
        &self,
        query: &[Vec<f32>],
        entry: usize,
        metric: Metric,
        alignment: FrameAlignment,
    ) -> Option<f32> {
        let dim = self.dimension();
        // f32 rows are used in place; f16 rows are widened once per entry, not once per shift.
        let widened: Vec<f32>;
        let flat: &[f32] = match self.frame_vectors(entry)? {
            Vectors::F32(v) => v,
            Vectors::F16(v) => {
                widened = v.iter().map(|h| h.to_f32()).collect();
                &widened
            }
        };
        let refs: Vec<&[f32]> = flat.chunks_exact(dim.max(1)).collect();
        let max_shift = match alignment {
            FrameAlignment::Shift(s) => s,
            FrameAlignment::Dtw => return dtw(query, &refs, metric),
        };
        let shift = max_shift as isize;
        let mut best: Option<f32> = None;
        for s in -shift..=shift {
            let (mut sum, mut n) = (0f64, 0usize);
            for (i, q) in query.iter().enumerate() {
                let j = i as isize + s;
                if j < 0 || j as usize >= refs.len() {
                    continue;
                }
                sum += metric.distance(q, refs[j as usize]) as f64;
                n += 1;
            }
            if n > 0 {
                let d = (sum / n as f64) as f32;
                best = Some(best.map_or(d, |b: f32| b.min(d)));
            }
        }
        best
    }

    /// The `k` entries whose frames are nearest to the window's `query` frames ([`Index::frames_distance`]) among
    /// those that pass `filter` and have frames, nearest first. Queries of the wrong dimension or with non-finite
    /// values find nothing.
    pub fn search_frames(
        &self,
        query: &[Vec<f32>],
        k: usize,
        metric: Metric,
        filter: &SearchFilter<'_>,
        max_shift: usize,
    ) -> Vec<Hit> {
        self.search_frames_aligned(query, k, metric, filter, FrameAlignment::Shift(max_shift))
    }

    /// [`Index::search_frames`] under `alignment`.
    pub fn search_frames_aligned(
        &self,
        query: &[Vec<f32>],
        k: usize,
        metric: Metric,
        filter: &SearchFilter<'_>,
        alignment: FrameAlignment,
    ) -> Vec<Hit> {
        let bad = |q: &Vec<f32>| q.len() != self.dimension() || q.iter().any(|v| !v.is_finite());
        if query.is_empty() || query.iter().any(bad) || k == 0 {
            return Vec::new();
        }
        let Some(keep) = self.entry_filter(filter) else { return Vec::new() };
        let mut top = TopK::new(k);
        for entry in (0..self.len()).filter(|&i| keep(i)) {
            if let Some(distance) = self.frames_distance_aligned(query, entry, metric, alignment) {
                top.push(Hit { entry, distance });
            }
        }
        top.into_sorted()
    }

    /// The `k` nearest entries to `query` that pass `filter`, nearest first; ties keep index order. A query of
    /// the wrong dimension, or one with non-finite values, finds nothing.
    pub fn search(&self, query: &[f32], k: usize, metric: Metric, filter: &SearchFilter<'_>) -> Vec<Hit> {
        if query.len() != self.dimension() || query.iter().any(|v| !v.is_finite()) || k == 0 {
            return Vec::new();
        }
        let Some(keep) = self.entry_filter(filter) else { return Vec::new() };
        let q_norm = kernels::dot(query, query).sqrt();
        if !q_norm.is_finite() {
            return Vec::new(); // finite elements whose squares overflow: every distance would be NaN or infinite
        }
        let norms = self.norms();
        let kernel = if metric == Metric::L2 { Kernel::L2Squared } else { Kernel::Dot };
        let mut top = TopK::new(k);
        let mut visit = |entry: usize, v: f32| {
            let distance = match metric {
                Metric::Cosine => cosine_distance(v, q_norm, norms[entry]),
                Metric::L2 => v.max(0.0).sqrt(),
                Metric::Dot => -v,
            };
            top.push(Hit { entry, distance });
        };
        match self.vectors() {
            Vectors::F32(rows) => kernels::scan_f32(query, rows, self.dimension(), kernel, &keep, &mut visit),
            Vectors::F16(rows) => kernels::scan_f16(query, rows, self.dimension(), kernel, &keep, &mut visit),
        }
        top.into_sorted()
    }
}

/// How a window's frames are set against a reference's in frame-by-frame retrieval.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameAlignment {
    /// The whole window moved by at most this many frames either way (a window that starts late); frame i meets
    /// frame i + s.
    Shift(usize),
    /// Dynamic time warping: each frame may meet any of the other's in order, so a pause or a slower motion is
    /// aligned away. The mean distance along the cheapest monotone path from first frames to last frames.
    Dtw,
}

/// The DTW distance of two frame sequences, Sakoe and Chiba's symmetric form: the cheapest monotone path from the
/// first frames to the last, a diagonal step costing its cell twice and a horizontal or vertical one once, over
/// n + m — so two equal sequences are 0 and the figure is a mean distance on the metric's scale. `None` if either is
/// empty.
fn dtw(query: &[Vec<f32>], refs: &[&[f32]], metric: Metric) -> Option<f32> {
    let (n, m) = (query.len(), refs.len());
    if n == 0 || m == 0 {
        return None;
    }
    let mut prev = vec![f64::INFINITY; m];
    let mut cur = vec![f64::INFINITY; m];
    for (i, q) in query.iter().enumerate() {
        for (j, r) in refs.iter().enumerate() {
            let c = metric.distance(q, r) as f64;
            cur[j] = match (i, j) {
                (0, 0) => 2.0 * c,
                (0, _) => cur[j - 1] + c,
                (_, 0) => prev[0] + c,
                _ => (prev[j - 1] + 2.0 * c).min(prev[j] + c).min(cur[j - 1] + c),
            };
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    Some((prev[m - 1] / (n + m) as f64) as f32)
}
