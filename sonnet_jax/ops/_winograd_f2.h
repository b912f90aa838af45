// Winograd F(2x2, 3x3) convolution (forward, input gradient, kernel gradient) in AVX2 + FMA,
// fp32, one image batch x (N, H, W, Ci) NHWC, kernel (3, 3, Ci, Co) HWIO, y (N, Ho, Wo, Co), stride
// 1, any top/left pads (rows and columns outside the image read as zero). Included by
// _onednn_conv.cc, which exposes it as XLA FFI handlers (conv impl "winograd_native",
// sonnet_jax/ops/onednn.py). Lavin and Gray 2016: Y = A^T [(G k G^T) (.) (B^T d B)] A per 2x2 output
// tile. The tiles (image, tile row, tile column, flattened) are cut into blocks of TB; per block and
// OpenMP thread: the input transform into V[16][TB][Ci] (cache-resident), 16 GEMMs
// M[p] = V[p] U[p] with a 6 x 16 register-blocked FMA kernel, the output transform back to pixels.
// The input gradient is the same forward on dL/dy with the flipped, transposed kernel; the kernel
// gradient sums dU[p] += V[p]^T (A dY A^T)[p] per thread and maps dU back with G^T dU G. Needs
// Ci and Co multiples of 16 (:func:`winograd_native_fits`); the caller checks the CPU has AVX2 + FMA.
#pragma once
#include <immintrin.h>
#include <omp.h>
#include <cstdint>
#include <cstring>
#include <vector>
#include <algorithm>

#pragma GCC push_options
#pragma GCC target("avx2,fma")

