//! Opening the services with the contract's settings. Producer and consumers call the same functions, so their
//! settings cannot drift apart (iceoryx2 refuses to open a service whose settings are below what is asked).

use crate::frame::FrameHeader;
use crate::limits::*;
use crate::names;
use crate::verdict::{VerdictHeader, MAX_VERDICT_BODY_BYTES};
use iceoryx2::config::Config;
use iceoryx2::config::ConfigCreationError;
use iceoryx2::node::NodeCreationFailure;
use iceoryx2::port::publisher::PublisherCreateError;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::port_factory::{event as event_factory, publish_subscribe as pubsub_factory};
use iceoryx2::service::service_name::ServiceNameError;

/// The frame publish-subscribe service of one camera.
pub type FrameService = pubsub_factory::PortFactory<ipc::Service, [u8], FrameHeader>;
/// The verdict publish-subscribe service of one camera.
pub type VerdictService = pubsub_factory::PortFactory<ipc::Service, [u8], VerdictHeader>;
/// An event service paired with one of the above.
pub type EventService = event_factory::PortFactory<ipc::Service>;

/// Errors while setting up IPC, with the service they concern and iceoryx2's own error, kept typed so a client can
/// branch on it (for instance [`IpcError::is_incompatible_service`]: a service created by another contract version).
#[derive(Debug, thiserror::Error)]
#[error("iceoryx2 {what} for {service:?}: {kind:?}")]
pub struct IpcError {
    pub what: &'static str,
    pub service: String,
    pub kind: IpcErrorKind,
}

/// iceoryx2's error, by the step that failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IpcErrorKind {
    /// A service, node or file name iceoryx2 does not accept.
    InvalidName(SemanticStringError),
    InvalidServiceName(ServiceNameError),
    Config(ConfigCreationError),
    Node(NodeCreationFailure),
    PublishSubscribe(PublishSubscribeOpenOrCreateError),
    Event(EventOpenOrCreateError),
    Publisher(PublisherCreateError),
}

impl IpcError {
    fn new(what: &'static str, service: &str, kind: IpcErrorKind) -> Self {
        Self { what, service: service.to_string(), kind }
    }

    /// The service exists with another header type, payload type or messaging pattern than this contract's: it was
    /// created by a process built from another version of the contract (or another program using the name).
    pub fn is_incompatible_service(&self) -> bool {
        use iceoryx2::service::builder::event::EventOpenError as E;
        use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError as P;
        match self.kind {
            IpcErrorKind::PublishSubscribe(PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(e)) => {
                matches!(e, P::IncompatibleTypes | P::IncompatibleMessagingPattern | P::IncompatibleAttributes)
            }
            IpcErrorKind::Event(EventOpenOrCreateError::EventOpenError(e)) => {
                matches!(e, E::IncompatibleMessagingPattern | E::IncompatibleAttributes)
            }
            _ => false,
        }
    }
}

/// Environment variable naming an `iceoryx2.toml` both processes of a deployment load (the systemd units set it to
/// `/etc/failrag/iceoryx2.toml`, which moves iceoryx2's root folder to a directory both units can write).
pub const IPC_CONFIG_ENV: &str = "FAILRAG_IPC_CONFIG";

/// iceoryx2 configuration: the file named by [`IPC_CONFIG_ENV`] if set, else iceoryx2's defaults; then an optional
/// `global.prefix` on top. Distinct prefixes isolate deployments (and tests) that share `/dev/shm`; every process of
/// one deployment must use the same file and prefix.
pub fn ipc_config(prefix: Option<&str>) -> Result<Config, IpcError> {
    let mut config = match std::env::var(IPC_CONFIG_ENV) {
        Ok(path) => {
            let file = FilePath::new(path.as_bytes())
                .map_err(|e| IpcError::new("invalid config path", &path, IpcErrorKind::InvalidName(e)))?;
            Config::from_file(&file).map_err(|e| IpcError::new("config file", &path, IpcErrorKind::Config(e)))?
        }
        Err(_) => Config::default(),
    };
    // A process killed with SIGKILL leaves its node, ports and segments behind; the next node created (a restarted
    // bridge or agent) removes them, so stale ports never count against a service's limits. iceoryx2's default,
    // pinned here so that no config file can turn it off.
    config.global.node.cleanup_dead_nodes_on_creation = true;
    config.global.node.cleanup_dead_nodes_on_destruction = true;
    if let Some(prefix) = prefix {
        config.global.prefix = FileName::new(prefix.as_bytes())
            .map_err(|e| IpcError::new("invalid prefix", prefix, IpcErrorKind::InvalidName(e)))?;
    }
    Ok(config)
}

