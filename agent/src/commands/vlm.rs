//! `failrag-agent vlm check`: the config's VLM host probed as the running agent would, one line per finding.

use anyhow::{Context, Result};
use failrag_method::config::AgentConfig;
use failrag_vlm::backend::{ChatMessage, ChatRequest, Generation, VlmBackend, VlmError, PROBE_IMAGE};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

#[derive(clap::Subcommand, Debug)]
pub enum VlmCommand {
    /// Probe the config's [vlm] host as the running agent would: reachable, TLS, token, the model listed and able
    /// to see images, the warm-up, and one small request constrained by a JSON Schema with its latency. One line per
    /// problem; exit status 0 only when there is none. Unlike `config check`, this calls the host.
    Check {
        /// The agent's config file.
        #[arg(long)]
        config: PathBuf,
    },
}

pub fn run(cmd: VlmCommand) -> Result<()> {
    match cmd {
        VlmCommand::Check { config } => check(&config),
    }
}

/// What a failed step means for the operator, in one line.
fn explain(step: &str, e: &VlmError) -> String {
    let hint = match e {
        VlmError::Unreachable(t) if t.starts_with("TLS") => "(TLS: check vlm.ca_file and the certificate's name)",
        VlmError::Unreachable(_) => "(is the host up, and the url's host and port right?)",
        VlmError::Timeout(_) => "(the host did not answer in time; see vlm.connect_timeout_s, first_byte_timeout_s)",
        VlmError::Refused { status: 401 | 403, .. } => "(the token: vlm.token_file or the ollama-token credential)",
        VlmError::Refused { status: 404, .. } => "(the model or the url's path: is it the server's base URL?)",
        VlmError::Busy { .. } => "(the host is overloaded or rate-limited right now)",
        VlmError::Unsuitable(_) => "",
        _ => "",
    };
    format!("problem: {step}: {e} {hint}").trim_end().to_string()
}

fn check(path: &Path) -> Result<()> {
    let cfg = AgentConfig::load(path)?;
    let v = cfg
        .vlm
        .clone()
        .with_context(|| format!("{}: no [vlm] section: the agent runs retrieval-only", path.display()))?;
    let client = cfg.vlm_client()?.with_context(|| format!("{}: no [vlm] section", path.display()))?;
    let backend = client.backend.as_ref();
    println!("{}: {} host {}, model {}", path.display(), backend.protocol(), backend.base_url(), v.model);
    let mut problems = 0;
    if let Some(w) = failrag_vlm::http::plain_http_token_warning(backend.base_url(), client.has_token) {
        println!("warning: {w}");
    }
    let started = Instant::now();
    // A model that cannot see images is a problem of the model, not of the server: the rest is still checked,
    // without an image, so that the operator knows whether swapping the model is all there is to do.
    let with_image = match backend.probe(&v.model) {
        Ok(server) => {
            println!(
                "ok: reachable ({}, {:.0} ms); model {} listed and able to see images as far as the host tells",
                server.version,
                started.elapsed().as_secs_f64() * 1e3,
                v.model
            );
            true
        }
        Err(e @ VlmError::Unsuitable(_)) => {
            println!("{}", explain("probe", &e));
            problems += 1;
            false
        }
        Err(e) => {
            println!("{}", explain("probe", &e));
            anyhow::bail!("{}: the VLM host is not usable (1 problem)", path.display());
        }
    };
    let context = if v.num_ctx > 0 { v.num_ctx } else { 8192 };
    let started = Instant::now();
    if with_image {
        match backend.warm_up(&v.model, context) {
            Ok(()) => println!("ok: warm-up in {:.0} ms", started.elapsed().as_secs_f64() * 1e3),
            Err(e) => {
                println!("{}", explain("warm-up", &e));
                problems += 1;
            }
        }
    }
    let what = if with_image { "a small request with an image" } else { "without an image, a small request" };
    let deadline = Duration::from_secs_f64(v.deadline_s.clamp(0.001, 1e6));
    match constrained_request(backend, &v.model, context, deadline, with_image) {
        Ok(took) if took.as_secs_f64() > v.deadline_s => {
            println!(
                "problem: a small constrained request took {:.1} s, longer than the window deadline (vlm.deadline_s \
                 = {}): every window would end retrieval-only",
                took.as_secs_f64(),
                v.deadline_s
            );
            problems += 1;
        }
        Ok(took) => println!(
            "ok: {what}, constrained by a JSON Schema, answered valid JSON in {:.0} ms (deadline {} s)",
            took.as_secs_f64() * 1e3,
            v.deadline_s
        ),
        Err(line) => {
            println!("{line}");
            problems += 1;
        }
    }
    if problems > 0 {
        anyhow::bail!("{}: {problems} problem(s) with the VLM host", path.display());
    }
    Ok(())
}

/// One streamed chat as a window's, with a 16 × 16 image (or none) and a one-field schema: its latency, or the
/// problem line.
fn constrained_request(
    backend: &dyn VlmBackend,
    model: &str,
    context: u32,
    deadline: Duration,
    with_image: bool,
) -> Result<Duration, String> {
    let schema = serde_json::json!({"type": "object", "properties": {"ok": {"type": "boolean"}}, "required": ["ok"],
        "additionalProperties": false});
    let messages = [ChatMessage {
        role: "user",
        content: "Is there an image? Answer with JSON: {\"ok\": true}.".into(),
        images: if with_image { vec![PROBE_IMAGE.to_vec()] } else { Vec::new() },
    }];
    // A real model answers in under ten tokens; the cap leaves room for the whitespace a grammar allows.
    let generation = Generation { temperature: 0.0, max_tokens: 160, seed: 0 };
    let request =
        ChatRequest { model, messages: &messages, schema: &schema, generation: &generation, context_tokens: context };
    let body = backend.chat_body(&request);
    let started = Instant::now();
    let answer = backend
        .chat_stream(&body, started + deadline.max(Duration::from_secs(1)), &|_| {})
        .map_err(|e| explain("constrained request", &e))?;
    let took = started.elapsed();
    let value: serde_json::Value = serde_json::from_str(answer.content.trim()).map_err(|e| {
        format!(
            "problem: the constrained answer is not JSON ({e}; finish reason {:?}): the server does not enforce the \
             schema",
            answer.done_reason
        )
    })?;
    if !value["ok"].is_boolean() {
        return Err(format!("problem: the constrained answer {value} does not follow its schema (ok: boolean)"));
    }
    Ok(took)
}
