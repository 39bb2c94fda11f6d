//! libtorch's multi-tensor kernels that tch does not wrap: the fused AdamW step
//! (`torch.optim.AdamW(fused=True)`), `_foreach_lerp_` (the EMA update) and dropping gradients
//! (`zero_grad(set_to_none=True)`), through the C++ shim in `csrc/multi_tensor.cpp`.
//!
//! Why: the per-tensor formulation costs ~14 tch calls per parameter tensor, each a separate pass
//! over memory with its own temporary; the fused kernel reads the gradient, moments and weights
//! once. See models/NOTES.md ("Training step").
use std::ffi::{c_char, CStr};

use tch::{TchError, Tensor};
use torch_sys::C_tensor;

type Handles = *const *const C_tensor;

extern "C" {
    fn avp_fused_adamw(
        params: Handles,
        exp_avgs: Handles,
        exp_avg_sqs: Handles,
        n: usize,
        step: i64,
        lr: f64,
        beta1: f64,
        beta2: f64,
        weight_decay: f64,
        eps: f64,
    ) -> *mut c_char;
    fn avp_foreach_lerp(dst: Handles, src: Handles, n: usize, weight: f64) -> *mut c_char;
    fn avp_clear_grads(params: Handles, n: usize) -> *mut c_char;
}

/// AdamW's hyper-parameters for one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamWStep {
    pub lr: f64,
    pub betas: (f64, f64),
    pub eps: f64,
    pub weight_decay: f64,
    /// 1-based step count (bias corrections).
    pub step: u64,
}

fn handles(ts: &[Tensor]) -> Vec<*const C_tensor> {
    ts.iter().map(Tensor::as_ptr).collect()
}

/// The shim's error message (owned, from strdup), if any.
fn check(err: *mut c_char) -> Result<(), TchError> {
    if err.is_null() {
        return Ok(());
    }
    // SAFETY: a non-null return is a NUL-terminated string from strdup that nothing else owns.
    let message = unsafe { CStr::from_ptr(err) }
        .to_string_lossy()
        .into_owned();
    unsafe { libc::free(err.cast()) };
    Err(TchError::Torch(message))
}

fn same_length(what: &str, a: usize, b: usize) -> Result<(), TchError> {
    if a == b {
        return Ok(());
    }
    Err(TchError::Torch(format!("{what}: {a} tensors against {b}")))
}

/// One fused AdamW step of every parameter in `params` that has a gradient (the others, and
/// their moments, are left as they are); `exp_avgs` and `exp_avg_sqs` are the moments, in the
/// same order.
pub fn fused_adamw(
    params: &[Tensor],
    exp_avgs: &[Tensor],
    exp_avg_sqs: &[Tensor],
    s: AdamWStep,
) -> Result<(), TchError> {
    same_length("AdamW moments", params.len(), exp_avgs.len())?;
    same_length("AdamW moments", params.len(), exp_avg_sqs.len())?;
    let (p, m, v) = (handles(params), handles(exp_avgs), handles(exp_avg_sqs));
    // SAFETY: the handles are live tch tensors borrowed for the duration of the call.
    check(unsafe {
        avp_fused_adamw(
            p.as_ptr(),
            m.as_ptr(),
            v.as_ptr(),
            p.len(),
            s.step as i64,
            s.lr,
            s.betas.0,
            s.betas.1,
            s.weight_decay,
            s.eps,
        )
    })
}

/// dst[i] ← dst[i] + weight·(src[i] − dst[i]) for every i.
pub fn lerp_all(dst: &[Tensor], src: &[Tensor], weight: f64) -> Result<(), TchError> {
    same_length("lerp", dst.len(), src.len())?;
    let (d, s) = (handles(dst), handles(src));
    // SAFETY: as in `fused_adamw`.
    check(unsafe { avp_foreach_lerp(d.as_ptr(), s.as_ptr(), d.len(), weight) })
}

/// Drop the gradients of `params` (the next backward writes fresh ones).
pub fn clear_grads(params: &[Tensor]) -> Result<(), TchError> {
    let p = handles(params);
    // SAFETY: as in `fused_adamw`.
    check(unsafe { avp_clear_grads(p.as_ptr(), p.len()) })
}
