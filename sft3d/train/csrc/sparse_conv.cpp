// Fused gather-GEMM-scatter for sft3d's sparse convolutions on CPU (float32 and float64).
//
// A conv is given as a table ``tab`` (R, K) int32: for output row r and kernel offset k, the input row
// it reads (-1: none). Every map sft3d builds (submanifold 3x3x3, kernel-2 stride-2 down and up) has at
// most one input row per (output row, offset) and at most one output row per (input row, offset), so
// the table and its transpose describe the conv and its input gradient exactly:
//
//   gather_conv(x, tab, w)[r] = sum_k x[tab[r, k]] @ w[k]          x (N, C_in), w (K, C_in, C_out)
//   weight_grad(x, tab, g)[k] = sum_r x[tab[r, k]]^T g[r]          g (R, C_out) -> (K, C_in, C_out)
//
// The forward is gather_conv(feats, table, weight); the input gradient is gather_conv(grad_out,
// transposed table, weight^T); the weight gradient is weight_grad(feats, table, grad_out). Rows are
// split over torch's intra-op threads; each output row accumulates in registers (the channel count
// is a template parameter for the common widths), so nothing is gathered into temporary matrices and
// nothing is scattered with atomics. The pure-PyTorch conv in sparse.py is the reference.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <vector>

namespace {

// out[r] = sum_k x[tab[r,k]] @ w[k], CO output channels known at compile time (0: runtime `co`).
template <typename T, int CO>
void gather_conv_rows(const T* x, const int32_t* tab, const T* w, T* out, int64_t r0, int64_t r1, int64_t K,
                      int64_t ci, int64_t co_rt) {
  const int64_t co = CO > 0 ? CO : co_rt;
  constexpr int BUF = CO > 0 ? CO : 1;
  std::vector<T> heap(CO > 0 ? 0 : co);
  T stack_acc[BUF];
  T* acc = CO > 0 ? stack_acc : heap.data();
  for (int64_t r = r0; r < r1; ++r) {
    for (int64_t j = 0; j < co; ++j) acc[j] = T(0);
    const int32_t* t = tab + r * K;
    for (int64_t k = 0; k < K; ++k) {
      const int32_t i = t[k];
      if (i < 0) continue;
      const T* xr = x + static_cast<int64_t>(i) * ci;
      const T* wk = w + k * ci * co;
      for (int64_t c = 0; c < ci; ++c) {
        const T a = xr[c];
        const T* wr = wk + c * co;
#pragma omp simd
        for (int64_t j = 0; j < co; ++j) acc[j] += a * wr[j];
      }
    }
    T* o = out + r * co;
    for (int64_t j = 0; j < co; ++j) o[j] = acc[j];
  }
}

// partial weight gradient of rows r0..r1 into gw (K, ci, co), which the caller zeroed.
template <typename T, int CO>
void weight_grad_rows(const T* x, const int32_t* tab, const T* g, T* gw, int64_t r0, int64_t r1, int64_t K,
                      int64_t ci, int64_t co_rt) {
  const int64_t co = CO > 0 ? CO : co_rt;
  for (int64_t r = r0; r < r1; ++r) {
    const int32_t* t = tab + r * K;
    const T* gr = g + r * co;
    for (int64_t k = 0; k < K; ++k) {
      const int32_t i = t[k];
      if (i < 0) continue;
      const T* xr = x + static_cast<int64_t>(i) * ci;
      T* gk = gw + k * ci * co;
      for (int64_t c = 0; c < ci; ++c) {
        const T a = xr[c];
        T* row = gk + c * co;
#pragma omp simd
        for (int64_t j = 0; j < co; ++j) row[j] += a * gr[j];
      }
    }
  }
}

template <typename T>
using RowsFn = void (*)(const T*, const int32_t*, const T*, T*, int64_t, int64_t, int64_t, int64_t, int64_t);

// The specialisation for a channel count (the widths sft3d's presets use), else the runtime loop.
template <typename T, template <typename, int> class Kernel>
RowsFn<T> pick(int64_t co);

template <typename T, int CO>
struct GatherConv {
  static void run(const T* a, const int32_t* b, const T* c, T* d, int64_t e, int64_t f, int64_t g, int64_t h,
                  int64_t i) {
    gather_conv_rows<T, CO>(a, b, c, d, e, f, g, h, i);
  }
};
template <typename T, int CO>
struct WeightGrad {
  static void run(const T* a, const int32_t* b, const T* c, T* d, int64_t e, int64_t f, int64_t g, int64_t h,
                  int64_t i) {
    weight_grad_rows<T, CO>(a, b, c, d, e, f, g, h, i);
  }
};

template <typename T, template <typename, int> class Kernel>
RowsFn<T> pick(int64_t co) {
  switch (co) {
    case 8: return &Kernel<T, 8>::run;
    case 16: return &Kernel<T, 16>::run;
    case 24: return &Kernel<T, 24>::run;
    case 32: return &Kernel<T, 32>::run;
    case 48: return &Kernel<T, 48>::run;
    case 64: return &Kernel<T, 64>::run;
    case 96: return &Kernel<T, 96>::run;
    case 128: return &Kernel<T, 128>::run;
    default: return &Kernel<T, 0>::run;
  }
}

void check_inputs(const torch::Tensor& x, const torch::Tensor& tab, const torch::Tensor& w) {
  TORCH_CHECK(x.device().is_cpu() && tab.device().is_cpu() && w.device().is_cpu(), "CPU tensors only");
  TORCH_CHECK(x.dim() == 2 && x.is_contiguous(), "x must be a contiguous (N, C) matrix");
  TORCH_CHECK(tab.dim() == 2 && tab.scalar_type() == torch::kInt32 && tab.is_contiguous(),
              "table must be a contiguous (R, K) int32 matrix");
  TORCH_CHECK(w.scalar_type() == x.scalar_type(), "x and w must have the same dtype");
}

}  // namespace

