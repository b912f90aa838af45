// Winograd F(m x m, 3x3) convolutions, m = 2 or 4 (forward, input gradient, kernel gradient) in
// AVX2 + FMA, fp32, one image batch: x (N, H, W, Ci) NHWC, kernel (3, 3, Ci, Co) HWIO, y (N, Ho, Wo,
// Co), stride 1, any top/left pads (rows and columns outside the image read as zero). Included by
// _onednn_conv.cc, which exposes it as XLA FFI handlers (conv impl "winograd_native",
// sonnet_jax/ops/onednn.py). Lavin and Gray 2016: Y = A^T [(G k G^T) (.) (B^T d B)] A per m x m
// output tile, with a = m + 2 input rows and columns per tile and a^2 transform points. The tiles
// (image, tile row, tile column, flattened) are cut into blocks of tb; per block and OpenMP thread:
// the input transform into V[a^2][tb][Ci] (cache-resident), one GEMM M[p] = V[p] U[p] per point
// with a 6 x 16 register-blocked FMA kernel, the output transform back to pixels. The input
// gradient is the same forward on dL/dy with the kernel flipped in space and Ci, Co swapped; the
// kernel gradient sums dU[p] += V[p]^T (A dY A^T)[p] per thread and maps dU back with G^T dU G.
// Needs Ci and Co in multiples of 16; the caller checks that the CPU has AVX2 + FMA.
#pragma once
#include <immintrin.h>
#include <omp.h>

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <vector>

#pragma GCC push_options
#pragma GCC target("avx2,fma")

