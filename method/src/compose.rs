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

use failrag_index::{CompositionSettings, Region};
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

/// Which resampling made the tiles: an index records the version of the compositor that composed its entries, and
/// the agent refuses an index made by another (its composites would differ from live ones by a rounding in every
/// pixel). 1: `image`'s triangle filter (f32); 2: `fast_image_resize`'s bilinear convolution (fixed point, SIMD).
pub const COMPOSITOR_VERSION: u32 = 2;

/// One frame scaled to its tile: a convolution with a triangle kernel as wide as the scale factor (every source
/// pixel contributes, so a large frame is averaged down, not point-sampled), on `fast_image_resize`'s SIMD paths
/// (AVX2, SSE4.1 or NEON, chosen at run time; the portable one otherwise). Live frames are tiled one by one as they
/// arrive ([`tile_rgb8`], in shared memory), and the index's instances by the same code.
pub fn tile(frame: &RgbImage, settings: &CompositionSettings) -> RgbImage {
    tile_rgb8(frame.as_raw(), frame.width(), frame.height(), settings).unwrap_or_else(|| {
        // Unreachable for a decoded frame (the sizes and buffer agree); the reference filter keeps a window whole.
        let (tw, th) = (settings.tile_width.max(1), settings.tile_height.max(1));
        imageops::resize(frame, tw, th, imageops::FilterType::Triangle)
    })
}

/// [`tile`] of a frame given as tightly packed RGB8 rows, read where they lie: the agent tiles a frame straight from
/// its shared-memory sample, so a window never holds its full-size frames unless something needs them (at 3840×2160
/// that is 25 MB a frame not copied, and 25 × 25 MB not kept by a window of 25). `None` if `pixels` is not
/// `width`×`height`×3 bytes or a side is 0.
pub fn tile_rgb8(pixels: &[u8], width: u32, height: u32, settings: &CompositionSettings) -> Option<RgbImage> {
    let (tw, th) = (settings.tile_width.max(1), settings.tile_height.max(1));
    if pixels.len() != width as usize * height as usize * 3 {
        return None;
    }
    if (width, height) == (tw, th) {
        return RgbImage::from_raw(tw, th, pixels.to_vec());
    }
    resize_rgb8(pixels, width, height, tw, th, forced_isa())
}

/// The part of `frame` inside `region`, copied: what a frame is before it is tiled or embedded alone where its
/// operation has a region of interest (the index's `region` section). [`crop_rgb8`] of the frame's pixels.
pub fn crop(frame: &RgbImage, region: &Region) -> RgbImage {
    let (w, h) = frame.dimensions();
    crop_rgb8(frame.as_raw(), w, h, w * 3, region).unwrap_or_else(|| frame.clone())
}

/// The part inside `region` of a frame given as RGB8 rows `stride` bytes apart (the agent crops straight from the
/// shared-memory sample, so only the region is copied); `None` if `pixels` does not hold the rows or a side is 0.
pub fn crop_rgb8(pixels: &[u8], width: u32, height: u32, stride: u32, region: &Region) -> Option<RgbImage> {
    if width == 0 || height == 0 || (stride as usize) < width as usize * 3 {
        return None;
    }
    let (x, y, w, h) = region.pixels(width, height);
    let (from, row) = (x as usize * 3, w as usize * 3);
    let mut data = Vec::with_capacity(row * h as usize);
    for r in y as usize..(y + h) as usize {
        data.extend_from_slice(pixels.get(r * stride as usize + from..r * stride as usize + from + row)?);
    }
    RgbImage::from_raw(w, h, data)
}

/// `img` scaled to `w`×`h` with the compositor's filter and SIMD paths (the capture store shrinks kept frames with
/// it: ~30 times faster than `image`'s triangle filter); `None` if a side is 0.
pub fn resize(img: &RgbImage, w: u32, h: u32) -> Option<RgbImage> {
    resize_rgb8(img.as_raw(), img.width(), img.height(), w, h, forced_isa())
}

