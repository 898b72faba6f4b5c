//! The page's HTTP/1.1: one request per connection (`Connection: close`), parsed with `httparse`, a thread per
//! connection. Why not tiny_http (tried first): its connection pool can lose a wake-up, and a request then waits
//! until some other connection arrives; a browser loading a page's ten images stalled on one of them in about one
//! load in four.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

/// Longest request head (request line and headers) accepted.
const MAX_HEAD: usize = 16 * 1024;
/// Longest body accepted (a label's form with the answer JSON of a new scenario).
pub const MAX_BODY: usize = 256 * 1024;

pub struct Request {
    pub method: String,
    /// Path with its query, as sent.
    pub target: String,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Request {
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.iter().find(|(n, _)| n.eq_ignore_ascii_case(name)).map(|(_, v)| v.as_str())
    }

    pub fn path(&self) -> &str {
        self.target.split('?').next().unwrap_or("/")
    }

    /// The query's parameters, decoded.
    pub fn query(&self) -> Vec<(String, String)> {
        query(&self.target)
    }
}

/// Query parameters of a request target.
pub fn query(target: &str) -> Vec<(String, String)> {
    target.split_once('?').map(|(_, q)| form_urlencoded::parse(q.as_bytes()).into_owned().collect()).unwrap_or_default()
}

/// How long a client has, from its connection being accepted, to send its whole request (head and body).
pub const REQUEST_DEADLINE: Duration = Duration::from_secs(10);
/// How long one write to a client may block (a reply, or an event of a stream) before the connection is dropped.
pub const WRITE_TIMEOUT: Duration = Duration::from_secs(10);

/// Makes an accepted connection blocking, with `write_timeout` on every write: a client that stops reading (a
/// reply never read, a stalled event stream) gives its connection back instead of holding a thread forever.
pub fn prepare(stream: &TcpStream, write_timeout: Duration) -> std::io::Result<()> {
    stream.set_nonblocking(false)?;
    stream.set_write_timeout(Some(write_timeout))
}

/// One read, within what is left of `deadline`.
fn read_by(stream: &mut TcpStream, chunk: &mut [u8], deadline: Instant, what: &str) -> Result<usize, (u16, String)> {
    let left = deadline.saturating_duration_since(Instant::now());
    if left.is_zero() {
        return Err((408, format!("the request was not complete within {} s ({what})", REQUEST_DEADLINE.as_secs())));
    }
    stream.set_read_timeout(Some(left)).map_err(|e| (500, e.to_string()))?;
    match stream.read(chunk) {
        Ok(n) => Ok(n),
        Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
            Err((408, format!("the request was not complete within {} s ({what})", REQUEST_DEADLINE.as_secs())))
        }
        Err(e) => Err((400, format!("reading the request: {e}"))),
    }
}

/// Reads one request, or the status to refuse it with. Head and body must both arrive by `deadline` (set from the
/// connection's accept): a client dribbling a byte at a time cannot hold its slot past it.
pub fn read_request(stream: &mut TcpStream, deadline: Instant) -> Result<Request, (u16, String)> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 4096];
    let head_end = loop {
        if let Some(at) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break at + 4;
        }
        if buf.len() > MAX_HEAD {
            return Err((431, "request head too large".into()));
        }
        match read_by(stream, &mut chunk, deadline, "head")? {
            0 => return Err((400, "connection closed mid-request".into())),
            n => buf.extend_from_slice(&chunk[..n]),
        }
    };
    let mut headers = [httparse::EMPTY_HEADER; 64];
    let mut parsed = httparse::Request::new(&mut headers);
    match parsed.parse(&buf[..head_end]) {
        Ok(httparse::Status::Complete(_)) => {}
        Ok(httparse::Status::Partial) | Err(_) => return Err((400, "not an HTTP request".into())),
    }
    let method = parsed.method.unwrap_or("").to_string();
    let target = parsed.path.unwrap_or("/").to_string();
    let headers: Vec<(String, String)> = parsed
        .headers
        .iter()
        .map(|h| (h.name.to_string(), String::from_utf8_lossy(h.value).trim().to_string()))
        .collect();
    let length = match headers.iter().find(|(n, _)| n.eq_ignore_ascii_case("content-length")) {
        Some((_, v)) => v.parse::<usize>().map_err(|_| (400, "bad Content-Length".to_string()))?,
        None => 0,
    };
    if headers.iter().any(|(n, _)| n.eq_ignore_ascii_case("transfer-encoding")) {
        return Err((411, "send a Content-Length, not a chunked body".into()));
    }
    if length > MAX_BODY {
        return Err((413, format!("a body is at most {MAX_BODY} bytes")));
    }
    let mut body = buf[head_end..].to_vec();
    while body.len() < length {
        match read_by(stream, &mut chunk, deadline, "body")? {
            0 => return Err((400, "connection closed mid-body".into())),
            n => body.extend_from_slice(&chunk[..n]),
        }
    }
    body.truncate(length);
    Ok(Request { method, target, headers, body })
}

