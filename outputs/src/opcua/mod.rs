//! `failrag-opcua`: verdicts for PLCs and SCADA as OPC UA variables. A verdict client like `failrag-mqtt`: the
//! reader thread (iceoryx2's ports are not `Send`) keeps, per camera, the latest final verdict in variables of a
//! namespace of its own, and the OPC UA server (async-opcua, on a small tokio runtime) serves them; a subscribed
//! client is notified as each value changes.
//!
//! Address space, under Objects (string node ids, stable across restarts, in the namespace `server.namespace_uri`):
//!
//! ```text
//! <camera>/                      folder, node id "<camera>"
//!   Status, Scenario, Mode       String: the latest final verdict's overall status, scenario, mode
//!   WindowId  UInt64, Revision UInt32, WindowStart / WindowEnd / VerdictTime  DateTime
//!   Alive     Boolean: verdicts flowing (false after server.stale_after_s without one)
//!   Heartbeat UInt64: counts up every second while failrag-opcua runs (a PLC's watchdog of the link)
//!   Objects/<name>/Status, SubFailure, Reason   String, per failure object, added with the first verdict naming it
//! ```
//!
//! Access: user name and password only (anonymous off), over Basic256Sha256 or Aes256-Sha256-RsaPss with
//! SignAndEncrypt; the server's key pair is made in `pki_dir/own` on first start, and a client's certificate must be
//! in `pki_dir/trusted` (an unknown one lands in `pki_dir/rejected`, for an administrator to move).

pub mod config;

use anyhow::Result;
use config::Resolved;
use failrag_ipc::Verdict;
use opcua::crypto::SecurityPolicy;
use opcua::server::address_space::Variable;
use opcua::server::diagnostics::NamespaceMetadata;
use opcua::server::node_manager::memory::{simple_node_manager, InMemoryNodeManager, SimpleNodeManagerImpl};
use opcua::server::{ServerBuilder, ServerUserToken, SubscriptionCache};
use opcua::types::{DataValue, DateTime, MessageSecurityMode, NodeId, QualifiedName, UAString, Variant};
use std::collections::{BTreeSet, HashMap};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The log messages of `failrag-opcua` that operators grep for and tests wait on.
pub mod log_events {
    /// The server listens (fields: url, namespace, cameras).
    pub const SERVING: &str = "OPC UA server serving verdicts";
    /// The periodic and final counters.
    pub const COUNTERS: &str = "opcua counters";
}

/// Counters of one run.
#[derive(Debug, Default)]
pub struct Counters {
    pub verdicts: AtomicU64,
    pub finals: AtomicU64,
    pub unreadable: AtomicU64,
    pub update_errors: AtomicU64,
}

type Manager = Arc<InMemoryNodeManager<SimpleNodeManagerImpl>>;

/// Ticks of 100 ns since 1601-01-01 (OPC UA's DateTime) at the Unix epoch.
const UNIX_EPOCH_TICKS: i64 = 116_444_736_000_000_000;

fn date_time(wall_ns: u64) -> DateTime {
    let ticks = i64::try_from(wall_ns / 100).unwrap_or(0);
    DateTime::from(UNIX_EPOCH_TICKS.saturating_add(ticks))
}

/// Where the camera's variables are.
struct Camera {
    ns: u16,
    name: String,
    objects: BTreeSet<String>,
}

impl Camera {
    fn id(&self, leaf: &str) -> NodeId {
        NodeId::new(self.ns, format!("{}.{leaf}", self.name))
    }
    fn browse(&self, name: &str) -> QualifiedName {
        QualifiedName::new(self.ns, name)
    }
}

/// The camera's folder and its fixed variables, with their initial values (no verdict yet).
fn add_camera(manager: &Manager, ns: u16, name: &str) -> Camera {
    let cam = Camera { ns, name: name.to_string(), objects: BTreeSet::new() };
    let folder = NodeId::new(ns, name.to_string());
    let mut space = manager.address_space().write();
    space.add_folder(&folder, cam.browse(name), name, &NodeId::objects_folder_id());
    space.add_folder(&cam.id("Objects"), cam.browse("Objects"), "Objects", &folder);
    let var = |leaf: &str, value: Variant| Variable::new(&cam.id(leaf), cam.browse(leaf), leaf, value);
    let _ = space.add_variables(
        vec![
            var("Status", UAString::from("").into()),
            var("Scenario", UAString::from("").into()),
            var("Mode", UAString::from("").into()),
            var("WindowId", 0u64.into()),
            var("Revision", 0u32.into()),
            var("WindowStart", DateTime::null().into()),
            var("WindowEnd", DateTime::null().into()),
            var("VerdictTime", DateTime::null().into()),
            var("Alive", false.into()),
            var("Heartbeat", 0u64.into()),
        ],
        &folder,
    );
    cam
}

