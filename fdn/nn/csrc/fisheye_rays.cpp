// Unit rays and validity of every pixel centre of a WoodScape radial_poly fisheye
// camera (fdn/camera.py FisheyeCamera._pixel_rays_torch is the reference: the same
// algorithm, which the tests compare with this one):
//   rho = |((u - cx), (v - cy) / aspect)|, theta from the radius-uniform lookup
//   table by linear interpolation, two Newton steps on rho(theta) = k1 t + .. + k4 t^4,
//   direction (sin(theta) x / rho, sin(theta) y / rho, cos(theta)),
//   valid = rho <= valid_radius.
// Arithmetic is float64 throughout; only the store rounds to the requested dtype
// (float32 or float64), so a float32 table equals the float64 one rounded.
//
// Why it is written this way (it is the per-camera set-up cost of every camera
// object: 1280x966 = 1.24 M pixels):
// - one row is computed by a loop that g++ vectorises (`omp simd`): the table
//   lookup is a gather, the clamps are min/max, the branches are blends;
// - sin and cos are polynomials on [0, pi/2] (below), not libm's sincos, which
//   is a scalar call per pixel and was most of the time of the earlier kernel;
// - the row is computed into three plane buffers, then interleaved into the
//   [H, W, 3] output in a second, store-only loop;
// - rows are split across threads with at::parallel_for.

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

constexpr double kPi = 3.14159265358979323846;
constexpr double kHalfPi = 1.57079632679489661923;
constexpr double kInf = std::numeric_limits<double>::infinity();

// sin(s) and cos(s) for s in [0, pi/2]: Taylor series to s^21 and s^20, Horner in
// s^2. The first omitted terms are (pi/2)^23 / 23! = 1.3e-18 and (pi/2)^22 / 22! =
// 1.8e-17, below half an ulp of 1, so the error is the Horner round-off: a few
// 1e-16 absolute, the same order as libm's result for the unit vector it feeds.
#pragma omp declare simd notinbranch
inline double sin_poly(double s) {
  const double z = s * s;
  double p = 1.0 / 51090942171709440000.0;  // 1 / 21!
  p = p * z - 1.0 / 121645100408832000.0;    // 1 / 19!
  p = p * z + 1.0 / 355687428096000.0;       // 1 / 17!
  p = p * z - 1.0 / 1307674368000.0;         // 1 / 15!
  p = p * z + 1.0 / 6227020800.0;            // 1 / 13!
  p = p * z - 1.0 / 39916800.0;              // 1 / 11!
  p = p * z + 1.0 / 362880.0;                // 1 / 9!
  p = p * z - 1.0 / 5040.0;                  // 1 / 7!
  p = p * z + 1.0 / 120.0;                   // 1 / 5!
  p = p * z - 1.0 / 6.0;                     // 1 / 3!
  return s + s * z * p;
}

#pragma omp declare simd notinbranch
inline double cos_poly(double s) {
  const double z = s * s;
  double p = 1.0 / 2432902008176640000.0;  // 1 / 20!
  p = p * z - 1.0 / 6402373705728000.0;     // 1 / 18!
  p = p * z + 1.0 / 20922789888000.0;       // 1 / 16!
  p = p * z - 1.0 / 87178291200.0;          // 1 / 14!
  p = p * z + 1.0 / 479001600.0;            // 1 / 12!
  p = p * z - 1.0 / 3628800.0;              // 1 / 10!
  p = p * z + 1.0 / 40320.0;                // 1 / 8!
  p = p * z - 1.0 / 720.0;                  // 1 / 6!
  p = p * z + 1.0 / 24.0;                   // 1 / 4!
  p = p * z - 0.5;                          // 1 / 2!
  return 1.0 + z * p;
}

struct Params {
  double k1, k2, k3, k4, cx, cy, aspect, rho_limit, theta_limit, valid_radius, scale;
  int64_t steps;
};

