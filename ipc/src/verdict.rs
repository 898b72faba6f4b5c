//! The verdict service: a fixed header a client can read without parsing JSON, and a JSON body with the whole
//! verdict.
//!
//! A window can be published more than once: revision 1 is the retrieval-only verdict, published as soon as
//! retrieval is done; a later revision (the VLM refinement) replaces it for the same `window_id`.

use crate::fixed_str::FixedStr;
use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Bumped on any change of [`VerdictHeader`]'s layout or meaning; part of the iceoryx2 type name.
pub const VERDICT_LAYOUT_VERSION: u32 = 1;

/// Version of the JSON body's schema ([`Verdict::schema_version`]). Adding optional fields keeps it; removing or
/// retyping a field bumps it.
pub const VERDICT_SCHEMA_VERSION: u32 = 1;

/// Largest JSON body the verdict service carries. Bodies are ~1–4 KiB; the bound leaves room for long VLM reasons.
pub const MAX_VERDICT_BODY_BYTES: usize = 64 * 1024;

/// Status of one failure object, or of the whole operation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[repr(u32)]
pub enum Status {
    Normal = 0,
    Anomalous = 1,
    Unknown = 2,
}

impl Status {
    pub fn from_code(code: u32) -> Option<Self> {
        match code {
            0 => Some(Self::Normal),
            1 => Some(Self::Anomalous),
            2 => Some(Self::Unknown),
            _ => None,
        }
    }

    /// Parses the template's spelling (`normal`, `anomalous`, `unknown`, any case).
    pub fn parse(text: &str) -> Option<Self> {
        match text.trim().to_ascii_lowercase().as_str() {
            "normal" => Some(Self::Normal),
            "anomalous" => Some(Self::Anomalous),
            "unknown" => Some(Self::Unknown),
            _ => None,
        }
    }

    /// The template's and the JSON body's spelling.
    pub fn name(self) -> &'static str {
        match self {
            Self::Normal => "normal",
            Self::Anomalous => "anomalous",
            Self::Unknown => "unknown",
        }
    }
}

/// Which stage produced a verdict.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[repr(u32)]
pub enum Mode {
    /// The nearest labelled scenario's ground truth; no VLM involved.
    RetrievalOnly = 0,
    /// The VLM's answer, with the retrieved scenarios as context.
    Vlm = 1,
}

impl Mode {
    pub fn from_code(code: u32) -> Option<Self> {
        match code {
            0 => Some(Self::RetrievalOnly),
            1 => Some(Self::Vlm),
            _ => None,
        }
    }
}

/// [`VerdictHeader::flags`] bit: no later revision of this window will follow.
pub const VERDICT_FLAG_FINAL: u32 = 1;

/// [`VerdictHeader::flags`] bit: nothing in memory matched the window — its nearest reference lies beyond the
/// camera's open-set threshold ([`OpenSetCheck`]), so the retrieval names no scenario and every object is `unknown`.
/// A failure nobody has labelled yet looks like this.
pub const VERDICT_FLAG_UNMATCHED: u32 = 2;

/// Fixed header of a verdict sample; the payload is the UTF-8 JSON of [`Verdict`].
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("failrag::VerdictHeader/v1")]
#[repr(C)]
pub struct VerdictHeader {
    /// [`VERDICT_LAYOUT_VERSION`] of the writer.
    pub layout_version: u32,
    /// 1 = retrieval-only, 2.. = refinements of the same window.
    pub revision: u32,
    /// Per agent process, per camera, increasing.
    pub window_id: u64,
    /// Capture time of the window's first and last frame, ns since the Unix epoch.
    pub window_start_wall_ns: u64,
    pub window_end_wall_ns: u64,
    /// Distance of the nearest reference under the camera's metric (cosine distance: 0 = identical).
    pub nearest_distance: f32,
    /// [`Status`] code of the overall operation.
    pub overall_status: u32,
    /// [`Mode`] code.
    pub mode: u32,
    /// Bit set of `VERDICT_FLAG_*`. Unknown bits are reserved and must be ignored by readers.
    pub flags: u32,
    pub camera_id: FixedStr<32>,
    pub operation: FixedStr<32>,
    pub nearest_scenario: FixedStr<64>,
}

