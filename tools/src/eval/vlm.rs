//! `eval --vlm`: plain VLM against VLM-RAG on the held-out instances (the paper's Fig. 5).
//!
//! Each held-out window is asked twice, directly and without real-time pacing, through the agent's own Ollama client
//! and prompt: once with no context (plain VLM) and once with its top-k references by cosine distance (VLM-RAG),
//! thumbnail and ground truth each. Answers are validated against the operation's template; a failed request or an
//! invalid answer counts as wrong for every object and is listed. Answers are cached per request body in
//! `OUT/cache/vlm.jsonl`, so a rerun or a resume asks nothing twice.

use crate::dataset::{instance_image, Dataset};
use crate::eval::{templates, Accuracy, EvalRun, JsonlCache};
use anyhow::{Context, Result};
use failrag_index::{Index, Metric};
use failrag_method::files::{encode_jpeg, thumbnail_jpeg};
use failrag_method::retrieve::retrieve;
use failrag_vlm::backend::{ChatRequest, Generation, VlmBackend};
use failrag_vlm::prompt::{self, ReferenceExample, WindowDescription};
use serde::Serialize;
use sha2::{Digest, Sha256};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::time::{Duration, Instant};

/// The context window of every evaluation chat (a few references and their thumbnails fit).
pub const EVAL_CONTEXT_TOKENS: u32 = 8192;

/// The VLM to compare with.
pub struct VlmEval {
    pub backend: std::sync::Arc<dyn VlmBackend>,
    pub model: String,
    /// References sent to VLM-RAG.
    pub k: usize,
    /// For one answer.
    pub timeout: Duration,
    /// Temperature, answer cap and seed (the live `[vlm]` settings under `eval --config`).
    pub generation: Generation,
    /// The context of every chat (Ollama's `num_ctx`; [`EVAL_CONTEXT_TOKENS`] unless a config sets one).
    pub context_tokens: u32,
}

/// Per failure object, the accuracy of one mode.
#[derive(Debug, Clone, Serialize)]
pub struct ModeScores {
    pub status: BTreeMap<String, Accuracy>,
    pub sub_failure: BTreeMap<String, Accuracy>,
    /// Mean of the objects' status accuracies.
    pub status_mean: f64,
}

/// One operation's comparison.
#[derive(Debug, Clone, Serialize)]
pub struct VlmComparison {
    pub operation: String,
    pub plain: ModeScores,
    pub rag: ModeScores,
    /// VLM-RAG's mean status accuracy minus plain VLM's, in percentage points.
    pub difference_pp: f64,
}