// out (R, co) = sum_k x[tab[:, k]] @ w[k]; w (K, ci, co).
torch::Tensor gather_conv(torch::Tensor x, torch::Tensor tab, torch::Tensor w) {
  check_inputs(x, tab, w);
  TORCH_CHECK(w.dim() == 3 && w.is_contiguous() && w.size(0) == tab.size(1) && w.size(1) == x.size(1),
              "w must be a contiguous (K, C_in, C_out) tensor matching the table and x");
  const int64_t R = tab.size(0), K = tab.size(1), ci = w.size(1), co = w.size(2);
  auto out = torch::empty({R, co}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "gather_conv", [&] {
    auto fn = pick<scalar_t, GatherConv>(co);
    const scalar_t* xp = x.data_ptr<scalar_t>();
    const int32_t* tp = tab.data_ptr<int32_t>();
    const scalar_t* wp = w.data_ptr<scalar_t>();
    scalar_t* op = out.data_ptr<scalar_t>();
    at::parallel_for(0, R, 256, [&](int64_t r0, int64_t r1) { fn(xp, tp, wp, op, r0, r1, K, ci, co); });
  });
  return out;
}

// (K, ci, co) = sum_r x[tab[r, k]]^T g[r]; x (N, ci), g (R, co).
torch::Tensor weight_grad(torch::Tensor x, torch::Tensor tab, torch::Tensor g) {
  check_inputs(x, tab, g);
  TORCH_CHECK(g.dim() == 2 && g.is_contiguous() && g.size(0) == tab.size(0), "g must be a contiguous (R, C_out) matrix");
  const int64_t R = tab.size(0), K = tab.size(1), ci = x.size(1), co = g.size(1);
  const int64_t n_chunks = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), (R + 1023) / 1024));
  auto parts = torch::zeros({n_chunks, K, ci, co}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "weight_grad", [&] {
    auto fn = pick<scalar_t, WeightGrad>(co);
    const scalar_t* xp = x.data_ptr<scalar_t>();
    const int32_t* tp = tab.data_ptr<int32_t>();
    const scalar_t* gp = g.data_ptr<scalar_t>();
    scalar_t* pp = parts.data_ptr<scalar_t>();
    const int64_t per = (R + n_chunks - 1) / n_chunks;
    at::parallel_for(0, n_chunks, 1, [&](int64_t c0, int64_t c1) {
      for (int64_t c = c0; c < c1; ++c) {
        const int64_t r0 = c * per, r1 = std::min(R, r0 + per);
        if (r0 < r1) fn(xp, tp, gp, pp + c * K * ci * co, r0, r1, K, ci, co);
      }
    });
  });
  return n_chunks == 1 ? parts[0] : parts.sum(0);
}

