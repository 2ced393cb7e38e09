//! Frames to the encoder's input: RGB24 frames to ImageNet-normalised (C, S, S) float tensors.
//!
//! - [`Pipeline::Robot`] (V-JEPA 2-AC's DROID pipeline, `app/vjepa_droid/transforms.py` with
//!   unit scale and aspect): the largest centred square, resized to S x S with bilinear
//!   interpolation as `torch.nn.functional.interpolate(mode="bilinear", align_corners=False)`
//!   computes it (no antialiasing), then `(x / 255 - mean) / std`.
//! - [`Pipeline::Eval`] (the video-classification eval transform): the short side resized to
//!   `int(S * 256 / 224)`, the centre S x S cropped, normalised alike. Upstream resizes with an
//!   antialiasing filter; this uses the same bilinear as the robot pipeline, which differs from it
//!   by about 1e-2 in pixel value when downscaling.
//! - [`Pipeline::Hf`] (transformers' `VJEPA2VideoProcessor`, what `AutoVideoProcessor` gives the
//!   HuggingFace checkpoints and what VLAFlow's latent extractor runs): the short side resized
//!   to `int(S * 256 / 224)` with the long side `int(long * short_new / short)`, bilinear *with*
//!   antialiasing (torch's `interpolate(antialias=True)`, PIL's triangle filter widened by the
//!   downscale factor), the centre S x S cropped (offsets rounded as torchvision's
//!   `center_crop`), normalised alike.

/// ImageNet channel means and standard deviations.
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pipeline {
    Robot,
    Eval,
    Hf,
}

/// One axis of an antialiased bilinear resize from `n_in` to `n_out` samples: for each output,
/// the first input it reads and the normalised weights (torch's `_upsample_bilinear2d_aa`,
/// which follows PIL: a triangle filter of support `max(scale, 1)`).
fn aa_weights(n_in: usize, n_out: usize) -> Vec<(usize, Vec<f32>)> {
    let scale = n_in as f64 / n_out as f64;
    let support = scale.max(1.0);
    let inv = 1.0 / support;
    (0..n_out)
        .map(|i| {
            let center = scale * (i as f64 + 0.5);
            let lo = ((center - support + 0.5).max(0.0)) as usize;
            let hi = ((center + support + 0.5) as usize).min(n_in);
            let mut w: Vec<f64> = (lo..hi)
                .map(|j| {
                    let x = (j as f64 - center + 0.5) * inv;
                    (1.0 - x.abs()).max(0.0)
                })
                .collect();
            let total: f64 = w.iter().sum();
            if total > 0.0 {
                w.iter_mut().for_each(|v| *v /= total);
            }
            (lo, w.into_iter().map(|v| v as f32).collect())
        })
        .collect()
}

/// Antialiased bilinear resize of a whole RGB24 image to `ow x oh`: channel-major f32 output
/// in 0..255, rows first, then columns.
fn resize_antialiased(rgb: &[u8], width: usize, height: usize, ow: usize, oh: usize) -> Vec<f32> {
    let (wx, wy) = (aa_weights(width, ow), aa_weights(height, oh));
    // Horizontal pass: (height, ow, 3).
    let mut rows = vec![0f32; height * ow * 3];
    for y in 0..height {
        for (ox, (lo, w)) in wx.iter().enumerate() {
            for c in 0..3 {
                let mut acc = 0f32;
                for (k, wk) in w.iter().enumerate() {
                    acc += wk * rgb[(y * width + lo + k) * 3 + c] as f32;
                }
                rows[(y * ow + ox) * 3 + c] = acc;
            }
        }
    }
    let mut out = vec![0f32; 3 * ow * oh];
    for (oy, (lo, w)) in wy.iter().enumerate() {
        for ox in 0..ow {
            for c in 0..3 {
                let mut acc = 0f32;
                for (k, wk) in w.iter().enumerate() {
                    acc += wk * rows[((lo + k) * ow + ox) * 3 + c];
                }
                out[(c * oh + oy) * ow + ox] = acc;
            }
        }
    }
    out
}

/// `round((n - size) / 2)` with Python's round (half to even), as torchvision's `center_crop`.
fn crop_offset(n: usize, size: usize) -> usize {
    let twice = n - size;
    let half = twice / 2;
    if twice % 2 == 1 && half % 2 == 1 {
        half + 1
    } else {
        half
    }
}

