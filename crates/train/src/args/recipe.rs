//! The recipes (`--recipe`): named sets of defaults that flags then override, written as
//! data so that one table says what each sets.

use liploc_model::transforms::{CameraAugment, CoarseDropout, InputConfig};
use liploc_model::ModelConfig;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Recipe {
    Liploc,
    Release,
    Unseen,
}

liploc_core::named!(
    Recipe,
    "recipe",
    Liploc => "liploc": "InfoNCE, L2-normalised embeddings, learnable temperature, strong camera augmentation",
    Release => "release": "the authors' soft targets, temperature 1, unnormalised, coarse dropout only",
    Unseen => "unseen": "liploc's for places never trained on: no camera augmentation, weights averaged over the last quarter of the epochs, a quarter of the pairs across drives of one place (with --shared-world)",
);

/// What a recipe sets before any flag.
pub struct RecipeDefaults {
    /// The model's loss, normalisation and temperature, for an architecture name.
    pub model: fn(&str) -> Option<ModelConfig>,
    /// The input transforms (resize, normalisation, augmentation).
    pub input: fn() -> InputConfig,
    /// Replaces the input's camera augmentation and coarse dropout where set.
    pub camera_augment: Option<CameraAugment>,
    pub coarse_dropout: Option<CoarseDropout>,
    /// Weights averaged over the last quarter of the epochs (unless --average-from).
    pub average_last_quarter: bool,
    /// This share of the pairs across drives of one place, with --shared-world (unless
    /// --cross-drive).
    pub cross_drive_share: Option<f32>,
}

impl Recipe {
    pub fn defaults(self) -> RecipeDefaults {
        match self {
            Recipe::Liploc => RecipeDefaults {
                model: ModelConfig::new,
                input: InputConfig::liploc,
                camera_augment: None,
                coarse_dropout: None,
                average_last_quarter: false,
                cross_drive_share: None,
            },
            Recipe::Release => RecipeDefaults {
                model: ModelConfig::release,
                input: InputConfig::release,
                camera_augment: Some(CameraAugment::NONE),
                coarse_dropout: None,
                average_last_quarter: false,
                cross_drive_share: None,
            },
            Recipe::Unseen => RecipeDefaults {
                model: ModelConfig::new,
                input: InputConfig::liploc,
                camera_augment: Some(CameraAugment::NONE),
                coarse_dropout: Some(CoarseDropout::NONE),
                average_last_quarter: true,
                cross_drive_share: Some(0.25),
            },
        }
    }
}
