//! A trained tensor's values, read once for packing into the native layouts.
use tch::{Device, Kind, Tensor};

use crate::error::ModelError;

/// `t`'s values as f32, flattened in row-major order.
pub(super) fn values(t: &Tensor) -> Result<Vec<f32>, ModelError> {
    let t = t
        .detach()
        .to_device(Device::Cpu)
        .to_kind(Kind::Float)
        .contiguous()
        .flatten(0, -1);
    Ok(Vec::<f32>::try_from(&t)?)
}

/// A bias's values, zeros for a layer without one.
pub(super) fn bias_values(b: Option<&Tensor>, n: usize) -> Result<Vec<f32>, ModelError> {
    match b {
        Some(b) => values(b),
        None => Ok(vec![0.0; n]),
    }
}
