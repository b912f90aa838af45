// The vector half of the native Winograd kernels (_winograd.h, which includes this file once per
// instruction set, under its #pragma GCC target): WINO_W fp32 lanes (8: AVX2 + FMA, 16: AVX-512F)
// in namespace wino::WINO_NS. No include guard on purpose.
namespace wino {
namespace WINO_NS {

#if WINO_W == 16
using vf = __m512;
inline vf vload(const float* p) { return _mm512_loadu_ps(p); }
inline void vstore(float* p, vf v) { _mm512_storeu_ps(p, v); }
inline void vstream(float* p, vf v) { _mm512_stream_ps(p, v); }  // p 64-byte aligned
inline vf vzero() { return _mm512_setzero_ps(); }
inline vf vset1(float f) { return _mm512_set1_ps(f); }
inline vf vadd(vf a, vf b) { return _mm512_add_ps(a, b); }
inline vf vsub(vf a, vf b) { return _mm512_sub_ps(a, b); }
inline vf vmul(vf a, vf b) { return _mm512_mul_ps(a, b); }
inline vf vfmadd(vf a, vf b, vf c) { return _mm512_fmadd_ps(a, b, c); }    // a b + c
inline vf vfnmadd(vf a, vf b, vf c) { return _mm512_fnmadd_ps(a, b, c); }  // c - a b
inline vf vmax(vf a, vf b) { return _mm512_max_ps(a, b); }                   // b where either is NaN
constexpr int RB = 12;  // GEMM register block: 12 rows x 2 vectors = 24 accumulators of 32 zmm registers
#else
using vf = __m256;
inline vf vload(const float* p) { return _mm256_loadu_ps(p); }
inline void vstore(float* p, vf v) { _mm256_storeu_ps(p, v); }
inline void vstream(float* p, vf v) { _mm256_stream_ps(p, v); }  // p 32-byte aligned
inline vf vzero() { return _mm256_setzero_ps(); }
inline vf vset1(float f) { return _mm256_set1_ps(f); }
inline vf vadd(vf a, vf b) { return _mm256_add_ps(a, b); }
inline vf vsub(vf a, vf b) { return _mm256_sub_ps(a, b); }
inline vf vmul(vf a, vf b) { return _mm256_mul_ps(a, b); }
inline vf vfmadd(vf a, vf b, vf c) { return _mm256_fmadd_ps(a, b, c); }
inline vf vfnmadd(vf a, vf b, vf c) { return _mm256_fnmadd_ps(a, b, c); }
inline vf vmax(vf a, vf b) { return _mm256_max_ps(a, b); }
constexpr int RB = 6;  // 6 rows x 2 vectors = 12 accumulators of 16 ymm registers
#endif
constexpr int W = WINO_W;

// acc[r][v] += sum_k A(r, k) B(k, v W .. v W + W) for r < R, A(r, k) = a[r ars + k aks], B(k, .) = b + k ldb: the
// register-blocked FMA kernel of the GEMMs here and of the native strided convs (_strided_simd.h)
template <int R, int NV>
inline void acc_fma(vf (&acc)[R][NV], const float* a, int64_t ars, int64_t aks, const float* b, int64_t ldb,
                    int64_t K) {
  for (int64_t k = 0; k < K; k++) {
    vf bv[NV];
#pragma GCC unroll 2
    for (int v = 0; v < NV; v++) bv[v] = vload(b + k * ldb + v * W);
    const float* ak = a + k * aks;
#pragma GCC unroll 24
    for (int r = 0; r < R; r++) {
      const vf av = vset1(ak[r * ars]);
#pragma GCC unroll 2
      for (int v = 0; v < NV; v++) acc[r][v] = vfmadd(av, bv[v], acc[r][v]);
    }
  }
}

// C(r, 0:NV*W) (+)= sum_k A(r, k) B(k, 0:NV*W) for r < R; A(r, k) = a[r * ars + k * aks]
template <int R, int NV, bool ACC>
inline void mk(const float* a, int64_t ars, int64_t aks, const float* b, int64_t ldb, float* c, int64_t ldc,
               int64_t K) {
  vf acc[R][NV];
#pragma GCC unroll 16
  for (int r = 0; r < R; r++)
#pragma GCC unroll 2
    for (int v = 0; v < NV; v++) acc[r][v] = ACC ? vload(c + r * ldc + v * W) : vzero();
  acc_fma<R, NV>(acc, a, ars, aks, b, ldb, K);
#pragma GCC unroll 16
  for (int r = 0; r < R; r++)
#pragma GCC unroll 2
    for (int v = 0; v < NV; v++) vstore(c + r * ldc + v * W, acc[r][v]);
}

// the last rows (fewer than RB) of a column strip
template <int R, int NV, bool ACC>
inline void mk_rows(int rows, const float* a, int64_t ars, int64_t aks, const float* b, int64_t ldb, float* c,
                    int64_t ldc, int64_t K) {
  if constexpr (R > 0) {
    if (rows == R)
      mk<R, NV, ACC>(a, ars, aks, b, ldb, c, ldc, K);
    else
      mk_rows<R - 1, NV, ACC>(rows, a, ars, aks, b, ldb, c, ldc, K);
  }
}

// one strip of NV * W columns of C
template <int NV, bool ACC>
inline void strip(int64_t M, int64_t K, const float* a, int64_t ars, int64_t aks, const float* b, int64_t ldb,
                  float* c, int64_t ldc) {
  int64_t r0 = 0;
  for (; r0 + RB <= M; r0 += RB) mk<RB, NV, ACC>(a + r0 * ars, ars, aks, b, ldb, c + r0 * ldc, ldc, K);
  mk_rows<RB - 1, NV, ACC>((int)(M - r0), a + r0 * ars, ars, aks, b, ldb, c + r0 * ldc, ldc, K);
}

// C (M x N) (+)= A (M x K) B (K x N), N a multiple of 16
template <bool ACC>
inline void gemm(int64_t M, int64_t N, int64_t K, const float* a, int64_t ars, int64_t aks, const float* b,
                 int64_t ldb, float* c, int64_t ldc) {
  int64_t c0 = 0;
  for (; c0 + 2 * W <= N; c0 += 2 * W) strip<2, ACC>(M, K, a, ars, aks, b + c0, ldb, c + c0, ldc);
  if (c0 < N) strip<1, ACC>(M, K, a, ars, aks, b + c0, ldb, c + c0, ldc);  // AVX-512: the last 16 columns
}

// The kernel transforms, in double, vectorised over the output channels (contiguous in k, U and dU) in chunks
// of KC: 0.03-0.06 ms at 64 -> 64 channels where the scalar loops over (i, o) took 1-1.4 ms (2 threads, Zen 5).
constexpr int64_t KC = 32;

// U[p][i][o] = (G k G^T)[p] of k[a][b][ci][co]; flip: of k[2-a][2-b][o][i] (the input gradient's kernel)
inline void kernel_transform(const float* k, int64_t ci, int64_t co, bool flip, int m, float* U, int nth) {
  const int a = m + 2;
  const double* G = gmat(m);
  const int64_t CI = flip ? co : ci, CO = flip ? ci : co;
#pragma omp parallel for schedule(static) num_threads(nth)
  for (int64_t i = 0; i < CI; i++)
    for (int64_t o0 = 0; o0 < CO; o0 += KC) {
      const int64_t n = std::min<int64_t>(KC, CO - o0);
      double kk[3][3][KC], u[8][3][KC];
      for (int r = 0; r < 3; r++)
        for (int s = 0; s < 3; s++) {
          if (flip) {
            const float* src = k + ((2 - r) * 3 + (2 - s)) * ci * co + i;  // [o][i]: o strided by co
            for (int64_t j = 0; j < n; j++) kk[r][s][j] = src[(o0 + j) * co];
          } else {
            const float* src = k + ((r * 3 + s) * ci + i) * co + o0;
#pragma omp simd
            for (int64_t j = 0; j < n; j++) kk[r][s][j] = src[j];
          }
        }
      for (int p = 0; p < a; p++)
        for (int s = 0; s < 3; s++) {
          const double g0 = G[p * 3], g1 = G[p * 3 + 1], g2 = G[p * 3 + 2];
#pragma omp simd
          for (int64_t j = 0; j < n; j++) u[p][s][j] = g0 * kk[0][s][j] + g1 * kk[1][s][j] + g2 * kk[2][s][j];
        }
      for (int p = 0; p < a; p++)
        for (int q = 0; q < a; q++) {
          const double g0 = G[q * 3], g1 = G[q * 3 + 1], g2 = G[q * 3 + 2];
          float* dst = U + ((int64_t)(a * p + q) * CI + i) * CO + o0;
#pragma omp simd
          for (int64_t j = 0; j < n; j++) dst[j] = (float)(u[p][0][j] * g0 + u[p][1][j] * g1 + u[p][2][j] * g2);
        }
    }
}

// dk = G^T (sum over the nth per-thread dU accumulators, in thread order) G
inline void kernel_from_dU(int m, int64_t S, int nth, const float* dU, float* dk) {
  const int a = m + 2;
  const int64_t UC = (int64_t)a * a * S;
  const double* G = gmat(m);
  const int64_t chunks = (S + KC - 1) / KC;
#pragma omp parallel for schedule(static) num_threads(nth)
  for (int64_t ch = 0; ch < chunks; ch++) {
    const int64_t e0 = ch * KC, n = std::min<int64_t>(KC, S - e0);
    double u[64][KC], v[3][8][KC];
    for (int p = 0; p < a * a; p++) {
#pragma omp simd
      for (int64_t j = 0; j < n; j++) u[p][j] = 0;
      for (int t = 0; t < nth; t++) {
        const float* src = dU + (size_t)t * UC + (int64_t)p * S + e0;
#pragma omp simd
        for (int64_t j = 0; j < n; j++) u[p][j] += src[j];
      }
    }
    for (int r = 0; r < 3; r++)
      for (int q = 0; q < a; q++) {
#pragma omp simd
        for (int64_t j = 0; j < n; j++) v[r][q][j] = 0;
        for (int p = 0; p < a; p++) {
          const double g = G[p * 3 + r];
#pragma omp simd
          for (int64_t j = 0; j < n; j++) v[r][q][j] += g * u[p * a + q][j];
        }
      }
    for (int r = 0; r < 3; r++)
      for (int c = 0; c < 3; c++) {
        float* dst = dk + (r * 3 + c) * S + e0;
        double w[KC];
#pragma omp simd
        for (int64_t j = 0; j < n; j++) w[j] = 0;
        for (int q = 0; q < a; q++) {
          const double g = G[q * 3 + c];
#pragma omp simd
          for (int64_t j = 0; j < n; j++) w[j] += v[r][q][j] * g;
        }
#pragma omp simd
        for (int64_t j = 0; j < n; j++) dst[j] = (float)w[j];
      }
  }
}

// The 1-D transforms, applied to vectors of W channels. B^T d (input):
template <int m>
inline void bt(const vf* d, vf* u);
template <>
inline void bt<2>(const vf* d, vf* u) {
  u[0] = vsub(d[0], d[2]);
  u[1] = vadd(d[1], d[2]);
  u[2] = vsub(d[2], d[1]);
  u[3] = vsub(d[1], d[3]);
}
template <>
inline void bt<4>(const vf* d, vf* u) {
  const vf c2 = vset1(2.f), c4 = vset1(4.f), c5 = vset1(5.f);
  vf p = vfnmadd(c4, d[2], d[4]);  // d4 - 4 d2
  vf q = vfnmadd(c4, d[1], d[3]);  // d3 - 4 d1
  vf r = vsub(d[4], d[2]);
  vf s = vmul(c2, vsub(d[3], d[1]));
  u[0] = vfmadd(c4, d[0], vfnmadd(c5, d[2], d[4]));
  u[1] = vadd(p, q);
  u[2] = vsub(p, q);
  u[3] = vadd(r, s);
  u[4] = vsub(r, s);
  u[5] = vfmadd(c4, d[1], vfnmadd(c5, d[3], d[5]));
}
// p = e + o, q = e - o: the row pairs of F(6, 3)'s transforms (even and odd halves of the same points)
inline void pm(vf e, vf o, vf& p, vf& q) {
  p = vadd(e, o);
  q = vsub(e, o);
}
template <>
inline void bt<6>(const vf* d, vf* u) {  // B^T of F(6, 3), the even and odd halves of each row pair
  const vf c025 = vset1(.25f), c05 = vset1(.5f), c125 = vset1(1.25f), c2 = vset1(2.f), c25 = vset1(2.5f),
           c4 = vset1(4.f), c425 = vset1(4.25f), c5 = vset1(5.f), c525 = vset1(5.25f);
  u[0] = vfmadd(c525, vsub(d[4], d[2]), vsub(d[0], d[6]));
  u[7] = vfmadd(c525, vsub(d[3], d[5]), vsub(d[7], d[1]));
  pm(vfnmadd(c425, d[4], vadd(d[2], d[6])), vfnmadd(c425, d[3], vadd(d[1], d[5])), u[1], u[2]);
  pm(vfnmadd(c125, d[4], vfmadd(c025, d[2], d[6])), vfmadd(c2, d[5], vfnmadd(c25, d[3], vmul(c05, d[1]))), u[3],
     u[4]);
  pm(vfnmadd(c5, d[4], vfmadd(c4, d[2], d[6])), vfmadd(c05, d[5], vfnmadd(c25, d[3], vmul(c2, d[1]))), u[5], u[6]);
}
// A^T v (output: a -> m)
template <int m>
inline void at(const vf* v, vf* y);
template <>
inline void at<2>(const vf* v, vf* y) {
  y[0] = vadd(vadd(v[0], v[1]), v[2]);
  y[1] = vsub(vsub(v[1], v[2]), v[3]);
}
template <>
inline void at<4>(const vf* v, vf* y) {
  const vf c2 = vset1(2.f), c4 = vset1(4.f), c8 = vset1(8.f);
  vf s12 = vadd(v[1], v[2]), d12 = vsub(v[1], v[2]);
  vf s34 = vadd(v[3], v[4]), d34 = vsub(v[3], v[4]);
  y[0] = vadd(vadd(v[0], s12), s34);
  y[1] = vfmadd(c2, d34, d12);
  y[2] = vfmadd(c4, s34, s12);
  y[3] = vadd(vfmadd(c8, d34, d12), v[5]);
}
template <>
inline void at<6>(const vf* v, vf* y) {
  const vf c2 = vset1(2.f), c4 = vset1(4.f), c8 = vset1(8.f), c16 = vset1(16.f), c32 = vset1(32.f);
  const vf h2 = vset1(.5f), h4 = vset1(.25f), h8 = vset1(.125f), h16 = vset1(.0625f), h32 = vset1(.03125f);
  vf s12, d12, s34, d34, s56, d56;
  pm(v[1], v[2], s12, d12);
  pm(v[3], v[4], s34, d34);
  pm(v[5], v[6], s56, d56);
  y[0] = vadd(vadd(v[0], s12), vadd(s34, s56));
  y[1] = vfmadd(h2, d56, vfmadd(c2, d34, d12));
  y[2] = vfmadd(h4, s56, vfmadd(c4, s34, s12));
  y[3] = vfmadd(h8, d56, vfmadd(c8, d34, d12));
  y[4] = vfmadd(h16, s56, vfmadd(c16, s34, s12));
  y[5] = vadd(vfmadd(h32, d56, vfmadd(c32, d34, d12)), v[7]);
}
// A e (the transposed output transform, for dL/dy: m -> a)
template <int m>
inline void ae(const vf* e, vf* v);
template <>
inline void ae<2>(const vf* e, vf* v) {
  v[0] = e[0];
  v[1] = vadd(e[0], e[1]);
  v[2] = vsub(e[0], e[1]);
  v[3] = vsub(vzero(), e[1]);
}
template <>
inline void ae<4>(const vf* e, vf* v) {
  const vf c2 = vset1(2.f), c4 = vset1(4.f), c8 = vset1(8.f);
  vf s02 = vadd(e[0], e[2]), s13 = vadd(e[1], e[3]);
  vf q02 = vfmadd(c4, e[2], e[0]), q13 = vfmadd(c8, e[3], vmul(c2, e[1]));
  v[0] = e[0];
  v[1] = vadd(s02, s13);
  v[2] = vsub(s02, s13);
  v[3] = vadd(q02, q13);
  v[4] = vsub(q02, q13);
  v[5] = e[3];
}
template <>
inline void ae<6>(const vf* e, vf* v) {
  const vf c2 = vset1(2.f), c4 = vset1(4.f), c8 = vset1(8.f), c16 = vset1(16.f), c32 = vset1(32.f);
  const vf h2 = vset1(.5f), h4 = vset1(.25f), h8 = vset1(.125f), h16 = vset1(.0625f), h32 = vset1(.03125f);
  v[0] = e[0];
  pm(vadd(vadd(e[0], e[2]), e[4]), vadd(vadd(e[1], e[3]), e[5]), v[1], v[2]);
  pm(vfmadd(c16, e[4], vfmadd(c4, e[2], e[0])), vfmadd(c32, e[5], vfmadd(c8, e[3], vmul(c2, e[1]))), v[3], v[4]);
  pm(vfmadd(h16, e[4], vfmadd(h4, e[2], e[0])), vfmadd(h32, e[5], vfmadd(h8, e[3], vmul(h2, e[1]))), v[5], v[6]);
  v[7] = e[5];
}

// The cache lines of p[0 .. n) into L1 (nothing where n <= 0): the next tile's window, ahead of its transform
inline void prefetch_l1(const float* p, int64_t n) {
  for (int64_t off = 0; off < n; off += 64 / sizeof(float)) _mm_prefetch((const char*)(p + off), _MM_HINT_T0);
}

// V[p][t][c] = (B^T d B)[p] for the tiles t0 .. t0 + nt of the input x (zero outside the image): ADD 0 x.x alone,
// 1 x.x + x.x2, 2 (x.xb + x.x) + x.x2 (Src)
template <int m, int ADD>
inline void input_transform_t(const Geo& g, const Src& x, int64_t t0, int nt, float* V) {
  constexpr int a = m + 2;
  const int64_t C = g.ci, ps = g.vstride();
  const vf z = vzero();
  for (int t = 0; t < nt; t++) {
    int64_t b, ty, tx;
    tile_of(g, t0 + t, &b, &ty, &tx);
    const int64_t y0 = m * ty - g.pt, x0 = m * tx - g.pl;
    bool rin[a], cin[a];
    for (int i = 0; i < a; i++) {
      rin[i] = y0 + i >= 0 && y0 + i < g.h;
      cin[i] = x0 + i >= 0 && x0 + i < g.w;
    }
    const int64_t pix0 = (b * g.h + y0) * g.w + x0;  // the tile's corner pixel
    const float* base = x.x + pix0 * C;
    // the next tile's new columns of x (its first 2 are this tile's last) into L1; of x only, not x2 as well: in
    // direct calls at 32 and 64 channels the x2 lines too made the forward slower, not faster
    if (g.pf && t + 1 < nt && tx + 1 < g.tw()) {
      const int64_t n = std::min<int64_t>(m, g.w - (x0 + a));
      for (int i = 0; i < a; i++)
        if (rin[i]) prefetch_l1(base + (i * g.w + a) * C, n * C);
    }
    const float* base2 = ADD ? x.x2 + pix0 * C : nullptr;
    const float* baseb = ADD == 2 ? x.xb + pix0 : nullptr;
    float* o = V + (int64_t)t * C;
    for (int64_t c = 0; c < C; c += W) {
      vf u[a][a];  // u = B^T d, column by column
      for (int j = 0; j < a; j++) {
        vf d[a];
        for (int i = 0; i < a; i++) {
          if (!(rin[i] && cin[j])) {
            d[i] = z;
            continue;
          }
          const int64_t off = i * g.w + j;
          vf v = vload(base + off * C + c);
          if constexpr (ADD == 2) v = vadd(vset1(baseb[off]), v);
          if constexpr (ADD >= 1) v = vadd(v, vload(base2 + off * C + c));
          d[i] = v;
        }
        vf col[a];
        bt<m>(d, col);
        for (int i = 0; i < a; i++) u[i][j] = col[i];
      }
      for (int i = 0; i < a; i++) {  // (B^T d) B, row by row
        vf v[a];
        bt<m>(u[i], v);
        for (int j = 0; j < a; j++) vstore(o + (a * i + j) * ps + c, v[j]);
      }
    }
  }
}
template <int m>
inline void input_transform(const Geo& g, const Src& x, int64_t t0, int nt, float* V) {
  if (x.xb)
    input_transform_t<m, 2>(g, x, t0, nt, V);
  else if (x.x2)
    input_transform_t<m, 1>(g, x, t0, nt, V);
  else
    input_transform_t<m, 0>(g, x, t0, nt, V);
}

// Whether output_transform may stream into y: y aligned to the vector width (XLA's buffers are)
inline bool streamable(const float* y) { return reinterpret_cast<uintptr_t>(y) % (W * sizeof(float)) == 0; }

// y tiles = A^T M A, cropped to ho x wo; STREAM: non-temporal stores (y aligned to the vector width: the
// output is far larger than the caches, and a plain store would first read each line it fills). STATS: the
// batch norm's statistics of z = max(y + h, 0) (h: the conv bias, C floats) over these tiles' pixels, added to
// bs (2 C floats: sum z, then sum z^2), each tile's in registers first.
template <int m, bool STREAM, bool STATS>
inline void output_transform(const Geo& g, const float* M, int64_t t0, int nt, float* y, const float* h, float* bs) {
  constexpr int a = m + 2;
  const int64_t C = g.co, ps = g.mstride();
  const vf z0 = vzero();
  for (int t = 0; t < nt; t++) {
    int64_t b, ty, tx;
    tile_of(g, t0 + t, &b, &ty, &tx);
    const int64_t oy = m * ty, ox = m * tx;
    const int rows = (int)std::min<int64_t>(m, g.ho - oy), cols = (int)std::min<int64_t>(m, g.wo - ox);
    float* out = y + ((b * g.ho + oy) * g.wo + ox) * C;
    const float* mt = M + (int64_t)t * C;
    for (int64_t c = 0; c < C; c += W) {
      vf s[m][a];  // A^T M, column by column
      for (int j = 0; j < a; j++) {
        vf v[a], r[m];
        for (int i = 0; i < a; i++) v[i] = vload(mt + (a * i + j) * ps + c);
        at<m>(v, r);
        for (int i = 0; i < m; i++) s[i][j] = r[i];
      }
      vf hv = z0, sz = z0, sq = z0;
      if constexpr (STATS) hv = vload(h + c);
      for (int i = 0; i < rows; i++) {
        vf r[m];
        at<m>(s[i], r);
        for (int j = 0; j < cols; j++) {
          if constexpr (STREAM)
            vstream(out + (i * g.wo + j) * C + c, r[j]);
          else
            vstore(out + (i * g.wo + j) * C + c, r[j]);
          if constexpr (STATS) {
            const vf zz = vmax(z0, vadd(r[j], hv));  // max(0, NaN) is NaN: a NaN reaches the statistics
            sz = vadd(sz, zz);
            sq = vfmadd(zz, zz, sq);
          }
        }
      }
      if constexpr (STATS) {
        vstore(bs + c, vadd(vload(bs + c), sz));
        vstore(bs + C + c, vadd(vload(bs + C + c), sq));
      }
    }
  }
}

// dM[p][t][co] = (A dY A^T)[p] from the m x m tiles of dy (zero outside ho x wo)
template <int m>
inline void grad_output_transform(const Geo& g, const float* dy, int64_t t0, int nt, float* dM) {
  constexpr int a = m + 2;
  const int64_t C = g.co, ps = g.mstride();
  const vf z = vzero();
  for (int t = 0; t < nt; t++) {
    int64_t b, ty, tx;
    tile_of(g, t0 + t, &b, &ty, &tx);
    const int64_t oy = m * ty, ox = m * tx;
    const int rows = (int)std::min<int64_t>(m, g.ho - oy), cols = (int)std::min<int64_t>(m, g.wo - ox);
    const float* in = dy + ((b * g.ho + oy) * g.wo + ox) * C;
    float* o = dM + (int64_t)t * C;
    if (g.pf && t + 1 < nt && tx + 1 < g.tw()) {  // the next tile's rows of dy
      const int64_t n = std::min<int64_t>(m, g.wo - (ox + m));
      for (int i = 0; i < rows; i++) prefetch_l1(in + (i * g.wo + m) * C, n * C);
    }
    for (int64_t c = 0; c < C; c += W) {
      vf q[a][m];  // A e, column by column
      for (int j = 0; j < m; j++) {
        vf e[m], v[a];
        for (int i = 0; i < m; i++) e[i] = (i < rows && j < cols) ? vload(in + (i * g.wo + j) * C + c) : z;
        ae<m>(e, v);
        for (int i = 0; i < a; i++) q[i][j] = v[i];
      }
      for (int i = 0; i < a; i++) {
        vf v[a];
        ae<m>(q[i], v);
        for (int j = 0; j < a; j++) vstore(o + (a * i + j) * ps + c, v[j]);
      }
    }
  }
}

// The forward of tiles t0 .. t0 + nt: their input transform into V, one GEMM per point into M, the output
// transform into y (STREAM, STATS, h and bs as output_transform). fwd_t's block, and bwd_t's input-gradient block.
template <int m, bool STATS = false>
inline void fwd_block(const Geo& g, const Src& x, const float* U, int64_t t0, int nt, float* V, float* M, float* y,
                      bool stream, const float* h = nullptr, float* bs = nullptr) {
  input_transform<m>(g, x, t0, nt, V);
  for (int p = 0; p < g.points(); p++)
    gemm<false>(nt, g.co, g.ci, V + (int64_t)p * g.vstride(), g.ci, 1, U + (int64_t)p * g.ci * g.co, g.co,
                M + (int64_t)p * g.mstride(), g.co);
  if (stream)
    output_transform<m, true, STATS>(g, M, t0, nt, y, h, bs);
  else
    output_transform<m, false, STATS>(g, M, t0, nt, y, h, bs);
}

// acc[p] += V[p]^T M[p] for tiles t0 .. t0 + nt: V their input transform of x (done here), M their transformed
// dy (grad_output_transform, done by the caller). wgrad_t's block, and bwd_t's kernel-gradient block.
template <int m>
inline void wgrad_block(const Geo& g, const Src& x, int64_t t0, int nt, float* V, const float* M, float* acc) {
  input_transform<m>(g, x, t0, nt, V);
  for (int p = 0; p < g.points(); p++)
    gemm<true>(g.ci, g.co, nt, V + (int64_t)p * g.vstride(), 1, g.ci, M + (int64_t)p * g.mstride(), g.co,
               acc + (int64_t)p * g.ci * g.co, g.co);
}

// work: nth blocks of g.work_floats() (the threads' V and M), taken by the caller before this region. STATS: the
// batch norm's statistics of max(y + h, 0) per block (fwd_block), block blk's sums of z and z^2 into
// bstats[blk * 2 C ..], in double (the caller adds them in block order: the same sums whoever took which block);
// bs: nth * 2 C floats of scratch.
template <int m, bool STATS = false>
inline void fwd_t(const Geo& g, const Src& x, const float* U, float* y, int nth, float* work,
                  const float* h = nullptr, double* bstats = nullptr, float* bs = nullptr) {
  const int P = g.points(), TB = g.tb();
  const int64_t T = g.tiles(), nb = (T + TB - 1) / TB, C2 = 2 * g.co;
  // streamed output where y is vector-aligned (XLA's buffers are): the w = 2, B = 32 step took 0.93x the
  // time of plain stores, w = 1 0.96x (a 2-core Zen 5 EPYC, interleaved in one process)
  const bool stream = streamable(y);
#pragma omp parallel num_threads(nth)
  {
    float* V = work + (size_t)omp_get_thread_num() * g.work_floats();
    float* M = V + (size_t)P * g.vstride();
    float* mine = STATS ? bs + (size_t)omp_get_thread_num() * C2 : nullptr;
    // dynamic: a thread that XLA's other work (a fusion on the same cores) slows down takes fewer blocks;
    // each block writes its own output tiles, so the result does not depend on who took which
#pragma omp for schedule(dynamic, 1)
    for (int64_t blk = 0; blk < nb; blk++) {
      const int64_t t0 = blk * TB;
      const int nt = (int)std::min<int64_t>(TB, T - t0);
      if constexpr (STATS) std::fill(mine, mine + C2, 0.f);
      fwd_block<m, STATS>(g, x, U, t0, nt, V, M, y, stream, h, mine);
      if constexpr (STATS)
        for (int64_t c = 0; c < C2; c++) bstats[blk * C2 + c] = mine[c];
    }
    if (stream) _mm_sfence();  // this thread's streamed stores, visible before the region ends
  }
}

// The kernel gradient's blocks [*b0, *b1) of thread t of n, of nb: contiguous runs, to the first min(n, nb)
// threads (wgrad_t and bwd_t split them alike, so their per-thread sums, and dk, are the same bit for bit)
inline void wgrad_blocks(int64_t nb, int t, int n, int64_t* b0, int64_t* b1) {
  const int64_t u = std::min<int64_t>(n, nb);
  *b0 = t < u ? nb * t / u : 0;
  *b1 = t < u ? nb * (t + 1) / u : 0;
}

// dU[thread][p] += V[p]^T (A dY A^T)[p] over the tiles, nth accumulators of a^2 x ci x co (zeroed)
template <int m>
inline void wgrad_t(const Geo& g, const Src& x, const float* dy, float* dU, int nth, float* work) {
  const int P = g.points(), TB = g.tb();
  const int64_t T = g.tiles(), nb = (T + TB - 1) / TB, S = g.ci * g.co, UC = (int64_t)P * S;
#pragma omp parallel num_threads(nth)
  {
    const int t = omp_get_thread_num();
    float* V = work + (size_t)t * g.work_floats();
    float* M = V + (size_t)P * g.vstride();
    float* acc = dU + (size_t)t * UC;
    // static: each thread sums the same blocks at every call, so the kernel gradient is reproducible
    int64_t b0, b1;
    wgrad_blocks(nb, t, omp_get_num_threads(), &b0, &b1);
    for (int64_t blk = b0; blk < b1; blk++) {
      const int64_t t0 = blk * TB;
      const int nt = (int)std::min<int64_t>(TB, T - t0);
      grad_output_transform<m>(g, dy, t0, nt, M);
      wgrad_block<m>(g, x, t0, nt, V, M, acc);
    }
  }
}

// The whole backward pass in one sweep over the tile blocks: dx (gd: the forward of dy with the flipped kernel
// Uf, as fwd_t) and dU[thread][p] += V[p]^T (A dY A^T)[p] (gw, as wgrad_t, with its blocks per thread). Each
// thread takes a block of each tiling in turn, which for a "same" conv are the same tiles: the block's dy, read
// from memory for the input gradient's transform, is still in cache for the kernel gradient's (dy read from
// memory once instead of twice). dx does not depend on the schedule. work: nth blocks of bwd_work_floats(gw, gd).
inline size_t bwd_work_floats(const Geo& gw, const Geo& gd) {
  return (size_t)gw.points() * (std::max(gw.vstride(), gd.mstride()) + gw.mstride() + gd.vstride());
}
template <int m>
inline void bwd_t(const Geo& gw, const Geo& gd, const Src& x, const float* dy, const float* Uf, float* dx,
                  float* dU, int nth, float* work) {
  const int P = gw.points();
  const int64_t Tw = gw.tiles(), Td = gd.tiles(), TBw = gw.tb(), TBd = gd.tb();
  const int64_t nbw = (Tw + TBw - 1) / TBw, nbd = (Td + TBd - 1) / TBd, S = gw.ci * gw.co, UC = (int64_t)P * S;
  const int64_t as = std::max(gw.vstride(), gd.mstride());
  const bool stream = streamable(dx);
#pragma omp parallel num_threads(nth)
  {
    const int t = omp_get_thread_num(), n = omp_get_num_threads();
    float* A = work + (size_t)t * bwd_work_floats(gw, gd);  // gd's M, then gw's V
    float* Mw = A + (size_t)P * as;                        // gw's M: the transformed dy
    float* Vd = Mw + (size_t)P * gw.mstride();             // gd's V: dy as the input
    float* acc = dU + (size_t)t * UC;
    int64_t w0, w1;
    wgrad_blocks(nbw, t, n, &w0, &w1);
    const int64_t d0 = nbd * t / n, d1 = nbd * (t + 1) / n;
    for (int64_t i = 0; i < std::max(w1 - w0, d1 - d0); i++) {  // the same blocks of both where nbw == nbd
      const int64_t tw0 = (w0 + i) * TBw, td0 = (d0 + i) * TBd;
      const int ntw = w0 + i < w1 ? (int)std::min<int64_t>(TBw, Tw - tw0) : 0;
      const int ntd = d0 + i < d1 ? (int)std::min<int64_t>(TBd, Td - td0) : 0;
      if (ntw) grad_output_transform<m>(gw, dy, tw0, ntw, Mw);
      if (ntd) fwd_block<m>(gd, dy, Uf, td0, ntd, Vd, A, dx, stream);
      if (ntw) wgrad_block<m>(gw, x, tw0, ntw, A, Mw, acc);
    }
    if (stream) _mm_sfence();
  }
}

}  // namespace WINO_NS
}  // namespace wino