/// A node with iceoryx2's own signal handling disabled: the processes handle SIGTERM/SIGINT themselves, and
/// iceoryx2's handler would compete with them for the signal.
pub fn create_node(config: &Config, name: &str) -> Result<Node<ipc::Service>, IpcError> {
    let node_name =
        NodeName::new(name).map_err(|e| IpcError::new("invalid node name", name, IpcErrorKind::InvalidName(e)))?;
    NodeBuilder::new()
        .name(&node_name)
        .config(config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| IpcError::new("node creation", name, IpcErrorKind::Node(e)))
}

fn service_name(name: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(name).map_err(|e| IpcError::new("invalid service name", name, IpcErrorKind::InvalidServiceName(e)))
}

/// Opens or creates `failrag/<camera>/frames`.
pub fn frame_service(node: &Node<ipc::Service>, camera: &str) -> Result<FrameService, IpcError> {
    let name = names::frame_service(camera);
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<[u8]>()
        .user_header::<FrameHeader>()
        .max_publishers(FRAME_MAX_PUBLISHERS)
        .max_subscribers(FRAME_MAX_SUBSCRIBERS)
        .max_nodes(FRAME_MAX_NODES)
        .subscriber_max_buffer_size(FRAME_SUBSCRIBER_BUFFER)
        .subscriber_max_borrowed_samples(FRAME_SUBSCRIBER_BORROWED)
        .history_size(FRAME_HISTORY)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| IpcError::new("frame service", &name, IpcErrorKind::PublishSubscribe(e)))
}

/// Opens or creates `failrag/<camera>/verdicts`.
pub fn verdict_service(node: &Node<ipc::Service>, camera: &str) -> Result<VerdictService, IpcError> {
    let name = names::verdict_service(camera);
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<[u8]>()
        .user_header::<VerdictHeader>()
        .max_publishers(VERDICT_MAX_PUBLISHERS)
        .max_subscribers(VERDICT_MAX_SUBSCRIBERS)
        .max_nodes(VERDICT_MAX_NODES)
        .subscriber_max_buffer_size(VERDICT_SUBSCRIBER_BUFFER)
        .subscriber_max_borrowed_samples(VERDICT_SUBSCRIBER_BORROWED)
        .history_size(VERDICT_HISTORY)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| IpcError::new("verdict service", &name, IpcErrorKind::PublishSubscribe(e)))
}

/// Opens or creates the event service that shares its name with a pub-sub service.
pub fn event_service(node: &Node<ipc::Service>, name: &str, max_nodes: usize) -> Result<EventService, IpcError> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_notifiers(EVENT_MAX_NOTIFIERS)
        .max_listeners(EVENT_MAX_LISTENERS)
        .max_nodes(max_nodes)
        .event_id_max_value(EVENT_ID_MAX_VALUE)
        .open_or_create()
        .map_err(|e| IpcError::new("event service", name, IpcErrorKind::Event(e)))
}

/// The frame publisher for frames of exactly `frame_bytes` payload bytes: static allocation of the true maximum, so
/// the segment never grows (a grown segment can lose samples, and would make the memory budget a guess).
pub fn frame_publisher(
    service: &FrameService,
    frame_bytes: usize,
) -> Result<iceoryx2::port::publisher::Publisher<ipc::Service, [u8], FrameHeader>, IpcError> {
    service
        .publisher_builder()
        .initial_max_slice_len(frame_bytes)
        .allocation_strategy(AllocationStrategy::Static)
        .max_loaned_samples(FRAME_PUBLISHER_LOANS)
        .create()
        .map_err(|e| IpcError::new("frame publisher", service.name().as_str(), IpcErrorKind::Publisher(e)))
}

/// The verdict publisher; bodies up to [`MAX_VERDICT_BODY_BYTES`].
pub fn verdict_publisher(
    service: &VerdictService,
) -> Result<iceoryx2::port::publisher::Publisher<ipc::Service, [u8], VerdictHeader>, IpcError> {
    service
        .publisher_builder()
        .initial_max_slice_len(MAX_VERDICT_BODY_BYTES)
        .allocation_strategy(AllocationStrategy::Static)
        .max_loaned_samples(VERDICT_PUBLISHER_LOANS)
        .create()
        .map_err(|e| IpcError::new("verdict publisher", service.name().as_str(), IpcErrorKind::Publisher(e)))
}
