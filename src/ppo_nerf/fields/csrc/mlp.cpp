// CPU fast path of the field's tiny MLPs (Linear, ReLU, ..., Linear; fp32), forward and backward,
// same maths as fields/fused_mlp.py and its nn.Sequential reference.
//
// Why a kernel of our own: at widths of 64, every layer of the torch path is a pass over an
// (N, 64) array in memory (matmul out, ReLU mask, bias sum, weight-gradient read, ...), and those
// passes, not the multiply-adds, bound the step. Here (tiny-cuda-nn's idea, on the CPU) each thread
// takes a tile of kTile rows through every layer while the tile stays in L1/L2:
//
// - forward: per layer, tile(T, M) = relu(tile(T, K) W^T + b); hidden outputs are written once to
//   the saved activations (the backward's only memory reads besides the input);
// - backward: per layer, from the last, dW += G^T A_in and db += sum G into the thread's own
//   accumulators, then G <- (G W) masked where A_in == 0 (A_in is the previous ReLU's output: > 0
//   exactly where its input was); the first layer's G W is the input gradient.
//
// The multiply-adds run in a register-blocked micro-kernel (6 rows x 16 columns, GCC vector
// extensions: AVX2 + FMA with -march=native, SSE or NEON elsewhere), the weights (16 KB) stay in L1.
// Threads own whole tiles; the weight gradients are summed over threads at the end, in thread
// order, so a run is deterministic for a given thread count.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cstring>
#include <vector>

namespace {

typedef float v8 __attribute__((vector_size(32)));

constexpr int kRows = 6;     // micro-kernel rows
constexpr int64_t kTile = 96;  // rows per tile: a multiple of kRows; 96 x 64 floats = 24 KB a layer

inline v8 load8(const float* p) {
  v8 v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}
inline void store8(float* p, v8 v) { std::memcpy(p, &v, sizeof(v)); }

// acc[r][v] += sum_k A(r, k) * B[k * ldb + 8 v .. 8 v + 8], A(r, k) = A[r * sar + k * sak].
template <int R, int NV>
inline void micro(int64_t K, const float* A, int64_t sar, int64_t sak, const float* B, int64_t ldb, v8 (&acc)[R][NV]) {
  for (int64_t k = 0; k < K; ++k) {
    v8 b[NV];
    for (int v = 0; v < NV; ++v) b[v] = load8(B + k * ldb + 8 * v);
    for (int r = 0; r < R; ++r) {
      const float a = A[r * sar + k * sak];
      for (int v = 0; v < NV; ++v) acc[r][v] += a * b[v];
    }
  }
}

// C(R, 8 NV) at C[r * ldc + 8 v] (+)= A(R, K) B(K, 8 NV) [+ bias] [relu].
template <int R, int NV>
inline void block(int64_t K, const float* A, int64_t sar, int64_t sak, const float* B, int64_t ldb, float* C,
                  int64_t ldc, const float* bias, bool accumulate, bool relu) {
  v8 acc[R][NV];
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < NV; ++v)
      acc[r][v] = accumulate ? load8(C + r * ldc + 8 * v) : (bias ? load8(bias + 8 * v) : v8{});
  micro<R, NV>(K, A, sar, sak, B, ldb, acc);
  const v8 zero{};
  // acc < 0 ? 0 : acc, not acc > 0 ? acc : 0: a NaN stays NaN, as in nn.ReLU, for the NaN guard
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < NV; ++v) store8(C + r * ldc + 8 * v, relu ? (acc[r][v] < zero ? zero : acc[r][v]) : acc[r][v]);
}

template <int R>
inline void row_block(int64_t K, const float* A, int64_t sar, int64_t sak, const float* B, int64_t ldb, int64_t cols,
                      float* C, int64_t ldc, const float* bias, bool accumulate, bool relu) {
  int64_t j = 0;
  for (; j + 16 <= cols; j += 16)
    block<R, 2>(K, A, sar, sak, B + j, ldb, C + j, ldc, bias ? bias + j : nullptr, accumulate, relu);
  if (j < cols) block<R, 1>(K, A, sar, sak, B + j, ldb, C + j, ldc, bias ? bias + j : nullptr, accumulate, relu);
}

