// sft3d's C++ CPU kernels (float32 and float64): the sparse convolutions' fused gather-GEMM-scatter,
// the submanifold kernel-map search, and single-pass versions of the decoder's and the loss's
// reductions over (voxels M, queries Q) mask logits. Each has a pure-PyTorch reference in
// sft3d/train (sparse.py, decoder.py, losses.py) that it is tested equal to.
//
// Sparse convolutions.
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
#include <cmath>
#include <limits>
#include <vector>

namespace {

constexpr int64_t ROW_BLOCK = 16;  // output rows that share one offset's weights while those sit in L1

// G rows' sums for one offset at once (CO known): G * CO / 8 independent accumulator chains, so the
// multiply-adds are not serialised by their latency, and each weight row loaded serves G rows.
template <typename T, int CO, int G>
inline void conv_group(const T* const* xr, T* const* o, const T* wk, int64_t ci) {
  T acc[G][CO];
  for (int g = 0; g < G; ++g)
    for (int j = 0; j < CO; ++j) acc[g][j] = o[g][j];
  for (int64_t c = 0; c < ci; ++c) {
    const T* wr = wk + c * CO;
    T a[G];
    for (int g = 0; g < G; ++g) a[g] = xr[g][c];
    for (int g = 0; g < G; ++g) {
_Pragma("omp simd")
      for (int j = 0; j < CO; ++j) acc[g][j] += a[g] * wr[j];
    }
  }
  for (int g = 0; g < G; ++g)
    for (int j = 0; j < CO; ++j) o[g][j] = acc[g][j];
}

// out[r] = sum_k x[tab[r,k]] @ w[k], CO output channels known at compile time (0: runtime `co`).
// Rows go in blocks of ROW_BLOCK, offsets outermost within a block: w[k] (C_in x C_out, at most 64 KB
// here) is read from memory once per block instead of once per row; the block's rows that have a pair
// at offset k are summed in groups (conv_group).
template <typename T, int CO>
void gather_conv_rows(const T* x, const int32_t* tab, const T* w, T* out, int64_t r0, int64_t r1, int64_t K,
                      int64_t ci, int64_t co_rt) {
  const int64_t co = CO > 0 ? CO : co_rt;
  constexpr int G = CO > 0 && CO <= 16 ? 4 : (CO > 0 && CO <= 48 ? 2 : 1);
  for (int64_t b0 = r0; b0 < r1; b0 += ROW_BLOCK) {
    const int64_t b1 = std::min(r1, b0 + ROW_BLOCK);
    T* ob = out + b0 * co;
    std::fill(ob, ob + (b1 - b0) * co, T(0));
    for (int64_t k = 0; k < K; ++k) {
      const T* wk = w + k * ci * co;
      const T* xs[ROW_BLOCK];
      T* os[ROW_BLOCK];
      int n = 0;
      for (int64_t r = b0; r < b1; ++r) {
        const int32_t i = tab[r * K + k];
        if (i < 0) continue;
        xs[n] = x + static_cast<int64_t>(i) * ci;
        os[n++] = out + r * co;
      }
      if constexpr (CO > 0) {
        int p = 0;
        for (; p + G <= n; p += G) conv_group<T, CO, G>(xs + p, os + p, wk, ci);
        for (; p < n; ++p) conv_group<T, CO, 1>(xs + p, os + p, wk, ci);
      } else {
        for (int p = 0; p < n; ++p)
          for (int64_t c = 0; c < ci; ++c) {
            const T a = xs[p][c];
            const T* wr = wk + c * co;
            T* o = os[p];
_Pragma("omp simd")
            for (int64_t j = 0; j < co; ++j) o[j] += a * wr[j];
          }
      }
    }
  }
}

// partial weight gradient of rows r0..r1 into gw (K, ci, co), which the caller zeroed. Offsets
// outermost, so gw[k] stays in L1 while the rows pass; pairs go in fours, so each load and store of a
// gw[k] row serves four multiply-adds.
template <typename T, int CO>
void weight_grad_rows(const T* x, const int32_t* tab, const T* g, T* gw, int64_t r0, int64_t r1, int64_t K,
                      int64_t ci, int64_t co_rt) {
  const int64_t co = CO > 0 ? CO : co_rt;
  for (int64_t k = 0; k < K; ++k) {
    T* gk = gw + k * ci * co;
    const T* xs[4];
    const T* gs[4];
    int n = 0;
    auto flush = [&](int m) {
      for (int64_t c = 0; c < ci; ++c) {
        T* row = gk + c * co;
        if (m == 4) {
          const T a0 = xs[0][c], a1 = xs[1][c], a2 = xs[2][c], a3 = xs[3][c];
          const T *g0 = gs[0], *g1 = gs[1], *g2 = gs[2], *g3 = gs[3];
_Pragma("omp simd")
          for (int64_t j = 0; j < co; ++j) row[j] += a0 * g0[j] + a1 * g1[j] + a2 * g2[j] + a3 * g3[j];
        } else {
          for (int p = 0; p < m; ++p) {
            const T a = xs[p][c];
            const T* gp = gs[p];
_Pragma("omp simd")
            for (int64_t j = 0; j < co; ++j) row[j] += a * gp[j];
          }
        }
      }
    };
    for (int64_t r = r0; r < r1; ++r) {
      const int32_t i = tab[r * K + k];
      if (i < 0) continue;
      xs[n] = x + static_cast<int64_t>(i) * ci;
      gs[n] = g + r * co;
      if (++n == 4) {
        flush(4);
        n = 0;
      }
    }
    if (n) flush(n);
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

// ---- decoder and loss reductions over (M, Q) logits, row-major: one pass, no (M, Q) temporaries.
// Rows (voxels) are split over threads; each thread sums into its own (rows of) accumulators in double,
// then the parts are added, so the result does not depend on the thread count beyond rounding.

// glibc's vector math library (libmvec) has SIMD versions of exp and log1p; <math.h> declares them
// only under -ffast-math, whose other licences (no NaN, reassociation everywhere) these kernels do not
// take. Declared here so that the loops marked `omp simd` below call the 8-wide versions
// (-fno-math-errno and -fno-trapping-math: they never read errno or trap on a floating-point exception).
#if defined(__x86_64__) && defined(__GLIBC__) && !defined(__FAST_MATH__)
extern "C" {
__attribute__((__simd__("notinbranch"))) float expf(float) noexcept;
__attribute__((__simd__("notinbranch"))) float log1pf(float) noexcept;
__attribute__((__simd__("notinbranch"))) double exp(double) noexcept;
__attribute__((__simd__("notinbranch"))) double log1p(double) noexcept;
}
#endif

namespace {
inline float vexp(float x) { return expf(x); }
inline double vexp(double x) { return exp(x); }
inline float vlog1p(float x) { return log1pf(x); }
inline double vlog1p(double x) { return log1p(x); }

// sigmoid and softplus of x from one exponential, e = exp(-|x|) (neither overflows)
// (selects between computed values, no branches: the loops stay vectorised)
template <typename T>
inline T sigmoid_of(T x, T e) {
  const T r = T(1) / (T(1) + e);
  const T er = e * r;
  return x >= T(0) ? r : er;
}
template <typename T>
inline T softplus_of(T x, T e) {
  const T l = vlog1p(e);
  const T pos = x > T(0) ? x : T(0);
  return pos + l;
}

int64_t n_parts(int64_t M) { return std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), (M + 4095) / 4096)); }
}  // namespace

