//! The bridge with real video: a recorded video decoded by ffmpeg, a network camera (MJPEG over HTTP, as many IP
//! cameras serve it) that drops and comes back, and the transport surviving SIGKILLs of either process and overload.

use failrag_ipc::services;
use failrag_process::log_events;
use failrag_tests::*;
use std::io::Write;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

const SCENARIOS: [&str; 3] = ["normal", "box_dropped", "box_upside_down"];

/// The labelled replay (18 frames, 3 scenarios × 6) as a lossless video at 2.5 fps.
fn encode_replay(dir: &Path) -> PathBuf {
    let out = dir.join("pick_place.mkv");
    let frames = workspace_root().join("tests/fixtures/replay/pick_place/*.png");
    let status = Command::new("ffmpeg")
        .args(["-hide_banner", "-loglevel", "error", "-y", "-framerate", "2.5", "-pattern_type", "glob", "-i"])
        .arg(&frames)
        .args(["-c:v", "ffv1", "-pix_fmt", "bgr0"])
        .arg(&out)
        .status()
        .expect("ffmpeg (the CI installs Debian's ffmpeg)");
    assert!(status.success(), "encoding the test video");
    out
}

/// The command line of every process this user can see, as `/proc/PID/cmdline` shows it to anyone.
fn all_cmdlines() -> Vec<String> {
    let Ok(entries) = std::fs::read_dir("/proc") else { return Vec::new() };
    entries
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().chars().all(|c| c.is_ascii_digit()))
        .filter_map(|e| std::fs::read(e.path().join("cmdline")).ok())
        .map(|b| String::from_utf8_lossy(&b).replace('\0', " "))
        .collect()
}

fn bridge(d: &Deployment, source: &str, extra: &[&str]) -> Process {
    Process::spawn(
        "bridge",
        Command::new(binary("failrag-camera-bridge").expect("bridge binary"))
            .args(["--camera", &d.camera, "--ipc-prefix", &d.prefix, "--source", source])
            .args(extra),
    )
    .expect("bridge starts")
}

#[test]
fn a_recorded_video_through_ffmpeg_gets_the_verdicts_of_its_scenarios() {
    let dir = tempfile::tempdir().expect("tempdir");
    let video = encode_replay(dir.path());
    let index = build_fixture_index(dir.path()).expect("index");
    let d = Deployment::new(dir.path(), "vid", &index, "").expect("deployment");
    let mut agent = d.agent().expect("agent");
    let out = dir.path().join("watch.jsonl");
    let mut watch = d.watch(3, 60, &out).expect("watch");
    let source = format!("file:{}", video.display());
    let mut b = bridge(&d, &source, &["--fps", "2.5", "--loop", "--wait-for-subscriber", "10"]);
    b.wait_for_log(log_events::SOURCE_PROBED, Duration::from_secs(10)).expect("ffprobe read the size");
    assert!(b.seen.iter().any(|l| l.contains("native_width=320") && l.contains("native_height=240")), "{:?}", b.seen);

    assert!(watch.wait(Duration::from_secs(70)).expect("watch exits").success());
    let verdicts = read_verdicts(&out).expect("verdicts");
    assert_eq!(verdicts.len(), 3);
    for (v, scenario) in verdicts.iter().zip(SCENARIOS) {
        let nearest = &v["references"][0];
        assert_eq!(nearest["scenario"], scenario, "{v}");
        // Lossless video: the decoded frames are the indexed ones, bit for bit.
        assert!(nearest["distance"].as_f64().expect("distance") < 1e-4, "{nearest}");
    }
    for p in [&mut b, &mut agent] {
        p.terminate().expect("SIGTERM");
        assert!(p.wait(Duration::from_secs(15)).expect("exits").success());
    }
    assert!(!b.seen.iter().any(|l| l.contains("ffmpeg stopped")), "ffmpeg was stopped cleanly, not killed by an error");
}

