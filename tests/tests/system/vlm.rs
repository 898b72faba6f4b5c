//! The VLM stage through the real processes: the bridge replays labelled windows, the agent publishes a
//! retrieval-only revision 1 and a final revision 2 per window, and `failrag-ollama-emulator` plays the VLM host
//! — healthy, faulty, refusing, down and back — in both protocols the agent speaks (`api = "ollama"`, Ollama's
//! native API, and `api = "openai"`, the OpenAI chat-completions protocol), with the same faults.

use failrag_process::log_events;
use failrag_tests::*;
use serde_json::Value;
use std::process::Command;
use std::time::Duration;

const SCENARIOS: [&str; 3] = ["normal", "box_dropped", "box_upside_down"];

fn scenario_of(window: &Value) -> &'static str {
    let id = window["window_id"].as_u64().expect("window id");
    SCENARIOS[((id - 1) % 3) as usize]
}

fn ground_truth(scenario: &str) -> Value {
    let path = workspace_root().join(format!("tests/fixtures/dataset/pick_place/{scenario}/ground_truth.json"));
    serde_json::from_str(&std::fs::read_to_string(path).expect("ground truth")).expect("json")
}

/// VmHWM of a process: its peak resident memory so far.
fn peak_rss_kb(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("proc status");
    let line = status.lines().find(|l| l.starts_with("VmHWM:")).expect("VmHWM");
    line.split_whitespace().nth(1).and_then(|n| n.parse().ok()).expect("kB")
}

fn vlm_section(url: &str, extra: &str) -> String {
    vlm_section_api("ollama", url, extra)
}

fn vlm_section_api(api: &str, url: &str, extra: &str) -> String {
    format!("[vlm]\napi = {api:?}\nurl = {url:?}\nmodel = \"qwen2.5vl:7b\"\n{extra}")
}

/// Fields drop in this order: the processes stop (SIGTERM) before the deployment removes what is left of its prefix.
struct Cell {
    agent: Process,
    tail: VerdictTail,
    bridge: Process,
    d: Deployment,
    _dir: tempfile::TempDir,
}

fn cell(tag: &str, vlm: &str) -> Cell {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("fixture index");
    let d = Deployment::new(dir.path(), tag, &index, vlm).expect("deployment");
    let agent = d.agent().expect("agent starts");
    let tail = VerdictTail::start(&d).expect("watch");
    let bridge = d.replay_bridge().expect("bridge");
    Cell { _dir: dir, d, agent, tail, bridge }
}

#[test]
fn vlm_rag_refines_every_window_with_the_retrieved_context() {
    vlm_rag_refines_every_window("vrag", "ollama", &[]);
}

#[test]
fn vlm_rag_refines_every_window_over_the_openai_protocol() {
    vlm_rag_refines_every_window("vragoa", "openai", &[]);
}

/// A server that refuses `response_format: json_schema` (llama-cpp-python's): the warm-up finds out once, logs it,
/// and the windows are asked with `json_object` and the schema.
#[test]
fn an_openai_server_without_json_schema_gets_json_object_and_the_schema() {
    let c = vlm_rag_refines_every_window("vragjo", "openai", &["--reject-json-schema"]);
    assert_eq!(c.agent.count_logged("refused response_format json_schema"), 1, "detected once and logged");
}

fn vlm_rag_refines_every_window(tag: &str, api: &str, emulator_args: &[&str]) -> Cell {
    let emu = OllamaEmulator::start(0, emulator_args).expect("emulator");
    let mut c = cell(tag, &vlm_section_api(api, &emu.url(), "deadline_s = 10\n"));
    c.agent.wait_for_log(log_events::VLM_HOST_READY, Duration::from_secs(20)).expect("probe and warm-up");
    for _ in 0..3 {
        let (first, last, between) = c.tail.next_window(Duration::from_secs(40)).expect("a window");
        let scenario = scenario_of(&first);
        assert_eq!(first["revision"], 1);
        assert_eq!(first["mode"], "retrieval_only");
        assert_eq!(first["final"], false, "a VLM revision follows");
        assert_eq!(first["vlm"]["state"], "pending");
        assert_eq!(first["retrieval"]["winner"], scenario);
        assert_eq!(last["revision"], 2);
        assert_eq!(last["final"], true);
        assert_eq!(last["mode"], "vlm", "{last}");
        assert_eq!(last["vlm"]["state"], "answered");
        assert_eq!(last["vlm"]["with_context"], true);
        assert_eq!(last["vlm"]["requests"], 1);
        assert!(between < 10.0, "final revision {between:.1} s after the first, deadline 10 s");
        // The emulator answers the ground truth of the reference nearest in pixels: the replayed scenario's.
        let gt = ground_truth(scenario);
        for (object, expected) in gt.as_object().expect("object") {
            for field in ["status", "sub_failure", "reason"] {
                assert_eq!(
                    last["objects"][object][field], expected[field],
                    "window {} {object}.{field}",
                    last["window_id"]
                );
            }
        }
        assert_eq!(last["overall_status"], gt["overall_operation"]["status"]);
        assert!(last["latency"]["vlm_ms"].as_f64().expect("vlm_ms") > 0.0);
    }
    let stats = emu.stats().expect("stats");
    assert_eq!(stats["last_images"], 4, "top-3 thumbnails and the window: {stats}");
    assert_eq!(stats["truncated"], 0, "num_ctx fits the whole chat: {stats}");
    if api == "ollama" {
        assert!(stats["load_requests"].as_u64() >= Some(1), "warm-up load: {stats}");
        let ready = c.agent.seen.iter().find(|l| l.contains("VLM host ready")).cloned().expect("ready line");
        let logged_ctx =
            ready.split("num_ctx=").nth(1).and_then(|s| s.split_whitespace().next()).expect("num_ctx field");
        assert_eq!(stats["last_num_ctx"].to_string(), logged_ctx, "the sized num_ctx is what is sent");
    } else {
        // No load request on this protocol: the warm-up is one small constrained chat with an image.
        assert_eq!(stats["load_requests"], 0, "{stats}");
        assert!(stats["chat_requests"].as_u64() >= Some(4), "the warm-up and three windows: {stats}");
    }
    assert!(stats["last_prompt_eval_count"].as_u64().expect("count") <= stats["last_num_ctx"].as_u64().expect("ctx"));
    c.agent.terminate().expect("SIGTERM");
    assert!(c.agent.wait(Duration::from_secs(20)).expect("exits").success());
    c
}

