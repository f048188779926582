// Bilinear im2col of a modulated deformable convolution (DCNv2) on the CPU,
// forward and backward, and the forward fused with its GEMM. fdn/nn/deform.py owns
// the semantics (torchvision's deform_conv2d).
//
// Layouts:
//   input   [B, H, W, C]        contiguous, channels last, so one tap reads C contiguous values
//   offset  [B, 2*G*K, Ho, Wo]  (dy, dx) per tap, torchvision order, opmath type, any strides
//                               (the offset branch's channels-last output is read in place)
//   mask    [B, G*K, Ho, Wo]    modulation, opmath type, any strides
//   columns [B, Ho, Wo, K, C]   row (b, i, j) is the GEMM row of output pixel (i, j)
//
// deform_conv2d_forward does the im2col a tile of output pixels at a time and multiplies
// each tile with the weight while it is still in the core's cache (at::mm on the tile),
// instead of writing every column to memory and reading it back in one large GEMM: with
// few channels the columns are 9x the input and the GEMM is too thin to hide their traffic.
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
// deform_im2col (the columns alone) is the untiled gather the tests compare the tiles with.

#include <ATen/ATen.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <ATen/core/LegacyTypeDispatch.h>
#include <c10/core/impl/LocalDispatchKeySet.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <optional>
#include <tuple>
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
  if (y0 >= 0 && y0 + 1 < H && x0 >= 0 && x0 + 1 < W) {  // all four corners inside: most samples
    const int64_t i0 = y0 * W + x0;
    const int64_t idx[4] = {i0, i0 + 1, i0 + W, i0 + W + 1};
    for (int n = 0; n < 4; ++n) {
      c.valid[n] = true;
      c.w[n] = bw[n] * m;
      c.idx[n] = idx[n];
    }
    return c;
  }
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

// Row and column of tap k = a*kw + b relative to output pixel (i, j)'s (i*sh, j*sw):
// a*dh - ph and b*dw - pw (tables, so the tap loops divide nothing).
std::vector<int64_t> tap_rows(const Geometry& g) {
  std::vector<int64_t> t(g.K());
  for (int64_t k = 0; k < g.K(); ++k) t[k] = (k / g.kw) * g.dh - g.ph;
  return t;
}

std::vector<int64_t> tap_columns(const Geometry& g) {
  std::vector<int64_t> t(g.K());
  for (int64_t k = 0; k < g.K(); ++k) t[k] = (k % g.kw) * g.dw - g.pw;
  return t;
}

// A [B, channels, Ho, Wo] tensor of the opmath type read through its strides.
template <typename acc_t>
struct Planes {
  const acc_t* data;
  int64_t sb, sc, si, sj;
  Planes(const at::Tensor& t)
      : data(t.const_data_ptr<acc_t>()), sb(t.stride(0)), sc(t.stride(1)), si(t.stride(2)), sj(t.stride(3)) {}
  // Start of output pixel (b, i, j); channel c is at [pixel(b, i, j) + c * sc].
  inline int64_t pixel(int64_t b, int64_t i, int64_t j) const { return b * sb + i * si + j * sj; }
};

