//! ResNet with bottleneck blocks in timm's layout (`conv1`, `bn1`, `layer1..4`, stride
//! on the 3x3 convolution, `downsample.0/1`), globally average-pooled. ResNet-50 gives
//! 2048-d features.

use crate::config::{Pooling, ResNetConfig};
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;
use liploc_kernels::{batch_norm, batch_norm_add_relu, batch_norm_relu, conv2d, max_pool2d};

#[derive(Module, Debug)]
pub struct Bottleneck<B: Backend> {
    pub conv1: Conv2d<B>,
    pub bn1: BatchNorm<B>,
    pub conv2: Conv2d<B>,
    pub bn2: BatchNorm<B>,
    pub conv3: Conv2d<B>,
    pub bn3: BatchNorm<B>,
    /// timm's `downsample.0` (1x1 convolution) and `downsample.1` (batch norm).
    pub downsample_conv: Option<Conv2d<B>>,
    pub downsample_bn: Option<BatchNorm<B>>,
}

#[derive(Module, Debug)]
pub struct ResNet<B: Backend> {
    pub conv1: Conv2d<B>,
    pub bn1: BatchNorm<B>,
    pub layer1: Vec<Bottleneck<B>>,
    pub layer2: Vec<Bottleneck<B>>,
    pub layer3: Vec<Bottleneck<B>>,
    pub layer4: Vec<Bottleneck<B>>,
    maxpool: MaxPool2d,
}

fn conv<B: Backend>(
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    device: &B::Device,
) -> Conv2d<B> {
    let p = k / 2;
    Conv2dConfig::new([cin, cout], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
        .with_bias(false)
        .init(device)
}

fn bn<B: Backend>(c: usize, device: &B::Device) -> BatchNorm<B> {
    BatchNormConfig::new(c).init(device)
}

impl<B: Backend> Bottleneck<B> {
    fn new(cin: usize, planes: usize, stride: usize, device: &B::Device) -> Self {
        let cout = planes * 4;
        let needs_ds = stride != 1 || cin != cout;
        Bottleneck {
            conv1: conv(cin, planes, 1, 1, device),
            bn1: bn(planes, device),
            conv2: conv(planes, planes, 3, stride, device),
            bn2: bn(planes, device),
            conv3: conv(planes, cout, 1, 1, device),
            bn3: bn(cout, device),
            downsample_conv: needs_ds.then(|| conv(cin, cout, 1, stride, device)),
            downsample_bn: needs_ds.then(|| bn(cout, device)),
        }
    }

    fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        let shortcut = match (&self.downsample_conv, &self.downsample_bn) {
            (Some(c), Some(b)) => batch_norm(b, conv2d(c, x.clone())),
            _ => x.clone(),
        };
        let y = batch_norm_relu(&self.bn1, conv2d(&self.conv1, x));
        let y = batch_norm_relu(&self.bn2, conv2d(&self.conv2, y));
        batch_norm_add_relu(&self.bn3, conv2d(&self.conv3, y), shortcut)
    }
}

impl<B: Backend> ResNet<B> {
    pub fn new(cfg: &ResNetConfig, device: &B::Device) -> Self {
        let w = cfg.base_width;
        let mut cin = w;
        let mut stage = |blocks: usize, planes: usize, stride: usize| -> Vec<Bottleneck<B>> {
            (0..blocks)
                .map(|i| {
                    let b = Bottleneck::new(cin, planes, if i == 0 { stride } else { 1 }, device);
                    cin = planes * 4;
                    b
                })
                .collect()
        };
        let layer1 = stage(cfg.layers[0], w, 1);
        let layer2 = stage(cfg.layers[1], w * 2, 2);
        let layer3 = stage(cfg.layers[2], w * 4, 2);
        let layer4 = stage(cfg.layers[3], w * 8, 2);
        ResNet {
            conv1: Conv2dConfig::new([3, w], [7, 7])
                .with_stride([2, 2])
                .with_padding(PaddingConfig2d::Explicit(3, 3, 3, 3))
                .with_bias(false)
                .init(device),
            bn1: bn(w, device),
            layer1,
            layer2,
            layer3,
            layer4,
            maxpool: MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(),
        }
    }

    /// [B, 3, H, W] -> [B, 32 * base_width] (global average pool).
    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 2> {
        crate::pool::global_pool(self.features(x), Pooling::Average)
    }

    /// [B, 3, H, W] -> the last stage's feature map, [B, 32 * base_width, H / 32, W / 32].
    pub fn features(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        let stem = batch_norm_relu(&self.bn1, conv2d(&self.conv1, x));
        let mut x = max_pool2d(&self.maxpool, stem);
        for layer in [&self.layer1, &self.layer2, &self.layer3, &self.layer4] {
            for b in layer {
                x = b.forward(x);
            }
        }
        x
    }
}
