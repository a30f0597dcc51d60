// CPU fast path of the multi-resolution hash encoding (Instant-NGP), same maths as
// hash_grid_reference.py: pos = x * N_l, corner = min(floor(pos), N_l - 1), frac = pos - corner,
// dense index where (N_l+1)^3 <= T, else (x*1 ^ y*2654435761 ^ z*805459861) & (T - 1).
//
// Parallelisation: threads own whole levels (level l goes to thread l % n_threads). Levels
// occupy disjoint rows of the flat table, so the backward scatter-add needs no atomics and
// no per-thread buffers, and is deterministic. Interleaving spreads the cache-resident dense
// levels and the cache-missing hashed levels evenly over threads.
//
// float32 with F of 1, 2, 4 or 8 (the trainer's case) takes the lane path (forward_f32,
// backward_f32: 8 points at a time); double and other widths the scalar path (forward_impl,
// backward_impl), which the float64 tests hold to the reference.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <type_traits>
#include <vector>

namespace {

constexpr uint64_t kPrime1 = 2654435761ULL;
constexpr uint64_t kPrime2 = 805459861ULL;

struct Level {
  int64_t res;
  int64_t offset;
  int64_t size;  // rows of this level's table
  int64_t mask;  // T - 1 for hashed levels
  bool dense;
};

std::vector<Level> make_levels(const torch::Tensor& meta) {
  // meta: (L, 5) int64 [res, offset, size, hashmap_size, dense]
  auto m = meta.contiguous().cpu();
  TORCH_CHECK(m.dim() == 2 && m.size(1) == 5, "meta must be (L, 5)");
  const int64_t* p = m.data_ptr<int64_t>();
  std::vector<Level> levels(m.size(0));
  for (int64_t l = 0; l < m.size(0); ++l) {
    levels[l] = Level{p[5 * l + 0], p[5 * l + 1], p[5 * l + 2], p[5 * l + 3] - 1, p[5 * l + 4] != 0};
  }
  return levels;
}

// Row indices (into the flat table) and trilinear weights of the 8 corners of one point.
template <typename scalar_t, bool kDense>
inline void corners(const scalar_t* xp, const Level& lv, int64_t* idx, scalar_t* w) {
  int64_t c[3];
  scalar_t f[3];
  const scalar_t scale = static_cast<scalar_t>(lv.res);
  for (int a = 0; a < 3; ++a) {
    scalar_t xa = xp[a];
    // clamp to [0, 1]; written so that NaN maps to 0 (never an out-of-range row)
    xa = !(xa > scalar_t(0)) ? scalar_t(0) : (xa > scalar_t(1) ? scalar_t(1) : xa);
    const scalar_t pos = xa * scale;
    int64_t ci = static_cast<int64_t>(pos);  // pos >= 0: truncation == floor, and inlined
    if (ci > lv.res - 1) ci = lv.res - 1;
    c[a] = ci;
    f[a] = pos - static_cast<scalar_t>(ci);
  }
  const scalar_t wx[2] = {scalar_t(1) - f[0], f[0]};
  const scalar_t wy[2] = {scalar_t(1) - f[1], f[1]};
  const scalar_t wz[2] = {scalar_t(1) - f[2], f[2]};
  if (kDense) {
    const int64_t s1 = lv.res + 1, s2 = s1 * s1;
    const int64_t bx = c[0] + lv.offset, by = c[1] * s1, bz = c[2] * s2;
    for (int k = 0; k < 8; ++k) {
      const int ix = k & 1, iy = (k >> 1) & 1, iz = (k >> 2) & 1;
      idx[k] = bx + ix + by + iy * s1 + bz + iz * s2;
      w[k] = wx[ix] * wy[iy] * wz[iz];
    }
  } else {
    const uint64_t hx[2] = {uint64_t(c[0]), uint64_t(c[0] + 1)};
    const uint64_t hy[2] = {uint64_t(c[1]) * kPrime1, uint64_t(c[1] + 1) * kPrime1};
    const uint64_t hz[2] = {uint64_t(c[2]) * kPrime2, uint64_t(c[2] + 1) * kPrime2};
    const uint64_t mask = uint64_t(lv.mask);
    for (int k = 0; k < 8; ++k) {
      const int ix = k & 1, iy = (k >> 1) & 1, iz = (k >> 2) & 1;
      idx[k] = lv.offset + int64_t((hx[ix] ^ hy[iy] ^ hz[iz]) & mask);
      w[k] = wx[ix] * wy[iy] * wz[iz];
    }
  }
}

// Runs fn(level) for every level, thread t taking levels t, t + n, t + 2n, ...
template <typename Fn>
void for_each_level(int64_t n_levels, const Fn& fn) {
  const int64_t n_threads = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), n_levels));
  at::parallel_for(0, n_threads, 1, [&](int64_t begin, int64_t end) {
    for (int64_t t = begin; t < end; ++t) {
      for (int64_t l = t; l < n_levels; l += n_threads) fn(l);
    }
  });
}