// C(rows, cols) (+)= A(rows, K) B(K, cols), cols a multiple of 8, A(r, k) = A[r * sar + k * sak].
void gemm(int64_t rows, int64_t cols, int64_t K, const float* A, int64_t sar, int64_t sak, const float* B,
          int64_t ldb, float* C, int64_t ldc, const float* bias, bool accumulate, bool relu) {
  int64_t r = 0;
  for (; r + kRows <= rows; r += kRows)
    row_block<kRows>(K, A + r * sar, sar, sak, B, ldb, cols, C + r * ldc, ldc, bias, accumulate, relu);
  const int64_t left = rows - r;
  const float* a = A + r * sar;
  float* c = C + r * ldc;
  switch (left) {
    case 5: row_block<5>(K, a, sar, sak, B, ldb, cols, c, ldc, bias, accumulate, relu); break;
    case 4: row_block<4>(K, a, sar, sak, B, ldb, cols, c, ldc, bias, accumulate, relu); break;
    case 3: row_block<3>(K, a, sar, sak, B, ldb, cols, c, ldc, bias, accumulate, relu); break;
    case 2: row_block<2>(K, a, sar, sak, B, ldb, cols, c, ldc, bias, accumulate, relu); break;
    case 1: row_block<1>(K, a, sar, sak, B, ldb, cols, c, ldc, bias, accumulate, relu); break;
    default: break;
  }
}

inline int64_t pad8(int64_t n) { return (n + 7) / 8 * 8; }

// The micro-kernel writes 8 columns at a time, so every width it writes is padded to a multiple
// of 8 with zeros: the outputs (16 -> 16, 3 -> 8) and the first layer's input (31 -> 32), whose
// gradient it writes in the backward. Hidden widths must be multiples of 8 already.
struct Layers {
  std::vector<int64_t> in, in_pad, out, out_pad;  // K, M and each rounded up to 8, per layer
  std::vector<std::vector<float>> wt;             // W^T zero-padded to (K_pad, M_pad): the forward's B
  std::vector<std::vector<float>> bias;           // b zero-padded to (M_pad,)
  std::vector<std::vector<float>> w;              // W zero-padded to (M, K_pad): the input gradient's B
};

// Packed in plain loops, not tensor ops: these are a few KB, and each aten op would cost a
// dispatch per layer and call (the PPO agent calls its networks every minibatch).
Layers layers_of(const std::vector<torch::Tensor>& weights, const std::vector<torch::Tensor>& biases) {
  TORCH_CHECK(!weights.empty() && weights.size() == biases.size(), "mlp: one bias per weight");
  Layers L;
  for (size_t i = 0; i < weights.size(); ++i) {
    const auto& W = weights[i];
    const auto& B = biases[i];
    TORCH_CHECK(W.dim() == 2 && W.scalar_type() == torch::kFloat32 && W.device().is_cpu() && W.is_contiguous(),
                "mlp: contiguous fp32 CPU weights");
    const int64_t M = W.size(0), K = W.size(1), Mp = pad8(M), Kp = pad8(K);
    TORCH_CHECK(B.numel() == M && B.scalar_type() == torch::kFloat32 && B.is_contiguous(), "mlp: bias shape");
    TORCH_CHECK(i == 0 || K == L.out[i - 1], "mlp: layer widths do not chain");
    TORCH_CHECK(i == 0 || K % 8 == 0, "mlp: hidden widths must be multiples of 8");
    const float* pw = W.data_ptr<float>();
    const float* pb = B.data_ptr<float>();
    std::vector<float> wt(Kp * Mp, 0.f), b(Mp, 0.f), w(M * Kp, 0.f);
    for (int64_t m = 0; m < M; ++m) {
      b[m] = pb[m];
      for (int64_t k = 0; k < K; ++k) {
        wt[k * Mp + m] = pw[m * K + k];
        w[m * Kp + k] = pw[m * K + k];
      }
    }
    L.in.push_back(K);
    L.in_pad.push_back(Kp);
    L.out.push_back(M);
    L.out_pad.push_back(Mp);
    L.wt.push_back(std::move(wt));
    L.bias.push_back(std::move(b));
    L.w.push_back(std::move(w));
  }
  return L;
}

