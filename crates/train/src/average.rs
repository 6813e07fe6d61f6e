//! Weight averaging (stochastic weight averaging, SWA): the mean of the weights after each
//! of the last epochs, BatchNorm running statistics included. Late epochs of one run sit
//! around a wide region of low loss; their mean lies nearer its centre than any one of
//! them, and a flat optimum is the kind that carries to data the run never saw.

use burn::tensor::backend::Backend;
use liploc_model::weights::{load_from, named_tensors, NamedTensor, TensorSource};
use liploc_model::LipLoc;
use std::collections::BTreeMap;

/// The running mean of the weights of `epochs` epochs, under PyTorch names.
#[derive(Default)]
pub struct WeightAverage {
    epochs: usize,
    mean: BTreeMap<String, NamedTensor>,
}

impl WeightAverage {
    /// Epochs averaged so far.
    pub fn epochs(&self) -> usize {
        self.epochs
    }

    /// Adds one epoch's weights to the mean.
    pub fn add<B: Backend>(&mut self, model: &LipLoc<B>) {
        let (named, _) = named_tensors::<B, _>(model);
        self.epochs += 1;
        let k = self.epochs as f32;
        for (key, t) in named {
            match self.mean.get_mut(&key) {
                Some(m) => {
                    for (a, x) in m.data.iter_mut().zip(&t.data) {
                        *a += (x - *a) / k;
                    }
                }
                None => {
                    self.mean.insert(key, t);
                }
            }
        }
    }

    /// `model` with the mean's weights.
    pub fn apply<B: Backend>(&self, model: LipLoc<B>) -> LipLoc<B> {
        let (model, report) = load_from(model, &TensorSource::from_named(&self.mean), "", "");
        assert!(
            report.is_complete() && report.unused.is_empty(),
            "an average of one model's weights fits it: {}",
            report.problems()
        );
        model
    }

    /// The mean of `epochs` epochs saved as weights (`model_bytes` of [`Self::apply`]).
    pub fn from_weights(epochs: usize, bytes: &[u8]) -> Result<Self, String> {
        let mean = TensorSource::from_safetensors(bytes)?.into_named();
        Ok(WeightAverage { epochs, mean })
    }
}