// Per query q: the softmax over voxels of logits[:, q], as weights of xyz: (Q, 3) weighted centroids.
torch::Tensor softmax_centres(torch::Tensor logits, torch::Tensor xyz) {
  TORCH_CHECK(logits.dim() == 2 && logits.is_contiguous() && xyz.dim() == 2 && xyz.size(1) == 3 &&
                  xyz.is_contiguous() && xyz.size(0) == logits.size(0) && xyz.scalar_type() == logits.scalar_type(),
              "logits (M, Q) and xyz (M, 3), contiguous, one dtype");
  const int64_t M = logits.size(0), Q = logits.size(1);
  auto out = torch::empty({Q, 3}, logits.options());
  AT_DISPATCH_FLOATING_TYPES(logits.scalar_type(), "softmax_centres", [&] {
    const scalar_t* x = logits.data_ptr<scalar_t>();
    const scalar_t* p = xyz.data_ptr<scalar_t>();
    const int64_t P = n_parts(M), per = (M + P - 1) / P;
    std::vector<scalar_t> mx(P * Q, -std::numeric_limits<scalar_t>::infinity());
    at::parallel_for(0, P, 1, [&](int64_t a, int64_t b) {
      for (int64_t t = a; t < b; ++t) {
        scalar_t* m = mx.data() + t * Q;
        for (int64_t v = t * per; v < std::min(M, (t + 1) * per); ++v) {
          const scalar_t* xv = x + v * Q;
_Pragma("omp simd")
          for (int64_t q = 0; q < Q; ++q) m[q] = xv[q] > m[q] ? xv[q] : m[q];
        }
      }
    });
    std::vector<scalar_t> top(Q, -std::numeric_limits<scalar_t>::infinity());
    for (int64_t t = 0; t < P; ++t)
      for (int64_t q = 0; q < Q; ++q) top[q] = std::max(top[q], mx[t * Q + q]);
    // per part: sums of the weights, and of the weights times x, y, z (4 rows of Q)
    std::vector<double> acc(P * Q * 4, 0.0);
    at::parallel_for(0, P, 1, [&](int64_t a, int64_t b) {
      std::vector<scalar_t> w(Q);
      for (int64_t t = a; t < b; ++t) {
        double* sw = acc.data() + t * Q * 4;
        double *sx = sw + Q, *sy = sx + Q, *sz = sy + Q;
        for (int64_t v = t * per; v < std::min(M, (t + 1) * per); ++v) {
          const scalar_t* xv = x + v * Q;
          const double px = p[v * 3], py = p[v * 3 + 1], pz = p[v * 3 + 2];
_Pragma("omp simd")
          for (int64_t q = 0; q < Q; ++q) w[q] = vexp(xv[q] - top[q]);
_Pragma("omp simd")
          for (int64_t q = 0; q < Q; ++q) {
            const double wq = w[q];
            sw[q] += wq, sx[q] += wq * px, sy[q] += wq * py, sz[q] += wq * pz;
          }
        }
      }
    });
    scalar_t* o = out.data_ptr<scalar_t>();
    for (int64_t q = 0; q < Q; ++q) {
      double w = 0, cx = 0, cy = 0, cz = 0;
      for (int64_t t = 0; t < P; ++t) {
        const double* s = acc.data() + t * Q * 4;
        w += s[q], cx += s[Q + q], cy += s[2 * Q + q], cz += s[3 * Q + q];
      }
      o[q * 3] = scalar_t(cx / w), o[q * 3 + 1] = scalar_t(cy / w), o[q * 3 + 2] = scalar_t(cz / w);
    }
  });
  return out;
}

