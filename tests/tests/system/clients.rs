//! Verdict clients beyond Rust, against the Rust definition of the contract: the Python client (official iceoryx2
//! binding, `clients/python/`) receives from the real agent exactly what `failrag-agent watch` receives, and the
//! Python and C header definitions match `failrag_ipc::VerdictHeader` byte for byte.

use failrag_ipc::{Verdict, VerdictHeader};
use failrag_process::log_events;
use failrag_tests::*;
use std::mem::offset_of;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

fn python() -> Command {
    let mut cmd = Command::new("python3");
    cmd.env("PYTHONPATH", workspace_root().join("clients/python"));
    cmd
}

/// Every field of the header with its Rust offset and size.
fn rust_layout() -> Vec<(&'static str, usize, usize)> {
    macro_rules! f {
        ($name:ident, $size:expr) => {
            (stringify!($name), offset_of!(VerdictHeader, $name), $size)
        };
    }
    vec![
        f!(layout_version, 4),
        f!(revision, 4),
        f!(window_id, 8),
        f!(window_start_wall_ns, 8),
        f!(window_end_wall_ns, 8),
        f!(nearest_distance, 4),
        f!(overall_status, 4),
        f!(mode, 4),
        f!(flags, 4),
        f!(camera_id, 32),
        f!(operation, 32),
        f!(nearest_scenario, 64),
    ]
}

#[test]
fn the_python_client_receives_the_same_verdicts_as_watch() {
    let emu = OllamaEmulator::start(0, &[]).expect("emulator");
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let vlm = format!("[vlm]\nurl = {:?}\nmodel = \"qwen2.5vl:7b\"\n", emu.url());
    let d = Deployment::new(dir.path(), "pyc", &index, &vlm).expect("deployment");
    let mut agent = d.agent().expect("agent");
    agent.wait_for_log(log_events::VLM_HOST_READY, Duration::from_secs(20)).expect("vlm");
    let rust_out = dir.path().join("rust.jsonl");
    let py_out = dir.path().join("python.jsonl");
    let mut watch = d.watch(6, 90, &rust_out).expect("watch");
    let mut py = Process::spawn(
        "python-client",
        python()
            .args(["-m", "failrag_verdicts", "watch", "--camera", &d.camera, "--ipc-prefix", &d.prefix])
            .args(["--count", "6", "--timeout", "90", "--json"])
            .stdout(std::fs::File::create(&py_out).expect("out")),
    )
    .expect("python client");
    py.wait_for_log("watching verdicts of", Duration::from_secs(20)).expect("python client subscribed");
    let mut bridge = d.replay_bridge().expect("bridge");

    assert!(watch.wait(Duration::from_secs(100)).expect("watch exits").success());
    let py_status = py.wait(Duration::from_secs(100)).expect("python exits");
    assert!(py_status.success(), "python client: {py_status}");
    let rust = read_verdicts(&rust_out).expect("rust lines");
    let from_python = read_verdicts(&py_out).expect("python lines");
    assert_eq!(rust.len(), 6);
    assert_eq!(from_python, rust, "field for field the same verdicts");
    let revisions: Vec<(u64, u64)> =
        rust.iter().map(|v| (v["window_id"].as_u64().unwrap_or(0), v["revision"].as_u64().unwrap_or(0))).collect();
    assert_eq!(revisions, [(1, 1), (1, 2), (2, 1), (2, 2), (3, 1), (3, 2)]);

    // Every body matches the published JSON Schema.
    let schema = workspace_root().join("docs/verdict.schema.json");
    let check = python()
        .args(["-c", "import json, sys, jsonschema\nschema = json.load(open(sys.argv[1]))\njsonschema.Draft202012Validator.check_schema(schema)\nv = jsonschema.Draft202012Validator(schema)\nfor line in open(sys.argv[2]):\n    v.validate(json.loads(line))\nprint('valid')"])
        .arg(&schema)
        .arg(&py_out)
        .output()
        .expect("python3 with jsonschema (the CI installs it)");
    assert!(check.status.success(), "{}", String::from_utf8_lossy(&check.stderr));

    for p in [&mut bridge, &mut agent] {
        p.terminate().expect("SIGTERM");
        assert!(p.wait(Duration::from_secs(20)).expect("exits").success());
    }
}

