//! Frame transport benchmark: publish → receive latency (p50, p99) and frames/s of RGB frames through the product's
//! own frame service (`failrag/<camera>/frames`: the bridge's publisher, the agent's subscriber and event listener,
//! in two processes) against the same frames written through a Unix domain socket in the same run.
//!
//! `cargo run --release -p failrag-ipc --example frame_transport -- [--sizes 640x480,1280x720,1920x1080]
//! [--frames 300] [--interval-ms 20] [--seconds 2]`
//!
//! Latency runs from the send call (iceoryx2: `send()` of a filled loan; socket: `write_all` of header and pixels)
//! to the moment the receiving process holds the whole frame (iceoryx2: the sample, after the listener's wake-up;
//! socket: the last byte read into its buffer), both on CLOCK_MONOTONIC. Frames are paced (`--interval-ms`) so that
//! each one wakes a sleeping receiver, as a camera's frames do. Filling the loan (the bridge's one copy, from the
//! decoder's buffer into shared memory) is timed apart and reported as `ours_fill_us`. frames/s: the sender sends as
//! fast as it can for `--seconds`; the receiver counts what it got. One JSON line per comparison on stdout.

use failrag_ipc::{clock, event, limits, names, services, FixedStr, FrameGeometry, FrameHeader};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const CAMERA: &str = "bench";

struct Args {
    role: String,
    transport: String,
    width: u32,
    height: u32,
    frames: usize,
    interval: Duration,
    seconds: f64,
    prefix: String,
    socket: String,
    sizes: Vec<(u32, u32)>,
}

fn parse_args() -> Result<Args, String> {
    let mut a = Args {
        role: "main".into(),
        transport: String::new(),
        width: 0,
        height: 0,
        frames: 300,
        interval: Duration::from_millis(20),
        seconds: 2.0,
        prefix: format!("frbenchtx{}_", std::process::id()),
        socket: String::new(),
        sizes: vec![(640, 480), (1280, 720), (1920, 1080)],
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or(format!("{flag} needs a value"));
        match flag.as_str() {
            "--role" => a.role = value()?,
            "--transport" => a.transport = value()?,
            "--size" => (a.width, a.height) = parse_size(&value()?)?,
            "--frames" => a.frames = value()?.parse().map_err(|_| "--frames: a count")?,
            "--interval-ms" => {
                let ms: f64 = value()?.parse().map_err(|_| "--interval-ms: a number")?;
                a.interval = Duration::try_from_secs_f64(ms / 1000.0).map_err(|_| "--interval-ms: a duration")?;
            }
            "--seconds" => a.seconds = value()?.parse().map_err(|_| "--seconds: a number")?,
            "--prefix" => a.prefix = value()?,
            "--socket" => a.socket = value()?,
            "--sizes" => a.sizes = value()?.split(',').map(parse_size).collect::<Result<_, _>>()?,
            "-h" | "--help" => {
                println!("frame_transport [--sizes WxH,...] [--frames N] [--interval-ms MS] [--seconds S]");
                std::process::exit(0);
            }
            other => return Err(format!("unknown argument {other}")),
        }
    }
    Ok(a)
}

fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s.split_once('x').ok_or(format!("{s}: WIDTHxHEIGHT"))?;
    Ok((w.parse().map_err(|_| format!("{s}: width"))?, h.parse().map_err(|_| format!("{s}: height"))?))
}

fn main() {
    let result = parse_args().and_then(|a| match a.role.as_str() {
        "main" => run_all(&a),
        "receiver" => receive(&a),
        other => Err(format!("unknown role {other}")),
    });
    if let Err(e) = result {
        eprintln!("frame_transport: {e}");
        std::process::exit(1);
    }
}

/// What one receiver run measured.
#[derive(Default)]
struct Measured {
    latencies_ns: Vec<u64>,
    frames_per_s: f64,
    fill_ns: Vec<u64>,
}