// The submanifold 3x3x3 gather table (M, 27) int32 of one level, as Geometry._build_subm defines it:
// tab[r, k] = the row whose key is keys[r] + delta(k) (-1: none). ``keys`` (M,) int64 in row order,
// ``sorted_keys`` (M,) ascending, ``perm`` (M,) int64 row of each sorted key (empty: sorted = rows),
// ``deltas`` (13,) int64 key offsets of the offsets k < 13 (k and 26 - k are mirrors: one search fills
// both), ``bits`` the spatial bits per axis. Neighbours across an axis' range are never paired.
torch::Tensor subm_table(torch::Tensor keys, torch::Tensor sorted_keys, torch::Tensor perm, torch::Tensor offsets,
                         int64_t bits) {
  TORCH_CHECK(keys.scalar_type() == torch::kInt64 && sorted_keys.scalar_type() == torch::kInt64 &&
                  perm.scalar_type() == torch::kInt64 && offsets.scalar_type() == torch::kInt64,
              "int64 tensors only");
  TORCH_CHECK(keys.is_contiguous() && sorted_keys.is_contiguous() && perm.is_contiguous() && offsets.is_contiguous(),
              "contiguous tensors only");
  TORCH_CHECK(offsets.dim() == 2 && offsets.size(0) == 13 && offsets.size(1) == 3, "offsets must be (13, 3)");
  const int64_t M = keys.size(0);
  const bool permuted = perm.numel() > 0;
  TORCH_CHECK(sorted_keys.size(0) == M && (!permuted || perm.size(0) == M), "keys, sorted keys and perm differ in length");
  auto tab = torch::full({M, 27}, -1, torch::dtype(torch::kInt32));
  const int64_t* kp = keys.data_ptr<int64_t>();
  const int64_t* sp = sorted_keys.data_ptr<int64_t>();
  const int64_t* pp = permuted ? perm.data_ptr<int64_t>() : nullptr;
  const int64_t* op = offsets.data_ptr<int64_t>();
  int32_t* tp = tab.data_ptr<int32_t>();
  const int64_t mask = (int64_t(1) << bits) - 1;
  int64_t delta[13];
  for (int k = 0; k < 13; ++k) delta[k] = (op[3 * k] << (2 * bits)) + (op[3 * k + 1] << bits) + op[3 * k + 2];
  at::parallel_for(0, M, 1024, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t key = kp[r];
      const int64_t axis[3] = {(key >> (2 * bits)) & mask, (key >> bits) & mask, key & mask};
      tp[r * 27 + 13] = static_cast<int32_t>(r);
      for (int k = 0; k < 13; ++k) {
        bool ok = true;
        for (int a = 0; a < 3; ++a) {
          const int64_t d = op[3 * k + a];
          if ((d < 0 && axis[a] < 1) || (d > 0 && axis[a] >= mask)) ok = false;
        }
        if (!ok) continue;
        const int64_t want = key + delta[k];
        const int64_t* hit = std::lower_bound(sp, sp + M, want);
        if (hit == sp + M || *hit != want) continue;
        const int64_t pos = hit - sp;
        const int64_t row = permuted ? pp[pos] : pos;
        tp[r * 27 + k] = static_cast<int32_t>(row);       // in = out + d
        tp[row * 27 + (26 - k)] = static_cast<int32_t>(r);  // its mirror: in = out - d (one writer per cell)
      }
    }
  });
  return tab;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("subm_table", &subm_table, "the (M, 27) submanifold gather table of one level");
  m.def("gather_conv", &gather_conv, "out[r] = sum_k x[tab[r,k]] @ w[k]");
  m.def("weight_grad", &weight_grad, "gw[k] = sum_r x[tab[r,k]]^T g[r]");
}