fn sample_verdict() -> Verdict {
    serde_json::from_value(serde_json::json!({
        "schema_version": 1, "window_id": 42, "camera": "cell-7", "operation": "palletizing", "revision": 2,
        "mode": "vlm", "overall_status": "anomalous", "final": true,
        "objects": {"payload": {"status": "anomalous", "sub_failure": "dropped", "reason": "fell"}},
        "references": [{"rank": 0, "entry": 3, "operation": "palletizing", "scenario": "box_dropped_at_the_flipping_station",
            "rate_hz": 0.2, "instance": "i3", "distance": 0.125}],
        "window": {"start_wall_ns": 1_700_000_000_000_000_000u64, "end_wall_ns": 1_700_000_025_000_000_000u64,
            "first_sequence": 10, "last_sequence": 15, "frames": 6, "rate_hz": 0.2},
        "latency": {"compose_ms": 1.0, "embed_ms": 2.0, "retrieve_ms": 0.1, "total_ms": 4.0},
        "model": {"name": "m", "sha256": "00", "input_size": 224, "embedding_dim": 512},
        "index": {"path": "x.fidx", "content_id": "ab", "entries": 9, "metric": "cosine"},
        "retrieval": {"winner": "box_dropped_at_the_flipping_station", "votes": 1, "margin": 0.0, "mode": "composite",
            "open_set": {"matched": false, "max_distance": 0.1, "nearest_distance": 0.125,
                "nearest_scenario": "box_dropped_at_the_flipping_station"}}
    }))
    .expect("a verdict")
}

fn header_bytes(h: &VerdictHeader) -> Vec<u8> {
    // SAFETY: VerdictHeader is #[repr(C)], Copy, and has no padding (its size is the sum of its fields', checked
    // below), so all 176 bytes are initialised.
    unsafe {
        std::slice::from_raw_parts((h as *const VerdictHeader).cast::<u8>(), std::mem::size_of::<VerdictHeader>())
    }
    .to_vec()
}

const PY_DECODE: &str = r#"
import ctypes, json, sys
from failrag_verdicts import contract
layout = [[name, getattr(contract.VerdictHeader, name).offset, getattr(contract.VerdictHeader, name).size]
          for name, _ in contract.VerdictHeader._fields_]
out = {"size": ctypes.sizeof(contract.VerdictHeader), "align": ctypes.alignment(contract.VerdictHeader),
       "type_name": contract.VerdictHeader.type_name(), "layout": layout}
try:
    h = contract.decode_header(open(sys.argv[1], "rb").read())
    out["header"] = {"window_id": h.window_id, "revision": h.revision, "final": bool(h.flags & contract.FLAG_FINAL),
                     "unmatched": bool(h.flags & contract.FLAG_UNMATCHED),
                     "status": contract.STATUS[h.overall_status], "mode": contract.MODE[h.mode],
                     "distance": h.nearest_distance, "start": h.window_start_wall_ns, "end": h.window_end_wall_ns,
                     "camera": contract.fixed_str(h.camera_id), "operation": contract.fixed_str(h.operation),
                     "nearest": contract.fixed_str(h.nearest_scenario)}
except contract.IncompatibleAgent as e:
    out["incompatible"] = str(e)
print(json.dumps(out))
"#;

fn python_decode(path: &Path) -> serde_json::Value {
    let out = python().args(["-c", PY_DECODE]).arg(path).output().expect("python3");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("json")
}

