// The per-pixel photometric error of FisheyeDistanceNet's Eq. (8), fused, and its gradient with
// respect to the reconstruction. fdn/objective/losses.py photometric_error (pure torch) is the
// reference: the same formula, which tests/test_photometric_kernel.py compares with this one in
// values and, by gradcheck in float64, in gradients.
//
//   e(p) = alpha / C sum_c clamp((1 - SSIM_c(p)) / 2, 0, 1) + (1 - alpha) / C sum_c |x_c(p) - y_c(p)|
//
// x the target, y the reconstruction (or an unwarped source), [B, C, H, W]; SSIM from the means
// of x, y, x^2, y^2, xy over the 3x3 window of the reflection-padded images (edge pixel not
// repeated, torch's ReflectionPad2d), constants c1, c2. With a mask M [B, 1, H, W] the images are
// zeroed outside it, each window's statistics are means over its valid pixels only (normalised
// convolution) and e(p) is `invalid` (a constant, no gradient) where M(p) is false.
//
// Why it exists: in torch the error is ~30 operations per call (cat, pad, a depthwise convolution,
// the SSIM arithmetic, the masks), each a pass over memory and an autograd node, and the objective
// calls it 16 times per scale (forward and backward sequences, identity errors). Here the forward
// is two passes per channel (horizontal, then vertical 3-tap sums, the SSIM evaluated in the
// second); the backward recomputes the statistics and applies the adjoint of the window sums.
//
// Gradient (for one channel; s = A1 A2 / (B1 B2) with A1 = 2 mx my + c1, A2 = 2 (exy - mx my) + c2,
// B1 = mx^2 + my^2 + c1, B2 = (exx - mx^2) + (eyy - my^2) + c2, D = B1 B2):
//   ds/dmy  = (2 mx (A2 - A1) - 2 s my (B2 - B1)) / D,  ds/dexy = 2 A1 / D,  ds/deyy = -s B1 / D;
// each statistic of window p is a sum over the window's pixels divided by its count n(p), so
// dL/dy(q) = sum over the windows p that hold q (with the reflection's multiplicity) of
//   G_my(p) + 2 y(q) G_eyy(p) + x(q) G_exy(p),   G_k(p) = dL/de(p) (alpha / C) (-1/2) [0 <= (1-s)/2 <= 1] ds/dk / n(p),
// plus the L1 term's -(1 - alpha) / C sign(x - y), all times M(q). The gradient with respect
// to the target is not computed: the objective's targets are images (fdn/objective/losses.py
// uses the torch path when a target requires a gradient).

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cmath>
#include <cstdint>
#include <vector>

namespace {

// Reflection of index i into [0, n) for a padding of one (n >= 2): -1 -> 1, n -> n - 2.
inline int64_t reflect1(int64_t i, int64_t n) { return i < 0 ? -i : (i >= n ? 2 * (n - 1) - i : i); }

// out[j] = v[j-1] + v[j] + v[j+1] with reflection at both ends (the 3-tap window sum of one row).
template <typename T>
inline void window_sum_row(const T* __restrict__ v, T* __restrict__ out, int64_t W) {
  out[0] = v[1] + v[0] + v[1];
  for (int64_t j = 1; j < W - 1; ++j) out[j] = v[j - 1] + v[j] + v[j + 1];
  out[W - 1] = v[W - 2] + v[W - 1] + v[W - 2];
}

// The adjoint of window_sum_row: out[j] = sum of u[p] over the windows p that hold j.
template <typename T>
inline void window_sum_row_adjoint(const T* __restrict__ u, T* __restrict__ out, int64_t W) {
  out[0] = u[0] + u[1];
  for (int64_t j = 1; j < W - 1; ++j) out[j] = u[j - 1] + u[j] + u[j + 1];
  out[W - 1] = u[W - 2] + u[W - 1];
  out[1] += u[0];       // window 0 holds pixel 1 twice (its left tap reflects onto it)
  out[W - 2] += u[W - 1];  // window W-1 holds pixel W-2 twice
}

// One image [C, H, W] of the target x, the reconstruction y and the mask, with the window counts
// of the mask and a ring of three rows of row-window sums per channel: the vertical sums of row r
// read rows r-1, r, r+1 (reflected), so three rows (45 W values) are all the scratch that stays
// hot in cache, not five planes.
template <typename T>
struct Image {
  const T* x;        // target [C, H, W]
  const T* y;        // reconstruction [C, H, W]
  const bool* mask;  // [H, W] or nullptr
  int64_t H, W;
  std::vector<T> inv_count;  // 1 / (valid pixels of the window), 0 for an empty window; 1/9 unmasked
  std::vector<T> ring;       // 3 slots x 5 rows (sums of x, y, x^2, y^2, xy) x W
  std::vector<T> quantities; // 5 rows x W
  int64_t ring_row[3] = {-1, -1, -1};
  int64_t ring_channel = -1;

