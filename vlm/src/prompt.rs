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
    /// Set when nothing in memory matched the window (the retrieval's open-set check): the VLM is told so.
    pub unmatched: Option<Unmatched<'a>>,
}

/// What the retrieval found for a window that matched nothing in memory.
#[derive(Debug, Clone, Copy)]
pub struct Unmatched<'a> {
    /// The nearest reference's scenario, which did not match.
    pub nearest_scenario: &'a str,
    /// Its distance; `None` when nothing was retrieved.
    pub distance: Option<f32>,
    /// The open-set threshold.
    pub max_distance: f32,
}

/// Characters the open-set note adds at most (scenario names are cut to 64 bytes in it), for the context budget.
pub const UNMATCHED_NOTE_CHARS: usize = 480;

impl Unmatched<'_> {
    /// The sentence appended to the live window's request.
    pub fn note(&self) -> String {
        let scenario: String = self.nearest_scenario.chars().take(64).collect();
        let nearest = match self.distance {
            Some(d) => format!(
                "its nearest reference, of the scenario \"{scenario}\", is at embedding distance {d:.4}, beyond {:.4}, \
                 the farthest the memory's own examples of one scenario lie apart",
                self.max_distance
            ),
            None => "the memory holds no reference to compare with".to_string(),
        };
        format!(
            " Nothing in the labelled memory matched this window: {nearest}. It may be a failure nobody has labelled yet: \
             judge it from its own frames, do not copy a reference's answer, and name what you see as the sub-failure."
        )
    }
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
            "Live window from camera \"{}\" ({} frames).{context}{novel} Fill the template for this window. Answer with JSON \
             only.",
            window.camera,
            window.frames,
            novel = window.unmatched.map(|u| u.note()).unwrap_or_default(),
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

    /// A 6-frame pick_place window of camera cell1, told `unmatched`.
    fn window(unmatched: Option<Unmatched<'_>>) -> WindowDescription<'_> {
        WindowDescription {
            camera: "cell1",
            operation: "pick_place",
            frames: 6,
            columns: 3,
            rows: 2,
            rate_hz: 2.5,
            unmatched,
        }
    }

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
        let w = window(None);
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

    #[test]
    fn a_window_that_matched_nothing_is_told_as_such_and_the_note_fits_its_budget() {
        let t = AnswerTemplate::parse(r#"{"payload": {"status": "", "sub_failure": "", "reason": ""}}"#).expect("t");
        let long = "x".repeat(300);
        let unmatched = Unmatched { nearest_scenario: &long, distance: Some(0.4123), max_distance: 0.25 };
        let w = window(Some(unmatched));
        let m = messages("", &t, &w, vec![9], &[]);
        let last = &m.last().expect("window").content;
        assert!(last.contains("Nothing in the labelled memory matched") && last.contains("0.4123"), "{last}");
        assert!(unmatched.note().len() <= UNMATCHED_NOTE_CHARS, "{}", unmatched.note().len());
        let none = Unmatched { nearest_scenario: "", distance: None, max_distance: 0.25 };
        assert!(none.note().contains("no reference") && none.note().len() <= UNMATCHED_NOTE_CHARS);
        let matched = WindowDescription { unmatched: None, ..w };
        assert!(!messages("", &t, &matched, vec![9], &[]).last().expect("w").content.contains("Nothing in"));
    }
}
