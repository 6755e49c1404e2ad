// Multi-resolution hash encoding on the CPU: forward and backward in one pass per point and level.
//
// Same arithmetic as n3dr/nerf/encodings.py (HashEncoding): level l has resolution res[l];
// the first n_dense levels index their (res+1)^3 vertices densely, the others hash with
// (x * 1) ^ (y * 2654435761) ^ (z * 805459861) mod T (uint32 arithmetic); a vertex holds two
// features; trilinear weights; the level's output is scaled by level_weights[l].
//
// Shapes: x (N, 3) float32 in [0, 1]; table (L*T, 2) float32; res (L,) int32;
// level_weights (L,) float32; features (N, 2L) float32, level-major per point.
// The backward gives the table gradient (scattered per level: levels are split between threads,
// so no two threads write the same entry) and, on request, the gradient of x (per-thread
// partial sums, added at the end).

#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <cstdint>
#include <vector>

namespace {

struct Corners {
  uint32_t idx[8];
  float w[8];
  float frac[3];
};

inline void corners(const float* xp, int r, bool dense, uint32_t T, Corners& c) {
  int b[3];
  for (int a = 0; a < 3; ++a) {
    float pos = xp[a] * static_cast<float>(r);
    float fl = std::floor(pos);
    if (fl > static_cast<float>(r - 1)) fl = static_cast<float>(r - 1);
    if (fl < 0.0f) fl = 0.0f;
    b[a] = static_cast<int>(fl);
    c.frac[a] = pos - fl;
  }
  const uint32_t r1 = static_cast<uint32_t>(r + 1);
  for (int k = 0; k < 8; ++k) {
    const uint32_t vx = static_cast<uint32_t>(b[0] + (k & 1));
    const uint32_t vy = static_cast<uint32_t>(b[1] + ((k >> 1) & 1));
    const uint32_t vz = static_cast<uint32_t>(b[2] + ((k >> 2) & 1));
    uint32_t h;
    if (dense) {
      h = vx + vy * r1 + vz * r1 * r1;
    } else {
      h = (vx * 1u) ^ (vy * 2654435761u) ^ (vz * 805459861u);
      h &= (T - 1u);
    }
    c.idx[k] = h;
    const float wx = (k & 1) ? c.frac[0] : 1.0f - c.frac[0];
    const float wy = ((k >> 1) & 1) ? c.frac[1] : 1.0f - c.frac[1];
    const float wz = ((k >> 2) & 1) ? c.frac[2] : 1.0f - c.frac[2];
    c.w[k] = wx * wy * wz;
  }
}

void check(const torch::Tensor& x, const torch::Tensor& table, const torch::Tensor& res,
           const torch::Tensor& lw, int64_t T) {
  TORCH_CHECK(x.device().is_cpu() && x.dtype() == torch::kFloat32 && x.dim() == 2 && x.size(1) == 3 &&
                  x.is_contiguous(), "x must be a contiguous CPU float32 (N, 3) tensor");
  TORCH_CHECK(table.dtype() == torch::kFloat32 && table.dim() == 2 && table.size(1) == 2 && table.is_contiguous(),
              "table must be a contiguous float32 (L*T, 2) tensor");
  TORCH_CHECK(res.dtype() == torch::kInt32 && res.is_contiguous(), "res must be contiguous int32");
  TORCH_CHECK(lw.dtype() == torch::kFloat32 && lw.is_contiguous() && lw.numel() == res.numel(),
              "level_weights must be contiguous float32 (L,)");
  TORCH_CHECK(table.size(0) == res.numel() * T, "table rows must be L * T");
  TORCH_CHECK(T > 0 && (T & (T - 1)) == 0, "T must be a power of two");
}

}  // namespace

torch::Tensor hash_encode_forward(torch::Tensor x, torch::Tensor table, torch::Tensor res,
                                  torch::Tensor level_weights, int64_t n_dense, int64_t T) {
  check(x, table, res, level_weights, T);
  const int64_t N = x.size(0);
  const int L = static_cast<int>(res.numel());
  auto out = torch::empty({N, 2 * L}, x.options());
  const float* xp = x.data_ptr<float>();
  const float* tp = table.data_ptr<float>();
  const int* rp = res.data_ptr<int>();
  const float* wl = level_weights.data_ptr<float>();
  float* op = out.data_ptr<float>();
  at::parallel_for(0, N, 2048, [&](int64_t begin, int64_t end) {
    Corners c;
    for (int64_t n = begin; n < end; ++n) {
      for (int l = 0; l < L; ++l) {
        corners(xp + 3 * n, rp[l], l < n_dense, static_cast<uint32_t>(T), c);
        const float* lt = tp + 2 * static_cast<int64_t>(l) * T;
        float f0 = 0.0f, f1 = 0.0f;
        for (int k = 0; k < 8; ++k) {
          const float* e = lt + 2 * static_cast<int64_t>(c.idx[k]);
          f0 += c.w[k] * e[0];
          f1 += c.w[k] * e[1];
        }
        op[n * 2 * L + 2 * l] = f0 * wl[l];
        op[n * 2 * L + 2 * l + 1] = f1 * wl[l];
      }
    }
  });
  return out;
}