/// Bilinear resize of the `(x0, y0, cw, ch)` window of an RGB24 image to `ow x oh`, as torch's
/// `interpolate(bilinear, align_corners=False)` would resize that crop: channel-major f32 output
/// in 0..255.
fn resize_window(
    rgb: &[u8],
    width: usize,
    (x0, y0, cw, ch): (usize, usize, usize, usize),
    ow: usize,
    oh: usize,
) -> Vec<f32> {
    let mut out = vec![0f32; 3 * ow * oh];
    let axis = |o: usize, n_in: usize, n_out: usize| -> (usize, usize, f32) {
        let scale = n_in as f32 / n_out as f32;
        let src = ((o as f32 + 0.5) * scale - 0.5).max(0.0);
        let i0 = (src.floor() as usize).min(n_in - 1);
        let i1 = (i0 + 1).min(n_in - 1);
        (i0, i1, src - i0 as f32)
    };
    for oy in 0..oh {
        let (y_a, y_b, fy) = axis(oy, ch, oh);
        for ox in 0..ow {
            let (x_a, x_b, fx) = axis(ox, cw, ow);
            for c in 0..3 {
                let px = |x: usize, y: usize| rgb[((y0 + y) * width + x0 + x) * 3 + c] as f32;
                let top = px(x_a, y_a) * (1.0 - fx) + px(x_b, y_a) * fx;
                let bottom = px(x_a, y_b) * (1.0 - fx) + px(x_b, y_b) * fx;
                out[(c * oh + oy) * ow + ox] = top * (1.0 - fy) + bottom * fy;
            }
        }
    }
    out
}

/// The `size` x `size` window at `(cx, cy)` of a channel-major (3, rh, rw) image.
fn crop_window(
    full: &[f32],
    (rw, rh): (usize, usize),
    (cx, cy): (usize, usize),
    size: usize,
) -> Vec<f32> {
    let mut crop = vec![0f32; 3 * size * size];
    for c in 0..3 {
        for y in 0..size {
            let src = (c * rh + cy + y) * rw + cx;
            crop[(c * size + y) * size..(c * size + y + 1) * size]
                .copy_from_slice(&full[src..src + size]);
        }
    }
    crop
}

/// One RGB24 frame (`height` x `width`) to a normalised (3, size, size) tensor, channel-major.
pub fn preprocess(
    rgb: &[u8],
    height: usize,
    width: usize,
    size: usize,
    pipeline: Pipeline,
) -> Vec<f32> {
    assert_eq!(
        rgb.len(),
        height * width * 3,
        "frame buffer and size disagree"
    );
    let mut x = match pipeline {
        Pipeline::Robot => {
            let side = height.min(width);
            let window = ((width - side) / 2, (height - side) / 2, side, side);
            resize_window(rgb, width, window, size, size)
        }
        Pipeline::Eval => {
            let short = size * 256 / 224;
            let (rw, rh) = if width < height {
                (short, (height * short) as f64 / width as f64)
            } else {
                (
                    ((width * short) as f64 / height as f64) as usize,
                    short as f64,
                )
            };
            let (rw, rh) = (rw.max(size), (rh as usize).max(size));
            let full = resize_window(rgb, width, (0, 0, width, height), rw, rh);
            let (cx, cy) = ((rw - size) / 2, (rh - size) / 2);
            crop_window(&full, (rw, rh), (cx, cy), size)
        }
        Pipeline::Hf => {
            let short = size * 256 / 224;
            let (rw, rh) = if width <= height {
                (short, height * short / width)
            } else {
                (width * short / height, short)
            };
            let (rw, rh) = (rw.max(size), rh.max(size));
            // torchvision resizes the uint8 frames and returns uint8: rounded, as there.
            let mut full = resize_antialiased(rgb, width, height, rw, rh);
            full.iter_mut()
                .for_each(|v| *v = v.round().clamp(0.0, 255.0));
            let (cx, cy) = (crop_offset(rw, size), crop_offset(rh, size));
            crop_window(&full, (rw, rh), (cx, cy), size)
        }
    };
    for c in 0..3 {
        for v in &mut x[c * size * size..(c + 1) * size * size] {
            *v = (*v / 255.0 - MEAN[c]) / STD[c];
        }
    }
    x
}
