//! The broker link: rumqttc's MQTT 3.1.1 or MQTT 5 client behind one small surface — connect options (will,
//! credentials, TLS, a durable session), one QoS 1 publish, a subscribe, and each event reduced to what the
//! forwarder acts on. The two protocols differ only here.

use super::config::{Protocol, Resolved};
use super::messages::Message;
use anyhow::{Context, Result};
use std::sync::Arc;
use std::time::Duration;

/// What one poll of the link brought.
#[derive(Debug)]
pub enum Polled {
    /// Connected; `session_present`: the broker kept the session, so it (and rumqttc) resend what was unacked.
    Connected { session_present: bool },
    /// The broker acknowledged the publish in flight; `refused` names the reason an MQTT 5 broker gave for not
    /// taking it (an ACL denial).
    Acked { refused: Option<String> },
    /// A message on a subscribed topic.
    Received { topic: String, payload: Vec<u8> },
    /// The connection failed or was lost; `login_refused` when the broker refused the credentials or the client.
    Failed { why: String, login_refused: bool },
    /// Nothing within the poll's time, or an event the forwarder does not act on.
    Idle,
}

/// One link for the process's life: its size does not matter, so neither connection is boxed.
#[allow(clippy::large_enum_variant)]
pub enum Link {
    V311(rumqttc::Client, rumqttc::Connection),
    V5(rumqttc::v5::Client, rumqttc::v5::Connection),
}

/// Verdict bodies are up to the contract's limit; rumqttc's default packet limit (10 KiB) is below it.
const MAX_PACKET: usize = 1024 * 1024;

impl Link {
    /// A link to the configured broker with `will` as its last will. Nothing is sent until the first poll.
    pub fn new(r: &Resolved, will: &Message) -> Result<Self> {
        let b = &r.config.broker;
        let transport = match &b.tls {
            Some(tls) => {
                Some(rumqttc::Transport::tls_with_config(rumqttc::TlsConfiguration::Rustls(Arc::new(tls_config(tls)?))))
            }
            None => None,
        };
        // The requests channel holds only what the forwarder hands over one at a time (plus subscriptions).
        let cap = 16;
        Ok(match b.protocol {
            Protocol::V311 => {
                let mut o = rumqttc::MqttOptions::new(&r.client_id, &b.host, r.port);
                o.set_keep_alive(b.keep_alive())
                    .set_clean_session(false)
                    .set_max_packet_size(MAX_PACKET, MAX_PACKET)
                    .set_last_will(rumqttc::LastWill::new(
                        &will.topic,
                        will.payload.clone(),
                        rumqttc::QoS::AtLeastOnce,
                        will.retain,
                    ));
                if let (Some(user), password) = (&b.username, &r.password) {
                    o.set_credentials(user, password.as_ref().map(|p| p.expose().to_string()).unwrap_or_default());
                }
                if let Some(t) = transport {
                    o.set_transport(t);
                }
                let (client, connection) = rumqttc::Client::new(o, cap);
                Self::V311(client, connection)
            }
            Protocol::V5 => {
                use rumqttc::v5::mqttbytes::v5::LastWill;
                let mut o = rumqttc::v5::MqttOptions::new(&r.client_id, &b.host, r.port);
                o.set_keep_alive(b.keep_alive())
                    .set_clean_start(false)
                    .set_session_expiry_interval(Some(b.session_expiry_s))
                    .set_max_packet_size(Some(MAX_PACKET as u32))
                    .set_last_will(LastWill::new(
                        &will.topic,
                        will.payload.clone(),
                        rumqttc::v5::mqttbytes::QoS::AtLeastOnce,
                        will.retain,
                        None,
                    ));
                if let (Some(user), password) = (&b.username, &r.password) {
                    o.set_credentials(user, password.as_ref().map(|p| p.expose().to_string()).unwrap_or_default());
                }
                if let Some(t) = transport {
                    o.set_transport(t);
                }
                let (client, connection) = rumqttc::v5::Client::new(o, cap);
                Self::V5(client, connection)
            }
        })
    }

    /// Hands `m` to the link as a QoS 1 publish (sent at the next polls; acknowledged by a later [`Polled::Acked`]).
    pub fn publish(&self, m: &Message) -> Result<(), String> {
        match self {
            Self::V311(c, _) => c
                .try_publish(&m.topic, rumqttc::QoS::AtLeastOnce, m.retain, m.payload.clone())
                .map_err(|e| e.to_string()),
            Self::V5(c, _) => c
                .try_publish(&m.topic, rumqttc::v5::mqttbytes::QoS::AtLeastOnce, m.retain, m.payload.clone())
                .map_err(|e| e.to_string()),
        }
    }

    pub fn subscribe(&self, filter: &str) -> Result<(), String> {
        match self {
            Self::V311(c, _) => c.try_subscribe(filter, rumqttc::QoS::AtLeastOnce).map_err(|e| e.to_string()),
            Self::V5(c, _) => {
                c.try_subscribe(filter, rumqttc::v5::mqttbytes::QoS::AtLeastOnce).map_err(|e| e.to_string())
            }
        }
    }

