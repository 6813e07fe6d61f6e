//! Poses: a rigid transform stored as the 3x4 row-major matrix of the KITTI files,
//! `pose_world_from_sensor` (maps sensor coordinates into the sequence's world frame).

use nalgebra::{Matrix3, Matrix4, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Row-major [R | t], as one line of a KITTI poses file.
    pub rows: [f64; 12],
}

impl Pose {
    pub const IDENTITY: Pose = Pose {
        rows: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0],
    };

    pub fn from_rows(rows: [f64; 12]) -> Self {
        Self { rows }
    }

    pub fn from_matrix4(m: &Matrix4<f64>) -> Self {
        let mut rows = [0.0; 12];
        for r in 0..3 {
            for c in 0..4 {
                rows[r * 4 + c] = m[(r, c)];
            }
        }
        Self { rows }
    }

    pub fn matrix4(&self) -> Matrix4<f64> {
        let r = &self.rows;
        Matrix4::new(
            r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8], r[9], r[10], r[11], 0.0, 0.0,
            0.0, 1.0,
        )
    }

    pub fn translation(&self) -> [f64; 3] {
        [self.rows[3], self.rows[7], self.rows[11]]
    }

    pub fn rotation(&self) -> Matrix3<f64> {
        let r = &self.rows;
        Matrix3::new(r[0], r[1], r[2], r[4], r[5], r[6], r[8], r[9], r[10])
    }

    /// Orientation as a unit quaternion (x, y, z, w), the Foxglove convention.
    pub fn quaternion_xyzw(&self) -> [f64; 4] {
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&self.rotation()));
        [q.i, q.j, q.k, q.w]
    }

    pub fn from_translation_quaternion(t: [f64; 3], q_xyzw: [f64; 4]) -> Self {
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2],
        ));
        let m = q.to_rotation_matrix().into_inner();
        let mut out = Matrix4::identity();
        out.fixed_view_mut::<3, 3>(0, 0).copy_from(&m);
        out.fixed_view_mut::<3, 1>(0, 3)
            .copy_from(&Vector3::new(t[0], t[1], t[2]));
        Self::from_matrix4(&out)
    }

    /// `self * other` as transforms.
    pub fn compose(&self, other: &Pose) -> Pose {
        Pose::from_matrix4(&(self.matrix4() * other.matrix4()))
    }

    pub fn inverse(&self) -> Pose {
        let r = self.rotation();
        let t = Vector3::from(self.translation());
        let rt = r.transpose();
        let ti = -(rt * t);
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&rt);
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&ti);
        Pose::from_matrix4(&m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quaternion_round_trip_and_inverse() {
        // 90 deg about z, then a translation.
        let p = Pose::from_rows([0.0, -1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 2.0, 0.0, 0.0, 1.0, 3.0]);
        let q = p.quaternion_xyzw();
        let s = std::f64::consts::FRAC_1_SQRT_2;
        assert!(
            (q[2] - s).abs() < 1e-12 && (q[3] - s).abs() < 1e-12,
            "{q:?}"
        );
        let back = Pose::from_translation_quaternion(p.translation(), q);
        for (a, b) in back.rows.iter().zip(p.rows.iter()) {
            assert!((a - b).abs() < 1e-12);
        }
        let id = p.compose(&p.inverse());
        for (a, b) in id.rows.iter().zip(Pose::IDENTITY.rows.iter()) {
            assert!((a - b).abs() < 1e-12);
        }
    }
}
