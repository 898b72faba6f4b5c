//! The compositor's resize against its peer: one frame scaled to its tile by `fast_image_resize` (the compositor,
//! version 2) and by `image`'s triangle filter (version 1, what the agent used before), at camera resolutions and the
//! paper's window sizes; prints one JSON line per case with both medians and their ratio. Then what the difference
//! channel adds at a window's close: placing its tiles (the plain window) against placing them and the composite of
//! their differences too (`compose_difference` lines); and what a region of interest costs per frame: the frame tiled
//! from its pixels where they lie (the intake's way) against its region copied out and tiled (`compose_region` lines;
//! per window, N times that).
//!
//! `cargo run --release -p failrag-method --example compose_bench -- [--sizes 640x480,...] [--frames 5,15,25] [--runs 9]`
//! (`FAILRAG_RESIZE_ISA=none` times the portable path, `sse4.1` or `avx2` a SIMD one; the default is the best the
//! CPU has.)

use failrag_method::compose::{
    compose_tiles, compose_tiles_as, crop_rgb8, plan_composition, tile, tile_rgb8, DEFAULT_CANVAS_SIDE,
};
use image::{imageops, Rgb, RgbImage};
use std::time::Instant;

fn arg(args: &[String], name: &str, default: &str) -> String {
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned().unwrap_or_else(|| default.to_string())
}

fn median_ms(runs: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..runs)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let sizes = arg(&args, "--sizes", "640x480,1280x720,1920x1080,3840x2160");
    let frames = arg(&args, "--frames", "5,15,25");
    let runs: usize = arg(&args, "--runs", "9").parse().unwrap_or(9).max(1);
    for size in sizes.split(',') {
        let Some((w, h)) =
            size.split_once('x').and_then(|(w, h)| Some((w.parse::<u32>().ok()?, h.parse::<u32>().ok()?)))
        else {
            eprintln!("--sizes: {size:?} is not WxH");
            std::process::exit(2);
        };
        // A camera-like frame: smooth gradients and hard edges, so neither filter meets a trivial input.
        let frame = RgbImage::from_fn(w, h, |x, y| {
            let edge = if (x / 97 + y / 61) % 2 == 0 { 40 } else { 0 };
            Rgb([(x * 255 / w) as u8, (y * 255 / h) as u8, (((x + y) % 256) as u8).saturating_add(edge)])
        });
        for n in frames.split(',').filter_map(|n| n.parse::<u32>().ok()) {
            let s = plan_composition(n, w, h, DEFAULT_CANVAS_SIDE);
            let fir = median_ms(runs, || {
                std::hint::black_box(tile(&frame, &s));
            });
            let image_crate = median_ms(runs, || {
                std::hint::black_box(imageops::resize(
                    &frame,
                    s.tile_width,
                    s.tile_height,
                    imageops::FilterType::Triangle,
                ));
            });
            let a = tile(&frame, &s);
            let b = imageops::resize(&frame, s.tile_width, s.tile_height, imageops::FilterType::Triangle);
            let max_diff = a.as_raw().iter().zip(b.as_raw()).map(|(x, y)| x.abs_diff(*y)).max().unwrap_or(0);
            println!(
                "{}",
                serde_json::json!({"bench": "compose_tile", "size": size, "frames_per_window": n,
                    "resize_isa": std::env::var("FAILRAG_RESIZE_ISA").unwrap_or_else(|_| "best".into()),
                    "tile": format!("{}x{}", s.tile_width, s.tile_height), "fast_image_resize_ms": fir,
                    "image_triangle_ms": image_crate, "ratio": fir / image_crate, "max_pixel_difference": max_diff,
                    "window_ms_at_close_before": image_crate * n as f64})
            );
            // A window's tiles, each a little brighter than the one before, so every difference is non-zero.
            let tiles: Vec<RgbImage> = (0..n)
                .map(|i| {
                    let mut t = a.clone();
                    t.iter_mut().for_each(|p| *p = p.saturating_add(i as u8));
                    t
                })
                .collect();
            let refs: Vec<&RgbImage> = tiles.iter().collect();
            let plain = median_ms(runs, || {
                std::hint::black_box(compose_tiles(&refs, &s));
            });
            let with_difference = median_ms(runs, || {
                std::hint::black_box(compose_tiles(&refs, &s));
                std::hint::black_box(compose_tiles_as(&refs, &s, true));
            });
            println!(
                "{}",
                serde_json::json!({"bench": "compose_difference", "size": size, "frames_per_window": n,
                    "plain_window_ms": plain, "plain_and_difference_ms": with_difference,
                    "ratio": with_difference / plain.max(1e-9)})
            );
            // The lower three quarters of the view, the whole width: a typical cell below a busy background.
            let region = failrag_index::Region { x: 0.0, y: 0.25, width: 1.0, height: 0.75 };
            let whole = median_ms(runs, || {
                std::hint::black_box(tile_rgb8(frame.as_raw(), w, h, &s));
            });
            let cropped = median_ms(runs, || {
                let c = crop_rgb8(frame.as_raw(), w, h, w * 3, &region).expect("inside");
                std::hint::black_box(tile(&c, &s));
            });
            println!(
                "{}",
                serde_json::json!({"bench": "compose_region", "size": size, "frames_per_window": n,
                    "region": region.to_string(), "whole_frame_tile_ms": whole, "region_crop_and_tile_ms": cropped,
                    "ratio": cropped / whole.max(1e-9), "per_window_added_ms": (cropped - whole) * n as f64})
            );
        }
    }
}
