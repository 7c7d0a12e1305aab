//! CR3BP normalized units for the Earth–Moon system (the paper's Table I gives
//! mu = 0.012151).
//!
//! Everything inside the numerics is normalized; only scenario inputs and reports
//! use km, km/s and s. TU and VU are computed from LU and GM, never typed in:
//!
//! ```text
//! LU = 384400 km,  GM = G (m1 + m2) = 403503.236 km^3/s^2,
//! TU = sqrt(LU^3 / GM) ≈ 375190 s ≈ 4.34 days,  VU = LU / TU ≈ 1.0245 km/s.
//! ```
//!
//! The diffusion sigma is a velocity random walk, km/s^(3/2): over dt the velocity
//! gains N(0, sigma^2 dt I3). In normalized units sigma_n = sigma sqrt(TU) / VU
//! (VU/sqrt(TU) = LU/TU^(3/2)).

use serde::{Deserialize, Serialize};

/// Earth–Moon mass parameter m2 / (m1 + m2).
pub const MU_EARTH_MOON: f64 = 0.012151;
/// Length unit: the Earth–Moon distance, km.
pub const LU_KM: f64 = 384_400.0;
/// G (m1 + m2), km^3/s^2.
pub const GM_KM3_S2: f64 = 403_503.236;

/// A system of normalized units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Units {
    /// Length unit, km.
    pub lu_km: f64,
    /// Time unit, s.
    pub tu_s: f64,
    /// Velocity unit, km/s.
    pub vu_km_s: f64,
}

impl Units {
    /// Units from a length unit (km) and a gravitational parameter (km^3/s^2):
    /// TU = sqrt(LU^3 / GM), VU = LU / TU.
    pub fn from_lu_gm(lu_km: f64, gm_km3_s2: f64) -> Self {
        let tu_s = (lu_km.powi(3) / gm_km3_s2).sqrt();
        Units {
            lu_km,
            tu_s,
            vu_km_s: lu_km / tu_s,
        }
    }

    /// The Earth–Moon units: LU = 384400 km, GM = 403503.236 km^3/s^2.
    pub fn earth_moon() -> Self {
        Self::from_lu_gm(LU_KM, GM_KM3_S2)
    }

    /// Diffusion intensity from km/s^(3/2) to normalized units:
    /// sigma_n = sigma * sqrt(TU) / VU (velocity random walk).
    pub fn sigma_to_normalized(&self, sigma_km_s32: f64) -> f64 {
        sigma_km_s32 * self.tu_s.sqrt() / self.vu_km_s
    }

    /// The length of one time unit in days (TU / 86400 s, about 4.34): multiply a
    /// time in TU by it for days.
    pub fn tu_days(&self) -> f64 {
        self.tu_s / 86_400.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn earth_moon_units_match_spec_magnitudes() {
        let u = Units::earth_moon();
        // The magnitudes quoted for the Earth–Moon system: TU ≈ 375 190 s, VU ≈ 1.0245 km/s.
        assert!((u.tu_s - 375_190.0).abs() < 50.0, "TU = {}", u.tu_s);
        assert!((u.vu_km_s - 1.0245).abs() < 2e-4, "VU = {}", u.vu_km_s);
        // Consistency: VU * TU = LU exactly (to rounding).
        assert!((u.vu_km_s * u.tu_s - LU_KM).abs() < 1e-8);
    }

    #[test]
    fn sigma_conversion_is_dimensionally_consistent() {
        // A velocity random walk sigma gives velocity variance sigma^2 t. Over one TU,
        // the std in km/s is sigma*sqrt(TU); in VU it must equal sigma_n * sqrt(1).
        let u = Units::earth_moon();
        let sigma = 5e-6;
        let std_km_s = sigma * u.tu_s.sqrt();
        assert!((u.sigma_to_normalized(sigma) - std_km_s / u.vu_km_s).abs() < 1e-18);
    }
}