#[test]
fn plain_vlm_mode_sends_only_the_window() {
    let emu = OllamaEmulator::start(0, &[]).expect("emulator");
    let mut c = cell("vplain", &vlm_section(&emu.url(), "with_context = false\n"));
    c.agent.wait_for_log(log_events::VLM_HOST_READY, Duration::from_secs(20)).expect("ready");
    let (_, last, _) = c.tail.next_window(Duration::from_secs(40)).expect("a window");
    assert_eq!(last["mode"], "vlm");
    assert_eq!(last["vlm"]["with_context"], false);
    // Without references the emulator cannot compare, and says unknown for every object.
    assert_eq!(last["overall_status"], "unknown", "{last}");
    assert_eq!(emu.stats().expect("stats")["last_images"], 1);
}

/// One agent, the emulator's fault switched between windows. The breaker is set never to open, so every fault is a
/// call; each window still gets its final revision by its deadline.
#[test]
fn every_fault_gets_a_final_verdict_with_its_reason_by_the_deadline() {
    fault_suite("vfault", "ollama");
}

/// The same faults over the OpenAI protocol: server-sent events, `{"error": {…}}` objects, `[DONE]`.
#[test]
fn every_fault_over_the_openai_protocol_gets_a_final_verdict_by_the_deadline() {
    fault_suite("vfaultoa", "openai");
}

fn fault_suite(tag: &str, api: &str) {
    let emu = OllamaEmulator::start(0, &["--delay-first-byte", "4", "--stall", "3"]).expect("emulator");
    let vlm = vlm_section_api(
        api,
        &emu.url(),
        "deadline_s = 3.5\nfirst_byte_timeout_s = 1.5\nchunk_timeout_s = 1\nfailures_to_open = 1000\nnum_predict = 60000\n",
    );
    let mut c = cell(tag, &vlm);
    c.agent.wait_for_log(log_events::VLM_HOST_READY, Duration::from_secs(20)).expect("ready");
    let peak_before = peak_rss_kb(c.agent.child.id());
    let cases: [(&str, &str, &str, u64); 20] = [
        // Answers and error texts too long for a verdict body: cut to fit, revision 2 still published.
        ("huge-answer", "answered", "", 1),
        ("huge-error", "server_error", "model runner failed: øø", 1),
        // Streams without end: bounded while read, ended long before the deadline.
        ("endless-line", "server_error", "a streamed line longer than 1048576 bytes", 1),
        ("endless-stream", "server_error", "the answer grew past 1048576 bytes", 1),
        // A byte every 200 ms: no line is ever complete, so the idle limit between chunks ends it.
        ("drip", "timeout", "between two chunks", 1),
        ("busy", "server_error", "server busy, please try again.  maximum pending requests exceeded", 1),
        // A gateway's rate limit and a busy host that says when to come back: the wait is honoured (the suite waits
        // it out before the next case).
        ("rate-limit", "server_error", "HTTP 429: rate limit reached", 1),
        ("retry-after", "server_error", "(retry after 2 s)", 1),
        ("crash", "server_error", "HTTP 500", 1),
        ("error-after-200", "server_error", "model runner has unexpectedly stopped", 1),
        ("drop-before-response", "server_error", "", 1),
        ("drop-mid-stream", "server_error", "", 1),
        ("malformed-stream", "server_error", "not JSON", 1),
        ("malformed-json", "invalid_answer", "not valid JSON", 2),
        ("schema-violation", "invalid_answer", "is missing", 2),
        ("invalid-once", "answered", "", 2),
        ("slow-first-byte", "timeout", "", 1),
        ("stall", "timeout", "between two chunks", 1),
        ("hang", "timeout", "", 1),
        ("none", "answered", "", 1),
    ];
    for (fault, state, detail, requests) in cases {
        emu.set_fault(fault).expect("fault");
        let (first, last, between) =
            c.tail.next_window(Duration::from_secs(40)).unwrap_or_else(|e| panic!("{fault}: {e}"));
        assert_eq!(first["revision"], 1, "{fault}");
        assert_eq!(last["revision"], 2, "{fault}: {last}");
        assert_eq!(last["vlm"]["state"], state, "{fault}: {}", last["vlm"]);
        assert!(last["vlm"]["detail"].as_str().unwrap_or("").contains(detail), "{fault}: {}", last["vlm"]);
        assert_eq!(last["vlm"]["requests"], requests, "{fault}: {}", last["vlm"]);
        let expected_mode = if state == "answered" { "vlm" } else { "retrieval_only" };
        assert_eq!(last["mode"], expected_mode, "{fault}");
        if state != "answered" {
            assert_eq!(last["objects"], first["objects"], "{fault}: the retrieval-only answer stands");
        }
        assert!(between <= 3.5 + 1.0, "{fault}: final revision {between:.2} s after the first, deadline 3.5 s");
        if fault == "huge-answer" {
            for (object, o) in last["objects"].as_object().expect("objects") {
                let reason = o["reason"].as_str().expect("reason");
                assert!(reason.ends_with('…') && reason.len() <= 4096, "{object}: cut to fit: {} bytes", reason.len());
            }
        }
        if fault == "huge-error" {
            assert!(last["vlm"]["detail"].as_str().expect("detail").ends_with('…'), "cut to fit");
        }
        if fault == "rate-limit" || fault == "retry-after" {
            std::thread::sleep(Duration::from_secs(2));
        }
    }
    // The endless streams were read in bounded buffers: 12 MB/s for seconds did not reach the agent's memory.
    let growth_kb = peak_rss_kb(c.agent.child.id()).saturating_sub(peak_before);
    assert!(growth_kb < 16 * 1024, "peak resident memory grew by {growth_kb} kB over the faults");
    assert!(c.agent.child.try_wait().expect("status").is_none(), "the agent survived every fault");
    c.agent.terminate().expect("SIGTERM");
    assert!(c.agent.wait(Duration::from_secs(20)).expect("exits").success());
    for p in [&mut c.tail.process, &mut c.bridge] {
        p.terminate().expect("SIGTERM");
        assert!(p.wait(Duration::from_secs(10)).expect("exits").success());
    }
    assert!(c.d.leftover_shm().is_empty(), "{:?}", c.d.leftover_shm());
}