// (n_coarse, Q) mean of sigmoid(logits) over the stride-1 voxels of each coarse voxel (parent (M,) int64).
torch::Tensor pooled_probability(torch::Tensor logits, torch::Tensor parent, int64_t n_coarse) {
  TORCH_CHECK(logits.dim() == 2 && logits.is_contiguous() && parent.dim() == 1 && parent.size(0) == logits.size(0) &&
                  parent.scalar_type() == torch::kInt64 && parent.is_contiguous(),
              "logits (M, Q) and parent (M,) int64, contiguous");
  const int64_t M = logits.size(0), Q = logits.size(1);
  auto out = torch::zeros({n_coarse, Q}, logits.options());
  AT_DISPATCH_FLOATING_TYPES(logits.scalar_type(), "pooled_probability", [&] {
    const scalar_t* x = logits.data_ptr<scalar_t>();
    const int64_t* par = parent.data_ptr<int64_t>();
    std::vector<double> sums(n_coarse * Q, 0.0);
    std::vector<int64_t> counts(n_coarse, 0);
    for (int64_t v = 0; v < M; ++v) {
      TORCH_CHECK(par[v] >= 0 && par[v] < n_coarse, "parent out of range");
      counts[par[v]] += 1;
    }
    // threads take disjoint ranges of queries (columns), so no two write one sum
    at::parallel_for(0, Q, 16, [&](int64_t q0, int64_t q1) {
      for (int64_t v = 0; v < M; ++v) {
        double* s = sums.data() + par[v] * Q;
        const scalar_t* xv = x + v * Q;
_Pragma("omp simd")
        for (int64_t q = q0; q < q1; ++q) {
          const scalar_t e = vexp(-std::fabs(xv[q]));
          s[q] += double(sigmoid_of(xv[q], e));
        }
      }
    });
    scalar_t* o = out.data_ptr<scalar_t>();
    for (int64_t c = 0; c < n_coarse; ++c) {
      const double n = double(std::max<int64_t>(counts[c], 1));
      for (int64_t q = 0; q < Q; ++q) o[c * Q + q] = scalar_t(sums[c * Q + q] / n);
    }
  });
  return out;
}