impl VerdictHeader {
    /// The header that summarises `verdict`. Names longer than their field are cut; the JSON body has them whole.
    pub fn summarise(verdict: &Verdict) -> Self {
        let nearest = verdict.references.first();
        Self {
            layout_version: VERDICT_LAYOUT_VERSION,
            revision: verdict.revision,
            window_id: verdict.window_id,
            window_start_wall_ns: verdict.window.start_wall_ns,
            window_end_wall_ns: verdict.window.end_wall_ns,
            nearest_distance: nearest.map(|r| r.distance).unwrap_or(f32::NAN),
            overall_status: verdict.overall_status as u32,
            mode: verdict.mode as u32,
            flags: if verdict.is_final { VERDICT_FLAG_FINAL } else { 0 }
                | if verdict.is_unmatched() { VERDICT_FLAG_UNMATCHED } else { 0 },
            camera_id: FixedStr::truncated(&verdict.camera),
            operation: FixedStr::truncated(&verdict.operation),
            nearest_scenario: FixedStr::truncated(nearest.map(|r| r.scenario.as_str()).unwrap_or("")),
        }
    }
}

/// One failure object's answer, as in the operation's JSON template.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectVerdict {
    pub status: Status,
    #[serde(default)]
    pub sub_failure: String,
    #[serde(default)]
    pub reason: String,
}

/// One retrieved index entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Reference {
    /// 0 = nearest.
    pub rank: u32,
    /// Position of the entry in the index file.
    pub entry: u32,
    pub operation: String,
    pub scenario: String,
    pub rate_hz: f32,
    pub instance: String,
    /// Under the metric named in [`IndexIdentity::metric`]; smaller is nearer.
    pub distance: f32,
}

/// When the window was captured.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct WindowSpan {
    pub start_wall_ns: u64,
    pub end_wall_ns: u64,
    pub first_sequence: u64,
    pub last_sequence: u64,
    pub frames: u32,
    pub rate_hz: f32,
}

/// Time spent per stage, in milliseconds. `total` runs from the last frame's capture to the publish call.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StageLatencies {
    pub compose_ms: f32,
    pub embed_ms: f32,
    pub retrieve_ms: f32,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vlm_ms: Option<f32>,
    pub total_ms: f32,
}

/// Which embedding model produced the query. The contract's own type, versioned with the verdict body (the agent
/// fills it from the index's record of the model, which has its own versioning rules).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelIdentity {
    /// File name of the model, for people.
    pub name: String,
    /// SHA-256 of the model file, lowercase hex.
    pub sha256: String,
    /// Square input side the model expects (224 for ViT-B/32).
    pub input_size: u32,
    pub embedding_dim: u32,
}

/// Which index answered.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct IndexIdentity {
    pub path: String,
    /// CRC-32 of the index's vector section, as hex; changes whenever the content does.
    pub content_id: String,
    pub entries: u32,
    pub metric: String,
}

/// What became of a window's VLM stage, as recorded in its verdicts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VlmState {
    /// A VLM call will follow (revision 1 only).
    Pending,
    /// The VLM answered with a valid filled template: the verdict is the VLM's (mode `vlm`).
    Answered,
    /// No VLM is configured for this camera.
    Disabled,
    /// The call did not finish before the window's deadline, or the host stopped sending.
    Timeout,
    /// The host refused the request (4xx, a model without vision, a token it does not accept).
    Refused,
    /// The answer did not fill the template, also after one repair request.
    InvalidAnswer,
    /// The host failed the request (5xx, busy, an error line in the stream, a dropped connection).
    ServerError,
    /// The host could not be reached.
    Unreachable,
    /// The circuit breaker is open: the host failed repeatedly and is being probed with backoff; no call was made.
    CircuitOpen,
    /// A newer window took this one's place in the VLM queue before its call started.
    Superseded,
}

impl VlmState {
    pub fn name(self) -> &'static str {
        match self {
            Self::Pending => "pending",
            Self::Answered => "answered",
            Self::Disabled => "disabled",
            Self::Timeout => "timeout",
            Self::Refused => "refused",
            Self::InvalidAnswer => "invalid_answer",
            Self::ServerError => "server_error",
            Self::Unreachable => "unreachable",
            Self::CircuitOpen => "circuit_open",
            Self::Superseded => "superseded",
        }
    }
}

