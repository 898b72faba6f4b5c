//! A real browser for the page tests: Debian's headless Chromium driven over WebDriver (chromedriver), whose
//! protocol is plain HTTP and JSON.

use crate::{free_port, Process};
use anyhow::{bail, Context, Result};
use serde_json::{json, Value};
use std::process::Command;
use std::time::{Duration, Instant};

/// WebDriver's key for an element reference.
const ELEMENT: &str = "element-6066-11e4-a52e-4f735466cecf";

pub struct Browser {
    addr: String,
    session: String,
    _driver: Process,
}

/// Where Debian puts Chromium and its driver, if installed.
pub fn chromium() -> Option<(String, String)> {
    let found = |names: &[&str]| {
        names
            .iter()
            .find(|n| Command::new(n).arg("--version").output().is_ok_and(|o| o.status.success()))
            .map(|n| n.to_string())
    };
    Some((found(&["/usr/bin/chromium", "chromium"])?, found(&["/usr/bin/chromedriver", "chromedriver"])?))
}

/// One request to chromedriver, reading the answer by its Content-Length (chromedriver keeps connections open).
fn http(addr: &str, method: &str, path: &str, body: &str) -> Result<(u16, String)> {
    use std::io::{BufRead, BufReader, Read, Write};
    let mut s = std::net::TcpStream::connect(addr)?;
    s.set_read_timeout(Some(Duration::from_secs(60)))?;
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    )?;
    let mut reader = BufReader::new(s);
    let mut line = String::new();
    reader.read_line(&mut line)?;
    let status = line.split_whitespace().nth(1).and_then(|c| c.parse().ok()).context("no HTTP status")?;
    let mut length = 0usize;
    loop {
        line.clear();
        reader.read_line(&mut line)?;
        if line.trim().is_empty() {
            break;
        }
        if let Some((name, value)) = line.split_once(':') {
            if name.trim().eq_ignore_ascii_case("content-length") {
                length = value.trim().parse().context("Content-Length")?;
            }
        }
    }
    let mut body = vec![0u8; length];
    reader.read_exact(&mut body)?;
    Ok((status, String::from_utf8_lossy(&body).into_owned()))
}

/// The time zone the test browser runs in (UTC+9, no daylight saving).
pub const BROWSER_TIME_ZONE: &str = "Asia/Tokyo";

impl Browser {
    /// Starts chromedriver and a headless Chromium session.
    pub fn start(chromium: &str, driver: &str) -> Result<Self> {
        let port = free_port()?;
        let driver = Process::spawn(
            "chromedriver",
            // A fixed zone away from UTC, so that the page's local times can be told from UTC.
            Command::new(driver)
                .arg(format!("--port={port}"))
                .env("TZ", BROWSER_TIME_ZONE)
                .stdout(std::process::Stdio::null()),
        )?;
        let addr = format!("127.0.0.1:{port}");
        let until = Instant::now() + Duration::from_secs(20);
        loop {
            if let Ok((200, body)) = http(&addr, "GET", "/status", "") {
                if body.contains("\"ready\":true") {
                    break;
                }
            }
            if Instant::now() > until {
                bail!("chromedriver did not get ready");
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let caps = json!({"capabilities": {"alwaysMatch": {"browserName": "chrome", "goog:chromeOptions": {
            "binary": chromium,
            "args": ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1280,1600"]}}}});
        let (status, body) = http(&addr, "POST", "/session", &caps.to_string())?;
        let v: Value = serde_json::from_str(&body).with_context(|| format!("session answer {status}: {body}"))?;
        let session = v["value"]["sessionId"].as_str().with_context(|| format!("no session: {body}"))?.to_string();
        Ok(Self { addr, session, _driver: driver })
    }

    fn call(&self, method: &str, path: &str, body: Value) -> Result<Value> {
        let body = if body.is_null() { String::new() } else { body.to_string() };
        let (status, text) = http(&self.addr, method, &format!("/session/{}{path}", self.session), &body)?;
        let v: Value = serde_json::from_str(&text).with_context(|| format!("{path}: {status} {text}"))?;
        if status != 200 {
            bail!("{method} {path}: {status} {}", v["value"]["message"].as_str().unwrap_or(&text));
        }
        Ok(v["value"].clone())
    }

    pub fn goto(&self, url: &str) -> Result<()> {
        self.call("POST", "/url", json!({"url": url})).map(|_| ())
    }

    /// The first element matching `css`, or `None`.
    pub fn find(&self, css: &str) -> Result<Option<String>> {
        let (status, text) = http(
            &self.addr,
            "POST",
            &format!("/session/{}/element", self.session),
            &json!({"using": "css selector", "value": css}).to_string(),
        )?;
        if status == 404 {
            return Ok(None);
        }
        let v: Value = serde_json::from_str(&text)?;
        Ok(v["value"][ELEMENT].as_str().map(str::to_string))
    }

    /// Waits for an element matching `css`.
    pub fn wait_for(&self, css: &str, timeout: Duration) -> Result<String> {
        let until = Instant::now() + timeout;
        loop {
            if let Some(e) = self.find(css)? {
                return Ok(e);
            }
            if Instant::now() > until {
                bail!("no {css} on the page within {timeout:?}; page: {}", self.source().unwrap_or_default());
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    pub fn attr(&self, element: &str, name: &str) -> Result<Option<String>> {
        Ok(self.call("GET", &format!("/element/{element}/attribute/{name}"), Value::Null)?.as_str().map(str::to_string))
    }

    pub fn text(&self, element: &str) -> Result<String> {
        Ok(self.call("GET", &format!("/element/{element}/text"), Value::Null)?.as_str().unwrap_or("").to_string())
    }

    pub fn click(&self, element: &str) -> Result<()> {
        self.call("POST", &format!("/element/{element}/click"), json!({})).map(|_| ())
    }

    pub fn clear(&self, element: &str) -> Result<()> {
        self.call("POST", &format!("/element/{element}/clear"), json!({})).map(|_| ())
    }

    pub fn type_text(&self, element: &str, text: &str) -> Result<()> {
        self.call("POST", &format!("/element/{element}/value"), json!({"text": text})).map(|_| ())
    }

    pub fn source(&self) -> Result<String> {
        Ok(self.call("GET", "/source", Value::Null)?.as_str().unwrap_or("").to_string())
    }

    pub fn current_url(&self) -> Result<String> {
        Ok(self.call("GET", "/url", Value::Null)?.as_str().unwrap_or("").to_string())
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = http(&self.addr, "DELETE", &format!("/session/{}", self.session), "");
    }
}