namespace wino {

constexpr int TB = 24;  // tiles per block

// C(r, 0:16) (+)= sum_k A(r, k) B(k, 0:16) for r < R; A(r,k) = a[r*ars + k*aks]
template <int R, bool ACC>
inline void mk(const float* a, int64_t ars, int64_t aks, const float* b, int64_t ldb, float* c, int64_t ldc, int64_t K) {
  __m256 acc0[R], acc1[R];
#pragma GCC unroll 8
  for (int r = 0; r < R; r++) {
    if (ACC) { acc0[r] = _mm256_loadu_ps(c + r * ldc); acc1[r] = _mm256_loadu_ps(c + r * ldc + 8); }
    else { acc0[r] = _mm256_setzero_ps(); acc1[r] = _mm256_setzero_ps(); }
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
  for (int r = 0; r < R; r++) { _mm256_storeu_ps(c + r * ldc, acc0[r]); _mm256_storeu_ps(c + r * ldc + 8, acc1[r]); }
}

template <bool ACC>
inline void gemm(int64_t M, int64_t N, int64_t K, const float* a, int64_t ars, int64_t aks, const float* b, int64_t ldb,
                 float* c, int64_t ldc) {
  for (int64_t c0 = 0; c0 < N; c0 += 16) {
    int64_t r0 = 0;
    for (; r0 + 6 <= M; r0 += 6) mk<6, ACC>(a + r0 * ars, ars, aks, b + c0, ldb, c + r0 * ldc + c0, ldc, K);
    switch (M - r0) {
      case 5: mk<5, ACC>(a + r0 * ars, ars, aks, b + c0, ldb, c + r0 * ldc + c0, ldc, K); break;
      case 4: mk<4, ACC>(a + r0 * ars, ars, aks, b + c0, ldb, c + r0 * ldc + c0, ldc, K); break;
      case 3: mk<3, ACC>(a + r0 * ars, ars, aks, b + c0, ldb, c + r0 * ldc + c0, ldc, K); break;
      case 2: mk<2, ACC>(a + r0 * ars, ars, aks, b + c0, ldb, c + r0 * ldc + c0, ldc, K); break;
      case 1: mk<1, ACC>(a + r0 * ars, ars, aks, b + c0, ldb, c + r0 * ldc + c0, ldc, K); break;
      default: break;
    }
  }
}

struct Geo {
  int64_t n, h, w, ci, co, ho, wo, pt, pl;  // input n x h x w x ci, output n x ho x wo x co, pads top/left
  int64_t th() const { return (ho + 1) / 2; }
  int64_t tw() const { return (wo + 1) / 2; }
  int64_t tiles() const { return n * th() * tw(); }
};

// V[p][t][c] for the tiles t0..t0+nt of input x (zero outside the image)
inline void input_transform(const Geo& g, const float* x, int64_t t0, int nt, float* V) {
  const int64_t th = g.th(), tw = g.tw(), C = g.ci, ps = (int64_t)TB * C;
  const __m256 z = _mm256_setzero_ps();
  for (int t = 0; t < nt; t++) {
    int64_t id = t0 + t, b = id / (th * tw), r = id % (th * tw), ty = r / tw, tx = r % tw;
    int64_t y0 = 2 * ty - g.pt, x0 = 2 * tx - g.pl;
    const float* rows[4];
    bool rin[4], cin[4];
    for (int i = 0; i < 4; i++) {
      rin[i] = (y0 + i >= 0 && y0 + i < g.h);
      cin[i] = (x0 + i >= 0 && x0 + i < g.w);
      rows[i] = x + ((b * g.h + (y0 + i)) * g.w + x0) * C;
    }
    for (int64_t c = 0; c < C; c += 8) {
      __m256 d[4][4];
      for (int i = 0; i < 4; i++)
        for (int j = 0; j < 4; j++) d[i][j] = (rin[i] && cin[j]) ? _mm256_loadu_ps(rows[i] + j * C + c) : z;
      __m256 u[4][4];  // B^T d (rows)
      for (int j = 0; j < 4; j++) {
        u[0][j] = _mm256_sub_ps(d[0][j], d[2][j]);
        u[1][j] = _mm256_add_ps(d[1][j], d[2][j]);
        u[2][j] = _mm256_sub_ps(d[2][j], d[1][j]);
        u[3][j] = _mm256_sub_ps(d[1][j], d[3][j]);
      }
      float* o = V + (int64_t)t * C + c;
      for (int i = 0; i < 4; i++) {  // (B^T d) B (columns)
        _mm256_storeu_ps(o + (4 * i + 0) * ps, _mm256_sub_ps(u[i][0], u[i][2]));
        _mm256_storeu_ps(o + (4 * i + 1) * ps, _mm256_add_ps(u[i][1], u[i][2]));
        _mm256_storeu_ps(o + (4 * i + 2) * ps, _mm256_sub_ps(u[i][2], u[i][1]));
        _mm256_storeu_ps(o + (4 * i + 3) * ps, _mm256_sub_ps(u[i][1], u[i][3]));
      }
    }
  }
}

// y tiles from M[p][t][co]: Y = A^T M A, cropped to ho x wo
inline void output_transform(const Geo& g, const float* M, int64_t t0, int nt, float* y) {
  const int64_t th = g.th(), tw = g.tw(), C = g.co, ps = (int64_t)TB * C;
  for (int t = 0; t < nt; t++) {
    int64_t id = t0 + t, b = id / (th * tw), r = id % (th * tw), ty = r / tw, tx = r % tw;
    int64_t oy = 2 * ty, ox = 2 * tx;
    bool r1 = oy + 1 < g.ho, c1 = ox + 1 < g.wo;
    float* out = y + ((b * g.ho + oy) * g.wo + ox) * C;
    const float* m = M + (int64_t)t * C;
    for (int64_t c = 0; c < C; c += 8) {
      __m256 s[2][4];
      for (int j = 0; j < 4; j++) {
        __m256 m0 = _mm256_loadu_ps(m + (0 + j) * ps + c), m1 = _mm256_loadu_ps(m + (4 + j) * ps + c);
        __m256 m2 = _mm256_loadu_ps(m + (8 + j) * ps + c), m3 = _mm256_loadu_ps(m + (12 + j) * ps + c);
        s[0][j] = _mm256_add_ps(_mm256_add_ps(m0, m1), m2);
        s[1][j] = _mm256_sub_ps(_mm256_sub_ps(m1, m2), m3);
      }
      for (int i = 0; i < 2; i++) {
        if (i == 1 && !r1) break;
        float* o = out + i * g.wo * C + c;
        _mm256_storeu_ps(o, _mm256_add_ps(_mm256_add_ps(s[i][0], s[i][1]), s[i][2]));
        if (c1) _mm256_storeu_ps(o + C, _mm256_sub_ps(_mm256_sub_ps(s[i][1], s[i][2]), s[i][3]));
      }
    }
  }
}

// dM[p][t][co] = A dY A^T from the 2x2 tiles of dy (zero outside ho x wo)
inline void grad_output_transform(const Geo& g, const float* dy, int64_t t0, int nt, float* dM) {
  const int64_t th = g.th(), tw = g.tw(), C = g.co, ps = (int64_t)TB * C;
  const __m256 z = _mm256_setzero_ps();
  for (int t = 0; t < nt; t++) {
    int64_t id = t0 + t, b = id / (th * tw), r = id % (th * tw), ty = r / tw, tx = r % tw;
    int64_t oy = 2 * ty, ox = 2 * tx;
    bool r1 = oy + 1 < g.ho, c1 = ox + 1 < g.wo;
    const float* in = dy + ((b * g.ho + oy) * g.wo + ox) * C;
    float* o = dM + (int64_t)t * C;
    for (int64_t c = 0; c < C; c += 8) {
      __m256 e00 = _mm256_loadu_ps(in + c), e01 = c1 ? _mm256_loadu_ps(in + C + c) : z;
      __m256 e10 = r1 ? _mm256_loadu_ps(in + g.wo * C + c) : z;
      __m256 e11 = (r1 && c1) ? _mm256_loadu_ps(in + g.wo * C + C + c) : z;
      // A = [[1,0],[1,1],[1,-1],[0,-1]]: rows q = A e (4 x 2), then q A^T (4 x 4)
      __m256 q[4][2] = {{e00, e01},
                        {_mm256_add_ps(e00, e10), _mm256_add_ps(e01, e11)},
                        {_mm256_sub_ps(e00, e10), _mm256_sub_ps(e01, e11)},
                        {_mm256_sub_ps(z, e10), _mm256_sub_ps(z, e11)}};
      for (int i = 0; i < 4; i++) {
        _mm256_storeu_ps(o + (4 * i + 0) * ps + c, q[i][0]);
        _mm256_storeu_ps(o + (4 * i + 1) * ps + c, _mm256_add_ps(q[i][0], q[i][1]));
        _mm256_storeu_ps(o + (4 * i + 2) * ps + c, _mm256_sub_ps(q[i][0], q[i][1]));
        _mm256_storeu_ps(o + (4 * i + 3) * ps + c, _mm256_sub_ps(z, q[i][1]));
      }
    }
  }
}

// U[p][ci][co] = G k G^T; k[a][b][ci][co] (flip: k[2-a][2-b][co][ci], i.e. the input gradient's kernel)
inline void kernel_transform(const float* k, int64_t ci, int64_t co, bool flip, float* U) {
  const int64_t CI = flip ? co : ci, CO = flip ? ci : co;  // U's dims
  for (int64_t i = 0; i < CI; i++)
    for (int64_t o = 0; o < CO; o++) {
      float g[3][3];
      for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++) g[a][b] = flip ? k[(((2 - a) * 3 + (2 - b)) * ci + o) * co + i] : k[((a * 3 + b) * ci + i) * co + o];
      float u[4][3];
      for (int b = 0; b < 3; b++) {
        u[0][b] = g[0][b];
        u[1][b] = 0.5f * (g[0][b] + g[1][b] + g[2][b]);
        u[2][b] = 0.5f * (g[0][b] - g[1][b] + g[2][b]);
        u[3][b] = g[2][b];
      }
      for (int a = 0; a < 4; a++) {
        float* dst = U + (int64_t)(4 * a) * CI * CO + i * CO + o;
        dst[0] = u[a][0];
        dst[1 * CI * CO] = 0.5f * (u[a][0] + u[a][1] + u[a][2]);
        dst[2 * CI * CO] = 0.5f * (u[a][0] - u[a][1] + u[a][2]);
        dst[3 * CI * CO] = u[a][2];
      }
    }
}

// y = conv(x, U) (U from kernel_transform), one image batch
inline void fwd(const Geo& g, const float* x, const float* U, float* y) {
  const int64_t T = g.tiles(), nb = (T + TB - 1) / TB;
#pragma omp parallel
  {
    std::vector<float> V(16 * TB * g.ci), M(16 * TB * g.co);
#pragma omp for schedule(static)
    for (int64_t blk = 0; blk < nb; blk++) {
      int64_t t0 = blk * TB;
      int nt = (int)std::min<int64_t>(TB, T - t0);
      input_transform(g, x, t0, nt, V.data());
      for (int p = 0; p < 16; p++)
        gemm<false>(nt, g.co, g.ci, V.data() + p * TB * g.ci, g.ci, 1, U + p * g.ci * g.co, g.co, M.data() + p * TB * g.co, g.co);
      output_transform(g, M.data(), t0, nt, y);
    }
  }
}

// dk[a][b][ci][co] = d loss / d k from x and dy
inline void wgrad(const Geo& g, const float* x, const float* dy, float* dk) {
  const int64_t T = g.tiles(), nb = (T + TB - 1) / TB, UC = 16 * g.ci * g.co;
  int nth = omp_get_max_threads();
  std::vector<float> dU((size_t)nth * UC, 0.f);
#pragma omp parallel
  {
    std::vector<float> V(16 * TB * g.ci), M(16 * TB * g.co);
    float* acc = dU.data() + (size_t)omp_get_thread_num() * UC;
#pragma omp for schedule(static)
    for (int64_t blk = 0; blk < nb; blk++) {
      int64_t t0 = blk * TB;
      int nt = (int)std::min<int64_t>(TB, T - t0);
      input_transform(g, x, t0, nt, V.data());
      grad_output_transform(g, dy, t0, nt, M.data());
      for (int p = 0; p < 16; p++)
        gemm<true>(g.ci, g.co, nt, V.data() + p * TB * g.ci, 1, g.ci, M.data() + p * TB * g.co, g.co, acc + p * g.ci * g.co, g.co);
    }
  }
  for (int t = 1; t < nth; t++)
    for (int64_t i = 0; i < UC; i++) dU[i] += dU[(size_t)t * UC + i];
  // dk = G^T dU G: G^T = [[1, .5, .5, 0], [0, .5, -.5, 0], [0, .5, .5, 1]]
  const int64_t S = g.ci * g.co;
  for (int64_t e = 0; e < S; e++) {
    float u[4][4], v[3][4];
    for (int p = 0; p < 16; p++) u[p / 4][p % 4] = dU[p * S + e];
    for (int j = 0; j < 4; j++) {
      v[0][j] = u[0][j] + 0.5f * (u[1][j] + u[2][j]);
      v[1][j] = 0.5f * (u[1][j] - u[2][j]);
      v[2][j] = 0.5f * (u[1][j] + u[2][j]) + u[3][j];
    }
    for (int a = 0; a < 3; a++) {
      dk[(a * 3 + 0) * S + e] = v[a][0] + 0.5f * (v[a][1] + v[a][2]);
      dk[(a * 3 + 1) * S + e] = 0.5f * (v[a][1] - v[a][2]);
      dk[(a * 3 + 2) * S + e] = 0.5f * (v[a][1] + v[a][2]) + v[a][3];
    }
  }
}

}  // namespace wino

#pragma GCC pop_options