/// The VLM stage's record for one window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VlmOutcome {
    pub state: VlmState,
    /// Why, in words (the validation error, the HTTP status and message, the timeout that fired).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub detail: String,
    /// The VLM model asked, as named on the host.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub model: String,
    /// Whether the retrieved references were sent as context (VLM-RAG) or not (plain VLM).
    #[serde(default)]
    pub with_context: bool,
    /// Chat requests made for this window (1, or 2 after a repair request).
    #[serde(default)]
    pub requests: u32,
}

/// How the retrieval-only answer was chosen: a vote over the top-k references.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RetrievalVote {
    /// Scenario that won the vote (its ground truth is the answer), empty when nothing was retrieved.
    pub winner: String,
    /// References among the top-k that voted for the winner.
    pub votes: u32,
    /// The best other scenario among the top-k, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub runner_up: Option<String>,
    /// Distance of the runner-up's nearest reference minus the winner's nearest (≥ 0 means the winner is nearer). With
    /// no runner-up in the top-k, the k-th distance minus the winner's: a lower bound.
    pub margin: f32,
    /// Failure objects set to `unknown` because winner and runner-up disagree on them within the configured margin.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub contested: Vec<String>,
    /// How the window was compared with the references: `composite` (the tiled image), `frames` (frame by frame) or
    /// `both`. Absent in verdicts of earlier agents, which meant `composite`.
    #[serde(default = "composite_mode")]
    pub mode: String,
    /// The open-set check, when the camera has a threshold (`[[operation.<name>.open_set]]`); absent otherwise and in
    /// verdicts of earlier agents.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub open_set: Option<OpenSetCheck>,
}

/// Whether anything in memory is near enough to the window to name it: the nearest reference's distance against the
/// threshold `failrag-agent eval --leave-out-scenario` calibrated from the references (the farthest any reference
/// lies from the nearest other one of its own scenario).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OpenSetCheck {
    /// False when the nearest reference is farther than `max_distance` (or nothing was retrieved): the window is
    /// unlike anything labelled, every object is `unknown` with sub-failure `unmatched`, and the header carries
    /// [`VERDICT_FLAG_UNMATCHED`].
    pub matched: bool,
    /// The threshold, in the metric's units.
    pub max_distance: f32,
    /// The nearest reference's distance; absent when nothing was retrieved.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nearest_distance: Option<f32>,
    /// The nearest reference's scenario, named even when it did not match (empty when nothing was retrieved).
    pub nearest_scenario: String,
}

fn composite_mode() -> String {
    "composite".into()
}

/// The whole verdict: the JSON body of a verdict sample, and what `failrag-agent watch` prints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Verdict {
    pub schema_version: u32,
    pub window_id: u64,
    pub camera: String,
    pub operation: String,
    pub revision: u32,
    pub mode: Mode,
    pub overall_status: Status,
    /// Per failure object of the operation's template (`robot_arm`, `payload`, …, `overall_operation`).
    pub objects: BTreeMap<String, ObjectVerdict>,
    /// The top-k references, nearest first.
    pub references: Vec<Reference>,
    pub window: WindowSpan,
    pub latency: StageLatencies,
    pub model: ModelIdentity,
    pub index: IndexIdentity,
    /// No later revision of this window will follow (also [`VERDICT_FLAG_FINAL`] in the header).
    #[serde(rename = "final", default)]
    pub is_final: bool,
    /// The retrieval vote behind the retrieval-only answer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub retrieval: Option<RetrievalVote>,
    /// The VLM stage's record (`disabled` when no VLM is configured); absent from bodies of older agents.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vlm: Option<VlmOutcome>,
}

