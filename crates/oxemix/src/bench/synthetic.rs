//! Deterministic synthetic episodes, shaped like real robot data, for `oxemix bench` and tests.
//!
//! Cameras show a textured scene that drifts a little every frame (so the codec does real
//! motion work, unlike a constant image); actions and states are smooth signals with noise.

use lerobot::{Column, Episode, ImageStream, Values};

/// The shape of the synthetic episodes.
#[derive(Debug, Clone)]
pub struct SyntheticSpec {
    pub frames: usize,
    pub cameras: Vec<String>,
    pub height: u32,
    pub width: u32,
    pub state_dim: usize,
}

impl SyntheticSpec {
    /// DROID-sized: three 180x320 cameras, 8-D state.
    pub fn droid_like(frames: usize) -> SyntheticSpec {
        SyntheticSpec {
            frames,
            cameras: ["primary", "secondary", "wrist"]
                .iter()
                .map(|r| format!("observation.images.{r}"))
                .collect(),
            height: 180,
            width: 320,
            state_dim: 8,
        }
    }
}

struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) - 0.5
    }
}

/// Frame `t` of camera `c` of episode `e`: RGB bytes.
pub fn camera_frame(spec: &SyntheticSpec, e: usize, c: usize, t: usize) -> Vec<u8> {
    let (h, w) = (spec.height as usize, spec.width as usize);
    let mut px = Vec::with_capacity(h * w * 3);
    let dx = (t * 2 + e * 7 + c * 13) as i64;
    let dy = (t + e * 3) as i64;
    for y in 0..h as i64 {
        for x in 0..w as i64 {
            let u = (x + dx) as u64;
            let v = (y + dy) as u64;
            let checker = (((u / 16) + (v / 16)) % 2) as u8 * 60;
            let hash = ((u.wrapping_mul(2654435761) ^ v.wrapping_mul(40503)) >> 7) as u8 & 15;
            px.push((u * 255 / (w as u64 + 64)) as u8 / 2 + checker + hash);
            px.push((v * 255 / (h as u64 + 64)) as u8 / 2 + checker / 2 + hash);
            px.push(
                ((c as u8) * 70)
                    .wrapping_add(checker)
                    .wrapping_add(hash * 2),
            );
        }
    }
    px
}

/// Episode `e`: `observation.state`, `action` (14-D), `mask.action` and the cameras.
pub fn episode(spec: &SyntheticSpec, e: usize) -> Episode {
    let n = spec.frames;
    let tasks = [
        "pick up the red block",
        "open the drawer",
        "put the cup in the sink",
    ];
    let mut ep = Episode::new(format!("synthetic episode {e}"), n, tasks[e % tasks.len()]);
    let mut rng = Lcg(e as u64 * 7919 + 1);
    let mut state = Vec::with_capacity(n * spec.state_dim);
    let mut action = Vec::with_capacity(n * 14);
    let mut mask = Vec::with_capacity(n * 14);
    for t in 0..n {
        let phase = t as f32 / n.max(1) as f32 * std::f32::consts::TAU;
        for d in 0..spec.state_dim {
            state.push((phase + d as f32).sin() * 0.5 + rng.next() * 0.01);
        }
        for d in 0..14 {
            let valid = d >= 7;
            mask.push(if valid { 1.0 } else { 0.0 });
            action.push(if !valid {
                0.0
            } else if d == 13 {
                if (t / 20) % 2 == 0 {
                    1.0
                } else {
                    0.0
                }
            } else {
                (phase * (d - 6) as f32).cos() * 0.02 + rng.next() * 0.002
            });
        }
    }
    ep.numeric.insert(
        "observation.state".into(),
        Column::f32(spec.state_dim, state),
    );
    ep.numeric.insert("action".into(), Column::f32(14, action));
    ep.numeric.insert(
        "mask.action".into(),
        Column::new(vec![14], Values::F32(mask)),
    );
    for (c, key) in spec.cameras.iter().enumerate() {
        let mut cam = ImageStream::new(spec.height, spec.width);
        cam.pixels.reserve(cam.frame_bytes() * n);
        for t in 0..n {
            cam.push_frame(&camera_frame(spec, e, c, t));
        }
        ep.images.insert(key.clone(), cam);
    }
    ep
}
