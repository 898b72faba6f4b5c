//! `failrag-mqtt` against a real Mosquitto (TLS, a password file, an ACL, persistence), the real agent, bridge and
//! Ollama emulator, and `mosquitto_sub` as the plant: every revision arrives in the order the agent sent it, the
//! retained status and object states are the last final verdict's, a broker restarted mid-run loses nothing, the last
//! will fires when `failrag-mqtt` is killed, Home Assistant's discovery configs carry what its schema asks for and are
//! removed when the camera leaves the config; a wrong password and an ACL-denied topic are reported, not fatal.

use failrag_outputs::mqtt::log_events;
use failrag_tests::mosquitto::{self, Mosquitto, Received};
use failrag_tests::*;
use std::collections::BTreeSet;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

const WATCHER: (&str, &str) = ("watcher", "watcher-pw");
const BASE: &str = "plant/failrag";

fn acl(extra_for_failrag: &str) -> String {
    format!(
        "user failrag\ntopic readwrite plant/#\ntopic readwrite homeassistant/#\n{extra_for_failrag}\
         user watcher\ntopic read #\n"
    )
}

/// How `failrag-mqtt` reaches the broker in a test, and whether it publishes composites.
struct Setup<'a> {
    port: u16,
    protocol: &'a str,
    password: &'a str,
    /// The broker's CA: TLS to `localhost` (else plain TCP to 127.0.0.1).
    tls_ca: Option<&'a Path>,
    composite: bool,
}

/// `failrag-mqtt --config DIR/mqtt.toml` forwarding `cameras` of the deployment, checked with `--check` first.
fn start_mqtt(d: &Deployment, cameras: &[&str], b: &Setup) -> Process {
    std::fs::write(d.dir.join("mqtt-password"), format!("{}\n", b.password)).expect("password file");
    let config = d.dir.join("mqtt.toml");
    let host = if b.tls_ca.is_some() { "localhost" } else { "127.0.0.1" };
    let tls = b.tls_ca.map(|ca| format!("[broker.tls]\nca_file = {ca:?}\n")).unwrap_or_default();
    std::fs::write(
        &config,
        format!(
            "agent_config = \"agent.toml\"\ncameras = {cameras:?}\n[broker]\nhost = {host:?}\nport = {port}\n\
             protocol = {protocol:?}\nusername = \"failrag\"\npassword_file = \"mqtt-password\"\n\
             client_id = \"failrag-test\"\nreconnect_initial_s = 0.2\nreconnect_max_s = 1\nrefused_retry_s = 1\n\
             {tls}[publish]\nbase_topic = {BASE:?}\nstale_after_s = 60\ncomposite = {composite}\n[homeassistant]\n",
            port = b.port,
            composite = b.composite,
            protocol = b.protocol,
        ),
    )
    .expect("mqtt.toml");
    let mqtt = binary("failrag-mqtt").expect("failrag-mqtt built");
    let check = Command::new(&mqtt).arg("--check").arg("--config").arg(&config).output().expect("--check runs");
    assert!(check.status.success(), "{}", String::from_utf8_lossy(&check.stderr));
    let mut p = Process::spawn("failrag-mqtt", Command::new(&mqtt).arg("--config").arg(&config)).expect("starts");
    p.wait_for_log(log_events::FORWARDING, Duration::from_secs(10)).expect("subscribed to the verdicts");
    p
}

fn verdict_key(v: &serde_json::Value) -> (u64, u64) {
    (v["window_id"].as_u64().unwrap_or(u64::MAX), v["revision"].as_u64().unwrap_or(u64::MAX))
}

/// The verdicts on the camera's verdict topic, each (window, revision) once: QoS 1 may deliver one twice.
fn mqtt_verdicts(seen: &[Received], camera: &str) -> Vec<serde_json::Value> {
    let topic = format!("{BASE}/{camera}/verdict");
    let mut keys = BTreeSet::new();
    seen.iter()
        .filter(|m| m.topic == topic)
        .map(|m| serde_json::from_str::<serde_json::Value>(&m.payload).expect("a verdict body is JSON"))
        .filter(|v| keys.insert(verdict_key(v)))
        .collect()
}

fn skip_without_mosquitto() -> bool {
    if !mosquitto::installed() {
        skip("Debian's mosquitto and mosquitto-clients are not installed");
        return true;
    }
    false
}

/// Reads the tail until it has seen `finals` more final verdicts.
fn read_finals(tail: &mut VerdictTail, finals: usize) {
    let mut n = 0;
    while n < finals {
        let (_, v) = tail.next(Duration::from_secs(40)).expect("verdicts flow");
        n += usize::from(v["final"] == true);
    }
}