// One decoder layer's loss sums, as losses._LayerTerms computes them with (M, Q) temporaries:
//   sp_sum[q]   = sum_v valid[v] softplus(x[v, q])      prob_sum[q] = sum_v valid[v] sigmoid(x[v, q])
//   seg_x[k, q] = sum_{v in k} x[v, q]                  seg_p[k, q] = sum_{v in k} sigmoid(x[v, q])
// with instance[v] in 0..K-1 (-1: in none; instance voxels are valid). Returns (sp_sum, prob_sum, seg_x, seg_p).
std::vector<torch::Tensor> layer_terms(torch::Tensor logits, torch::Tensor valid, torch::Tensor instance, int64_t K) {
  TORCH_CHECK(logits.dim() == 2 && logits.is_contiguous() && valid.dim() == 1 && valid.size(0) == logits.size(0) &&
                  valid.scalar_type() == logits.scalar_type() && valid.is_contiguous() && instance.dim() == 1 &&
                  instance.size(0) == logits.size(0) && instance.scalar_type() == torch::kInt64 && instance.is_contiguous(),
              "logits (M, Q), valid (M,) of its dtype, instance (M,) int64, contiguous");
  const int64_t M = logits.size(0), Q = logits.size(1);
  auto sp_sum = torch::empty({Q}, logits.options());
  auto prob_sum = torch::empty({Q}, logits.options());
  auto seg_x = torch::empty({K, Q}, logits.options());
  auto seg_p = torch::empty({K, Q}, logits.options());
  AT_DISPATCH_FLOATING_TYPES(logits.scalar_type(), "layer_terms", [&] {
    const scalar_t* x = logits.data_ptr<scalar_t>();
    const scalar_t* val = valid.data_ptr<scalar_t>();
    const int64_t* inst = instance.data_ptr<int64_t>();
    for (int64_t v = 0; v < M; ++v) TORCH_CHECK(inst[v] < K, "instance out of range");
    const int64_t P = n_parts(M), per = (M + P - 1) / P;
    const int64_t width = Q * (2 + 2 * K);  // per part: sp, prob, then seg_x and seg_p rows
    std::vector<double> acc(P * width, 0.0);
    at::parallel_for(0, P, 1, [&](int64_t a, int64_t b) {
      std::vector<scalar_t> sg(Q), sp_v(Q);
      for (int64_t t = a; t < b; ++t) {
        double* sp = acc.data() + t * width;
        double* pr = sp + Q;
        double* sx = pr + Q;
        double* spk = sx + K * Q;
        for (int64_t v = t * per; v < std::min(M, (t + 1) * per); ++v) {
          const scalar_t* xv = x + v * Q;
          const double w = val[v];
          const int64_t k = inst[v];
          if (w == 0.0 && k < 0) continue;
_Pragma("omp simd")
          for (int64_t q = 0; q < Q; ++q) {
            const scalar_t e = vexp(-std::fabs(xv[q]));
            sg[q] = sigmoid_of(xv[q], e);
            sp_v[q] = softplus_of(xv[q], e);
          }
          if (w != 0.0) {
_Pragma("omp simd")
            for (int64_t q = 0; q < Q; ++q) sp[q] += w * double(sp_v[q]), pr[q] += w * double(sg[q]);
          }
          if (k >= 0) {
            double* rx = sx + k * Q;
            double* rp = spk + k * Q;
_Pragma("omp simd")
            for (int64_t q = 0; q < Q; ++q) rx[q] += double(xv[q]), rp[q] += double(sg[q]);
          }
        }
      }
    });
    scalar_t* outs[2] = {sp_sum.data_ptr<scalar_t>(), prob_sum.data_ptr<scalar_t>()};
    for (int j = 0; j < 2; ++j)
      for (int64_t q = 0; q < Q; ++q) {
        double s = 0;
        for (int64_t t = 0; t < P; ++t) s += acc[t * width + j * Q + q];
        outs[j][q] = scalar_t(s);
      }
    scalar_t* segs[2] = {seg_x.data_ptr<scalar_t>(), seg_p.data_ptr<scalar_t>()};
    for (int j = 0; j < 2; ++j)
      for (int64_t i = 0; i < K * Q; ++i) {
        double s = 0;
        for (int64_t t = 0; t < P; ++t) s += acc[t * width + 2 * Q + j * K * Q + i];
        segs[j][i] = scalar_t(s);
      }
  });
  return {sp_sum, prob_sum, seg_x, seg_p};
}

