//! Range prediction, an auxiliary objective: from the camera encoder's pooled feature, a
//! linear head predicts the LiDAR input of the same pair averaged over square cells (4 x
//! 20 cells of 8 px on a 32 x 160 range image). The contrastive loss alone can be met by
//! whatever tells the training places apart, textures included; the range layout (where
//! the road, walls, gaps and cars are) is the same kind of thing in every town, so asking
//! the camera features to carry it steers them to geometry, which carries to new places.

use burn::tensor::backend::Backend;
use burn::tensor::Tensor;

/// The target of a batch of LiDAR inputs [N, 3, H, W] (three equal channels): channel 0
/// averaged over `cell` x `cell` cells, row-major, [N, (H / cell) * (W / cell)].
pub fn target<B: Backend>(lidar_input: Tensor<B, 4>, cell: usize) -> Tensor<B, 2> {
    let [n, _, h, w] = lidar_input.dims();
    let (rows, cols) = (h / cell, w / cell);
    lidar_input
        .narrow(1, 0, 1)
        .reshape([n, rows, cell, cols, cell])
        .mean_dim(4)
        .mean_dim(2)
        .reshape([n, rows * cols])
}

/// Mean squared error of the prediction [N, cells] against the target, a scalar [1].
pub fn loss<B: Backend>(predicted: Tensor<B, 2>, target: Tensor<B, 2>) -> Tensor<B, 1> {
    (predicted - target).powf_scalar(2.0).mean()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::CpuBackend;
    use burn::tensor::TensorData;

    #[test]
    fn target_is_the_mean_of_each_cell_of_channel_zero() {
        // One input of 2 x 4 px in cells of 2 px: two cells, channels 1 and 2 differ from
        // channel 0 to show they are not read.
        let c0 = [1.0, 2.0, 10.0, 20.0, 3.0, 6.0, 30.0, 40.0];
        let mut data = c0.to_vec();
        data.extend([100.0f32; 16]);
        let x = Tensor::<CpuBackend, 4>::from_data(
            TensorData::new(data, [1, 3, 2, 4]),
            &Default::default(),
        );
        let t = target(x, 2).into_data().to_vec::<f32>().unwrap();
        assert_eq!(
            t,
            vec![
                (1.0 + 2.0 + 3.0 + 6.0) / 4.0,
                (10.0 + 20.0 + 30.0 + 40.0) / 4.0
            ]
        );
    }

    #[test]
    fn loss_is_the_mean_squared_error() {
        let d = Default::default();
        let p = Tensor::<CpuBackend, 2>::from_data(
            TensorData::new(vec![1.0f32, 2.0, 3.0, 4.0], [2, 2]),
            &d,
        );
        let t = Tensor::<CpuBackend, 2>::from_data(
            TensorData::new(vec![1.0f32, 0.0, 0.0, 8.0], [2, 2]),
            &d,
        );
        let l = loss(p, t).into_data().to_vec::<f32>().unwrap()[0];
        assert!((l - (0.0 + 4.0 + 9.0 + 16.0) / 4.0).abs() < 1e-6, "{l}");
    }
}