// Per-thread scratch of one row: the planes of the result and two intermediate rows.
struct RowBuffers {
  explicit RowBuffers(int64_t width) : data(5 * static_cast<size_t>(width)), index(static_cast<size_t>(width)) {}
  std::vector<double> data;    // dx, dy, dz, rho, theta: 5 rows of W
  std::vector<int32_t> index;  // lookup-table cell of each pixel
};

// One image row v into the planes dx, dy, dz [W] and valid [W], in three loops: the
// table lookup is a gather, which g++ does not vectorise for every target (it does
// not use AVX2's gathers on AMD Zen, for one); kept apart, the lookup is a cheap
// scalar loop and the two loops around it (all the arithmetic) are SIMD everywhere.
inline void row_rays(const Params& p, const double* table, int32_t width, int64_t v, RowBuffers& buf, bool* valid) {
  double* dx = buf.data.data();
  double* dy = dx + width;
  double* dz = dy + width;
  double* rho_row = dz + width;
  double* theta_row = rho_row + width;
  int32_t* index = buf.index.data();
  // The pixel index is int32: AVX2 has no int64 -> double conversion, so an int64 u
  // would keep the loops scalar. Everything the loops read is a local value: g++ if-converts selections of values, but
  // not std::min / std::max (they select references, i.e. conditional loads), and would
  // then leave the loop scalar ("control flow in loop").
  const double k1 = p.k1, k2 = p.k2, k3 = p.k3, k4 = p.k4, cx = p.cx, rho_limit = p.rho_limit;
  const double theta_limit = p.theta_limit, valid_radius = p.valid_radius, scale = p.scale;
  const double y = (static_cast<double>(v) - p.cy) / p.aspect;
  const double y2 = y * y;
  const int32_t last = static_cast<int32_t>(p.steps - 1);
  const double inv_k1 = 1.0 / k1;
#pragma omp simd
  for (int32_t u = 0; u < width; ++u) {
    const double x = static_cast<double>(u) - cx;
    const double rho = std::sqrt(x * x + y2);  // no overflow at pixel scales
    const double r = rho < rho_limit ? rho : rho_limit;
    const double pos = r * scale;  // in [0, steps]
    // truncation is floor for pos >= 0; int32 converts in one SIMD instruction (steps < 2^31)
    const int32_t trunc = static_cast<int32_t>(pos);
    const int32_t i = trunc < last ? trunc : last;
    rho_row[u] = rho;
    theta_row[u] = pos - static_cast<double>(i);  // the fraction within cell i, for now
    index[u] = i;
  }
  for (int32_t u = 0; u < width; ++u) {
    const double t0 = table[index[u]], t1 = table[index[u] + 1];
    theta_row[u] = t0 + theta_row[u] * (t1 - t0);
  }
#pragma omp simd
  for (int32_t u = 0; u < width; ++u) {
    const double x = static_cast<double>(u) - cx;
    const double rho = rho_row[u];
    const double r = rho < rho_limit ? rho : rho_limit;
    double theta = theta_row[u];
    for (int n = 0; n < 2; ++n) {
      const double slope = k1 + theta * (2 * k2 + theta * (3 * k3 + theta * 4 * k4));
      const double value = theta * (k1 + theta * (k2 + theta * (k3 + theta * k4)));
      // slope <= 0 only where rho turns over (theta_limit): no step there, as the torch
      // path's division by inf. Selecting the divisor keeps the division unconditional.
      const double step = (value - r) / (slope > 0 ? slope : kInf);
      const double t = theta - step;
      theta = t > 0 ? (t < theta_limit ? t : theta_limit) : 0.0;
    }
    // theta in [0, pi]: sin(theta) = sin(s), cos(theta) = +-cos(s) with s = min(theta, pi - theta)
    const bool upper = theta > kHalfPi;
    const double s = upper ? kPi - theta : theta;
    const double sin_t = sin_poly(s);
    const double cos_s = cos_poly(s);
    const double cos_t = upper ? -cos_s : cos_s;
    const double q = sin_t / (rho > 0 ? rho : 1.0);
    const double f = rho > 0 ? q : inv_k1;  // sin(theta) / rho -> 1 / k1 on the axis
    dx[u] = f * x;
    dy[u] = f * y;
    dz[u] = cos_t;
    valid[u] = rho <= valid_radius;
  }
}

