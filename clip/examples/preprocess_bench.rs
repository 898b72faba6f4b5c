//! CLIP preprocessing of one picture (PIL-exact bicubic resize of the shortest side, centre crop, normalise), timed:
//! the median of `--runs` after one warm-up, as one JSON line. `bench/preprocess_vs_pillow.py` runs it beside
//! Pillow on the same file and compares the tensors.
//!
//! `cargo run --release -p failrag-clip --example preprocess_bench -- --image F.png [--runs 21] [--side 224]
//! [--out tensor.f32le]` (`FAILRAG_RESIZE_ISA=none` times the portable code.)

use std::time::Instant;

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let image_path = arg(&args, "--image").ok_or("--image F.png is required")?;
    let runs: usize = arg(&args, "--runs").map(|r| r.parse()).transpose()?.unwrap_or(21).max(1);
    let side: u32 = arg(&args, "--side").map(|s| s.parse()).transpose()?.unwrap_or(224);
    let img = image::open(&image_path)?.to_rgb8();
    let mut tensor = failrag_clip::to_clip_tensor(&img, side);
    let mut times: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            tensor = failrag_clip::to_clip_tensor(&img, side);
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    if let Some(out) = arg(&args, "--out") {
        std::fs::write(out, tensor.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>())?;
    }
    let isa = std::env::var("FAILRAG_RESIZE_ISA").unwrap_or_else(|_| "best".into());
    println!(
        "{{\"size\": \"{}x{}\", \"median_ms\": {:.3}, \"min_ms\": {:.3}, \"runs\": {runs}, \"resize_isa\": \"{isa}\"}}",
        img.width(),
        img.height(),
        times[times.len() / 2],
        times[0]
    );
    Ok(())
}