/// A final verdict's values, written at once (subscribers are notified of each change).
fn update(manager: &Manager, subscriptions: &SubscriptionCache, cam: &mut Camera, v: &Verdict) -> Result<()> {
    let new_objects: Vec<&String> = v.objects.keys().filter(|n| !cam.objects.contains(*n)).collect();
    if !new_objects.is_empty() {
        let mut space = manager.address_space().write();
        for name in new_objects {
            let folder = cam.id(&format!("Objects.{name}"));
            space.add_folder(&folder, cam.browse(name), name.as_str(), &cam.id("Objects"));
            let leaves = ["Status", "SubFailure", "Reason"].map(|leaf| {
                let id = cam.id(&format!("Objects.{name}.{leaf}"));
                Variable::new(&id, cam.browse(leaf), leaf, UAString::from(""))
            });
            let _ = space.add_variables(leaves.into(), &folder);
            cam.objects.insert(name.clone());
        }
    }
    let mut values: Vec<(NodeId, DataValue)> = vec![
        (cam.id("Status"), DataValue::new_now(UAString::from(v.overall_status.name()))),
        (cam.id("Scenario"), DataValue::new_now(UAString::from(crate::mqtt::messages::scenario(v)))),
        (
            cam.id("Mode"),
            DataValue::new_now(UAString::from(match v.mode {
                failrag_ipc::Mode::RetrievalOnly => "retrieval_only",
                failrag_ipc::Mode::Vlm => "vlm",
            })),
        ),
        (cam.id("WindowId"), DataValue::new_now(v.window_id)),
        (cam.id("Revision"), DataValue::new_now(v.revision)),
        (cam.id("WindowStart"), DataValue::new_now(date_time(v.window.start_wall_ns))),
        (cam.id("WindowEnd"), DataValue::new_now(date_time(v.window.end_wall_ns))),
        (cam.id("VerdictTime"), DataValue::new_now(DateTime::now())),
    ];
    for (name, o) in &v.objects {
        let id = |leaf: &str| cam.id(&format!("Objects.{name}.{leaf}"));
        values.push((id("Status"), DataValue::new_now(UAString::from(o.status.name()))));
        values.push((id("SubFailure"), DataValue::new_now(UAString::from(o.sub_failure.as_str()))));
        values.push((id("Reason"), DataValue::new_now(UAString::from(o.reason.as_str()))));
    }
    manager
        .set_values(subscriptions, values.iter().map(|(id, value)| (id, None, value.clone())))
        .map_err(|status| anyhow::anyhow!("setting the variables of {}: {status}", cam.name))
}

/// Runs until `stop`: the server on this thread's tokio runtime, the verdict reader on its own thread.
pub fn run(r: &Resolved, stop: &Arc<AtomicBool>) -> Result<Arc<Counters>> {
    let s = &r.config.server;
    let mut builder = ServerBuilder::new()
        .application_name("Fail-RAG verdicts")
        .application_uri(r.application_uri.clone())
        .product_uri("urn:failrag:opcua")
        .host(s.host.clone())
        .port(s.port)
        .pki_dir(s.pki_dir.clone())
        .create_sample_keypair(true)
        .certificate_path("own/cert.der")
        .private_key_path("private/private.pem")
        .trust_client_certs(s.trust_client_certs)
        .discovery_urls(vec!["/".to_owned()])
        .diagnostics_enabled(false)
        .with_node_manager(simple_node_manager(
            NamespaceMetadata { namespace_uri: s.namespace_uri.clone(), ..Default::default() },
            "failrag",
        ));
    let ids: Vec<String> = (0..r.users.len()).map(|i| format!("user{i}")).collect();
    for ((name, password), id) in r.users.iter().zip(&ids) {
        builder = builder.add_user_token(id.clone(), ServerUserToken::user_pass(name.as_str(), password.expose()));
    }
    let id_refs: Vec<&str> = ids.iter().map(String::as_str).collect();
    for (endpoint, policy) in [
        ("basic256sha256_sign_encrypt", SecurityPolicy::Basic256Sha256),
        ("aes256sha256rsapss_sign_encrypt", SecurityPolicy::Aes256Sha256RsaPss),
    ] {
        builder =
            builder.add_endpoint(endpoint, ("/", policy, MessageSecurityMode::SignAndEncrypt, &id_refs as &[&str]));
    }
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    runtime.block_on(async {
        let (server, handle) = builder.build().map_err(|e| anyhow::anyhow!("the OPC UA server: {e}"))?;
        let ns = handle
            .get_namespace_index(&s.namespace_uri)
            .ok_or_else(|| anyhow::anyhow!("namespace {} was not registered", s.namespace_uri))?;
        let manager = handle
            .node_managers()
            .get_of_type::<opcua::server::node_manager::memory::SimpleNodeManager>()
            .ok_or_else(|| anyhow::anyhow!("the node manager is missing"))?;
        let counters = Arc::new(Counters::default());
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let reader = {
            let (r, manager, subs, counters, stop) = (
                r.clone(),
                Arc::clone(&manager),
                Arc::clone(handle.subscriptions()),
                Arc::clone(&counters),
                Arc::clone(stop),
            );
            std::thread::Builder::new()
                .name("verdict-reader".into())
                .spawn(move || read_verdicts(&r, ns, &manager, &subs, &counters, &stop, ready_tx))?
        };
        match ready_rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                stop.store(true, Ordering::Relaxed);
                let _ = reader.join();
                return Err(e);
            }
            Err(_) => anyhow::bail!("the verdict reader ended before it subscribed"),
        }
        let (cancel, stop_flag) = (handle.clone(), Arc::clone(stop));
        tokio::spawn(async move {
            while !stop_flag.load(Ordering::Relaxed) {
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            cancel.cancel();
        });
        tracing::info!(url = %format!("opc.tcp://{}:{}/", s.host, s.port), namespace = %s.namespace_uri,
            cameras = ?r.cameras, "{}", log_events::SERVING);
        failrag_process::sd_notify::ready("serving verdicts over OPC UA");
        let served = server.run().await.map_err(|e| anyhow::anyhow!("the OPC UA server stopped: {e}"));
        stop.store(true, Ordering::Relaxed);
        if reader.join().is_err() {
            tracing::error!("the verdict reader panicked");
        }
        log_counters(&counters);
        served.map(|_| counters)
    })
}

