//! The page's sessions and its brake on guessing.
//!
//! A label teaches the agent, so it must come from the page a person opened, not from any local process or another
//! site's page in the operator's browser. Each browser gets a session: a random id in a cookie (`HttpOnly`,
//! `SameSite=Strict`) and a random form token that only the page's own HTML carries; a label must bring both, and an
//! `Origin` naming the page. In token mode the long-lived token is exchanged for a session once and never set as a
//! cookie (browsers send a host's cookies to every port of it). Failed attempts are counted per peer address, and a
//! peer that fails too often is refused for a while.

use std::collections::HashMap;
use std::io::Read;
use std::net::IpAddr;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The session cookie's name.
pub const COOKIE: &str = "failrag_session";
/// How long a session lasts without use.
const IDLE: Duration = Duration::from_secs(12 * 3600);
/// Sessions kept at most; the least recently used goes first.
const MAX_SESSIONS: usize = 256;
/// Failed attempts a peer may make per window before it is refused until the window ends.
pub const MAX_FAILURES: u32 = 10;
const FAILURE_WINDOW: Duration = Duration::from_secs(60);

/// `bytes` random bytes from the kernel, as hex.
fn random_hex(bytes: usize) -> std::io::Result<String> {
    let mut buf = vec![0u8; bytes];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut buf)?;
    Ok(buf.iter().map(|b| format!("{b:02x}")).collect())
}

struct Session {
    form_token: String,
    last_used: Instant,
}

/// One browser's session: its id (the cookie) and the form token its pages carry.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SessionRef {
    pub id: String,
    pub form_token: String,
}

/// The sessions of the page.
#[derive(Default)]
pub struct Sessions {
    by_id: Mutex<HashMap<String, Session>>,
}

impl Sessions {
    /// A new session (32 random bytes each for the id and the form token).
    pub fn create(&self) -> std::io::Result<SessionRef> {
        let (id, form_token) = (random_hex(32)?, random_hex(32)?);
        let mut by_id = self.by_id.lock().unwrap_or_else(|p| p.into_inner());
        let now = Instant::now();
        by_id.retain(|_, s| now.duration_since(s.last_used) < IDLE);
        while by_id.len() >= MAX_SESSIONS {
            let Some(oldest) = by_id.iter().min_by_key(|(_, s)| s.last_used).map(|(k, _)| k.clone()) else { break };
            by_id.remove(&oldest);
        }
        by_id.insert(id.clone(), Session { form_token: form_token.clone(), last_used: now });
        Ok(SessionRef { id, form_token })
    }

    /// The live session whose id the request's cookie header carries, if any.
    pub fn from_cookie(&self, cookie_header: Option<&str>) -> Option<SessionRef> {
        let id = cookie_header?
            .split(';')
            .map(str::trim)
            .find_map(|kv| kv.strip_prefix(COOKIE).and_then(|rest| rest.strip_prefix('=')))?;
        let mut by_id = self.by_id.lock().unwrap_or_else(|p| p.into_inner());
        let now = Instant::now();
        let session = by_id.get_mut(id)?;
        if now.duration_since(session.last_used) >= IDLE {
            by_id.remove(id);
            return None;
        }
        session.last_used = now;
        Some(SessionRef { id: id.to_string(), form_token: session.form_token.clone() })
    }
}

/// The `Set-Cookie` value of a session.
pub fn cookie(session: &SessionRef) -> String {
    format!("{COOKIE}={}; HttpOnly; SameSite=Strict; Path=/", session.id)
}

/// Failed attempts per peer address in the current window.
#[derive(Default)]
pub struct Failures {
    by_peer: Mutex<HashMap<IpAddr, (Instant, u32)>>,
}

impl Failures {
    /// Whether `peer` has failed too often lately.
    pub fn blocked(&self, peer: IpAddr) -> bool {
        let by_peer = self.by_peer.lock().unwrap_or_else(|p| p.into_inner());
        by_peer.get(&peer).is_some_and(|(since, n)| since.elapsed() < FAILURE_WINDOW && *n >= MAX_FAILURES)
    }

    /// Counts one failed attempt of `peer`.
    pub fn record(&self, peer: IpAddr) {
        let mut by_peer = self.by_peer.lock().unwrap_or_else(|p| p.into_inner());
        by_peer.retain(|_, (since, _)| since.elapsed() < FAILURE_WINDOW);
        let entry = by_peer.entry(peer).or_insert((Instant::now(), 0));
        entry.1 = entry.1.saturating_add(1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_session_is_found_by_its_cookie_only_and_carries_its_own_form_token() {
        let sessions = Sessions::default();
        let a = sessions.create().expect("session");
        let b = sessions.create().expect("session");
        assert_eq!((a.id.len(), a.form_token.len()), (64, 64), "32 random bytes each");
        assert!(a.id != b.id && a.form_token != b.form_token && a.id != a.form_token);
        let header = format!("other=1; {}; x=2", cookie(&a).split(';').next().expect("pair"));
        assert_eq!(sessions.from_cookie(Some(&header)), Some(a.clone()));
        assert_eq!(sessions.from_cookie(Some("failrag_session=0000")), None, "an id nobody was given");
        assert_eq!(sessions.from_cookie(Some(&format!("failrag_sessionX={}", a.id))), None);
        assert_eq!(sessions.from_cookie(None), None);
        assert!(cookie(&a).contains("HttpOnly") && cookie(&a).contains("SameSite=Strict"));
    }

    #[test]
    fn sessions_are_bounded_and_the_least_recently_used_goes_first() {
        let sessions = Sessions::default();
        let first = sessions.create().expect("session");
        let second = sessions.create().expect("session");
        std::thread::sleep(Duration::from_millis(5));
        assert!(sessions.from_cookie(Some(&format!("{COOKIE}={}", first.id))).is_some(), "first used again");
        for _ in 0..MAX_SESSIONS - 1 {
            sessions.create().expect("session");
        }
        assert!(sessions.from_cookie(Some(&format!("{COOKIE}={}", second.id))).is_none(), "least recently used");
        assert!(sessions.from_cookie(Some(&format!("{COOKIE}={}", first.id))).is_some());
    }

    #[test]
    fn a_peer_that_fails_too_often_is_blocked_and_others_are_not() {
        let failures = Failures::default();
        let (a, b): (IpAddr, IpAddr) = ("10.0.0.1".parse().expect("ip"), "10.0.0.2".parse().expect("ip"));
        for _ in 0..MAX_FAILURES - 1 {
            failures.record(a);
        }
        assert!(!failures.blocked(a));
        failures.record(a);
        assert!(failures.blocked(a) && !failures.blocked(b));
    }
}