// Software pipelining: the corners of point i + kAhead are computed (and their table rows
// prefetched) while point i is interpolated, hiding the latency of the random row accesses.
constexpr int64_t kAhead = 16;  // ring size == prefetch distance (power of two)

template <typename scalar_t, int FT>
void forward_impl(const scalar_t* x, const scalar_t* table, scalar_t* out, int64_t n, int64_t n_feat,
                  const std::vector<Level>& levels) {
  const int64_t n_levels = levels.size();
  const int64_t F = FT > 0 ? FT : n_feat;
  for_each_level(n_levels, [&](int64_t l) {
    const Level lv = levels[l];
    // the dense/hashed branch is hoisted out of the point loop (kDense is a template flag)
    auto run = [&](auto dense_tag) {
    constexpr bool kDense = decltype(dense_tag)::value;
    int64_t idx[kAhead][8];
    scalar_t w[kAhead][8];
    auto stage = [&](int64_t j) {
      const int64_t s = j & (kAhead - 1);
      corners<scalar_t, kDense>(x + 3 * j, lv, idx[s], w[s]);
      for (int k = 0; k < 8; ++k) __builtin_prefetch(table + idx[s][k] * F, 0, 1);
    };
    for (int64_t j = 0; j < std::min(n, kAhead); ++j) stage(j);
    for (int64_t i = 0; i < n; ++i) {
      const int64_t s = i & (kAhead - 1);
      scalar_t* o = out + (i * n_levels + l) * F;
      if (FT > 0) {
        scalar_t acc[FT > 0 ? FT : 1];
        for (int f = 0; f < FT; ++f) acc[f] = scalar_t(0);
        for (int k = 0; k < 8; ++k) {
          const scalar_t* row = table + idx[s][k] * FT;
          for (int f = 0; f < FT; ++f) acc[f] += w[s][k] * row[f];
        }
        for (int f = 0; f < FT; ++f) o[f] = acc[f];
      } else {
        for (int64_t f = 0; f < F; ++f) o[f] = scalar_t(0);
        for (int k = 0; k < 8; ++k) {
          const scalar_t* row = table + idx[s][k] * F;
          for (int64_t f = 0; f < F; ++f) o[f] += w[s][k] * row[f];
        }
      }
      if (i + kAhead < n) stage(i + kAhead);
    }
    };
    if (lv.dense) run(std::true_type{}); else run(std::false_type{});
  });
}

template <typename scalar_t, int FT>
void backward_impl(const scalar_t* x, const scalar_t* grad_out, scalar_t* grad_table, int64_t n,
                   int64_t n_feat, const std::vector<Level>& levels) {
  const int64_t n_levels = levels.size();
  const int64_t F = FT > 0 ? FT : n_feat;
  for_each_level(n_levels, [&](int64_t l) {
    const Level lv = levels[l];
    // each thread zeroes its own levels' rows first: no separate pass over the whole
    // gradient, and the level's rows are warm in this core's cache for the scatter
    std::memset(grad_table + lv.offset * F, 0, sizeof(scalar_t) * lv.size * F);
    auto run = [&](auto dense_tag) {
    constexpr bool kDense = decltype(dense_tag)::value;
    int64_t idx[kAhead][8];
    scalar_t w[kAhead][8];
    auto stage = [&](int64_t j) {
      const int64_t s = j & (kAhead - 1);
      corners<scalar_t, kDense>(x + 3 * j, lv, idx[s], w[s]);
      for (int k = 0; k < 8; ++k) __builtin_prefetch(grad_table + idx[s][k] * F, 1, 1);
    };
    for (int64_t j = 0; j < std::min(n, kAhead); ++j) stage(j);
    for (int64_t i = 0; i < n; ++i) {
      const int64_t s = i & (kAhead - 1);
      const scalar_t* g = grad_out + (i * n_levels + l) * F;
      for (int k = 0; k < 8; ++k) {
        scalar_t* row = grad_table + idx[s][k] * F;
        if (FT > 0) {
          for (int f = 0; f < FT; ++f) row[f] += w[s][k] * g[f];
        } else {
          for (int64_t f = 0; f < F; ++f) row[f] += w[s][k] * g[f];
        }
      }
      if (i + kAhead < n) stage(i + kAhead);
    }
    };
    if (lv.dense) run(std::true_type{}); else run(std::false_type{});
  });
}

