//! Every iceoryx2 limit of the two services, set explicitly. iceoryx2 preallocates each publisher's data segment for
//! the worst case, `max_subscribers × (buffer + borrowed) + history + loans` samples; the defaults (8 subscribers,
//! buffer 2, borrowed 2, history 0, loans 2 = 34 samples) would take ~211 MB per 1080p camera.

/// Frame service: one bridge per camera.
pub const FRAME_MAX_PUBLISHERS: usize = 1;
/// Frame service: the agent plus one diagnostic tap.
pub const FRAME_MAX_SUBSCRIBERS: usize = 2;
/// Frames queued per subscriber. With safe overflow the bridge overwrites the oldest and never blocks, so a slow agent
/// loses the oldest frames, never the newest.
pub const FRAME_SUBSCRIBER_BUFFER: usize = 2;
/// Frames a subscriber may hold at once: the agent copies each kept frame out at once and releases it.
pub const FRAME_SUBSCRIBER_BORROWED: usize = 1;
/// Late subscribers get no old frames: a stale frame would corrupt the view planner's timing.
pub const FRAME_HISTORY: usize = 0;
/// The bridge fills one frame at a time.
pub const FRAME_PUBLISHER_LOANS: usize = 1;
/// Bridge, agent, diagnostic tap, and one spare for a restarting process whose dead node is not cleaned up yet.
pub const FRAME_MAX_NODES: usize = 4;

/// Verdict service: one agent per camera.
pub const VERDICT_MAX_PUBLISHERS: usize = 1;
/// Local verdict clients (watchers, PLC gateways, dashboards).
pub const VERDICT_MAX_SUBSCRIBERS: usize = 8;
/// Verdicts queued per client; verdicts are small and a client may be slow for a while.
pub const VERDICT_SUBSCRIBER_BUFFER: usize = 16;
pub const VERDICT_SUBSCRIBER_BORROWED: usize = 2;
/// The last verdicts, for a client that connects late and asks for them.
pub const VERDICT_HISTORY: usize = 4;
pub const VERDICT_PUBLISHER_LOANS: usize = 2;
pub const VERDICT_MAX_NODES: usize = 12;

/// Event services: one notifier per pub-sub publisher, listeners as many as subscribers.
pub const EVENT_MAX_NOTIFIERS: usize = 2;
pub const EVENT_MAX_LISTENERS: usize = 9;
pub const EVENT_ID_MAX_VALUE: usize = 8;

/// Samples preallocated in one frame publisher's data segment.
pub const fn frame_segment_samples() -> usize {
    FRAME_MAX_SUBSCRIBERS * (FRAME_SUBSCRIBER_BUFFER + FRAME_SUBSCRIBER_BORROWED)
        + FRAME_HISTORY
        + FRAME_PUBLISHER_LOANS
}

/// Bytes of shared memory one frame publisher needs for frames of `frame_bytes` (payload only; iceoryx2 adds a
/// small per-sample header and management data on top).
pub const fn frame_segment_bytes(frame_bytes: usize) -> usize {
    frame_segment_samples() * (frame_bytes + std::mem::size_of::<crate::FrameHeader>())
}

/// Samples preallocated in the verdict publisher's data segment.
pub const fn verdict_segment_samples() -> usize {
    VERDICT_MAX_SUBSCRIBERS * (VERDICT_SUBSCRIBER_BUFFER + VERDICT_SUBSCRIBER_BORROWED)
        + VERDICT_HISTORY
        + VERDICT_PUBLISHER_LOANS
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn full_hd_budget_is_far_below_the_defaults() {
        let full_hd = 1920 * 1080 * 3;
        assert_eq!(frame_segment_samples(), 7);
        // 7 frames ≈ 43.5 MB instead of the defaults' 34 frames ≈ 211 MB.
        assert!(frame_segment_bytes(full_hd) < 44_000_000);
        assert!(frame_segment_bytes(full_hd) > 7 * full_hd);
    }
}
