//! What goes on which topic: a verdict's messages (every revision, the retained final status and per-object states),
//! availability, and Home Assistant's discovery configs. Pure functions of the verdict and the config, so the
//! topics and payloads are tested without a broker.

use failrag_ipc::{Status, Verdict};
use serde_json::json;

/// One message for the broker (every one is QoS 1).
#[derive(Debug, Clone, PartialEq)]
pub struct Message {
    pub topic: String,
    pub payload: Vec<u8>,
    pub retain: bool,
}

impl Message {
    fn new(topic: String, payload: impl Into<Vec<u8>>, retain: bool) -> Self {
        Self { topic, payload: payload.into(), retain }
    }
}

/// The topics of one deployment (`base` is `publish.base_topic`).
#[derive(Debug, Clone)]
pub struct Topics {
    pub base: String,
}

impl Topics {
    /// `online` (retained) after every connect, `offline` as the will.
    pub fn availability(&self) -> String {
        format!("{}/availability", self.base)
    }
    /// `online` while the camera's verdicts flow, `offline` when none came for `stale_after_s` (retained).
    pub fn camera_availability(&self, camera: &str) -> String {
        format!("{}/{camera}/availability", self.base)
    }
    /// Every revision of every window, the verdict contract's JSON body (not retained).
    pub fn verdict(&self, camera: &str) -> String {
        format!("{}/{camera}/verdict", self.base)
    }
    /// The latest final verdict's overall status, scenario and window (retained).
    pub fn status(&self, camera: &str) -> String {
        format!("{}/{camera}/status", self.base)
    }
    /// The latest final verdict's answer for one failure object (retained).
    pub fn object(&self, camera: &str, object: &str) -> String {
        format!("{}/{camera}/object/{object}", self.base)
    }
    /// The latest final verdict's window composite as a JPEG (retained; with `publish.composite`).
    pub fn composite(&self, camera: &str) -> String {
        format!("{}/{camera}/composite", self.base)
    }
    /// The discovery config topics announced last (retained), so that a camera's entities are removed when it leaves
    /// the config.
    pub fn discovery_manifest(&self) -> String {
        format!("{}/discovery", self.base)
    }
}

/// The scenario a verdict names: the vote's winner, or `unmatched` when nothing in memory matched.
pub fn scenario(v: &Verdict) -> String {
    match &v.retrieval {
        Some(r) if r.open_set.as_ref().is_some_and(|o| !o.matched) => "unmatched".into(),
        Some(r) => r.winner.clone(),
        None => v.references.first().map(|r| r.scenario.clone()).unwrap_or_default(),
    }
}

/// A verdict's messages: the revision on `verdict`; when final, the retained status and per-object states too.
pub fn verdict_messages(topics: &Topics, v: &Verdict) -> Vec<Message> {
    let mut out = Vec::new();
    // The contract's body, as the agent sent it (a verdict read from IPC always has one).
    if let Ok(body) = v.to_body() {
        out.push(Message::new(topics.verdict(&v.camera), body, false));
    }
    if v.is_final {
        let status = json!({
            "status": v.overall_status.name(),
            "scenario": scenario(v),
            "window_id": v.window_id,
            "revision": v.revision,
            "mode": serde_json::to_value(v.mode).unwrap_or_default(),
            "operation": v.operation,
            "end_wall_ns": v.window.end_wall_ns,
            "time": rfc3339(v.window.end_wall_ns),
        });
        out.push(Message::new(topics.status(&v.camera), status.to_string(), true));
        for (name, o) in &v.objects {
            let state = json!({
                "status": o.status.name(),
                "sub_failure": o.sub_failure,
                "reason": o.reason,
                "window_id": v.window_id,
            });
            out.push(Message::new(topics.object(&v.camera, name), state.to_string(), true));
        }
    }
    out
}

/// The largest composite JPEG sent: under the link's packet limit (1 MiB) with room for the topic.
pub const COMPOSITE_MAX_BYTES: usize = 1000 * 1024;

/// The window composite of the capture store's PNG as a JPEG (quality 85) on the camera's composite topic, retained.
pub fn composite(topics: &Topics, camera: &str, png: &[u8]) -> Result<Message, String> {
    let rgb = image::load_from_memory_with_format(png, image::ImageFormat::Png)
        .map_err(|e| format!("the stored composite is not a PNG: {e}"))?
        .to_rgb8();
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 85)
        .encode_image(&rgb)
        .map_err(|e| format!("JPEG encoding: {e}"))?;
    if jpeg.len() > COMPOSITE_MAX_BYTES {
        return Err(format!("the JPEG is {} bytes, over the {COMPOSITE_MAX_BYTES} a message may carry", jpeg.len()));
    }
    Ok(Message::new(topics.composite(camera), jpeg, true))
}