std::vector<torch::Tensor> hash_encode_backward(torch::Tensor grad, torch::Tensor x, torch::Tensor table,
                                                torch::Tensor res, torch::Tensor level_weights, int64_t n_dense,
                                                int64_t T, bool need_x_grad) {
  check(x, table, res, level_weights, T);
  const int64_t N = x.size(0);
  const int L = static_cast<int>(res.numel());
  TORCH_CHECK(grad.dtype() == torch::kFloat32 && grad.is_contiguous() && grad.size(0) == N && grad.size(1) == 2 * L,
              "grad must be contiguous float32 (N, 2L)");
  auto gtable = torch::zeros_like(table);
  const int nthreads = at::get_num_threads();
  auto gx_parts = need_x_grad ? torch::zeros({nthreads, N, 3}, x.options()) : torch::Tensor();
  const float* xp = x.data_ptr<float>();
  const float* tp = table.data_ptr<float>();
  const int* rp = res.data_ptr<int>();
  const float* wl = level_weights.data_ptr<float>();
  const float* gp = grad.data_ptr<float>();
  float* gtp = gtable.data_ptr<float>();
  float* gxp = need_x_grad ? gx_parts.data_ptr<float>() : nullptr;
  // one level per task: a level's table slice is written by one thread only
  at::parallel_for(0, L, 1, [&](int64_t lbegin, int64_t lend) {
    const int tid = at::get_thread_num();
    float* gx = need_x_grad ? gxp + static_cast<int64_t>(tid) * N * 3 : nullptr;
    Corners c;
    for (int64_t l = lbegin; l < lend; ++l) {
      const int r = rp[l];
      const float scale = wl[l];
      if (scale == 0.0f) continue;
      const float* lt = tp + 2 * l * T;
      float* lg = gtp + 2 * l * T;
      for (int64_t n = 0; n < N; ++n) {
        const float g0 = gp[n * 2 * L + 2 * l] * scale;
        const float g1 = gp[n * 2 * L + 2 * l + 1] * scale;
        if (g0 == 0.0f && g1 == 0.0f) continue;
        corners(xp + 3 * n, r, l < n_dense, static_cast<uint32_t>(T), c);
        float dfx = 0.0f, dfy = 0.0f, dfz = 0.0f;
        for (int k = 0; k < 8; ++k) {
          const int64_t e = 2 * static_cast<int64_t>(c.idx[k]);
          lg[e] += c.w[k] * g0;
          lg[e + 1] += c.w[k] * g1;
          if (gx) {
            const float dot = lt[e] * g0 + lt[e + 1] * g1;
            const float wx = (k & 1) ? c.frac[0] : 1.0f - c.frac[0];
            const float wy = ((k >> 1) & 1) ? c.frac[1] : 1.0f - c.frac[1];
            const float wz = ((k >> 2) & 1) ? c.frac[2] : 1.0f - c.frac[2];
            const float sx = (k & 1) ? 1.0f : -1.0f;
            const float sy = ((k >> 1) & 1) ? 1.0f : -1.0f;
            const float sz = ((k >> 2) & 1) ? 1.0f : -1.0f;
            dfx += dot * sx * wy * wz;
            dfy += dot * sy * wx * wz;
            dfz += dot * sz * wx * wy;
          }
        }
        if (gx) {
          const float rf = static_cast<float>(r);
          gx[3 * n] += dfx * rf;
          gx[3 * n + 1] += dfy * rf;
          gx[3 * n + 2] += dfz * rf;
        }
      }
    }
  });
  torch::Tensor gxs = need_x_grad ? gx_parts.sum(0) : torch::Tensor();
  return {gtable, gxs};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &hash_encode_forward, "hash encoding forward (CPU)");
  m.def("backward", &hash_encode_backward, "hash encoding backward (CPU)");
}