/// A camera that serves MJPEG over HTTP, like most IP cameras; `online` false drops every connection.
struct MjpegCamera {
    port: u16,
    online: Arc<AtomicBool>,
    served: Arc<AtomicU64>,
}

impl MjpegCamera {
    fn start() -> Self {
        let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
        let port = listener.local_addr().expect("addr").port();
        let online = Arc::new(AtomicBool::new(true));
        let served = Arc::new(AtomicU64::new(0));
        let mut jpegs = Vec::new();
        for f in std::fs::read_dir(workspace_root().join("tests/fixtures/replay/pick_place")).expect("replay").flatten()
        {
            let img = image::open(f.path()).expect("png").to_rgb8();
            let mut buf = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, 90).encode_image(&img).expect("jpeg");
            jpegs.push(buf);
        }
        let jpegs = Arc::new(jpegs);
        let (on, count) = (Arc::clone(&online), Arc::clone(&served));
        std::thread::spawn(move || {
            for conn in listener.incoming().flatten() {
                if !on.load(Ordering::Relaxed) {
                    continue; // refused: dropped at once
                }
                let (on, count, jpegs) = (Arc::clone(&on), Arc::clone(&count), Arc::clone(&jpegs));
                std::thread::spawn(move || {
                    let mut conn = conn;
                    let _ = conn.write_all(
                        b"HTTP/1.0 200 OK\r\nContent-Type: multipart/x-mixed-replace;boundary=frame\r\n\r\n",
                    );
                    for jpeg in jpegs.iter().cycle() {
                        if !on.load(Ordering::Relaxed) {
                            return; // the camera goes away mid-stream
                        }
                        let head =
                            format!("--frame\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\n\r\n", jpeg.len());
                        if conn
                            .write_all(head.as_bytes())
                            .and_then(|_| conn.write_all(jpeg))
                            .and_then(|_| conn.write_all(b"\r\n"))
                            .is_err()
                        {
                            return;
                        }
                        count.fetch_add(1, Ordering::Relaxed);
                        std::thread::sleep(Duration::from_millis(100));
                    }
                });
            }
        });
        Self { port, online, served }
    }
}

fn published(p: &Process) -> u64 {
    p.seen.iter().rev().find_map(|l| l.split("published=").nth(1)?.split_whitespace().next()?.parse().ok()).unwrap_or(0)
}

#[test]
fn a_network_camera_that_drops_is_reconnected_with_backoff() {
    let cam = MjpegCamera::start();
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let d = Deployment::new(dir.path(), "net", &index, "").expect("deployment");
    let url = format!("http://127.0.0.1:{}/stream.mjpg", cam.port);
    let mut b = bridge(&d, &url, &["--fps", "5", "--stats-every", "0.5", "--stall-timeout", "1"]);
    b.wait_for_log(log_events::PUBLISHING_FRAMES, Duration::from_secs(15)).expect("probed and publishing");
    b.wait_for_logged(log_events::BRIDGE_COUNTERS, 3, Duration::from_secs(10)).expect("counters");
    let before = published(&b);
    assert!(before >= 3, "frames flow: {before}");

    cam.online.store(false, Ordering::Relaxed);
    b.wait_for_log(log_events::RECONNECTING, Duration::from_secs(10)).expect("the drop is noticed");
    b.wait_for_logged(log_events::RECONNECTING, 2, Duration::from_secs(10)).expect("retried with backoff");
    let served_while_down = cam.served.load(Ordering::Relaxed);

    cam.online.store(true, Ordering::Relaxed);
    let resumed = Instant::now();
    let until = Instant::now() + Duration::from_secs(20);
    while published(&b) < before + 5 && Instant::now() < until {
        let _ = b.wait_for_logged(
            log_events::BRIDGE_COUNTERS,
            b.count_logged(log_events::BRIDGE_COUNTERS) + 1,
            Duration::from_secs(2),
        );
    }
    assert!(
        published(&b) >= before + 5,
        "frames resumed after the camera came back: {} then {}",
        before,
        published(&b)
    );
    assert!(cam.served.load(Ordering::Relaxed) > served_while_down);
    assert!(resumed.elapsed() < Duration::from_secs(15));
    b.terminate().expect("SIGTERM");
    assert!(b.wait(Duration::from_secs(10)).expect("exits").success());
    let lines = b.all_lines().to_vec();
    let stopped = lines.iter().find(|l| l.contains("bridge stopped")).expect("final counters");
    let reconnects: u64 =
        stopped.split("reconnects=").nth(1).and_then(|s| s.split_whitespace().next()?.parse().ok()).unwrap_or(0);
    assert!(reconnects >= 2, "{stopped}");
    assert!(stopped.contains("dropped_rate="), "drops to the target rate are counted: {stopped}");
    assert!(lines.iter().filter(|l| l.contains("ffmpeg stopped")).count() >= 1, "the dead child was reaped");
}

