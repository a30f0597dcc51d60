// The occupancy grid's walk of bounded rays, packed (samplers/occupancy_march.py has the torch
// reference, and the tests hold the two equal bit for bit).
//
// For each ray, its n_bins equal intervals between near and far (each shifted by the ray's jitter
// and clamped to the segment), the grid cell at each interval's midpoint, and the intervals whose
// cell is occupied, packed ray by ray. The torch path builds all R x n_bins candidates (their
// midpoints, cells, masks: ~1 M of each on a lego step) to keep ~5 % of them; here nothing of that
// size is materialised beyond one byte per candidate.
//
// Built with -ffp-contract=off: each float operation rounds as torch's separate ops do (no fused
// multiply-adds), so the intervals and their cells are torch's exactly.

#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cstdint>
#include <vector>

namespace {

struct Walk {
  const float* o;  // (R, 3) origins
  const float* d;  // (R, 3) directions
  const float* near;
  const float* far;
  const float* shift;  // (R,) jitter in [-0.5, 0.5), 0 without
  const bool* binary;  // (r^3,) occupied cells, x-major
  float lo[3], size[3];  // the box's min corner and its extent (max - min)
  int64_t r, k;

  // Interval i of ray j: [s, e], whether it has length, and whether its midpoint's cell is occupied.
  inline bool interval(int64_t j, int64_t i, float& s, float& e) const {
    const float n = near[j], f = far[j];
    const float step = (f - n) / static_cast<float>(k);
    s = n + (static_cast<float>(i) + shift[j]) * step;
    e = s + step;
    s = std::max(s, n);
    e = std::min(e, f);
    if (!(e > s)) return false;
    const float t = 0.5f * (s + e);
    int64_t c[3];
    for (int a = 0; a < 3; ++a) {
      float x = o[3 * j + a] + d[3 * j + a] * t;
      float u = (x - lo[a]) / size[a];
      u = std::min(std::max(u, 0.0f), 1.0f);
      int64_t q = static_cast<int64_t>(u * static_cast<float>(r));  // truncation, as torch's .long()
      c[a] = std::min(std::max(q, int64_t(0)), r - 1);
    }
    return binary[(c[0] * r + c[1]) * r + c[2]];
  }
};

std::vector<torch::Tensor> march(torch::Tensor origins, torch::Tensor directions, torch::Tensor near,
                                 torch::Tensor far, torch::Tensor shift, torch::Tensor binary,
                                 torch::Tensor aabb, int64_t resolution, int64_t n_bins) {
  for (const auto& t : {origins, directions, near, far, shift})
    TORCH_CHECK(t.scalar_type() == torch::kFloat32 && t.device().is_cpu(), "march: float32 rays on the CPU");
  TORCH_CHECK(binary.scalar_type() == torch::kBool && binary.numel() == resolution * resolution * resolution,
              "march: a bool grid of resolution^3 cells");
  origins = origins.contiguous();
  directions = directions.contiguous();
  near = near.contiguous();
  far = far.contiguous();
  shift = shift.contiguous();
  binary = binary.contiguous();
  auto box = aabb.to(torch::kFloat32).contiguous();
  const int64_t R = origins.size(0);
  Walk w{origins.data_ptr<float>(), directions.data_ptr<float>(), near.data_ptr<float>(),
         far.data_ptr<float>(), shift.data_ptr<float>(), binary.data_ptr<bool>(), {}, {}, resolution, n_bins};
  const float* b = box.data_ptr<float>();
  for (int a = 0; a < 3; ++a) {
    w.lo[a] = b[a];
    w.size[a] = b[3 + a] - b[a];
  }
  std::vector<uint8_t> keep(static_cast<size_t>(R * n_bins));
  std::vector<int64_t> offset(static_cast<size_t>(R + 1), 0);
  at::parallel_for(0, R, 256, [&](int64_t begin, int64_t end) {
    for (int64_t j = begin; j < end; ++j) {
      int64_t count = 0;
      float s, e;
      for (int64_t i = 0; i < n_bins; ++i) {
        const bool kept = w.interval(j, i, s, e);
        keep[j * n_bins + i] = kept;
        count += kept;
      }
      offset[j + 1] = count;
    }
  });
  for (int64_t j = 0; j < R; ++j) offset[j + 1] += offset[j];
  const int64_t S = offset[R];
  auto opts = origins.options();
  auto ray_idx = torch::empty({S}, opts.dtype(torch::kInt64));
  auto bin_idx = torch::empty({S}, opts.dtype(torch::kInt64));
  auto t0 = torch::empty({S}, opts);
  auto t1 = torch::empty({S}, opts);
  int64_t* ri = ray_idx.data_ptr<int64_t>();
  int64_t* bi = bin_idx.data_ptr<int64_t>();
  float* s0 = t0.data_ptr<float>();
  float* s1 = t1.data_ptr<float>();
  at::parallel_for(0, R, 256, [&](int64_t begin, int64_t end) {
    for (int64_t j = begin; j < end; ++j) {
      int64_t p = offset[j];
      float s, e;
      for (int64_t i = 0; i < n_bins; ++i) {
        if (!keep[j * n_bins + i]) continue;
        w.interval(j, i, s, e);
        ri[p] = j;
        bi[p] = i;
        s0[p] = s;
        s1[p] = e;
        ++p;
      }
    }
  });
  return {ray_idx, bin_idx, t0, t1};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("march", &march, "occupied uniform intervals of bounded rays, packed: [ray, bin, t_start, t_end]");
}