// The gradient of sp_sum and prob_sum (the parts of layer_terms that carry one) w.r.t. the logits:
//   grad[v, q] = valid[v] (g_sp[q] sigmoid(x) + g_prob[q] sigmoid(x) (1 - sigmoid(x))).
torch::Tensor layer_terms_backward(torch::Tensor logits, torch::Tensor valid, torch::Tensor g_sp, torch::Tensor g_prob) {
  TORCH_CHECK(logits.is_contiguous() && valid.is_contiguous() && g_sp.is_contiguous() && g_prob.is_contiguous(),
              "contiguous tensors only");
  const int64_t M = logits.size(0), Q = logits.size(1);
  auto grad = torch::empty_like(logits);
  AT_DISPATCH_FLOATING_TYPES(logits.scalar_type(), "layer_terms_backward", [&] {
    const scalar_t* x = logits.data_ptr<scalar_t>();
    const scalar_t* val = valid.data_ptr<scalar_t>();
    const scalar_t* gs = g_sp.data_ptr<scalar_t>();
    const scalar_t* gp = g_prob.data_ptr<scalar_t>();
    scalar_t* g = grad.data_ptr<scalar_t>();
    at::parallel_for(0, M, 512, [&](int64_t a, int64_t b) {
      for (int64_t v = a; v < b; ++v) {
        const scalar_t w = val[v];
        const scalar_t* xv = x + v * Q;
        scalar_t* gv = g + v * Q;
        if (w == scalar_t(0)) {
          for (int64_t q = 0; q < Q; ++q) gv[q] = scalar_t(0);
          continue;
        }
_Pragma("omp simd")
        for (int64_t q = 0; q < Q; ++q) {
          const scalar_t s = sigmoid_of(xv[q], vexp(-std::fabs(xv[q])));
          gv[q] = w * (gs[q] * s + gp[q] * s * (scalar_t(1) - s));
        }
      }
    });
  });
  return grad;
}

// The decoder's locality term, in place: logits[v, q] -= w[q] * |xyz[v] - centres[q]| (metres; the
// distance summed directly, as cdist without its matmul shortcut).
void locality_apply_(torch::Tensor logits, torch::Tensor xyz, torch::Tensor centres, torch::Tensor w) {
  TORCH_CHECK(logits.dim() == 2 && logits.is_contiguous() && xyz.is_contiguous() && centres.is_contiguous() &&
                  w.is_contiguous() && xyz.size(0) == logits.size(0) && centres.size(0) == logits.size(1) &&
                  w.size(0) == logits.size(1) && xyz.scalar_type() == logits.scalar_type() &&
                  centres.scalar_type() == logits.scalar_type() && w.scalar_type() == logits.scalar_type(),
              "logits (M, Q), xyz (M, 3), centres (Q, 3), w (Q,): contiguous, one dtype");
  const int64_t M = logits.size(0), Q = logits.size(1);
  AT_DISPATCH_FLOATING_TYPES(logits.scalar_type(), "locality_apply_", [&] {
    scalar_t* x = logits.data_ptr<scalar_t>();
    const scalar_t* p = xyz.data_ptr<scalar_t>();
    const scalar_t* wq = w.data_ptr<scalar_t>();
    std::vector<scalar_t> cx(Q), cy(Q), cz(Q);
    const scalar_t* c = centres.data_ptr<scalar_t>();
    for (int64_t q = 0; q < Q; ++q) cx[q] = c[3 * q], cy[q] = c[3 * q + 1], cz[q] = c[3 * q + 2];
    at::parallel_for(0, M, 512, [&](int64_t a, int64_t b) {
      for (int64_t v = a; v < b; ++v) {
        const scalar_t px = p[3 * v], py = p[3 * v + 1], pz = p[3 * v + 2];
        scalar_t* xv = x + v * Q;
_Pragma("omp simd")
        for (int64_t q = 0; q < Q; ++q) {
          const scalar_t dx = px - cx[q], dy = py - cy[q], dz = pz - cz[q];
          xv[q] -= wq[q] * std::sqrt(dx * dx + dy * dy + dz * dz);
        }
      }
    });
  });
}

