//! The IPC contract of the Fail-RAG edge agent, defined once.
//!
//! The camera bridge (producer of frames), the agent (consumer of frames, producer of verdicts) and every verdict
//! client depend on this crate and on nothing heavier: it links iceoryx2 and serde, never tract.
//!
//! Per camera there are two iceoryx2 publish-subscribe services, each paired with an event service of the same name
//! so that subscribers block instead of polling:
//!
//! | service                        | header          | payload                         | event id              |
//! |--------------------------------|-----------------|---------------------------------|-----------------------|
//! | `failrag/<camera>/frames`      | [`FrameHeader`] | `[u8]` pixels (`stride*height`) | [`event::FRAME`]      |
//! | `failrag/<camera>/verdicts`    | [`VerdictHeader`] | `[u8]` UTF-8 JSON [`Verdict`] | [`event::VERDICT`]    |
//!
//! Every iceoryx2 limit is set explicitly in [`limits`]; the shared-memory cost is computed from them
//! ([`limits::frame_segment_bytes`]) so a process can log its budget at start.

pub mod camera_source;
pub mod clock;
pub mod fixed_str;
pub mod frame;
pub mod limits;
pub mod names;
pub mod services;
pub mod verdict;

pub use fixed_str::FixedStr;
pub use frame::{FrameError, FrameGeometry, FrameHeader, PixelFormat};
pub use verdict::{
    IndexIdentity, Mode, ModelIdentity, ObjectVerdict, OpenSetCheck, Reference, RetrievalVote, StageLatencies, Status,
    Verdict, VerdictHeader, VlmOutcome, VlmState, WindowSpan, VERDICT_FLAG_FINAL, VERDICT_FLAG_UNMATCHED,
};

/// Event ids sent on the event service that shares a name with each publish-subscribe service.
pub mod event {
    /// A frame was published on `failrag/<camera>/frames`.
    pub const FRAME: usize = 1;
    /// A verdict was published on `failrag/<camera>/verdicts`.
    pub const VERDICT: usize = 2;
}