namespace wino {

// C(r, 0:16) (+)= sum_k A(r, k) B(k, 0:16) for r < R; A(r, k) = a[r * ars + k * aks]
template <int R, bool ACC>
inline void mk(const float* a, int64_t ars, int64_t aks, const float* b, int64_t ldb, float* c, int64_t ldc,
               int64_t K) {
  __m256 acc0[R], acc1[R];
#pragma GCC unroll 8
  for (int r = 0; r < R; r++) {
    if (ACC) {
      acc0[r] = _mm256_loadu_ps(c + r * ldc);
      acc1[r] = _mm256_loadu_ps(c + r * ldc + 8);
    } else {
      acc0[r] = _mm256_setzero_ps();
      acc1[r] = _mm256_setzero_ps();
    }
  }
  for (int64_t k = 0; k < K; k++) {
    __m256 b0 = _mm256_loadu_ps(b + k * ldb), b1 = _mm256_loadu_ps(b + k * ldb + 8);
    const float* ak = a + k * aks;
#pragma GCC unroll 8
    for (int r = 0; r < R; r++) {
      __m256 av = _mm256_broadcast_ss(ak + r * ars);
      acc0[r] = _mm256_fmadd_ps(av, b0, acc0[r]);
      acc1[r] = _mm256_fmadd_ps(av, b1, acc1[r]);
    }
  }
#pragma GCC unroll 8
  for (int r = 0; r < R; r++) {
    _mm256_storeu_ps(c + r * ldc, acc0[r]);
    _mm256_storeu_ps(c + r * ldc + 8, acc1[r]);
  }
}

// C (M x N) (+)= A (M x K) B (K x N), N a multiple of 16
template <bool ACC>
inline void gemm(int64_t M, int64_t N, int64_t K, const float* a, int64_t ars, int64_t aks, const float* b,
                 int64_t ldb, float* c, int64_t ldc) {
  for (int64_t c0 = 0; c0 < N; c0 += 16) {
    int64_t r0 = 0;
    for (; r0 + 6 <= M; r0 += 6) mk<6, ACC>(a + r0 * ars, ars, aks, b + c0, ldb, c + r0 * ldc + c0, ldc, K);
    const float* ar = a + r0 * ars;
    float* cr = c + r0 * ldc + c0;
    switch (M - r0) {
      case 5: mk<5, ACC>(ar, ars, aks, b + c0, ldb, cr, ldc, K); break;
      case 4: mk<4, ACC>(ar, ars, aks, b + c0, ldb, cr, ldc, K); break;
      case 3: mk<3, ACC>(ar, ars, aks, b + c0, ldb, cr, ldc, K); break;
      case 2: mk<2, ACC>(ar, ars, aks, b + c0, ldb, cr, ldc, K); break;
      case 1: mk<1, ACC>(ar, ars, aks, b + c0, ldb, cr, ldc, K); break;
      default: break;
    }
  }
}

struct Geo {
  int64_t n, h, w, ci, co, ho, wo, pt, pl;  // input n x h x w x ci, output n x ho x wo x co, pads top/left
  int m;                                    // output tile size: 2 or 4
  int64_t th() const { return (ho + m - 1) / m; }
  int64_t tw() const { return (wo + m - 1) / m; }
  int64_t tiles() const { return n * th() * tw(); }
  int a() const { return m + 2; }
  int points() const { return a() * a(); }
  int tb() const { return m == 2 ? 36 : 24; }  // tiles per block (measured on a 2-core Zen 3 EPYC)  // tiles per block: the block's V and M stay in L2
};

// The 1-D transforms, applied to a vectors of 8 channels. B^T d (input):
template <int m>
inline void bt(const __m256* d, __m256* u);
template <>
inline void bt<2>(const __m256* d, __m256* u) {
  u[0] = _mm256_sub_ps(d[0], d[2]);
  u[1] = _mm256_add_ps(d[1], d[2]);
  u[2] = _mm256_sub_ps(d[2], d[1]);
  u[3] = _mm256_sub_ps(d[1], d[3]);
}
template <>
inline void bt<4>(const __m256* d, __m256* u) {
  const __m256 c2 = _mm256_set1_ps(2.f), c4 = _mm256_set1_ps(4.f), c5 = _mm256_set1_ps(5.f);
  __m256 p = _mm256_fnmadd_ps(c4, d[2], d[4]);  // d4 - 4 d2
  __m256 q = _mm256_fnmadd_ps(c4, d[1], d[3]);  // d3 - 4 d1
  __m256 r = _mm256_sub_ps(d[4], d[2]);
  __m256 s = _mm256_mul_ps(c2, _mm256_sub_ps(d[3], d[1]));
  u[0] = _mm256_fmadd_ps(c4, d[0], _mm256_fnmadd_ps(c5, d[2], d[4]));
  u[1] = _mm256_add_ps(p, q);
  u[2] = _mm256_sub_ps(p, q);
  u[3] = _mm256_add_ps(r, s);
  u[4] = _mm256_sub_ps(r, s);
  u[5] = _mm256_fmadd_ps(c4, d[1], _mm256_fnmadd_ps(c5, d[3], d[5]));
}
// A^T v (output: a -> m)
template <int m>
inline void at(const __m256* v, __m256* y);
template <>
inline void at<2>(const __m256* v, __m256* y) {
  y[0] = _mm256_add_ps(_mm256_add_ps(v[0], v[1]), v[2]);
  y[1] = _mm256_sub_ps(_mm256_sub_ps(v[1], v[2]), v[3]);
}
template <>
inline void at<4>(const __m256* v, __m256* y) {
  const __m256 c2 = _mm256_set1_ps(2.f), c4 = _mm256_set1_ps(4.f), c8 = _mm256_set1_ps(8.f);
  __m256 s12 = _mm256_add_ps(v[1], v[2]), d12 = _mm256_sub_ps(v[1], v[2]);
  __m256 s34 = _mm256_add_ps(v[3], v[4]), d34 = _mm256_sub_ps(v[3], v[4]);
  y[0] = _mm256_add_ps(_mm256_add_ps(v[0], s12), s34);
  y[1] = _mm256_fmadd_ps(c2, d34, d12);
  y[2] = _mm256_fmadd_ps(c4, s34, s12);
  y[3] = _mm256_add_ps(_mm256_fmadd_ps(c8, d34, d12), v[5]);
}
// A e (the transposed output transform, for dL/dy: m -> a)
template <int m>
inline void ae(const __m256* e, __m256* v);
template <>
inline void ae<2>(const __m256* e, __m256* v) {
  v[0] = e[0];
  v[1] = _mm256_add_ps(e[0], e[1]);
  v[2] = _mm256_sub_ps(e[0], e[1]);
  v[3] = _mm256_sub_ps(_mm256_setzero_ps(), e[1]);
}
template <>
inline void ae<4>(const __m256* e, __m256* v) {
  const __m256 c2 = _mm256_set1_ps(2.f), c4 = _mm256_set1_ps(4.f), c8 = _mm256_set1_ps(8.f);
  __m256 s02 = _mm256_add_ps(e[0], e[2]), s13 = _mm256_add_ps(e[1], e[3]);
  __m256 q02 = _mm256_fmadd_ps(c4, e[2], e[0]), q13 = _mm256_fmadd_ps(c8, e[3], _mm256_mul_ps(c2, e[1]));
  v[0] = e[0];
  v[1] = _mm256_add_ps(s02, s13);
  v[2] = _mm256_sub_ps(s02, s13);
  v[3] = _mm256_add_ps(q02, q13);
  v[4] = _mm256_sub_ps(q02, q13);
  v[5] = e[3];
}

inline void tile_of(const Geo& g, int64_t id, int64_t* b, int64_t* ty, int64_t* tx) {
  const int64_t per = g.th() * g.tw(), r = id % per;
  *b = id / per;
  *ty = r / g.tw();
  *tx = r % g.tw();
}

// V[p][t][c] = (B^T d B)[p] for the tiles t0 .. t0 + nt of x (zero outside the image)
template <int m>
inline void input_transform(const Geo& g, const float* x, int64_t t0, int nt, float* V) {
  constexpr int a = m + 2;
  const int64_t C = g.ci, ps = (int64_t)g.tb() * C;
  const __m256 z = _mm256_setzero_ps();
  for (int t = 0; t < nt; t++) {
    int64_t b, ty, tx;
    tile_of(g, t0 + t, &b, &ty, &tx);
    const int64_t y0 = m * ty - g.pt, x0 = m * tx - g.pl;
    bool rin[a], cin[a];
    for (int i = 0; i < a; i++) {
      rin[i] = y0 + i >= 0 && y0 + i < g.h;
      cin[i] = x0 + i >= 0 && x0 + i < g.w;
    }
    const float* base = x + ((b * g.h + y0) * g.w + x0) * C;
    float* o = V + (int64_t)t * C;
    for (int64_t c = 0; c < C; c += 8) {
      __m256 u[a][a];  // u = B^T d, column by column
      for (int j = 0; j < a; j++) {
        __m256 d[a];
        for (int i = 0; i < a; i++)
          d[i] = (rin[i] && cin[j]) ? _mm256_loadu_ps(base + (i * g.w + j) * C + c) : z;
        __m256 col[a];
        bt<m>(d, col);
        for (int i = 0; i < a; i++) u[i][j] = col[i];
      }
      for (int i = 0; i < a; i++) {  // (B^T d) B, row by row
        __m256 v[a];
        bt<m>(u[i], v);
        for (int j = 0; j < a; j++) _mm256_storeu_ps(o + (a * i + j) * ps + c, v[j]);
      }
    }
  }
}

// y tiles = A^T M A, cropped to ho x wo
template <int m>
inline void output_transform(const Geo& g, const float* M, int64_t t0, int nt, float* y) {
  constexpr int a = m + 2;
  const int64_t C = g.co, ps = (int64_t)g.tb() * C;
  for (int t = 0; t < nt; t++) {
    int64_t b, ty, tx;
    tile_of(g, t0 + t, &b, &ty, &tx);
    const int64_t oy = m * ty, ox = m * tx;
    const int rows = (int)std::min<int64_t>(m, g.ho - oy), cols = (int)std::min<int64_t>(m, g.wo - ox);
    float* out = y + ((b * g.ho + oy) * g.wo + ox) * C;
    const float* mt = M + (int64_t)t * C;
    for (int64_t c = 0; c < C; c += 8) {
      __m256 s[m][a];  // A^T M, column by column
      for (int j = 0; j < a; j++) {
        __m256 v[a], r[m];
        for (int i = 0; i < a; i++) v[i] = _mm256_loadu_ps(mt + (a * i + j) * ps + c);
        at<m>(v, r);
        for (int i = 0; i < m; i++) s[i][j] = r[i];
      }
      for (int i = 0; i < rows; i++) {
        __m256 r[m];
        at<m>(s[i], r);
        for (int j = 0; j < cols; j++) _mm256_storeu_ps(out + (i * g.wo + j) * C + c, r[j]);
      }
    }
  }
}

// dM[p][t][co] = (A dY A^T)[p] from the m x m tiles of dy (zero outside ho x wo)
template <int m>
inline void grad_output_transform(const Geo& g, const float* dy, int64_t t0, int nt, float* dM) {
  constexpr int a = m + 2;
  const int64_t C = g.co, ps = (int64_t)g.tb() * C;
  const __m256 z = _mm256_setzero_ps();
  for (int t = 0; t < nt; t++) {
    int64_t b, ty, tx;
    tile_of(g, t0 + t, &b, &ty, &tx);
    const int64_t oy = m * ty, ox = m * tx;
    const int rows = (int)std::min<int64_t>(m, g.ho - oy), cols = (int)std::min<int64_t>(m, g.wo - ox);
    const float* in = dy + ((b * g.ho + oy) * g.wo + ox) * C;
    float* o = dM + (int64_t)t * C;
    for (int64_t c = 0; c < C; c += 8) {
      __m256 q[a][m];  // A e, column by column
      for (int j = 0; j < m; j++) {
        __m256 e[m], v[a];
        for (int i = 0; i < m; i++) e[i] = (i < rows && j < cols) ? _mm256_loadu_ps(in + (i * g.wo + j) * C + c) : z;
        ae<m>(e, v);
        for (int i = 0; i < a; i++) q[i][j] = v[i];
      }
      for (int i = 0; i < a; i++) {
        __m256 v[a];
        ae<m>(q[i], v);
        for (int j = 0; j < a; j++) _mm256_storeu_ps(o + (a * i + j) * ps + c, v[j]);
      }
    }
  }
}

// G (a x 3) of F(m, 3), in double
inline const double* gmat(int m) {
  static const double g2[4 * 3] = {1, 0, 0, .5, .5, .5, .5, -.5, .5, 0, 0, 1};
  static const double g4[6 * 3] = {1. / 4,  0,        0,       -1. / 6, -1. / 6, -1. / 6,
                                   -1. / 6, 1. / 6,   -1. / 6, 1. / 24, 1. / 12, 1. / 6,
                                   1. / 24, -1. / 12, 1. / 6,  0,       0,       1};
  return m == 2 ? g2 : g4;
}

// U[p][i][o] = (G k G^T)[p] of k[a][b][ci][co]; flip: of k[2-a][2-b][o][i] (the input gradient's kernel)
inline void kernel_transform(const float* k, int64_t ci, int64_t co, bool flip, int m, float* U) {
  const int a = m + 2;
  const double* G = gmat(m);
  const int64_t CI = flip ? co : ci, CO = flip ? ci : co;
  for (int64_t i = 0; i < CI; i++)
    for (int64_t o = 0; o < CO; o++) {
      double kk[3][3], u[6][3];
      for (int r = 0; r < 3; r++)
        for (int s = 0; s < 3; s++)
          kk[r][s] = flip ? k[(((2 - r) * 3 + (2 - s)) * ci + o) * co + i] : k[((r * 3 + s) * ci + i) * co + o];
      for (int p = 0; p < a; p++)
        for (int s = 0; s < 3; s++) u[p][s] = G[p * 3] * kk[0][s] + G[p * 3 + 1] * kk[1][s] + G[p * 3 + 2] * kk[2][s];
      for (int p = 0; p < a; p++)
        for (int q = 0; q < a; q++)
          U[((int64_t)(a * p + q) * CI + i) * CO + o] =
              (float)(u[p][0] * G[q * 3] + u[p][1] * G[q * 3 + 1] + u[p][2] * G[q * 3 + 2]);
    }
}

template <int m>
inline void fwd_t(const Geo& g, const float* x, const float* U, float* y) {
  const int P = g.points(), TB = g.tb();
  const int64_t T = g.tiles(), nb = (T + TB - 1) / TB;
#pragma omp parallel
  {
    std::vector<float> V((size_t)P * TB * g.ci), M((size_t)P * TB * g.co);
#pragma omp for schedule(static)
    for (int64_t blk = 0; blk < nb; blk++) {
      const int64_t t0 = blk * TB;
      const int nt = (int)std::min<int64_t>(TB, T - t0);
      input_transform<m>(g, x, t0, nt, V.data());
      for (int p = 0; p < P; p++)
        gemm<false>(nt, g.co, g.ci, V.data() + (int64_t)p * TB * g.ci, g.ci, 1, U + (int64_t)p * g.ci * g.co, g.co,
                    M.data() + (int64_t)p * TB * g.co, g.co);
      output_transform<m>(g, M.data(), t0, nt, y);
    }
  }
}

// y = conv(x, U), U from kernel_transform with the same m
inline void fwd(const Geo& g, const float* x, const float* U, float* y) {
  if (g.m == 4)
    fwd_t<4>(g, x, U, y);
  else
    fwd_t<2>(g, x, U, y);
}

template <int m>
inline void wgrad_t(const Geo& g, const float* x, const float* dy, float* dk) {
  constexpr int a = m + 2;
  const int P = g.points(), TB = g.tb();
  const int64_t T = g.tiles(), nb = (T + TB - 1) / TB, S = g.ci * g.co, UC = (int64_t)P * S;
  const int nth = omp_get_max_threads();
  std::vector<float> dU((size_t)nth * UC, 0.f);
#pragma omp parallel num_threads(nth)
  {
    std::vector<float> V((size_t)P * TB * g.ci), M((size_t)P * TB * g.co);
    float* acc = dU.data() + (size_t)omp_get_thread_num() * UC;
#pragma omp for schedule(static)
    for (int64_t blk = 0; blk < nb; blk++) {
      const int64_t t0 = blk * TB;
      const int nt = (int)std::min<int64_t>(TB, T - t0);
      input_transform<m>(g, x, t0, nt, V.data());
      grad_output_transform<m>(g, dy, t0, nt, M.data());
      for (int p = 0; p < P; p++)
        gemm<true>(g.ci, g.co, nt, V.data() + (int64_t)p * TB * g.ci, 1, g.ci, M.data() + (int64_t)p * TB * g.co,
                   g.co, acc + (int64_t)p * S, g.co);
    }
  }
  // dk = G^T (sum over threads of dU) G, in double
  const double* G = gmat(m);
#pragma omp parallel for schedule(static)
  for (int64_t e = 0; e < S; e++) {
    double u[a][a], v[3][a];
    for (int p = 0; p < a * a; p++) {
      double s = 0;
      for (int t = 0; t < nth; t++) s += dU[(size_t)t * UC + (int64_t)p * S + e];
      u[p / a][p % a] = s;
    }
    for (int r = 0; r < 3; r++)
      for (int q = 0; q < a; q++) {
        double s = 0;
        for (int p = 0; p < a; p++) s += G[p * 3 + r] * u[p][q];
        v[r][q] = s;
      }
    for (int r = 0; r < 3; r++)
      for (int c = 0; c < 3; c++) {
        double s = 0;
        for (int q = 0; q < a; q++) s += v[r][q] * G[q * 3 + c];
        dk[(r * 3 + c) * S + e] = (float)s;
      }
  }
}

// dk[a][b][ci][co] = d loss / d k from x and dy = d loss / d y
inline void wgrad(const Geo& g, const float* x, const float* dy, float* dk) {
  if (g.m == 4)
    wgrad_t<4>(g, x, dy, dk);
  else
    wgrad_t<2>(g, x, dy, dk);
}

}  // namespace wino

#pragma GCC pop_options