/// The SIMD path `FAILRAG_RESIZE_ISA` asks for (`avx2`, `sse4.1`, `neon` or `none` for the portable code), if the CPU
/// has it; `None`: the best the CPU has. For measuring what another CPU gets; every path gives the same pixels.
fn forced_isa() -> Option<fast_image_resize::CpuExtensions> {
    use fast_image_resize::CpuExtensions as X;
    static FORCED: std::sync::OnceLock<Option<X>> = std::sync::OnceLock::new();
    *FORCED.get_or_init(|| {
        let want = std::env::var("FAILRAG_RESIZE_ISA").ok()?.to_ascii_lowercase();
        let isa = match want.as_str() {
            "none" | "portable" => X::None,
            #[cfg(target_arch = "x86_64")]
            "avx2" => X::Avx2,
            #[cfg(target_arch = "x86_64")]
            "sse4.1" | "sse4_1" => X::Sse4_1,
            #[cfg(target_arch = "aarch64")]
            "neon" => X::Neon,
            _ => return None,
        };
        isa.is_supported().then_some(isa)
    })
}

/// `pixels` (`width`×`height` RGB8) resized to `w`×`h` with the compositor's filter on SIMD path `isa` (`None`: the
/// best this CPU has); `None` if the buffer does not match its size or a side is 0.
fn resize_rgb8(
    pixels: &[u8],
    width: u32,
    height: u32,
    w: u32,
    h: u32,
    isa: Option<fast_image_resize::CpuExtensions>,
) -> Option<RgbImage> {
    use fast_image_resize as fr;
    if width == 0 || height == 0 || w == 0 || h == 0 {
        return None;
    }
    let src = fr::images::ImageRef::new(width, height, pixels, fr::PixelType::U8x3).ok()?;
    let mut dst = fr::images::Image::new(w, h, fr::PixelType::U8x3);
    let options = fr::ResizeOptions::new().resize_alg(fr::ResizeAlg::Convolution(fr::FilterType::Bilinear));
    let mut resizer = fr::Resizer::new();
    if let Some(isa) = isa.filter(|i| i.is_supported()) {
        // SAFETY: the extension was checked to be supported by this CPU just above, which is the whole contract of
        // `set_cpu_extensions`.
        unsafe { resizer.set_cpu_extensions(isa) };
    }
    resizer.resize(&src, &mut dst, &options).ok()?;
    RgbImage::from_raw(w, h, dst.into_vec())
}

/// Places ready tiles (in time order) on the canvas. Missing tiles leave their cell background; extra ones beyond
/// `frames_per_window` are ignored; a tile of another size is scaled first (never the case in a pipeline).
pub fn compose_tiles(tiles: &[&RgbImage], settings: &CompositionSettings) -> RgbImage {
    let s = settings;
    let mut canvas = RgbImage::from_pixel(s.canvas_side, s.canvas_side, Rgb(s.background));
    let grid_w = s.columns * s.tile_width;
    let grid_h = s.rows * s.tile_height;
    let x0 = s.canvas_side.saturating_sub(grid_w) / 2;
    let y0 = s.canvas_side.saturating_sub(grid_h) / 2;
    for (i, t) in tiles.iter().take(s.frames_per_window as usize).enumerate() {
        let (col, row) = (i as u32 % s.columns.max(1), i as u32 / s.columns.max(1));
        let scaled;
        let t = if t.dimensions() == (s.tile_width, s.tile_height) {
            *t
        } else {
            scaled = tile(t, s);
            &scaled
        };
        place(&mut canvas, t, x0 + col * s.tile_width, y0 + row * s.tile_height);
    }
    canvas
}

/// Copies `tile` onto `canvas` at (`x`, `y`), a row at a time (what is outside the canvas is left out).
fn place(canvas: &mut RgbImage, tile: &RgbImage, x: u32, y: u32) {
    let (cw, ch) = canvas.dimensions();
    if x >= cw || y >= ch {
        return;
    }
    let w = tile.width().min(cw - x) as usize * 3;
    let rows = tile.height().min(ch - y) as usize;
    let (stride, tile_stride) = (cw as usize * 3, tile.width() as usize * 3);
    let (dst, src) = (&mut **canvas, tile.as_raw());
    for r in 0..rows {
        let d = (y as usize + r) * stride + x as usize * 3;
        dst[d..d + w].copy_from_slice(&src[r * tile_stride..r * tile_stride + w]);
    }
}

