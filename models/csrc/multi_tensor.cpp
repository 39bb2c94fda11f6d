// libtorch's multi-tensor optimiser kernels, which tch does not wrap (its generator skips
// `_foreach_*` and `_fused_*`): see models/src/multi_tensor.rs. Each entry point takes tch's
// tensor handles (at::Tensor*) and returns nullptr, or an error message from strdup that the
// caller frees: a C++ exception must not unwind into Rust.
#include <ATen/core/Tensor.h>
#include <ATen/ops/_foreach_lerp.h>
#include <ATen/ops/_fused_adamw.h>
#include <ATen/ops/scalar_tensor.h>
#include <c10/core/GradMode.h>

#include <cstring>
#include <exception>
#include <vector>

namespace {

using Handles = const at::Tensor* const*;

template <typename F>
char* guarded(F&& body) {
  try {
    c10::AutoGradMode no_grad(false);
    body();
    return nullptr;
  } catch (const std::exception& e) {
    return strdup(e.what());
  } catch (...) {
    return strdup("unknown C++ exception");
  }
}

std::vector<at::Tensor> tensors(Handles ts, size_t n) {
  std::vector<at::Tensor> out;
  out.reserve(n);
  for (size_t i = 0; i < n; ++i) out.push_back(*ts[i]);
  return out;
}

}  // namespace

// One AdamW step (torch.optim.AdamW(fused=True)) of every parameter that has a gradient; `step`
// is the 1-based step count of the bias corrections.
extern "C" char* avp_fused_adamw(Handles params, Handles exp_avgs, Handles exp_avg_sqs, size_t n,
                                 int64_t step, double lr, double beta1, double beta2,
                                 double weight_decay, double eps) {
  return guarded([&] {
    std::vector<at::Tensor> p, g, m, v;
    for (size_t i = 0; i < n; ++i) {
      const at::Tensor& grad = params[i]->grad();
      if (!grad.defined()) continue;  // not in this step's graph: left as it is
      p.push_back(*params[i]);
      g.push_back(grad);
      m.push_back(*exp_avgs[i]);
      v.push_back(*exp_avg_sqs[i]);
    }
    if (p.empty()) return;
    // The kernel only reads the counter, so every parameter can share one.
    const at::Tensor counter =
        at::scalar_tensor(static_cast<double>(step), p[0].options().dtype(at::kFloat));
    const std::vector<at::Tensor> steps(p.size(), counter);
    at::_fused_adamw_(p, g, m, v, {}, steps, lr, beta1, beta2, weight_decay, eps,
                      /*amsgrad=*/false, /*maximize=*/false);
  });
}

// dst[i] ← lerp(dst[i], src[i], weight) for every i.
extern "C" char* avp_foreach_lerp(Handles dst, Handles src, size_t n, double weight) {
  return guarded([&] { at::_foreach_lerp_(tensors(dst, n), tensors(src, n), weight); });
}

// Drop every gradient (PyTorch's zero_grad(set_to_none=True)): the next backward then writes
// fresh gradients instead of zero-filling and accumulating into the old ones.
extern "C" char* avp_clear_grads(Handles params, size_t n) {
  return guarded([&] {
    for (size_t i = 0; i < n; ++i) params[i]->mutable_grad().reset();
  });
}