// Columns of the output pixels [begin, end) (flattened b*Ho*Wo + i*Wo + j) into rows of
// `cols` (row 0 = pixel `begin`).
template <typename scalar_t, typename acc_t>
void im2col_rows(const Geometry& g, const typename Elem<scalar_t>::storage_t* in, const Planes<acc_t>& off,
                 const Planes<acc_t>& msk, int64_t begin, int64_t end, typename Elem<scalar_t>::storage_t* cols) {
  using E = Elem<scalar_t>;
  using st = typename E::storage_t;
  const int64_t K = g.K(), Cg = g.Cg(), L = g.Ho * g.Wo, HW = g.H * g.W;
  const std::vector<int64_t> tap_y = tap_rows(g), tap_x = tap_columns(g);
  for (int64_t p = begin; p < end; ++p) {
    const int64_t b = p / L, l = p % L, i = l / g.Wo, j = l % g.Wo;
    const st* img = in + b * HW * g.C;
    st* row = cols + (p - begin) * K * g.C;
    const acc_t* po = off.data + off.pixel(b, i, j);
    const acc_t* pm = msk.data + msk.pixel(b, i, j);
    for (int64_t grp = 0; grp < g.G; ++grp) {
      for (int64_t k = 0; k < K; ++k) {
        const acc_t dy = po[(grp * 2 * K + 2 * k) * off.sc];
        const acc_t dx = po[(grp * 2 * K + 2 * k + 1) * off.sc];
        const acc_t m = pm[(grp * K + k) * msk.sc];
        const acc_t y = acc_t(i * g.sh + tap_y[k]) + dy;
        const acc_t x = acc_t(j * g.sw + tap_x[k]) + dx;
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
}

template <typename scalar_t, typename acc_t>
void im2col_kernel(const Geometry& g, const typename Elem<scalar_t>::storage_t* in, const Planes<acc_t>& off,
                   const Planes<acc_t>& msk, typename Elem<scalar_t>::storage_t* cols) {
  const int64_t grain = std::max<int64_t>(1, 4096 / std::max<int64_t>(1, g.K() * g.C));
  at::parallel_for(0, g.B * g.Ho * g.Wo, grain, [&](int64_t begin, int64_t end) {
    im2col_rows<scalar_t, acc_t>(g, in, off, msk, begin, end, cols + begin * g.K() * g.C);
  });
}

// The backward of im2col_rows for the output pixels [begin, end): the column gradients
// `gcols` (row 0 = pixel `begin`) scattered into `gin` (this thread's [B, H, W, C] buffer),
// and the offset and mask gradients of those pixels.
template <typename scalar_t, typename acc_t>
void scatter_rows(const Geometry& g, const typename Elem<scalar_t>::storage_t* gcols,
                  const typename Elem<scalar_t>::storage_t* in, const Planes<acc_t>& off, const Planes<acc_t>& msk,
                  int64_t begin, int64_t end, acc_t* gin, acc_t* goff, acc_t* gmsk) {
  using E = Elem<scalar_t>;
  using st = typename E::storage_t;
  const int64_t K = g.K(), Cg = g.Cg(), L = g.Ho * g.Wo, HW = g.H * g.W;
  const std::vector<int64_t> tap_y = tap_rows(g), tap_x = tap_columns(g);
  for (int64_t p = begin; p < end; ++p) {
    const int64_t b = p / L, l = p % L, i = l / g.Wo, j = l % g.Wo;
    const st* img = in + b * HW * g.C;
    acc_t* gimg = gin + b * HW * g.C;
    const st* grow = gcols + (p - begin) * K * g.C;
    const acc_t* po = off.data + off.pixel(b, i, j);
    const acc_t* pm = msk.data + msk.pixel(b, i, j);
    for (int64_t grp = 0; grp < g.G; ++grp) {
      for (int64_t k = 0; k < K; ++k) {
        // The gradients are written contiguous ([B, 2*G*K, Ho, Wo] and [B, G*K, Ho, Wo]).
        const int64_t oy = ((b * 2 * g.G * K) + grp * 2 * K + 2 * k) * L + l, ox = oy + L;
        const int64_t om = ((b * g.G * K) + grp * K + k) * L + l;
        const acc_t m = pm[(grp * K + k) * msk.sc];
        const acc_t y = acc_t(i * g.sh + tap_y[k]) + po[(grp * 2 * K + 2 * k) * off.sc];
        const acc_t x = acc_t(j * g.sw + tap_x[k]) + po[(grp * 2 * K + 2 * k + 1) * off.sc];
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
}

void check_args(const at::Tensor& input, const at::Tensor& offset, const at::Tensor& mask) {
  TORCH_CHECK(input.device().is_cpu(), "fdn::deform_im2col: CPU tensors only");
  TORCH_CHECK(input.is_contiguous(), "fdn::deform_im2col: input must be contiguous [B, H, W, C]");
  TORCH_CHECK(offset.dim() == 4 && mask.dim() == 4, "fdn::deform_im2col: offset and mask must be 4-D");
  TORCH_CHECK(offset.size(0) == input.size(0) && mask.size(0) == input.size(0) &&
                  mask.size(1) * 2 == offset.size(1) && mask.size(2) == offset.size(2) &&
                  mask.size(3) == offset.size(3),
              "fdn::deform_im2col: offset [B, 2*G*K, Ho, Wo] and mask [B, G*K, Ho, Wo] disagree");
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
                                   Planes<acc_t>(offset), Planes<acc_t>(mask),
                                   reinterpret_cast<st*>(cols.mutable_data_ptr<scalar_t>()));
  });
  return cols;
}

// out [B, Ho, Wo, C_out] = columns [B*Ho*Wo, K*C] @ matrix^T [K*C, C_out] (+ bias), a tile of
// `tile_rows` output pixels at a time: each thread gathers a tile's columns and multiplies
// them at once (one at::mm on the tile, single-threaded inside the parallel region), so the
// columns are read back from the cache. keep_columns: the tiles are written into, and
// returned as, the full columns [B, Ho, Wo, K, C] that the backward needs; otherwise they
// live in one tile-sized buffer per thread and an empty tensor is returned.
std::tuple<at::Tensor, at::Tensor> deform_conv2d_forward(const at::Tensor& input, const at::Tensor& offset,
                                                         const at::Tensor& mask, const at::Tensor& matrix,
                                                         const std::optional<at::Tensor>& bias, int64_t kh,
                                                         int64_t kw, int64_t sh, int64_t sw, int64_t ph, int64_t pw,
                                                         int64_t dh, int64_t dw, int64_t tile_rows,
                                                         bool keep_columns) {
  check_args(input, offset, mask);
  const Geometry g = geometry(input, offset, kh, kw, sh, sw, ph, pw, dh, dw);
  const int64_t KC = g.K() * g.C, n = g.B * g.Ho * g.Wo;
  TORCH_CHECK(matrix.dim() == 2 && matrix.size(1) == KC && matrix.scalar_type() == input.scalar_type(),
              "fdn::deform_conv2d_forward: matrix must be [C_out, K*C] of the input's dtype");
  TORCH_CHECK(tile_rows >= 1, "fdn::deform_conv2d_forward: tile_rows must be >= 1");
  const int64_t out_ch = matrix.size(0);
  const bool has_bias = bias.has_value() && bias->defined();
  if (has_bias)
    TORCH_CHECK(bias->dim() == 1 && bias->size(0) == out_ch && bias->scalar_type() == input.scalar_type(),
                "fdn::deform_conv2d_forward: bias must be [C_out] of the input's dtype");
  const auto options = input.options();
  auto output = at::empty({g.B, g.Ho, g.Wo, out_ch}, options);
  auto cols = keep_columns ? at::empty({g.B, g.Ho, g.Wo, g.K(), g.C}, options) : at::empty({0}, options);
  const at::Tensor matrix_t = matrix.contiguous().t();  // [K*C, C_out], no copy: the GEMM reads it transposed
  const at::Tensor bias_row = has_bias ? bias->contiguous().view({1, out_ch}) : at::Tensor();
  const int64_t tiles = (n + tile_rows - 1) / tile_rows;
  AT_DISPATCH_FLOATING_TYPES_AND(at::kBFloat16, input.scalar_type(), "fdn_deform_conv2d_forward", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    using st = typename Elem<scalar_t>::storage_t;
    const st* in = reinterpret_cast<const st*>(input.const_data_ptr<scalar_t>());
    st* all_cols = keep_columns ? reinterpret_cast<st*>(cols.mutable_data_ptr<scalar_t>()) : nullptr;
    scalar_t* out = output.mutable_data_ptr<scalar_t>();
    const Planes<acc_t> off(offset), msk(mask);
    at::parallel_for(0, tiles, 1, [&](int64_t t_begin, int64_t t_end) {
      // Straight to the CPU kernels: the worker threads do not inherit the caller's
      // thread-local state (grad mode is on there, and the caller may be under CPU
      // autocast), and the tile GEMM is plain arithmetic in the input's dtype.
      at::AutoDispatchBelowADInplaceOrView below_autograd;
      c10::impl::ExcludeDispatchKeyGuard no_autocast(c10::DispatchKey::AutocastCPU);
      // torch's allocator: uninitialised, and large buffers on huge pages (a std::vector
      // would zero it, a plain new[] would fault in every 4 KiB page on each call).
      const at::Tensor local = at::empty({keep_columns ? 0 : std::min(tile_rows, n) * KC}, options);
      st* local_data = reinterpret_cast<st*>(local.mutable_data_ptr<scalar_t>());
      for (int64_t t = t_begin; t < t_end; ++t) {
        const int64_t p0 = t * tile_rows, rows = std::min(tile_rows, n - p0);
        st* tile = keep_columns ? all_cols + p0 * KC : local_data;
        im2col_rows<scalar_t, acc_t>(g, in, off, msk, p0, p0 + rows, tile);
        const auto a = at::from_blob(tile, {rows, KC}, options);
        auto o = at::from_blob(out + p0 * out_ch, {rows, out_ch}, options);
        if (has_bias) {
          at::addmm_out(o, bias_row, a, matrix_t);
        } else {
          at::mm_out(o, a, matrix_t);
        }
      }
    });
  });
  return {output, cols};
}

// The input-side backward of deform_conv2d_forward: per tile of `tile_rows` output pixels,
// the column gradients grad_rows_tile [rows, C_out] @ matrix [C_out, K*C] (one at::mm in
// the input's dtype, into a tile-sized buffer per thread) scattered at once into the
// image, offset and mask gradients; the full column gradient never exists.
std::tuple<at::Tensor, at::Tensor, at::Tensor> deform_conv2d_backward(
    const at::Tensor& grad_rows, const at::Tensor& input, const at::Tensor& offset, const at::Tensor& mask,
    const at::Tensor& matrix, int64_t kh, int64_t kw, int64_t sh, int64_t sw, int64_t ph, int64_t pw, int64_t dh,
    int64_t dw, int64_t tile_rows) {
  check_args(input, offset, mask);
  const Geometry g = geometry(input, offset, kh, kw, sh, sw, ph, pw, dh, dw);
  const int64_t KC = g.K() * g.C, n = g.B * g.Ho * g.Wo;
  TORCH_CHECK(matrix.dim() == 2 && matrix.size(1) == KC && matrix.scalar_type() == input.scalar_type(),
              "fdn::deform_conv2d_backward: matrix must be [C_out, K*C] of the input's dtype");
  const int64_t out_ch = matrix.size(0);
  TORCH_CHECK(tile_rows >= 1, "fdn::deform_conv2d_backward: tile_rows must be >= 1");
  auto grows = grad_rows.to(input.scalar_type()).contiguous();
  TORCH_CHECK(grows.dim() == 2 && grows.size(0) == n && grows.size(1) == out_ch,
              "fdn::deform_conv2d_backward: grad_rows must be [B*Ho*Wo, C_out]");
  const at::Tensor weights = matrix.contiguous();
  const int64_t tiles = (n + tile_rows - 1) / tile_rows;
  const int64_t n_buffers = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), tiles));
  const auto acc_options = offset.options();
  auto gin_buffers = at::zeros({n_buffers, g.B, g.H, g.W, g.C}, acc_options);
  auto goff = at::empty(offset.sizes(), acc_options);
  auto gmsk = at::empty(mask.sizes(), acc_options);
  const auto options = input.options();
  AT_DISPATCH_FLOATING_TYPES_AND(at::kBFloat16, input.scalar_type(), "fdn_deform_conv2d_backward", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    using st = typename Elem<scalar_t>::storage_t;
    const st* in = reinterpret_cast<const st*>(input.const_data_ptr<scalar_t>());
    const scalar_t* gr = grows.const_data_ptr<scalar_t>();
    acc_t* gin_all = gin_buffers.mutable_data_ptr<acc_t>();
    acc_t* go = goff.mutable_data_ptr<acc_t>();
    acc_t* gm = gmsk.mutable_data_ptr<acc_t>();
    const Planes<acc_t> off(offset), msk(mask);
    const int64_t image_size = g.B * g.H * g.W * g.C;
    at::parallel_for(0, tiles, 1, [&](int64_t t_begin, int64_t t_end) {
      at::AutoDispatchBelowADInplaceOrView below_autograd;  // as in deform_conv2d_forward
      c10::impl::ExcludeDispatchKeyGuard no_autocast(c10::DispatchKey::AutocastCPU);
      const int64_t tid = std::min<int64_t>(at::get_thread_num(), n_buffers - 1);
      const at::Tensor local = at::empty({std::min(tile_rows, n) * KC}, options);  // as in the forward
      st* local_data = reinterpret_cast<st*>(local.mutable_data_ptr<scalar_t>());
      for (int64_t t = t_begin; t < t_end; ++t) {
        const int64_t p0 = t * tile_rows, rows = std::min(tile_rows, n - p0);
        auto tile = at::from_blob(local_data, {rows, KC}, options);
        const auto g_tile = at::from_blob(const_cast<scalar_t*>(gr) + p0 * out_ch, {rows, out_ch}, options);
        at::mm_out(tile, g_tile, weights);
        scatter_rows<scalar_t, acc_t>(g, local_data, in, off, msk, p0, p0 + rows, gin_all + tid * image_size, go,
                                      gm);
      }
    });
  });
  auto gin = n_buffers == 1 ? gin_buffers[0] : gin_buffers.sum(0);
  return {gin.to(input.scalar_type()), goff, gmsk};
}

}  // namespace

TORCH_LIBRARY(fdn, m) {
  m.def("deform_im2col(Tensor input, Tensor offset, Tensor mask, int kh, int kw, int sh, int sw, int ph, int pw, "
        "int dh, int dw) -> Tensor");
  m.def("deform_conv2d_forward(Tensor input, Tensor offset, Tensor mask, Tensor matrix, Tensor? bias, int kh, "
        "int kw, int sh, int sw, int ph, int pw, int dh, int dw, int tile_rows, bool keep_columns) "
        "-> (Tensor, Tensor)");
  m.def("deform_conv2d_backward(Tensor grad_rows, Tensor input, Tensor offset, Tensor mask, Tensor matrix, int kh, "
        "int kw, int sh, int sw, int ph, int pw, int dh, int dw, int tile_rows) -> (Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(fdn, CPU, m) {
  m.impl("deform_im2col", &deform_im2col);
  m.impl("deform_conv2d_forward", &deform_conv2d_forward);
  m.impl("deform_conv2d_backward", &deform_conv2d_backward);
}