// Copies rows [r0, r0 + n) of a (N, width) array into a (kTile, ld) tile, zeros right and below.
inline void load_tile(const float* src, int64_t r0, int64_t n, int64_t width, int64_t ld, float* tile) {
  if (ld == width) {
    std::memcpy(tile, src + r0 * width, sizeof(float) * n * width);
  } else {
    for (int64_t r = 0; r < n; ++r) {
      std::memcpy(tile + r * ld, src + (r0 + r) * width, sizeof(float) * width);
      std::memset(tile + r * ld + width, 0, sizeof(float) * (ld - width));
    }
  }
  if (n < kTile) std::memset(tile + n * ld, 0, sizeof(float) * (kTile - n) * ld);
}

}  // namespace

// Returns [y (N, M_last), and with save, the activation of every hidden layer (N, M_i)].
std::vector<torch::Tensor> mlp_forward(const torch::Tensor& x_in, const std::vector<torch::Tensor>& weights,
                                       const std::vector<torch::Tensor>& biases, bool save) {
  TORCH_CHECK(x_in.dim() == 2 && x_in.scalar_type() == torch::kFloat32 && x_in.device().is_cpu(), "mlp: fp32 CPU x");
  const Layers L = layers_of(weights, biases);
  const size_t n_layers = L.in.size();
  TORCH_CHECK(x_in.size(1) == L.in[0], "mlp: x width does not match the first layer");
  const auto x = x_in.contiguous();
  const int64_t N = x.size(0);
  auto y = torch::empty({N, L.out.back()}, x.options());
  std::vector<torch::Tensor> acts;
  if (save)
    for (size_t i = 0; i + 1 < n_layers; ++i) acts.push_back(torch::empty({N, L.out[i]}, x.options()));
  int64_t width_max = L.in_pad[0];
  for (auto m : L.out_pad) width_max = std::max(width_max, m);
  const int64_t tiles = (N + kTile - 1) / kTile;
  at::parallel_for(0, tiles, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> a(kTile * width_max), b(kTile * width_max);
    for (int64_t t = begin; t < end; ++t) {
      const int64_t r0 = t * kTile, n = std::min(kTile, N - r0);
      load_tile(x.data_ptr<float>(), r0, n, L.in[0], L.in_pad[0], a.data());
      for (size_t i = 0; i < n_layers; ++i) {
        const bool last = i + 1 == n_layers;
        gemm(n, L.out_pad[i], L.in[i], a.data(), L.in_pad[i], 1, L.wt[i].data(), L.out_pad[i], b.data(),
             L.out_pad[i], L.bias[i].data(), false, !last);
        const int64_t M = L.out[i], Mp = L.out_pad[i];
        if (!last && !save) {
          std::swap(a, b);
          continue;
        }
        float* dst = (last ? y : acts[i]).data_ptr<float>() + r0 * M;
        for (int64_t r = 0; r < n; ++r) std::memcpy(dst + r * M, b.data() + r * Mp, sizeof(float) * M);
        std::swap(a, b);
      }
    }
  });
  std::vector<torch::Tensor> out{y};
  out.insert(out.end(), acts.begin(), acts.end());
  return out;
}