// ---------------------------------------------------------------- float32: 8 points a lane vector
// Why: timed one level at a time (2^16 points, one thread), the scalar path takes about as long on a
// dense level that sits in cache (1.1 ms) as on a hashed one (1.3): its instructions (the corners,
// the hash, the weights, one point at a time), not its memory, set the pace. Here the corners of 8
// points are computed at once in GCC vector extensions (AVX2 with -march=native, SSE or NEON
// elsewhere); the rows are still read and written one point at a time. Same maths and the same order of additions as the scalar path: rows are
// computed in 32 bits (the hash's mask keeps only low bits, which 32-bit products get right;
// lanes_path() checks that the table has fewer than 2^31 rows), the weights as wx * wy * wz.
constexpr int kLanes = 8;
typedef float vf __attribute__((vector_size(4 * kLanes)));
typedef int32_t vi __attribute__((vector_size(4 * kLanes)));
typedef uint32_t vu __attribute__((vector_size(4 * kLanes)));

struct Block {
  uint32_t row[8][kLanes];  // flat table row of corner k of lane j
  float w[8][kLanes];       // its trilinear weight
};

// Corners of 8 points (x: 8 x 3 floats, AoS) on one level, as corners() computes them one by one.
template <bool kDense>
inline void corners8(const float* x, const Level& lv, Block& b) {
  vf xa[3];
  for (int j = 0; j < kLanes; ++j)
    for (int a = 0; a < 3; ++a) xa[a][j] = x[3 * j + a];
  const vf zero = {}, one = zero + 1.0f, scale = zero + static_cast<float>(lv.res);
  const vi top = vi{} + static_cast<int32_t>(lv.res - 1);
  vu c[3];
  vf f[3];
  for (int a = 0; a < 3; ++a) {
    vf v = xa[a] > zero ? xa[a] : zero;  // NaN fails the test: 0, as in corners()
    v = v > one ? one : v;
    const vf pos = v * scale;
    vi ci = __builtin_convertvector(pos, vi);  // pos >= 0: truncation == floor
    ci = ci > top ? top : ci;
    c[a] = reinterpret_cast<vu>(ci);
    f[a] = pos - __builtin_convertvector(ci, vf);
  }
  const vf wx[2] = {one - f[0], f[0]}, wy[2] = {one - f[1], f[1]}, wz[2] = {one - f[2], f[2]};
  if (kDense) {
    const uint32_t s1 = static_cast<uint32_t>(lv.res + 1), s2 = s1 * s1;
    const vu base = c[0] + static_cast<uint32_t>(lv.offset) + c[1] * s1 + c[2] * s2;
    for (int k = 0; k < 8; ++k) {
      const int ix = k & 1, iy = (k >> 1) & 1, iz = (k >> 2) & 1;
      const vu r = base + static_cast<uint32_t>(ix + iy * s1 + iz * s2);
      std::memcpy(b.row[k], &r, sizeof(r));
      const vf w = wx[ix] * wy[iy] * wz[iz];
      std::memcpy(b.w[k], &w, sizeof(w));
    }
  } else {
    const vu hx[2] = {c[0], c[0] + 1u};
    const vu hy[2] = {c[1] * static_cast<uint32_t>(kPrime1), (c[1] + 1u) * static_cast<uint32_t>(kPrime1)};
    const vu hz[2] = {c[2] * static_cast<uint32_t>(kPrime2), (c[2] + 1u) * static_cast<uint32_t>(kPrime2)};
    const uint32_t mask = static_cast<uint32_t>(lv.mask), offset = static_cast<uint32_t>(lv.offset);
    for (int k = 0; k < 8; ++k) {
      const int ix = k & 1, iy = (k >> 1) & 1, iz = (k >> 2) & 1;
      const vu r = ((hx[ix] ^ hy[iy] ^ hz[iz]) & mask) + offset;
      std::memcpy(b.row[k], &r, sizeof(r));
      const vf w = wx[ix] * wy[iy] * wz[iz];
      std::memcpy(b.w[k], &w, sizeof(w));
    }
  }
}