    /// A clean DISCONNECT (the broker then does not publish the will: the forwarder publishes `offline` itself).
    pub fn disconnect(&self) {
        let _ = match self {
            Self::V311(c, _) => c.try_disconnect().map_err(|e| e.to_string()),
            Self::V5(c, _) => c.try_disconnect().map_err(|e| e.to_string()),
        };
    }

    /// Drives the connection for up to `timeout` and reduces what came to a [`Polled`].
    pub fn poll(&mut self, timeout: Duration) -> Polled {
        match self {
            Self::V311(_, conn) => {
                use rumqttc::{ConnectReturnCode as Code, ConnectionError, Event, Packet};
                match conn.recv_timeout(timeout) {
                    Err(_) => Polled::Idle,
                    Ok(Ok(Event::Incoming(Packet::ConnAck(ack)))) => {
                        Polled::Connected { session_present: ack.session_present }
                    }
                    Ok(Ok(Event::Incoming(Packet::PubAck(_)))) => Polled::Acked { refused: None },
                    Ok(Ok(Event::Incoming(Packet::Publish(p)))) => {
                        Polled::Received { topic: p.topic, payload: p.payload.to_vec() }
                    }
                    Ok(Ok(_)) => Polled::Idle,
                    Ok(Err(ConnectionError::ConnectionRefused(code))) => Polled::Failed {
                        why: match code {
                            Code::BadUserNamePassword => "the broker refused the username or password".into(),
                            Code::NotAuthorized => "the broker says this client is not authorised".into(),
                            other => format!("the broker refused the connection ({other:?})"),
                        },
                        login_refused: matches!(code, Code::BadUserNamePassword | Code::NotAuthorized),
                    },
                    Ok(Err(e)) => Polled::Failed { why: e.to_string(), login_refused: false },
                }
            }
            Self::V5(_, conn) => {
                use rumqttc::v5::mqttbytes::v5::{ConnectReturnCode as Code, Packet, PubAckReason};
                use rumqttc::v5::{ConnectionError, Event};
                match conn.recv_timeout(timeout) {
                    Err(_) => Polled::Idle,
                    Ok(Ok(Event::Incoming(Packet::ConnAck(ack)))) => {
                        Polled::Connected { session_present: ack.session_present }
                    }
                    Ok(Ok(Event::Incoming(Packet::PubAck(ack)))) => Polled::Acked {
                        refused: match ack.reason {
                            PubAckReason::Success | PubAckReason::NoMatchingSubscribers => None,
                            PubAckReason::NotAuthorized => Some("not authorised (the broker's ACL)".into()),
                            other => Some(format!("{other:?}")),
                        },
                    },
                    Ok(Ok(Event::Incoming(Packet::Publish(p)))) => Polled::Received {
                        topic: String::from_utf8_lossy(&p.topic).into_owned(),
                        payload: p.payload.to_vec(),
                    },
                    Ok(Ok(_)) => Polled::Idle,
                    Ok(Err(ConnectionError::ConnectionRefused(code))) => Polled::Failed {
                        why: match code {
                            Code::BadUserNamePassword => "the broker refused the username or password".into(),
                            Code::NotAuthorized => "the broker says this client is not authorised".into(),
                            other => format!("the broker refused the connection ({other:?})"),
                        },
                        login_refused: matches!(code, Code::BadUserNamePassword | Code::NotAuthorized | Code::Banned),
                    },
                    Ok(Err(e)) => Polled::Failed { why: e.to_string(), login_refused: false },
                }
            }
        }
    }
}

/// rustls with the workspace's crypto provider: the configured CA (else the Mozilla roots) and the client
/// certificate when one is configured.
pub fn tls_config(tls: &super::config::TlsConfig) -> Result<rustls::ClientConfig> {
    use rustls_pki_types::pem::PemObject;
    use rustls_pki_types::{CertificateDer, PrivateKeyDer};
    let mut roots = rustls::RootCertStore::empty();
    match &tls.ca_file {
        Some(p) => {
            let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(p)
                .with_context(|| format!("broker.tls.ca_file {}", p.display()))?
                .collect::<Result<_, _>>()
                .with_context(|| format!("broker.tls.ca_file {}: not PEM certificates", p.display()))?;
            let (added, _) = roots.add_parsable_certificates(certs);
            if added == 0 {
                anyhow::bail!("broker.tls.ca_file {}: no certificate in it", p.display());
            }
        }
        None => roots.extend(webpki_roots::TLS_SERVER_ROOTS.iter().cloned()),
    }
    let builder = rustls::ClientConfig::builder_with_provider(Arc::new(rustls::crypto::aws_lc_rs::default_provider()))
        .with_safe_default_protocol_versions()
        .context("TLS versions")?
        .with_root_certificates(roots);
    Ok(match (&tls.client_cert, &tls.client_key) {
        (Some(cert), Some(key)) => {
            let chain: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(cert)
                .with_context(|| format!("broker.tls.client_cert {}", cert.display()))?
                .collect::<Result<_, _>>()
                .with_context(|| format!("broker.tls.client_cert {}", cert.display()))?;
            let key = PrivateKeyDer::from_pem_file(key)
                .with_context(|| format!("broker.tls.client_key {}", key.display()))?;
            builder.with_client_auth_cert(chain, key).context("broker.tls: the client certificate and key")?
        }
        _ => builder.with_no_client_auth(),
    })
}
