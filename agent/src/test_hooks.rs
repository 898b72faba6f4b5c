//! The tests' hooks: behaviour the system tests ask for through `FAILRAG_TEST_*` variables (a stage that wedges or
//! panics on cue, a slower encoder, a slower label). They are read only in builds with the `test-hooks` feature,
//! which the README's test command turns on and a release build never does: no environment can wedge a production
//! agent. The code is compiled either way (`cfg!`, not `#[cfg]`), so lints and types see it in every build.

use std::time::Duration;

/// Environment variable of a test-only hook: the named stage stops for good on its second item, as a stage stuck in
/// a driver call or a lock would (the watchdog test). Read only in builds with the `test-hooks` feature, which the
/// test command turns on and a release build never does.
pub const TEST_WEDGE_ENV: &str = "FAILRAG_TEST_WEDGE_STAGE";

/// Environment variable of a test-only hook: the named stage panics on its second item, as a bug would (the test
/// that a panicking stage ends `run` non-zero, naming it). `test-hooks` builds only.
pub const TEST_PANIC_ENV: &str = "FAILRAG_TEST_PANIC_STAGE";

/// Environment variable of a test-only hook: every composite embedding takes this many milliseconds more, an encoder
/// slower than the camera's windows (the overload test). `test-hooks` builds only.
pub const TEST_EMBED_DELAY_ENV: &str = "FAILRAG_TEST_EMBED_DELAY_MS";

/// Whether this build reads the test hooks' variables (logged at start when it does).
pub const TEST_HOOKS: bool = cfg!(feature = "test-hooks");

/// The extra time per embedding the overload test asks for, if any (always none without `test-hooks`).
pub fn test_embed_delay() -> Option<Duration> {
    if !TEST_HOOKS {
        return None;
    }
    let ms: u64 = std::env::var(TEST_EMBED_DELAY_ENV).ok()?.parse().ok()?;
    tracing::warn!("{TEST_EMBED_DELAY_ENV}: every embedding takes {ms} ms more (test hook)");
    Some(Duration::from_millis(ms))
}

/// The wedge and panic hooks, on a stage's second item (`test-hooks` builds only).
pub fn on_stage_item(stage: &str, item: u64) {
    if !TEST_HOOKS || item != 1 {
        return;
    }
    if std::env::var(TEST_PANIC_ENV).is_ok_and(|s| s == stage) {
        panic!("{TEST_PANIC_ENV}: the {stage} stage panics (test hook)");
    }
    if std::env::var(TEST_WEDGE_ENV).is_ok_and(|s| s == stage) {
        tracing::warn!(stage, "{TEST_WEDGE_ENV}: this stage now stops for good (test hook)");
        loop {
            std::thread::park();
        }
    }
}

/// Environment variable of a test-only hook: a label on the review page takes this many milliseconds more before it
/// is taught (the test that a stop waits for a label in flight). `test-hooks` builds only.
pub const TEST_LABEL_DELAY_ENV: &str = "FAILRAG_TEST_LABEL_DELAY_MS";

/// The extra time a label takes, if the test asks for one.
pub fn label_delay() -> Option<Duration> {
    if !TEST_HOOKS {
        return None;
    }
    let ms: u64 = std::env::var(TEST_LABEL_DELAY_ENV).ok()?.parse().ok()?;
    Some(Duration::from_millis(ms))
}