/// The discovery configs received, by topic (the last payload of each).
fn discovery_configs(seen: &[Received]) -> std::collections::BTreeMap<String, String> {
    seen.iter()
        .filter(|m| m.topic.starts_with("homeassistant/"))
        .map(|m| (m.topic.clone(), m.payload.clone()))
        .collect()
}

/// What Home Assistant's MQTT discovery asks of a config (home-assistant.io, integrations mqtt, binary_sensor.mqtt
/// and sensor.mqtt): the topic `<prefix>/<component>/<object_id>/config` with an id of `[a-zA-Z0-9_-]`, a
/// `unique_id`, a `state_topic`, a device with identifiers, an origin with a name, availability topics; a
/// `problem` binary sensor's template yields only `ON`, `OFF` or `None`; an `enum` sensor lists its options.
fn check_discovery_config(topic: &str, payload: &str, published_topics: &BTreeSet<String>) -> serde_json::Value {
    let parts: Vec<&str> = topic.split('/').collect();
    assert!(parts.len() == 4 && parts[0] == "homeassistant" && parts[3] == "config", "{topic}");
    assert!(["binary_sensor", "sensor"].contains(&parts[1]), "{topic}");
    let id_ok = |s: &str| !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
    assert!(id_ok(parts[2]), "object id {topic}");
    let c: serde_json::Value = serde_json::from_str(payload).expect("a config is JSON");
    assert_eq!(c["unique_id"], parts[2], "{c}");
    assert!(c["name"].is_string(), "{c}");
    let state = c["state_topic"].as_str().expect("state_topic");
    assert!(published_topics.contains(state), "its state topic {state} is one failrag-mqtt publishes");
    assert!(c["device"]["identifiers"].as_array().is_some_and(|ids| ids.iter().all(|i| i.as_str().is_some_and(id_ok))));
    assert!(c["origin"]["name"].is_string(), "{c}");
    for a in c["availability"].as_array().expect("availability list") {
        let t = a["topic"].as_str().expect("availability topic");
        assert!(published_topics.contains(t), "availability topic {t} is published");
    }
    let template = c["value_template"].as_str().expect("value_template");
    if parts[1] == "binary_sensor" {
        assert_eq!(c["device_class"], "problem");
        // The template's three outcomes, and the status names it compares with.
        assert!(template.contains("'anomalous'") && template.contains("'normal'"), "{template}");
        for outcome in ["ON", "OFF", "None"] {
            assert!(template.contains(&format!("%}}{outcome}{{%")), "{template}");
        }
    } else if c["device_class"] == "enum" {
        let options: Vec<&str> = c["options"].as_array().expect("options").iter().filter_map(|o| o.as_str()).collect();
        assert_eq!(options, ["normal", "anomalous", "unknown"], "{c}");
        assert!(c.get("state_class").is_none() && c.get("unit_of_measurement").is_none(), "enum sensors take neither");
    }
    c
}