/// Subscribes to the camera's frames and reports when each frame arrives (sequence numbers restart with a bridge).
fn frame_arrivals(d: &Deployment, stop: Arc<AtomicBool>) -> std::thread::JoinHandle<Vec<(Instant, u64)>> {
    let (prefix, camera) = (d.prefix.clone(), d.camera.clone());
    std::thread::spawn(move || {
        let config = services::ipc_config(Some(&prefix)).expect("config");
        let node = services::create_node(&config, "test-frame-probe").expect("node");
        let service = services::frame_service(&node, &camera).expect("frame service");
        let sub = service.subscriber_builder().create().expect("subscriber");
        let mut seen = Vec::new();
        while !stop.load(Ordering::Relaxed) {
            while let Ok(Some(sample)) = sub.receive() {
                seen.push((Instant::now(), sample.user_header().sequence));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        seen
    })
}

#[test]
fn a_bridge_killed_and_restarted_resumes_within_two_seconds_and_the_agent_keeps_running() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let d = Deployment::new(dir.path(), "kb", &index, "stats_every_s = 1\n").expect("deployment");
    let mut agent = d.agent().expect("agent");
    let stop = Arc::new(AtomicBool::new(false));
    let probe = frame_arrivals(&d, Arc::clone(&stop));
    let replay = format!("dir:{}", workspace_root().join("tests/fixtures/replay/pick_place").display());
    std::thread::sleep(Duration::from_millis(300));
    let before_bridge = d.leftover_shm();
    let mut first = bridge(&d, &replay, &["--fps", "10", "--loop"]);
    first.wait_for_log(log_events::PUBLISHING_FRAMES, Duration::from_secs(10)).expect("first bridge");
    std::thread::sleep(Duration::from_millis(1500));
    // What the first bridge created: its node's and publisher's segments.
    let stale: Vec<String> = d.leftover_shm().into_iter().filter(|n| !before_bridge.contains(n)).collect();
    first.child.kill().expect("SIGKILL");
    let _ = first.child.wait();
    std::thread::sleep(Duration::from_millis(500));
    // The dead bridge's segments (its publisher's frames among them) stay until a new node cleans them up.
    let left = d.leftover_shm();
    assert!(
        stale.iter().any(|n| n.ends_with(".data") && left.contains(n)),
        "a SIGKILLed publisher leaves its segment: {stale:?}"
    );
    assert!(agent.child.try_wait().expect("status").is_none(), "the agent survives the bridge's death");

    let restarted = Instant::now();
    let mut second = bridge(&d, &replay, &["--fps", "10", "--loop"]);
    second.wait_for_log(log_events::PUBLISHING_FRAMES, Duration::from_secs(10)).expect("second bridge");
    std::thread::sleep(Duration::from_millis(2500));
    stop.store(true, Ordering::Relaxed);
    let arrivals = probe.join().expect("probe");
    // The second bridge starts again at sequence 0: its first frame is the first after the restart.
    let resumed = arrivals.iter().find(|(t, _)| *t > restarted).expect("frames after the restart");
    assert_eq!(resumed.1, 0, "a new bridge numbers from 0");
    let after = resumed.0.duration_since(restarted);
    assert!(after < Duration::from_secs(2), "frames resumed {after:?} after the restart");
    let now = d.leftover_shm();
    let kept: Vec<&String> = stale.iter().filter(|n| now.contains(n)).collect();
    assert!(kept.is_empty(), "the dead bridge's segments were removed, but {kept:?} remain");
    // The agent discards the window the dead bridge left half-done (sequence went back), and keeps windowing.
    agent.wait_for_log(log_events::STREAM_BREAK, Duration::from_secs(5)).expect("rule applied");
    agent.drain();
    let windows_before = agent.count_logged(&format!("{} camera=", log_events::VERDICT));
    agent
        .wait_for_logged(&format!("{} camera=", log_events::VERDICT), windows_before + 1, Duration::from_secs(10))
        .expect("verdicts continue");

    for p in [&mut second, &mut agent] {
        p.terminate().expect("SIGTERM");
        assert!(p.wait(Duration::from_secs(15)).expect("exits").success());
    }
    let left = d.leftover_shm();
    assert!(left.is_empty(), "no stale shared memory after a SIGKILL: {left:?}");
}

#[test]
fn an_agent_killed_and_restarted_never_blocks_the_bridge() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let d = Deployment::new(dir.path(), "ka", &index, "").expect("deployment");
    let mut agent = d.agent().expect("agent");
    let replay = format!("dir:{}", workspace_root().join("tests/fixtures/replay/pick_place").display());
    let mut b = bridge(&d, &replay, &["--fps", "10", "--loop", "--stats-every", "0.5"]);
    b.wait_for_logged(log_events::BRIDGE_COUNTERS, 2, Duration::from_secs(10)).expect("publishing");
    agent.child.kill().expect("SIGKILL agent");
    let _ = agent.child.wait();
    b.drain();
    let at_kill = published(&b);
    let n = b.count_logged(log_events::BRIDGE_COUNTERS);
    b.wait_for_logged(log_events::BRIDGE_COUNTERS, n + 4, Duration::from_secs(5)).expect("the bridge keeps logging");
    let later = published(&b);
    assert!(later >= at_kill + 15, "the bridge keeps publishing at 10 fps without its subscriber: {at_kill} → {later}");

    let mut agent = d.agent().expect("agent restarts");
    agent.wait_for_log(&format!("{} camera=", log_events::VERDICT), Duration::from_secs(15)).expect("verdicts again");
    for p in [&mut b, &mut agent] {
        p.terminate().expect("SIGTERM");
        assert!(p.wait(Duration::from_secs(15)).expect("exits").success());
    }
    assert!(d.leftover_shm().is_empty(), "{:?}", d.leftover_shm());
}

