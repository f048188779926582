// Bilinear im2col of a modulated deformable convolution (DCNv2) on the CPU,
// forward and backward. fdn/nn/deform.py owns the semantics (torchvision's
// deform_conv2d) and does the GEMM with torch; this file only gathers.
//
// Layouts (all contiguous):
//   input   [B, H, W, C]        channels last, so one tap reads C contiguous values
//   offset  [B, 2*G*K, Ho, Wo]  (dy, dx) per tap, torchvision order, opmath type
//   mask    [B, G*K, Ho, Wo]    modulation, opmath type
//   columns [B, Ho, Wo, K, C]   row (b, i, j) is the GEMM row of output pixel (i, j)
// opmath is float for float/bfloat16 inputs and double for double inputs:
// sampling positions never drop to bfloat16 (a 256-pixel row would lose the
// sub-pixel part).
//
// Tap k = a*kw + b of output pixel (i, j), offset group g, samples
//   y = i*sh - ph + a*dh + dy,  x = j*sw - pw + b*dw + dx,
// bilinearly, each of the four corners contributing only when inside the image
// (torchvision's bilinear_interpolate, and grid_sample's zeros padding).
//
// The backward scatters into one private float/double buffer per thread (no
// atomics, deterministic for a fixed thread count) and sums them at the end.

#include <ATen/ATen.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