// Returns [grad_x (or an empty tensor), dW_0, db_0, dW_1, db_1, ...].
std::vector<torch::Tensor> mlp_backward(const torch::Tensor& grad_in, const torch::Tensor& x_in,
                                        const std::vector<torch::Tensor>& acts_in,
                                        const std::vector<torch::Tensor>& weights,
                                        const std::vector<torch::Tensor>& biases, bool need_grad_x) {
  const Layers L = layers_of(weights, biases);
  const size_t n_layers = L.in.size();
  TORCH_CHECK(acts_in.size() + 1 == n_layers, "mlp: one saved activation per hidden layer");
  const auto grad = grad_in.contiguous(), x = x_in.contiguous();
  std::vector<torch::Tensor> acts;
  for (const auto& a : acts_in) acts.push_back(a.contiguous());
  const int64_t N = x.size(0);
  TORCH_CHECK(grad.size(0) == N && grad.size(1) == L.out.back(), "mlp: grad shape");
  auto grad_x = need_grad_x ? torch::empty({N, L.in[0]}, x.options()) : torch::empty({0}, x.options());

  // every thread's weight and bias gradients, one after the other: [dW_0 (M, K_pad), db_0 (M_pad), ...]
  std::vector<int64_t> w_off, b_off;
  int64_t per_thread = 0;
  for (size_t i = 0; i < n_layers; ++i) {
    w_off.push_back(per_thread);
    per_thread += L.out[i] * L.in_pad[i];
    b_off.push_back(per_thread);
    per_thread += L.out_pad[i];
  }
  const int64_t n_threads = at::get_num_threads();
  std::vector<float> acc(n_threads * per_thread, 0.f);
  int64_t width_max = 0;
  for (size_t i = 0; i < n_layers; ++i) width_max = std::max({width_max, L.in_pad[i], L.out_pad[i]});
  const int64_t tiles = (N + kTile - 1) / kTile;

  at::parallel_for(0, tiles, 1, [&](int64_t begin, int64_t end) {
    float* mine = acc.data() + at::get_thread_num() * per_thread;
    std::vector<float> g(kTile * width_max), g_next(kTile * width_max), a(kTile * width_max);
    for (int64_t t = begin; t < end; ++t) {
      const int64_t r0 = t * kTile, n = std::min(kTile, N - r0);
      int64_t ldg = L.out.back();
      load_tile(grad.data_ptr<float>(), r0, n, ldg, ldg, g.data());
      for (size_t ii = n_layers; ii-- > 0;) {
        const int64_t K = L.in[ii], Kp = L.in_pad[ii], M = L.out[ii];
        load_tile((ii == 0 ? x : acts[ii - 1]).data_ptr<float>(), r0, n, K, Kp, a.data());
        // dW (M, K_pad) += G^T (M, n) A_in (n, K_pad): A(r = m, k = row) = g[row * ldg + m]
        gemm(M, Kp, n, g.data(), 1, ldg, a.data(), Kp, mine + w_off[ii], Kp, nullptr, true, false);
        float* db = mine + b_off[ii];
        for (int64_t r = 0; r < n; ++r)
          for (int64_t m = 0; m < M; ++m) db[m] += g[r * ldg + m];
        if (ii == 0 && !need_grad_x) break;
        // G_in (n, K_pad) = G (n, M) W (M, K_pad)
        gemm(n, Kp, M, g.data(), ldg, 1, L.w[ii].data(), Kp, g_next.data(), Kp, nullptr, false, false);
        if (ii == 0) {
          float* dst = grad_x.data_ptr<float>() + r0 * K;
          for (int64_t r = 0; r < n; ++r) std::memcpy(dst + r * K, g_next.data() + r * Kp, sizeof(float) * K);
        } else {
          for (int64_t e = 0; e < n * K; ++e)  // threshold_backward's mask: zero where the output <= 0
            if (a[e] <= 0.f) g_next[e] = 0.f;
          std::swap(g, g_next);
          ldg = K;
        }
      }
    }
  });

  std::vector<torch::Tensor> out{grad_x};
  for (size_t i = 0; i < n_layers; ++i) {
    auto dW = torch::empty({L.out[i], L.in[i]}, x.options());
    auto db = torch::empty({L.out[i]}, x.options());
    float* pw = dW.data_ptr<float>();
    float* pb = db.data_ptr<float>();
    std::fill(pw, pw + L.out[i] * L.in[i], 0.f);
    std::fill(pb, pb + L.out[i], 0.f);
    for (int64_t th = 0; th < n_threads; ++th) {
      const float* src = acc.data() + th * per_thread;
      for (int64_t m = 0; m < L.out[i]; ++m)
        for (int64_t k = 0; k < L.in[i]; ++k) pw[m * L.in[i] + k] += src[w_off[i] + m * L.in_pad[i] + k];
      for (int64_t m = 0; m < L.out[i]; ++m) pb[m] += src[b_off[i] + m];
    }
    out.push_back(dW);
    out.push_back(db);
  }
  return out;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("mlp_forward", &mlp_forward, "tiled MLP forward: [y, hidden activations]");
  m.def("mlp_backward", &mlp_backward, "tiled MLP backward: [grad_x, dW_0, db_0, ...]");
}