fn log_counters(c: &Counters) {
    tracing::info!(
        verdicts = c.verdicts.load(Ordering::Relaxed),
        finals = c.finals.load(Ordering::Relaxed),
        unreadable = c.unreadable.load(Ordering::Relaxed),
        update_errors = c.update_errors.load(Ordering::Relaxed),
        "{}",
        log_events::COUNTERS
    );
}

/// The reader thread: every camera's final verdicts into its variables, `Alive` from their flow, the heartbeat.
fn read_verdicts(
    r: &Resolved,
    ns: u16,
    manager: &Manager,
    subscriptions: &SubscriptionCache,
    counters: &Counters,
    stop: &AtomicBool,
    ready: std::sync::mpsc::Sender<Result<()>>,
) {
    let node_name = format!("failrag-opcua-{}", std::process::id());
    let reader = match crate::reader::VerdictReader::open(r.ipc_prefix.as_deref(), &r.cameras, &node_name) {
        Ok(reader) => {
            let _ = ready.send(Ok(()));
            reader
        }
        Err(e) => {
            let _ = ready.send(Err(anyhow::anyhow!("{e:#}")));
            return;
        }
    };
    let mut cameras: HashMap<String, Camera> =
        r.cameras.iter().map(|c| (c.clone(), add_camera(manager, ns, c))).collect();
    let stale_after = Duration::from_secs_f64(r.config.server.stale_after_s);
    let mut last_verdict: HashMap<String, Instant> = HashMap::new();
    let mut alive: HashMap<String, bool> = HashMap::new();
    let (started, mut beats, mut last_stats) = (Instant::now(), 0u64, Instant::now());
    while !stop.load(Ordering::Relaxed) {
        reader.turn(&counters.unreadable, |camera, v| {
            counters.verdicts.fetch_add(1, Ordering::Relaxed);
            last_verdict.insert(camera.to_string(), Instant::now());
            if !v.is_final {
                return;
            }
            counters.finals.fetch_add(1, Ordering::Relaxed);
            if let Some(cam) = cameras.get_mut(camera) {
                if let Err(e) = update(manager, subscriptions, cam, &v) {
                    counters.update_errors.fetch_add(1, Ordering::Relaxed);
                    tracing::error!(camera, "{e:#}");
                }
            }
        });
        let now = Instant::now();
        let due = now.duration_since(started).as_secs();
        let mut values = Vec::new();
        if due > beats {
            beats = due;
            values.extend(cameras.values().map(|c| (c.id("Heartbeat"), DataValue::new_now(beats))));
        }
        for (name, cam) in &cameras {
            let flowing = last_verdict.get(name).is_some_and(|t| now.duration_since(*t) < stale_after);
            if alive.insert(name.clone(), flowing) != Some(flowing) {
                if !flowing && last_verdict.contains_key(name) {
                    tracing::warn!(camera = %name, stale_after_s = stale_after.as_secs_f64(), "no verdicts: camera not alive");
                }
                values.push((cam.id("Alive"), DataValue::new_now(flowing)));
            }
        }
        if !values.is_empty() {
            if let Err(status) = manager.set_values(subscriptions, values.iter().map(|(id, v)| (id, None, v.clone()))) {
                counters.update_errors.fetch_add(1, Ordering::Relaxed);
                tracing::error!("setting the heartbeat: {status}");
            }
        }
        if last_stats.elapsed() >= Duration::from_secs(60) {
            last_stats = Instant::now();
            log_counters(counters);
        }
    }
}