/// Tiles `frames` (in time order) onto the canvas: [`tile`] each, then [`compose_tiles`]. Missing frames leave their
/// cell background; extra frames beyond `frames_per_window` are ignored.
pub fn compose(frames: &[&RgbImage], settings: &CompositionSettings) -> RgbImage {
    compose_as(frames, settings, false)
}

/// [`compose`], or with `difference` the composite of the tiles' differences from the first ([`difference_tiles`]):
/// what the index's `difference` section says an operation's windows are.
pub fn compose_as(frames: &[&RgbImage], settings: &CompositionSettings, difference: bool) -> RgbImage {
    let tiles: Vec<RgbImage> =
        frames.iter().take(settings.frames_per_window as usize).map(|f| tile(f, settings)).collect();
    let refs: Vec<&RgbImage> = tiles.iter().collect();
    compose_tiles_as(&refs, settings, difference)
}

/// [`compose_tiles`], or with `difference` of the tiles' differences from the first.
pub fn compose_tiles_as(tiles: &[&RgbImage], settings: &CompositionSettings, difference: bool) -> RgbImage {
    if !difference {
        return compose_tiles(tiles, settings);
    }
    let diffs = difference_tiles(tiles);
    let refs: Vec<&RgbImage> = diffs.iter().collect();
    compose_tiles(&refs, settings)
}