/// Why a received verdict sample could not be read.
#[derive(Debug, thiserror::Error)]
pub enum VerdictDecodeError {
    #[error("verdict layout version {found}, this client reads {VERDICT_LAYOUT_VERSION}")]
    LayoutVersion { found: u32 },
    #[error("verdict body is not a valid verdict JSON: {0}")]
    Body(#[from] serde_json::Error),
    #[error("verdict body schema version {found}, this client reads {VERDICT_SCHEMA_VERSION}")]
    SchemaVersion { found: u32 },
}

/// Why a verdict has no body: it cannot be serialised, or is too long even with its free text cut to nothing.
#[derive(Debug, thiserror::Error)]
pub enum VerdictBodyError {
    #[error("verdict body: {0}")]
    Json(#[from] serde_json::Error),
    #[error("verdict body of {bytes} bytes exceeds {MAX_VERDICT_BODY_BYTES} even without its free text")]
    TooLong { bytes: usize },
}

impl Verdict {
    /// True when the open-set check found nothing in memory near the window ([`OpenSetCheck::matched`] false).
    pub fn is_unmatched(&self) -> bool {
        self.retrieval.as_ref().and_then(|r| r.open_set.as_ref()).is_some_and(|o| !o.matched)
    }

    /// The JSON body, within [`MAX_VERDICT_BODY_BYTES`]. Free text that would make it longer — the VLM's reasons and
    /// sub-failures, the VLM stage's detail (an error body), instance names — is cut to a shrinking length per field,
    /// at a character boundary and marked with `…`, until the body fits: a verdict is never lost to its words. Errs
    /// only if the body does not fit with every such text cut to nothing (the names of the configuration itself are
    /// too long), which [`Self::FREE_TEXT_LIMITS`] makes unreachable for any template that fits a body at all.
    pub fn to_body(&self) -> Result<Vec<u8>, VerdictBodyError> {
        let body = serde_json::to_vec(self)?;
        if body.len() <= MAX_VERDICT_BODY_BYTES {
            return Ok(body);
        }
        let whole = body.len();
        for limit in Self::FREE_TEXT_LIMITS {
            let mut cut = self.clone();
            cut.cut_free_text(limit);
            let body = serde_json::to_vec(&cut)?;
            if body.len() <= MAX_VERDICT_BODY_BYTES {
                return Ok(body);
            }
        }
        Err(VerdictBodyError::TooLong { bytes: whole })
    }

    /// Byte lengths each free-text field is cut to, in turn, until the body fits.
    pub const FREE_TEXT_LIMITS: [usize; 7] = [4096, 1024, 256, 64, 16, 1, 0];

    fn cut_free_text(&mut self, limit: usize) {
        for object in self.objects.values_mut() {
            cut_text(&mut object.reason, limit);
            cut_text(&mut object.sub_failure, limit);
        }
        if let Some(vlm) = &mut self.vlm {
            cut_text(&mut vlm.detail, limit);
        }
        for r in &mut self.references {
            cut_text(&mut r.instance, limit);
        }
    }

