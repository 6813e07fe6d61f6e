//! A checkpoint's encoders applied to images as at evaluation: the run's own input
//! transforms (resize to the model input, normalisation), no augmentation.

use crate::Checkpoint;
use burn::tensor::backend::Backend;
use burn::tensor::{Tensor, TensorData};
use liploc_core::frames::{RangeImage, RgbImage};
use liploc_model::transforms::{camera_input, lidar_input};
use rayon::prelude::*;

impl<B: Backend> Checkpoint<B> {
    /// Camera embeddings of `images`, one row of `projection_dim` per image, in one
    /// forward pass (the caller batches).
    pub fn encode_cameras(&self, images: &[&RgbImage], device: &B::Device) -> Vec<f32> {
        let size = self.config.train.model.camera_input;
        let input = &self.config.train.input;
        let rows: Vec<Vec<f32>> = images
            .par_iter()
            .map(|img| camera_input(img, size, input, None))
            .collect();
        self.forward(rows, size, device, |m, x, n| m.embed_camera(x, n))
    }

    /// LiDAR embeddings of range images, as [`Checkpoint::encode_cameras`].
    pub fn encode_ranges(&self, ranges: &[&RangeImage], device: &B::Device) -> Vec<f32> {
        let size = self.config.train.model.lidar_input;
        let input = &self.config.train.input;
        let rows: Vec<Vec<f32>> = ranges
            .par_iter()
            .map(|img| lidar_input(img, size, input, None))
            .collect();
        self.forward(rows, size, device, |m, x, n| m.embed_lidar(x, n))
    }

    fn forward(
        &self,
        rows: Vec<Vec<f32>>,
        [h, w]: [usize; 2],
        device: &B::Device,
        encoder: impl Fn(&liploc_model::LipLoc<B>, Tensor<B, 4>, bool) -> Tensor<B, 2>,
    ) -> Vec<f32> {
        if rows.is_empty() {
            return Vec::new();
        }
        let n = rows.len();
        let x = Tensor::<B, 4>::from_data(TensorData::new(rows.concat(), [n, 3, h, w]), device);
        encoder(&self.model, x, self.config.train.model.normalize)
            .into_data()
            .convert::<f32>()
            .to_vec::<f32>()
            .expect("an embedding is floats")
    }
}
