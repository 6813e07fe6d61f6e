//! The LIP-Loc model: two encoders of the same architecture (no shared weights), each
//! with the release's optional Linear(width -> 2048) and a projection head
//! (Linear -> GELU -> Linear -> Dropout -> residual -> LayerNorm) into a shared space.
//! Field names equal the release's `state_dict` keys (`encoder_camera.model.blocks.0...`).

use crate::config::{Backbone, ModelConfig, Pooling, Temperature};
use crate::netvlad::NetVlad;
use crate::pool::l2_normalize;
use crate::resnet::ResNet;
use crate::vit::Vit;
use burn::module::{Module, Param};
use burn::nn::{Dropout, DropoutConfig, Gelu, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;

/// timm's `model` attribute: exactly one of the two is present. Both map to the key
/// prefix `model.` (see `weights`).
#[derive(Module, Debug)]
pub struct ImageEncoder<B: Backend> {
    pub model_vit: Option<Vit<B>>,
    pub model_resnet: Option<ResNet<B>>,
    pub fc: Option<Linear<B>>,
    /// NetVLAD's clusters, with `Pooling::Netvlad`.
    pub vlad: Option<NetVlad<B>>,
    /// How the ResNet's feature map is pooled (configuration, not a weight).
    #[module(skip)]
    pooling: Pooling,
}

#[derive(Module, Debug)]
pub struct ProjectionHead<B: Backend> {
    pub projection: Linear<B>,
    pub fc: Linear<B>,
    pub layer_norm: LayerNorm<B>,
    gelu: Gelu,
    dropout: Dropout,
}

#[derive(Module, Debug)]
pub struct LipLoc<B: Backend> {
    pub encoder_camera: ImageEncoder<B>,
    pub encoder_lidar: ImageEncoder<B>,
    pub projection_camera: ProjectionHead<B>,
    pub projection_lidar: ProjectionHead<B>,
    /// log of CLIP's logit scale (learnable temperature); unused with a fixed temperature.
    pub logit_scale: Param<Tensor<B, 1>>,
    /// The range prediction objective's head (camera feature -> coarse LiDAR input), with
    /// `ModelConfig::range_prediction`; used in training only, not a key of the release.
    pub range_head_camera: Option<Linear<B>>,
}

impl<B: Backend> ImageEncoder<B> {
    fn new(cfg: &ModelConfig, input: [usize; 2], device: &B::Device) -> Self {
        let (model_vit, model_resnet) = match &cfg.backbone {
            Backbone::Vit(v) => (Some(Vit::new(v, input, device)), None),
            Backbone::Resnet(r) => (None, Some(ResNet::new(r, device))),
        };
        ImageEncoder {
            model_vit,
            model_resnet,
            fc: cfg
                .encoder_fc
                .map(|out| LinearConfig::new(cfg.pooled_dim(), out).init(device)),
            vlad: match cfg.pooling {
                Pooling::Netvlad { clusters } => {
                    Some(NetVlad::new(cfg.backbone.feature_dim(), clusters, device))
                }
                Pooling::Average | Pooling::Gem { .. } => None,
            },
            pooling: cfg.pooling,
        }
    }

    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 2> {
        let features = match (&self.model_vit, &self.model_resnet) {
            (Some(v), _) => v.forward(x),
            (_, Some(r)) => match &self.vlad {
                Some(vlad) => vlad.forward(r.features(x)),
                None => crate::pool::global_pool(r.features(x), self.pooling),
            },
            _ => unreachable!("an encoder has a backbone"),
        };
        match &self.fc {
            Some(fc) => liploc_kernels::linear(fc, features),
            None => features,
        }
    }
}

impl<B: Backend> ProjectionHead<B> {
    fn new(input: usize, dim: usize, dropout: f32, device: &B::Device) -> Self {
        ProjectionHead {
            projection: LinearConfig::new(input, dim).init(device),
            fc: LinearConfig::new(dim, dim).init(device),
            layer_norm: LayerNormConfig::new(dim).init(device),
            gelu: Gelu::new(),
            dropout: DropoutConfig::new(dropout as f64).init(),
        }
    }

    pub fn forward(&self, x: Tensor<B, 2>) -> Tensor<B, 2> {
        use liploc_kernels::{gelu, linear};
        let projected = linear(&self.projection, x);
        let x = self
            .dropout
            .forward(linear(&self.fc, gelu(projected.clone())));
        // burn's LayerNorm default epsilon, which the head was built with.
        liploc_kernels::layer_norm(&self.layer_norm, x + projected, 1e-5)
    }
}

impl<B: Backend> LipLoc<B> {
    pub fn new(cfg: &ModelConfig, device: &B::Device) -> Self {
        let init = match cfg.temperature {
            Temperature::Learnable { init, .. } => init.ln(),
            Temperature::Fixed { t } => (1.0 / t).ln(),
        };
        LipLoc {
            encoder_camera: ImageEncoder::new(cfg, cfg.camera_input, device),
            encoder_lidar: ImageEncoder::new(cfg, cfg.lidar_input, device),
            projection_camera: ProjectionHead::new(
                cfg.head_input_dim(),
                cfg.projection_dim,
                cfg.dropout,
                device,
            ),
            projection_lidar: ProjectionHead::new(
                cfg.head_input_dim(),
                cfg.projection_dim,
                cfg.dropout,
                device,
            ),
            logit_scale: Param::from_tensor(Tensor::from_floats([init], device)),
            range_head_camera: cfg.range_prediction.map(|r| {
                LinearConfig::new(cfg.head_input_dim(), r.cells(cfg.lidar_input)).init(device)
            }),
        }
    }

    pub fn embed_camera(&self, x: Tensor<B, 4>, normalize: bool) -> Tensor<B, 2> {
        self.camera_head(self.encoder_camera.forward(x), normalize)
    }

    /// The camera embeddings and, with a range head, the predicted coarse LiDAR input
    /// [N, cells] from the same encoder features (one forward pass for both).
    pub fn embed_camera_predicting_range(
        &self,
        x: Tensor<B, 4>,
        normalize: bool,
    ) -> (Tensor<B, 2>, Option<Tensor<B, 2>>) {
        let features = self.encoder_camera.forward(x);
        let range = self
            .range_head_camera
            .as_ref()
            .map(|head| liploc_kernels::linear(head, features.clone()));
        (self.camera_head(features, normalize), range)
    }

    fn camera_head(&self, features: Tensor<B, 2>, normalize: bool) -> Tensor<B, 2> {
        let e = self.projection_camera.forward(features);
        if normalize {
            l2_normalize(e)
        } else {
            e
        }
    }

    pub fn embed_lidar(&self, x: Tensor<B, 4>, normalize: bool) -> Tensor<B, 2> {
        let e = self.projection_lidar.forward(self.encoder_lidar.forward(x));
        if normalize {
            l2_normalize(e)
        } else {
            e
        }
    }

    /// The multiplier applied to similarities: 1/t, or exp(logit_scale) clamped.
    pub fn logit_multiplier(&self, t: &Temperature) -> Tensor<B, 1> {
        match *t {
            Temperature::Fixed { t } => Tensor::from_floats([1.0 / t], &self.logit_scale.device()),
            Temperature::Learnable { max, .. } => self.logit_scale.val().exp().clamp_max(max),
        }
    }
}

/// Parameter count of a module.
pub fn num_params<B: Backend, M: Module<B>>(m: &M) -> usize {
    m.num_params()
}