/// The difference channel: each tile's absolute difference from the first, per channel and doubled, capped at 255
/// (what moved; the static scene, its lighting and palette drop out). The first tile becomes black; a tile of
/// another size than the first is kept as it is (never the case in a window).
pub fn difference_tiles(tiles: &[&RgbImage]) -> Vec<RgbImage> {
    let Some(first) = tiles.first() else { return Vec::new() };
    tiles
        .iter()
        .map(|t| {
            let mut out = (*t).clone();
            if t.dimensions() == first.dimensions() {
                for (o, b) in out.iter_mut().zip(first.as_raw()) {
                    *o = (u16::from(o.abs_diff(*b)) * 2).min(255) as u8;
                }
            }
            out
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A region is cropped alike from a decoded frame and from padded rows, and is exactly the pixels inside it.
    #[test]
    fn a_region_is_cropped_alike_from_a_frame_and_from_padded_rows() {
        let (w, h) = (40u32, 30u32);
        let frame = RgbImage::from_fn(w, h, |x, y| Rgb([x as u8, y as u8, 7]));
        let region = Region { x: 0.25, y: 0.5, width: 0.5, height: 0.25 };
        let c = crop(&frame, &region);
        assert_eq!(c.dimensions(), (20, 8));
        assert!(c.enumerate_pixels().all(|(x, y, p)| p.0 == [x as u8 + 10, y as u8 + 15, 7]));
        let stride = w * 3 + 4;
        let mut padded = vec![0xEE; (stride * h) as usize];
        for y in 0..h as usize {
            padded[y * stride as usize..][..w as usize * 3]
                .copy_from_slice(&frame.as_raw()[y * w as usize * 3..][..w as usize * 3]);
        }
        assert_eq!(crop_rgb8(&padded, w, h, stride, &region), Some(c));
        assert_eq!(crop_rgb8(&padded[..100], w, h, stride, &region), None, "rows missing");
        assert_eq!(crop_rgb8(&padded, w, h, w * 3 - 1, &region), None, "a stride shorter than a row");
    }

    /// What moved stays, what stood still goes black: the difference channel of three tiny tiles, and a composite of
    /// it is what composing the differences gives.
    #[test]
    fn the_difference_channel_keeps_what_moved_and_drops_the_static_scene() {
        let scene = |moved: u32| {
            let mut f = RgbImage::from_pixel(4, 2, Rgb([100, 150, 200]));
            f.put_pixel(moved, 0, Rgb([160, 150, 90]));
            f
        };
        let (a, b, c) = (scene(0), scene(0), scene(3));
        let d = difference_tiles(&[&a, &b, &c]);
        assert!(d[0].pixels().chain(d[1].pixels()).all(|p| p.0 == [0, 0, 0]), "nothing moved yet");
        assert_eq!(d[2].get_pixel(0, 0).0, [120, 0, 220], "where it was: |Δ| doubled, capped at 255");
        assert_eq!(d[2].get_pixel(3, 0).0, [120, 0, 220], "where it is");
        assert_eq!(d[2].get_pixel(1, 1).0, [0, 0, 0]);
        assert!(difference_tiles(&[]).is_empty());
        let s = plan_composition(3, 4, 2, 16);
        let frames = [&a, &b, &c];
        assert_ne!(compose_as(&frames, &s, true), compose(&frames, &s));
        let tiles: Vec<RgbImage> = frames.iter().map(|f| tile(f, &s)).collect();
        let tile_refs: Vec<&RgbImage> = tiles.iter().collect();
        assert_eq!(
            compose_tiles_as(&tile_refs, &s, true),
            compose_as(&frames, &s, true),
            "the live path and the offline one"
        );
    }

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

    /// Frames tiled one by one as they arrive and placed at window close give the very composite `compose` makes
    /// of the whole window (what `index build` runs); and the filter averages: a fine checkerboard becomes grey,
    /// where point sampling would keep black or white.
    #[test]
    fn tiles_made_on_arrival_compose_to_the_same_image_and_average_down() {
        let s = plan_composition(5, 1920, 1080, 448);
        let frames: Vec<RgbImage> = (0..5u32)
            .map(|i| {
                RgbImage::from_fn(1920, 1080, |x, y| {
                    Rgb([((x + i * 7) % 251) as u8, ((y * 3) % 253) as u8, (i * 40) as u8])
                })
            })
            .collect();
        let refs: Vec<&RgbImage> = frames.iter().collect();
        let tiles: Vec<RgbImage> = frames.iter().map(|f| tile(f, &s)).collect();
        let tile_refs: Vec<&RgbImage> = tiles.iter().collect();
        assert_eq!(compose_tiles(&tile_refs, &s), compose(&refs, &s));
        // Placing rows by hand is `image`'s own placing.
        let mut reference = RgbImage::from_pixel(s.canvas_side, s.canvas_side, Rgb(s.background));
        let (x0, y0) = ((s.canvas_side - s.columns * s.tile_width) / 2, (s.canvas_side - s.rows * s.tile_height) / 2);
        for (i, t) in tiles.iter().enumerate() {
            let (c, r) = (i as u32 % s.columns, i as u32 / s.columns);
            imageops::replace(&mut reference, t, (x0 + c * s.tile_width) as i64, (y0 + r * s.tile_height) as i64);
        }
        assert!(compose_tiles(&tile_refs, &s) == reference);
        assert_eq!(tiles[0].dimensions(), (s.tile_width, s.tile_height));
        // The portable code and each SIMD path this CPU has give the same pixels: an index built on one machine serves
        // another.
        use fast_image_resize::CpuExtensions as X;
        #[cfg(target_arch = "x86_64")]
        let paths = [X::None, X::Sse4_1, X::Avx2];
        #[cfg(not(target_arch = "x86_64"))]
        let paths = [X::None];
        for isa in paths.into_iter().filter(|i| i.is_supported()) {
            for f in &frames[..2] {
                let t = resize_rgb8(f.as_raw(), f.width(), f.height(), s.tile_width, s.tile_height, Some(isa))
                    .expect("resize");
                assert!(t == tile(f, &s), "{isa:?} differs from the default path");
            }
        }
        let board =
            RgbImage::from_fn(1920, 1080, |x, y| if (x + y) % 2 == 0 { Rgb([0, 0, 0]) } else { Rgb([255, 255, 255]) });
        let t = tile(&board, &s);
        assert!(t.pixels().all(|p| (120..=135).contains(&p[0])), "averaged, not sampled: {:?}", t.get_pixel(5, 5));
    }
}
