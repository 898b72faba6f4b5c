//! Writes the bundled labelled dataset of synthetic sequences (`tests/fixtures/dataset/`) and the replay sequence
//! the demo and the end-to-end test feed to the bridge (`tests/fixtures/replay/`). Deterministic: running it again
//! rewrites the same bytes.
//!
//!     cargo run -p failrag-tests --bin make-fixture-dataset -- tests/fixtures

use anyhow::{Context, Result};
use failrag_camera_bridge::synthetic::{render, Scenario, Variation};
use std::path::{Path, PathBuf};

/// Frames per window of the bundled operation.
const FRAMES: usize = 6;
/// The bundled sampling rate: the top of the paper's range, so tests and the demo run quickly.
const RATE: &str = "2.5hz";
const INSTANCES: u64 = 3;

const TEMPLATE: &str = r#"{
  "robot_arm": {"status": "normal | anomalous | unknown", "sub_failure": "none | gripper_slip | collision", "reason": "free text"},
  "payload": {"status": "normal | anomalous | unknown", "sub_failure": "none | dropped | upside_down", "reason": "free text"},
  "pallet": {"status": "normal | anomalous | unknown", "sub_failure": "none | misplaced_load", "reason": "free text"},
  "overall_operation": {"status": "normal | anomalous | unknown", "sub_failure": "none | incomplete | wrong_orientation", "reason": "free text"}
}
"#;

fn ground_truth(s: Scenario) -> &'static str {
    match s {
        Scenario::Normal => {
            r#"{
  "robot_arm": {"status": "normal", "sub_failure": "none", "reason": "The arm carries the box along the conveyor to the pallet."},
  "payload": {"status": "normal", "sub_failure": "none", "reason": "The box stays in the gripper, open side down."},
  "pallet": {"status": "normal", "sub_failure": "none", "reason": "The box is placed on the pallet."},
  "overall_operation": {"status": "normal", "sub_failure": "none", "reason": "Pick and place completed as expected."}
}
"#
        }
        Scenario::Dropped => {
            r#"{
  "robot_arm": {"status": "anomalous", "sub_failure": "gripper_slip", "reason": "The arm moves on to the pallet without the box."},
  "payload": {"status": "anomalous", "sub_failure": "dropped", "reason": "The box falls off the conveyor half-way."},
  "pallet": {"status": "normal", "sub_failure": "none", "reason": "The pallet is unchanged; nothing was placed."},
  "overall_operation": {"status": "anomalous", "sub_failure": "incomplete", "reason": "The box was dropped before reaching the pallet."}
}
"#
        }
        Scenario::UpsideDown => {
            r#"{
  "robot_arm": {"status": "normal", "sub_failure": "none", "reason": "The arm carries the box to the pallet."},
  "payload": {"status": "anomalous", "sub_failure": "upside_down", "reason": "The box arrives with its open side up."},
  "pallet": {"status": "anomalous", "sub_failure": "misplaced_load", "reason": "The box lies on the pallet open side up."},
  "overall_operation": {"status": "anomalous", "sub_failure": "wrong_orientation", "reason": "The box should have been flipped before placing."}
}
"#
        }
    }
}

fn instance_frames(s: Scenario, instance: u64) -> Vec<image::RgbImage> {
    let variation = Variation::from_seed(1000 * (s as u64 + 1) + instance);
    (0..FRAMES).map(|i| render(s, variation, i as f32 / (FRAMES - 1) as f32)).collect()
}

fn write(path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

fn main() -> Result<()> {
    let out = PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| "tests/fixtures".into()));
    let op = out.join("dataset/pick_place");
    std::fs::create_dir_all(&op)?;
    write(
        &op.join("operation.toml"),
        &format!("# Frames per window; the grid is planned from the frame size.\nframes_per_window = {FRAMES}\n"),
    )?;
    write(&op.join("template.json"), TEMPLATE)?;
    let replay = out.join("replay/pick_place");
    std::fs::create_dir_all(&replay)?;
    let mut replay_index = 0;
    for s in Scenario::ALL {
        let sc = op.join(s.name());
        std::fs::create_dir_all(&sc)?;
        write(&sc.join("ground_truth.json"), ground_truth(s))?;
        for instance in 0..INSTANCES {
            let dir = sc.join(RATE).join(format!("i{instance}"));
            std::fs::create_dir_all(&dir)?;
            for (i, f) in instance_frames(s, instance).iter().enumerate() {
                f.save(dir.join(format!("frame-{i:02}.png")))?;
            }
        }
        // The replay plays instance 0 of every scenario back to back: one window per scenario.
        for f in instance_frames(s, 0) {
            f.save(replay.join(format!("{replay_index:03}-{}.png", s.name())))?;
            replay_index += 1;
        }
    }
    println!("wrote {} and {}", op.display(), replay.display());
    Ok(())
}