fn rss_kb(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmRSS:"))?.split_whitespace().nth(1)?.parse().ok())
        .unwrap_or(0)
}

/// 30 frames/s into an agent that samples 2.5 of them: the agent drops the rest (counted), its memory
/// stays flat and its verdict latency bounded.
#[test]
fn overload_is_dropped_and_counted_with_bounded_memory_and_latency() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let d = Deployment::new(dir.path(), "ovl", &index, "stats_every_s = 1\n").expect("deployment");
    let mut agent = d.agent().expect("agent");
    let mut tail = VerdictTail::start(&d).expect("watch");
    let mut b = bridge(&d, "synthetic:3", &["--fps", "30"]);
    let _ = tail.next(Duration::from_secs(20)).expect("first verdict");
    let rss_start = rss_kb(agent.child.id());
    let mut worst = 0.0f64;
    for _ in 0..6 {
        let (_, v) = tail.next(Duration::from_secs(10)).expect("verdict");
        worst = worst.max(v["latency"]["total_ms"].as_f64().expect("latency"));
    }
    let rss_end = rss_kb(agent.child.id());
    // The counters written after the measurement, not an early line still queued.
    agent.drain();
    let n = agent.count_logged(log_events::PIPELINE_COUNTERS);
    agent.wait_for_logged(log_events::PIPELINE_COUNTERS, n + 1, Duration::from_secs(5)).expect("counters");
    assert!(worst < 2000.0, "verdict latency stays bounded under overload: worst {worst:.0} ms");
    assert!(rss_end < rss_start + 30_000, "agent memory stays bounded: {rss_start} kB → {rss_end} kB");
    let counters = agent.seen.iter().rev().find(|l| l.contains("pipeline counters")).cloned().expect("counters");
    let field = |k: &str| -> u64 {
        counters.split(&format!("{k}=")).nth(1).and_then(|s| s.split_whitespace().next()?.parse().ok()).unwrap_or(0)
    };
    assert!(
        field("frames_received") > 5 * field("frames_sampled"),
        "frames beyond the sampling rate are dropped: {counters}"
    );
    for p in [&mut b, &mut agent] {
        p.terminate().expect("SIGTERM");
        assert!(p.wait(Duration::from_secs(15)).expect("exits").success());
    }
}

