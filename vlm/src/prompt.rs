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
//! sized so that nothing is dropped (see [`ContextBudget`]). Plain-VLM mode sends 1 and 3 only.

use crate::client::ChatMessage;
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

/// Qwen2.5-VL's image token count: the image is resized to multiples of 28 px within 56²…28²·1280 pixels, one token
/// per 28×28 patch (Ollama's `qwen25vl/process_image.go`), plus the vision start/end markers.
pub fn qwen_image_tokens(width: u32, height: u32, server_floor: u32) -> u32 {
    let (w, h) = (width.max(1) as f64, height.max(1) as f64);
    let (min_px, max_px) = (56.0 * 56.0, 28.0 * 28.0 * 1280.0);
    let round28 = |v: f64| ((v / 28.0).round() * 28.0).max(28.0);
    let (mut rw, mut rh) = (round28(w), round28(h));
    if rw * rh > max_px {
        let s = (w * h / max_px).sqrt();
        rw = ((w / s / 28.0).floor() * 28.0).max(28.0);
        rh = ((h / s / 28.0).floor() * 28.0).max(28.0);
    } else if rw * rh < min_px {
        let s = (min_px / (w * h)).sqrt();
        rw = (w * s / 28.0).ceil() * 28.0;
        rh = (h * s / 28.0).ceil() * 28.0;
    }
    let tokens = ((rw / 28.0) * (rh / 28.0)) as u32 + 8;
    tokens.max(server_floor)
}

/// What one window's chat holds, to size `num_ctx` once per agent: a `num_ctx` that changes between requests makes
/// Ollama reload the model, so the agent takes the largest need over its cameras and keeps it.
#[derive(Debug, Clone, Copy, Default)]
pub struct ContextBudget {
    /// (width, height) of the largest image and the number of images per chat.
    pub image_size: (u32, u32),
    pub images: u32,
    /// Characters of text per chat (prompt, template, schema, references' answers).
    pub text_chars: usize,
    pub num_predict: u32,
}

impl ContextBudget {
    /// The larger need of two cameras.
    pub fn max(self, other: Self) -> Self {
        Self {
            image_size: (self.image_size.0.max(other.image_size.0), self.image_size.1.max(other.image_size.1)),
            images: self.images.max(other.images),
            text_chars: self.text_chars.max(other.text_chars),
            num_predict: self.num_predict.max(other.num_predict),
        }
    }

    /// `num_ctx` for a server of `version`: images × tokens (≥ 1024 each from Ollama 0.30, whose llama-server runs
    /// with `--image-min-tokens 1024`), text at ~3 characters per token, the answer and the repair round, rounded up
    /// to a multiple of 2048, at least 4096.
    pub fn num_ctx(&self, version: &str) -> u32 {
        let floor = if version_at_least(version, 0, 30) { 1024 } else { 0 };
        let image = qwen_image_tokens(self.image_size.0, self.image_size.1, floor);
        let text = (self.text_chars as u32).div_ceil(3);
        // The repair round resends the text and the first answer.
        let need = self.images * image + 2 * text + 2 * self.num_predict + 256;
        need.div_ceil(2048).max(2) * 2048
    }
}

/// Whether an Ollama version string (`0.12.0`, `0.33.0-rc2`) is at least `major.minor`.
pub fn version_at_least(version: &str, major: u32, minor: u32) -> bool {
    let mut parts = version.trim_start_matches('v').split(['.', '-']).map(|p| p.parse::<u32>().ok());
    match (parts.next().flatten(), parts.next().flatten()) {
        (Some(a), Some(b)) => (a, b) >= (major, minor),
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_tokens_follow_qwen_resizing() {
        // The protocol notes' example: a 1280×720 grid becomes 1288×728, about 1196 tokens.
        assert_eq!(qwen_image_tokens(1280, 720, 0), 46 * 26 + 8);
        assert_eq!(qwen_image_tokens(448, 448, 0), 16 * 16 + 8);
        assert_eq!(qwen_image_tokens(448, 448, 1024), 1024);
        // Above ~1 MP the image is scaled down to ≤ 1280 patches.
        assert!(qwen_image_tokens(3840, 2160, 0) <= 1280 + 8);
        assert!(qwen_image_tokens(10, 10, 0) >= 4);
    }

    #[test]
    fn num_ctx_covers_images_text_and_answer() {
        let b = ContextBudget { image_size: (448, 448), images: 4, text_chars: 6000, num_predict: 512 };
        let old = b.num_ctx("0.12.0");
        let new = b.num_ctx("0.33.0-rc2");
        assert_eq!(old % 2048, 0);
        assert!(old >= 4 * 264 + 4000 + 1024, "{old}");
        assert!(new >= 4 * 1024 + 4000 + 1024, "{new}");
        assert!(new > old);
        assert!(
            version_at_least("0.30.0", 0, 30) && !version_at_least("0.12.5", 0, 30) && !version_at_least("dev", 0, 1)
        );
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
