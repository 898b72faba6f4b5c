//! `failrag-agent model fetch` against a local HTTP server serving the bundled (untrained) encoder: a transfer cut
//! half-way is resumed with a Range request, a wrong checksum never replaces the installed model, and a model that is
//! already there is not downloaded again. `index fetch` takes the same path for an index from a central store, and
//! also refuses a download that is not a sound index, or not one of the config's model.

use failrag_tests::*;
use std::io::{BufRead, BufReader, Write};
use std::net::TcpListener;
use std::process::Command;
use std::sync::{Arc, Mutex};

/// Serves `bytes` at any path. `/cut/…`: the first response (without Range) stops after half the body. `/corrupt/…`:
/// one byte differs. Range requests get 206. Every request's Range header is recorded.
struct ModelServer {
    port: u16,
    ranges: Arc<Mutex<Vec<Option<String>>>>,
}

impl ModelServer {
    fn start(bytes: Vec<u8>) -> Self {
        let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
        let port = listener.local_addr().expect("addr").port();
        let ranges = Arc::new(Mutex::new(Vec::new()));
        let (seen, bytes) = (Arc::clone(&ranges), Arc::new(bytes));
        std::thread::spawn(move || {
            let mut cut_done = false;
            for conn in listener.incoming().flatten() {
                let mut reader = BufReader::new(conn.try_clone().expect("clone"));
                let mut line = String::new();
                if reader.read_line(&mut line).is_err() {
                    continue;
                }
                let path = line.split_whitespace().nth(1).unwrap_or("/").to_string();
                let mut range = None;
                loop {
                    let mut h = String::new();
                    if reader.read_line(&mut h).unwrap_or(0) == 0 || h.trim().is_empty() {
                        break;
                    }
                    if let Some((k, v)) = h.split_once(':') {
                        if k.eq_ignore_ascii_case("range") {
                            range = Some(v.trim().to_string());
                        }
                    }
                }
                seen.lock().expect("lock").push(range.clone());
                let mut body = bytes.to_vec();
                if path.starts_with("/corrupt/") {
                    let mid = body.len() / 2;
                    body[mid] ^= 0xff;
                }
                let mut out = conn;
                let from: usize = range
                    .as_deref()
                    .and_then(|r| r.strip_prefix("bytes="))
                    .and_then(|r| r.trim_end_matches('-').parse().ok())
                    .unwrap_or(0);
                if from > 0 {
                    let rest = &body[from.min(body.len())..];
                    let _ = write!(out, "HTTP/1.1 206 Partial Content\r\nContent-Length: {}\r\nContent-Range: bytes {from}-{}/{}\r\nConnection: close\r\n\r\n", rest.len(), body.len() - 1, body.len());
                    let _ = out.write_all(rest);
                } else {
                    let _ =
                        write!(out, "HTTP/1.1 200 OK\r\nContent-Length: {}\r\nConnection: close\r\n\r\n", body.len());
                    if path.starts_with("/cut/") && !cut_done {
                        cut_done = true;
                        let _ = out.write_all(&body[..body.len() / 2]);
                        continue; // the connection drops mid-body
                    }
                    let _ = out.write_all(&body);
                }
            }
        });
        Self { port, ranges }
    }

    fn url(&self, path: &str) -> String {
        format!("http://127.0.0.1:{}{path}", self.port)
    }
}

fn fetch(args: &[&str]) -> std::process::Output {
    Command::new(binary("failrag-agent").expect("agent")).args(["model", "fetch"]).args(args).output().expect("runs")
}

fn sha256_hex(bytes: &[u8]) -> String {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = dir.path().join("f");
    std::fs::write(&p, bytes).expect("write");
    let out = Command::new("sha256sum").arg(&p).output().expect("sha256sum");
    String::from_utf8_lossy(&out.stdout).split_whitespace().next().expect("digest").to_string()
}

#[test]
fn a_cut_transfer_is_resumed_and_the_model_verified() {
    let model = std::fs::read(fixture_model()).expect("model");
    let sha = sha256_hex(&model);
    let server = ModelServer::start(model.clone());
    let dir = tempfile::tempdir().expect("tempdir");
    let target = dir.path().join("models/clip.onnx");
    let out = fetch(&[
        "--url",
        &server.url("/cut/clip.onnx"),
        "--sha256",
        &sha.to_uppercase(),
        "--out",
        target.to_str().expect("utf8"),
    ]);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{log}");
    assert_eq!(std::fs::read(&target).expect("installed"), model, "byte for byte");
    assert!(log.contains("download interrupted") && log.contains("model downloaded and verified"), "{log}");
    assert!(log.contains(&format!("resumed_from={}", model.len() / 2)) || log.contains("attempts=2"), "{log}");
    let ranges = server.ranges.lock().expect("lock").clone();
    assert_eq!(ranges, vec![None, Some(format!("bytes={}-", model.len() / 2))], "the second request resumes");
    assert!(!dir.path().join("models/clip.onnx.part").exists());

    // Already there: nothing is downloaded; `--json` says so as one object.
    let out = fetch(&[
        "--url",
        &server.url("/cut/clip.onnx"),
        "--sha256",
        &sha,
        "--out",
        target.to_str().expect("utf8"),
        "--json",
    ]);
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("already present"));
    let said: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    assert_eq!(said["outcome"], "already-present", "{said}");
    assert_eq!(said["target"], target.to_str().expect("utf8"), "{said}");
    assert_eq!(server.ranges.lock().expect("lock").len(), 2, "no request for a model already present");
}