/// The host is down at start, comes up, goes down and comes back: the breaker opens, probes with backoff, and the
/// agent resumes by itself each time, without a restart.
#[test]
fn the_agent_resumes_by_itself_when_the_host_comes_back() {
    let port = free_port().expect("port");
    let url = format!("http://127.0.0.1:{port}");
    let mut c = cell(
        "vback",
        &vlm_section(&url, "deadline_s = 3\nfailures_to_open = 2\nretry_initial_s = 0.3\nretry_max_s = 1\n"),
    );
    c.agent.wait_for_log(log_events::VLM_PROBE_FAILED, Duration::from_secs(10)).expect("probe fails");
    let (first, _, _) = c.tail.next_window(Duration::from_secs(30)).expect("window");
    assert_eq!(first["final"], true, "no call while the circuit is open: {first}");
    assert_eq!(first["vlm"]["state"], "circuit_open");
    assert_eq!(first["mode"], "retrieval_only");

    let emu = OllamaEmulator::start(port, &[]).expect("emulator on the same port");
    c.agent.wait_for_log(log_events::VLM_HOST_READY, Duration::from_secs(10)).expect("probed again");
    let (_, last, _) = c.tail.next_window(Duration::from_secs(30)).expect("window");
    assert_eq!(last["mode"], "vlm", "{last}");

    drop(emu); // killed
    let mut states = Vec::new();
    for _ in 0..4 {
        let (_, last, _) = c.tail.next_window(Duration::from_secs(30)).expect("window");
        states.push(last["vlm"]["state"].as_str().unwrap_or("").to_string());
        if last["vlm"]["state"] == "circuit_open" {
            break;
        }
    }
    assert_eq!(states.last().map(String::as_str), Some("circuit_open"), "the breaker opens: {states:?}");
    assert!(states.iter().all(|s| ["server_error", "unreachable", "circuit_open"].contains(&s.as_str())), "{states:?}");
    c.agent.wait_for_log(log_events::VLM_CIRCUIT_OPENED, Duration::from_secs(1)).expect("logged");

    let _emu = OllamaEmulator::start(port, &[]).expect("emulator back");
    c.agent.wait_for_logged(log_events::VLM_HOST_READY, 2, Duration::from_secs(10)).expect("ready again");
    let (_, last, _) = c.tail.next_window(Duration::from_secs(30)).expect("window");
    assert_eq!(last["mode"], "vlm", "resumed without a restart: {last}");
    assert!(c.agent.child.try_wait().expect("status").is_none(), "same agent process");
}

