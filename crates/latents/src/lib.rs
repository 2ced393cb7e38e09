//! V-JEPA 2 latents for oxemix: the video encoder in candle ([`vjepa2`]) and the frame
//! pre-processing it expects ([`preprocess`]).

pub mod preprocess;
pub mod vjepa2;

pub use vjepa2::{avg_pool_tokens, Config, Encoder, LatentsError};