#[test]
fn an_interrupted_run_is_resumed_by_the_next_run_from_the_config() {
    let model = std::fs::read(fixture_model()).expect("model");
    let sha = sha256_hex(&model);
    let server = ModelServer::start(model.clone());
    let dir = tempfile::tempdir().expect("tempdir");
    let config = dir.path().join("agent.toml");
    std::fs::write(
        &config,
        format!(
            "model = \"clip.onnx\"\nindex = \"x.fidx\"\nmodel_url = {:?}\nmodel_sha256 = {sha:?}\n[[camera]]\nname = \"c\"\noperation = \"o\"\nrate_hz = 1.0\n",
            server.url("/cut/clip.onnx")
        ),
    )
    .expect("config");
    let out = fetch(&["--config", config.to_str().expect("utf8"), "--retries", "0"]);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{log}");
    assert!(log.contains("the next run resumes from there"), "{log}");
    let part = dir.path().join("clip.onnx.part");
    assert_eq!(std::fs::metadata(&part).expect("partial kept").len() as usize, model.len() / 2);
    assert!(!dir.path().join("clip.onnx").exists(), "no partial model at the target path");

    let out = fetch(&["--config", config.to_str().expect("utf8"), "--retries", "0"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(std::fs::read(dir.path().join("clip.onnx")).expect("installed"), model);
    assert_eq!(
        server.ranges.lock().expect("lock").last().cloned().flatten(),
        Some(format!("bytes={}-", model.len() / 2))
    );
}

#[test]
fn a_wrong_checksum_never_replaces_the_installed_model() {
    let model = std::fs::read(fixture_model()).expect("model");
    let sha = sha256_hex(&model);
    let server = ModelServer::start(model);
    let dir = tempfile::tempdir().expect("tempdir");
    let target = dir.path().join("clip.onnx");
    std::fs::write(&target, b"the model in service").expect("old model");
    let out =
        fetch(&["--url", &server.url("/corrupt/clip.onnx"), "--sha256", &sha, "--out", target.to_str().expect("utf8")]);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(log.contains("checksum mismatch") && log.contains(&sha), "{log}");
    assert_eq!(std::fs::read(&target).expect("old"), b"the model in service", "the installed model is untouched");
    assert!(!dir.path().join("clip.onnx.part").exists(), "the bad download is deleted");
    let out = fetch(&["--url", &server.url("/x"), "--out", target.to_str().expect("utf8")]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("never installed unchecked"));
}

#[test]
fn an_index_is_fetched_by_digest_and_refused_when_unsound_or_of_another_model() {
    let dir = tempfile::tempdir().expect("tempdir");
    let built = build_fixture_index(dir.path()).expect("fixture index");
    let index = std::fs::read(&built).expect("index");
    let server = ModelServer::start(index.clone());
    let index_fetch = |args: &[&str]| {
        Command::new(binary("failrag-agent").expect("agent"))
            .args(["index", "fetch"])
            .args(args)
            .output()
            .expect("runs")
    };
    let target = dir.path().join("live/cell.fidx");
    std::fs::create_dir_all(target.parent().expect("parent")).expect("mkdir");
    std::fs::write(&target, b"the index in service").expect("old index");
    let t = target.to_str().expect("utf8");

    // Bytes that are not a sound index, under their own (matching) checksum: refused, the old index stays.
    let mut broken = index.clone();
    let mid = broken.len() / 2;
    broken[mid] ^= 0xff;
    let out = index_fetch(&["--url", &server.url("/corrupt/cell.fidx"), "--sha256", &sha256_hex(&broken), "--out", t]);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && log.contains("has the expected checksum but is refused"), "{log}");
    assert_eq!(std::fs::read(&target).expect("old"), b"the index in service", "untouched");
    assert!(!dir.path().join("live/cell.fidx.part").exists(), "the refused download is deleted");

    // With a config whose model is another encoder: refused as built with another model.
    let other = workspace_root().join("tests/fixtures/models/efficientnet-lite0-imagenet-not-clip.onnx");
    let config = dir.path().join("agent.toml");
    std::fs::write(
        &config,
        format!("model = {other:?}\nindex = {target:?}\n[[camera]]\nname = \"c\"\noperation = \"pick_place\"\nrate_hz = 2.5\n"),
    )
    .expect("config");
    let sha = sha256_hex(&index);
    let out = index_fetch(&[
        "--config",
        config.to_str().expect("utf8"),
        "--url",
        &server.url("/cell.fidx"),
        "--sha256",
        &sha,
    ]);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && log.contains("not built with the config's model"), "{log}");
    assert_eq!(std::fs::read(&target).expect("old"), b"the index in service", "untouched");

    // The right index, cut half-way and resumed: in place byte for byte, and sound.
    let out = index_fetch(&["--url", &server.url("/cut/cell.fidx"), "--sha256", &sha, "--out", t]);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && log.contains("index downloaded, verified and moved into place"), "{log}");
    assert_eq!(std::fs::read(&target).expect("installed"), index, "byte for byte");
    let verify =
        Command::new(binary("failrag-agent").expect("agent")).args(["index", "verify", t]).output().expect("runs");
    assert!(verify.status.success(), "{}", String::from_utf8_lossy(&verify.stderr));
}
