//! Model configuration: architecture by name, input sizes, projection head, loss and
//! temperature. Defaults are liploc's recipe; [`ModelConfig::release`] is the authors'.

use liploc_core::names::Named;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VitConfig {
    pub patch: usize,
    pub width: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp_ratio: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResNetConfig {
    /// Bottleneck blocks per stage (ResNet-50: 3, 4, 6, 3).
    pub layers: [usize; 4],
    /// Width of the stem and the first stage (ResNet-50: 64).
    pub base_width: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Backbone {
    Vit(VitConfig),
    Resnet(ResNetConfig),
}

impl Backbone {
    /// Known architectures: timm's names, and small ones for CPU tests and the demo.
    pub fn by_name(name: &str) -> Option<Backbone> {
        let vit = |patch, width, depth, heads| {
            Backbone::Vit(VitConfig {
                patch,
                width,
                depth,
                heads,
                mlp_ratio: 4,
            })
        };
        Some(match name {
            "vit_tiny_patch16_224" => vit(16, 192, 12, 3),
            "vit_small_patch16_224" => vit(16, 384, 12, 6),
            "vit_base_patch16_224" => vit(16, 768, 12, 12),
            "vit_micro" => vit(8, 96, 4, 3),
            "vit_nano" => vit(8, 32, 1, 2),
            "vit_demo" => vit(8, 64, 2, 4),
            "resnet50" => Backbone::Resnet(ResNetConfig {
                layers: [3, 4, 6, 3],
                base_width: 64,
            }),
            "resnet101" => Backbone::Resnet(ResNetConfig {
                layers: [3, 4, 23, 3],
                base_width: 64,
            }),
            "resnet_micro" => Backbone::Resnet(ResNetConfig {
                layers: [1, 1, 1, 1],
                base_width: 16,
            }),
            "resnet_nano" => Backbone::Resnet(ResNetConfig {
                layers: [1, 1, 1, 1],
                base_width: 4,
            }),
            _ => return None,
        })
    }

    /// Every name [`Backbone::by_name`] knows (a test holds the two together).
    pub const NAMES: [&'static str; 10] = [
        "vit_tiny_patch16_224",
        "vit_small_patch16_224",
        "vit_base_patch16_224",
        "vit_micro",
        "vit_nano",
        "vit_demo",
        "resnet50",
        "resnet101",
        "resnet_micro",
        "resnet_nano",
    ];

    /// Width of the pooled / CLS feature.
    pub fn feature_dim(&self) -> usize {
        match self {
            Backbone::Vit(v) => v.width,
            Backbone::Resnet(r) => r.base_width * 8 * 4,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LossKind {
    /// Paper: symmetric cross-entropy with the diagonal as target.
    Infonce,
    /// Release: soft targets from the mean of the two self-similarity matrices.
    SoftClip,
    /// Baseline: triplet margin loss with one random negative per anchor.
    Triplet,
}

liploc_core::named!(
    LossKind,
    "loss",
    Infonce => "infonce": "the paper's symmetric InfoNCE over the batch's N x N pairs",
    SoftClip => "soft-clip": "the release's soft targets (temperature 1, unnormalised embeddings)",
    Triplet => "triplet": "triplet margin loss, one random negative per anchor (baseline)",
);

/// How a ResNet's last feature map becomes one vector (see [`crate::pool`]).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Pooling {
    /// Global average pool (timm's ResNet, the release).
    #[default]
    Average,
    /// Generalised mean with a fixed exponent.
    Gem { p: f32 },
    /// NetVLAD with this many learned clusters (see [`crate::netvlad`]): a vector
    /// `clusters` times the feature width.
    Netvlad { clusters: usize },
}

/// The auxiliary range prediction objective (see [`crate::range_prediction`]): the camera
/// encoder's pooled feature predicts the LiDAR input averaged over `cell` x `cell`-pixel
/// cells; `weight` times the mean squared error is added to the contrastive loss.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RangePrediction {
    pub weight: f32,
    pub cell: usize,
}

impl RangePrediction {
    /// The cell size of `--range-prediction`: 8 pixels, a 4 x 20 grid on a 32 x 160 input.
    pub const DEFAULT_CELL: usize = 8;

    /// Number of predicted cells for a LiDAR input of [h, w].
    pub fn cells(&self, [h, w]: [usize; 2]) -> usize {
        (h / self.cell) * (w / self.cell)
    }
}

impl Pooling {
    pub fn is_average(&self) -> bool {
        *self == Pooling::Average
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Temperature {
    /// logits = similarity / t (release: t = 1).
    Fixed { t: f32 },
    /// CLIP's learnable logit scale, initial 1/0.07, clamped at 100.
    Learnable { init: f32, max: f32 },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub arch: String,
    pub backbone: Backbone,
    /// Model input (height, width) of each encoder.
    pub camera_input: [usize; 2],
    pub lidar_input: [usize; 2],
    /// The release's ViT adds Linear(width -> 2048) before the head; ResNets feed 2048-d
    /// pooled features directly. `None` = no extra layer.
    pub encoder_fc: Option<usize>,
    pub projection_dim: usize,
    pub dropout: f32,
    /// L2-normalise embeddings (cosine similarity).
    pub normalize: bool,
    pub loss: LossKind,
    pub temperature: Temperature,
    pub triplet_margin: f32,
    /// Global pooling of ResNet features (absent in configs from before the setting:
    /// the average).
    #[serde(default, skip_serializing_if = "Pooling::is_average")]
    pub pooling: Pooling,
    /// The auxiliary range prediction objective; absent = none (contrastive loss alone).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range_prediction: Option<RangePrediction>,
}

impl ModelConfig {
    /// liploc's recipe for an architecture: InfoNCE, normalised, learnable temperature.
    pub fn new(arch: &str) -> Option<Self> {
        let backbone = Backbone::by_name(arch)?;
        let encoder_fc = match backbone {
            Backbone::Vit(_) => Some(2048),
            Backbone::Resnet(_) => None,
        };
        Some(ModelConfig {
            arch: arch.into(),
            backbone,
            camera_input: [224, 224],
            lidar_input: [224, 224],
            encoder_fc,
            projection_dim: 256,
            dropout: 0.1,
            normalize: true,
            loss: LossKind::Infonce,
            temperature: Temperature::Learnable {
                init: 1.0 / 0.07,
                max: 100.0,
            },
            triplet_margin: 0.2,
            pooling: Pooling::Average,
            range_prediction: None,
        })
    }

    /// The authors' recipe: soft targets, temperature 1, unnormalised embeddings.
    pub fn release(arch: &str) -> Option<Self> {
        Some(ModelConfig {
            normalize: false,
            loss: LossKind::SoftClip,
            temperature: Temperature::Fixed { t: 1.0 },
            ..Self::new(arch)?
        })
    }

    /// The model's settings in words, as a user would give them on the command line.
    pub fn summary(&self) -> String {
        let mut s = format!("{}, loss {}", self.arch, self.loss.name());
        if self.loss == LossKind::Triplet {
            s += &format!(" (margin {})", self.triplet_margin);
        }
        s += if self.normalize {
            ", normalised embeddings"
        } else {
            ", raw embeddings"
        };
        s += &match self.temperature {
            Temperature::Fixed { t } => format!(", fixed temperature {t}"),
            Temperature::Learnable { init, max } => {
                format!(
                    ", learnable temperature {:.2} (max scale {max})",
                    1.0 / init
                )
            }
        };
        s += &match self.pooling {
            Pooling::Average => String::new(),
            Pooling::Gem { p } => format!(", GeM pooling p = {p}"),
            Pooling::Netvlad { clusters } => format!(", NetVLAD pooling, {clusters} clusters"),
        };
        if let Some(r) = self.range_prediction {
            s += &format!(
                ", range prediction weight {} ({} px cells)",
                r.weight, r.cell
            );
        }
        s
    }

    /// Width of one encoder's pooled feature (the CLS token's for a ViT).
    pub fn pooled_dim(&self) -> usize {
        match self.pooling {
            Pooling::Netvlad { clusters } => self.backbone.feature_dim() * clusters,
            Pooling::Average | Pooling::Gem { .. } => self.backbone.feature_dim(),
        }
    }

    pub fn head_input_dim(&self) -> usize {
        self.encoder_fc.unwrap_or_else(|| self.pooled_dim())
    }

    /// Whether the release's PyTorch class has every key of these weights (a strict load
    /// succeeds): not with a head of liploc's own.
    pub fn release_has_keys(&self) -> bool {
        !matches!(self.pooling, Pooling::Netvlad { .. })
    }

    /// What the release's PyTorch class would compute differently with these weights
    /// (its keys load all the same): empty for the release's own architecture.
    pub fn release_differences(&self) -> Vec<String> {
        let mut d = Vec::new();
        if let Pooling::Gem { p } = self.pooling {
            d.push(format!(
                "GeM pooling (p = {p}): the release's class average-pools, so its embeddings differ"
            ));
        }
        if let Pooling::Netvlad { clusters } = self.pooling {
            d.push(format!(
                "NetVLAD pooling ({clusters} clusters): the release's class has no encoder_*.vlad.* keys and a \
                 head of another width, so a strict load fails"
            ));
        }
        d
    }

    pub fn validate(&self) -> Result<(), String> {
        match self.pooling {
            Pooling::Gem { p } if !(p.is_finite() && p >= 1.0) => {
                return Err(format!("GeM exponent {p} must be a finite number >= 1"));
            }
            Pooling::Netvlad { clusters: 0 } => {
                return Err("NetVLAD needs at least one cluster".into());
            }
            Pooling::Gem { .. } | Pooling::Netvlad { .. }
                if !matches!(self.backbone, Backbone::Resnet(_)) =>
            {
                return Err(
                    "GeM and NetVLAD pooling apply to ResNet backbones (a ViT uses its class token)"
                        .into(),
                );
            }
            _ => {}
        }
        if let Some(r) = self.range_prediction {
            let [h, w] = self.lidar_input;
            if !(r.weight.is_finite() && r.weight > 0.0) {
                return Err(format!(
                    "range prediction weight {} must be a positive number",
                    r.weight
                ));
            }
            if r.cell == 0 || h % r.cell != 0 || w % r.cell != 0 {
                return Err(format!(
                    "range prediction cells of {} px must tile the lidar input {w}x{h}",
                    r.cell
                ));
            }
        }
        for (what, [h, w]) in [("camera", self.camera_input), ("lidar", self.lidar_input)] {
            if h == 0 || w == 0 {
                return Err(format!("{what} input size must be positive"));
            }
            if let Backbone::Vit(v) = &self.backbone {
                if h % v.patch != 0 || w % v.patch != 0 {
                    return Err(format!(
                        "{what} input {h}x{w} is not a multiple of the patch size {}",
                        v.patch
                    ));
                }
                if v.width % v.heads != 0 {
                    return Err("ViT width must divide by the head count".into());
                }
            }
            if let Backbone::Resnet(_) = &self.backbone {
                if h < 32 || w < 32 {
                    return Err(format!(
                        "{what} input {h}x{w} is below the ResNet minimum of 32x32"
                    ));
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod names {
    use super::{Backbone, ModelConfig, Pooling, RangePrediction, Temperature};

    #[test]
    fn summaries_are_words_not_debug_output() {
        let mut m = ModelConfig::new("resnet_nano").unwrap();
        assert_eq!(
            m.summary(),
            "resnet_nano, loss infonce, normalised embeddings, learnable temperature 0.07 (max scale 100)"
        );
        m.pooling = Pooling::Gem { p: 3.0 };
        m.range_prediction = Some(RangePrediction {
            weight: 1.0,
            cell: 8,
        });
        m.temperature = Temperature::Fixed { t: 0.1 };
        let release = ModelConfig::release("vit_small_patch16_224").unwrap();
        for s in [m.summary(), release.summary()] {
            assert!(
                !s.contains('{') && !s.contains("Some(") && !s.contains("::"),
                "{s}"
            );
        }
        assert!(m.summary().ends_with(
            "fixed temperature 0.1, GeM pooling p = 3, range prediction weight 1 (8 px cells)"
        ));
        assert!(release
            .summary()
            .contains("loss soft-clip, raw embeddings, fixed temperature 1"));
    }

    #[test]
    fn names_and_by_name_agree() {
        for n in Backbone::NAMES {
            assert!(Backbone::by_name(n).is_some(), "{n}");
        }
        // Every literal name in by_name's match is listed (read from this file's source).
        let src = include_str!("config.rs");
        let start = src.find("pub fn by_name").unwrap();
        let end = start + src[start..].find("_ => return None").unwrap();
        for line in src[start..end].lines() {
            if let Some(name) = line
                .trim()
                .strip_prefix('"')
                .and_then(|l| l.split('"').next())
            {
                assert!(Backbone::NAMES.contains(&name), "{name} missing from NAMES");
            }
        }
    }
}
