// The ResNet stem's 3x3 max pooling (stride 2, padding 1) on NCHW CPU tensors, with the
// indices and the gradient; torch.nn.functional.max_pool2d(x, 3, 2, 1) is the reference
// (tests/test_max_pool_kernel.py: values, indices and gradients equal, ties and NaN included).
//
// Why: torch's NCHW CPU kernel takes ~37 ns per output on this project's AVX2 machine (29 ms
// for the 6x64x64x128 stem map of a 256x128 training step, as long as the 3x3 convolution
// before it takes per pixel), the channels-last one needs two layout copies. Here each output
// row reads its three input rows once; the backward adds each output's gradient at its index.
//
// Ties: torch keeps the first maximum in row-major order of the window and takes any NaN
// (`v > best || isnan(v)`, the last NaN wins); the loops below visit the window in the same
// order with the same test, so indices (and gradients) agree exactly.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <tuple>
#include <vector>

namespace {

inline int64_t pooled_size(int64_t n) { return (n - 1) / 2 + 1; }  // floor((n + 2 - 3) / 2) + 1

// One tap (input row xr, column offset dc in {-1, 0, 1}) of every window of an output row
// [j_lo, j_hi): a loop g++ vectorises (stride-2 loads; branch-free selections, so the
// unpredictable comparisons of activations cost no mispredictions; 32-bit indices, the
// lanes of the values). `base` is the index of xr[0] in its plane.
template <typename T>
void take_tap(const T* __restrict__ xr, T* __restrict__ best, int32_t* __restrict__ at, int32_t base, int64_t dc,
              int64_t j_lo, int64_t j_hi) {
  for (int64_t j = j_lo; j < j_hi; ++j) {
    const T v = xr[2 * j + dc];
    const bool take = (v > best[j]) | (v != v);
    best[j] = take ? v : best[j];
    at[j] = take ? base + static_cast<int32_t>(2 * j + dc) : at[j];
  }
}

std::tuple<at::Tensor, at::Tensor> max_pool3x3s2(const at::Tensor& input_in) {
  TORCH_CHECK(input_in.device().is_cpu() && input_in.dim() == 4, "fdn::max_pool3x3s2: a 4-D CPU tensor");
  const auto input = input_in.contiguous();
  const int64_t N = input.size(0), C = input.size(1), H = input.size(2), W = input.size(3);
  TORCH_CHECK(H >= 1 && W >= 1, "fdn::max_pool3x3s2: empty image");
  TORCH_CHECK(H * W < (int64_t(1) << 31), "fdn::max_pool3x3s2: image plane over 2^31 pixels");
  const int64_t Ho = pooled_size(H), Wo = pooled_size(W);
  auto out = at::empty({N, C, Ho, Wo}, input.options());
  auto indices = at::empty({N, C, Ho, Wo}, input.options().dtype(at::kLong));
  AT_DISPATCH_FLOATING_TYPES(input.scalar_type(), "fdn::max_pool3x3s2", [&] {
    using T = scalar_t;
    const T* src = input.data_ptr<T>();
    T* dst = out.data_ptr<T>();
    int64_t* idx = indices.data_ptr<int64_t>();
    at::parallel_for(0, N * C, 1, [&](int64_t begin, int64_t end) {
      std::vector<int32_t> at_(Wo);
      for (int64_t plane = begin; plane < end; ++plane) {
        const T* x = src + plane * H * W;
        for (int64_t i = 0; i < Ho; ++i) {
          const int64_t r0 = std::max<int64_t>(2 * i - 1, 0), r1 = std::min<int64_t>(2 * i + 1, H - 1);
          T* best = dst + (plane * Ho + i) * Wo;
          for (int64_t j = 0; j < Wo; ++j) {
            best[j] = -std::numeric_limits<T>::infinity();
            at_[j] = static_cast<int32_t>(r0 * W + std::max<int64_t>(2 * j - 1, 0));  // torch's, all -inf
          }
          // the window in row-major order: row, then column offset -1, 0, 1 (torch's order)
          for (int64_t r = r0; r <= r1; ++r) {
            for (int64_t dc = -1; dc <= 1; ++dc) {
              const int64_t j_lo = dc < 0 ? 1 : 0;  // column 2j + dc inside [0, W)
              const int64_t j_hi = W - 1 - dc < 0 ? 0 : std::min<int64_t>(Wo, (W - 1 - dc) / 2 + 1);
              take_tap<T>(x + r * W, best, at_.data(), static_cast<int32_t>(r * W), dc, j_lo, j_hi);
            }
          }
          int64_t* k = idx + (plane * Ho + i) * Wo;
          for (int64_t j = 0; j < Wo; ++j) k[j] = at_[j];
        }
      }
    });
  });
  return {out, indices};
}

at::Tensor max_pool3x3s2_backward(const at::Tensor& grad_in, const at::Tensor& indices_in, int64_t H, int64_t W) {
  const auto grad = grad_in.contiguous();
  const auto indices = indices_in.contiguous();
  TORCH_CHECK(grad.dim() == 4 && indices.sizes() == grad.sizes() && indices.scalar_type() == at::kLong,
              "fdn::max_pool3x3s2_backward: grad and int64 indices of one shape");
  const int64_t N = grad.size(0), C = grad.size(1), Ho = grad.size(2), Wo = grad.size(3);
  TORCH_CHECK(Ho == pooled_size(H) && Wo == pooled_size(W), "fdn::max_pool3x3s2_backward: size mismatch");
  auto grad_input = at::zeros({N, C, H, W}, grad.options());
  AT_DISPATCH_FLOATING_TYPES(grad.scalar_type(), "fdn::max_pool3x3s2_backward", [&] {
    using T = scalar_t;
    const T* g = grad.data_ptr<T>();
    const int64_t* k = indices.data_ptr<int64_t>();
    T* gi = grad_input.data_ptr<T>();
    at::parallel_for(0, N * C, 1, [&](int64_t begin, int64_t end) {
      for (int64_t plane = begin; plane < end; ++plane) {
        const T* gp = g + plane * Ho * Wo;
        const int64_t* kp = k + plane * Ho * Wo;
        T* out = gi + plane * H * W;
        for (int64_t o = 0; o < Ho * Wo; ++o) out[kp[o]] += gp[o];
      }
    });
  });
  return grad_input;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(fdn, m) {
  m.def("max_pool3x3s2(Tensor input) -> (Tensor, Tensor)");
  m.def("max_pool3x3s2_backward(Tensor grad, Tensor indices, int height, int width) -> Tensor");
}

TORCH_LIBRARY_IMPL(fdn, CPU, m) {
  m.impl("max_pool3x3s2", &max_pool3x3s2);
  m.impl("max_pool3x3s2_backward", &max_pool3x3s2_backward);
}
