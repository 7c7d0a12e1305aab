//! Fixed-size matrix aliases used everywhere (nalgebra static matrices, f64).
//!
//! The state is x = [x, y, z, vx, vy, vz] in CR3BP normalized units (LU, VU; see
//! [`crate::units`]), rotating frame.

use nalgebra::{SMatrix, SVector};

/// Dimension of the state.
pub const N: usize = 6;
/// Dimension of the control (an acceleration).
pub const M: usize = 3;

pub type Vec3 = SVector<f64, 3>;
pub type Vec6 = SVector<f64, 6>;
pub type Mat3 = SMatrix<f64, 3, 3>;
pub type Mat6 = SMatrix<f64, 6, 6>;
/// Feedback gain K (control from state deviation), 3x6.
pub type Mat36 = SMatrix<f64, 3, 6>;
/// Input matrix (state from control), 6x3.
pub type Mat63 = SMatrix<f64, 6, 3>;

/// Serde for fixed-size matrices as flat row-major arrays (the JSON and IPC layout:
/// `cov` is 36 numbers, row by row; `gain` is 18).
pub mod rowmajor {
    use nalgebra::SMatrix;
    use serde::de::Error as _;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    /// Flatten row by row.
    pub fn to_vec<const R: usize, const C: usize>(m: &SMatrix<f64, R, C>) -> Vec<f64> {
        let mut v = Vec::with_capacity(R * C);
        for i in 0..R {
            for j in 0..C {
                v.push(m[(i, j)]);
            }
        }
        v
    }

    /// Rebuild from a row-major slice; `None` if the length is wrong.
    pub fn from_slice<const R: usize, const C: usize>(v: &[f64]) -> Option<SMatrix<f64, R, C>> {
        (v.len() == R * C).then(|| SMatrix::<f64, R, C>::from_fn(|i, j| v[i * C + j]))
    }

    pub fn serialize<S: Serializer, const R: usize, const C: usize>(
        m: &SMatrix<f64, R, C>,
        s: S,
    ) -> Result<S::Ok, S::Error> {
        to_vec(m).serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>, const R: usize, const C: usize>(
        d: D,
    ) -> Result<SMatrix<f64, R, C>, D::Error> {
        let v = Vec::<f64>::deserialize(d)?;
        from_slice(&v)
            .ok_or_else(|| D::Error::custom(format!("expected {} numbers, got {}", R * C, v.len())))
    }
}

/// Serde for vectors as plain arrays.
pub mod flatvec {
    use nalgebra::SVector;
    use serde::de::Error as _;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer, const D: usize>(
        v: &SVector<f64, D>,
        s: S,
    ) -> Result<S::Ok, S::Error> {
        v.as_slice().serialize(s)
    }

    pub fn deserialize<'de, De: Deserializer<'de>, const D: usize>(
        d: De,
    ) -> Result<SVector<f64, D>, De::Error> {
        let v = Vec::<f64>::deserialize(d)?;
        (v.len() == D)
            .then(|| SVector::<f64, D>::from_column_slice(&v))
            .ok_or_else(|| De::Error::custom(format!("expected {D} numbers, got {}", v.len())))
    }
}
