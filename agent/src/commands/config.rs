//! `failrag-agent config check | example`.

use anyhow::{Context, Result};
use failrag_method::config::AgentConfig;
use std::path::{Path, PathBuf};

#[derive(clap::Subcommand, Debug)]
pub enum ConfigCommand {
    /// Parse and validate a config: every key, the model and index files, and that the index serves every camera.
    /// Exit status 0 only when the agent would start with it.
    Check {
        /// The agent's config file (TOML).
        file: PathBuf,
        /// Print one JSON object instead of text: `ok`, and the cameras, model, index, VLM and capture store it
        /// checked, or `problem` (the exit status is the same).
        #[arg(long)]
        json: bool,
    },
    /// Print the documented example config (deploy/agent.example.toml).
    Example,
}

pub fn run(cmd: ConfigCommand) -> Result<()> {
    match cmd {
        ConfigCommand::Example => {
            print!("{}", include_str!("../../../deploy/agent.example.toml"));
            Ok(())
        }
        ConfigCommand::Check { file, json: false } => check(&file, &mut Report::Text),
        ConfigCommand::Check { file, json: true } => {
            let mut report = Report::Json(serde_json::Map::new());
            let result = check(&file, &mut report);
            let Report::Json(mut fields) = report else { unreachable!("built as JSON") };
            fields.insert("file".into(), serde_json::json!(file));
            fields.insert("ok".into(), serde_json::json!(result.is_ok()));
            if let Err(e) = &result {
                fields.insert("problem".into(), serde_json::json!(format!("{e:#}")));
            }
            println!("{}", serde_json::Value::Object(fields));
            result
        }
    }
}

/// Every check `run` makes before it serves a camera (`supervisor::prepare`): the config, the model loaded into tract, the
/// index against both, the encoder's time against the cameras' budget, the VLM's token and CA files, the iceoryx2
/// settings, and the capture store's folder (readable, writable; `operator::capture::check`). It changes nothing,
/// does not open shared memory and does not call the VLM host.
/// Where `config check` says what it found: lines of text, or the fields of one JSON object.
enum Report {
    Text,
    Json(serde_json::Map<String, serde_json::Value>),
}

fn check(path: &Path, report: &mut Report) -> Result<()> {
    let cfg = AgentConfig::load(path)?;
    let prepared = failrag_agent::supervisor::prepare(path, &cfg)?;
    let capture = match &cfg.capture {
        Some(c) => {
            let (windows, bytes) = failrag_agent::operator::capture::check(c)
                .with_context(|| format!("{}: section [capture]", path.display()))?;
            Some((c.dir.clone(), windows, bytes))
        }
        None => None,
    };
    if let Report::Json(fields) = report {
        let cameras: Vec<serde_json::Value> = prepared
            .plans
            .iter()
            .map(|plan| {
                let c = &plan.camera;
                serde_json::json!({
                    "name": c.name, "operation": c.operation, "rate_hz": c.rate_hz,
                    "retrieval": plan.retrieval.name(), "metric": c.metric.name(), "top_k": c.top_k,
                    "open_set_threshold": plan.open_set, "region": plan.region.map(|r| r.to_string()),
                    "source": c.source.as_ref().map(|s| redacted_url(&s.url)),
                })
            })
            .collect();
        fields.insert("cameras".into(), cameras.into());
        fields.insert("model".into(), serde_json::json!(cfg.model));
        fields.insert("index".into(), serde_json::json!({ "file": cfg.index, "entries": prepared.index.len() }));
        fields.insert(
            "vlm".into(),
            cfg.vlm.as_ref().map_or(
                serde_json::Value::Null,
                |v| serde_json::json!({ "url": v.url, "api": v.api.name(), "model": v.model, "contacted": false }),
            ),
        );
        fields.insert(
            "capture".into(),
            capture.map_or(
                serde_json::Value::Null,
                |(dir, windows, bytes)| serde_json::json!({ "dir": dir, "windows": windows, "bytes": bytes }),
            ),
        );
        return Ok(());
    }
    let capture = match capture {
        Some((dir, windows, bytes)) => {
            format!(", capture store {} with {windows} windows ({:.1} MB)", dir.display(), bytes as f64 / 1e6)
        }
        None => String::new(),
    };
    println!(
        "{}: ok ({} cameras, model {}, index {} with {} entries{}{capture})",
        path.display(),
        cfg.cameras.len(),
        cfg.model.display(),
        cfg.index.display(),
        prepared.index.len(),
        if prepared.vlm.is_some() { ", VLM configured" } else { "" }
    );
    if let Some(v) = &cfg.vlm {
        println!(
            "  VLM host {} ({}), model {}: not contacted here; `failrag-agent vlm check --config {}` probes it",
            v.url,
            v.api.name(),
            v.model,
            path.display()
        );
    }
    for plan in &prepared.plans {
        let c = &plan.camera;
        let open_set = match plan.open_set {
            Some(d) => format!("open-set threshold {d}: farther windows match nothing in memory"),
            None => "no open-set threshold: the nearest scenario is always named".to_string(),
        };
        println!(
            "  camera {}: {} at {} Hz, {} retrieval, metric {}, top {}; {open_set}",
            c.name,
            c.operation,
            c.rate_hz,
            plan.retrieval.name(),
            c.metric.name(),
            c.top_k
        );
        if let Some(r) = plan.region {
            let whose = if c.roi.is_some() { "the camera's roi" } else { "the index's" };
            println!("    frames cropped to the region {r} (x,y,width,height; {whose})");
        }
    }
    Ok(())
}

/// A camera URL as `config check --json` shows it: the password, if one was written into it, replaced.
fn redacted_url(url: &str) -> String {
    match url.split_once("://").and_then(|(scheme, rest)| rest.split_once('@').map(|(auth, host)| (scheme, auth, host)))
    {
        Some((scheme, auth, host)) if auth.contains(':') => {
            format!("{scheme}://{}:***@{host}", auth.split(':').next().unwrap_or(""))
        }
        _ => url.to_string(),
    }
}