#[test]
fn every_revision_reaches_the_broker_in_order_across_a_broker_restart() {
    if skip_without_mosquitto() {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let emu = OllamaEmulator::start(0, &[]).expect("emulator");
    let index = build_fixture_index(dir.path()).expect("fixture index");
    let capture = dir.path().join("capture");
    let extra = format!(
        "[capture]\ndir = {capture:?}\nmax_mb = 50\n[vlm]\nurl = {:?}\nmodel = \"qwen2.5vl:7b\"\ndeadline_s = 10\n",
        emu.url()
    );
    let d = Deployment::new(dir.path(), "mqtt", &index, &extra).expect("deployment");
    let users = [("failrag", "s3cret"), WATCHER];
    let mut broker = Mosquitto::start(&dir.path().join("broker"), &users, &acl("")).expect("mosquitto");
    let mut sub = broker.subscribe("plant-sub", WATCHER, &[&format!("{BASE}/#"), "homeassistant/#"]).expect("sub");
    let mut agent = d.agent().expect("agent starts");
    agent.wait_for_log(failrag_process::log_events::VLM_HOST_READY, Duration::from_secs(20)).expect("VLM ready");
    let mut tail = VerdictTail::start(&d).expect("watch");
    let ca = broker.ca.clone();
    let keys =
        Setup { port: broker.tls_port, protocol: "3.1.1", password: "s3cret", tls_ca: Some(&ca), composite: true };
    let mut mqtt = start_mqtt(&d, &[&d.camera], &keys);
    mqtt.wait_for_log(log_events::CONNECTED, Duration::from_secs(10)).expect("connected over TLS");
    let mut bridge = d.replay_bridge().expect("bridge");

    // Verdicts flow; then the broker goes away for a few windows and comes back from its persistence file.
    read_finals(&mut tail, 3);
    broker.stop().expect("broker stops");
    mqtt.wait_for_log(log_events::CONNECTION_LOST, Duration::from_secs(10)).expect("the loss is logged");
    read_finals(&mut tail, 2);
    broker.start_again().expect("broker starts again");
    mqtt.wait_for_logged(log_events::CONNECTED, 2, Duration::from_secs(15)).expect("reconnected");
    read_finals(&mut tail, 3);
    bridge.terminate().expect("SIGTERM bridge");
    let _ = bridge.wait(Duration::from_secs(10));
    // The windows still open close with their final revisions; then nothing more comes.
    while let Ok((_, v)) = tail.next(Duration::from_secs(4)) {
        let _ = v;
    }
    let sent: Vec<serde_json::Value> = tail.seen.iter().map(|(_, v)| v.clone()).collect();
    let last = verdict_key(sent.last().expect("verdicts"));
    let camera = d.camera.clone();
    sub.wait_for(Duration::from_secs(20), |m| {
        m.topic.ends_with("/verdict") && serde_json::from_str(&m.payload).is_ok_and(|v| verdict_key(&v) == last)
    })
    .expect("the last verdict arrives");
    let received = mqtt_verdicts(sub.drain(), &camera);
    let order = |vs: &[serde_json::Value]| vs.iter().map(verdict_key).collect::<Vec<_>>();
    assert!(sent.iter().any(|v| v["revision"] == 2), "the VLM revised windows");
    assert_eq!(order(&received), order(&sent), "every revision, in the agent's order, nothing lost in the restart");
    assert_eq!(received, sent, "each body is the contract's JSON as the agent sent it");

    // Retained: the last final verdict's status and object states; both availabilities online.
    let last_final = sent.iter().rev().find(|v| v["final"] == true).expect("a final verdict");
    let status: serde_json::Value = serde_json::from_str(
        &broker.retained(WATCHER, &format!("{BASE}/{camera}/status")).expect("sub").expect("retained"),
    )
    .expect("JSON");
    assert_eq!(status["status"], last_final["overall_status"], "{status}");
    assert_eq!(status["window_id"], last_final["window_id"], "{status}");
    assert_eq!(status["revision"], last_final["revision"], "{status}");
    let objects = last_final["objects"].as_object().expect("objects");
    assert!(!objects.is_empty());
    for (name, o) in objects {
        let topic = format!("{BASE}/{camera}/object/{name}");
        let state: serde_json::Value =
            serde_json::from_str(&broker.retained(WATCHER, &topic).expect("sub").expect("retained")).expect("JSON");
        assert_eq!((&state["status"], &state["reason"]), (&o["status"], &o["reason"]), "{topic}");
    }
    for topic in [format!("{BASE}/availability"), format!("{BASE}/{camera}/availability")] {
        assert_eq!(broker.retained(WATCHER, &topic).expect("sub").as_deref(), Some("online"), "{topic}");
    }

    // The last final verdict's composite, from the capture store, as a JPEG.
    let key = failrag_ipc::names::capture_window_key(
        last_final["window"]["start_wall_ns"].as_u64().expect("start"),
        last_final["window_id"].as_u64().expect("id"),
    );
    let stored =
        image::open(capture.join(&camera).join(key).join("composite.png")).expect("stored composite").to_rgb8();
    let jpeg = sub
        .seen
        .iter()
        .rev()
        .find(|m| m.topic == format!("{BASE}/{camera}/composite"))
        .expect("a composite was published")
        .clone();
    assert!(jpeg.bytes.starts_with(&[0xff, 0xd8, 0xff]), "a JPEG");
    let sent_image =
        image::load_from_memory_with_format(&jpeg.bytes, image::ImageFormat::Jpeg).expect("decodes").to_rgb8();
    assert_eq!(sent_image.dimensions(), stored.dimensions());
    let mean_error = sent_image.as_raw().iter().zip(stored.as_raw()).map(|(a, b)| a.abs_diff(*b) as f64).sum::<f64>()
        / stored.as_raw().len() as f64;
    assert!(mean_error < 4.0, "the last window's composite, JPEG-compressed (mean error {mean_error})");

    // Home Assistant discovery: a problem sensor, the scenario and one sensor per failure object of this camera.
    let published: BTreeSet<String> = sub.seen.iter().map(|m| m.topic.clone()).collect();
    let configs = discovery_configs(&sub.seen);
    let mine: Vec<(&String, &String)> = configs.iter().filter(|(t, p)| t.contains(&camera) && !p.is_empty()).collect();
    let checked: Vec<serde_json::Value> = mine.iter().map(|(t, p)| check_discovery_config(t, p, &published)).collect();
    assert_eq!(checked.iter().filter(|c| c["device_class"] == "problem").count(), 1, "{checked:?}");
    for name in objects.keys() {
        let topic = format!("{BASE}/{camera}/object/{name}");
        assert!(checked.iter().any(|c| c["state_topic"] == topic.as_str()), "a sensor for {name}");
    }
    assert_eq!(checked.len(), 2 + objects.len(), "{checked:?}");

    // Killed: the broker publishes the last will. (What came before is forgotten: the broker's own shutdown above
    // sent the will too, as brokers do for clients they drop.)
    sub.drain();
    sub.seen.clear();
    mqtt.child.kill().expect("SIGKILL");
    let _ = mqtt.child.wait();
    sub.wait_for(Duration::from_secs(10), |m| m.topic == format!("{BASE}/availability") && m.payload == "offline")
        .expect("the last will");

    // Started again without this camera: its discovery configs are removed (empty retained payloads).
    let mut mqtt = start_mqtt(&d, &["elsewhere"], &keys);
    mqtt.wait_for_log(log_events::CONNECTED, Duration::from_secs(10)).expect("connected");
    for (topic, _) in &mine {
        sub.wait_for(Duration::from_secs(10), |m| &m.topic == *topic && m.payload.is_empty())
            .unwrap_or_else(|e| panic!("{topic} removed: {e}"));
    }
    mqtt.terminate().expect("SIGTERM");
    assert!(mqtt.wait(Duration::from_secs(10)).expect("exits").success());
    let until = Instant::now() + Duration::from_secs(5);
    while Instant::now() < until
        && broker.retained(WATCHER, &format!("{BASE}/availability")).ok().flatten().as_deref() != Some("offline")
    {
        std::thread::sleep(Duration::from_millis(100));
    }
    assert_eq!(
        broker.retained(WATCHER, &format!("{BASE}/availability")).expect("sub").as_deref(),
        Some("offline"),
        "a clean stop says offline itself"
    );
}

/// A wrong password and a topic the ACL denies, on both protocols: reported in the log, retried, never fatal; the
/// password is never logged; verdicts keep flowing on the allowed topics.
#[test]
fn a_wrong_password_and_a_denied_topic_are_reported_and_not_fatal() {
    if skip_without_mosquitto() {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("fixture index");
    let d = Deployment::new(dir.path(), "mqttacl", &index, "").expect("deployment");
    let users = [("failrag", "s3cret"), WATCHER];
    let denied = format!("topic deny {BASE}/+/object/#\n");
    let mut broker = Mosquitto::start(&dir.path().join("broker"), &users, &acl(&denied)).expect("mosquitto");
    for protocol in ["3.1.1", "5"] {
        let keys = Setup { port: broker.port, protocol, password: "not-the-password", tls_ca: None, composite: false };
        let mut mqtt = start_mqtt(&d, &[&d.camera], &keys);
        mqtt.wait_for_logged(log_events::LOGIN_REFUSED, 2, Duration::from_secs(10)).expect("refused, retried");
        assert!(mqtt.child.try_wait().expect("status").is_none(), "still running");
        assert!(!mqtt.seen.iter().any(|l| l.contains("not-the-password")), "the password is not logged");
        mqtt.terminate().expect("SIGTERM");
        assert!(mqtt.wait(Duration::from_secs(10)).expect("exits").success());
    }

    let mut sub = broker.subscribe("acl-sub", WATCHER, &[&format!("{BASE}/#")]).expect("sub");
    let _agent = d.agent().expect("agent starts");
    let keys = Setup { port: broker.port, protocol: "5", password: "s3cret", tls_ca: None, composite: false };
    let mut mqtt = start_mqtt(&d, &[&d.camera], &keys);
    mqtt.wait_for_log(log_events::CONNECTED, Duration::from_secs(10)).expect("connected");
    let _bridge = d.replay_bridge().expect("bridge");
    mqtt.wait_for_log(log_events::PUBLISH_REFUSED, Duration::from_secs(40)).expect("the denial is reported");
    let line = mqtt.seen.iter().find(|l| l.contains(log_events::PUBLISH_REFUSED)).cloned().unwrap_or_default();
    assert!(line.contains("/object/") && line.contains("ACL"), "{line}");
    // Every verdict still arrives; the denied object states do not.
    let topic = format!("{BASE}/{}/verdict", d.camera);
    sub.wait_for_count(3, Duration::from_secs(60), |m| m.topic == topic).expect("verdicts flow");
    assert!(!sub.seen.iter().any(|m| m.topic.contains("/object/")), "the ACL keeps object states off the broker");
    assert_eq!(mqtt.child.try_wait().expect("status"), None, "still running");
    assert!(mqtt.count_logged(log_events::PUBLISH_REFUSED) <= 4 * 3, "one line per refused topic, not per message");
}
