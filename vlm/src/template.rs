//! An operation's answer template — the one type retrieval, `index verify` and the VLM share: the failure objects
//! it names, each scenario's ground truth checked against it, the JSON Schema sent as Ollama's `format`, and the
//! validation of what the VLM answers.
//!
//! ```json
//! { "robot_arm":         { "status": "normal | anomalous | unknown", "sub_failure": "gripper_slip | none", "reason": "text" },
//!   "payload":           { ... },
//!   "overall_operation": { ... } }
//! ```
//!
//! The template names the failure objects; each object's `sub_failure` may list its options (`"none | dropped"`), in
//! which case the schema makes them an enum (plus `unknown`, the only sub-failure that fits an `unknown` status).

use failrag_ipc::{ObjectVerdict, Status};
use serde_json::{json, Map, Value};
use std::collections::BTreeMap;

/// The overall object every template should carry; its status is the verdict's overall status.
pub const OVERALL: &str = "overall_operation";

/// The statuses the paper allows, in the schema's enum order.
pub const STATUSES: [&str; 3] = ["normal", "anomalous", "unknown"];

/// Why a template is refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TemplateError {
    #[error("template is not JSON: {0}")]
    NotJson(String),
    #[error("template must be a JSON object of failure objects")]
    NotAnObject,
    #[error("template names no failure objects")]
    Empty,
}

/// Why a scenario's ground truth does not fill its template.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum GroundTruthError {
    #[error("ground truth is not JSON: {0}")]
    NotJson(String),
    #[error("ground truth must be a JSON object")]
    NotAnObject,
    #[error("ground truth lacks failure object {0:?}")]
    MissingObject(String),
    #[error("{0}.status missing")]
    MissingStatus(String),
    #[error("{object}.status is {found:?}; expected normal, anomalous or unknown")]
    BadStatus { object: String, found: String },
    #[error("ground truth has failure object {0:?}, which the template does not name")]
    ExtraObject(String),
}

