//! The trainer pools V-JEPA tokens itself (so one `oxemix latents` pass serves every paradigm):
//! its AvgPool-k4 equals the latents crate's, which `oxemix latents --pool avg4` applies.

#![allow(clippy::unwrap_used)]

use candle_core::{Device, Tensor};
use train::data::pool_tokens;
use train::rng::Rng;

#[test]
fn the_trainers_pooling_equals_oxemix_latents_pooling() {
    let mut r = Rng::new(5);
    let (tokens, width) = (256, 24);
    let z: Vec<f32> = (0..tokens * width).map(|_| r.normal() as f32).collect();
    for k in [1, 4, 16] {
        let ours = pool_tokens(&z, tokens, width, k);
        let t = Tensor::from_vec(z.clone(), (1, tokens, width), &Device::Cpu).unwrap();
        let theirs = latents::vjepa2::avg_pool_tokens(&t, k)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(ours.len(), tokens / k * width);
        let worst = ours
            .iter()
            .zip(&theirs)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(worst < 1e-6, "k = {k}: differs by {worst}");
    }
}
