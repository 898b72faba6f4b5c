//! The review page's HTML, rendered on the server: no build step, no script or style from elsewhere. The only
//! script is the few lines that re-fetch a camera's card when its event stream says a verdict arrived.

use crate::operator::capture::{window_key, StoredWindow};
use failrag_ipc::{Status, Verdict};
use std::fmt::Write;
use std::path::Path;

/// Text for HTML: `&`, `<`, `>`, `"` and `'` escaped (attribute values are always double-quoted).
pub fn esc(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// A path segment for a URL (camera ids and keys are already restricted to safe characters; this is belt and braces).
pub fn seg(text: &str) -> String {
    text.bytes()
        .map(|b| {
            if b.is_ascii_alphanumeric() || b"-_.".contains(&b) {
                (b as char).to_string()
            } else {
                format!("%{b:02X}")
            }
        })
        .collect()
}

const STYLE: &str = "
body{font-family:system-ui,sans-serif;margin:1rem 2rem;color:#222;background:#fafafa}
h1{font-size:1.4rem} h2{font-size:1.15rem;margin:.2rem 0}
.card{border:1px solid #ccc;border-left:.6rem solid #999;border-radius:4px;padding:.6rem 1rem;margin:.8rem 0;background:#fff}
.status-normal{border-left-color:#2e7d32} .status-anomalous{border-left-color:#c62828} .status-unknown{border-left-color:#f9a825}
.badge{display:inline-block;padding:.1rem .5rem;border-radius:3px;color:#fff;font-weight:600;font-size:.85rem}
.b-normal{background:#2e7d32} .b-anomalous{background:#c62828} .b-unknown{background:#b28704}
.row{display:flex;gap:1rem;flex-wrap:wrap;align-items:flex-start}
img.composite{width:320px;height:320px;border:1px solid #aaa;image-rendering:auto}
figure{margin:0;font-size:.8rem;text-align:center} figure img{width:160px;height:160px;border:1px solid #aaa}
table{border-collapse:collapse;font-size:.9rem} td,th{border-bottom:1px solid #ddd;padding:.2rem .5rem;text-align:left;vertical-align:top}
.muted{color:#666;font-size:.85rem} .frames img{height:90px;margin-right:2px;border:1px solid #aaa}
.framebox{position:relative;display:inline-block} .roi{position:absolute;border:2px solid #1565c0;box-sizing:border-box;pointer-events:none}
form.label{border:1px solid #ddd;padding:.5rem;margin:.4rem 0;background:#fff} textarea{width:100%;font-family:monospace}
.ok{background:#e8f5e9;border:1px solid #2e7d32;padding:.6rem} .err{background:#ffebee;border:1px solid #c62828;padding:.6rem}
";

/// Re-fetches a camera's card when a verdict event names it (the page keeps working without script, on reload). The
/// stream is closed when the page is left: a page kept in the back-forward cache would otherwise hold one of the
/// browser's six connections to the host, and a few of them starve the next page's images.
const LIVE: &str = "
const es=new EventSource('/events');
addEventListener('pagehide',()=>es.close());
addEventListener('pageshow',e=>{if(e.persisted)location.reload();});
es.addEventListener('verdict',e=>{const d=JSON.parse(e.data);const el=document.getElementById('cam-'+d.camera);
if(!el)return;fetch('/card/'+encodeURIComponent(d.camera)).then(r=>r.ok?r.text():null).then(h=>{if(h)el.outerHTML=h;});});
";

/// Shows every `<time datetime>` in the viewer's own time zone (the operator reads the cell's clock, not UTC); the
/// UTC time stays in the title, and is the text where script is off. A card replaced by the live script is converted
/// too (the observer); a text already converted is left alone, so the observer's own change does not call it again.
const LOCAL_TIMES: &str = "
function localTimes(){const z=Intl.DateTimeFormat().resolvedOptions().timeZone||'local';
for(const t of document.querySelectorAll('time[datetime]')){const d=new Date(t.getAttribute('datetime'));
const s=isNaN(d)?null:d.toLocaleString('sv-SE')+' '+z;if(s&&t.textContent!==s)t.textContent=s;}}
localTimes();new MutationObserver(localTimes).observe(document.body,{childList:true,subtree:true});
";

pub fn page(title: &str, body: &str, live: bool) -> String {
    let live_script = if live { LIVE } else { "" };
    let script = format!("<script>{LOCAL_TIMES}{live_script}</script>");
    format!(
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><meta name=\"viewport\" content=\"width=device-width\">\
<title>{}</title><style>{STYLE}</style></head><body>{body}{script}</body></html>",
        esc(title)
    )
}

fn badge(status: Status) -> String {
    format!("<span class=\"badge b-{0}\">{0}</span>", status.name())
}

/// The objects of a verdict as a table.
fn objects_table(v: &Verdict) -> String {
    let mut t = String::from(
        "<table class=\"objects\"><tr><th>object</th><th>status</th><th>sub-failure</th><th>reason</th></tr>",
    );
    for (name, o) in &v.objects {
        let _ = write!(
            t,
            "<tr data-object=\"{}\"><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            esc(name),
            esc(name),
            badge(o.status),
            esc(&o.sub_failure),
            esc(&o.reason)
        );
    }
    t.push_str("</table>");
    t
}

/// The VLM's part in a few words.
fn vlm_line(v: &Verdict) -> String {
    let Some(o) = &v.vlm else { return "VLM: -".into() };
    let latency = v.latency.vlm_ms.map(|ms| format!(" in {:.1} s", ms / 1000.0)).unwrap_or_default();
    let detail = if o.detail.is_empty() { String::new() } else { format!(" ({})", esc(&o.detail)) };
    let model = if o.model.is_empty() { String::new() } else { format!(" {}", esc(&o.model)) };
    format!("VLM{model}: {}{latency}{detail}", o.state.name())
}

fn references(v: &Verdict, content_id: &str) -> String {
    let mut out = String::from("<div class=\"row refs\">");
    for r in &v.references {
        let _ = write!(
            out,
            "<figure class=\"ref\" data-entry=\"{}\" data-scenario=\"{}\"><img alt=\"reference {}\" src=\"/reference/{}.jpg?v={}\">\
<figcaption>{} · {}<br>{:.5}</figcaption></figure>",
            r.entry,
            esc(&r.scenario),
            r.entry,
            r.entry,
            seg(content_id),
            esc(&r.scenario),
            esc(&r.instance),
            r.distance
        );
    }
    out.push_str("</div>");
    out
}

/// One camera's card: its latest verdict, the window beside its nearest references.
pub fn camera_card(camera: &str, operation: &str, v: Option<&Verdict>, store: Option<&Path>) -> String {
    let Some(v) = v else {
        return format!(
            "<section class=\"card\" id=\"cam-{0}\"><h2>{0} · {1}</h2><p class=\"muted\">waiting for the first verdict</p></section>",
            esc(camera),
            esc(operation)
        );
    };
    let top = v.references.first();
    let key = window_key(v.window.start_wall_ns, v.window_id);
    let captured = store.is_some_and(|s| s.join(camera).join(&key).join("composite.png").is_file());
    let image = if captured {
        format!(
            "<a href=\"/window/{0}/{1}\"><img class=\"composite\" alt=\"window {2}\" src=\"/capture/{0}/{1}/composite.png\"></a>",
            seg(camera),
            seg(&key),
            v.window_id
        )
    } else {
        "<p class=\"muted\">window not captured</p>".into()
    };
    format!(
        "<section class=\"card status-{status}\" id=\"cam-{cam}\" data-window-id=\"{id}\" data-revision=\"{rev}\" data-final=\"{fin}\" \
data-top-scenario=\"{ts}\" data-top-entry=\"{te}\" data-content-id=\"{cid}\"><h2>{cam} · {op}</h2>\
<p>{badge} window {id}, revision {rev}{final_text} · {mode} · nearest {ts} at {dist:.5} · total {total:.0} ms · {vlm}</p>\
<div class=\"row\">{image}{refs}</div>{objects}</section>",
        status = v.overall_status.name(),
        cam = esc(camera),
        id = v.window_id,
        rev = v.revision,
        fin = v.is_final,
        ts = esc(top.map(|r| r.scenario.as_str()).unwrap_or("")),
        te = top.map(|r| r.entry.to_string()).unwrap_or_default(),
        cid = esc(&v.index.content_id),
        op = esc(operation),
        badge = badge(v.overall_status),
        final_text = if v.is_final { " (final)" } else { " (VLM pending)" },
        mode = if matches!(v.mode, failrag_ipc::Mode::RetrievalOnly) { "retrieval-only" } else { "VLM" },
        dist = top.map(|r| r.distance).unwrap_or(f32::NAN),
        total = v.latency.total_ms,
        vlm = vlm_line(v),
        refs = references(v, &v.index.content_id),
        objects = objects_table(v),
    )
}

/// Filters of the history table.
#[derive(Default)]
pub struct Filters {
    pub status: Option<String>,
    pub scenario: Option<String>,
}

/// A camera's recent captured windows, newest first, filtered.
pub fn history(camera: &str, windows: &[StoredWindow], f: &Filters) -> String {
    let mut scenarios: Vec<&str> =
        windows.iter().filter_map(|w| w.latest()?.references.first().map(|r| r.scenario.as_str())).collect();
    scenarios.sort_unstable();
    scenarios.dedup();
    let option = |value: &str, chosen: &Option<String>| {
        let sel = if chosen.as_deref() == Some(value) { " selected" } else { "" };
        format!("<option value=\"{0}\"{sel}>{0}</option>", esc(value))
    };
    let mut out = format!(
        "<h2>Recent windows of {cam}</h2><form method=\"get\" action=\"/\" class=\"filters\"><input type=\"hidden\" name=\"camera\" value=\"{cam}\">\
status <select name=\"status\"><option value=\"\">any</option>{}{}{}</select> nearest scenario <select name=\"scenario\"><option value=\"\">any</option>{}</select> \
<button>filter</button></form><table class=\"history\" id=\"history-{cam}\"><tr><th>window</th><th>captured</th><th>status</th><th>nearest</th><th>distance</th><th>label</th></tr>",
        option("normal", &f.status),
        option("anomalous", &f.status),
        option("unknown", &f.status),
        scenarios.iter().map(|s| option(s, &f.scenario)).collect::<String>(),
        cam = esc(camera),
    );
    for w in windows {
        let Some(v) = w.latest() else { continue };
        let top = v.references.first();
        if f.status.as_deref().is_some_and(|s| s != v.overall_status.name()) {
            continue;
        }
        if f.scenario.as_deref().is_some_and(|s| Some(s) != top.map(|r| r.scenario.as_str())) {
            continue;
        }
        let label = read_label(&w.dir).map(|l| esc(&l)).unwrap_or_default();
        let _ = write!(
            out,
            "<tr><td><a class=\"window-link\" data-window-id=\"{id}\" href=\"/window/{c}/{k}\">{id}</a></td><td>{time}</td><td>{}</td><td>{}</td><td>{:.5}</td><td>{label}</td></tr>",
            badge(v.overall_status),
            esc(top.map(|r| r.scenario.as_str()).unwrap_or("-")),
            top.map(|r| r.distance).unwrap_or(f32::NAN),
            id = v.window_id,
            c = seg(camera),
            k = seg(&w.key),
            time = wall_time_html(w.meta.start_wall_ns),
        );
    }
    out.push_str("</table>");
    out
}

/// `HH:MM:SS` UTC of a wall time, with the date (plain arithmetic: no time-zone database on the page's side).
pub fn wall_time(ns: u64) -> String {
    let (y, m, d, h, mi, sec) = failrag_ipc::clock::civil_utc(ns / 1_000_000_000);
    format!("{y:04}-{m:02}-{d:02} {h:02}:{mi:02}:{sec:02} UTC")
}

/// [`wall_time`] as a `<time>` element: UTC in the markup, the viewer's local time once the page's script ran.
pub fn wall_time_html(ns: u64) -> String {
    let (y, m, d, h, mi, sec) = failrag_ipc::clock::civil_utc(ns / 1_000_000_000);
    let utc = wall_time(ns);
    format!("<time datetime=\"{y:04}-{m:02}-{d:02}T{h:02}:{mi:02}:{sec:02}Z\" title=\"{utc}\">{utc}</time>")
}

/// The label a person gave a window, if any (`label.json` in its folder).
pub fn read_label(dir: &Path) -> Option<String> {
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("label.json")).ok()?).ok()?;
    Some(format!("{} {}", v["action"].as_str().unwrap_or(""), v["scenario"].as_str().unwrap_or("")))
}

/// One window: its images, every revision, and the three ways to label it.
/// `form_token` is the viewer's session's: every label form carries it, and a label without it is refused.
pub fn window_page(
    w: &StoredWindow,
    scenarios: &[String],
    template_json: &str,
    content_id: &str,
    form_token: &str,
) -> String {
    let cam = &w.meta.camera;
    let mut body = format!(
        "<p><a href=\"/\">← all cameras</a></p><h1>Window {} of {} · {} at {} Hz</h1><p class=\"muted\">{} · {} frames · key {}</p>",
        w.meta.window_id,
        esc(cam),
        esc(&w.meta.operation),
        w.meta.rate_hz,
        wall_time_html(w.meta.start_wall_ns),
        w.meta.frames.len(),
        esc(&w.key)
    );
    let _ = write!(
        body,
        "<div class=\"row\"><img class=\"composite\" alt=\"composite\" src=\"/capture/{0}/{1}/composite.png\">",
        seg(cam),
        seg(&w.key)
    );
    if let Some(v) = w.latest() {
        body.push_str(&references(v, content_id));
    }
    body.push_str("</div>");
    // The frames are stored whole; the encoder saw only the region of interest, drawn on each.
    let region = w.meta.region.map(|r| {
        let pc = |f: f32| format!("{:.2}%", f.clamp(0.0, 1.0) * 100.0);
        format!(
            "<span class=\"roi\" title=\"region of interest {r}\" style=\"left:{};top:{};width:{};height:{}\"></span>",
            pc(r.x),
            pc(r.y),
            pc(r.width),
            pc(r.height)
        )
    });
    if let Some(r) = w.meta.region {
        let _ = write!(body, "<p class=\"muted\">Frames cropped to the region of interest {r} (x,y,width,height) before they were tiled or embedded: the blue box.</p>");
    }
    body.push_str("<p class=\"frames\">");
    for i in 0..w.frame_paths().len() {
        let _ = write!(
            body,
            "<span class=\"framebox\"><img alt=\"frame {i}\" src=\"/capture/{}/{}/frame-{i:02}.jpg\">{}</span>",
            seg(cam),
            seg(&w.key),
            region.as_deref().unwrap_or("")
        );
    }
    body.push_str("</p>");
    for v in &w.revisions {
        let _ = write!(
            body,
            "<div class=\"card status-{}\"><h2>Revision {}{}</h2><p>{} · {}</p>{}</div>",
            v.overall_status.name(),
            v.revision,
            if v.is_final { " (final)" } else { "" },
            badge(v.overall_status),
            vlm_line(v),
            objects_table(v)
        );
    }
    let action = format!("/window/{}/{}/label", seg(cam), seg(&w.key));
    // The form token is hex (the session's random bytes): safe in an attribute as it is.
    let csrf = format!("<input type=\"hidden\" name=\"csrf\" value=\"{}\">", esc(form_token));
    let nearest = w.latest().and_then(|v| v.references.first()).map(|r| r.scenario.clone());
    body.push_str("<h2>Label this window</h2>");
    if let Some(label) = read_label(&w.dir) {
        let _ = write!(body, "<p class=\"muted\" id=\"labelled\">Labelled before: {}</p>", esc(&label));
    }
    if let Some(n) = &nearest {
        let _ = write!(
            body,
            "<form class=\"label\" method=\"post\" action=\"{action}\">{csrf}<input type=\"hidden\" name=\"action\" value=\"right\">\
<input type=\"hidden\" name=\"scenario\" value=\"{0}\"><button id=\"label-right\">This is right: it is {0}</button> \
<span class=\"muted\">adds the window to the memory as one more {0}</span></form>",
            esc(n)
        );
    }
    let options: String = scenarios.iter().map(|s| format!("<option value=\"{0}\">{0}</option>", esc(s))).collect();
    let _ = write!(
        body,
        "<form class=\"label\" method=\"post\" action=\"{action}\">{csrf}<input type=\"hidden\" name=\"action\" value=\"other\">\
This is wrong, it is <select name=\"scenario\" id=\"other-scenario\">{options}</select> <button id=\"label-other\">teach it</button></form>\
<form class=\"label\" method=\"post\" action=\"{action}\">{csrf}<input type=\"hidden\" name=\"action\" value=\"new\">\
New scenario <input name=\"scenario\" id=\"new-scenario\" pattern=\"[A-Za-z0-9_.\\-]{{1,64}}\" required> with this answer (the operation's template filled in):\
<textarea name=\"answer\" id=\"new-answer\" rows=\"10\">{}</textarea><button id=\"label-new\">teach the new scenario</button></form>",
        esc(template_json)
    );
    page(&format!("window {} · {cam}", w.meta.window_id), &body, false)
}

/// What a label did.
pub fn label_result(camera: &str, key: &str, outcome: Result<&crate::operator::teach::Added, String>) -> String {
    let back = format!(
        "<p><a href=\"/window/{0}/{1}\">back to the window</a> · <a href=\"/\">all cameras</a></p>",
        seg(camera),
        seg(key)
    );
    let body = match outcome {
        Ok(a) => format!(
            "<div class=\"ok\" id=\"added\" data-entry=\"{}\" data-scenario=\"{}\" data-content-id=\"{}\"><h1>Taught</h1>\
<p>Entry {} ({} / {} at {} Hz{}) is in the index, now {} entries. The agent takes the new index over within a second or two; \
the next window like this one retrieves it.</p></div>{back}",
            a.entry,
            esc(&a.scenario),
            esc(&a.content_id),
            a.entry,
            esc(&a.operation),
            esc(&a.scenario),
            a.rate_hz,
            if a.new_scenario { ", a new scenario" } else { "" },
            a.entries
        ),
        Err(why) => format!("<div class=\"err\" id=\"refused\"><h1>Not taught</h1><p>{}</p></div>{back}", esc(&why)),
    };
    page("label", &body, false)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_is_escaped_and_times_read_as_dates() {
        assert_eq!(esc("<a href=\"x\">'&'</a>"), "&lt;a href=&quot;x&quot;&gt;&#39;&amp;&#39;&lt;/a&gt;");
        assert_eq!(seg("cell 1/../x"), "cell%201%2F..%2Fx");
        assert_eq!(wall_time(0), "1970-01-01 00:00:00 UTC");
        assert_eq!(wall_time(1_765_895_412_000_000_000), "2025-12-16 14:30:12 UTC");
        assert_eq!(
            wall_time_html(1_765_895_412_000_000_000),
            "<time datetime=\"2025-12-16T14:30:12Z\" title=\"2025-12-16 14:30:12 UTC\">2025-12-16 14:30:12 UTC</time>"
        );
    }

    /// A window whose frames were cropped gets the region drawn on each of its (whole) frames, in percent of the
    /// frame; one of whole frames gets no box.
    #[test]
    fn the_region_of_interest_is_drawn_on_every_frame() {
        use crate::operator::capture::{CapturedFrame, CapturedMeta, StoredWindow};
        let dir = tempfile::tempdir().expect("tempdir");
        for i in 0..2 {
            std::fs::write(dir.path().join(format!("frame-{i:02}.jpg")), b"").expect("write");
        }
        let frames = (0..2).map(|i| CapturedFrame { sequence: i, capture_wall_ns: i * 1000 }).collect();
        let meta = CapturedMeta {
            camera: "cell1".into(),
            operation: "pick".into(),
            rate_hz: 1.0,
            window_id: 7,
            start_wall_ns: 0,
            end_wall_ns: 1000,
            frames,
            composition: failrag_method::compose::plan_composition(2, 64, 48, 448),
            model_sha256: "ab".repeat(32),
            index_content_id: "id".into(),
            difference: false,
            region: Some(failrag_index::Region { x: 0.1, y: 0.2, width: 0.5, height: 0.6 }),
        };
        let mut w = StoredWindow { dir: dir.path().to_path_buf(), key: "1-7".into(), meta, revisions: Vec::new() };
        let page = window_page(&w, &[], "{}", "id", "00");
        let drawn = "style=\"left:10.00%;top:20.00%;width:50.00%;height:60.00%\"";
        assert_eq!(page.matches(drawn).count(), 2, "{page}");
        assert!(page.contains("region of interest 0.1,0.2,0.5,0.6"), "{page}");
        w.meta.region = None;
        assert!(!window_page(&w, &[], "{}", "id", "00").contains("class=\"roi\""));
    }
}