/// Hosts that will not serve: every window's retrieval-only verdict is final and says why.
fn refused(tag: &str, emulator_args: &[&str], vlm_extra: &str, reason: &str) {
    let emu = OllamaEmulator::start(0, emulator_args).expect("emulator");
    let section = format!("[vlm]\nurl = {:?}\n{vlm_extra}", emu.url());
    refused_with(tag, &section, reason);
    assert_eq!(emu.stats().expect("stats")["chat_requests"], 0, "no chat with a host that failed its probe");
}

fn refused_with(tag: &str, section: &str, reason: &str) -> Cell {
    let mut c = cell(tag, section);
    c.agent.wait_for_log(reason, Duration::from_secs(15)).expect("the refusal is logged");
    let (first, _, _) = c.tail.next_window(Duration::from_secs(30)).expect("window");
    assert_eq!(first["final"], true, "{first}");
    assert_eq!(first["vlm"]["state"], "circuit_open", "{first}");
    assert!(first["vlm"]["detail"].as_str().unwrap_or("").contains(reason), "{}", first["vlm"]);
    c
}

#[test]
fn a_model_without_vision_is_refused() {
    refused("vtext", &[], "model = \"llama3.2:3b\"\n", "cannot see images");
}

#[test]
fn a_model_the_host_does_not_have_is_refused() {
    refused("vmiss", &[], "model = \"qwen2.5vl:72b\"\n", "not found");
}

#[test]
fn a_proxy_that_wants_a_token_is_refused_without_one_and_served_with_it() {
    refused("vnotok", &["--require-token", "s3cret-token"], "model = \"qwen2.5vl:7b\"\n", "HTTP 401");

    let emu = OllamaEmulator::start(0, &["--require-token", "s3cret-token"]).expect("emulator");
    let dir = tempfile::tempdir().expect("tempdir");
    let token = dir.path().join("ollama-token");
    std::fs::write(&token, "s3cret-token\n").expect("token");
    let mut c = cell("vtok", &vlm_section(&emu.url(), &format!("token_file = {token:?}\n")));
    c.agent.wait_for_log(log_events::VLM_HOST_READY, Duration::from_secs(15)).expect("ready with the token");
    let (_, last, _) = c.tail.next_window(Duration::from_secs(30)).expect("window");
    assert_eq!(last["mode"], "vlm");
    c.agent.terminate().expect("SIGTERM");
    let lines = c.agent.all_lines().to_vec();
    assert!(!lines.iter().any(|l| l.contains("s3cret")), "the token is never logged");
}

/// Over the OpenAI protocol: a model the server does not list, a text-only model (which `/v1/models` does not tell
/// apart: the warm-up's image is refused), and a token the server wants.
#[test]
fn openai_hosts_that_will_not_serve_say_why() {
    let emu = OllamaEmulator::start(0, &[]).expect("emulator");
    let section = |model: &str| format!("[vlm]\napi = \"openai\"\nurl = {:?}\nmodel = {model:?}\n", emu.url());
    drop(refused_with("voamiss", &section("qwen2.5vl:72b"), "is not served by"));
    let text = refused_with("voatext", &section("llama3.2:3b"), "cannot take images");
    assert!(text.agent.count_logged("is not a multimodal model") > 0, "the server's own words are kept");
    drop(text);
    let guarded = OllamaEmulator::start(0, &["--require-token", "s3cret-token"]).expect("emulator");
    let section = format!("[vlm]\napi = \"openai\"\nurl = {:?}\nmodel = \"qwen2.5vl:7b\"\n", guarded.url());
    drop(refused_with("voanotok", &section, "HTTP 401"));
}

/// `failrag-agent vlm check` against the emulator in both protocols: a healthy host passes with its latency; each
/// problem is one line and a non-zero exit.
#[test]
fn vlm_check_names_each_problem_in_one_line() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("fixture index");
    let healthy = OllamaEmulator::start(0, &[]).expect("emulator");
    let guarded = OllamaEmulator::start(0, &["--require-token", "s3cret-token"]).expect("emulator");
    let broken = OllamaEmulator::start(0, &["--fault", "schema-violation"]).expect("emulator");
    let busy = OllamaEmulator::start(0, &["--fault", "rate-limit"]).expect("emulator");
    let closed = format!("http://127.0.0.1:{}", free_port().expect("port"));
    let check = |name: &str, section: &str| {
        let d = Deployment::new(dir.path(), name, &index, section).expect("deployment");
        let out = Command::new(binary("failrag-agent").expect("agent"))
            .args(["vlm", "check", "--config"])
            .arg(&d.config)
            .output()
            .expect("runs");
        let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        (out.status.success(), text)
    };
    // `config check` calls no host, and says which command does.
    let d = Deployment::new(dir.path(), "vckcfg", &index, &vlm_section_api("openai", &closed, "")).expect("deployment");
    let out = Command::new(binary("failrag-agent").expect("agent"))
        .args(["config", "check"])
        .arg(&d.config)
        .output()
        .expect("runs");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    assert!(text.contains("(openai)") && text.contains("failrag-agent vlm check --config"), "{text}");
    drop(d);
    for api in ["ollama", "openai"] {
        let (ok, text) = check(&format!("vck{api}"), &vlm_section_api(api, &healthy.url(), ""));
        assert!(ok, "{api}: {text}");
        assert!(text.contains("ok: reachable") && text.contains("answered valid JSON in"), "{api}: {text}");
        assert!(!text.contains("problem:"), "{api}: {text}");
        let cases = [
            ("tok", guarded.url(), "qwen2.5vl:7b", "HTTP 401"),
            ("text", healthy.url(), "llama3.2:3b", "cannot"),
            ("miss", healthy.url(), "qwen2.5vl:72b", "not"),
            ("down", closed.clone(), "qwen2.5vl:7b", "cannot reach the VLM host"),
            ("schema", broken.url(), "qwen2.5vl:7b", "does not follow its schema"),
            ("busy", busy.url(), "qwen2.5vl:7b", "HTTP 429"),
        ];
        for (tag, url, model, expected) in cases {
            let section = format!("[vlm]\napi = {api:?}\nurl = {url:?}\nmodel = {model:?}\n");
            let (ok, text) = check(&format!("vck{tag}{api}"), &section);
            assert!(!ok, "{api} {tag}: a problem exits non-zero: {text}");
            let problems: Vec<&str> = text.lines().filter(|l| l.starts_with("problem:")).collect();
            assert!(!problems.is_empty() && problems.iter().any(|l| l.contains(expected)), "{api} {tag}: {text}");
        }
    }
}

