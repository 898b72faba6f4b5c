//! A frame whose header disagrees with its payload, or whose capture time is from the future, reaches the real agent:
//! it is rejected, counted and logged (each kind of fault once per interval, however many frames have it), and the
//! agent keeps running and exits cleanly.

use failrag_ipc::{clock, event, limits, names, services, FixedStr, FrameGeometry, FrameHeader};
use failrag_process::log_events;
use failrag_tests::*;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use std::time::{Duration, Instant};

#[test]
fn the_agent_rejects_frames_that_lie_about_their_size() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("fixture index");
    let d = Deployment::new(dir.path(), "bad", &index, "stats_every_s = 1\n").expect("deployment");
    let (prefix, camera) = (d.prefix.clone(), d.camera.clone());
    let mut agent = d.agent().expect("agent starts");

    {
        let ipc = services::ipc_config(Some(&prefix)).expect("config");
        let node = services::create_node(&ipc, "liar").expect("node");
        let service = services::frame_service(&node, &camera).expect("service");
        let events =
            services::event_service(&node, &names::frame_service(&camera), limits::FRAME_MAX_NODES).expect("events");
        let geometry = FrameGeometry::rgb8(320, 240);
        let publisher = services::frame_publisher(&service, geometry.payload_len()).expect("publisher");
        let notifier = events.notifier_builder().create().expect("notifier");
        let until = Instant::now() + Duration::from_secs(10);
        while service.dynamic_config().number_of_subscribers() == 0 && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(20));
        }
        publisher.update_connections().expect("connect");
        // stride says 320*3 but the header claims 480 rows: payload of 240 rows does not match.
        let mut h =
            FrameHeader::new(FixedStr::new(&camera).expect("id"), 0, geometry, clock::wall_ns(), clock::monotonic_ns());
        h.height = 480;
        let sample = publisher.loan_slice_uninit(geometry.payload_len()).expect("loan");
        let mut sample = sample;
        *sample.user_header_mut() = h;
        assert_eq!(sample.write_from_fn(|_| 0u8).send().expect("send"), 1, "the agent is subscribed");
        notifier.notify_with_custom_event_id(EventId::new(event::FRAME)).expect("notify");
        agent.wait_for_log(log_events::FRAME_REJECTED, Duration::from_secs(5)).expect("rejection is logged");
        // An unknown pixel format is rejected too.
        let mut h2 =
            FrameHeader::new(FixedStr::new(&camera).expect("id"), 1, geometry, clock::wall_ns(), clock::monotonic_ns());
        h2.pixel_format = 77;
        let mut sample = publisher.loan_slice_uninit(geometry.payload_len()).expect("loan");
        *sample.user_header_mut() = h2;
        sample.write_from_fn(|_| 0u8).send().expect("send");
        notifier.notify_with_custom_event_id(EventId::new(event::FRAME)).expect("notify");
        agent.wait_for_log("unknown pixel format code 77", Duration::from_secs(5)).expect("named reason");
        // Capture times from the future, and near the integer limit, are refused and counted too; the second of
        // that kind within the log interval is counted, not logged.
        for (sequence, mono) in [(2, clock::monotonic_ns() + 3_600_000_000_000), (3, u64::MAX - 1)] {
            let h = FrameHeader::new(FixedStr::new(&camera).expect("id"), sequence, geometry, clock::wall_ns(), mono);
            let mut sample = publisher.loan_slice_uninit(geometry.payload_len()).expect("loan");
            *sample.user_header_mut() = h;
            sample.write_from_fn(|_| 0u8).send().expect("send");
            notifier.notify_with_custom_event_id(EventId::new(event::FRAME)).expect("notify");
            std::thread::sleep(Duration::from_millis(20));
        }
        agent.wait_for_log("ahead of this machine's monotonic clock", Duration::from_secs(5)).expect("named reason");
        // A flood of the first kind: every frame counted, none logged again within the interval.
        for sequence in 4..24 {
            let mut h = FrameHeader::new(
                FixedStr::new(&camera).expect("id"),
                sequence,
                geometry,
                clock::wall_ns(),
                clock::monotonic_ns(),
            );
            h.height = 480;
            let mut sample = publisher.loan_slice_uninit(geometry.payload_len()).expect("loan");
            *sample.user_header_mut() = h;
            sample.write_from_fn(|_| 0u8).send().expect("send");
            notifier.notify_with_custom_event_id(EventId::new(event::FRAME)).expect("notify");
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    agent.wait_for_log("frames_rejected=24", Duration::from_secs(10)).expect("all 24 counted");
    agent.drain();
    assert_eq!(agent.count_logged(log_events::FRAME_REJECTED), 3, "one line per kind of fault within the interval");
    agent.terminate().expect("SIGTERM");
    assert!(agent.wait(Duration::from_secs(15)).expect("exits").success());
    assert!(!agent.all_lines().iter().any(|l| l.contains(" verdict camera=")), "no verdict from rejected frames");
    let left = d.leftover_shm();
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}
