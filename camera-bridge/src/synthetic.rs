//! Deterministic synthetic scenes: a box carried along a conveyor to a pallet by an arm. Used by the `synthetic:SEED`
//! source and by the generator of the bundled labelled dataset, which renders the same scene with scripted failures.
//! Nothing here depends on randomness from outside: the same seed and phase always give the same pixels.

use crate::source::{FrameSource, Next, SourceError};
use image::{Rgb, RgbImage};

pub const WIDTH: u32 = 320;
pub const HEIGHT: u32 = 240;

/// How the operation goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scenario {
    /// The box travels along the conveyor and lands on the pallet, open side down.
    Normal,
    /// The box slips from the gripper half-way and falls to the floor.
    Dropped,
    /// The box arrives open side up and is placed on the pallet that way.
    UpsideDown,
}

impl Scenario {
    pub const ALL: [Scenario; 3] = [Scenario::Normal, Scenario::Dropped, Scenario::UpsideDown];

    pub fn name(self) -> &'static str {
        match self {
            Self::Normal => "normal",
            Self::Dropped => "box_dropped",
            Self::UpsideDown => "box_upside_down",
        }
    }
}

/// Small per-instance variations, derived from a seed.
#[derive(Debug, Clone, Copy)]
pub struct Variation {
    pub box_color: [u8; 3],
    pub start_x: i32,
    pub box_size: i32,
}

impl Variation {
    pub fn from_seed(seed: u64) -> Self {
        let mut s = SplitMix(seed);
        Self {
            box_color: [150 + (s.next() % 80) as u8, 90 + (s.next() % 60) as u8, 30 + (s.next() % 40) as u8],
            start_x: 20 + (s.next() % 20) as i32,
            box_size: 26 + (s.next() % 8) as i32,
        }
    }
}

/// SplitMix64: tiny, well-known, deterministic.
struct SplitMix(u64);

impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

fn fill_rect(img: &mut RgbImage, x0: i32, y0: i32, w: i32, h: i32, c: [u8; 3]) {
    let (iw, ih) = (img.width() as i32, img.height() as i32);
    for y in y0.max(0)..(y0 + h).min(ih) {
        for x in x0.max(0)..(x0 + w).min(iw) {
            img.put_pixel(x as u32, y as u32, Rgb(c));
        }
    }
}

fn draw_line(img: &mut RgbImage, (x0, y0): (i32, i32), (x1, y1): (i32, i32), thickness: i32, c: [u8; 3]) {
    let steps = (x1 - x0).abs().max((y1 - y0).abs()).max(1);
    for i in 0..=steps {
        let x = x0 + (x1 - x0) * i / steps;
        let y = y0 + (y1 - y0) * i / steps;
        fill_rect(img, x - thickness / 2, y - thickness / 2, thickness, thickness, c);
    }
}

/// Renders the scene at `phase` in [0, 1] of one pick-and-place cycle.
pub fn render(scenario: Scenario, v: Variation, phase: f32) -> RgbImage {
    let phase = phase.clamp(0.0, 1.0);
    let mut img = RgbImage::from_pixel(WIDTH, HEIGHT, Rgb([46, 48, 56]));
    let belt_y = 150;
    fill_rect(&mut img, 0, 200, WIDTH as i32, 40, [70, 66, 60]); // floor
    fill_rect(&mut img, 10, belt_y, 200, 14, [95, 95, 100]); // conveyor
    fill_rect(&mut img, 240, 170, 70, 12, [150, 110, 60]); // pallet
    let s = v.box_size;
    let end_x = 258;
    let x = v.start_x + ((end_x - v.start_x) as f32 * phase) as i32;
    let (bx, by) = match scenario {
        Scenario::Dropped if phase > 0.45 => {
            let fall = ((phase - 0.45) / 0.3).min(1.0);
            let x_drop = v.start_x + ((end_x - v.start_x) as f32 * 0.45) as i32;
            (x_drop + (20.0 * fall) as i32, belt_y - s + ((200 - belt_y) as f32 * fall) as i32)
        }
        _ if phase > 0.8 => (x, 170 - s),
        _ => (x, belt_y - s),
    };
    fill_rect(&mut img, bx, by, s, s, v.box_color);
    // The open side of the box is drawn as a dark band: at the bottom when the box is the right way round.
    let band = if scenario == Scenario::UpsideDown { by } else { by + s - 6 };
    fill_rect(&mut img, bx + 3, band, s - 6, 6, [30, 20, 10]);
    // The arm follows the box while it carries it; after a drop it goes on without it.
    let grip = (x + s / 2, belt_y - s - 4);
    draw_line(&mut img, (160, 0), (160, 40), 8, [200, 200, 210]);
    draw_line(&mut img, (160, 40), grip, 6, [220, 70, 60]);
    img
}

/// The `synthetic:SEED` camera: a normal cycle of 40 frames, repeated, with the seed's variation.
pub struct SyntheticScene {
    seed: u64,
    variation: Variation,
}

impl SyntheticScene {
    pub const CYCLE_FRAMES: u64 = 40;

    pub fn new(seed: u64) -> Self {
        Self { seed, variation: Variation::from_seed(seed) }
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    pub fn frame(&self, index: u64) -> RgbImage {
        let phase = (index % Self::CYCLE_FRAMES) as f32 / (Self::CYCLE_FRAMES - 1) as f32;
        render(Scenario::Normal, self.variation, phase)
    }
}

/// Deterministic moving shapes, endless.
pub struct SyntheticSource {
    scene: SyntheticScene,
    index: u64,
}

impl SyntheticSource {
    pub fn new(seed: u64) -> Self {
        Self { scene: SyntheticScene::new(seed), index: 0 }
    }
}

impl FrameSource for SyntheticSource {
    fn next(&mut self) -> Result<Next, SourceError> {
        let frame = self.scene.frame(self.index);
        self.index += 1;
        Ok(Next::Frame(frame))
    }

    fn describe(&self) -> String {
        format!("synthetic:{}", self.scene.seed())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deterministic_and_moving() {
        let a = SyntheticScene::new(7);
        assert_eq!(a.frame(3), SyntheticScene::new(7).frame(3));
        assert_ne!(a.frame(3), a.frame(4));
        assert_ne!(a.frame(3), SyntheticScene::new(8).frame(3));
    }

    #[test]
    fn scenarios_differ_visibly() {
        let v = Variation::from_seed(1);
        let n = render(Scenario::Normal, v, 0.9);
        for s in [Scenario::Dropped, Scenario::UpsideDown] {
            let other = render(s, v, 0.9);
            let differing = n.pixels().zip(other.pixels()).filter(|(a, b)| a != b).count();
            assert!(differing > 100, "{s:?} differs in only {differing} pixels");
        }
    }
}
