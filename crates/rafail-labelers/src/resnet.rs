//! The residual CNN of both labelers: a ResNet18-style network (stem convolution, stages of
//! basic blocks with batch normalisation, channels doubling and resolution halving per stage,
//! global average pooling), sized by [`CnnConfig`] so that the default trains on a CPU.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

/// Shape of the residual CNN. ResNet18 itself is `width = 64, blocks = [2, 2, 2, 2]`,
/// `stem_stride = 2`, `stem_pool = true` on 224-pixel inputs.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CnnConfig {
    /// Side of the square network input in pixels; frames are area-resized to it.
    pub input_size: usize,
    /// Channels of the first stage; every further stage doubles them.
    pub width: usize,
    /// Residual basic blocks per stage; the number of entries is the number of stages (each
    /// stage after the first halves the resolution).
    pub blocks: Vec<usize>,
    /// Stride of the 3x3 stem convolution.
    pub stem_stride: usize,
    /// Whether a stride-2 3x3 max pool follows the stem (as in ResNet18).
    pub stem_pool: bool,
}

impl Default for CnnConfig {
    fn default() -> Self {
        CnnConfig {
            input_size: 48,
            width: 8,
            blocks: vec![1, 1, 1, 1],
            stem_stride: 2,
            stem_pool: false,
        }
    }
}

impl CnnConfig {
    /// Checks the sizes; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        if self.input_size < 4 {
            return Err(format!(
                "cnn.input_size is {}; use at least 4",
                self.input_size
            ));
        }
        if self.width == 0 {
            return Err("cnn.width must be at least 1".into());
        }
        if self.blocks.is_empty() || self.blocks.contains(&0) {
            return Err(format!(
                "cnn.blocks is {:?}; give at least one stage, each with at least one block",
                self.blocks
            ));
        }
        if self.stem_stride == 0 {
            return Err("cnn.stem_stride must be at least 1".into());
        }
        Ok(())
    }

    /// Channels of the pooled output features.
    pub fn out_features(&self) -> usize {
        self.width << (self.blocks.len() - 1)
    }

    /// Builds the network for `in_channels` input channels on `device`.
    pub fn init(&self, in_channels: usize, device: &Device) -> ResNet {
        let stem = Conv2dConfig::new([in_channels, self.width], [3, 3])
            .with_stride([self.stem_stride; 2])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .with_bias(false)
            .init(device);
        let pool = self.stem_pool.then(|| {
            MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init()
        });
        let mut blocks = Vec::new();
        let mut channels = self.width;
        for (stage, &count) in self.blocks.iter().enumerate() {
            let out = self.width << stage;
            for b in 0..count {
                let stride = if stage > 0 && b == 0 { 2 } else { 1 };
                blocks.push(BasicBlock::new(channels, out, stride, device));
                channels = out;
            }
        }
        ResNet {
            stem,
            stem_bn: BatchNormConfig::new(self.width).init(device),
            pool,
            blocks,
        }
    }
}

fn conv3x3(cin: usize, cout: usize, stride: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([cin, cout], [3, 3])
        .with_stride([stride; 2])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .with_bias(false)
        .init(device)
}

/// The projection shortcut of a block that changes resolution or channels.
#[derive(Module, Debug)]
pub struct Shortcut {
    conv: Conv2d,
    bn: BatchNorm,
}

/// A ResNet basic block: two 3x3 convolutions with batch norm and a residual connection.
#[derive(Module, Debug)]
pub struct BasicBlock {
    conv1: Conv2d,
    bn1: BatchNorm,
    conv2: Conv2d,
    bn2: BatchNorm,
    shortcut: Option<Shortcut>,
}

impl BasicBlock {
    fn new(cin: usize, cout: usize, stride: usize, device: &Device) -> Self {
        let shortcut = (stride != 1 || cin != cout).then(|| Shortcut {
            conv: Conv2dConfig::new([cin, cout], [1, 1])
                .with_stride([stride; 2])
                .with_bias(false)
                .init(device),
            bn: BatchNormConfig::new(cout).init(device),
        });
        BasicBlock {
            conv1: conv3x3(cin, cout, stride, device),
            bn1: BatchNormConfig::new(cout).init(device),
            conv2: conv3x3(cout, cout, 1, device),
            bn2: BatchNormConfig::new(cout).init(device),
            shortcut,
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let identity = match &self.shortcut {
            Some(s) => s.bn.forward(s.conv.forward(x.clone())),
            None => x.clone(),
        };
        let y = relu(self.bn1.forward(self.conv1.forward(x)));
        let y = self.bn2.forward(self.conv2.forward(y));
        relu(y + identity)
    }
}

/// The residual CNN: `[B, C, S, S]` images to `[B, F]` pooled features
/// (`F = `[`CnnConfig::out_features`]).
#[derive(Module, Debug)]
pub struct ResNet {
    stem: Conv2d,
    stem_bn: BatchNorm,
    pool: Option<MaxPool2d>,
    blocks: Vec<BasicBlock>,
}

impl ResNet {
    /// Pooled features of a batch of images.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        let mut x = relu(self.stem_bn.forward(self.stem.forward(x)));
        if let Some(pool) = &self.pool {
            x = pool.forward(x);
        }
        for block in &self.blocks {
            x = block.forward(x);
        }
        let [b, c, _, _] = x.dims();
        x.mean_dim(3).mean_dim(2).reshape([b, c])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn output_shape_and_features() {
        let device = Device::flex();
        let config = CnnConfig {
            input_size: 16,
            width: 4,
            blocks: vec![1, 2],
            stem_stride: 2,
            stem_pool: true,
        };
        config.validate().unwrap();
        let net = config.init(6, &device);
        let y = net.forward(Tensor::zeros([3, 6, 16, 16], &device));
        assert_eq!(y.dims(), [3, 8]);
        assert_eq!(config.out_features(), 8);
        assert!(
            CnnConfig {
                blocks: vec![],
                ..config
            }
            .validate()
            .is_err()
        );
    }
}
