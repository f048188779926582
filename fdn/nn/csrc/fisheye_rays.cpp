// Unit rays of every pixel centre of a WoodScape radial_poly fisheye camera
// (fdn/camera.py FisheyeCamera._pixel_rays_numpy, same algorithm in one pass):
// rho = |((u - cx), (v - cy) / aspect)|, theta from the radius-uniform lookup
// table by linear interpolation, two Newton steps on rho(theta) = k1 t + .. + k4 t^4,
// direction (sin(theta) x / rho, sin(theta) y / rho, cos(theta)). float64 throughout.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cmath>
#include <limits>

namespace {

at::Tensor fisheye_pixel_rays(const at::Tensor& k, const at::Tensor& lut, int64_t width, int64_t height, double cx,
                              double cy, double aspect, double rho_limit, double theta_limit) {
  TORCH_CHECK(k.scalar_type() == at::kDouble && k.numel() == 4, "fdn::fisheye_pixel_rays: k must be 4 doubles");
  TORCH_CHECK(lut.scalar_type() == at::kDouble && lut.dim() == 1 && lut.numel() >= 2 && lut.is_contiguous(),
              "fdn::fisheye_pixel_rays: lut must be a contiguous 1-D double tensor");
  const auto kc = k.contiguous();
  const double k1 = kc.data_ptr<double>()[0], k2 = kc.data_ptr<double>()[1], k3 = kc.data_ptr<double>()[2],
               k4 = kc.data_ptr<double>()[3];
  const double* table = lut.const_data_ptr<double>();
  const int64_t steps = lut.numel() - 1;
  const double scale = static_cast<double>(steps) / rho_limit;
  auto out = at::empty({height, width, 3}, lut.options());
  double* dst = out.mutable_data_ptr<double>();
  at::parallel_for(0, height, 8, [&](int64_t begin, int64_t end) {
    for (int64_t v = begin; v < end; ++v) {
      const double y = (static_cast<double>(v) - cy) / aspect;
      for (int64_t u = 0; u < width; ++u) {
        const double x = static_cast<double>(u) - cx;
        const double rho = std::sqrt(x * x + y * y);  // no overflow at pixel scales
        const double r = rho < rho_limit ? rho : rho_limit;
        const double pos = r * scale;
        double idx = std::floor(pos);
        idx = idx < 0 ? 0 : (idx > steps - 1 ? static_cast<double>(steps - 1) : idx);
        const int64_t i = static_cast<int64_t>(idx);
        double theta = table[i] + (pos - idx) * (table[i + 1] - table[i]);
        for (int n = 0; n < 2; ++n) {
          const double slope = k1 + theta * (2 * k2 + theta * (3 * k3 + theta * 4 * k4));
          const double value = theta * (k1 + theta * (k2 + theta * (k3 + theta * k4)));
          const double step = slope > 0 ? (value - r) / slope : 0.0;
          theta -= step;
          theta = theta < 0 ? 0 : (theta > theta_limit ? theta_limit : theta);
        }
        double sin_t, cos_t;
        ::sincos(theta, &sin_t, &cos_t);
        const double s = rho > 0 ? sin_t / rho : 1.0 / k1;
        double* d = dst + (v * width + u) * 3;
        d[0] = s * x;
        d[1] = s * y;
        d[2] = cos_t;
      }
    }
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(fdn, m) {
  m.def("fisheye_pixel_rays(Tensor k, Tensor lut, int width, int height, float cx, float cy, float aspect, "
        "float rho_limit, float theta_limit) -> Tensor");
}

TORCH_LIBRARY_IMPL(fdn, CPU, m) { m.impl("fisheye_pixel_rays", &fisheye_pixel_rays); }
