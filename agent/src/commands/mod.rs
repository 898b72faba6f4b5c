//! The agent binary's subcommands, one file each: `run`, `index`, `model`, `config`, `eval`, `watch`,
//! `dataset`, `serve`, `vlm`.

pub mod config;
pub mod dataset;
pub mod eval;
pub mod index;
pub mod model;
pub mod run;
pub mod serve;
pub mod vlm;
pub mod watch;

/// A progress bar for long work, labelled `what`, with a message slot and an ETA; hidden when stderr is no terminal.
pub fn progress_bar(len: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{spinner}} {what} [{{bar:30}}] {{pos}}/{{len}} {{msg}} ({{eta}})"
        ))
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar
}

/// `--embeddings unit|raw`, for clap.
pub fn parse_embeddings(text: &str) -> Result<failrag_index::Embeddings, String> {
    failrag_index::Embeddings::parse(text).ok_or_else(|| format!("{text:?}: use unit or raw"))
}

/// `OPERATION=X,Y,W,H` of `flag` (`index build --roi`, `eval --roi`): a region of interest of an operation, in
/// fractions of the frame, inside it.
pub fn parse_operation_region(flag: &str, text: &str) -> anyhow::Result<failrag_index::OperationRegion> {
    let (operation, rect) =
        text.split_once('=').ok_or_else(|| anyhow::anyhow!("{flag} {text:?}: use OPERATION=X,Y,W,H"))?;
    let region = failrag_index::Region::parse(rect).map_err(|why| anyhow::anyhow!("{flag} {why}"))?;
    Ok(failrag_index::OperationRegion { operation: operation.trim().to_string(), region })
}

/// The help of `--embeddings`, shared by `index build` and `eval`.
pub const EMBEDDINGS_HELP: &str =
    "unit: vectors scaled to length 1 (the default; cosine, L2 and dot then rank alike). \
raw: the encoder's output as it is, so the metrics differ as in the method's paper. The index records which; the agent \
queries the same way";