/// A complete response.
pub struct Reply {
    pub status: u16,
    pub content_type: &'static str,
    pub headers: Vec<(&'static str, String)>,
    pub body: Vec<u8>,
}

impl Reply {
    pub fn new(status: u16, content_type: &'static str, body: Vec<u8>) -> Self {
        Self { status, content_type, headers: Vec::new(), body }
    }

    pub fn with(mut self, name: &'static str, value: String) -> Self {
        self.headers.push((name, value));
        self
    }
}

pub fn reason(status: u16) -> &'static str {
    match status {
        200 => "OK",
        303 => "See Other",
        400 => "Bad Request",
        401 => "Unauthorized",
        403 => "Forbidden",
        404 => "Not Found",
        405 => "Method Not Allowed",
        408 => "Request Timeout",
        411 => "Length Required",
        413 => "Payload Too Large",
        415 => "Unsupported Media Type",
        421 => "Misdirected Request",
        429 => "Too Many Requests",
        431 => "Request Header Fields Too Large",
        503 => "Service Unavailable",
        _ => "Error",
    }
}

/// Headers every answer carries: nothing cached, no sniffing, no framing by other sites, scripts and styles only the
/// page's own.
const COMMON: &str = "Cache-Control: no-store\r\nX-Content-Type-Options: nosniff\r\nReferrer-Policy: same-origin\r\n\
Content-Security-Policy: default-src 'self'; script-src 'unsafe-inline' 'self'; style-src 'unsafe-inline'; img-src 'self'; frame-ancestors 'none'; form-action 'self'; base-uri 'none'\r\n\
Connection: close\r\n";

pub fn write_reply(stream: &mut TcpStream, reply: &Reply, head_only: bool) -> std::io::Result<()> {
    let mut head = format!(
        "HTTP/1.1 {} {}\r\nContent-Type: {}\r\nContent-Length: {}\r\n{COMMON}",
        reply.status,
        reason(reply.status),
        reply.content_type,
        reply.body.len()
    );
    for (name, value) in &reply.headers {
        // Values are made by this module's callers; a line break would split the header, so it is dropped.
        if !value.contains(['\r', '\n']) {
            head.push_str(&format!("{name}: {value}\r\n"));
        }
    }
    head.push_str("\r\n");
    stream.write_all(head.as_bytes())?;
    if !head_only {
        stream.write_all(&reply.body)?;
    }
    stream.flush()
}