/// `online` or `offline` on `topic`, retained.
pub fn availability(topic: String, online: bool) -> Message {
    Message::new(topic, if online { "online" } else { "offline" }, true)
}

/// UTC time of a wall-clock nanosecond stamp, RFC 3339 with milliseconds (Home Assistant's timestamps).
pub fn rfc3339(wall_ns: u64) -> String {
    let (y, m, d, h, mi, sec) = failrag_ipc::clock::civil_utc(wall_ns / 1_000_000_000);
    let ms = (wall_ns / 1_000_000) % 1000;
    format!("{y:04}-{m:02}-{d:02}T{h:02}:{mi:02}:{sec:02}.{ms:03}Z")
}

/// Home Assistant MQTT discovery: one device per camera, a `problem` binary sensor (on while the camera's last
/// final status is anomalous, off while normal, unknown otherwise), an enum sensor for the scenario and one per
/// failure object. Entities are unavailable while `failrag-mqtt` or the camera's verdicts are away.
#[derive(Debug, Clone)]
pub struct Discovery {
    pub prefix: String,
    pub topics: Topics,
    pub version: String,
}

impl Discovery {
    /// A camera's ids: `failrag_<base>_<camera>`, with characters Home Assistant does not take in ids as `_`.
    pub fn device_id(&self, camera: &str) -> String {
        let raw = format!("failrag_{}_{camera}", self.topics.base.replace('/', "_"));
        raw.chars().map(|c| if c.is_ascii_alphanumeric() || c == '_' || c == '-' { c } else { '_' }).collect()
    }

    fn config_topic(&self, component: &str, unique_id: &str) -> String {
        format!("{}/{component}/{unique_id}/config", self.prefix)
    }

    fn common(&self, camera: &str, unique_id: &str, name: &str) -> serde_json::Value {
        json!({
            "name": name,
            "unique_id": unique_id,
            "availability": [
                {"topic": self.topics.availability()},
                {"topic": self.topics.camera_availability(camera)},
            ],
            "availability_mode": "all",
            "device": {
                "identifiers": [self.device_id(camera)],
                "name": format!("Fail-RAG {camera}"),
                "manufacturer": "Fail-RAG",
                "model": "failure detection agent",
                "sw_version": self.version,
            },
            "origin": {"name": "failrag-mqtt", "sw_version": self.version},
        })
    }

    /// The configs of one camera whose verdicts name `objects`: (topic, retained payload).
    pub fn camera_configs(&self, camera: &str, objects: &[String]) -> Vec<Message> {
        let dev = self.device_id(camera);
        let status = self.topics.status(camera);
        let mut out = Vec::new();
        let problem_id = format!("{dev}_problem");
        let mut problem = self.common(camera, &problem_id, "Problem");
        problem["state_topic"] = json!(status);
        problem["value_template"] = json!(
            "{% if value_json.status == 'anomalous' %}ON{% elif value_json.status == 'normal' %}OFF{% else %}None{% endif %}"
        );
        problem["device_class"] = json!("problem");
        problem["json_attributes_topic"] = json!(status);
        out.push(Message::new(self.config_topic("binary_sensor", &problem_id), problem.to_string(), true));

        let scenario_id = format!("{dev}_scenario");
        let mut scenario = self.common(camera, &scenario_id, "Scenario");
        scenario["state_topic"] = json!(status);
        scenario["value_template"] = json!("{{ value_json.scenario }}");
        scenario["icon"] = json!("mdi:robot-industrial");
        out.push(Message::new(self.config_topic("sensor", &scenario_id), scenario.to_string(), true));

        for object in objects {
            let id = format!("{dev}_{}", object.replace(|c: char| !c.is_ascii_alphanumeric() && c != '_', "_"));
            let mut sensor = self.common(camera, &id, object);
            sensor["state_topic"] = json!(self.topics.object(camera, object));
            sensor["value_template"] = json!("{{ value_json.status }}");
            sensor["device_class"] = json!("enum");
            sensor["options"] = json!([Status::Normal, Status::Anomalous, Status::Unknown].map(Status::name));
            sensor["json_attributes_topic"] = json!(self.topics.object(camera, object));
            out.push(Message::new(self.config_topic("sensor", &id), sensor.to_string(), true));
        }
        out
    }
}

/// The empty retained payload that makes Home Assistant remove the entity of a config topic.
pub fn removal(topic: &str) -> Message {
    Message::new(topic.to_string(), Vec::new(), true)
}

