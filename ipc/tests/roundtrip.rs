//! The contract over real iceoryx2 shared memory: what a producer writes, a consumer reads back and validates.

use failrag_ipc::verdict::{VERDICT_LAYOUT_VERSION, VERDICT_SCHEMA_VERSION};
use failrag_ipc::*;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use std::time::Duration;

fn prefix(tag: &str) -> String {
    format!("frtipc{tag}{}_", std::process::id())
}

fn remove_shm(prefix: &str) {
    if let Ok(d) = std::fs::read_dir("/dev/shm") {
        for e in d.flatten() {
            if e.file_name().to_string_lossy().starts_with(prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

#[test]
fn a_frame_round_trips_and_a_lying_header_is_caught() {
    let p = prefix("frame");
    {
        let config = services::ipc_config(Some(&p)).expect("config");
        let node = services::create_node(&config, "roundtrip").expect("node");
        let service = services::frame_service(&node, "cam1").expect("service");
        let events =
            services::event_service(&node, &names::frame_service("cam1"), limits::FRAME_MAX_NODES).expect("events");
        let geometry = FrameGeometry::rgb8(8, 4);
        let publisher = services::frame_publisher(&service, geometry.payload_len()).expect("publisher");
        let subscriber =
            service.subscriber_builder().buffer_size(limits::FRAME_SUBSCRIBER_BUFFER).create().expect("sub");
        let notifier = events.notifier_builder().create().expect("notifier");
        let listener = events.listener_builder().create().expect("listener");
        publisher.update_connections().expect("connect");

        let pixels: Vec<u8> = (0..geometry.payload_len()).map(|i| i as u8).collect();
        let mut sample = publisher.loan_slice_uninit(pixels.len()).expect("loan");
        *sample.user_header_mut() =
            FrameHeader::new(FixedStr::new("cam1").expect("id"), 42, geometry, 1, clock::monotonic_ns());
        assert_eq!(sample.write_from_slice(&pixels).send().expect("send"), 1);
        notifier.notify_with_custom_event_id(EventId::new(event::FRAME)).expect("notify");

        let mut woke = 0;
        listener.timed_wait(|e| woke += e.id.as_value(), Duration::from_secs(2)).expect("wait");
        assert_eq!(woke, event::FRAME, "the listener wakes with the frame event id");
        let got = subscriber.receive().expect("receive").expect("a sample");
        let g = got.user_header().validate(got.payload().len()).expect("valid");
        assert_eq!(g, geometry);
        assert_eq!(got.user_header().sequence, 42);
        assert_eq!(got.user_header().camera_id.as_str(), Some("cam1"));
        assert_eq!(got.payload(), &pixels[..]);
        drop(got);

        // A loan larger than one frame is refused: the segment is sized for exactly one frame per sample.
        assert!(publisher.loan_slice_uninit(geometry.payload_len() + 1).is_err());

        // A header that claims more rows than the payload carries is rejected by the consumer.
        let mut liar = publisher.loan_slice_uninit(pixels.len()).expect("loan");
        let mut h = FrameHeader::new(FixedStr::new("cam1").expect("id"), 43, geometry, 1, 2);
        h.height = 5;
        *liar.user_header_mut() = h;
        liar.write_from_slice(&pixels).send().expect("send");
        let got = subscriber.receive().expect("receive").expect("a sample");
        assert!(matches!(got.user_header().validate(got.payload().len()), Err(FrameError::PayloadSize { .. })));
    }
    remove_shm(&p);
}

#[test]
fn a_verdict_round_trips() {
    let p = prefix("verdict");
    {
        let config = services::ipc_config(Some(&p)).expect("config");
        let node = services::create_node(&config, "roundtrip").expect("node");
        let service = services::verdict_service(&node, "cam2").expect("service");
        let publisher = services::verdict_publisher(&service).expect("publisher");
        let subscriber = service.subscriber_builder().create().expect("sub");
        publisher.update_connections().expect("connect");
        let body = serde_json::json!({
            "schema_version": VERDICT_SCHEMA_VERSION, "window_id": 9, "camera": "cam2", "operation": "op",
            "revision": 1, "mode": "retrieval_only", "overall_status": "anomalous",
            "objects": {"payload": {"status": "anomalous", "sub_failure": "dropped", "reason": "fell"}},
            "references": [{"rank": 0, "entry": 3, "operation": "op", "scenario": "box_dropped", "rate_hz": 2.5,
                            "instance": "i0", "distance": 0.125}],
            "window": {"start_wall_ns": 1, "end_wall_ns": 2, "first_sequence": 0, "last_sequence": 5, "frames": 6, "rate_hz": 2.5},
            "latency": {"compose_ms": 1.0, "embed_ms": 2.0, "retrieve_ms": 0.1, "total_ms": 4.0},
            "model": {"name": "m", "sha256": "00", "input_size": 224, "embedding_dim": 32},
            "index": {"path": "i.fidx", "content_id": "0", "entries": 9, "metric": "cosine"}
        });
        let verdict: Verdict = serde_json::from_value(body).expect("a valid verdict");
        let bytes = verdict.to_body().expect("body");
        let mut sample = publisher.loan_slice_uninit(bytes.len()).expect("loan");
        *sample.user_header_mut() = VerdictHeader::summarise(&verdict);
        sample.write_from_slice(&bytes).send().expect("send");
        let got = subscriber.receive().expect("receive").expect("a sample");
        let h = *got.user_header();
        assert_eq!(h.layout_version, VERDICT_LAYOUT_VERSION);
        assert_eq!(h.window_id, 9);
        assert_eq!(h.nearest_scenario.as_str(), Some("box_dropped"));
        assert_eq!(h.nearest_distance, 0.125);
        assert_eq!(Status::from_code(h.overall_status), Some(Status::Anomalous));
        assert_eq!(Verdict::decode(&h, got.payload()).expect("decodes"), verdict);
        // Bodies beyond the service's slice size cannot be loaned: the body limit is enforced before that.
        assert!(publisher.loan_slice_uninit(verdict::MAX_VERDICT_BODY_BYTES + 1).is_err());
    }
    remove_shm(&p);
}

/// A frame service created with another header type (another contract version, another program) is refused with an
/// error a client can branch on, not a string to parse.
#[test]
fn a_service_of_another_contract_is_reported_as_incompatible() {
    let p = prefix("incompat");
    {
        let config = services::ipc_config(Some(&p)).expect("config");
        let node = services::create_node(&config, "incompat").expect("node");
        let name = ServiceName::new(&names::frame_service("cam1")).expect("name");
        let _other =
            node.service_builder(&name).publish_subscribe::<[u8]>().user_header::<u64>().create().expect("other");
        let err = services::frame_service(&node, "cam1").expect_err("the contract's open is refused");
        assert!(err.is_incompatible_service(), "{err}");
        assert!(matches!(err.kind, services::IpcErrorKind::PublishSubscribe(_)), "{err:?}");
        let bad_name = services::create_node(&config, &"n".repeat(4096)).expect_err("a name too long for iceoryx2");
        assert!(!bad_name.is_incompatible_service());
    }
    remove_shm(&p);
}