    /// Reads a received sample, checking the header's layout and the body's schema versions.
    pub fn decode(header: &VerdictHeader, body: &[u8]) -> Result<Self, VerdictDecodeError> {
        if header.layout_version != VERDICT_LAYOUT_VERSION {
            return Err(VerdictDecodeError::LayoutVersion { found: header.layout_version });
        }
        let verdict: Verdict = serde_json::from_slice(body)?;
        if verdict.schema_version != VERDICT_SCHEMA_VERSION {
            return Err(VerdictDecodeError::SchemaVersion { found: verdict.schema_version });
        }
        Ok(verdict)
    }
}

/// Cuts `text` to at most `limit` bytes at a character boundary, ending it with `…` when anything was cut.
fn cut_text(text: &mut String, limit: usize) {
    if text.len() <= limit {
        return;
    }
    let mut end = limit.saturating_sub('…'.len_utf8());
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    text.truncate(end);
    if limit >= '…'.len_utf8() {
        text.push('…');
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn sample() -> Verdict {
        let mut objects = BTreeMap::new();
        objects.insert(
            "payload".to_string(),
            ObjectVerdict { status: Status::Anomalous, sub_failure: "dropped".into(), reason: "box fell".into() },
        );
        Verdict {
            schema_version: VERDICT_SCHEMA_VERSION,
            window_id: 3,
            camera: "cell1".into(),
            operation: "pick_place".into(),
            revision: 1,
            mode: Mode::RetrievalOnly,
            overall_status: Status::Anomalous,
            objects,
            references: vec![Reference {
                rank: 0,
                entry: 4,
                operation: "pick_place".into(),
                scenario: "box_dropped".into(),
                rate_hz: 2.0,
                instance: "i1".into(),
                distance: 0.01,
            }],
            window: WindowSpan {
                start_wall_ns: 10,
                end_wall_ns: 20,
                first_sequence: 1,
                last_sequence: 8,
                frames: 8,
                rate_hz: 2.0,
            },
            latency: StageLatencies::default(),
            model: ModelIdentity { name: "m".into(), sha256: "00".into(), input_size: 224, embedding_dim: 32 },
            index: IndexIdentity {
                path: "x.fidx".into(),
                content_id: "abcd".into(),
                entries: 6,
                metric: "cosine".into(),
            },
            is_final: true,
            retrieval: Some(RetrievalVote {
                winner: "box_dropped".into(),
                votes: 1,
                runner_up: None,
                margin: 0.0,
                contested: vec![],
                mode: "frames".into(),
                open_set: None,
            }),
            vlm: Some(VlmOutcome {
                state: VlmState::Timeout,
                detail: "no first byte".into(),
                model: "qwen2.5vl:7b".into(),
                with_context: true,
                requests: 1,
            }),
        }
    }

    #[test]
    fn header_summarises_body() {
        let v = sample();
        let h = VerdictHeader::summarise(&v);
        assert_eq!(h.window_id, 3);
        assert_eq!(h.nearest_scenario.as_str(), Some("box_dropped"));
        assert_eq!(Status::from_code(h.overall_status), Some(Status::Anomalous));
        assert_eq!(Mode::from_code(h.mode), Some(Mode::RetrievalOnly));
        assert_eq!(h.flags & VERDICT_FLAG_FINAL, VERDICT_FLAG_FINAL);
        assert_eq!(h.flags & VERDICT_FLAG_UNMATCHED, 0, "no open-set check, nothing unmatched");
        let body = v.to_body().expect("small");
        assert_eq!(Verdict::decode(&h, &body).expect("decodes"), v);
        assert!(!String::from_utf8_lossy(&body).contains("open_set"), "absent when the camera has no threshold");
    }

    #[test]
    fn an_unmatched_window_says_so_in_the_header_and_the_body() {
        let mut v = sample();
        let check = |matched: bool| OpenSetCheck {
            matched,
            max_distance: 0.2,
            nearest_distance: Some(0.31),
            nearest_scenario: "box_dropped".into(),
        };
        v.retrieval.as_mut().expect("vote").open_set = Some(check(false));
        let h = VerdictHeader::summarise(&v);
        assert_eq!(h.flags, VERDICT_FLAG_FINAL | VERDICT_FLAG_UNMATCHED);
        let body = v.to_body().expect("small");
        let json: serde_json::Value = serde_json::from_slice(&body).expect("json");
        assert_eq!(json["retrieval"]["open_set"]["matched"], false);
        assert_eq!(json["retrieval"]["open_set"]["nearest_scenario"], "box_dropped");
        assert_eq!(Verdict::decode(&h, &body).expect("decodes"), v);
        v.retrieval.as_mut().expect("vote").open_set = Some(check(true));
        assert_eq!(VerdictHeader::summarise(&v).flags, VERDICT_FLAG_FINAL);
    }

    #[test]
    fn decode_refuses_other_versions_and_garbage() {
        let v = sample();
        let mut h = VerdictHeader::summarise(&v);
        let body = v.to_body().expect("small");
        h.layout_version = 2;
        assert!(matches!(Verdict::decode(&h, &body), Err(VerdictDecodeError::LayoutVersion { found: 2 })));
        h.layout_version = VERDICT_LAYOUT_VERSION;
        assert!(matches!(Verdict::decode(&h, b"{not json"), Err(VerdictDecodeError::Body(_))));
        let mut newer = v.clone();
        newer.schema_version = 9;
        let body = serde_json::to_vec(&newer).expect("serialises");
        assert!(matches!(Verdict::decode(&h, &body), Err(VerdictDecodeError::SchemaVersion { found: 9 })));
    }

    /// A VLM that writes 100 KB of reasons, an error body of 60 KB: the body still fits, each text cut at a
    /// character boundary (multi-byte characters throughout), everything else whole.
    #[test]
    fn overlong_free_text_is_cut_to_fit_the_body_never_lost() {
        let mut v = sample();
        let long: String = "é✓".repeat(20_000);
        for o in v.objects.values_mut() {
            o.reason = long.clone();
            o.sub_failure = long.clone();
        }
        if let Some(vlm) = &mut v.vlm {
            vlm.detail = "ü".repeat(30_000);
        }
        assert!(serde_json::to_vec(&v).expect("json").len() > MAX_VERDICT_BODY_BYTES);
        let body = v.to_body().expect("fits after cutting");
        assert!(body.len() <= MAX_VERDICT_BODY_BYTES, "{} bytes", body.len());
        let h = VerdictHeader::summarise(&v);
        let back = Verdict::decode(&h, &body).expect("decodes");
        for (name, o) in &back.objects {
            assert!(o.reason.ends_with('…'), "{name}: cut and marked");
            assert!(long.starts_with(o.reason.trim_end_matches('…')), "{name}: a prefix of the original");
            assert!(o.reason.len() <= Verdict::FREE_TEXT_LIMITS[0]);
        }
        assert!(back.vlm.as_ref().expect("vlm").detail.ends_with('…'));
        // Nothing but the free text changed.
        assert_eq!((back.window_id, back.revision, back.is_final), (v.window_id, v.revision, v.is_final));
        assert_eq!(back.overall_status, v.overall_status);
        assert_eq!(back.objects.keys().collect::<Vec<_>>(), v.objects.keys().collect::<Vec<_>>());
        assert_eq!(back.references.len(), v.references.len());

        // Many objects with long texts: the cut goes further, down to what fits.
        let mut many = sample();
        let template = many.objects.values().next().cloned().expect("an object");
        for i in 0..200 {
            let mut o = template.clone();
            o.reason = "x".repeat(5000);
            many.objects.insert(format!("object_{i:03}"), o);
        }
        let body = many.to_body().expect("fits");
        assert!(body.len() <= MAX_VERDICT_BODY_BYTES);
        let back = Verdict::decode(&VerdictHeader::summarise(&many), &body).expect("decodes");
        assert_eq!(back.objects.len(), many.objects.len());

        // A body whose configured names alone are too long is the one error left.
        let mut names = sample();
        names.camera = "c".repeat(MAX_VERDICT_BODY_BYTES);
        let error = names.to_body().expect_err("cannot fit");
        assert!(matches!(error, VerdictBodyError::TooLong { .. }));
        assert!(error.to_string().contains("even without its free text"), "{error}");
    }

    #[test]
    fn cutting_keeps_character_boundaries() {
        for limit in 0..12 {
            let mut t = "aé✓𝄞b".repeat(3);
            cut_text(&mut t, limit);
            assert!(t.len() <= limit, "limit {limit}: {t:?} is {} bytes", t.len());
        }
        let mut short = "ok".to_string();
        cut_text(&mut short, 2);
        assert_eq!(short, "ok");
    }

    #[test]
    fn status_spellings() {
        assert_eq!(Status::parse(" Anomalous "), Some(Status::Anomalous));
        assert_eq!(Status::parse("broken"), None);
        for s in [Status::Normal, Status::Anomalous, Status::Unknown] {
            assert_eq!(Status::parse(s.name()), Some(s));
            assert_eq!(serde_json::to_value(s).expect("json"), s.name());
        }
        assert_eq!(serde_json::to_string(&Status::Unknown).expect("serialises"), "\"unknown\"");
        assert_eq!(serde_json::to_string(&Mode::RetrievalOnly).expect("serialises"), "\"retrieval_only\"");
    }

    #[test]
    fn layout_is_stable() {
        assert_eq!(std::mem::size_of::<VerdictHeader>(), 176);
        assert_eq!(std::mem::offset_of!(VerdictHeader, nearest_distance), 32);
        assert_eq!(std::mem::offset_of!(VerdictHeader, camera_id), 48);
        assert_eq!(std::mem::offset_of!(VerdictHeader, nearest_scenario), 112);
    }
}
