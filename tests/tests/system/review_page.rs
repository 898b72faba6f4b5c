//! `failrag-agent serve`, the review page, in a real browser (Debian's headless Chromium over WebDriver) against the
//! real agent and bridge: a verdict appears live, a window the agent got wrong is labelled as a new scenario, and the
//! next window of that replayed scenario retrieves the new entry. And the page's access rules, over plain HTTP.

use failrag_process::log_events;
use failrag_tests::browser::{chromium, Browser};
use failrag_tests::*;
use std::process::Command;
use std::time::{Duration, Instant};

fn serve(config: &std::path::Path, listen: &str, extra: &[&str]) -> Process {
    let mut p = Process::spawn(
        "serve",
        Command::new(binary("failrag-agent").expect("agent"))
            .args(["serve", "--config"])
            .arg(config)
            .args(["--listen", listen])
            .args(extra),
    )
    .expect("serve starts");
    p.wait_for_log(log_events::SERVING, Duration::from_secs(20)).expect("serving");
    p
}

#[test]
fn a_window_labelled_in_the_browser_is_retrieved_as_the_new_entry_next_time() {
    let Some((chromium, driver)) = chromium() else {
        skip("chromium and chromium-driver are not installed (Debian packages chromium, chromium-driver)");
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let (dataset, index) = dataset_without(dir.path(), "box_dropped").expect("dataset and index");
    let capture = dir.path().join("capture");
    let d =
        Deployment::new(dir.path(), "page", &index, &format!("dataset = {dataset:?}\n[capture]\ndir = {capture:?}\n"))
            .expect("deployment");
    let mut agent = d.agent().expect("agent");
    let listen = format!("127.0.0.1:{}", free_port().expect("port"));
    // Every label waits 1.5 s (a test hook) so that the last one can be caught in flight by a stop.
    let mut serve = Process::spawn(
        "serve",
        Command::new(binary("failrag-agent").expect("agent"))
            .args(["serve", "--config"])
            .arg(&d.config)
            .args(["--listen", &listen])
            .env("FAILRAG_TEST_LABEL_DELAY_MS", "1500"),
    )
    .expect("serve starts");
    serve.wait_for_log(log_events::SERVING, Duration::from_secs(20)).expect("serving");
    let browser = Browser::start(&chromium, &driver).expect("browser");
    let card = format!("#cam-{}", d.camera);

    // Before any frame: the card waits. Then the bridge starts and the first verdict appears without a reload.
    browser.goto(&format!("http://{listen}/")).expect("page");
    browser.wait_for(&card, Duration::from_secs(10)).expect("the camera's card");
    assert!(browser.find(&format!("{card}[data-window-id]")).expect("find").is_none(), "no verdict yet");
    let _bridge = d.replay_bridge().expect("bridge");
    let live = browser.wait_for(&format!("{card}[data-window-id]"), Duration::from_secs(40)).expect("a live verdict");
    assert!(browser.attr(&live, "data-top-scenario").expect("attr").is_some_and(|s| !s.is_empty()));
    assert!(
        browser.find(&format!("{card} img.composite")).expect("find").is_some(),
        "the window beside its references"
    );
    assert!(browser.find(&format!("{card} figure.ref img")).expect("find").is_some(), "reference thumbnails");

    // Window 2 shows box_dropped, which the index lacks: open it from the history once it is there.
    let link = ".window-link[data-window-id=\"2\"]";
    let until = Instant::now() + Duration::from_secs(30);
    let link = loop {
        browser.goto(&format!("http://{listen}/")).expect("reload");
        if let Some(l) = browser.find(link).expect("find") {
            break l;
        }
        assert!(Instant::now() < until, "window 2 never appeared in the history");
        std::thread::sleep(Duration::from_millis(500));
    };
    browser.click(&link).expect("open window 2");
    let nearest = browser.wait_for("figure.ref", Duration::from_secs(10)).expect("references");
    assert_ne!(browser.attr(&nearest, "data-scenario").expect("attr").as_deref(), Some("box_dropped"));

    // "New scenario": its name and the template filled in.
    let answer = std::fs::read_to_string(
        workspace_root().join("tests/fixtures/dataset/pick_place/box_dropped/ground_truth.json"),
    )
    .expect("ground truth");
    let name = browser.wait_for("#new-scenario", Duration::from_secs(5)).expect("name field");
    browser.type_text(&name, "box_dropped").expect("type");
    let text = browser.wait_for("#new-answer", Duration::from_secs(5)).expect("answer field");
    browser.clear(&text).expect("clear");
    browser.type_text(&text, &answer).expect("type");
    browser.click(&browser.wait_for("#label-new", Duration::from_secs(5)).expect("button")).expect("submit");
    let added = browser.wait_for("#added", Duration::from_secs(60)).expect("the label was taught");
    let entry = browser.attr(&added, "data-entry").expect("attr").expect("entry");
    let content_id = browser.attr(&added, "data-content-id").expect("attr").expect("content id");
    assert_eq!(browser.attr(&added, "data-scenario").expect("attr").as_deref(), Some("box_dropped"));
    agent.wait_for_log(log_events::INDEX_REPLACED, Duration::from_secs(10)).expect("the agent takes the new index");

    // Back on the live page: the next box_dropped window (ids 2, 5, 8, …) retrieves the new entry.
    browser.goto(&format!("http://{listen}/")).expect("page");
    let until = Instant::now() + Duration::from_secs(60);
    loop {
        assert!(Instant::now() < until, "no box_dropped window retrieved the new entry in time");
        std::thread::sleep(Duration::from_millis(200));
        let Some(c) = browser.find(&card).expect("find") else { continue };
        let attr = |n: &str| browser.attr(&c, n).ok().flatten().unwrap_or_default();
        let id: u64 = attr("data-window-id").parse().unwrap_or(0);
        if attr("data-content-id") != content_id || id % 3 != 2 {
            continue;
        }
        assert_eq!(attr("data-top-scenario"), "box_dropped", "window {id}");
        assert_eq!(attr("data-top-entry"), entry, "window {id}");
        let status = browser.find(&format!("{card}.status-anomalous")).expect("find");
        assert!(status.is_some(), "window {id} is shown anomalous");
        break;
    }
    assert!(dataset.join("pick_place/box_dropped/ground_truth.json").is_file(), "the label went into the dataset too");

    // Wall times in the viewer's zone (the browser runs in UTC+9), UTC kept in the title.
    let time = browser.wait_for("time[datetime]", Duration::from_secs(10)).expect("a wall time on the page");
    let shown = browser.text(&time).expect("text");
    let utc = browser.attr(&time, "title").expect("attr").unwrap_or_default();
    assert!(shown.ends_with(failrag_tests::browser::BROWSER_TIME_ZONE), "{shown:?} (UTC {utc:?})");
    let hour = |t: &str| t.get(11..13).and_then(|h| h.parse::<u32>().ok());
    assert_eq!(hour(&shown), hour(&utc).map(|h| (h + 9) % 24), "{shown:?} is not {utc:?} + 9 h");

    // The history's filters, and the other two labels, as the page's forms send them.
    let (status, page) =
        http_with_host(&listen, &listen, "GET", &format!("/?camera={}&status=anomalous", d.camera), "").expect("http");
    assert_eq!(status, 200);
    let table = page.split("class=\"history\"").nth(1).expect("a history table");
    let rows = table.matches("<tr><td>").count();
    assert!(rows >= 1 && table.matches("b-anomalous").count() == rows, "only anomalous rows: {rows}");
    assert!(!table.contains("b-normal"), "no normal window passes the filter");
    let key = |id: u64| {
        std::fs::read_dir(capture.join(&d.camera))
            .expect("captures")
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .find(|k| k.ends_with(&format!("-{id}")))
    };
    // As a browser does: the window's page first (its session cookie and the form token in its forms), then the post.
    let post = |key: &str, form: &str| {
        let page = raw(
            &listen,
            &format!("GET /window/{}/{key} HTTP/1.1\r\nHost: {listen}\r\nConnection: close\r\n\r\n", d.camera),
        );
        let session = set_cookie(&page, "failrag_session").expect("a session");
        let csrf = page.split("name=\"csrf\" value=\"").nth(1).and_then(|v| v.split('"').next()).expect("a form token");
        let form = format!("{form}&csrf={csrf}");
        raw(&listen, &format!("POST /window/{}/{key}/label HTTP/1.1\r\nHost: {listen}\r\nOrigin: http://{listen}\r\nCookie: failrag_session={session}\r\nContent-Type: application/x-www-form-urlencoded\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{form}", d.camera, form.len()))
    };
    let first = key(1).expect("window 1 kept");
    let answer = post(&first, "action=right&scenario=normal");
    assert!(answer.contains("id=\"added\"") && answer.contains("data-scenario=\"normal\""), "{answer}");
    let third = key(3).expect("window 3 kept");
    let answer = post(&third, "action=other&scenario=no_such_scenario");
    assert!(
        answer.contains("id=\"refused\"") && answer.contains("is new to pick_place"),
        "an unknown scenario needs its answer"
    );
    let answer = post(&third, "action=other&scenario=box_upside_down");
    assert!(answer.contains("id=\"added\""), "{answer}");
    let (_, window_page) =
        http_with_host(&listen, &listen, "GET", &format!("/window/{}/{third}", d.camera), "").expect("http");
    assert!(
        window_page.contains("id=\"labelled\"") && window_page.contains("other box_upside_down"),
        "the label is kept"
    );

    // SIGTERM while a label is in flight: the page finishes it (answered, taught, kept beside its window) before it
    // exits, rather than being cut off between the dataset's write and the index's.
    let fourth = key(4).expect("window 4 kept");
    serve.drain();
    let waits_before = serve.count_logged("a label waits (test hook)");
    let answer = std::thread::scope(|s| {
        let in_flight = s.spawn(|| post(&fourth, "action=right&scenario=normal"));
        serve
            .wait_for_logged("a label waits (test hook)", waits_before + 1, Duration::from_secs(10))
            .expect("the label is in flight");
        serve.terminate().expect("SIGTERM");
        in_flight.join().expect("the label's client")
    });
    assert!(answer.contains("id=\"added\""), "the label in flight was finished: {answer}");
    assert!(serve.wait(Duration::from_secs(30)).expect("serve exits").success());
    let fourth = key(4).expect("window 4");
    assert!(capture.join(&d.camera).join(&fourth).join("label.json").is_file(), "its label is kept");
}

/// One raw HTTP/1.1 exchange: the whole response, head and body.
fn raw(addr: &str, request: &str) -> String {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(10))).expect("timeout");
    s.write_all(request.as_bytes()).expect("write");
    let mut text = String::new();
    if let Err(e) = s.read_to_string(&mut text) {
        panic!("reading the answer to {:?}: {e}; read so far: {text:?}", request.lines().next());
    }
    text
}