namespace {

// Element access in the accumulation type. bfloat16 goes through its bits
// (shift; round-to-nearest-even on store) so the channel loops vectorise.
template <typename scalar_t>
struct Elem {
  using storage_t = scalar_t;
  static inline at::opmath_type<scalar_t> load(storage_t v) { return v; }
  static inline storage_t store(at::opmath_type<scalar_t> v) { return v; }
};

template <>
struct Elem<at::BFloat16> {
  using storage_t = uint16_t;
  static inline float load(uint16_t v) {
    const uint32_t bits = static_cast<uint32_t>(v) << 16;
    float f;
    std::memcpy(&f, &bits, sizeof(f));
    return f;
  }
  static inline uint16_t store(float f) {
    uint32_t bits;
    std::memcpy(&bits, &f, sizeof(bits));
    const uint32_t rounded = (bits + 0x7FFFu + ((bits >> 16) & 1u)) >> 16;
    return std::isnan(f) ? uint16_t(0x7FC0) : static_cast<uint16_t>(rounded);
  }
};

constexpr int64_t kMaxChannels = 256;  // channel block of the backward's gradient row

struct Geometry {
  int64_t B, H, W, C, Ho, Wo, kh, kw, sh, sw, ph, pw, dh, dw, G;
  int64_t K() const { return kh * kw; }
  int64_t Cg() const { return C / G; }
};

// Corner weights (mask folded in) and clamped pixel indices of one sample.
template <typename acc_t>
struct Corners {
  acc_t w[4];       // bilinear weight x mask, 0 for a corner outside the image
  int64_t idx[4];   // pixel index y*W + x (clamped, safe to read)
  bool valid[4];
  acc_t ly, lx;
  bool any;         // false: the sample is a full pixel outside (value and gradients 0)
};

template <typename acc_t>
inline Corners<acc_t> corners(acc_t y, acc_t x, acc_t m, int64_t H, int64_t W) {
  Corners<acc_t> c;
  c.any = (y > acc_t(-1)) && (y < acc_t(H)) && (x > acc_t(-1)) && (x < acc_t(W));
  if (!c.any) return c;
  const acc_t yf = std::floor(y), xf = std::floor(x);
  const int64_t y0 = static_cast<int64_t>(yf), x0 = static_cast<int64_t>(xf);
  c.ly = y - yf;
  c.lx = x - xf;
  const acc_t hy = acc_t(1) - c.ly, hx = acc_t(1) - c.lx;
  const acc_t bw[4] = {hy * hx, hy * c.lx, c.ly * hx, c.ly * c.lx};
  for (int n = 0; n < 4; ++n) {
    const int64_t yy = y0 + (n >> 1), xx = x0 + (n & 1);
    c.valid[n] = yy >= 0 && yy < H && xx >= 0 && xx < W;
    c.w[n] = c.valid[n] ? bw[n] * m : acc_t(0);
    const int64_t yc = yy < 0 ? 0 : (yy >= H ? H - 1 : yy);
    const int64_t xc = xx < 0 ? 0 : (xx >= W ? W - 1 : xx);
    c.idx[n] = yc * W + xc;
  }
  return c;
}

Geometry geometry(const at::Tensor& input, const at::Tensor& offset, int64_t kh, int64_t kw, int64_t sh,
                  int64_t sw, int64_t ph, int64_t pw, int64_t dh, int64_t dw) {
  TORCH_CHECK(input.dim() == 4 && offset.dim() == 4, "fdn::deform_im2col: input and offset must be 4-D");
  Geometry g{input.size(0), input.size(1), input.size(2), input.size(3), offset.size(2), offset.size(3),
             kh, kw, sh, sw, ph, pw, dh, dw, 0};
  TORCH_CHECK(offset.size(1) % (2 * g.K()) == 0, "fdn::deform_im2col: offset channels not 2*G*K");
  g.G = offset.size(1) / (2 * g.K());
  TORCH_CHECK(g.G > 0 && g.C % g.G == 0, "fdn::deform_im2col: offset groups must divide the channels");
  return g;
}

template <typename scalar_t, typename acc_t>
void im2col_kernel(const Geometry& g, const typename Elem<scalar_t>::storage_t* in, const acc_t* off,
                   const acc_t* msk, typename Elem<scalar_t>::storage_t* cols) {
  using E = Elem<scalar_t>;
  using st = typename E::storage_t;
  const int64_t K = g.K(), Cg = g.Cg(), L = g.Ho * g.Wo, HW = g.H * g.W;
  const int64_t grain = std::max<int64_t>(1, 4096 / std::max<int64_t>(1, K * g.C));
  at::parallel_for(0, g.B * L, grain, [&](int64_t begin, int64_t end) {
    for (int64_t p = begin; p < end; ++p) {
      const int64_t b = p / L, l = p % L, i = l / g.Wo, j = l % g.Wo;
      const st* img = in + b * HW * g.C;
      st* row = cols + p * K * g.C;
      for (int64_t grp = 0; grp < g.G; ++grp) {
        for (int64_t k = 0; k < K; ++k) {
          const int64_t a = k / g.kw, bb = k % g.kw;
          const acc_t dy = off[((b * 2 * g.G * K) + grp * 2 * K + 2 * k) * L + l];
          const acc_t dx = off[((b * 2 * g.G * K) + grp * 2 * K + 2 * k + 1) * L + l];
          const acc_t m = msk[((b * g.G * K) + grp * K + k) * L + l];
          const acc_t y = acc_t(i * g.sh - g.ph + a * g.dh) + dy;
          const acc_t x = acc_t(j * g.sw - g.pw + bb * g.dw) + dx;
          st* __restrict__ dst = row + k * g.C + grp * Cg;
          const auto c = corners<acc_t>(y, x, m, g.H, g.W);
          if (!c.any) {
            for (int64_t ch = 0; ch < Cg; ++ch) dst[ch] = E::store(acc_t(0));
            continue;
          }
          const st* __restrict__ p0 = img + c.idx[0] * g.C + grp * Cg;
          const st* __restrict__ p1 = img + c.idx[1] * g.C + grp * Cg;
          const st* __restrict__ p2 = img + c.idx[2] * g.C + grp * Cg;
          const st* __restrict__ p3 = img + c.idx[3] * g.C + grp * Cg;
          const acc_t w0 = c.w[0], w1 = c.w[1], w2 = c.w[2], w3 = c.w[3];
#pragma omp simd
          for (int64_t ch = 0; ch < Cg; ++ch) {
            dst[ch] = E::store(w0 * E::load(p0[ch]) + w1 * E::load(p1[ch]) + w2 * E::load(p2[ch]) +
                               w3 * E::load(p3[ch]));
          }
        }
      }
    }
  });
}

template <typename scalar_t, typename acc_t>
void im2col_backward_kernel(const Geometry& g, const typename Elem<scalar_t>::storage_t* gcols,
                            const typename Elem<scalar_t>::storage_t* in, const acc_t* off, const acc_t* msk,
                            acc_t* gin_buffers, int64_t n_buffers, acc_t* goff, acc_t* gmsk) {
  using E = Elem<scalar_t>;
  using st = typename E::storage_t;
  const int64_t K = g.K(), Cg = g.Cg(), L = g.Ho * g.Wo, HW = g.H * g.W;
  const int64_t image_size = g.B * HW * g.C;
  const int64_t grain = std::max<int64_t>(1, 4096 / std::max<int64_t>(1, K * g.C));
  at::parallel_for(0, g.B * L, grain, [&](int64_t begin, int64_t end) {
    const int64_t tid = std::min<int64_t>(at::get_thread_num(), n_buffers - 1);
    acc_t* gin = gin_buffers + tid * image_size;
    for (int64_t p = begin; p < end; ++p) {
      const int64_t b = p / L, l = p % L, i = l / g.Wo, j = l % g.Wo;
      const st* img = in + b * HW * g.C;
      acc_t* gimg = gin + b * HW * g.C;
      const st* grow = gcols + p * K * g.C;
      for (int64_t grp = 0; grp < g.G; ++grp) {
        for (int64_t k = 0; k < K; ++k) {
          const int64_t a = k / g.kw, bb = k % g.kw;
          const int64_t oy = ((b * 2 * g.G * K) + grp * 2 * K + 2 * k) * L + l, ox = oy + L;
          const int64_t om = ((b * g.G * K) + grp * K + k) * L + l;
          const acc_t m = msk[om];
          const acc_t y = acc_t(i * g.sh - g.ph + a * g.dh) + off[oy];
          const acc_t x = acc_t(j * g.sw - g.pw + bb * g.dw) + off[ox];
          const auto c = corners<acc_t>(y, x, m, g.H, g.W);
          if (!c.any) {
            goff[oy] = goff[ox] = gmsk[om] = acc_t(0);
            continue;
          }
          // The gradient row in the accumulation type once, reused by the 4 corners.
          acc_t gc[kMaxChannels];
          const st* src = grow + k * g.C + grp * Cg;
          // s[n] = <grad column, corner n's pixel>: the derivative of the sample
          // with respect to its bilinear weight n (before the mask).
          acc_t s[4] = {0, 0, 0, 0};
          for (int64_t c0 = 0; c0 < Cg; c0 += kMaxChannels) {
            const int64_t nc = std::min<int64_t>(kMaxChannels, Cg - c0);
#pragma omp simd
            for (int64_t ch = 0; ch < nc; ++ch) gc[ch] = E::load(src[c0 + ch]);
            for (int n = 0; n < 4; ++n) {
              if (!c.valid[n]) continue;
              const st* __restrict__ px = img + c.idx[n] * g.C + grp * Cg + c0;
              acc_t* __restrict__ gpx = gimg + c.idx[n] * g.C + grp * Cg + c0;
              const acc_t w = c.w[n];
              acc_t acc = 0;
#pragma omp simd reduction(+ : acc)
              for (int64_t ch = 0; ch < nc; ++ch) {
                acc += gc[ch] * E::load(px[ch]);
                gpx[ch] += w * gc[ch];
              }
              s[n] += acc;
            }
          }
          const acc_t ly = c.ly, lx = c.lx, hy = acc_t(1) - ly, hx = acc_t(1) - lx;
          gmsk[om] = hy * hx * s[0] + hy * lx * s[1] + ly * hx * s[2] + ly * lx * s[3];
          goff[oy] = m * (-hx * s[0] - lx * s[1] + hx * s[2] + lx * s[3]);
          goff[ox] = m * (-hy * s[0] + hy * s[1] - ly * s[2] + ly * s[3]);
        }
      }
    }
  });
}

void check_args(const at::Tensor& input, const at::Tensor& offset, const at::Tensor& mask) {
  TORCH_CHECK(input.device().is_cpu(), "fdn::deform_im2col: CPU tensors only");
  TORCH_CHECK(input.is_contiguous() && offset.is_contiguous() && mask.is_contiguous(),
              "fdn::deform_im2col: input, offset and mask must be contiguous");
  const auto acc = input.scalar_type() == at::kDouble ? at::kDouble : at::kFloat;
  TORCH_CHECK(offset.scalar_type() == acc && mask.scalar_type() == acc,
              "fdn::deform_im2col: offset and mask must be ", acc, " for a ", input.scalar_type(), " input");
}

at::Tensor deform_im2col(const at::Tensor& input, const at::Tensor& offset, const at::Tensor& mask, int64_t kh,
                         int64_t kw, int64_t sh, int64_t sw, int64_t ph, int64_t pw, int64_t dh, int64_t dw) {
  check_args(input, offset, mask);
  const Geometry g = geometry(input, offset, kh, kw, sh, sw, ph, pw, dh, dw);
  auto cols = at::empty({g.B, g.Ho, g.Wo, g.K(), g.C}, input.options());
  AT_DISPATCH_FLOATING_TYPES_AND(at::kBFloat16, input.scalar_type(), "fdn_deform_im2col", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    using st = typename Elem<scalar_t>::storage_t;
    im2col_kernel<scalar_t, acc_t>(g, reinterpret_cast<const st*>(input.const_data_ptr<scalar_t>()),
                                   offset.const_data_ptr<acc_t>(), mask.const_data_ptr<acc_t>(),
                                   reinterpret_cast<st*>(cols.mutable_data_ptr<scalar_t>()));
  });
  return cols;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> deform_im2col_backward(
    const at::Tensor& grad_cols, const at::Tensor& input, const at::Tensor& offset, const at::Tensor& mask,
    int64_t kh, int64_t kw, int64_t sh, int64_t sw, int64_t ph, int64_t pw, int64_t dh, int64_t dw) {
  check_args(input, offset, mask);
  const Geometry g = geometry(input, offset, kh, kw, sh, sw, ph, pw, dh, dw);
  auto gcols = grad_cols.to(input.scalar_type()).contiguous();
  TORCH_CHECK(gcols.numel() == g.B * g.Ho * g.Wo * g.K() * g.C, "fdn::deform_im2col_backward: grad shape");
  const int64_t n_buffers = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), g.B * g.Ho * g.Wo));
  auto acc_options = offset.options();
  auto gin_buffers = at::zeros({n_buffers, g.B, g.H, g.W, g.C}, acc_options);
  auto goff = at::empty_like(offset);
  auto gmsk = at::empty_like(mask);
  AT_DISPATCH_FLOATING_TYPES_AND(at::kBFloat16, input.scalar_type(), "fdn_deform_im2col_backward", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    using st = typename Elem<scalar_t>::storage_t;
    im2col_backward_kernel<scalar_t, acc_t>(g, reinterpret_cast<const st*>(gcols.const_data_ptr<scalar_t>()),
                                            reinterpret_cast<const st*>(input.const_data_ptr<scalar_t>()),
                                            offset.const_data_ptr<acc_t>(), mask.const_data_ptr<acc_t>(),
                                            gin_buffers.mutable_data_ptr<acc_t>(), n_buffers,
                                            goff.mutable_data_ptr<acc_t>(), gmsk.mutable_data_ptr<acc_t>());
  });
  auto gin = n_buffers == 1 ? gin_buffers[0] : gin_buffers.sum(0);
  return {gin.to(input.scalar_type()), goff, gmsk};
}

}  // namespace

TORCH_LIBRARY(fdn, m) {
  m.def("deform_im2col(Tensor input, Tensor offset, Tensor mask, int kh, int kw, int sh, int sw, int ph, int pw, "
        "int dh, int dw) -> Tensor");
  m.def("deform_im2col_backward(Tensor grad_cols, Tensor input, Tensor offset, Tensor mask, int kh, int kw, "
        "int sh, int sw, int ph, int pw, int dh, int dw) -> (Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(fdn, CPU, m) {
  m.impl("deform_im2col", &deform_im2col);
  m.impl("deform_im2col_backward", &deform_im2col_backward);
}