/// The official `openai` Python client (`pip install openai`) against the emulator's OpenAI protocol: a streamed
/// and a non-streamed chat with an image and a `json_schema` response format, and a busy host's 503.
#[test]
fn the_official_openai_client_gets_schema_valid_answers() {
    let emu = OllamaEmulator::start(0, &[]).expect("emulator");
    let image = workspace_root().join("tests/fixtures/dataset/pick_place/normal/2.5hz/i0/frame-00.png");
    let script = r#"
import base64, json, sys, openai
client = openai.OpenAI(base_url=sys.argv[1] + "/v1", api_key="unused", max_retries=0)
assert "qwen2.5vl:7b" in [m.id for m in client.models.list()]
schema = {"type": "object", "required": ["payload"], "properties": {"payload": {"type": "object",
    "required": ["status", "sub_failure", "reason"], "properties": {"status": {"type": "string",
    "enum": ["normal", "anomalous", "unknown"]}, "sub_failure": {"type": "string"}, "reason": {"type": "string"}}}}}
url = "data:image/png;base64," + base64.b64encode(open(sys.argv[2], "rb").read()).decode()
msgs = [{"role": "user", "content": [{"type": "text", "text": "Fill the template."},
    {"type": "image_url", "image_url": {"url": url}}]}]
fmt = {"type": "json_schema", "json_schema": {"name": "answer_template", "schema": schema, "strict": True}}
r = client.chat.completions.create(model="qwen2.5vl:7b", messages=msgs, response_format=fmt, temperature=0)
answer = json.loads(r.choices[0].message.content)
assert answer["payload"]["status"] in ("normal", "anomalous", "unknown"), answer
assert r.choices[0].finish_reason == "stop" and r.usage.prompt_tokens > 0, r
parts = list(client.chat.completions.create(model="qwen2.5vl:7b", messages=msgs, response_format=fmt,
    temperature=0, stream=True, stream_options={"include_usage": True}))
text = "".join(p.choices[0].delta.content or "" for p in parts if p.choices)
assert json.loads(text) == answer, text
assert parts[-1].usage is not None and parts[-1].usage.completion_tokens > 0, parts[-1]
try:
    client.chat.completions.create(model="qwen2.5vl:busy", messages=msgs)
    raise SystemExit("busy host answered")
except openai.APIStatusError as e:
    assert e.status_code == 503, e
print("ok", json.dumps(answer))
"#;
    python_says_ok(script, &emu.url(), &image);
}

