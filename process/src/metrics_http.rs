//! The loopback HTTP endpoint Prometheus scrapes (`GET /metrics`), shared by the agent and the bridge. The page is
//! made by the caller at each scrape, so this module knows no metric and links no metrics crate.
//!
//! One thread, one connection at a time: a scrape every 15–60 s is the load, and a client that sends nothing gives
//! its connection back after [`CLIENT_TIMEOUT`]. Loopback only, like the review page: a Prometheus elsewhere scrapes
//! through a proxy or an agent on the PC.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The Prometheus text exposition format, version 0.0.4.
pub const CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";
/// How long a client has to send its request line and headers, and each write may block.
pub const CLIENT_TIMEOUT: Duration = Duration::from_secs(5);
/// Longest request head read.
const MAX_HEAD: usize = 8 * 1024;

/// Refuses an address that is not loopback, with the reason.
pub fn check_listen(addr: SocketAddr) -> Result<(), String> {
    if addr.ip().is_loopback() {
        Ok(())
    } else {
        Err(format!(
            "the metrics listen address must be loopback (127.0.0.1 or [::1]), got {addr}: a Prometheus on another \
             host scrapes through a proxy or a Prometheus agent on this PC"
        ))
    }
}

/// A running endpoint: where it listens, and its thread (which ends when `stop` is set).
pub struct MetricsEndpoint {
    pub addr: SocketAddr,
    pub handle: JoinHandle<()>,
}

/// Binds `listen` (loopback only) and serves `render()`'s page on `GET /metrics` until `stop`. A render error is a
/// 500 with its text, never the end of the endpoint.
pub fn serve(
    listen: SocketAddr,
    render: impl Fn() -> Result<String, String> + Send + 'static,
    stop: Arc<AtomicBool>,
) -> std::io::Result<MetricsEndpoint> {
    check_listen(listen).map_err(|why| std::io::Error::new(std::io::ErrorKind::InvalidInput, why))?;
    let listener = TcpListener::bind(listen)?;
    listener.set_nonblocking(true)?;
    let addr = listener.local_addr()?;
    let handle = std::thread::Builder::new().name("metrics".into()).spawn(move || {
        while !stop.load(Ordering::Relaxed) {
            match listener.accept() {
                Ok((stream, _)) => {
                    if let Err(e) = answer(stream, &render) {
                        tracing::debug!(error = %e, "metrics client dropped");
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(50)),
                Err(e) => {
                    tracing::warn!(error = %e, "metrics endpoint: accept failed");
                    std::thread::sleep(Duration::from_millis(200));
                }
            }
        }
    })?;
    tracing::info!("metrics on http://{addr}/metrics");
    Ok(MetricsEndpoint { addr, handle })
}

fn answer(mut stream: TcpStream, render: &dyn Fn() -> Result<String, String>) -> std::io::Result<()> {
    stream.set_nonblocking(false)?;
    stream.set_write_timeout(Some(CLIENT_TIMEOUT))?;
    let head = read_head(&mut stream)?;
    let request_line = head.lines().next().unwrap_or_default();
    let mut parts = request_line.split(' ');
    let (method, target) = (parts.next().unwrap_or_default(), parts.next().unwrap_or_default());
    let path = target.split('?').next().unwrap_or_default();
    let (status, content_type, body) = match (method, path) {
        ("GET" | "HEAD", "/metrics") => match render() {
            Ok(page) => ("200 OK", CONTENT_TYPE, page),
            Err(why) => ("500 Internal Server Error", "text/plain; charset=utf-8", format!("{why}\n")),
        },
        ("GET" | "HEAD", "/") => ("200 OK", "text/plain; charset=utf-8", "the metrics are at /metrics\n".into()),
        ("GET" | "HEAD", _) => ("404 Not Found", "text/plain; charset=utf-8", "not found; try /metrics\n".into()),
        _ => ("405 Method Not Allowed", "text/plain; charset=utf-8", "GET only\n".into()),
    };
    let mut reply = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    )
    .into_bytes();
    if method != "HEAD" {
        reply.extend_from_slice(body.as_bytes());
    }
    stream.write_all(&reply)?;
    stream.flush()
}

/// The request head up to its blank line, within [`CLIENT_TIMEOUT`] and [`MAX_HEAD`].
fn read_head(stream: &mut TcpStream) -> std::io::Result<String> {
    let deadline = Instant::now() + CLIENT_TIMEOUT;
    let mut head = Vec::with_capacity(512);
    let mut chunk = [0u8; 1024];
    while !head.windows(4).any(|w| w == b"\r\n\r\n") {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() || head.len() > MAX_HEAD {
            return Err(std::io::Error::new(std::io::ErrorKind::TimedOut, "no complete request head"));
        }
        stream.set_read_timeout(Some(left))?;
        match stream.read(&mut chunk)? {
            0 => break,
            n => head.extend_from_slice(&chunk[..n]),
        }
    }
    Ok(String::from_utf8_lossy(&head).into_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn get(addr: SocketAddr, request: &str) -> String {
        let mut s = TcpStream::connect(addr).expect("connect");
        s.write_all(request.as_bytes()).expect("write");
        let mut reply = String::new();
        s.read_to_string(&mut reply).expect("read");
        reply
    }

    #[test]
    fn serves_the_page_answers_errors_and_refuses_other_hosts() {
        let stop = Arc::new(AtomicBool::new(false));
        let calls = Arc::new(std::sync::atomic::AtomicU32::new(0));
        let c = Arc::clone(&calls);
        let render = move || match c.fetch_add(1, Ordering::Relaxed) {
            1 => Err("the registry is gone".to_string()),
            n => Ok(format!("# TYPE x counter\nx_total {n}\n")),
        };
        let ep = serve("127.0.0.1:0".parse().expect("addr"), render, Arc::clone(&stop)).expect("serve");
        let first = get(ep.addr, "GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n");
        assert!(first.starts_with("HTTP/1.1 200 OK\r\n") && first.contains(CONTENT_TYPE), "{first}");
        assert!(first.ends_with("x_total 0\n"), "{first}");
        assert!(get(ep.addr, "GET /metrics HTTP/1.1\r\n\r\n").contains("500 Internal Server Error"));
        assert!(get(ep.addr, "GET /nope HTTP/1.1\r\n\r\n").starts_with("HTTP/1.1 404"));
        assert!(get(ep.addr, "POST /metrics HTTP/1.1\r\n\r\n").starts_with("HTTP/1.1 405"));
        let head = get(ep.addr, "HEAD /metrics HTTP/1.1\r\n\r\n");
        assert!(head.starts_with("HTTP/1.1 200") && head.ends_with("\r\n\r\n"), "{head}");
        // A client that connects and sends nothing does not keep the next one out for longer than the timeout.
        let _silent = TcpStream::connect(ep.addr).expect("connect");
        let t = Instant::now();
        assert!(get(ep.addr, "GET /metrics HTTP/1.1\r\n\r\n").contains("200 OK"));
        assert!(t.elapsed() < CLIENT_TIMEOUT + Duration::from_secs(2));
        stop.store(true, Ordering::Relaxed);
        ep.handle.join().expect("the endpoint's thread ends");

        let err = serve("0.0.0.0:0".parse().expect("addr"), || Ok(String::new()), stop).err().expect("refused");
        assert!(err.to_string().contains("must be loopback"), "{err}");
    }
}