fn status_of(response: &str) -> u16 {
    response.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0)
}

/// The value of the response's `Set-Cookie` header for `name`, if it sets one.
fn set_cookie(response: &str, name: &str) -> Option<String> {
    response
        .split("\r\n\r\n")
        .next()?
        .lines()
        .filter_map(|l| l.strip_prefix("Set-Cookie: "))
        .find_map(|c| c.split(';').next()?.strip_prefix(&format!("{name}=")).map(str::to_string))
}

/// A label's POST with the given extra headers and form.
fn label_post(addr: &str, host: &str, camera: &str, headers: &str, form: &str) -> String {
    raw(
        addr,
        &format!(
            "POST /window/{camera}/1-1/label HTTP/1.1\r\nHost: {host}\r\n{headers}Content-Type: application/x-www-form-urlencoded\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{form}",
            form.len()
        ),
    )
}

#[test]
fn the_page_answers_only_its_own_address_and_elsewhere_needs_its_token() {
    let dir = tempfile::tempdir().expect("tempdir");
    let index = build_fixture_index(dir.path()).expect("index");
    let d = Deployment::new(dir.path(), "pageauth", &index, "").expect("deployment");
    let port = free_port().expect("port");
    let listen = format!("127.0.0.1:{port}");
    let mut local = serve(&d.config, &listen, &[]);
    assert_eq!(http_with_host(&listen, &listen, "GET", "/healthz", "").expect("http").0, 200);
    assert_eq!(http_with_host(&listen, &format!("localhost:{port}"), "GET", "/", "").expect("http").0, 200);
    let (status, body) = http_with_host(&listen, "attacker.example", "GET", "/", "").expect("http");
    assert_eq!(status, 421, "a rebinding name is refused: {body}");
    for path in ["/capture/x/../../etc/passwd", "/window/nope/1-1", "/reference/zz.jpg", "/card/nope"] {
        assert_eq!(http_with_host(&listen, &listen, "GET", path, "").expect("http").0, 404, "{path}");
    }
    // On loopback too, a label needs the page: a local process that only names the Host is refused, and so is one
    // that adds an Origin, a session it was given, or a made-up form token.
    let form = "action=new&scenario=x&answer=%7B%7D";
    let origin = format!("Origin: http://{listen}\r\n");
    let refused = |response: String, why: &str| {
        assert_eq!(status_of(&response), 403, "{why}: {}", response.lines().next().unwrap_or(""));
    };
    refused(label_post(&listen, &listen, &d.camera, "", form), "Host alone");
    refused(label_post(&listen, &listen, &d.camera, &origin, form), "no session");
    let page =
        raw(&listen, &format!("GET /window/{}/1-1 HTTP/1.1\r\nHost: {listen}\r\nConnection: close\r\n\r\n", d.camera));
    let session = set_cookie(&page, "failrag_session").expect("a window page gives its viewer a session");
    assert_eq!(session.len(), 64, "32 random bytes");
    let with_session = format!("{origin}Cookie: failrag_session={session}\r\n");
    refused(label_post(&listen, &listen, &d.camera, &with_session, form), "no form token");
    refused(label_post(&listen, &listen, &d.camera, &with_session, &format!("{form}&csrf={session}")), "a wrong token");
    let other_site = format!("Origin: http://attacker.example\r\nCookie: failrag_session={session}\r\n");
    refused(label_post(&listen, &listen, &d.camera, &other_site, form), "another site's page");
    // Five refusals so far; five more and this address is refused outright for a minute.
    for _ in 0..5 {
        refused(label_post(&listen, &listen, &d.camera, "", form), "Host alone");
    }
    let blocked = raw(&listen, &format!("GET /healthz HTTP/1.1\r\nHost: {listen}\r\nConnection: close\r\n\r\n"));
    assert_eq!(status_of(&blocked), 429, "too many failed attempts: {blocked}");
    local.terminate().expect("SIGTERM");
    assert!(local.wait(Duration::from_secs(10)).expect("exits").success());

    // Any other address: refused without a token, and with a short one; with a long one, only requests that carry
    // it, and the token is exchanged for a session, never set as a cookie itself.
    let out = Command::new(binary("failrag-agent").expect("agent"))
        .args(["serve", "--config"])
        .arg(&d.config)
        .args(["--listen", "0.0.0.0:0"])
        .output()
        .expect("runs");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("needs a token"), "{}", String::from_utf8_lossy(&out.stderr));
    let short = dir.path().join("short-token");
    std::fs::write(&short, "s3cret-token\n").expect("write");
    let out = Command::new(binary("failrag-agent").expect("agent"))
        .args(["serve", "--config"])
        .arg(&d.config)
        .args(["--listen", "0.0.0.0:0", "--token-file"])
        .arg(&short)
        .output()
        .expect("runs");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("fewer than 32"), "{}", String::from_utf8_lossy(&out.stderr));
    let secret = "7c1f0e2b9a4d63e5f8a1b2c3d4e5f60718293a4b5c6d7e8f9a0b1c2d3e4f5a6b";
    let token = dir.path().join("token");
    std::fs::write(&token, format!("{secret}\n")).expect("write");
    let port = free_port().expect("port");
    let mut remote = serve(&d.config, &format!("0.0.0.0:{port}"), &["--token-file", token.to_str().expect("utf-8")]);
    assert!(remote.seen.iter().any(|l| l.contains("every request needs the token")), "the log says so");
    let addr = format!("127.0.0.1:{port}");
    assert_eq!(http(&addr, "GET", "/", "").expect("http").0, 401);
    assert_eq!(http(&addr, "GET", "/?token=wrong", "").expect("http").0, 401);
    let exchanged = raw(&addr, &format!("GET /?token={secret} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"));
    assert_eq!(status_of(&exchanged), 303, "the token in the query is exchanged for a session");
    let session = set_cookie(&exchanged, "failrag_session").expect("a session cookie");
    assert!(!exchanged.contains(secret.get(8..40).expect("part")), "the token itself is never sent back");
    assert!(set_cookie(&exchanged, "failrag_token").is_none());
    let with_session = raw(
        &addr,
        &format!("GET / HTTP/1.1\r\nHost: x\r\nCookie: failrag_session={session}\r\nConnection: close\r\n\r\n"),
    );
    assert_eq!(status_of(&with_session), 200);
    let bearer = raw(
        &addr,
        &format!("GET / HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {secret}\r\nConnection: close\r\n\r\n"),
    );
    assert_eq!(status_of(&bearer), 200);
    let token_cookie = raw(
        &addr,
        &format!("GET / HTTP/1.1\r\nHost: x\r\nCookie: failrag_token={secret}\r\nConnection: close\r\n\r\n"),
    );
    assert_eq!(status_of(&token_cookie), 401, "the raw token is no cookie");
    // A label with the token but not from the page (a script, or another site's page): refused before anything is
    // read or taught.
    refused(
        label_post(&addr, &addr, &d.camera, &format!("Authorization: Bearer {secret}\r\n"), form),
        "bearer, no page",
    );
    let other_site = format!("Origin: http://attacker.example\r\nCookie: failrag_session={session}\r\n");
    refused(label_post(&addr, &addr, &d.camera, &other_site, form), "another site's page");
    remote.terminate().expect("SIGTERM");
    assert!(remote.wait(Duration::from_secs(10)).expect("exits").success());
}