  Image(const T* x_, const T* y_, const bool* m_, int64_t H_, int64_t W_)
      : x(x_), y(y_), mask(m_), H(H_), W(W_), inv_count(H_ * W_), ring(15 * W_), quantities(5 * W_) {
    if (mask == nullptr) {
      std::fill(inv_count.begin(), inv_count.end(), T(1) / T(9));
      return;
    }
    std::vector<T> m(W), hm(H * W);
    for (int64_t r = 0; r < H; ++r) {
      for (int64_t j = 0; j < W; ++j) m[j] = mask[r * W + j] ? T(1) : T(0);
      window_sum_row(m.data(), hm.data() + r * W, W);
    }
    for (int64_t r = 0; r < H; ++r) {
      const T* up = hm.data() + reflect1(r - 1, H) * W;
      const T* mid = hm.data() + r * W;
      const T* down = hm.data() + reflect1(r + 1, H) * W;
      T* out = inv_count.data() + r * W;
      for (int64_t j = 0; j < W; ++j) {
        const T n = up[j] + mid[j] + down[j];
        out[j] = n > T(0) ? T(1) / n : T(0);
      }
    }
  }

  bool in(int64_t p) const { return mask == nullptr || mask[p]; }

  // The five row-window sums of image row rr of channel c (5 x W), computed once per row.
  const T* sums(int64_t c, int64_t rr) {
    if (c != ring_channel) {
      ring_row[0] = ring_row[1] = ring_row[2] = -1;
      ring_channel = c;
    }
    const int64_t slot = rr % 3;
    T* dst = ring.data() + slot * 5 * W;
    if (ring_row[slot] == rr) return dst;
    const T* __restrict__ xr = x + (c * H + rr) * W;
    const T* __restrict__ yr = y + (c * H + rr) * W;
    T* __restrict__ qx = quantities.data();
    T* __restrict__ qy = qx + W;
    T* __restrict__ qxx = qy + W;
    T* __restrict__ qyy = qxx + W;
    T* __restrict__ qxy = qyy + W;
    for (int64_t j = 0; j < W; ++j) {
      // a selection, not a product: inf or NaN outside the mask must not reach anything
      const bool keep = in(rr * W + j);
      const T a = keep ? xr[j] : T(0);
      const T b = keep ? yr[j] : T(0);
      qx[j] = a;
      qy[j] = b;
      qxx[j] = a * a;
      qyy[j] = b * b;
      qxy[j] = a * b;
    }
    for (int k = 0; k < 5; ++k) window_sum_row(quantities.data() + k * W, dst + k * W, W);
    ring_row[slot] = rr;
    return dst;
  }
};

// SSIM terms of pixel j of an image row from the row-window sums (Image::sums) of the rows above
// (u), at (m) and below (d) it, and the inverse count of its window: the forward and the backward
// evaluate the same window statistics.
template <typename T>
struct Ssim {
  T mx, my, A1, A2, B1, B2, D, s;
};

template <typename T>
inline Ssim<T> window_ssim(const T* __restrict__ u, const T* __restrict__ m, const T* __restrict__ d, int64_t j,
                           int64_t W, T inv, T c1, T c2) {
  Ssim<T> r;
  r.mx = (u[j] + m[j] + d[j]) * inv;
  r.my = (u[W + j] + m[W + j] + d[W + j]) * inv;
  const T exx = (u[2 * W + j] + m[2 * W + j] + d[2 * W + j]) * inv;
  const T eyy = (u[3 * W + j] + m[3 * W + j] + d[3 * W + j]) * inv;
  const T exy = (u[4 * W + j] + m[4 * W + j] + d[4 * W + j]) * inv;
  r.A1 = T(2) * r.mx * r.my + c1;
  r.A2 = T(2) * (exy - r.mx * r.my) + c2;
  r.B1 = r.mx * r.mx + r.my * r.my + c1;
  r.B2 = (exx - r.mx * r.mx) + (eyy - r.my * r.my) + c2;
  r.D = r.B1 * r.B2;
  r.s = (r.A1 * r.A2) / r.D;
  return r;
}

void check_inputs(const at::Tensor& target, const at::Tensor& prediction, const c10::optional<at::Tensor>& valid) {
  TORCH_CHECK(target.device().is_cpu() && prediction.device().is_cpu(), "fdn::photometric_error: CPU tensors only");
  TORCH_CHECK(target.dim() == 4 && target.sizes() == prediction.sizes(),
              "fdn::photometric_error: target and prediction must be [B, C, H, W] of one shape");
  TORCH_CHECK(target.scalar_type() == prediction.scalar_type(), "fdn::photometric_error: dtypes differ");
  TORCH_CHECK(target.size(2) >= 2 && target.size(3) >= 2, "fdn::photometric_error: image smaller than 2x2");
  if (valid.has_value()) {
    const auto& v = *valid;
    TORCH_CHECK(v.scalar_type() == at::kBool && v.dim() == 4 && v.size(0) == target.size(0) && v.size(1) == 1 &&
                    v.size(2) == target.size(2) && v.size(3) == target.size(3),
                "fdn::photometric_error: valid must be a bool [B, 1, H, W] mask");
  }
}

c10::optional<at::Tensor> contiguous_mask(const c10::optional<at::Tensor>& valid) {
  return valid.has_value() ? c10::optional<at::Tensor>(valid->contiguous()) : c10::nullopt;
}

at::Tensor photometric_error(const at::Tensor& target_in, const at::Tensor& prediction_in,
                             const c10::optional<at::Tensor>& valid_in, double alpha, double c1, double c2,
                             double invalid) {
  check_inputs(target_in, prediction_in, valid_in);
  const auto target = target_in.contiguous();
  const auto prediction = prediction_in.contiguous();
  const auto valid = contiguous_mask(valid_in);
  const int64_t B = target.size(0), C = target.size(1), H = target.size(2), W = target.size(3), HW = H * W;
  auto error = at::empty({B, 1, H, W}, target.options());
  AT_DISPATCH_FLOATING_TYPES(target.scalar_type(), "fdn::photometric_error", [&] {
    using T = scalar_t;
    const T* xs = target.data_ptr<T>();
    const T* ys = prediction.data_ptr<T>();
    const bool* ms = valid.has_value() ? valid->data_ptr<bool>() : nullptr;
    T* out = error.data_ptr<T>();
    const T a = T(alpha), k1 = T(c1), k2 = T(c2), per_channel = T(1) / T(C);
    at::parallel_for(0, B, 1, [&](int64_t begin, int64_t end) {
      for (int64_t b = begin; b < end; ++b) {
        Image<T> im(xs + b * C * HW, ys + b * C * HW, ms == nullptr ? nullptr : ms + b * HW, H, W);
        std::vector<T> dssim(HW, T(0)), l1(HW, T(0));
        for (int64_t c = 0; c < C; ++c) {
          for (int64_t r = 0; r < H; ++r) {
            const T* __restrict__ u = im.sums(c, reflect1(r - 1, H));
            const T* __restrict__ m = im.sums(c, r);
            const T* __restrict__ d = im.sums(c, reflect1(r + 1, H));
            const T* __restrict__ inv = im.inv_count.data() + r * W;
            const T* __restrict__ xr = im.x + (c * H + r) * W;
            const T* __restrict__ yr = im.y + (c * H + r) * W;
            T* __restrict__ ds = dssim.data() + r * W;
            T* __restrict__ l = l1.data() + r * W;
            const bool* mr = ms == nullptr ? nullptr : im.mask + r * W;
            for (int64_t j = 0; j < W; ++j) {
              const auto st = window_ssim<T>(u, m, d, j, W, inv[j], k1, k2);
              T v = (T(1) - st.s) / T(2);
              v = v < T(0) ? T(0) : (v > T(1) ? T(1) : v);
              const bool keep = mr == nullptr || mr[j];
              const T xv = keep ? xr[j] : T(0), yv = keep ? yr[j] : T(0);
              ds[j] += v;
              l[j] += std::abs(xv - yv);
            }
          }
        }
        T* o = out + b * HW;
        for (int64_t p = 0; p < HW; ++p) {
          const T e = a * (dssim[p] * per_channel) + (T(1) - a) * (l1[p] * per_channel);
          o[p] = im.in(p) ? e : T(invalid);
        }
      }
    });
  });
  return error;
}

at::Tensor photometric_error_backward(const at::Tensor& grad_in, const at::Tensor& target_in,
                                      const at::Tensor& prediction_in, const c10::optional<at::Tensor>& valid_in,
                                      double alpha, double c1, double c2) {
  check_inputs(target_in, prediction_in, valid_in);
  const auto target = target_in.contiguous();
  const auto prediction = prediction_in.contiguous();
  const auto grad = grad_in.contiguous();
  const auto valid = contiguous_mask(valid_in);
  const int64_t B = target.size(0), C = target.size(1), H = target.size(2), W = target.size(3), HW = H * W;
  TORCH_CHECK(grad.dim() == 4 && grad.size(0) == B && grad.size(1) == 1 && grad.size(2) == H && grad.size(3) == W,
              "fdn::photometric_error_backward: grad must be [B, 1, H, W]");
  TORCH_CHECK(grad.scalar_type() == target.scalar_type(), "fdn::photometric_error_backward: grad dtype differs");
  auto grad_prediction = at::empty_like(prediction);
  AT_DISPATCH_FLOATING_TYPES(target.scalar_type(), "fdn::photometric_error_backward", [&] {
    using T = scalar_t;
    const T* xs = target.data_ptr<T>();
    const T* ys = prediction.data_ptr<T>();
    const T* gs = grad.data_ptr<T>();
    const bool* ms = valid.has_value() ? valid->data_ptr<bool>() : nullptr;
    T* out = grad_prediction.data_ptr<T>();
    const T a = T(alpha), k1 = T(c1), k2 = T(c2), per_channel = T(1) / T(C);
    const T ssim_scale = -a * per_channel / T(2), l1_scale = (T(1) - a) * per_channel;
    at::parallel_for(0, B, 1, [&](int64_t begin, int64_t end) {
      for (int64_t b = begin; b < end; ++b) {
        Image<T> im(xs + b * C * HW, ys + b * C * HW, ms == nullptr ? nullptr : ms + b * HW, H, W);
        // dL/de where e has a gradient: nothing flows from the constant outside the mask
        std::vector<T> ge(HW);
        for (int64_t p = 0; p < HW; ++p) ge[p] = im.in(p) ? gs[b * HW + p] : T(0);
        // G: dL/d(window sum) of my, eyy, exy for one row; V: a ring of three rows of their
        // vertical adjoint (row q is complete once G row q + 1 has been scattered)
        std::vector<T> G(3 * W), V(9 * W), adj(3 * W);
        for (int64_t c = 0; c < C; ++c) {
          const T* xc = im.x + c * HW;
          const T* yc = im.y + c * HW;
          T* oc = out + (b * C + c) * HW;
          auto vrow = [&](int64_t q) { return V.data() + (q % 3) * 3 * W; };
          auto finish = [&](int64_t q) {  // adjoint of the row sums, then the chain rule for row q
            T* vq = vrow(q);
            for (int k = 0; k < 3; ++k) window_sum_row_adjoint(vq + k * W, adj.data() + k * W, W);
            const T* __restrict__ a_my = adj.data();
            const T* __restrict__ a_eyy = a_my + W;
            const T* __restrict__ a_exy = a_eyy + W;
            const T* __restrict__ xr = xc + q * W;
            const T* __restrict__ yr = yc + q * W;
            const T* __restrict__ gr = ge.data() + q * W;
            const bool* mr = ms == nullptr ? nullptr : im.mask + q * W;
            T* __restrict__ o = oc + q * W;
            for (int64_t j = 0; j < W; ++j) {
              const bool keep = mr == nullptr || mr[j];
              const T xv = keep ? xr[j] : T(0), yv = keep ? yr[j] : T(0);
              const T diff = xv - yv;
              const T sign = diff > T(0) ? T(1) : (diff < T(0) ? T(-1) : T(0));
              const T g = a_my[j] + T(2) * yv * a_eyy[j] + xv * a_exy[j] - l1_scale * gr[j] * sign;
              o[j] = keep ? g : T(0);
            }
          };
          std::fill(vrow(0), vrow(0) + 3 * W, T(0));
          std::fill(vrow(1), vrow(1) + 3 * W, T(0));
          for (int64_t r = 0; r < H; ++r) {
            if (r >= 1 && r + 1 < H) std::fill(vrow(r + 1), vrow(r + 1) + 3 * W, T(0));
            const T* __restrict__ u = im.sums(c, reflect1(r - 1, H));
            const T* __restrict__ m = im.sums(c, r);
            const T* __restrict__ d = im.sums(c, reflect1(r + 1, H));
            const T* __restrict__ inv = im.inv_count.data() + r * W;
            const T* __restrict__ gr = ge.data() + r * W;
            T* __restrict__ g_my = G.data();
            T* __restrict__ g_eyy = g_my + W;
            T* __restrict__ g_exy = g_eyy + W;
            for (int64_t j = 0; j < W; ++j) {
              const auto st = window_ssim<T>(u, m, d, j, W, inv[j], k1, k2);
              const T v = (T(1) - st.s) / T(2);
              const bool inside = v >= T(0) && v <= T(1);  // torch's clamp passes the gradient at the bounds
              const T coef = inside ? gr[j] * ssim_scale * inv[j] / st.D : T(0);
              g_my[j] = coef * (T(2) * st.mx * (st.A2 - st.A1) - T(2) * st.s * st.my * (st.B2 - st.B1));
              g_eyy[j] = coef * (-st.s * st.B1);
              g_exy[j] = coef * (T(2) * st.A1);
            }
            // window row r holds image rows r-1, r, r+1 (reflected): scatter its gradient to them
            for (int64_t q : {reflect1(r - 1, H), r, reflect1(r + 1, H)}) {
              T* __restrict__ vq = vrow(q);
              const T* __restrict__ src = G.data();
              for (int64_t j = 0; j < 3 * W; ++j) vq[j] += src[j];
            }
            if (r >= 1) finish(r - 1);
          }
          finish(H - 1);
        }
      }
    });
  });
  return grad_prediction;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(fdn, m) {
  m.def("photometric_error(Tensor target, Tensor prediction, Tensor? valid, float alpha, float c1, float c2, "
        "float invalid) -> Tensor");
  m.def("photometric_error_backward(Tensor grad, Tensor target, Tensor prediction, Tensor? valid, float alpha, "
        "float c1, float c2) -> Tensor");
}

TORCH_LIBRARY_IMPL(fdn, CPU, m) {
  m.impl("photometric_error", &photometric_error);
  m.impl("photometric_error_backward", &photometric_error_backward);
}
