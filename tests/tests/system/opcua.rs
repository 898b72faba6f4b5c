//! `failrag-opcua` against a real OPC UA client (PyPI's asyncua) while the real agent and bridge run: the client
//! logs in with a user name and password over Basic256Sha256 SignAndEncrypt with a certificate the server trusts,
//! browses the camera's folder in the namespace it resolves by URI, subscribes, and sees each final verdict's values
//! change within a second of the verdict; a wrong password, an anonymous login and an untrusted certificate are
//! refused, the last one filed in the store's `rejected/`.

use failrag_tests::*;
use std::process::Command;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

const NAMESPACE: &str = "urn:failrag:test-verdicts";

const CLIENT: &str = r#"
import asyncio, json, sys, time
from asyncua import Client, ua
from asyncua.crypto.cert_gen import setup_self_signed_certificate
from cryptography.x509.oid import ExtendedKeyUsageOID

mode, url, ns_uri, camera, user, password, key, cert = sys.argv[1:9]
APP = "urn:failrag:test-client"

async def client(user, password, security=True):
    c = Client(url, timeout=10)
    c.application_uri = APP
    if user:
        c.set_user(user)
        c.set_password(password)
    if security:
        await c.set_security_string(f"Basic256Sha256,SignAndEncrypt,{cert},{key}")
    return c

async def refused(c):
    try:
        async with c:
            return None
    except Exception as e:
        return type(e).__name__ + ": " + str(e)[:200]

class Changes:
    def __init__(self):
        self.seen = []
    def datachange_notification(self, node, val, data):
        self.seen.append([node.nodeid.Identifier, val if not hasattr(val, "isoformat") else val.isoformat(), time.time()])

async def main():
    if mode == "cert":
        from pathlib import Path
        await setup_self_signed_certificate(Path(key), Path(cert), APP, "localhost", [ExtendedKeyUsageOID.CLIENT_AUTH],
                                            {"countryName": "DE", "organizationName": "failrag test", "commonName": "test client"})
        print("ok")
        return
    if mode == "refused":
        out = {"wrong_password": await refused(await client(user, password + "-wrong")),
               "anonymous": await refused(await client("", ""))}
        print(json.dumps(out))
        return
    c = await client(user, password)
    async with c:
        idx = await c.get_namespace_index(ns_uri)
        folder = await c.nodes.objects.get_child([f"{idx}:{camera}"])
        names = sorted([(await n.read_browse_name()).Name for n in await folder.get_children()])
        nodes = {n: await folder.get_child([f"{idx}:{n}"]) for n in ["Status", "WindowId", "Heartbeat", "Alive", "WindowEnd"]}
        types = {n: (await nodes[n].read_data_type_as_variant_type()).name for n in nodes}
        handler = Changes()
        sub = await c.create_subscription(100, handler)
        await sub.subscribe_data_change(list(nodes.values()))
        until = time.time() + float(sys.argv[9])
        windows = lambda: {v for (i, v, t) in handler.seen if i.endswith(".WindowId") and v}
        while time.time() < until and len(windows()) < int(sys.argv[10]):
            await asyncio.sleep(0.1)
        objects = await folder.get_child([f"{idx}:Objects"])
        object_names = sorted([(await n.read_browse_name()).Name for n in await objects.get_children()])
        per_object = {}
        for o in await objects.get_children():
            st = await o.get_child([f"{idx}:Status"])
            per_object[(await o.read_browse_name()).Name] = await st.read_value()
        print(json.dumps({"ns": idx, "names": names, "types": types, "changes": handler.seen,
                          "objects": object_names, "object_status": per_object,
                          "status": await nodes["Status"].read_value(), "window": await nodes["WindowId"].read_value()}))

asyncio.run(main())
"#;