/// An RTSP camera: Debian's `rtsp-server-perl` re-broadcasts what an ffmpeg pushes into it (H.264 of the test
/// video). The pusher dies and comes back, as a camera rebooting does; the bridge reconnects by itself.
#[test]
fn an_rtsp_camera_is_decoded_and_reconnected_after_it_reboots() {
    let dir = tempfile::tempdir().expect("tempdir");
    let video = encode_replay(dir.path());
    let (client_port, source_port) = (free_port().expect("port"), free_port().expect("port"));
    let serve = || {
        let p = Process::spawn(
            "rtsp-server",
            Command::new("rtsp-server-perl").args([
                "-c",
                &client_port.to_string(),
                "-s",
                &source_port.to_string(),
                "-l",
                "2",
            ]),
        )
        .expect("rtsp-server-perl (the CI installs Debian's package)");
        // Perl starts slowly on a loaded machine: a pusher started before the server listens fails for good.
        let deadline = std::time::Instant::now() + Duration::from_secs(15);
        while std::net::TcpStream::connect(("127.0.0.1", source_port)).is_err() {
            assert!(std::time::Instant::now() < deadline, "rtsp-server-perl does not listen on {source_port}");
            std::thread::sleep(Duration::from_millis(100));
        }
        p
    };
    let mut server = serve();
    let push = || {
        Process::spawn(
            "rtsp-push",
            Command::new("ffmpeg")
                .args(["-hide_banner", "-loglevel", "error", "-re", "-stream_loop", "-1", "-i"])
                .arg(&video)
                .args([
                    "-c:v",
                    "libx264",
                    "-preset",
                    "ultrafast",
                    "-tune",
                    "zerolatency",
                    "-g",
                    "5",
                    "-pix_fmt",
                    "yuv420p",
                    "-f",
                    "rtsp",
                ])
                .arg(format!("rtsp://127.0.0.1:{source_port}/live")),
        )
        .expect("ffmpeg pushes")
    };
    let mut pusher = push();
    std::thread::sleep(Duration::from_millis(1500));

    let index = build_fixture_index(dir.path()).expect("index");
    let d = Deployment::new(dir.path(), "rtsp", &index, "").expect("deployment");
    // The camera wants a user and a password, as most do; the password comes from a file, never a command line.
    let url = format!("rtsp://viewer@127.0.0.1:{client_port}/live");
    let password_file = dir.path().join("camera-password");
    std::fs::write(&password_file, "hunter2\n").expect("write");
    let pw_arg = password_file.to_string_lossy().into_owned();
    let mut b = bridge(
        &d,
        &url,
        &["--fps", "2.5", "--stats-every", "0.5", "--stall-timeout", "2", "--source-password-file", &pw_arg],
    );
    b.wait_for_log(log_events::PUBLISHING_FRAMES, Duration::from_secs(20)).expect("probed and publishing");
    let cmdlines = all_cmdlines();
    assert!(
        cmdlines.iter().any(|c| c.contains("concat") && c.contains("failrag-source-")),
        "ffmpeg reads the URL from its file: {cmdlines:?}"
    );
    assert!(!cmdlines.iter().any(|c| c.contains("hunter2")), "the password is on a command line");
    assert!(b.seen.iter().any(|l| l.contains("native_width=320") && l.contains("native_height=240")), "{:?}", b.seen);
    b.wait_for_logged(log_events::BRIDGE_COUNTERS, 3, Duration::from_secs(10)).expect("counters");
    let before = published(&b);
    assert!(before >= 2, "frames flow from the RTSP camera: {before}");

    // The camera reboots: its RTSP server and stream go away and come back on the same address.
    for p in [&mut pusher, &mut server] {
        p.child.kill().expect("kill");
        let _ = p.child.wait();
    }
    b.wait_for_log(log_events::RECONNECTING, Duration::from_secs(15)).expect("the stall is noticed");
    let mut server = serve();
    let mut pusher = push();
    let until = Instant::now() + Duration::from_secs(40);
    while published(&b) < before + 5 && Instant::now() < until {
        let _ = b.wait_for_logged(
            log_events::BRIDGE_COUNTERS,
            b.count_logged(log_events::BRIDGE_COUNTERS) + 1,
            Duration::from_secs(2),
        );
    }
    assert!(published(&b) >= before + 5, "frames resumed after the camera came back: {before} then {}", published(&b));
    assert!(!all_cmdlines().iter().any(|c| c.contains("hunter2")), "the restarted ffmpeg shows no password");
    b.terminate().expect("SIGTERM");
    assert!(b.wait(Duration::from_secs(10)).expect("exits").success());
    assert!(b.all_lines().iter().all(|l| !l.contains("hunter2")), "a log line shows the password");
    let _ = pusher.child.kill();
    let _ = server.child.kill();
}

