// The vector kernels of the fused batch norm + ReLU (_bn_relu.cc includes this file once per instruction
// set, under its #pragma GCC target): BN_W fp32 lanes (8: AVX2 + FMA, 16: AVX-512F) in namespace
// bnrelu::BN_NS, for C = NV * BN_W channels. Output rows are written with streaming stores where they
// are 64-byte aligned (the tensors are far larger than the caches). No include guard on purpose.
namespace bnrelu {
namespace BN_NS {

#if BN_W == 16
using vf = __m512;
inline vf vload(const float* p) { return _mm512_loadu_ps(p); }
inline void vstore(float* p, vf v) { _mm512_storeu_ps(p, v); }
inline void vstream(float* p, vf v) { _mm512_stream_ps(p, v); }
inline vf vzero() { return _mm512_setzero_ps(); }
inline vf vset1(float f) { return _mm512_set1_ps(f); }
inline vf vadd(vf a, vf b) { return _mm512_add_ps(a, b); }
inline vf vmax(vf a, vf b) { return _mm512_max_ps(a, b); }  // b where either is NaN: vmax(0, y) keeps a NaN y
inline vf vfmadd(vf a, vf b, vf c) { return _mm512_fmadd_ps(a, b, c); }
inline vf vpos(vf y, vf v) { return _mm512_maskz_mov_ps(_mm512_cmp_ps_mask(y, vzero(), _CMP_GT_OQ), v); }  // y > 0 ? v : 0
#else
using vf = __m256;
inline vf vload(const float* p) { return _mm256_loadu_ps(p); }
inline void vstore(float* p, vf v) { _mm256_storeu_ps(p, v); }
inline void vstream(float* p, vf v) { _mm256_stream_ps(p, v); }
inline vf vzero() { return _mm256_setzero_ps(); }
inline vf vset1(float f) { return _mm256_set1_ps(f); }
inline vf vadd(vf a, vf b) { return _mm256_add_ps(a, b); }
inline vf vmax(vf a, vf b) { return _mm256_max_ps(a, b); }
inline vf vfmadd(vf a, vf b, vf c) { return _mm256_fmadd_ps(a, b, c); }
inline vf vpos(vf y, vf v) { return _mm256_and_ps(_mm256_cmp_ps(y, vzero(), _CMP_GT_OQ), v); }
#endif
constexpr int W = BN_W;

// Over rows [r0, r1), with z = max(y + h, 0) (h: the conv bias, per channel): forward s += sum z, q += sum
// z^2; backward s += sum dout, q += sum dout z, and in x (3 C doubles) the sums of dout where y + h > 0, of
// z and the count where y + h > 0 (the conv bias's gradient is made of them: _bn_relu.cc bwd_group).
// Backward: dout is the sum of the K cotangents of dd, written to dd.sum where K > 1 (streamed: ST).
template <int NV, bool BWD, int K = 1, bool ST = false>
void sums(const float* y, const Dout& dd, const float* h, int64_t r0, int64_t r1, double* s, double* q, double* x) {
  constexpr int C = NV * W;
  vf vh[NV];
  for (int v = 0; v < NV; ++v) vh[v] = vload(h + v * W);
  for (int64_t r = r0; r < r1; r += BLOCK) {
    vf as[NV], aq[NV], am[NV], az[NV], an[NV];
    for (int v = 0; v < NV; ++v) as[v] = aq[v] = am[v] = az[v] = an[v] = vzero();
    const int64_t e = r + BLOCK < r1 ? r + BLOCK : r1;
    for (int64_t i = r; i < e; ++i) {
#pragma GCC unroll 8
      for (int v = 0; v < NV; ++v) {
        const vf yh = vadd(vload(y + i * C + v * W), vh[v]);
        const vf z = vmax(vzero(), yh);
        if (BWD) {
          const int64_t o = i * C + v * W;
          vf g = vload(dd.d[0] + o);
          if constexpr (K > 1) g = vadd(g, vload(dd.d[1] + o));
          if constexpr (K > 2) g = vadd(g, vload(dd.d[2] + o));
          if constexpr (K > 1) {
            if constexpr (ST)
              vstream(dd.sum + o, g);
            else
              vstore(dd.sum + o, g);
          }
          as[v] = vadd(as[v], g);
          aq[v] = vfmadd(g, z, aq[v]);
          am[v] = vadd(am[v], vpos(yh, g));
          az[v] = vadd(az[v], z);
          an[v] = vadd(an[v], vpos(yh, vset1(1.f)));
        } else {
          as[v] = vadd(as[v], z);
          aq[v] = vfmadd(z, z, aq[v]);
        }
      }
    }
    alignas(64) float fs[C], fq[C], fm[C], fz[C], fn[C];
    for (int v = 0; v < NV; ++v) {
      vstore(fs + v * W, as[v]);
      vstore(fq + v * W, aq[v]);
      if (BWD) {
        vstore(fm + v * W, am[v]);
        vstore(fz + v * W, az[v]);
        vstore(fn + v * W, an[v]);
      }
    }
    for (int c = 0; c < C; ++c) {
      s[c] += fs[c];
      q[c] += fq[c];
      if (BWD) {
        x[c] += fm[c];
        x[C + c] += fz[c];
        x[2 * C + c] += fn[c];
      }
    }
  }
  if constexpr (ST) _mm_sfence();
}

// out = z a + b (forward) or dy = y + h > 0 ? dout a + z b + k : 0 (backward), rows [r0, r1); z = max(y + h, 0).
template <int NV, bool BWD, bool STREAM>
void apply(const float* y, const float* d, const float* h, float* o, int64_t r0, int64_t r1, const float* a,
           const float* b, const float* k) {
  constexpr int C = NV * W;
  vf va[NV], vb[NV], vk[NV], vh[NV];
  for (int v = 0; v < NV; ++v) {
    va[v] = vload(a + v * W);
    vb[v] = vload(b + v * W);
    vk[v] = BWD ? vload(k + v * W) : vzero();
    vh[v] = vload(h + v * W);
  }
  for (int64_t i = r0; i < r1; ++i) {
#pragma GCC unroll 8
    for (int v = 0; v < NV; ++v) {
      const vf yv = vadd(vload(y + i * C + v * W), vh[v]);
      vf out;
      if (BWD)
        out = vpos(yv, vfmadd(vload(d + i * C + v * W), va[v], vfmadd(yv, vb[v], vk[v])));
      else
        out = vfmadd(vmax(vzero(), yv), va[v], vb[v]);
      if (STREAM)
        vstream(o + i * C + v * W, out);
      else
        vstore(o + i * C + v * W, out);
    }
  }
  if (STREAM) _mm_sfence();
}

// Whether rows of C floats from p may be written with streaming stores (p and every row 64-byte aligned).
inline bool streams(const float* p, int64_t C) {
  return reinterpret_cast<uintptr_t>(p) % 64 == 0 && (C * 4) % 64 == 0;
}

// The per-thread kernels for C channels (a multiple of W, at most 8 vectors), or false.
template <int NV, bool BWD>
void sums_k(const float* y, const Dout& d, const float* h, int64_t r0, int64_t r1, int64_t C, double* s, double* q,
            double* x) {
  if constexpr (BWD) {
    if (d.k > 1 && streams(d.sum, C))
      return d.k == 2 ? sums<NV, true, 2, true>(y, d, h, r0, r1, s, q, x)
                      : sums<NV, true, 3, true>(y, d, h, r0, r1, s, q, x);
    if (d.k > 1)
      return d.k == 2 ? sums<NV, true, 2>(y, d, h, r0, r1, s, q, x) : sums<NV, true, 3>(y, d, h, r0, r1, s, q, x);
  }
  return sums<NV, BWD>(y, d, h, r0, r1, s, q, x);
}

template <bool BWD>
void sums_c(const float* y, const Dout& d, const float* h, int64_t r0, int64_t r1, int64_t C, double* s, double* q,
            double* x) {
  switch (C / W) {
    case 1: return sums_k<1, BWD>(y, d, h, r0, r1, C, s, q, x);
    case 2: return sums_k<2, BWD>(y, d, h, r0, r1, C, s, q, x);
    case 4: return sums_k<4, BWD>(y, d, h, r0, r1, C, s, q, x);
    case 8: return sums_k<8, BWD>(y, d, h, r0, r1, C, s, q, x);
  }
}

template <bool BWD>
void apply_c(const float* y, const float* d, const float* h, float* o, int64_t r0, int64_t r1, int64_t C,
             const float* a, const float* b, const float* k) {
  const bool stream = streams(o, C);
#define BN_APPLY(NV)                                                      \
  return stream ? apply<NV, BWD, true>(y, d, h, o, r0, r1, a, b, k)       \
                : apply<NV, BWD, false>(y, d, h, o, r0, r1, a, b, k)
  switch (C / W) {
    case 1: BN_APPLY(1);
    case 2: BN_APPLY(2);
    case 4: BN_APPLY(4);
    case 8: BN_APPLY(8);
  }
#undef BN_APPLY
}

inline bool fits(int64_t C) { return C % W == 0 && (C / W == 1 || C / W == 2 || C / W == 4 || C / W == 8); }

#if BN_W == 16
inline float vhsum(vf v) { return _mm512_reduce_add_ps(v); }
#else
inline float vhsum(vf v) {
  const __m128 a = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  const __m128 b = _mm_add_ps(a, _mm_movehl_ps(a, a));
  return _mm_cvtss_f32(_mm_add_ss(b, _mm_movehdup_ps(b)));
}
#endif

// The first conv (3x3, one input channel, "same": _bn_relu.cc conv1), one output row of C channels: y = sum over
// the taps (i, j) in row-major order of xr[i][b + j] k[i, j] (xr: the zero-padded input rows above, at and below),
// and s, q = the row's fp32 sums of z = max(y + h, 0) and z^2.
template <int NV, bool STREAM>
void conv1_fwd_row(const float* const* xr, int64_t wd, const float* k, const float* h, float* y, float* s, float* q) {
  constexpr int C = NV * W;
  vf vh[NV], as[NV], aq[NV];
  for (int v = 0; v < NV; ++v) vh[v] = vload(h + v * W), as[v] = aq[v] = vzero();
  for (int64_t b = 0; b < wd; ++b) {
    vf acc[NV];
    for (int v = 0; v < NV; ++v) acc[v] = vzero();
    for (int t = 0; t < 9; ++t) {
      const vf xv = vset1(xr[t / 3][b + t % 3]);
#pragma GCC unroll 8
      for (int v = 0; v < NV; ++v) acc[v] = vfmadd(xv, vload(k + t * C + v * W), acc[v]);
    }
#pragma GCC unroll 8
    for (int v = 0; v < NV; ++v) {
      if (STREAM)
        vstream(y + b * C + v * W, acc[v]);
      else
        vstore(y + b * C + v * W, acc[v]);
      const vf z = vmax(vzero(), vadd(acc[v], vh[v]));
      as[v] = vadd(as[v], z);
      aq[v] = vfmadd(z, z, aq[v]);
    }
  }
  for (int v = 0; v < NV; ++v) vstore(s + v * W, as[v]), vstore(q + v * W, aq[v]);
  if constexpr (STREAM) _mm_sfence();
}

// Its backward, one row a of dL/dy (dyr[1]; dyr[0], dyr[2]: rows a + 1 and a - 1, nullptr outside the image; zero:
// a row of zeros):
// dx[b] = sum over the taps (i, j) of dyr[i][b - j + 1] . k[i, j] (the channels' products summed per lane, then
// across the lanes), and dk[i, j] = the row's sum of xr[i][b + j] dyr[1][b] (fp32, stored), two vectors of
// channels at a time (their 18 accumulators stay in registers).
template <int NV>
void conv1_bwd_row(const float* const* dyr, const float* const* xr, int64_t wd, const float* k, float* dx, float* dk,
                   const float* zero) {
  constexpr int C = NV * W;
  // dx: the edge columns tap by tap; between them every tap is inside the row, one accumulator per kernel row (the
  // missing rows of dL/dy above and below the image read as the zero row `zero`)
  const float* rows[3] = {dyr[0] ? dyr[0] : zero, dyr[1], dyr[2] ? dyr[2] : zero};
  auto edge = [&](int64_t b) {
    vf acc = vzero();
    for (int t = 0; t < 9; ++t) {
      const int64_t col = b - t % 3 + 1;
      if (col < 0 || col >= wd) continue;
      for (int v = 0; v < NV; ++v) acc = vfmadd(vload(rows[t / 3] + col * C + v * W), vload(k + t * C + v * W), acc);
    }
    dx[b] = vhsum(acc);
  };
  edge(0);
  // four columns at a time: each vector of dL/dy loaded once for the (up to three) columns it reaches, each kernel
  // vector once for the four; one accumulator per kernel row and column
  int64_t b = 1;
  for (; b + 4 < wd; b += 4) {
    vf acc[3][4];
#pragma GCC unroll 3
    for (int i = 0; i < 3; ++i) {
      for (int p = 0; p < 4; ++p) acc[i][p] = vzero();
      const float* base = rows[i] + (b - 1) * C;  // columns b - 1 .. b + 4
#pragma GCC unroll 8
      for (int v = 0; v < NV; ++v) {
        const vf k0 = vload(k + (3 * i) * C + v * W), k1 = vload(k + (3 * i + 1) * C + v * W),
                 k2 = vload(k + (3 * i + 2) * C + v * W);
#pragma GCC unroll 6
        for (int o = 0; o < 6; ++o) {  // column b - 1 + o reaches column b + p through tap j = p + 2 - o
          const vf d = vload(base + o * C + v * W);
          if (o <= 3) acc[i][o] = vfmadd(d, k2, acc[i][o]);                  // p = o, j = 2
          if (o >= 1 && o <= 4) acc[i][o - 1] = vfmadd(d, k1, acc[i][o - 1]);  // p = o - 1, j = 1
          if (o >= 2) acc[i][o - 2] = vfmadd(d, k0, acc[i][o - 2]);          // p = o - 2, j = 0
        }
      }
    }
    for (int p = 0; p < 4; ++p) dx[b + p] = vhsum(vadd(vadd(acc[0][p], acc[1][p]), acc[2][p]));
  }
  for (; b + 1 < wd; ++b) {
    vf acc[3];
#pragma GCC unroll 3
    for (int i = 0; i < 3; ++i) {
      acc[i] = vzero();
      const float* base = rows[i] + (b - 1) * C;  // tap (i, j) reads column b - j + 1
#pragma GCC unroll 3
      for (int j = 0; j < 3; ++j)
#pragma GCC unroll 8
        for (int v = 0; v < NV; ++v)
          acc[i] = vfmadd(vload(base + (2 - j) * C + v * W), vload(k + (3 * i + j) * C + v * W), acc[i]);
    }
    dx[b] = vhsum(vadd(vadd(acc[0], acc[1]), acc[2]));
  }
  if (wd > 1) edge(wd - 1);
  constexpr int NC = NV < 2 ? NV : 2;
  for (int v0 = 0; v0 < NV; v0 += NC) {
    vf dka[9][NC];
    for (int t = 0; t < 9; ++t)
      for (int u = 0; u < NC; ++u) dka[t][u] = vzero();
    for (int64_t b = 0; b < wd; ++b) {
      vf g[NC];
      for (int u = 0; u < NC; ++u) g[u] = vload(dyr[1] + b * C + (v0 + u) * W);
#pragma GCC unroll 9
      for (int t = 0; t < 9; ++t) {
        const vf xv = vset1(xr[t / 3][b + t % 3]);
        for (int u = 0; u < NC; ++u) dka[t][u] = vfmadd(xv, g[u], dka[t][u]);
      }
    }
    for (int t = 0; t < 9; ++t)
      for (int u = 0; u < NC; ++u) vstore(dk + t * C + (v0 + u) * W, dka[t][u]);
  }
}

inline void conv1_fwd_c(const float* const* xr, int64_t wd, int64_t C, const float* k, const float* h, float* y,
                        float* s, float* q) {
  const bool st = streams(y, C);
#define BN_CONV1(NV) \
  return st ? conv1_fwd_row<NV, true>(xr, wd, k, h, y, s, q) : conv1_fwd_row<NV, false>(xr, wd, k, h, y, s, q)
  switch (C / W) {
    case 1: BN_CONV1(1);
    case 2: BN_CONV1(2);
    case 4: BN_CONV1(4);
    case 8: BN_CONV1(8);
  }
#undef BN_CONV1
}

inline void conv1_bwd_c(const float* const* dyr, const float* const* xr, int64_t wd, int64_t C, const float* k,
                        float* dx, float* dk, const float* zero) {
  switch (C / W) {
    case 1: return conv1_bwd_row<1>(dyr, xr, wd, k, dx, dk, zero);
    case 2: return conv1_bwd_row<2>(dyr, xr, wd, k, dx, dk, zero);
    case 4: return conv1_bwd_row<4>(dyr, xr, wd, k, dx, dk, zero);
    case 8: return conv1_bwd_row<8>(dyr, xr, wd, k, dx, dk, zero);
  }
}

}  // namespace BN_NS
}  // namespace bnrelu
