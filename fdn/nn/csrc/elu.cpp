// ELU (alpha 1) in place on a dense float32 CPU tensor: the activation after every decoder
// conv block. torch.nn.functional.elu_ is the reference (tests/test_elu_kernel.py: relative
// error within 2^-22 of float64's ELU over the whole float range, as torch's own float32 ELU;
// NaN, +-inf and -0 kept).
//
// Why: torch's CPU ELU evaluates Sleef's expm1 (accurate to 1 ulp, not inlined), 5.7 ms for
// the 16x256x512 map of a 512x256 inference on one EPYC core, twice torch's ReLU; here a
// branch-free expm1 that g++ vectorises runs it in 1.9 ms. The backward is torch's
// elu_backward on the output (fdn/nn/activation.py).

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cmath>
#include <cstdint>
#include <cstring>

namespace {

// expm1(x) for x <= 0, without branches. Above -0.5 its Taylor series to x^11 (the first
// omitted term is below 2^-28 |x| there), which keeps the relative precision near 0 that
// exp(x) - 1 loses; below, exp(x) - 1 with exp by range reduction x = n ln2 + r, |r| <= ln2/2
// (Cody-Waite split of ln2, degree-7 polynomial), and -1 below -88 where exp underflows.
inline float expm1_nonpositive(float x) {
  float p = 1.0f / 39916800.0f;
  p = p * x + 1.0f / 3628800.0f;
  p = p * x + 1.0f / 362880.0f;
  p = p * x + 1.0f / 40320.0f;
  p = p * x + 1.0f / 5040.0f;
  p = p * x + 1.0f / 720.0f;
  p = p * x + 1.0f / 120.0f;
  p = p * x + 1.0f / 24.0f;
  p = p * x + 1.0f / 6.0f;
  p = p * x + 0.5f;
  const float near = x + x * x * p;

  const float xc = x < -88.0f ? -88.0f : x;
  const float n = std::nearbyint(xc * 1.44269504088896341f);
  const float r = (xc - n * 0.693359375f) + n * 2.12194440e-4f;
  float e = 1.0f / 5040.0f;
  e = e * r + 1.0f / 720.0f;
  e = e * r + 1.0f / 120.0f;
  e = e * r + 1.0f / 24.0f;
  e = e * r + 1.0f / 6.0f;
  e = e * r + 0.5f;
  e = e * r * r + r + 1.0f;
  // 2^n for n in [-126, 0]; n = -127 (x near -88) gives 0, where exp(x) - 1 rounds to -1 anyway.
  const int32_t bits = (static_cast<int32_t>(n) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  const float far = e * scale - 1.0f;
  return x > -0.5f ? near : far;
}

at::Tensor elu_(at::Tensor x) {
  TORCH_CHECK(x.device().is_cpu() && x.scalar_type() == at::kFloat, "fdn::elu_: float32 CPU tensors only");
  TORCH_CHECK(x.is_non_overlapping_and_dense(), "fdn::elu_: the tensor must be dense (any layout)");
  float* data = x.data_ptr<float>();
  at::parallel_for(0, x.numel(), 1 << 15, [&](int64_t begin, int64_t end) {
#pragma omp simd
    for (int64_t i = begin; i < end; ++i) {
      const float v = data[i];
      const float m = expm1_nonpositive(v < 0.0f ? v : 0.0f);
      data[i] = v < 0.0f ? m : v;  // positive, +-0 and NaN unchanged
    }
  });
  return x;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(fdn, m) { m.def("elu_(Tensor(a!) x) -> Tensor(a!)"); }

TORCH_LIBRARY_IMPL(fdn, CPU, m) { m.impl("elu_", &elu_); }