/// After a power cut the PC is up before the camera. The bridge waits for it inside the process — more attempts
/// than systemd's StartLimitBurst would have allowed restarts (the unit's own value) — reports READY with a STATUS
/// naming the wait, and publishes as soon as the camera answers. A camera gone for an hour is the same loop.
#[test]
fn a_camera_that_answers_only_later_is_waited_for_inside_the_process() {
    let unit = std::fs::read_to_string(workspace_root().join("deploy/systemd/failrag-camera-bridge@.service"))
        .expect("bridge unit");
    let burst: u64 = unit
        .lines()
        .find_map(|l| l.strip_prefix("StartLimitBurst="))
        .and_then(|v| v.trim().parse().ok())
        .expect("StartLimitBurst in the unit");
    let cam = MjpegCamera::start();
    cam.online.store(false, Ordering::Relaxed);
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let d = Deployment::new(dir.path(), "late", &index, "").expect("deployment");
    let socket_path = dir.path().join("notify.sock");
    let socket = std::os::unix::net::UnixDatagram::bind(&socket_path).expect("bind");
    socket.set_read_timeout(Some(Duration::from_millis(200))).expect("timeout");
    // With credentials in the URL, as many IP cameras want: no log line may show the password.
    let url = format!("http://admin:hunter2@127.0.0.1:{}/stream.mjpg", cam.port);
    let mut b = Process::spawn(
        "bridge",
        Command::new(binary("failrag-camera-bridge").expect("bridge binary"))
            .args(["--camera", &d.camera, "--ipc-prefix", &d.prefix, "--source", &url])
            .args(["--fps", "5", "--retry-max", "0.5", "--stall-timeout", "1"])
            .env("NOTIFY_SOCKET", &socket_path)
            .env("WATCHDOG_USEC", "2000000"),
    )
    .expect("bridge starts");
    let (mut attempts, mut ready, mut pings) = (0u64, false, 0u32);
    let until = Instant::now() + Duration::from_secs(60);
    let mut buf = [0u8; 4096];
    while attempts <= burst && Instant::now() < until {
        if let Ok(n) = socket.recv(&mut buf) {
            let msg = String::from_utf8_lossy(&buf[..n]).into_owned();
            ready |= msg.contains("READY=1") && msg.contains("waiting for the source");
            pings += u32::from(msg.trim_end() == "WATCHDOG=1");
            if let Some(a) = msg.split("(attempt ").nth(1).and_then(|r| r.split(')').next()?.parse().ok()) {
                attempts = attempts.max(a);
            }
        }
        assert!(b.child.try_wait().expect("status").is_none(), "the bridge exited while the camera was away");
    }
    assert!(attempts > burst, "{attempts} attempts within 60 s; systemd would have allowed {burst} restarts");
    assert!(ready, "READY with a STATUS naming the wait, so that systemd's start timeout does not fire");
    assert!(pings > 0, "the watchdog is fed while waiting");
    b.wait_for_log(log_events::WAITING_FOR_SOURCE, Duration::from_secs(1)).expect("the wait is logged");
    let logged = b.count_logged(log_events::WAITING_FOR_SOURCE) as u64;
    assert!(logged < attempts, "not one warning per attempt: {logged} lines for {attempts} attempts");
    assert!(b.seen.iter().all(|l| !l.contains("install ffmpeg")), "ffprobe ran");

    cam.online.store(true, Ordering::Relaxed);
    b.wait_for_log(log_events::PUBLISHING_FRAMES, Duration::from_secs(20)).expect("publishes once the camera answers");
    drop(socket); // nobody reads it any more: sd_notify datagrams are then dropped, never queued
    b.terminate().expect("SIGTERM");
    assert!(b.wait(Duration::from_secs(10)).expect("exits").success());
    let lines = b.all_lines();
    assert!(lines.iter().any(|l| l.contains("admin:***@127.0.0.1")), "the URL is shown, redacted");
    assert!(lines.iter().all(|l| !l.contains("hunter2")), "a log line shows the camera's password");
}

