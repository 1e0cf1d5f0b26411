//! Sizes of V and M, saved next to their weights as JSON.

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

/// Kernel and stride of every encoder convolution (World Models' encoder).
pub const KERNEL: usize = 4;
pub const STRIDE: usize = 2;
/// The decoder's last transposed convolution uses a 6x6 kernel so that 64x64 and 128x128 frames
/// are reproduced exactly, without the resize step a 4x4 kernel would need.
pub const LAST_DECODER_KERNEL: usize = 6;

/// Sizes of V, the VAE. Frames are square RGB images of `image_size` pixels a side.
/// An unknown key is an error: a bundle from a V of another kind (the auto-exposure V measured
/// on 20 December and removed, say) is refused by name rather than read as this one.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VaeConfig {
    pub image_size: usize,
    pub latent: usize,
    /// Filters of the four encoder convolutions (the decoder mirrors them).
    pub channels: [usize; 4],
}

impl Default for VaeConfig {
    /// The paper's sizes: 128x128x3 frames, latent 128, filters 32/64/128/256.
    fn default() -> Self {
        Self {
            image_size: 128,
            latent: 128,
            channels: [32, 64, 128, 256],
        }
    }
}

impl VaeConfig {
    /// World Models' fast preset: 64x64 frames.
    pub fn small() -> Self {
        Self {
            image_size: 64,
            ..Self::default()
        }
    }

    /// Side of the feature map after each encoder convolution (index 0 = input).
    pub fn encoder_sides(&self) -> [usize; 5] {
        let mut s = [self.image_size; 5];
        for i in 1..5 {
            s[i] = (s[i - 1].saturating_sub(KERNEL)) / STRIDE + 1;
        }
        s
    }

    /// Length of the flattened last feature map, input of the mean/log-variance heads.
    pub fn flat(&self) -> usize {
        let side = self.encoder_sides()[4];
        self.channels[3] * side * side
    }

    /// Side of the decoder's output for this configuration.
    pub fn decoder_output_side(&self) -> usize {
        let mut s = self.encoder_sides()[4];
        for _ in 0..3 {
            s = (s - 1) * STRIDE + KERNEL;
        }
        (s - 1) * STRIDE + LAST_DECODER_KERNEL
    }

    pub fn validate(&self) -> Result<()> {
        if self.latent == 0 || self.channels.contains(&0) {
            bail!("VAE config {self:?}: latent size and channels must be positive");
        }
        if self.image_size < 32 {
            bail!(
                "VAE config: image_size {} is too small (at least 32)",
                self.image_size
            );
        }
        let out = self.decoder_output_side();
        if out != self.image_size {
            bail!(
                "VAE config: image_size {} is not reproduced by the decoder (it gives {out}); \
                 use 64 or 128",
                self.image_size
            );
        }
        Ok(())
    }

    /// Bytes of one RGB frame.
    pub fn frame_bytes(&self) -> usize {
        self.image_size * self.image_size * 3
    }
}

/// Sizes of M, the memory: one LSTM layer on `[z_t, a_t]`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct MemoryConfig {
    pub latent: usize,
    /// Length of an action: 2 (steering, throttle/brake).
    pub action: usize,
    pub hidden: usize,
}

impl Default for MemoryConfig {
    /// The paper's sizes: latent 128, action 2, 256 hidden units.
    fn default() -> Self {
        Self {
            latent: 128,
            action: 2,
            hidden: 256,
        }
    }
}

impl MemoryConfig {
    pub fn input(&self) -> usize {
        self.latent + self.action
    }

    pub fn validate(&self) -> Result<()> {
        if self.latent == 0 || self.hidden == 0 || self.action != 2 {
            bail!(
                "memory config {self:?}: latent and hidden must be positive and action must be 2"
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_and_small_sizes_are_valid() {
        VaeConfig::default().validate().unwrap();
        VaeConfig::small().validate().unwrap();
        assert_eq!(VaeConfig::default().encoder_sides(), [128, 63, 30, 14, 6]);
        assert_eq!(VaeConfig::small().flat(), 256 * 2 * 2);
        let bad = VaeConfig {
            image_size: 100,
            ..VaeConfig::default()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("100"));
    }
}