constexpr int64_t kRing = 2;  // blocks computed ahead of the one read (16 points: the prefetch distance)

// Runs body(block, first point, lanes) over the n points in blocks of 8, the corners of block
// i + kRing computed (and their rows prefetched for writing or reading) while block i is consumed.
// A last partial block reads its points from a zero-padded copy and reports its lane count.
template <bool kDense, bool kWrite, int FT, typename Body>
inline void for_each_block(const float* x, int64_t n, const Level& lv, const float* table, const Body& body) {
  const int64_t n_blocks = (n + kLanes - 1) / kLanes;
  Block ring[kRing + 1];  // one slot more than the blocks ahead: the one being consumed is never overwritten
  auto stage = [&](int64_t bi) {
    Block& b = ring[bi % (kRing + 1)];
    const int64_t i0 = bi * kLanes;
    if (i0 + kLanes <= n) {
      corners8<kDense>(x + 3 * i0, lv, b);
    } else {
      float pad[3 * kLanes] = {};
      std::memcpy(pad, x + 3 * i0, sizeof(float) * 3 * (n - i0));
      corners8<kDense>(pad, lv, b);
    }
    for (int k = 0; k < 8; ++k)
      for (int j = 0; j < kLanes; ++j) __builtin_prefetch(table + int64_t(b.row[k][j]) * FT, kWrite, 1);
  };
  for (int64_t bi = 0; bi < std::min<int64_t>(n_blocks, kRing); ++bi) stage(bi);
  for (int64_t bi = 0; bi < n_blocks; ++bi) {
    const Block& b = ring[bi % (kRing + 1)];
    if (bi + kRing < n_blocks) stage(bi + kRing);
    body(b, bi * kLanes, static_cast<int>(std::min<int64_t>(kLanes, n - bi * kLanes)));
  }
}

template <int FT>
void forward_f32(const float* x, const float* table, float* out, int64_t n, const std::vector<Level>& levels) {
  const int64_t n_levels = levels.size();
  for_each_level(n_levels, [&](int64_t l) {
    const Level lv = levels[l];
    auto body = [&](const Block& b, int64_t i0, int lanes) {
      float* const o = out + (i0 * n_levels + l) * FT;  // point i0's features of level l
      vf acc[FT];
      for (int f = 0; f < FT; ++f) acc[f] = vf{};
      for (int k = 0; k < 8; ++k) {
        vf w;
        std::memcpy(&w, b.w[k], sizeof(w));
        for (int f = 0; f < FT; ++f) {
          vf r;
          for (int j = 0; j < kLanes; ++j) r[j] = table[int64_t(b.row[k][j]) * FT + f];
          acc[f] += w * r;
        }
      }
      for (int j = 0; j < lanes; ++j)
        for (int f = 0; f < FT; ++f) o[j * n_levels * FT + f] = acc[f][j];
    };
    if (lv.dense) for_each_block<true, false, FT>(x, n, lv, table, body);
    else for_each_block<false, false, FT>(x, n, lv, table, body);
  });
}

template <int FT>
void backward_f32(const float* x, const float* grad_out, float* grad_table, int64_t n,
                  const std::vector<Level>& levels) {
  const int64_t n_levels = levels.size();
  for_each_level(n_levels, [&](int64_t l) {
    const Level lv = levels[l];
    std::memset(grad_table + lv.offset * FT, 0, sizeof(float) * lv.size * FT);  // as backward_impl
    auto body = [&](const Block& b, int64_t i0, int lanes) {
      for (int j = 0; j < lanes; ++j) {  // point by point, corner by corner: the scalar path's order
        const float* g = grad_out + ((i0 + j) * n_levels + l) * FT;
        for (int k = 0; k < 8; ++k) {
          float* row = grad_table + int64_t(b.row[k][j]) * FT;
          for (int f = 0; f < FT; ++f) row[f] += b.w[k][j] * g[f];
        }
      }
    };
    if (lv.dense) for_each_block<true, true, FT>(x, n, lv, grad_table, body);
    else for_each_block<false, true, FT>(x, n, lv, grad_table, body);
  });
}