/// Why a VLM's answer does not fill the template, in words the repair request quotes back to the model.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AnswerError {
    #[error("the answer is not valid JSON ({0})")]
    NotJson(String),
    #[error("the answer must be a JSON object with one key per failure object")]
    NotAnObject,
    #[error("failure object {0:?} is missing")]
    MissingObject(String),
    #[error("{0:?} must be an object")]
    ObjectNotAnObject(String),
    #[error("{object}.{field} is missing")]
    MissingField { object: String, field: &'static str },
    #[error("{object}.{field} must be a string")]
    NotAString { object: String, field: &'static str },
    #[error("{object}.status is {found:?}; it must be one of normal, anomalous, unknown")]
    BadStatus { object: String, found: String },
    #[error("{object}.sub_failure is {found:?}; it must be one of {options}")]
    BadSubFailure { object: String, found: String, options: String },
    #[error("{0:?} is not a failure object of this template")]
    ExtraObject(String),
}

/// One failure object of a template.
#[derive(Debug, Clone, PartialEq)]
pub struct FailureObject {
    pub name: String,
    /// The sub-failures the template lists, or `None` for free text.
    pub sub_failures: Option<Vec<String>>,
}

/// A parsed answer template.
#[derive(Debug, Clone, PartialEq)]
pub struct AnswerTemplate {
    pub objects: Vec<FailureObject>,
    /// The template as given, for the prompt.
    pub text: String,
}

impl AnswerTemplate {
    /// Parses a template (`{"robot_arm": {"status": "…", "sub_failure": "none | collision", "reason": "…"}, …}`).
    pub fn parse(template_json: &str) -> Result<Self, TemplateError> {
        let value: Value = serde_json::from_str(template_json).map_err(|e| TemplateError::NotJson(e.to_string()))?;
        let map = value.as_object().ok_or(TemplateError::NotAnObject)?;
        if map.is_empty() {
            return Err(TemplateError::Empty);
        }
        let mut objects = Vec::new();
        for (name, spec) in map {
            let options = spec.get("sub_failure").and_then(Value::as_str).filter(|s| s.contains('|')).map(|s| {
                let mut v: Vec<String> = s.split('|').map(|o| o.trim().to_string()).filter(|o| !o.is_empty()).collect();
                if !v.iter().any(|o| o == "unknown") {
                    v.push("unknown".into());
                }
                v
            });
            objects.push(FailureObject { name: name.clone(), sub_failures: options });
        }
        Ok(Self { objects, text: serde_json::to_string_pretty(&value).unwrap_or_else(|_| template_json.to_string()) })
    }

    /// The failure object names, in the template's (sorted) order.
    pub fn names(&self) -> Vec<&str> {
        self.objects.iter().map(|o| o.name.as_str()).collect()
    }

    /// Parses a scenario's ground truth (`ground_truth.json`) and checks it fills exactly this template's objects with
    /// valid statuses; `sub_failure` and `reason` may be left out (empty).
    pub fn parse_ground_truth(
        &self,
        ground_truth_json: &str,
    ) -> Result<BTreeMap<String, ObjectVerdict>, GroundTruthError> {
        let value: Value =
            serde_json::from_str(ground_truth_json).map_err(|e| GroundTruthError::NotJson(e.to_string()))?;
        let map = value.as_object().ok_or(GroundTruthError::NotAnObject)?;
        let mut out = BTreeMap::new();
        for o in &self.objects {
            let name = &o.name;
            let obj = map.get(name).ok_or_else(|| GroundTruthError::MissingObject(name.clone()))?;
            let status_text = obj
                .get("status")
                .and_then(Value::as_str)
                .ok_or_else(|| GroundTruthError::MissingStatus(name.clone()))?;
            let status = Status::parse(status_text)
                .ok_or_else(|| GroundTruthError::BadStatus { object: name.clone(), found: status_text.to_string() })?;
            let text = |k: &str| obj.get(k).and_then(Value::as_str).unwrap_or("").to_string();
            out.insert(
                name.clone(),
                ObjectVerdict { status, sub_failure: text("sub_failure"), reason: text("reason") },
            );
        }
        if let Some(extra) = map.keys().find(|k| !self.objects.iter().any(|o| &o.name == *k)) {
            return Err(GroundTruthError::ExtraObject(extra.clone()));
        }
        Ok(out)
    }

    /// The JSON Schema for Ollama's `format`: every object required, each with `status` (enum), `sub_failure` and
    /// `reason`, no other keys. Ollama's grammar emits keys in schema order, so `status` comes first.
    pub fn json_schema(&self) -> Value {
        let mut properties = Map::new();
        for o in &self.objects {
            let sub = match &o.sub_failures {
                Some(options) => json!({"type": "string", "enum": options}),
                None => json!({"type": "string"}),
            };
            properties.insert(
                o.name.clone(),
                json!({
                    "type": "object",
                    "properties": {
                        "status": {"type": "string", "enum": STATUSES},
                        "sub_failure": sub,
                        "reason": {"type": "string"}
                    },
                    "required": ["status", "sub_failure", "reason"],
                    "additionalProperties": false
                }),
            );
        }
        json!({
            "type": "object",
            "properties": properties,
            "required": self.names(),
            "additionalProperties": false
        })
    }

    /// Validates a VLM answer against the template; the error names the first problem, in words the repair request
    /// can quote back to the model.
    pub fn validate(&self, answer: &str) -> Result<BTreeMap<String, ObjectVerdict>, AnswerError> {
        let text = strip_code_fence(answer.trim());
        let value: Value = serde_json::from_str(text).map_err(|e| AnswerError::NotJson(e.to_string()))?;
        let map = value.as_object().ok_or(AnswerError::NotAnObject)?;
        let mut out = BTreeMap::new();
        for o in &self.objects {
            let obj = map.get(&o.name).ok_or_else(|| AnswerError::MissingObject(o.name.clone()))?;
            let obj = obj.as_object().ok_or_else(|| AnswerError::ObjectNotAnObject(o.name.clone()))?;
            let field = |key: &'static str| -> Result<&str, AnswerError> {
                obj.get(key)
                    .ok_or_else(|| AnswerError::MissingField { object: o.name.clone(), field: key })?
                    .as_str()
                    .ok_or_else(|| AnswerError::NotAString { object: o.name.clone(), field: key })
            };
            let status_text = field("status")?;
            let status = match status_text {
                "normal" => Status::Normal,
                "anomalous" => Status::Anomalous,
                "unknown" => Status::Unknown,
                other => return Err(AnswerError::BadStatus { object: o.name.clone(), found: other.to_string() }),
            };
            let sub_failure = field("sub_failure")?;
            if let Some(options) = &o.sub_failures {
                if !options.iter().any(|x| x == sub_failure) {
                    return Err(AnswerError::BadSubFailure {
                        object: o.name.clone(),
                        found: sub_failure.to_string(),
                        options: options.join(", "),
                    });
                }
            }
            let reason = field("reason")?;
            out.insert(
                o.name.clone(),
                ObjectVerdict { status, sub_failure: sub_failure.to_string(), reason: reason.to_string() },
            );
        }
        if let Some(extra) = map.keys().find(|k| !self.objects.iter().any(|o| &o.name == *k)) {
            return Err(AnswerError::ExtraObject(extra.clone()));
        }
        Ok(out)
    }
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

/// Models asked for JSON sometimes wrap it in a Markdown fence; the JSON inside is still the answer.
fn strip_code_fence(text: &str) -> &str {
    let Some(rest) = text.strip_prefix("```") else { return text };
    let rest = rest.strip_prefix("json").unwrap_or(rest);
    rest.strip_suffix("```").unwrap_or(rest).trim()
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: &str = r#"{"robot_arm": {"status": "normal | anomalous | unknown", "sub_failure": "none | collision", "reason": "text"},
                        "overall_operation": {"status": "normal | anomalous | unknown", "sub_failure": "free text", "reason": "text"}}"#;

    #[test]
    fn schema_requires_every_object_and_enumerates_statuses() {
        let t = AnswerTemplate::parse(T).expect("template");
        let s = t.json_schema();
        assert_eq!(s["required"], json!(["overall_operation", "robot_arm"]));
        assert_eq!(s["properties"]["robot_arm"]["properties"]["status"]["enum"], json!(STATUSES));
        assert_eq!(
            s["properties"]["robot_arm"]["properties"]["sub_failure"]["enum"],
            json!(["none", "collision", "unknown"])
        );
        assert_eq!(s["properties"]["overall_operation"]["properties"]["sub_failure"], json!({"type": "string"}));
        assert_eq!(s["properties"]["robot_arm"]["required"], json!(["status", "sub_failure", "reason"]));
    }

    #[test]
    fn validation_accepts_a_filled_template_and_names_each_problem() {
        let t = AnswerTemplate::parse(T).expect("template");
        let good = r#"{"robot_arm": {"status": "anomalous", "sub_failure": "collision", "reason": "hit the pallet"},
                       "overall_operation": {"status": "anomalous", "sub_failure": "stopped", "reason": "arm hit"}}"#;
        let v = t.validate(good).expect("valid");
        assert_eq!(v["robot_arm"].status, Status::Anomalous);
        assert_eq!(v["overall_operation"].sub_failure, "stopped");
        assert!(t.validate(&format!("```json\n{good}\n```")).is_ok(), "a fenced answer is still the answer");

        let cases = [
            ("{not json", "not valid JSON"),
            ("[1, 2]", "must be a JSON object"),
            (
                r#"{"robot_arm": {"status": "normal", "sub_failure": "none", "reason": ""}}"#,
                "\"overall_operation\" is missing",
            ),
            (
                r#"{"robot_arm": {"status": "broken", "sub_failure": "none", "reason": ""}, "overall_operation": {"status": "normal", "sub_failure": "", "reason": ""}}"#,
                "robot_arm.status is \"broken\"",
            ),
            (
                r#"{"robot_arm": {"status": "normal", "sub_failure": "meteor", "reason": ""}, "overall_operation": {"status": "normal", "sub_failure": "", "reason": ""}}"#,
                "robot_arm.sub_failure is \"meteor\"",
            ),
            (
                r#"{"robot_arm": {"status": "normal", "sub_failure": "none"}, "overall_operation": {"status": "normal", "sub_failure": "", "reason": ""}}"#,
                "robot_arm.reason is missing",
            ),
            (
                r#"{"robot_arm": {"status": "normal", "sub_failure": "none", "reason": ""}, "overall_operation": {"status": "normal", "sub_failure": "", "reason": ""}, "cat": {}}"#,
                "\"cat\" is not a failure object",
            ),
        ];
        for (answer, expected) in cases {
            let err = t.validate(answer).expect_err(answer).to_string();
            assert!(err.contains(expected), "{answer}: {err}");
        }
    }

    const GT_TEMPLATE: &str = r#"{"payload": {"status": "normal | anomalous | unknown"}, "overall_operation": {}}"#;

    #[test]
    fn ground_truth_must_match_the_template() {
        let ok = r#"{"payload": {"status": "anomalous", "sub_failure": "dropped", "reason": "fell"},
                     "overall_operation": {"status": "anomalous"}}"#;
        let template = AnswerTemplate::parse(GT_TEMPLATE).expect("template");
        let gt = template.parse_ground_truth(ok).expect("valid");
        assert_eq!(gt["payload"].sub_failure, "dropped");
        assert_eq!(overall_status(&gt), Status::Anomalous);
        let missing = r#"{"payload": {"status": "normal"}}"#;
        assert_eq!(
            template.parse_ground_truth(missing).expect_err("missing"),
            GroundTruthError::MissingObject("overall_operation".into())
        );
        let bad = r#"{"payload": {"status": "fine"}, "overall_operation": {"status": "normal"}}"#;
        assert!(template.parse_ground_truth(bad).expect_err("bad status").to_string().contains("fine"));
        let extra = r#"{"payload": {"status": "normal"}, "overall_operation": {"status": "normal"}, "x": {}}"#;
        assert!(template.parse_ground_truth(extra).is_err());
    }

    #[test]
    fn overall_without_the_overall_object() {
        let mut m = BTreeMap::new();
        m.insert(
            "a".into(),
            ObjectVerdict { status: Status::Normal, sub_failure: String::new(), reason: String::new() },
        );
        assert_eq!(overall_status(&m), Status::Normal);
        m.insert(
            "b".into(),
            ObjectVerdict { status: Status::Unknown, sub_failure: String::new(), reason: String::new() },
        );
        assert_eq!(overall_status(&m), Status::Unknown);
    }
}
