//! How large a window's chat is, to size the server's context window once per agent: Qwen2.5-VL's image tokens,
//! the text, the answer and the repair round.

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
}