fn run_all(a: &Args) -> Result<(), String> {
    // The machine's floor: a 3-byte frame through the socket is a process wake-up and nothing else; no transport
    // that wakes the receiver from sleep can beat it.
    let floor = run_case(a, "unix-socket", 1, 1, false)?;
    let (floor50, floor99) = percentiles(&floor.latencies_ns);
    let result = run_sizes(a, floor50, floor99);
    // iceoryx2 keeps one node counter per prefix in /dev/shm by design; this run's prefix is its own.
    if let Ok(dir) = std::fs::read_dir("/dev/shm") {
        for e in dir.flatten() {
            if e.file_name().to_string_lossy().starts_with(&a.prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
    result
}

fn run_sizes(a: &Args, floor50: f64, floor99: f64) -> Result<(), String> {
    for &(w, h) in &a.sizes {
        let name = match (w, h) {
            (640, 480) => "480p".to_string(),
            (1280, 720) => "720p".to_string(),
            (1920, 1080) => "1080p".to_string(),
            _ => format!("{w}x{h}"),
        };
        let ours_lat = run_case(a, "iceoryx2", w, h, false)?;
        let peer_lat = run_case(a, "unix-socket", w, h, false)?;
        let ours_fps = run_case(a, "iceoryx2", w, h, true)?;
        let peer_fps = run_case(a, "unix-socket", w, h, true)?;
        let (o50, o99) = percentiles(&ours_lat.latencies_ns);
        let (p50, p99) = percentiles(&peer_lat.latencies_ns);
        let (fill50, _) = percentiles(&ours_lat.fill_ns);
        for (stat, ours, peer) in [("p50", o50, p50), ("p99", o99, p99)] {
            println!(
                "{{\"bench\":\"frame-transport-{name}-{stat}\",\"ours\":{:.1},\"peer\":\"unix-socket\",\"peer_value\":{:.1},\"unit\":\"us\",\"ratio\":{:.4},\"frames\":{},\"frame_bytes\":{},\"ours_fill_us\":{:.1},\"wakeup_floor_us\":{:.1}}}",
                ours / 1e3,
                peer / 1e3,
                ours / peer,
                ours_lat.latencies_ns.len(),
                w as usize * h as usize * 3,
                fill50 / 1e3,
                if stat == "p50" { floor50 } else { floor99 } / 1e3
            );
        }
        println!(
            "{{\"bench\":\"frame-transport-{name}-fps\",\"ours\":{:.0},\"peer\":\"unix-socket\",\"peer_value\":{:.0},\"unit\":\"frames/s\",\"ratio\":{:.3}}}",
            ours_fps.frames_per_s,
            peer_fps.frames_per_s,
            ours_fps.frames_per_s / peer_fps.frames_per_s
        );
    }
    Ok(())
}

fn percentiles(v: &[u64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mut s = v.to_vec();
    s.sort_unstable();
    let at = |q: f64| s[((s.len() - 1) as f64 * q).round() as usize] as f64;
    (at(0.5), at(0.99))
}

/// Starts the receiver process, sends, and reads back what it measured.
fn run_case(a: &Args, transport: &str, w: u32, h: u32, throughput: bool) -> Result<Measured, String> {
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    let socket = std::env::temp_dir().join(format!("failrag-bench-{}.sock", std::process::id()));
    let _ = std::fs::remove_file(&socket);
    let frames = if throughput { 0 } else { a.frames };
    let mut child_cmd = Command::new(exe);
    child_cmd
        .args(["--role", "receiver", "--transport", transport, "--size", &format!("{w}x{h}")])
        .args(["--frames", &frames.to_string(), "--seconds", &a.seconds.to_string(), "--prefix", &a.prefix])
        .args(["--socket", &socket.to_string_lossy()])
        .stdout(Stdio::piped());
    let geometry = FrameGeometry::rgb8(w, h);
    let len = geometry.payload_len();
    let mut fill_ns = Vec::new();
    let child_out = if transport == "iceoryx2" {
        let ipc = services::ipc_config(Some(&a.prefix)).map_err(|e| e.to_string())?;
        let node = services::create_node(&ipc, "bench-sender").map_err(|e| e.to_string())?;
        let service = services::frame_service(&node, CAMERA).map_err(|e| e.to_string())?;
        let events = services::event_service(&node, &names::frame_service(CAMERA), limits::FRAME_MAX_NODES)
            .map_err(|e| e.to_string())?;
        let publisher = services::frame_publisher(&service, len).map_err(|e| e.to_string())?;
        let notifier = events.notifier_builder().create().map_err(|e| format!("{e:?}"))?;
        let mut child = child_cmd.spawn().map_err(|e| e.to_string())?;
        let mut out = BufReader::new(child.stdout.take().ok_or("no stdout")?);
        wait_ready(&mut out)?;
        publisher.update_connections().map_err(|e| format!("{e:?}"))?;
        let pixels = vec![0u8; len];
        let camera = FixedStr::new(CAMERA).map_err(|e| format!("camera id: {e:?}"))?;
        let send = |seq: u64, fill: &mut Vec<u64>| -> Result<(), String> {
            let t = Instant::now();
            let mut sample = publisher.loan_slice_uninit(len).map_err(|e| format!("{e:?}"))?;
            let mut sample = {
                let s = sample.payload_mut();
                for (dst, src) in s.iter_mut().zip(&pixels) {
                    dst.write(*src);
                }
                // First and last byte carry the sequence, so the receiver checks it got this frame whole.
                s[0].write(seq as u8);
                s[len - 1].write(seq as u8);
                // SAFETY: every byte was written just above.
                unsafe { sample.assume_init() }
            };
            fill.push(t.elapsed().as_nanos() as u64);
            *sample.user_header_mut() =
                FrameHeader::new(camera, seq, geometry, clock::wall_ns(), clock::monotonic_ns());
            sample.send().map_err(|e| format!("{e:?}"))?;
            notifier.notify_with_custom_event_id(EventId::new(event::FRAME)).map_err(|e| format!("{e:?}"))?;
            Ok(())
        };
        if throughput {
            let until = Instant::now() + Duration::from_secs_f64(a.seconds + 0.5);
            let mut seq = 0u64;
            let mut scratch = Vec::new();
            while Instant::now() < until {
                send(seq, &mut scratch)?;
                scratch.clear();
                seq += 1;
            }
        } else {
            for seq in 0..a.frames as u64 {
                send(seq, &mut fill_ns)?;
                std::thread::sleep(a.interval);
            }
        }
        finish(child, out)?
    } else {
        let listener = UnixListener::bind(&socket).map_err(|e| e.to_string())?;
        let mut child = child_cmd.spawn().map_err(|e| e.to_string())?;
        let mut out = BufReader::new(child.stdout.take().ok_or("no stdout")?);
        let (mut stream, _) = listener.accept().map_err(|e| e.to_string())?;
        wait_ready(&mut out)?;
        let mut pixels = vec![0u8; len];
        let mut send = |seq: u64| -> Result<(), String> {
            pixels[0] = seq as u8;
            pixels[len - 1] = seq as u8;
            let mut head = [0u8; 16];
            head[..8].copy_from_slice(&seq.to_le_bytes());
            head[8..].copy_from_slice(&clock::monotonic_ns().to_le_bytes());
            stream.write_all(&head).and_then(|_| stream.write_all(&pixels)).map_err(|e| e.to_string())
        };
        if throughput {
            let until = Instant::now() + Duration::from_secs_f64(a.seconds + 0.5);
            let mut seq = 0u64;
            while Instant::now() < until {
                if send(seq).is_err() {
                    break; // the receiver finished counting and closed
                }
                seq += 1;
            }
        } else {
            for seq in 0..a.frames as u64 {
                send(seq)?;
                std::thread::sleep(a.interval);
            }
        }
        drop(stream);
        let r = finish(child, out)?;
        let _ = std::fs::remove_file(&socket);
        r
    };
    let mut m = parse_measured(&child_out)?;
    m.fill_ns = fill_ns;
    if !throughput && m.latencies_ns.len() < a.frames * 9 / 10 {
        return Err(format!("{transport} {w}x{h}: only {} of {} frames arrived", m.latencies_ns.len(), a.frames));
    }
    Ok(m)
}

fn wait_ready(out: &mut impl BufRead) -> Result<(), String> {
    let mut line = String::new();
    out.read_line(&mut line).map_err(|e| e.to_string())?;
    if line.trim() != "ready" {
        return Err(format!("receiver said {line:?}"));
    }
    Ok(())
}

fn finish(mut child: std::process::Child, mut out: impl BufRead) -> Result<String, String> {
    let mut text = String::new();
    out.read_to_string(&mut text).map_err(|e| e.to_string())?;
    let status = child.wait().map_err(|e| e.to_string())?;
    if !status.success() {
        return Err(format!("receiver failed: {status}"));
    }
    Ok(text)
}

fn parse_measured(text: &str) -> Result<Measured, String> {
    let mut m = Measured::default();
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("lat ") {
            m.latencies_ns = rest.split_whitespace().filter_map(|x| x.parse().ok()).collect();
        } else if let Some(rest) = line.strip_prefix("fps ") {
            m.frames_per_s = rest.trim().parse().map_err(|_| format!("fps line {line:?}"))?;
        }
    }
    Ok(m)
}

/// The receiving process: the agent's way (subscriber + listener) or the socket's, measuring on arrival.
fn receive(a: &Args) -> Result<(), String> {
    let len = a.width as usize * a.height as usize * 3;
    let mut latencies = Vec::with_capacity(a.frames);
    let throughput = a.frames == 0;
    let (mut received, started) = (0u64, Instant::now());
    let window = Duration::from_secs_f64(a.seconds);
    let check = |seq: u64, first: u8, last: u8| -> Result<(), String> {
        if first != seq as u8 || last != seq as u8 {
            return Err(format!("frame {seq} arrived torn"));
        }
        Ok(())
    };
    if a.transport == "iceoryx2" {
        let ipc = services::ipc_config(Some(&a.prefix)).map_err(|e| e.to_string())?;
        let node = services::create_node(&ipc, "bench-receiver").map_err(|e| e.to_string())?;
        let service = services::frame_service(&node, CAMERA).map_err(|e| e.to_string())?;
        let events = services::event_service(&node, &names::frame_service(CAMERA), limits::FRAME_MAX_NODES)
            .map_err(|e| e.to_string())?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(limits::FRAME_SUBSCRIBER_BUFFER)
            .create()
            .map_err(|e| format!("{e:?}"))?;
        let listener = events.listener_builder().create().map_err(|e| format!("{e:?}"))?;
        println!("ready");
        std::io::stdout().flush().map_err(|e| e.to_string())?;
        let deadline = Instant::now() + Duration::from_secs(30) + a.interval * a.frames as u32;
        let mut t0 = None;
        while Instant::now() < deadline {
            listener.timed_wait(|_| {}, Duration::from_millis(100)).map_err(|e| format!("{e:?}"))?;
            while let Some(sample) = subscriber.receive().map_err(|e| format!("{e:?}"))? {
                let now = clock::monotonic_ns();
                let h = *sample.user_header();
                let p = sample.payload();
                if p.len() != len {
                    return Err(format!("payload of {} bytes", p.len()));
                }
                check(h.sequence, p[0], p[len - 1])?;
                latencies.push(now.saturating_sub(h.capture_mono_ns));
                received += 1;
                t0.get_or_insert_with(Instant::now);
            }
            if !throughput && latencies.len() >= a.frames {
                break;
            }
            if throughput && t0.is_some_and(|t: Instant| t.elapsed() >= window) {
                break;
            }
        }
        if throughput {
            let secs = t0.map(|t| t.elapsed().as_secs_f64()).unwrap_or(f64::NAN);
            println!("fps {}", received as f64 / secs);
        }
        drop((subscriber, listener, events, service, node));
    } else {
        let mut stream = UnixStream::connect(&a.socket).map_err(|e| e.to_string())?;
        println!("ready");
        std::io::stdout().flush().map_err(|e| e.to_string())?;
        let mut head = [0u8; 16];
        let mut buf = vec![0u8; len];
        let mut t0 = None;
        loop {
            if stream.read_exact(&mut head).is_err() {
                break;
            }
            stream.read_exact(&mut buf).map_err(|e| e.to_string())?;
            let now = clock::monotonic_ns();
            let seq = u64::from_le_bytes(head[..8].try_into().map_err(|_| "header")?);
            let sent = u64::from_le_bytes(head[8..].try_into().map_err(|_| "header")?);
            check(seq, buf[0], buf[len - 1])?;
            latencies.push(now.saturating_sub(sent));
            received += 1;
            t0.get_or_insert_with(Instant::now);
            if !throughput && latencies.len() >= a.frames {
                break;
            }
            if throughput && t0.is_some_and(|t: Instant| t.elapsed() >= window) {
                break;
            }
        }
        if throughput {
            let secs = t0.map(|t| t.elapsed().as_secs_f64()).unwrap_or(f64::NAN);
            println!("fps {}", received as f64 / secs);
        }
    }
    if !throughput {
        let text: Vec<String> = latencies.iter().map(u64::to_string).collect();
        println!("lat {}", text.join(" "));
    }
    let _ = started;
    Ok(())
}
