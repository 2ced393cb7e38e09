//! The models the bench runs: the encoder at ViT-L (the GPU run) or tiny (`bench/gpu.sh --cpu`),
//! and the trainer's default model or a tiny one.

use train::{ModelConfig, Paradigm};

/// The seed of every seeded encoder: `prepare` here and `parity` there build the same weights.
pub const SEED: u64 = 20_261_222;

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum EncoderModel {
    /// ViT-L/16 at 256 px (facebook/vjepa2-vitl-fpc64-256's shape).
    Vitl,
    /// 64 wide, 2 layers, 4 heads, 64 px: the CPU rehearsal.
    Tiny,
}

impl EncoderModel {
    pub fn name(self) -> &'static str {
        match self {
            EncoderModel::Vitl => "vitl",
            EncoderModel::Tiny => "tiny",
        }
    }

    pub fn config(self) -> latents::Config {
        let mut c = latents::Config::vit_large();
        if let EncoderModel::Tiny = self {
            (
                c.hidden_size,
                c.num_hidden_layers,
                c.num_attention_heads,
                c.crop_size,
            ) = (64, 2, 4, 64);
        }
        c
    }
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum TrainModel {
    /// `oxemix train`'s default lwpi model, reading 64 x 1024 latents (ViT-L, AvgPool-k4).
    Default,
    /// About 70,000 parameters: the CPU rehearsal.
    Tiny,
}

impl TrainModel {
    pub fn name(self) -> &'static str {
        match self {
            TrainModel::Default => "default",
            TrainModel::Tiny => "tiny",
        }
    }

    pub fn config(self) -> ModelConfig {
        match self {
            TrainModel::Default => ModelConfig::default_size(Paradigm::Lwpi, false, (64, 1024)),
            TrainModel::Tiny => {
                let mut c = ModelConfig::default_size(Paradigm::Lwpi, false, (4, 16));
                (c.dim, c.context_dim, c.heads, c.depth, c.context_depth) = (32, 32, 2, 1, 1);
                (c.image_size, c.patch, c.text_len, c.description_len) = (16, 8, 16, 32);
                c
            }
        }
    }
}
