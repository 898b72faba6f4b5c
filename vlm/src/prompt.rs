//! The chat sent for one window, and the context size it needs.
//!
//! Message order (VLM-RAG):
//! 1. `system`: the operation's prompt, how to read a time-sequence grid, the answer template and its JSON Schema;
//! 2. one `user` message per retrieved reference, farthest first: its thumbnail and its ground-truth answer;
//! 3. the last `user` message: the live window's grid and the request to fill the template.
//!
//! The live window comes last, next to where the answer starts, and the nearest reference just before it. Ollama
//! drops the *oldest* non-system messages when a prompt overflows `num_ctx` (its `chatPrompt`), so this order also
//! means an undersized context loses the least similar references first, never the window itself — and `num_ctx` is
//! sized so that nothing is dropped (see [`crate::budget::ContextBudget`]). Plain-VLM mode sends 1 and 3 only.

use crate::backend::ChatMessage;
use crate::template::AnswerTemplate;

/// A reference sent as context.
#[derive(Debug, Clone)]
pub struct ReferenceExample {
    pub scenario: String,
    pub distance: f32,
    pub ground_truth_json: String,
    /// JPEG thumbnail from the index; references without one are sent as text only.
    pub thumbnail: Option<Vec<u8>>,
}

/// What the prompt says about the live window.
#[derive(Debug, Clone)]
pub struct WindowDescription<'a> {
    pub camera: &'a str,
    pub operation: &'a str,
    pub frames: usize,
    pub columns: u32,
    pub rows: u32,
    pub rate_hz: f32,
}

/// The whole chat for one window.
pub fn messages(
    operation_prompt: &str,
    template: &AnswerTemplate,
    window: &WindowDescription<'_>,
    window_jpeg: Vec<u8>,
    references: &[ReferenceExample],
) -> Vec<ChatMessage> {
    let schema = serde_json::to_string(&template.json_schema()).unwrap_or_default();
    let mut system = String::new();
    if !operation_prompt.trim().is_empty() {
        system.push_str(operation_prompt.trim());
        system.push_str("\n\n");
    }
    system.push_str(&format!(
        "Each image is a time sequence of camera frames of the {op} operation, tiled in a {c}x{r} grid and read left to \
         right, top to bottom, oldest first; frames are {period:.2} s apart. Decide for every failure object whether it \
         is normal, anomalous or unknown, name its sub-failure, and give a short reason an operator can act on. Say \
         unknown when the frames do not show it.\n\nAnswer only with JSON that fills this template:\n{tpl}\n\nThe answer \
         must match this JSON Schema:\n{schema}",
        op = window.operation,
        c = window.columns,
        r = window.rows,
        period = 1.0 / window.rate_hz.max(1e-3),
        tpl = template.text,
    ));
    let mut out = vec![ChatMessage { role: "system", content: system, images: vec![] }];
    let k = references.len();
    for (i, r) in references.iter().enumerate().rev() {
        out.push(ChatMessage {
            role: "user",
            content: format!(
                "Reference example {} of {k}: a recorded window of the scenario \"{}\" (embedding distance {:.4} from \
                 the live window). Its correct answer:\n{}",
                i + 1,
                r.scenario,
                r.distance,
                r.ground_truth_json.trim()
            ),
            images: r.thumbnail.iter().cloned().collect(),
        });
    }
    let context = if k > 0 {
        " The reference examples above are labelled windows of the same cell; use them as evidence, not as the answer."
    } else {
        ""
    };
    out.push(ChatMessage {
        role: "user",
        content: format!(
            "Live window from camera \"{}\" ({} frames).{context} Fill the template for this window. Answer with JSON only.",
            window.camera, window.frames
        ),
        images: vec![window_jpeg],
    });
    out
}

/// The repair request after an invalid answer: the model sees its answer and the validation error.
pub fn repair(mut chat: Vec<ChatMessage>, bad_answer: &str, error: &str) -> Vec<ChatMessage> {
    // The images were already read once; the repair only needs the text, which keeps the second prefill short.
    chat.push(ChatMessage { role: "assistant", content: bad_answer.chars().take(4000).collect(), images: vec![] });
    chat.push(ChatMessage {
        role: "user",
        content: format!("That answer is invalid: {error}. Answer again with JSON only, matching the schema exactly."),
        images: vec![],
    });
    chat
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_live_window_comes_last_and_the_nearest_reference_just_before_it() {
        let t = AnswerTemplate::parse(
            r#"{"payload": {"status": "normal | anomalous | unknown", "sub_failure": "none | dropped", "reason": ""}}"#,
        )
        .expect("template");
        let refs: Vec<ReferenceExample> = (0..3)
            .map(|i| ReferenceExample {
                scenario: format!("s{i}"),
                distance: i as f32 * 0.1,
                ground_truth_json: format!("{{\"payload\": {{\"status\": \"normal\", \"n\": {i}}}}}"),
                thumbnail: Some(vec![i as u8]),
            })
            .collect();
        let w = WindowDescription {
            camera: "cell1",
            operation: "pick_place",
            frames: 6,
            columns: 3,
            rows: 2,
            rate_hz: 2.5,
        };
        let m = messages("Boxes go on a pallet.", &t, &w, vec![9], &refs);
        assert_eq!(m.len(), 5);
        assert_eq!(m[0].role, "system");
        assert!(m[0].content.starts_with("Boxes go on a pallet.") && m[0].content.contains("\"enum\""));
        assert!(m[1].content.contains("\"s2\"") && m[3].content.contains("\"s0\""), "farthest first");
        assert_eq!(m[3].images, vec![vec![0u8]]);
        assert_eq!(m[4].images, vec![vec![9u8]]);
        let plain = messages("", &t, &w, vec![9], &[]);
        assert_eq!(plain.len(), 2);
        let r = repair(plain, "{bad", "the answer is not valid JSON");
        assert_eq!(r[2].role, "assistant");
        assert!(r[3].content.contains("not valid JSON") && r[3].images.is_empty());
    }
}