#[test]
fn the_emulator_follows_ollamas_protocol() {
    let emu = OllamaEmulator::start(0, &[]).expect("emulator");
    let a = emu.addr.as_str();
    assert_eq!(http(a, "GET", "/", "").expect("/"), (200, "Ollama is running".into()));
    let (s, b) = http(a, "GET", "/api/version", "").expect("version");
    assert_eq!((s, serde_json::from_str::<Value>(&b).expect("json")["version"].clone()), (200, "0.12.0".into()));
    assert_eq!(http(a, "POST", "/api/chat", "").expect("empty").0, 400);
    let (s, b) = http(a, "POST", "/api/chat", r#"{"model":"qwen2.5vl:7b","messages":[{"role":"user","content":"x","images":["data:image/png;base64,AAAA"]}]}"#).expect("b64");
    assert_eq!((s, b.as_str()), (400, r#"{"error":"illegal base64 data at input byte 4"}"#));
    let (s, b) = http(a, "POST", "/api/chat", r#"{"model":"nope","messages":[]}"#).expect("404");
    assert_eq!((s, b.as_str()), (404, r#"{"error":"model 'nope' not found"}"#));
    assert_eq!(
        http(a, "POST", "/api/chat", r#"{"model":"qwen2.5vl:7b","think":true,"messages":[]}"#).expect("think").0,
        400
    );
    assert_eq!(
        http(a, "POST", "/api/chat", r#"{"model":"qwen2.5vl:7b","format":"yaml","messages":[]}"#).expect("format").0,
        500
    );
    let (s, b) =
        http(a, "POST", "/api/chat", r#"{"model":"qwen2.5vl:7b","options":{"stop":"x"},"messages":[]}"#).expect("opt");
    assert_eq!((s, b.as_str()), (500, r#"{"error":"option \"stop\" must be of type array"}"#));
    assert_eq!(http(a, "GET", "/api/nothing", "").expect("404").0, 404);
    assert_eq!(http(a, "GET", "/api/chat", "").expect("405").0, 405);
    // Load-only, streamed by default: one NDJSON line, done_reason load, metrics in ns.
    let (s, b) = http(a, "POST", "/api/chat", r#"{"model":"qwen2.5vl:7b","messages":[],"options":{"num_ctx":8192}}"#)
        .expect("load");
    assert_eq!(s, 200);
    assert!(b.contains(r#""done_reason":"load""#) && b.contains(r#""load_duration":41000000"#), "{b}");
    // The same model and num_ctx again: already loaded, so load_duration (zero) is left out.
    let (_, b) = http(
        a,
        "POST",
        "/api/chat",
        r#"{"model":"qwen2.5vl:7b","messages":[],"stream":false,"options":{"num_ctx":8192}}"#,
    )
    .expect("again");
    let v: Value = serde_json::from_str(&b).expect("one JSON object when stream is false");
    assert_eq!(v["done_reason"], "load");
    assert!(v.get("load_duration").is_none(), "{b}");
    let (_, b) = http(a, "GET", "/api/ps", "").expect("ps");
    assert!(b.contains(r#""context_length":8192"#), "the loaded model and its num_ctx: {b}");
    let (_, b) =
        http(a, "POST", "/api/chat", r#"{"model":"qwen2.5vl:7b","messages":[],"keep_alive":0}"#).expect("unload");
    assert!(b.contains(r#""done_reason":"unload""#), "{b}");
    let (_, b) = http(a, "GET", "/api/ps", "").expect("ps");
    assert_eq!(b, r#"{"models":[]}"#, "unloaded");
    let (_, b) = http(a, "POST", "/api/show", r#"{"model":"llama3.2:3b"}"#).expect("show");
    assert_eq!(
        serde_json::from_str::<Value>(&b).expect("json")["capabilities"],
        serde_json::json!(["completion", "tools"])
    );
}

#[test]
fn the_emulator_guards_the_host_header_like_a_loopback_ollama() {
    let emu = OllamaEmulator::start(0, &["--host-guard"]).expect("emulator");
    let a = emu.addr.as_str();
    assert_eq!(
        http_with_host(a, "vlm.plant.example", "GET", "/api/version", "").expect("foreign"),
        (403, String::new())
    );
    for ok in ["localhost:11434", "127.0.0.1:11434", "gpu.local", "10.1.2.3:11434", "[::1]:11434"] {
        assert_eq!(http_with_host(a, ok, "GET", "/api/version", "").expect("allowed").0, 200, "{ok}");
    }
    // The agent sends its url's host (an IP here), which passes: the VLM stage works behind the guard.
    let mut c = cell("vguard", &vlm_section(&emu.url(), ""));
    c.agent.wait_for_log(log_events::VLM_HOST_READY, Duration::from_secs(15)).expect("ready");
    let (_, last, _) = c.tail.next_window(Duration::from_secs(30)).expect("window");
    assert_eq!(last["mode"], "vlm");
}

/// The official `ollama` Python client (`pip install ollama`) talks to the emulator: chat() with an image and a
/// `format` schema, streamed and not.
#[test]
fn the_official_python_client_gets_schema_valid_answers() {
    let emu = OllamaEmulator::start(0, &[]).expect("emulator");
    let image = workspace_root().join("tests/fixtures/dataset/pick_place/normal/2.5hz/i0/frame-00.png");
    let script = r#"
import json, sys, ollama
client = ollama.Client(host=sys.argv[1])
schema = {"type": "object", "required": ["payload"], "properties": {"payload": {"type": "object",
    "required": ["status", "sub_failure", "reason"], "properties": {"status": {"type": "string",
    "enum": ["normal", "anomalous", "unknown"]}, "sub_failure": {"type": "string"}, "reason": {"type": "string"}}}}}
msgs = [{"role": "user", "content": "Fill the template.", "images": [sys.argv[2]]}]
r = client.chat(model="qwen2.5vl:7b", messages=msgs, format=schema, options={"temperature": 0})
answer = json.loads(r.message.content)
assert answer["payload"]["status"] in ("normal", "anomalous", "unknown"), answer
assert r.done and r.done_reason == "stop" and r.prompt_eval_count > 0, r
parts = list(client.chat(model="qwen2.5vl:7b", messages=msgs, format=schema, stream=True))
assert parts[-1].done and json.loads("".join(p.message.content for p in parts)) == answer
try:
    client.chat(model="qwen2.5vl:busy", messages=msgs)
    raise SystemExit("busy host answered")
except ollama.ResponseError as e:
    assert e.status_code == 503, e
print("ok", json.dumps(answer))
"#;
    python_says_ok(script, &emu.url(), &image);
}

/// SIGTERM while a call hangs: the agent closes the window with its retrieval-only answer and exits at once, well
/// inside systemd's TimeoutStopSec, instead of waiting for the window's deadline.
#[test]
fn stopping_never_waits_for_a_hung_host() {
    let emu = OllamaEmulator::start(0, &["--fault", "hang"]).expect("emulator");
    let mut c = cell("vstop", &vlm_section(&emu.url(), "deadline_s = 300\nfirst_byte_timeout_s = 300\n"));
    c.agent.wait_for_log(log_events::VLM_HOST_READY, Duration::from_secs(20)).expect("ready");
    let (_, first) = c.tail.next(Duration::from_secs(30)).expect("revision 1");
    assert_eq!(first["vlm"]["state"], "pending");
    std::thread::sleep(Duration::from_millis(500));
    let t = std::time::Instant::now();
    c.agent.terminate().expect("SIGTERM");
    assert!(c.agent.wait(Duration::from_secs(10)).expect("exits").success());
    assert!(t.elapsed() < Duration::from_secs(5), "stopped in {:?}", t.elapsed());
    let (_, closing) = c.tail.next(Duration::from_secs(5)).expect("the window is closed");
    assert_eq!((closing["window_id"].clone(), closing["final"].clone()), (first["window_id"].clone(), true.into()));
    assert_eq!(closing["mode"], "retrieval_only");
    assert!(closing["vlm"]["detail"].as_str().unwrap_or("").contains("stopped"), "{}", closing["vlm"]);
}

/// HTTPS through rustls, as to a TLS-terminating proxy with a plant-internal CA: trusted through `vlm.ca_file`,
/// refused without it.
#[test]
fn https_with_a_plant_ca_is_trusted_only_through_ca_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ca = TestCa::create(dir.path()).expect("a test CA");
    let cert = ca.cert.display().to_string();
    let key = ca.key.display().to_string();
    let emu = OllamaEmulator::start(0, &["--tls-cert", &cert, "--tls-key", &key]).expect("https emulator");
    let port = emu.addr.rsplit(':').next().expect("port").to_string();
    let url = format!("https://localhost:{port}");

    let untrusted =
        refused_with("vtlsno", &format!("[vlm]\nurl = {url:?}\nmodel = \"qwen2.5vl:7b\"\n"), "UnknownIssuer");
    assert!(untrusted.agent.count_logged("vlm.ca_file") > 0, "the probe's error names the fix");
    drop(untrusted);

    for api in ["ollama", "openai"] {
        let mut c = cell(&format!("vtls{api}"), &vlm_section_api(api, &url, &format!("ca_file = {:?}\n", ca.ca)));
        c.agent.wait_for_log(log_events::VLM_HOST_READY, Duration::from_secs(15)).expect("ready over https");
        let (_, last, _) = c.tail.next_window(Duration::from_secs(30)).expect("window");
        assert_eq!(last["mode"], "vlm", "{api}: {last}");
    }
}

/// `eval --vlm` against the emulator, whose rule is known: without references it answers `unknown` everywhere, with
/// them the ground truth of the pixel-nearest reference. On solid-colour windows where one scenario ("lookalike") is
/// held out with another's colour, plain VLM gets every status wrong and VLM-RAG two scenarios of three; a second
/// run asks nothing; a `schema-violation` host counts every answer as wrong and lists it.
#[test]
fn eval_compares_plain_vlm_with_vlm_rag() {
    use image::{Rgb, RgbImage};
    let tmp = tempfile::tempdir().expect("tempdir");
    let op = tmp.path().join("data/pick");
    std::fs::create_dir_all(&op).expect("mkdir");
    std::fs::write(op.join("operation.toml"), "frames_per_window = 1\n").expect("write");
    std::fs::write(
        op.join("template.json"),
        r#"{"payload": {"status": "normal | anomalous | unknown", "sub_failure": "none | dropped | tilted", "reason": ""},
            "overall_operation": {"status": "normal | anomalous | unknown", "sub_failure": "", "reason": ""}}"#,
    )
    .expect("write");
    let (red, blue, green) = ([200, 30, 30], [30, 30, 200], [30, 200, 30]);
    for (scenario, status, sub) in
        [("normal", "normal", "none"), ("dropped", "anomalous", "dropped"), ("lookalike", "anomalous", "tilted")]
    {
        let dir = op.join(scenario).join("1hz");
        std::fs::create_dir_all(&dir).expect("mkdir");
        let gt = format!(
            r#"{{"payload": {{"status": "{status}", "sub_failure": "{sub}", "reason": "r"}},
                "overall_operation": {{"status": "{status}", "sub_failure": "", "reason": "r"}}}}"#
        );
        std::fs::write(op.join(scenario).join("ground_truth.json"), gt).expect("write");
        for i in 0..8 {
            let colour = match (scenario, i) {
                ("normal", _) => red,
                ("dropped", _) => blue,
                (_, 0..=4) => green,
                _ => red,
            };
            RgbImage::from_pixel(64, 64, Rgb(colour)).save(dir.join(format!("i{i}.png"))).expect("png");
        }
    }
    let sets: Vec<Value> = ["dropped", "lookalike", "normal"]
        .iter()
        .map(|s| {
            serde_json::json!({"operation": "pick", "scenario": s, "rate_hz": 1.0,
                "references": ["i0", "i1", "i2", "i3", "i4"], "held_out": ["i5", "i6", "i7"]})
        })
        .collect();
    let split = serde_json::json!({"seed": 0, "references_per_set": 5, "skipped": [], "sets": sets});
    let split_path = tmp.path().join("split.json");
    std::fs::write(&split_path, split.to_string()).expect("write");
    let emu = OllamaEmulator::start(0, &[]).expect("emulator");
    let eval = |out: &std::path::Path, model: &str| {
        Command::new(binary("failrag-agent").expect("agent"))
            .arg("eval")
            .arg("--dataset")
            .arg(tmp.path().join("data"))
            .arg("--model")
            .arg(fixture_model())
            .arg("--out")
            .arg(out)
            .arg("--split")
            .arg(&split_path)
            .args(["--k", "1", "--metric", "cosine", "--vlm", &emu.url(), "--vlm-model", model, "--vlm-k", "3"])
            .output()
            .expect("runs")
    };
    let out = tmp.path().join("out");
    let first = eval(&out, "qwen2.5vl:7b");
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    let stdout = String::from_utf8_lossy(&first.stdout);
    // 18 requests (9 held-out windows, two modes), of which 4 differ: identical windows with identical references
    // are one request, asked once.
    assert!(stdout.contains("4 asked, 14 from the cache, 0 failed"), "{stdout}");
    assert!(stdout.contains("plain VLM 0.0 %, VLM-RAG 66.7 % (+66.7 pp)"), "{stdout}");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("vlm.json")).expect("vlm.json")).expect("json");
    let op = &summary["operations"][0];
    for object in ["payload", "overall_operation"] {
        assert_eq!(op["plain"]["status"][object]["hits"], 0, "{object}");
        assert_eq!(op["rag"]["status"][object]["hits"], 6, "{object}");
        assert_eq!(op["rag"]["status"][object]["n"], 9, "{object}");
    }
    // The lookalikes answered as "normal": payload's sub-failure "none" instead of "tilted"; the overall object's
    // empty sub-failure matches.
    assert_eq!(op["rag"]["sub_failure"]["payload"]["hits"], 6);
    assert_eq!(op["rag"]["sub_failure"]["overall_operation"]["hits"], 9);
    let html = std::fs::read_to_string(out.join("report.html")).expect("report");
    assert!(html.contains("Plain VLM vs VLM-RAG") && html.contains("+66.7 percentage points"));
    assert!(out.join("figures/vlm-vs-vlm-rag.png").is_file(), "Fig. 5");

    let again = eval(&out, "qwen2.5vl:7b");
    assert!(String::from_utf8_lossy(&again.stdout).contains("0 asked, 18 from the cache"));

    // --config: the live [vlm] settings, here the OpenAI protocol: the same answers under the emulator's rule, asked
    // anew (another protocol's bodies are other cache keys).
    let index = build_fixture_index(tmp.path()).expect("fixture index");
    let d =
        Deployment::new(tmp.path(), "vevalcfg", &index, &vlm_section_api("openai", &emu.url(), "")).expect("config");
    let cfg_out = tmp.path().join("out-config");
    let by_config = Command::new(binary("failrag-agent").expect("agent"))
        .arg("eval")
        .arg("--dataset")
        .arg(tmp.path().join("data"))
        .arg("--model")
        .arg(fixture_model())
        .arg("--out")
        .arg(&cfg_out)
        .arg("--split")
        .arg(&split_path)
        .args(["--k", "1", "--metric", "cosine", "--vlm-k", "3", "--config"])
        .arg(&d.config)
        .output()
        .expect("runs");
    let stdout = String::from_utf8_lossy(&by_config.stdout);
    assert!(by_config.status.success(), "{stdout}{}", String::from_utf8_lossy(&by_config.stderr));
    assert!(stdout.contains("4 asked, 14 from the cache, 0 failed"), "{stdout}");
    assert!(stdout.contains("plain VLM 0.0 %, VLM-RAG 66.7 % (+66.7 pp)"), "{stdout}");

    let bad_out = tmp.path().join("bad");
    let bad = eval(&bad_out, "qwen2.5vl:schema-violation");
    assert!(bad.status.success(), "{}", String::from_utf8_lossy(&bad.stderr));
    assert!(String::from_utf8_lossy(&bad.stdout).contains("18 failed"), "{}", String::from_utf8_lossy(&bad.stdout));
    let html = std::fs::read_to_string(bad_out.join("report.html")).expect("report");
    assert!(html.contains("failed: pick/lookalike/1hz/i5 (rag)"), "failures are listed");
}

/// Runs a client script with the emulator's URL and an image; it must print `ok …`.
fn python_says_ok(script: &str, url: &str, image: &std::path::Path) {
    let out = Command::new("python3")
        .args(["-c", script, url])
        .arg(image)
        .output()
        .expect("python3 runs (the CI installs the ollama and openai packages)");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.starts_with("ok "), "{stdout}");
}