// Whether the float32 lane path takes this call (F of 1, 2, 4 or 8; row numbers that fit 31 bits).
bool lanes_path(torch::ScalarType dtype, int64_t n_feat, int64_t n_rows) {
  return dtype == torch::kFloat && (n_feat == 1 || n_feat == 2 || n_feat == 4 || n_feat == 8) &&
         n_rows < (int64_t(1) << 31);
}

#define DISPATCH_LANES(F, FN, ...)                  \
  switch (F) {                                      \
    case 1: FN<1>(__VA_ARGS__); break;              \
    case 2: FN<2>(__VA_ARGS__); break;              \
    case 4: FN<4>(__VA_ARGS__); break;              \
    default: FN<8>(__VA_ARGS__); break;             \
  }

#define DISPATCH_F(F, SCALAR, FN, ...)              \
  switch (F) {                                      \
    case 1: FN<SCALAR, 1>(__VA_ARGS__); break;      \
    case 2: FN<SCALAR, 2>(__VA_ARGS__); break;      \
    case 4: FN<SCALAR, 4>(__VA_ARGS__); break;      \
    case 8: FN<SCALAR, 8>(__VA_ARGS__); break;      \
    default: FN<SCALAR, 0>(__VA_ARGS__); break;     \
  }

void check_inputs(const torch::Tensor& x, const torch::Tensor& table) {
  TORCH_CHECK(x.device().is_cpu() && table.device().is_cpu(), "hash_grid C++ path is CPU only");
  TORCH_CHECK(x.dim() == 2 && x.size(1) == 3, "x must be (N, 3)");
  TORCH_CHECK(table.dim() == 2, "table must be (rows, F)");
  TORCH_CHECK(x.scalar_type() == table.scalar_type(), "x and table must share a dtype");
}

}  // namespace

torch::Tensor hash_grid_forward(torch::Tensor x, torch::Tensor table, torch::Tensor meta) {
  check_inputs(x, table);
  x = x.contiguous();
  table = table.contiguous();
  const auto levels = make_levels(meta);
  const int64_t n = x.size(0), F = table.size(1), L = levels.size();
  auto out = torch::empty({n, L * F}, table.options());
  if (lanes_path(table.scalar_type(), F, table.size(0))) {
    DISPATCH_LANES(F, forward_f32, x.data_ptr<float>(), table.data_ptr<float>(), out.data_ptr<float>(), n, levels);
    return out;
  }
  AT_DISPATCH_FLOATING_TYPES(table.scalar_type(), "hash_grid_forward", [&] {
    DISPATCH_F(F, scalar_t, forward_impl, x.data_ptr<scalar_t>(), table.data_ptr<scalar_t>(),
               out.data_ptr<scalar_t>(), n, F, levels);
  });
  return out;
}

torch::Tensor hash_grid_backward(torch::Tensor x, torch::Tensor grad_out, torch::Tensor meta, int64_t n_rows,
                                 int64_t n_feat) {
  TORCH_CHECK(x.device().is_cpu() && grad_out.device().is_cpu(), "hash_grid C++ path is CPU only");
  x = x.contiguous();
  grad_out = grad_out.to(x.scalar_type()).contiguous();
  const auto levels = make_levels(meta);
  const int64_t n = x.size(0);
  int64_t covered = 0;
  for (const auto& lv : levels) covered = std::max(covered, lv.offset + lv.size);
  TORCH_CHECK(covered == n_rows, "levels do not cover the table");
  auto grad_table = torch::empty({n_rows, n_feat}, x.options());  // zeroed per level below
  if (lanes_path(x.scalar_type(), n_feat, n_rows)) {
    DISPATCH_LANES(n_feat, backward_f32, x.data_ptr<float>(), grad_out.data_ptr<float>(),
                   grad_table.data_ptr<float>(), n, levels);
    return grad_table;
  }
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "hash_grid_backward", [&] {
    DISPATCH_F(n_feat, scalar_t, backward_impl, x.data_ptr<scalar_t>(), grad_out.data_ptr<scalar_t>(),
               grad_table.data_ptr<scalar_t>(), n, n_feat, levels);
  });
  return grad_table;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &hash_grid_forward, "hash grid encode (CPU)");
  m.def("backward", &hash_grid_backward, "hash grid table gradient (CPU)");
}