/// A request that gave no valid answer (it counts as wrong).
#[derive(Debug, Clone, Serialize)]
pub struct VlmFailure {
    pub instance: String,
    pub mode: &'static str,
    pub error: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct VlmSummary {
    pub model: String,
    pub k: usize,
    pub operations: Vec<VlmComparison>,
    pub failures: Vec<VlmFailure>,
    pub asked: usize,
    pub from_cache: usize,
}

/// Per failure object: ((status hits, n), (sub-failure hits, n)).
type Tally = BTreeMap<String, ((usize, usize), (usize, usize))>;

fn mode_scores(hits: &Tally) -> ModeScores {
    let status: BTreeMap<String, Accuracy> =
        hits.iter().map(|(o, ((h, n), _))| (o.clone(), Accuracy::of(*h, *n))).collect();
    let sub_failure = hits.iter().map(|(o, (_, (h, n)))| (o.clone(), Accuracy::of(*h, *n))).collect();
    let status_mean =
        if status.is_empty() { 0.0 } else { status.values().map(|a| a.accuracy).sum::<f64>() / status.len() as f64 };
    ModeScores { status, sub_failure, status_mean }
}

/// Asks the VLM about every held-out instance of `run`, in both modes; `progress(done, total)` after each request.
pub fn compare(
    dataset: &Dataset,
    run: &EvalRun,
    vlm: &VlmEval,
    out: &Path,
    mut progress: impl FnMut(usize, usize),
) -> Result<VlmSummary> {
    let index_path = out.join("cache/references.fidx");
    let index = Index::open(&index_path).with_context(|| format!("opening {}", index_path.display()))?;
    // The answer's text, or why there is none.
    let mut cache: JsonlCache<Result<String, String>> = JsonlCache::open(out.join("cache/vlm.jsonl"), |_| true)?;
    let templates = templates(dataset)?;
    let generation = vlm.generation.clone();
    let mut tally: BTreeMap<(String, &'static str), Tally> = BTreeMap::new();
    let (mut failures, mut asked, mut from_cache) = (Vec::new(), 0, 0);
    let held: Vec<_> = run.windows.iter().filter(|w| !w.is_reference).collect();
    let total = held.len() * 2;
    let mut done = 0;
    // A reference's thumbnail, made once however many held-out windows it serves.
    let mut thumbnails: HashMap<u32, Vec<u8>> = HashMap::new();
    for w in held {
        let (record, vector) = (&w.record, &w.vector);
        let template = templates.get(record.operation.as_str()).context("instance of an unknown operation")?;
        let truth = template.parse_ground_truth(&record.ground_truth_json)?;
        let inst = &dataset.instances[w.instance];
        let settings = dataset.composition_of(record)?;
        let image = instance_image(inst, settings)?;
        let jpeg = encode_jpeg(&image, 85)?;
        let refs = retrieve(&index, vector, &record.operation, record.rate_hz, vlm.k, Metric::Cosine);
        let mut examples = Vec::new();
        for r in &refs {
            let rec = &index.records()[r.entry as usize];
            let thumb = match thumbnails.get(&r.entry) {
                Some(t) => t.clone(),
                None => {
                    let n = *run.reference_instances.get(r.entry as usize).context("reference outside the index")?;
                    let t = thumbnail_jpeg(&instance_image(&dataset.instances[n], settings)?)?;
                    thumbnails.insert(r.entry, t.clone());
                    t
                }
            };
            examples.push(ReferenceExample {
                scenario: r.scenario.clone(),
                distance: r.distance,
                ground_truth_json: rec.ground_truth_json.clone(),
                thumbnail: Some(thumb),
            });
        }
        let window = WindowDescription {
            camera: "eval",
            operation: &record.operation,
            frames: settings.frames_per_window as usize,
            columns: settings.columns,
            rows: settings.rows,
            rate_hz: record.rate_hz,
            // eval compares plain VLM with VLM-RAG on known scenarios; the open-set note is the live agent's.
            unmatched: None,
        };
        for (mode, context) in [("plain", &[][..]), ("rag", &examples[..])] {
            let messages = prompt::messages("", template, &window, jpeg.clone(), context);
            let schema = template.json_schema();
            let request = ChatRequest {
                model: &vlm.model,
                messages: &messages,
                schema: &schema,
                generation: &generation,
                context_tokens: vlm.context_tokens,
            };
            let body = vlm.backend.chat_body(&request);
            let key: String = Sha256::digest(&body).iter().map(|b| format!("{b:02x}")).collect();
            let answer = match cache.get(&key) {
                Some(a) => {
                    from_cache += 1;
                    a.clone()
                }
                None => {
                    asked += 1;
                    let a = vlm
                        .backend
                        .chat_stream(&body, Instant::now() + vlm.timeout, &|_| {})
                        .map(|a| a.content)
                        .map_err(|e| e.to_string());
                    cache.store(key, a.clone())?;
                    a
                }
            };
            let objects = answer.and_then(|text| template.validate(&text).map_err(|e| e.to_string()));
            let name = format!("{}/{}/{}hz/{}", record.operation, record.scenario, record.rate_hz, record.instance);
            if let Err(e) = &objects {
                failures.push(VlmFailure { instance: name, mode, error: e.clone() });
            }
            let t = tally.entry((record.operation.clone(), mode)).or_default();
            for (object, want) in &truth {
                let got = objects.as_ref().ok().and_then(|o| o.get(object));
                let e = t.entry(object.clone()).or_default();
                e.0 .1 += 1;
                e.1 .1 += 1;
                if let Some(g) = got {
                    e.0 .0 += usize::from(g.status == want.status);
                    e.1 .0 += usize::from(g.sub_failure == want.sub_failure);
                }
            }
            done += 1;
            progress(done, total);
        }
    }
    let mut operations = Vec::new();
    let ops: std::collections::BTreeSet<String> = tally.keys().map(|k| k.0.clone()).collect();
    for op in ops {
        let empty = Tally::new();
        let plain = mode_scores(tally.get(&(op.clone(), "plain")).unwrap_or(&empty));
        let rag = mode_scores(tally.get(&(op.clone(), "rag")).unwrap_or(&empty));
        let difference_pp = 100.0 * (rag.status_mean - plain.status_mean);
        operations.push(VlmComparison { operation: op, plain, rag, difference_pp });
    }
    let summary = VlmSummary { model: vlm.model.clone(), k: vlm.k, operations, failures, asked, from_cache };
    std::fs::write(out.join("vlm.json"), serde_json::to_vec_pretty(&summary)?)?;
    Ok(summary)
}
