//! The compositor: tiles the N frames of a window into one time-sequence image.
//!
//! Layout rule: frames keep their order left to right, top to bottom. The grid (columns × rows) is the one whose
//! overall aspect ratio is closest to square for the frames' aspect, and the grid is centred on a square canvas
//! filled with CLIP's mean colour. The encoder's preprocessing (resize the shortest side, centre-crop a square)
//! then crops nothing: every frame of the window reaches the model, and the padding is the colour that normalises
//! to zero. A 4×2 grid of 4:3 frames fed unpadded would lose its outer columns to the crop.
//!
//! The settings are computed once per operation when the index is built, stored in the index, and reused
//! unchanged for live windows, so index entries and queries are composed by the same code with the same numbers.

use failrag_index::CompositionSettings;
use image::{imageops, Rgb, RgbImage};

/// CLIP's normalisation mean as 8-bit RGB: padding in this colour becomes ~0 after normalisation.
pub const CLIP_MEAN_RGB: [u8; 3] = [123, 117, 104];

/// Default side of the composed canvas: twice the 224 px encoder input, so tiles keep detail until the final resize.
pub const DEFAULT_CANVAS_SIDE: u32 = 448;

/// Most frames a window may hold (the paper uses 5–25).
pub const MAX_FRAMES_PER_WINDOW: usize = 25;

/// Chooses the grid and tile size for `frames` frames of `frame_width`×`frame_height` on a square canvas.
pub fn plan_composition(frames: u32, frame_width: u32, frame_height: u32, canvas_side: u32) -> CompositionSettings {
    let frames = frames.clamp(1, MAX_FRAMES_PER_WINDOW as u32);
    let aspect = frame_width.max(1) as f64 / frame_height.max(1) as f64;
    let mut best = (f64::INFINITY, 1u32, frames);
    for columns in 1..=frames {
        let rows = frames.div_ceil(columns);
        let empty = columns * rows - frames;
        let grid_aspect = columns as f64 * aspect / rows as f64;
        // Closest to square first; among equals, fewer empty cells.
        let score = grid_aspect.ln().abs() + empty as f64 * 1e-3;
        if score < best.0 {
            best = (score, columns, rows);
        }
    }
    let (_, columns, rows) = best;
    let mut tile_width = canvas_side / columns;
    let mut tile_height = (tile_width as f64 / aspect).round() as u32;
    if tile_height * rows > canvas_side {
        tile_height = canvas_side / rows;
        tile_width = ((tile_height as f64 * aspect).round() as u32).min(canvas_side / columns);
    }
    CompositionSettings {
        frames_per_window: frames,
        columns,
        rows,
        tile_width: tile_width.max(1),
        tile_height: tile_height.max(1),
        canvas_side,
        background: CLIP_MEAN_RGB,
    }
}

/// Tiles `frames` (in time order) onto the canvas. Missing frames leave their cell background; extra frames
/// beyond `frames_per_window` are ignored.
pub fn compose(frames: &[&RgbImage], settings: &CompositionSettings) -> RgbImage {
    let s = settings;
    let mut canvas = RgbImage::from_pixel(s.canvas_side, s.canvas_side, Rgb(s.background));
    let grid_w = s.columns * s.tile_width;
    let grid_h = s.rows * s.tile_height;
    let x0 = s.canvas_side.saturating_sub(grid_w) / 2;
    let y0 = s.canvas_side.saturating_sub(grid_h) / 2;
    for (i, frame) in frames.iter().take(s.frames_per_window as usize).enumerate() {
        let (col, row) = (i as u32 % s.columns, i as u32 / s.columns);
        let tile = if frame.dimensions() == (s.tile_width, s.tile_height) {
            (*frame).clone()
        } else {
            imageops::resize(*frame, s.tile_width, s.tile_height, imageops::FilterType::Triangle)
        };
        imageops::replace(&mut canvas, &tile, (x0 + col * s.tile_width) as i64, (y0 + row * s.tile_height) as i64);
    }
    canvas
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grids_are_near_square_and_fit_the_canvas() {
        for n in 1..=25u32 {
            for (w, h) in [(640u32, 480u32), (1920, 1080), (480, 640), (320, 240)] {
                let s = plan_composition(n, w, h, 448);
                assert!(s.columns * s.rows >= n, "{n} frames do not fit {}x{}", s.columns, s.rows);
                assert!(s.columns * s.tile_width <= 448 && s.rows * s.tile_height <= 448, "{s:?}");
                let aspect = (s.columns * s.tile_width) as f64 / (s.rows * s.tile_height) as f64;
                assert!(aspect > 0.45 && aspect < 2.2, "{n} frames of {w}x{h}: aspect {aspect} ({s:?})");
            }
        }
        let s = plan_composition(8, 640, 480, 448);
        assert_eq!((s.columns, s.rows), (3, 3));
        let s = plan_composition(4, 640, 480, 448);
        assert_eq!((s.columns, s.rows), (2, 2));
    }

    #[test]
    fn frames_land_in_time_order_and_padding_is_the_mean_colour() {
        let s = plan_composition(4, 40, 30, 100);
        let frames: Vec<RgbImage> = (0..4).map(|i| RgbImage::from_pixel(40, 30, Rgb([i * 60, 0, 0]))).collect();
        let refs: Vec<&RgbImage> = frames.iter().collect();
        let img = compose(&refs, &s);
        assert_eq!(img.dimensions(), (100, 100));
        let (gx, gy) = ((100 - 2 * s.tile_width) / 2, (100 - 2 * s.tile_height) / 2);
        for i in 0..4u32 {
            let (cx, cy) =
                (gx + (i % 2) * s.tile_width + s.tile_width / 2, gy + (i / 2) * s.tile_height + s.tile_height / 2);
            assert_eq!(img.get_pixel(cx, cy)[0], (i * 60) as u8, "frame {i}");
        }
        assert_eq!(img.get_pixel(0, 0).0, CLIP_MEAN_RGB);
    }
}