/// The head of an event stream (its body runs until the connection closes).
pub fn write_event_stream_head(stream: &mut TcpStream) -> std::io::Result<()> {
    stream.write_all(
        format!("HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\n{COMMON}X-Accel-Buffering: no\r\n\r\nretry: 2000\n\n")
            .as_bytes(),
    )?;
    stream.flush()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sends `raw` to a fresh connection and returns what `read_request` made of it.
    fn parse(raw: Vec<u8>) -> Result<Request, (u16, String)> {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
        let addr = listener.local_addr().expect("addr");
        let writer = std::thread::spawn(move || {
            let mut s = TcpStream::connect(addr).expect("connect");
            let _ = s.write_all(&raw);
            let _ = s.shutdown(std::net::Shutdown::Write);
            let mut sink = Vec::new();
            let _ = s.read_to_end(&mut sink);
        });
        let (mut stream, _) = listener.accept().expect("accept");
        let parsed = read_request(&mut stream, Instant::now() + REQUEST_DEADLINE);
        drop(stream);
        writer.join().expect("writer");
        parsed
    }

    #[test]
    fn requests_are_parsed_and_hostile_ones_refused_with_a_status() {
        let r = parse(b"POST /window/a/1-2/label?x=1 HTTP/1.1\r\nHost: h\r\nContent-Length: 5\r\n\r\nab=cd".to_vec())
            .expect("valid");
        assert_eq!((r.method.as_str(), r.path(), r.header("host")), ("POST", "/window/a/1-2/label", Some("h")));
        assert_eq!(r.body, b"ab=cd");
        assert_eq!(r.query(), [("x".to_string(), "1".to_string())]);
        let status = |raw: &[u8]| parse(raw.to_vec()).err().map(|e| e.0);
        assert_eq!(status(b"nonsense\r\n\r\n"), Some(400));
        assert_eq!(status(b"GET / HTTP/1.1\r\nContent-Length: x\r\n\r\n"), Some(400));
        assert_eq!(status(b"POST / HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n"), Some(411));
        assert_eq!(
            status(format!("POST / HTTP/1.1\r\nContent-Length: {}\r\n\r\n", MAX_BODY + 1).as_bytes()),
            Some(413)
        );
        assert_eq!(status(b"POST / HTTP/1.1\r\nContent-Length: 10\r\n\r\nshort"), Some(400));
        let mut huge = b"GET / HTTP/1.1\r\n".to_vec();
        huge.extend(std::iter::repeat_n(b'a', MAX_HEAD + 10));
        assert_eq!(status(&huge), Some(431));
    }

    /// A client that sends a byte of its head every 50 ms keeps every single read within any per-read timeout; the
    /// deadline from accept ends it anyway, with 408, at the deadline and not a read later.
    #[test]
    fn a_request_dribbled_past_its_deadline_is_refused_at_the_deadline() {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
        let addr = listener.local_addr().expect("addr");
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let dribbler = std::thread::spawn({
            let stop = std::sync::Arc::clone(&stop);
            move || {
                let mut s = TcpStream::connect(addr).expect("connect");
                for b in
                    b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa"
                {
                    if stop.load(std::sync::atomic::Ordering::Relaxed) || s.write_all(&[*b]).is_err() {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(50));
                }
            }
        });
        let (mut stream, _) = listener.accept().expect("accept");
        let started = Instant::now();
        let err = read_request(&mut stream, started + Duration::from_millis(400)).err().expect("refused");
        let took = started.elapsed();
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        drop(stream);
        dribbler.join().expect("dribbler");
        assert_eq!(err.0, 408, "{err:?}");
        assert!(took >= Duration::from_millis(390) && took < Duration::from_millis(1500), "{took:?}");
    }

    /// A client that never reads its reply: with the write timeout, writing a large reply fails after it, instead of
    /// blocking the connection's thread for as long as the client stays connected.
    #[test]
    fn a_reply_never_read_gives_the_connection_back_after_the_write_timeout() {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
        let addr = listener.local_addr().expect("addr");
        let client = TcpStream::connect(addr).expect("connect");
        let (mut stream, _) = listener.accept().expect("accept");
        prepare(&stream, Duration::from_millis(300)).expect("prepare");
        let reply = Reply::new(200, "application/octet-stream", vec![0u8; 64 * 1024 * 1024]);
        let started = Instant::now();
        assert!(write_reply(&mut stream, &reply, false).is_err(), "64 MB into a socket nobody reads");
        assert!(started.elapsed() < Duration::from_secs(5), "{:?}", started.elapsed());
        drop(client);
    }
}
