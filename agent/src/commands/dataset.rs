//! `failrag-agent dataset synth`: the synthetic robot-cell dataset.

use anyhow::{Context, Result};
use failrag_tools::synth::{self, SynthOptions};
use std::path::PathBuf;

#[derive(clap::Subcommand, Debug)]
pub enum DatasetCommand {
    /// Render the method paper's five operations (palletizing with its flipping station, mobile-manipulator
    /// transport and traverse, depalletizing, assembly: Table I's 16 scenarios, and one time-only failure per
    /// operation — a pause, a slow motion, a retried grasp — that no single frame tells from normal; 21 in all) as a
    /// labelled dataset, deterministic from --seed: OUT/dataset/ in the layout `index build` and `eval` read (5 rate
    /// gradations with N = 5..25 frames, --instances recordings each, every recording varied in light, camera pose,
    /// colours, sizes, noise, timing, occlusion, motion blur, flicker, a person passing behind and JPEG quality), and
    /// OUT/replay/<operation>/ with fresh recordings, one window per scenario, for
    /// `failrag-camera-bridge --source dir:...`. Synthetic scenes, not camera footage.
    Synth {
        /// Where to write the dataset (OUT/dataset) and the replay recordings (OUT/replay).
        #[arg(long)]
        out: PathBuf,
        /// Seed of the generator: the same seed writes the same files.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Operations, comma-separated (default: all five): palletizing, moma_transport, depalletizing,
        /// moma_traverse, assembly.
        #[arg(long, value_delimiter = ',')]
        operations: Vec<String>,
        /// Recordings per operation, scenario and rate (the paper: 5 references + 3 held out).
        #[arg(long, default_value_t = 8)]
        instances: usize,
        /// Frame size, WIDTHxHEIGHT.
        #[arg(long, default_value = "160x120")]
        frame_size: String,
        /// Rate gradations to generate, from the slowest (1..=5).
        #[arg(long, default_value_t = 5)]
        gradations: usize,
        /// The family of looks: `tuned` (what every figure and choice of the method is made on) or `reserved`
        /// (another camera pose, lighting, palette, clutter and object shapes, from seeds of its own; for reporting
        /// only: never tune on it).
        #[arg(long, default_value = "tuned", value_parser = ["tuned", "reserved"])]
        look: String,
    },
}

pub fn run(cmd: DatasetCommand) -> Result<()> {
    match cmd {
        DatasetCommand::Synth { out, seed, operations, instances, frame_size, gradations, look } => {
            let (w, h) = frame_size
                .split_once('x')
                .and_then(|(w, h)| Some((w.trim().parse().ok()?, h.trim().parse().ok()?)))
                .with_context(|| format!("--frame-size {frame_size:?}: use WIDTHxHEIGHT, e.g. 160x120"))?;
            let look = synth::LookSet::parse(&look).with_context(|| format!("--look {look:?}: tuned or reserved"))?;
            let options = SynthOptions { seed, operations, instances, width: w, height: h, gradations, look };
            let bar = super::progress_bar(0, "rendering");
            let summary = synth::generate(&options, &out, |done, total| {
                bar.set_length(total as u64);
                bar.set_position(done as u64);
            })?;
            bar.finish_and_clear();
            tracing::info!(out = %out.display(), operations = summary.operations, scenarios = summary.scenarios,
                instances = summary.instances, frames = summary.frames, replay_windows = summary.replay_windows,
                look = look.name(), "synthetic dataset written");
            Ok(())
        }
    }
}