/// Copies a dataset folder, renaming every rate folder `from` to `to` (the same windows, indexed at another rate).
fn copy_dataset_at_rate(src: &Path, dst: &Path, from: &str, to: &str) {
    std::fs::create_dir_all(dst).expect("mkdir");
    for e in std::fs::read_dir(src).expect("read").flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let target = dst.join(if name == from { to } else { name.as_str() });
        if e.path().is_dir() {
            copy_dataset_at_rate(&e.path(), &target, from, to);
        } else {
            std::fs::copy(e.path(), &target).expect("copy");
        }
    }
}

/// Windows arrive faster than they can be embedded: 10 Hz sampling of a 30 fps camera, 6 frames a window (one
/// every 0.6 s), an encoder throttled to 1.5 s per window by the test hook. The agent must drop the oldest waiting
/// windows (counted), keep publishing the newest, keep its verdict latency bounded (no queue grows) and its memory
/// flat — the overload test above never made the agent slower than its input.
#[test]
fn windows_faster_than_the_encoder_are_dropped_oldest_first_with_bounded_latency() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dataset = dir.path().join("dataset");
    copy_dataset_at_rate(&workspace_root().join("tests/fixtures/dataset"), &dataset, "2.5hz", "10hz");
    let index = dir.path().join("fast.fidx");
    build_index(&dataset, &index, &[]).expect("index at 10 Hz");
    let d = Deployment::new(dir.path(), "ovr", &index, "stats_every_s = 1\n").expect("deployment");
    let config = std::fs::read_to_string(&d.config).expect("config").replace("rate_hz = 2.5", "rate_hz = 10");
    std::fs::write(&d.config, config).expect("write");
    let mut agent = Process::spawn(
        "agent",
        Command::new(binary("failrag-agent").expect("agent"))
            .args(["run", "--config"])
            .arg(&d.config)
            .env("FAILRAG_TEST_EMBED_DELAY_MS", "1500"),
    )
    .expect("agent");
    agent.wait_for_log(log_events::AGENT_RUNNING, Duration::from_secs(30)).expect("runs");
    let mut tail = VerdictTail::start(&d).expect("watch");
    let mut b = bridge(&d, "synthetic:5", &["--fps", "30"]);
    let _ = tail.next(Duration::from_secs(20)).expect("first verdict");
    let rss_start = rss_kb(agent.child.id());
    let started = Instant::now();
    let (mut worst, mut verdicts, mut ids) = (0.0f64, 0u32, Vec::new());
    while started.elapsed() < Duration::from_secs(15) {
        let (_, v) = tail.next(Duration::from_secs(10)).expect("verdicts keep coming under overload");
        worst = worst.max(v["latency"]["total_ms"].as_f64().expect("latency"));
        ids.push(v["window_id"].as_u64().expect("window id"));
        verdicts += 1;
    }
    // Oldest first: published windows come in order, and each is the newest of those completed while the previous
    // one was embedded. At 0.6 s a window and 1.5 s an embedding at least two complete meanwhile, so the next
    // published id is at least 2 on; dropping the newest instead would publish the one right after (+1), which
    // waited longest.
    assert!(ids.windows(2).all(|w| w[0] < w[1]), "published windows in order: {ids:?}");
    let steps: Vec<u64> = ids.windows(2).skip(2).map(|w| w[1] - w[0]).collect();
    assert!(steps.iter().all(|&s| s >= 2), "each published window is the newest waiting one: ids {ids:?}");
    let rss_end = rss_kb(agent.child.id());
    // The counters written after the measurement, not an early line still queued.
    agent.drain();
    let n = agent.count_logged(log_events::PIPELINE_COUNTERS);
    agent.wait_for_logged(log_events::PIPELINE_COUNTERS, n + 1, Duration::from_secs(5)).expect("counters");
    let counters = agent.seen.iter().rev().find(|l| l.contains("pipeline counters")).cloned().expect("counters");
    let field = |k: &str| -> u64 {
        counters.split(&format!("{k}=")).nth(1).and_then(|s| s.split_whitespace().next()?.parse().ok()).unwrap_or(0)
    };
    let (windows, published, dropped) = (field("windows"), field("verdicts"), field("dropped_windows"));
    eprintln!(
        "overload: {verdicts} verdicts in 15 s (windows {ids:?}), {windows} windows, {dropped} dropped, worst latency {worst:.0} ms, \
         resident {rss_start} → {rss_end} kB"
    );
    // 1.5 s per embedding: at most ~11 in 16 s; windows come every 0.6 s, ~27 of them.
    assert!((5..=14).contains(&verdicts), "{verdicts} verdicts in 15 s at 1.5 s per embedding");
    assert!(windows >= 2 * published, "the input outpaces the encoder: {counters}");
    assert!(dropped >= windows / 3, "waiting windows are dropped, oldest first, and counted: {counters}");
    // A window waits at most for the embedding in progress and its own: ~3 s plus composition, never a queue.
    assert!(worst < 4000.0, "verdict latency stays bounded: worst {worst:.0} ms");
    assert!(rss_end < rss_start + 30_000, "agent memory stays flat: {rss_start} kB → {rss_end} kB");
    for p in [&mut b, &mut agent] {
        p.terminate().expect("SIGTERM");
        assert!(p.wait(Duration::from_secs(15)).expect("exits").success());
    }
}
