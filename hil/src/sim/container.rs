//! The five target containers of the pouring experiments (the paper's cups i–v): cup (i) is the
//! training cup; (ii)–(v) are unseen ones of other radius, height, material and shape, (v) an
//! inverted conical frustum (wider at the rim). Dimensions are inner dimensions.

use std::f64::consts::PI;
use std::fmt;
use std::str::FromStr;

/// What a container is made of: sets the sharpness of its air-column resonance and the ring of
/// its wall when a splash hits it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Material {
    Glass,
    Plastic,
    Ceramic,
    Paper,
}

impl Material {
    /// Quality factor of the air-column resonance (lossier walls damp it).
    pub fn resonance_q(self) -> f32 {
        match self {
            Material::Glass => 14.0,
            Material::Ceramic => 12.0,
            Material::Plastic => 9.0,
            Material::Paper => 6.0,
        }
    }

    /// Frequency (Hz) and decay time (s) of the wall's ring.
    pub fn wall_mode(self) -> (f32, f32) {
        match self {
            Material::Glass => (3100.0, 0.12),
            Material::Ceramic => (2300.0, 0.06),
            Material::Plastic => (1200.0, 0.02),
            Material::Paper => (700.0, 0.01),
        }
    }
}

/// Which container.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ContainerId {
    I,
    Ii,
    Iii,
    Iv,
    V,
}

impl ContainerId {
    /// All five, in the paper's order.
    pub const ALL: [ContainerId; 5] = [
        ContainerId::I,
        ContainerId::Ii,
        ContainerId::Iii,
        ContainerId::Iv,
        ContainerId::V,
    ];

    /// The roman numeral a user types.
    pub fn numeral(self) -> &'static str {
        match self {
            ContainerId::I => "i",
            ContainerId::Ii => "ii",
            ContainerId::Iii => "iii",
            ContainerId::Iv => "iv",
            ContainerId::V => "v",
        }
    }

    /// The name recorded in datasets (`cup_i` … `cup_v`).
    pub fn dataset_name(self) -> String {
        format!("cup_{}", self.numeral())
    }

    /// The container's geometry.
    pub fn spec(self) -> Container {
        let c = |name, r_bottom, r_top, height, material| Container {
            id: self,
            name,
            r_bottom,
            r_top,
            height,
            material,
        };
        match self {
            ContainerId::I => c(
                "training cup (i), glass",
                0.036,
                0.036,
                0.110,
                Material::Glass,
            ),
            ContainerId::Ii => c(
                "red cup (ii), plastic",
                0.040,
                0.040,
                0.100,
                Material::Plastic,
            ),
            ContainerId::Iii => c(
                "black cup (iii), ceramic",
                0.032,
                0.032,
                0.120,
                Material::Ceramic,
            ),
            ContainerId::Iv => c(
                "white cup (iv), paper",
                0.044,
                0.044,
                0.085,
                Material::Paper,
            ),
            ContainerId::V => c(
                "blue cup (v), plastic frustum",
                0.028,
                0.044,
                0.110,
                Material::Plastic,
            ),
        }
    }
}

impl fmt::Display for ContainerId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.numeral())
    }
}

/// An unknown container name.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
#[error("unknown container `{0}` (expected i, ii, iii, iv or v)")]
pub struct UnknownContainer(pub String);

impl FromStr for ContainerId {
    type Err = UnknownContainer;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let t = s.trim().to_ascii_lowercase();
        let t = t.strip_prefix("cup_").unwrap_or(&t);
        ContainerId::ALL
            .into_iter()
            .find(|c| c.numeral() == t)
            .ok_or_else(|| UnknownContainer(s.to_string()))
    }
}

/// A target container: a frustum from `r_bottom` at the bottom to `r_top` at the rim.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Container {
    pub id: ContainerId,
    pub name: &'static str,
    /// Inner radius at the bottom (m).
    pub r_bottom: f64,
    /// Inner radius at the rim (m).
    pub r_top: f64,
    /// Inner height (m).
    pub height: f64,
    pub material: Material,
}

/// Wall thickness of every container (m), for the camera.
pub const WALL: f64 = 0.004;

impl Container {
    /// Inner radius at height `h` above the bottom.
    pub fn radius_at(&self, h: f64) -> f64 {
        self.r_bottom + (self.r_top - self.r_bottom) * (h / self.height).clamp(0.0, 1.0)
    }

    /// Volume (m³) below height `h`.
    pub fn volume_below(&self, h: f64) -> f64 {
        let h = h.clamp(0.0, self.height);
        let (r0, r) = (self.r_bottom, self.radius_at(h));
        PI * h * (r0 * r0 + r0 * r + r * r) / 3.0
    }

    /// Capacity (m³).
    pub fn capacity(&self) -> f64 {
        self.volume_below(self.height)
    }

    /// Liquid height (m) for a volume (m³), by bisection on the monotone `volume_below`.
    pub fn level_for_volume(&self, v: f64) -> f64 {
        if self.r_bottom == self.r_top {
            return (v / (PI * self.r_top * self.r_top)).clamp(0.0, self.height);
        }
        let (mut lo, mut hi) = (0.0, self.height);
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            if self.volume_below(mid) < v {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        0.5 * (lo + hi)
    }

    /// Air column (m) above a volume `v` of liquid.
    pub fn air_column(&self, v: f64) -> f64 {
        self.height - self.level_for_volume(v)
    }

    /// Fundamental (Hz) of the air column `l` (quarter-wave with end correction at the rim).
    pub fn resonance_hz(&self, l: f64) -> f64 {
        crate::sim::acoustics::quarter_wave_hz(l, self.r_top)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse() {
        assert_eq!("iii".parse::<ContainerId>(), Ok(ContainerId::Iii));
        assert_eq!("cup_v".parse::<ContainerId>(), Ok(ContainerId::V));
        assert!("vi".parse::<ContainerId>().is_err());
    }

    #[test]
    fn frustum_volume_inverts() {
        let c = ContainerId::V.spec();
        for h in [0.0, 0.01, 0.05, 0.1] {
            assert!((c.level_for_volume(c.volume_below(h)) - h).abs() < 1e-9);
        }
        let cyl = ContainerId::I.spec();
        assert!((cyl.capacity() - PI * 0.036f64.powi(2) * 0.11).abs() < 1e-12);
    }
}
