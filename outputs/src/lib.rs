//! Verdict clients: every output that only reads verdicts. Each subscribes to `failrag/<camera>/verdicts` through the
//! IPC contract (`failrag-ipc`) like any outside client, and links nothing of the agent's pipeline, engine or index:
//! a slow or failing output (a terminal, a broker, a PLC) can never hold up a window, and network I/O stays off the
//! agent's hot path. [`watch`] prints verdicts as JSON lines; [`mqtt`] forwards them to an MQTT broker; [`opcua`] serves them to PLCs
//! as OPC UA variables. [`reader`] is the subscription they share.

pub mod mqtt;
pub mod opcua;
pub mod reader;
pub mod watch;