template <typename T>
void fill_rays(const Params& p, const double* table, int64_t width, int64_t height, T* dst, bool* valid) {
  at::parallel_for(0, height, 16, [&](int64_t begin, int64_t end) {
    RowBuffers buf(width);
    const double* dx = buf.data.data();
    const double* dy = dx + width;
    const double* dz = dy + width;
    for (int64_t v = begin; v < end; ++v) {
      row_rays(p, table, static_cast<int32_t>(width), v, buf, valid + v * width);
      T* d = dst + v * width * 3;
      for (int64_t u = 0; u < width; ++u) {
        d[3 * u] = static_cast<T>(dx[u]);
        d[3 * u + 1] = static_cast<T>(dy[u]);
        d[3 * u + 2] = static_cast<T>(dz[u]);
      }
    }
  });
}

std::tuple<at::Tensor, at::Tensor> fisheye_pixel_rays(const at::Tensor& k, const at::Tensor& lut, int64_t width,
                                                      int64_t height, double cx, double cy, double aspect,
                                                      double rho_limit, double theta_limit, double valid_radius,
                                                      at::ScalarType dtype) {
  TORCH_CHECK(k.scalar_type() == at::kDouble && k.numel() == 4, "fdn::fisheye_pixel_rays: k must be 4 doubles");
  TORCH_CHECK(lut.scalar_type() == at::kDouble && lut.dim() == 1 && lut.numel() >= 2 && lut.is_contiguous(),
              "fdn::fisheye_pixel_rays: lut must be a contiguous 1-D double tensor");
  TORCH_CHECK(lut.numel() <= (int64_t{1} << 30), "fdn::fisheye_pixel_rays: lut has more than 2^30 entries");
  TORCH_CHECK(dtype == at::kDouble || dtype == at::kFloat, "fdn::fisheye_pixel_rays: dtype must be float64 or float32");
  TORCH_CHECK(width > 0 && height > 0 && width < (int64_t{1} << 31),
              "fdn::fisheye_pixel_rays: width and height must be positive, width below 2^31");
  TORCH_CHECK(rho_limit > 0 && aspect > 0, "fdn::fisheye_pixel_rays: rho_limit and aspect must be positive");
  TORCH_CHECK(theta_limit >= 0 && theta_limit <= kPi, "fdn::fisheye_pixel_rays: theta_limit must lie in [0, pi]");
  const auto kc = k.contiguous();
  const double* kp = kc.const_data_ptr<double>();
  Params p{kp[0], kp[1], kp[2], kp[3], cx, cy, aspect, rho_limit, theta_limit, valid_radius, 0.0, lut.numel() - 1};
  TORCH_CHECK(p.k1 > 0, "fdn::fisheye_pixel_rays: k1 must be positive");
  p.scale = static_cast<double>(p.steps) / rho_limit;
  const double* table = lut.const_data_ptr<double>();
  auto out = at::empty({height, width, 3}, lut.options().dtype(dtype));
  auto valid = at::empty({height, width}, lut.options().dtype(at::kBool));
  bool* vp = valid.mutable_data_ptr<bool>();
  if (dtype == at::kDouble) {
    fill_rays<double>(p, table, width, height, out.mutable_data_ptr<double>(), vp);
  } else {
    fill_rays<float>(p, table, width, height, out.mutable_data_ptr<float>(), vp);
  }
  return {out, valid};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(fdn, m) {
  m.def("fisheye_pixel_rays(Tensor k, Tensor lut, int width, int height, float cx, float cy, float aspect, "
        "float rho_limit, float theta_limit, float valid_radius, ScalarType dtype) -> (Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(fdn, CPU, m) { m.impl("fisheye_pixel_rays", &fisheye_pixel_rays); }