fn run(args: Vec<String>) -> (bool, String, String) {
    let out = Command::new("python3").arg("-c").arg(CLIENT).args(&args).output().expect("python3 runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn wall_s() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

#[test]
fn a_plc_client_browses_subscribes_and_sees_each_final_verdict_within_a_second() {
    if !Command::new("python3").args(["-c", "import asyncua"]).output().is_ok_and(|o| o.status.success()) {
        skip("the Python package asyncua is not installed (pip install asyncua)");
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let d = Deployment::new(dir.path(), "opc", &index, "").expect("deployment");
    let port = free_port().expect("port");
    let pki = dir.path().join("pki");
    std::fs::create_dir_all(pki.join("trusted")).expect("pki");
    std::fs::write(dir.path().join("plc.password"), "plc-pass-1234\n").expect("password");
    let config = dir.path().join("opcua.toml");
    std::fs::write(
        &config,
        format!(
            "agent_config = \"agent.toml\"\n[server]\nport = {port}\npki_dir = \"pki\"\nnamespace_uri = \"{NAMESPACE}\"\nstale_after_s = 30\n[[user]]\nname = \"plc\"\npassword_file = \"plc.password\"\n"
        ),
    )
    .expect("config");
    let opcua = binary("failrag-opcua").expect("built");
    let check = Command::new(&opcua).args(["--check", "--config"]).arg(&config).output().expect("runs");
    assert!(check.status.success(), "{}", String::from_utf8_lossy(&check.stderr));
    // Without a user the server would be anonymous: refused as a config error (78), the reason named.
    let anonymous = dir.path().join("anonymous.toml");
    std::fs::write(&anonymous, format!("cameras = [\"{}\"]\n", d.camera)).expect("config");
    let out = Command::new(&opcua).args(["--check", "--config"]).arg(&anonymous).output().expect("runs");
    assert_eq!(out.status.code(), Some(78));
    assert!(String::from_utf8_lossy(&out.stderr).contains("anonymous access is off"));

    let (key, cert) = (dir.path().join("client-key.pem"), dir.path().join("client-cert.der"));
    let url = format!("opc.tcp://127.0.0.1:{port}/");
    let args = |mode: &'static str, extra: &[&str]| -> Vec<String> {
        let mut a: Vec<String> = [mode, &url, NAMESPACE, &d.camera, "plc", "plc-pass-1234"].map(String::from).to_vec();
        a.push(key.display().to_string());
        a.push(cert.display().to_string());
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let (ok, _, err) = run(args("cert", &[]));
    assert!(ok, "client certificate: {err}");

    let mut agent = d.agent().expect("agent");
    let mut server = Process::spawn("opcua", Command::new(&opcua).arg("--config").arg(&config)).expect("opcua");
    server.wait_for_log(failrag_outputs::opcua::log_events::SERVING, Duration::from_secs(30)).expect("serving");

    // A certificate the server does not trust is refused and filed for an administrator.
    let (ok, out, err) = run(args("browse", &["5", "1"]));
    assert!(!ok, "an untrusted client certificate must be refused: {out}");
    let rejected: Vec<std::path::PathBuf> = std::fs::read_dir(pki.join("rejected"))
        .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    assert_eq!(rejected.len(), 1, "the unknown certificate is in pki/rejected: {err}");
    // What an administrator does to let that client in: move its certificate from rejected/ to trusted/.
    for f in &rejected {
        std::fs::rename(f, pki.join("trusted").join(f.file_name().expect("name"))).expect("trust it");
    }

    let (ok, out, err) = run(args("refused", &[]));
    assert!(ok, "{err}");
    let refused: serde_json::Value = serde_json::from_str(out.trim()).expect("JSON");
    assert!(refused["wrong_password"].is_string(), "a wrong password is refused: {refused}");
    assert!(refused["anonymous"].is_string(), "an anonymous login is refused: {refused}");

    let mut tail = VerdictTail::start(&d).expect("watch");
    let mut bridge = d.replay_bridge().expect("bridge");
    let browse = args("browse", &["60", "5"]);
    let client = std::thread::spawn(move || run(browse));
    let mut finals: Vec<(u64, f64, serde_json::Value)> = Vec::new();
    while finals.len() < 6 {
        let (at, v) = tail.next(Duration::from_secs(40)).expect("a verdict");
        if v["final"] == true {
            let seen_at = wall_s() - at.elapsed().as_secs_f64();
            finals.push((v["window_id"].as_u64().expect("id"), seen_at, v));
        }
    }
    let (ok, out, err) = client.join().expect("client thread");
    assert!(ok, "the client failed: {err}\n{out}");
    let got: serde_json::Value = serde_json::from_str(out.trim()).expect("the client's JSON");
    bridge.terminate().expect("SIGTERM bridge");
    let _ = bridge.wait(Duration::from_secs(10));

    let names: Vec<&str> = got["names"].as_array().expect("names").iter().filter_map(|n| n.as_str()).collect();
    for n in [
        "Alive",
        "Heartbeat",
        "Mode",
        "Objects",
        "Revision",
        "Scenario",
        "Status",
        "VerdictTime",
        "WindowEnd",
        "WindowId",
        "WindowStart",
    ] {
        assert!(names.contains(&n), "{n} missing from the camera's folder: {names:?}");
    }
    assert_eq!(got["types"]["WindowId"], "UInt64", "{got}");
    assert_eq!(got["types"]["Status"], "String");
    assert_eq!(got["types"]["Alive"], "Boolean");
    assert_eq!(got["types"]["WindowEnd"], "DateTime");
    // Each window id the client saw change: a final verdict the tail saw, within a second of it.
    let changes = got["changes"].as_array().expect("changes");
    let mut matched = 0;
    // The first notification is the value at subscription time, not a change.
    for c in changes.iter().filter(|c| c[0].as_str().is_some_and(|i| i.ends_with(".WindowId"))).skip(1) {
        let (id, t) = (c[1].as_u64().expect("id"), c[2].as_f64().expect("time"));
        if id == 0 {
            continue;
        }
        let (_, verdict_at, _) =
            finals.iter().find(|(w, _, _)| *w == id).unwrap_or_else(|| panic!("window {id} unseen"));
        eprintln!(
            "window {id}: its OPC UA change reached the client {:.0} ms after the verdict",
            (t - verdict_at) * 1e3
        );
        assert!((t - verdict_at).abs() < 1.0, "window {id}: OPC UA {t:.3} against the verdict {verdict_at:.3}");
        matched += 1;
    }
    assert!(matched >= 3, "{got}");
    let beats: Vec<u64> = changes
        .iter()
        .filter(|c| c[0].as_str().is_some_and(|i| i.ends_with(".Heartbeat")))
        .filter_map(|c| c[1].as_u64())
        .collect();
    assert!(beats.len() >= 3 && beats.windows(2).all(|w| w[1] > w[0]), "the heartbeat counts up: {beats:?}");
    assert!(changes.iter().any(|c| c[0].as_str().is_some_and(|i| i.ends_with(".Alive")) && c[1] == true));
    // The values the client read last are a final verdict's, per object too.
    let last = finals.iter().find(|(w, _, _)| Some(*w) == got["window"].as_u64()).expect("the last window read");
    assert_eq!(got["status"], last.2["overall_status"], "{got}");
    let objects = last.2["objects"].as_object().expect("objects");
    assert_eq!(got["objects"].as_array().map(|a| a.len()), Some(objects.len()), "{got}");
    for (name, o) in objects {
        assert_eq!(got["object_status"][name], o["status"], "{name}: {got}");
    }
    server.terminate().expect("SIGTERM opcua");
    assert!(server.wait(Duration::from_secs(15)).expect("exits").success());
    agent.terminate().expect("SIGTERM agent");
    let _ = agent.wait(Duration::from_secs(20));
}