#[test]
fn a_rust_header_reads_the_same_in_python_and_c_and_a_changed_layout_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let v = sample_verdict();
    let header = VerdictHeader::summarise(&v);
    let raw = dir.path().join("header.bin");
    std::fs::write(&raw, header_bytes(&header)).expect("write");
    let layout = rust_layout();
    assert_eq!(layout.iter().map(|f| f.2).sum::<usize>(), std::mem::size_of::<VerdictHeader>(), "no padding");

    // Python (ctypes).
    let py = python_decode(&raw);
    assert_eq!(py["size"], 176);
    assert_eq!(py["align"], std::mem::align_of::<VerdictHeader>());
    assert_eq!(py["type_name"], "failrag::VerdictHeader/v1");
    let py_layout: Vec<(String, usize, usize)> = serde_json::from_value(py["layout"].clone()).expect("layout");
    let rust_names: Vec<(String, usize, usize)> = layout.iter().map(|(n, o, s)| (n.to_string(), *o, *s)).collect();
    assert_eq!(py_layout, rust_names, "Python fields, offsets and sizes are Rust's");
    let h = &py["header"];
    assert_eq!((h["window_id"].clone(), h["revision"].clone(), h["final"].clone()), (42.into(), 2.into(), true.into()));
    assert_eq!(h["unmatched"], true, "the open-set flag");
    assert_eq!((h["status"].as_str(), h["mode"].as_str()), (Some("anomalous"), Some("vlm")));
    assert_eq!(h["distance"], 0.125);
    assert_eq!(h["start"], 1_700_000_000_000_000_000u64);
    assert_eq!((h["camera"].as_str(), h["operation"].as_str()), (Some("cell-7"), Some("palletizing")));
    assert_eq!(h["nearest"], "box_dropped_at_the_flipping_station");

    // C: the header's static asserts compile, its layout is Rust's, and it decodes the same bytes.
    let exe = dir.path().join("layout_check");
    let c_dir = workspace_root().join("clients/c");
    let cc = Command::new("cc")
        .args(["-std=c11", "-Wall", "-Wextra", "-Werror", "-o"])
        .arg(&exe)
        .arg(c_dir.join("layout_check.c"))
        .output()
        .expect("a C compiler (cc)");
    assert!(cc.status.success(), "{}", String::from_utf8_lossy(&cc.stderr));
    let out = Command::new(&exe).arg(&raw).output().expect("runs");
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[0], format!("size 176 {}", std::mem::align_of::<VerdictHeader>()));
    for (i, (name, offset, size)) in layout.iter().enumerate() {
        assert_eq!(lines[i + 1], format!("{name} {offset} {size}"), "C layout of {name}");
    }
    for expected in [
        "window_id=42",
        "revision=2",
        "final=1",
        "unmatched=1",
        "status=1",
        "mode=1",
        "distance=0.125000",
        "camera=cell-7",
        "nearest=box_dropped_at_the_flipping_station",
    ] {
        assert!(lines.contains(&expected), "C decodes {expected}: {text}");
    }

    // A writer of another layout version: refused by both, not misread.
    let mut newer = header;
    newer.layout_version = 2;
    std::fs::write(&raw, header_bytes(&newer)).expect("write");
    let py = python_decode(&raw);
    assert!(py["header"].is_null(), "{py}");
    assert!(py["incompatible"].as_str().unwrap_or("").contains("layout version 2"), "{py}");
    let out = Command::new(&exe).arg(&raw).output().expect("runs");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("layout version 2"));
    // A truncated header is refused too.
    std::fs::write(&raw, &header_bytes(&header)[..100]).expect("write");
    assert!(python_decode(&raw)["incompatible"].as_str().unwrap_or("").contains("100 bytes"));
}

/// An agent of another contract version publishes `failrag::VerdictHeader/v2`: the Python client's open fails with
/// `IncompatibleAgent` instead of reading v2 headers as v1.
#[test]
fn the_python_client_refuses_a_service_of_another_header_type() {
    let guard = ShmPrefix::new("pyv2");
    let prefix = guard.0.clone();
    let script = r#"
import ctypes, sys
import iceoryx2 as iox
from failrag_verdicts import VerdictSubscriber, IncompatibleAgent, contract
from failrag_verdicts.client import ipc_config

class HeaderV2(contract.VerdictHeader):
    @staticmethod
    def type_name():
        return "failrag::VerdictHeader/v2"

prefix, camera = sys.argv[1], "cam"
node = iox.NodeBuilder.new().config(ipc_config(prefix)).create(iox.ServiceType.Ipc)
service = (node.service_builder(iox.ServiceName.new(contract.verdict_service_name(camera)))
    .publish_subscribe(iox.Slice[ctypes.c_uint8]).user_header(HeaderV2).create())
try:
    VerdictSubscriber(camera, prefix)
    print("opened")
except IncompatibleAgent as e:
    print("incompatible:", e)
"#;
    let out = python().args(["-c", script, &prefix]).output().expect("python3");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.starts_with("incompatible:"), "{stdout}");
}
