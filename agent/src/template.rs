//! Answer templates and ground truth. An operation's template (`template.json`) names its failure objects; each
//! scenario's ground truth (`ground_truth.json`) fills every object with a status, a sub-failure and a reason.
//!
//! ```json
//! { "robot_arm":         { "status": "normal | anomalous | unknown", "sub_failure": "gripper_slip | none", "reason": "text" },
//!   "payload":           { ... },
//!   "overall_operation": { ... } }
//! ```

use anyhow::{bail, Context, Result};
use failrag_ipc::{ObjectVerdict, Status};
use std::collections::BTreeMap;

/// The overall object every template should carry; its status is the verdict's overall status.
pub const OVERALL: &str = "overall_operation";

/// The failure object names of a template, in the template's (sorted) order.
pub fn template_objects(template_json: &str) -> Result<Vec<String>> {
    let value: serde_json::Value = serde_json::from_str(template_json).context("template is not JSON")?;
    let map = value.as_object().context("template must be a JSON object of failure objects")?;
    if map.is_empty() {
        bail!("template names no failure objects");
    }
    Ok(map.keys().cloned().collect())
}

/// Parses a ground truth and checks it fills exactly the template's objects with valid statuses.
pub fn parse_ground_truth(template_json: &str, ground_truth_json: &str) -> Result<BTreeMap<String, ObjectVerdict>> {
    let objects = template_objects(template_json)?;
    let value: serde_json::Value = serde_json::from_str(ground_truth_json).context("ground truth is not JSON")?;
    let map = value.as_object().context("ground truth must be a JSON object")?;
    let mut out = BTreeMap::new();
    for name in &objects {
        let obj = map.get(name).with_context(|| format!("ground truth lacks failure object {name:?}"))?;
        let status_text = obj.get("status").and_then(|s| s.as_str()).with_context(|| format!("{name}.status missing"))?;
        let status = Status::parse(status_text)
            .with_context(|| format!("{name}.status is {status_text:?}; expected normal, anomalous or unknown"))?;
        let text = |k: &str| obj.get(k).and_then(|v| v.as_str()).unwrap_or("").to_string();
        out.insert(name.clone(), ObjectVerdict { status, sub_failure: text("sub_failure"), reason: text("reason") });
    }
    if let Some(extra) = map.keys().find(|k| !objects.contains(k)) {
        bail!("ground truth has failure object {extra:?}, which the template does not name");
    }
    Ok(out)
}

/// The overall status of a filled template: `overall_operation` if present, else anomalous if any object is,
/// else unknown if any object is, else normal.
pub fn overall_status(objects: &BTreeMap<String, ObjectVerdict>) -> Status {
    if let Some(o) = objects.get(OVERALL) {
        return o.status;
    }
    let statuses: Vec<Status> = objects.values().map(|o| o.status).collect();
    if statuses.contains(&Status::Anomalous) {
        Status::Anomalous
    } else if statuses.contains(&Status::Unknown) {
        Status::Unknown
    } else {
        Status::Normal
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: &str = r#"{"payload": {"status": "normal | anomalous | unknown"}, "overall_operation": {}}"#;

    #[test]
    fn ground_truth_must_match_the_template() {
        let ok = r#"{"payload": {"status": "anomalous", "sub_failure": "dropped", "reason": "fell"},
                     "overall_operation": {"status": "anomalous"}}"#;
        let gt = parse_ground_truth(T, ok).expect("valid");
        assert_eq!(gt["payload"].sub_failure, "dropped");
        assert_eq!(overall_status(&gt), Status::Anomalous);
        let missing = r#"{"payload": {"status": "normal"}}"#;
        assert!(format!("{:#}", parse_ground_truth(T, missing).expect_err("missing")).contains("overall_operation"));
        let bad = r#"{"payload": {"status": "fine"}, "overall_operation": {"status": "normal"}}"#;
        assert!(format!("{:#}", parse_ground_truth(T, bad).expect_err("bad status")).contains("fine"));
        let extra = r#"{"payload": {"status": "normal"}, "overall_operation": {"status": "normal"}, "x": {}}"#;
        assert!(parse_ground_truth(T, extra).is_err());
    }

    #[test]
    fn overall_without_the_overall_object() {
        let mut m = BTreeMap::new();
        m.insert("a".into(), ObjectVerdict { status: Status::Normal, sub_failure: String::new(), reason: String::new() });
        assert_eq!(overall_status(&m), Status::Normal);
        m.insert("b".into(), ObjectVerdict { status: Status::Unknown, sub_failure: String::new(), reason: String::new() });
        assert_eq!(overall_status(&m), Status::Unknown);
    }
}