/// The retained manifest: the config topics announced, one JSON list.
pub fn manifest(topics: &Topics, announced: &[String]) -> Message {
    Message::new(topics.discovery_manifest(), serde_json::to_vec(announced).unwrap_or_default(), true)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn verdict(is_final: bool) -> Verdict {
        let body = format!(
            r#"{{"schema_version":{},"window_id":7,"camera":"cell1","operation":"pick_place","revision":2,"mode":"vlm",
            "overall_status":"anomalous","objects":{{"payload":{{"status":"anomalous","sub_failure":"dropped","reason":"on the floor"}},
            "robot_arm":{{"status":"normal","sub_failure":"","reason":""}}}},
            "references":[{{"rank":0,"entry":3,"operation":"pick_place","scenario":"box_dropped","rate_hz":2.5,"instance":"i0","distance":0.01}}],
            "window":{{"start_wall_ns":1765895400000000000,"end_wall_ns":1765895412345000000,"first_sequence":1,"last_sequence":6,"frames":6,"rate_hz":2.5}},
            "latency":{{"compose_ms":1,"embed_ms":2,"retrieve_ms":0.1,"total_ms":3}},
            "model":{{"name":"m","sha256":"00","input_size":224,"embedding_dim":512}},
            "index":{{"path":"i","content_id":"c","entries":9,"metric":"cosine"}},"final":{is_final}}}"#,
            failrag_ipc::verdict::VERDICT_SCHEMA_VERSION
        );
        serde_json::from_str(&body).expect("a verdict")
    }

    #[test]
    fn a_final_verdict_gives_its_revision_the_retained_status_and_each_object() {
        let topics = Topics { base: "plant/failrag".into() };
        let first = verdict_messages(&topics, &verdict(false));
        assert_eq!(first.len(), 1, "a revision that is not final: the verdict topic only");
        assert_eq!((first[0].topic.as_str(), first[0].retain), ("plant/failrag/cell1/verdict", false));
        let back: Verdict = serde_json::from_slice(&first[0].payload).expect("the contract's body");
        assert_eq!(back.window_id, 7);

        let last = verdict_messages(&topics, &verdict(true));
        let topics_of: Vec<(&str, bool)> = last.iter().map(|m| (m.topic.as_str(), m.retain)).collect();
        assert_eq!(
            topics_of,
            [
                ("plant/failrag/cell1/verdict", false),
                ("plant/failrag/cell1/status", true),
                ("plant/failrag/cell1/object/payload", true),
                ("plant/failrag/cell1/object/robot_arm", true),
            ]
        );
        let status: serde_json::Value = serde_json::from_slice(&last[1].payload).expect("JSON");
        assert_eq!(status["status"], "anomalous");
        assert_eq!(status["scenario"], "box_dropped", "no vote: the nearest reference's");
        assert_eq!(status["time"], "2025-12-16T14:30:12.345Z");
        let payload: serde_json::Value = serde_json::from_slice(&last[2].payload).expect("JSON");
        assert_eq!((payload["status"].as_str(), payload["sub_failure"].as_str()), (Some("anomalous"), Some("dropped")));
    }

    #[test]
    fn times_are_utc_rfc3339() {
        assert_eq!(rfc3339(0), "1970-01-01T00:00:00.000Z");
        assert_eq!(rfc3339(951_782_400_000_000_000), "2000-02-29T00:00:00.000Z");
        assert_eq!(rfc3339(4_102_444_799_999_000_000), "2099-12-31T23:59:59.999Z");
    }

    #[test]
    fn discovery_names_one_device_per_camera_with_its_entities() {
        let d = Discovery {
            prefix: "homeassistant".into(),
            topics: Topics { base: "failrag".into() },
            version: "1".into(),
        };
        let configs = d.camera_configs("cell.1", &["payload".into(), "robot_arm".into()]);
        let topics: Vec<&str> = configs.iter().map(|m| m.topic.as_str()).collect();
        assert_eq!(
            topics,
            [
                "homeassistant/binary_sensor/failrag_failrag_cell_1_problem/config",
                "homeassistant/sensor/failrag_failrag_cell_1_scenario/config",
                "homeassistant/sensor/failrag_failrag_cell_1_payload/config",
                "homeassistant/sensor/failrag_failrag_cell_1_robot_arm/config",
            ]
        );
        assert!(configs.iter().all(|m| m.retain));
        let problem: serde_json::Value = serde_json::from_slice(&configs[0].payload).expect("JSON");
        assert_eq!(problem["device_class"], "problem");
        assert_eq!(problem["state_topic"], "failrag/cell.1/status");
        assert_eq!(problem["device"]["identifiers"][0], "failrag_failrag_cell_1");
        let object: serde_json::Value = serde_json::from_slice(&configs[2].payload).expect("JSON");
        assert_eq!(object["options"], json!(["normal", "anomalous", "unknown"]));
        assert_eq!(object["state_topic"], "failrag/cell.1/object/payload");
    }
}
