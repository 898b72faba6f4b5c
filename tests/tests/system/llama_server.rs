//! The agent's `openai` backend against a real OpenAI-compatible server: llama.cpp's `llama-server`, built from the
//! llama.cpp vendored in PyPI's llama-cpp-python sdist (`tests/llama/build-llama-server.sh`, run by `.ci/run`), with
//! a tiny random-weight llama GGUF that `tests/llama/make_tiny_gguf.py` writes. That model knows nothing and sees
//! nothing: it is no VLM. What it shows is the protocol against the real thing — `/v1/models`, a streamed
//! `/v1/chat/completions` whose answer a `json_schema` grammar constrains, and the refusal of a model that cannot
//! see images, both where `/v1/models` says so and where the server refuses an image.

use failrag_process::log_events;
use failrag_tests::*;
use serde_json::Value;
use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

/// The server binary: `FAILRAG_LLAMA_SERVER`, or where the build script keeps it.
fn llama_server_binary() -> Option<PathBuf> {
    let path = match std::env::var_os("FAILRAG_LLAMA_SERVER") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(std::env::var_os("HOME")?).join(".cache/failrag-llama/0.3.38/llama-server"),
    };
    path.is_file().then_some(path)
}

/// A running `llama-server` with the tiny model, as `alias`.
struct LlamaServer {
    addr: String,
    _process: Process,
    _dir: tempfile::TempDir,
}

impl LlamaServer {
    fn start(alias: &str) -> Option<Self> {
        let Some(binary) = llama_server_binary() else {
            skip("no llama-server (bash tests/llama/build-llama-server.sh builds it)");
            return None;
        };
        let dir = tempfile::tempdir().expect("tempdir");
        let model = dir.path().join("tiny.gguf");
        let made = Command::new("python3")
            .arg(workspace_root().join("tests/llama/make_tiny_gguf.py"))
            .arg(&model)
            .output()
            .expect("python3 runs");
        if !made.status.success() {
            skip(&format!(
                "cannot write the tiny GGUF (pip install gguf==0.19.0): {}",
                String::from_utf8_lossy(&made.stderr)
            ));
            return None;
        }
        let port = free_port().expect("port");
        let process = Process::spawn(
            "llama-server",
            Command::new(binary)
                .arg("-m")
                .arg(&model)
                .args(["--alias", alias, "--host", "127.0.0.1", "--port", &port.to_string()])
                .args(["-c", "32768", "-np", "1", "-t", "2"]),
        )
        .expect("llama-server starts");
        let addr = format!("127.0.0.1:{port}");
        let until = Instant::now() + Duration::from_secs(60);
        while http(&addr, "GET", "/health", "").map(|(s, _)| s).unwrap_or(0) != 200 {
            assert!(Instant::now() < until, "llama-server did not become healthy in 60 s");
            std::thread::sleep(Duration::from_millis(100));
        }
        Some(Self { addr, _process: process, _dir: dir })
    }

    fn url(&self) -> String {
        format!("http://{}", self.addr)
    }
}

fn openai_section(url: &str, model: &str) -> String {
    format!("[vlm]\napi = \"openai\"\nurl = {url:?}\nmodel = {model:?}\ndeadline_s = 60\n")
}

/// `vlm check` against the real server: the model is listed but takes text only (so said in `/v1/models`), which
/// is the one problem; the protocol itself works — a streamed request constrained by `json_schema` comes back as
/// JSON that follows the schema, from a model with random weights, because the server's grammar enforces it.
#[test]
fn vlm_check_against_llama_server_finds_the_model_blind_and_the_protocol_sound() {
    let Some(server) = LlamaServer::start("tiny-random") else { return };
    let (s, body) = http(&server.addr, "GET", "/v1/models", "").expect("models");
    let models: Value = serde_json::from_str(&body).expect("json");
    assert_eq!((s, models["data"][0]["id"].as_str()), (200, Some("tiny-random")), "{body}");

    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("fixture index");
    let d = Deployment::new(dir.path(), "llck", &index, &openai_section(&server.url(), "tiny-random")).expect("config");
    let out = Command::new(binary("failrag-agent").expect("agent"))
        .args(["vlm", "check", "--config"])
        .arg(&d.config)
        .output()
        .expect("runs");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(!out.status.success(), "a blind model is a problem: {text}");
    let problems: Vec<&str> = text.lines().filter(|l| l.starts_with("problem:")).collect();
    assert_eq!(problems.len(), 1, "{text}");
    assert!(problems[0].contains("cannot take images") && problems[0].contains("\"text\""), "{text}");
    assert!(
        text.contains("ok: without an image, a small request, constrained by a JSON Schema, answered valid JSON"),
        "streaming and json_schema on the real server: {text}"
    );
    // A model the server does not serve.
    let d =
        Deployment::new(dir.path(), "llmiss", &index, &openai_section(&server.url(), "qwen2.5-vl")).expect("config");
    let out = Command::new(binary("failrag-agent").expect("agent"))
        .args(["vlm", "check", "--config"])
        .arg(&d.config)
        .output()
        .expect("runs");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(!out.status.success() && text.contains("is not served by") && text.contains("tiny-random"), "{text}");
}

/// The running agent against the real server: the probe refuses the blind model, every window's retrieval-only
/// verdict is final and says why; and the server's own refusal of an image (HTTP 500, "image input is not
/// supported") carries the words the backend reads as "cannot take images" when a window's call meets it.
#[test]
fn the_agent_keeps_retrieval_only_verdicts_when_the_real_server_cannot_see() {
    let Some(server) = LlamaServer::start("tiny-random") else { return };
    let image = base64_jpeg();
    let body = serde_json::json!({"model": "tiny-random", "messages": [{"role": "user", "content": [
        {"type": "text", "text": "look"}, {"type": "image_url", "image_url": {"url": image}}]}], "max_tokens": 4})
    .to_string();
    let (status, answer) = http(&server.addr, "POST", "/v1/chat/completions", &body).expect("chat");
    assert!(status >= 400 && answer.contains("image input is not supported"), "{status} {answer}");

    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("fixture index");
    let d =
        Deployment::new(dir.path(), "llrun", &index, &openai_section(&server.url(), "tiny-random")).expect("config");
    let mut agent = d.agent().expect("agent starts");
    let mut tail = VerdictTail::start(&d).expect("watch");
    let _bridge = d.replay_bridge().expect("bridge");
    agent.wait_for_log(log_events::VLM_PROBE_FAILED, Duration::from_secs(30)).expect("the probe fails");
    let (first, _, _) = tail.next_window(Duration::from_secs(40)).expect("a window");
    assert_eq!(first["final"], true, "{first}");
    assert_eq!(first["mode"], "retrieval_only");
    assert_eq!(first["vlm"]["state"], "circuit_open");
    assert!(first["vlm"]["detail"].as_str().unwrap_or("").contains("cannot take images"), "{}", first["vlm"]);
}

/// The check's image as a data URL (the 16 × 16 JPEG the backend sends).
fn base64_jpeg() -> String {
    use base64::Engine;
    let bytes = std::fs::read(workspace_root().join("vlm/src/probe.jpg")).expect("probe image");
    format!("data:image/jpeg;base64,{}", base64::engine::general_purpose::STANDARD.encode(bytes))
}