// Its gradient w.r.t. w: (Q,) -sum_v g[v, q] |xyz[v] - centres[q]|.
torch::Tensor locality_wgrad(torch::Tensor g, torch::Tensor xyz, torch::Tensor centres) {
  TORCH_CHECK(g.dim() == 2 && g.is_contiguous() && xyz.is_contiguous() && centres.is_contiguous(), "contiguous tensors only");
  const int64_t M = g.size(0), Q = g.size(1);
  auto out = torch::empty({Q}, g.options());
  AT_DISPATCH_FLOATING_TYPES(g.scalar_type(), "locality_wgrad", [&] {
    const scalar_t* gp = g.data_ptr<scalar_t>();
    const scalar_t* p = xyz.data_ptr<scalar_t>();
    const scalar_t* c = centres.data_ptr<scalar_t>();
    std::vector<scalar_t> cx(Q), cy(Q), cz(Q);
    for (int64_t q = 0; q < Q; ++q) cx[q] = c[3 * q], cy[q] = c[3 * q + 1], cz[q] = c[3 * q + 2];
    const int64_t P = n_parts(M), per = (M + P - 1) / P;
    std::vector<double> acc(P * Q, 0.0);
    at::parallel_for(0, P, 1, [&](int64_t a, int64_t b) {
      for (int64_t t = a; t < b; ++t) {
        double* s = acc.data() + t * Q;
        for (int64_t v = t * per; v < std::min(M, (t + 1) * per); ++v) {
          const scalar_t px = p[3 * v], py = p[3 * v + 1], pz = p[3 * v + 2];
          const scalar_t* gv = gp + v * Q;
_Pragma("omp simd")
          for (int64_t q = 0; q < Q; ++q) {
            const scalar_t dx = px - cx[q], dy = py - cy[q], dz = pz - cz[q];
            s[q] += double(gv[q] * std::sqrt(dx * dx + dy * dy + dz * dz));
          }
        }
      }
    });
    scalar_t* o = out.data_ptr<scalar_t>();
    for (int64_t q = 0; q < Q; ++q) {
      double sum = 0;
      for (int64_t t = 0; t < P; ++t) sum += acc[t * Q + q];
      o[q] = scalar_t(-sum);
    }
  });
  return out;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("locality_apply_", &locality_apply_, "logits -= w * distance, in place");
  m.def("locality_wgrad", &locality_wgrad, "the locality term's gradient w.r.t. w");
  m.def("softmax_centres", &softmax_centres, "(Q, 3) softmax-over-voxels weighted centroids");
  m.def("pooled_probability", &pooled_probability, "(n_coarse, Q) mean sigmoid per coarse voxel");
  m.def("layer_terms", &layer_terms, "one layer's loss sums in one pass");
  m.def("layer_terms_backward", &layer_terms_backward, "their gradient w.r.t. the logits");
  m.def("subm_table", &subm_table, "the (M, 27) submanifold gather table of one level");
  m.def("gather_conv", &gather_conv, "out[r] = sum_k x[tab[r,k]] @ w[k]");
  m.def("weight_grad", &weight_grad, "gw[k] = sum_r x[tab[r,k]]^T g[r]");
}
