// The two backward passes of an fp32 convolution (any stride, no dilation, non-negative pads) as
// per-tap GEMMs (oneDNN's dnnl_sgemm), for _onednn_conv.cc, which picks them per pass (SONNET_JAX_ONEDNN_WGRAD
// / _DGRAD and its `auto` rules) over oneDNN's older direct kernels. Portable C++17.
//
// Stride phases. With x zero-padded to xp (pads pt, pl), y[h, w] = sum_ij xp[sh h + i, sw w + j] K[i, j].
// Tap (i, j) = (sh qi + a, sw qj + b) reads only the phase image (a, b) of xp, P_ab[r, c] =
// xp[sh r + a, sw c + b], shifted by (qi, qj): a stride-1 tap. Laid out on a grid of width Wq =
// Wo + QW (QH = (kh - 1) / sh, QW = (kw - 1) / sw: the largest shifts), the shift is one flat offset
// qi Wq + qj. A shifted read that runs off a row's end wraps onto the next row, where it meets a
// column >= Wo of the other operand, which is kept zero: what it reads counts nothing. For stride 1
// there is one phase, xp itself.
//
// Kernel gradient: dK[i, j] = P_ab(shifted)^T G, one (Cin x Cout) GEMM per tap over a band of output
// rows, G = dL/dy on the Wq-wide grid; each OpenMP thread sums its bands into its own accumulator.
// Input gradient: the phase (a, b) of dxp is the stride-1 correlation D_ab[r, c] = sum over the taps
// of the phase of G[r - qi, c - qj] K[i, j]^T: per band of phase rows, one (rows x Cout) x (Cout x Cin)
// GEMM per tap into the phase's band buffer, then written interleaved into dx. A band owns the dx rows
// of its phase rows (sh of them per phase row): bands never overlap, every dx element is written
// (zero where no tap reaches it). With one input channel, one GEMM per phase of the band's dL/dy with all
// the phase's taps, then a shifted sum over the taps per pixel.
//
// Every buffer is taken (sonnet::Scratch) before the OpenMP region; inside it, oneDNN runs each sgemm
// on the calling thread.
#pragma once
#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <stdexcept>
#include <vector>

#include <omp.h>

#include "_native_common.h"
#include "dnnl.h"

namespace sonnet {
namespace convgemm {

inline std::atomic<long> g_wgrad_calls{0}, g_dgrad_calls{0};

// Whether the GEMM passes compute this conv: fp32, no dilation, non-negative pads (any stride).
inline bool fits(const Geometry& g, int64_t bf16) {
  return !bf16 && g.dil[0] == 0 && g.dil[1] == 0 && g.pad_l[0] >= 0 && g.pad_l[1] >= 0 && g.pad_r[0] >= 0 &&
         g.pad_r[1] >= 0 && g.strides[0] >= 1 && g.strides[1] >= 1;
}

// Rows per work unit (output rows of the kernel gradient, phase rows of the input gradient): 8, so that
// a unit's buffers stay in cache for its taps' GEMMs while each GEMM has hundreds of rows;
// SONNET_JAX_GEMM_BAND (read at each call) sets it instead.
inline int64_t band_rows(int64_t rows) {
  int64_t v = 8;
  if (const char* e = std::getenv("SONNET_JAX_GEMM_BAND")) v = std::max<int64_t>(1, std::atoll(e));
  return std::max<int64_t>(1, std::min<int64_t>(v, rows));
}

struct Phases {
  int64_t sh, sw, qh, qw, wq, ph, pw;  // ph x pw: the phases that hold taps (min(stride, kernel))
  explicit Phases(const Geometry& g)
      : sh(g.strides[0]), sw(g.strides[1]), qh((g.kh - 1) / g.strides[0]), qw((g.kw - 1) / g.strides[1]),
        wq(g.wo + (g.kw - 1) / g.strides[1]), ph(std::min(g.strides[0], g.kh)), pw(std::min(g.strides[1], g.kw)) {}
};

inline void sgemm(char ta, char tb, int64_t m, int64_t n, int64_t k, const float* a, int64_t lda, const float* b,
                  int64_t ldb, float beta, float* c, int64_t ldc, std::atomic<bool>& failed) {
  if (dnnl_sgemm(ta, tb, m, n, k, 1.f, a, lda, b, ldb, beta, c, ldc) != dnnl_success) failed = true;
}

// Phase row r (phase (a, b)) of image `img` of x, columns [0, wq), into `dst` (zero where it falls in the padding).
inline void gather_phase_row(const Geometry& g, const Phases& p, const float* img, int64_t r, int64_t a, int64_t b,
                             float* dst) {
  const int64_t hin = p.sh * r + a - g.pad_l[0], cin = g.cin;
  if (hin < 0 || hin >= g.h) {
    std::fill(dst, dst + p.wq * cin, 0.f);
    return;
  }
  // the columns c with 0 <= sw c + b - pl < w
  const int64_t off = g.pad_l[1] - b;
  const int64_t c0 = std::min(p.wq, off > 0 ? (off + p.sw - 1) / p.sw : 0);
  const int64_t last = g.w - 1 + off;  // sw c <= last (none where it is negative: C++ division truncates)
  const int64_t c1 = last < 0 ? c0 : std::max(c0, std::min(p.wq, last / p.sw + 1));
  std::fill(dst, dst + c0 * cin, 0.f);
  std::fill(dst + c1 * cin, dst + p.wq * cin, 0.f);
  const float* row = img + hin * g.w * cin;
  if (p.sw == 1) {
    std::memcpy(dst + c0 * cin, row + (c0 - off) * cin, sizeof(float) * (c1 - c0) * cin);
  } else {
    for (int64_t c = c0; c < c1; ++c) std::memcpy(dst + c * cin, row + (p.sw * c - off) * cin, sizeof(float) * cin);
  }
}

// dK (kh, kw, Cin, Cout) of one group from x and dL/dy; `budget` threads at most.
inline void wgrad(const Geometry& g, const float* x, const float* gy, float* dk, int budget) {
  const Phases p(g);
  const int64_t cin = g.cin, cout = g.cout, kk = g.k_size();
  // a phase band: its rows, plus the qw pixels the last shifted view reads past them
  const int64_t band = band_rows(g.ho);
  const int64_t bands = (g.ho + band - 1) / band, units = g.n * bands;
  const int nthr = (int)std::max<int64_t>(1, std::min<int64_t>(budget, units));
  const size_t pn = ((band + p.qh) * p.wq + p.qw) * cin, xbn = size_t(p.ph * p.pw) * pn, gbn = band * p.wq * cout;
  Scratch sc;
  std::vector<float> acc = sc.floats(size_t(nthr) * kk);  // one accumulator per thread, summed at the end
  std::vector<float> xbs = sc.floats(size_t(nthr) * xbn), gbs = sc.floats(size_t(nthr) * gbn);
  std::atomic<bool> failed{false};
#pragma omp parallel num_threads(nthr)
  {
    const int t = omp_get_thread_num(), nt = omp_get_num_threads();
    float* mine = acc.data() + size_t(t) * kk;
    float* xb = xbs.data() + size_t(t) * xbn;
    float* gb = gbs.data() + size_t(t) * gbn;
    for (int64_t u = t; u < units; u += nt) {
      const int64_t n = u / bands, h0 = (u % bands) * band, nh = std::min(band, g.ho - h0);
      // gb's columns >= wo are never written (zero from the start); rows >= nh are not read
      for (int64_t r = 0; r < nh; ++r)
        std::memcpy(&gb[r * p.wq * cout], gy + ((n * g.ho + h0 + r) * g.wo) * cout, sizeof(float) * g.wo * cout);
      const float* img = x + n * g.h * g.w * cin;
      for (int64_t a = 0; a < p.ph; ++a)
        for (int64_t b = 0; b < p.pw; ++b) {
          float* ph = xb + (a * p.pw + b) * pn;
          for (int64_t r = 0; r < nh + p.qh; ++r) gather_phase_row(g, p, img, h0 + r, a, b, ph + r * p.wq * cin);
          // the pixels read past the band's rows meet gb's zero columns; kept finite (zero)
          std::fill(ph + (nh + p.qh) * p.wq * cin, ph + ((nh + p.qh) * p.wq + p.qw) * cin, 0.f);
        }
      for (int64_t i = 0; i < g.kh; ++i)
        for (int64_t j = 0; j < g.kw; ++j) {
          const float* ph = xb + ((i % p.sh) * p.pw + j % p.sw) * pn;
          sgemm('T', 'N', cin, cout, nh * p.wq, ph + ((i / p.sh) * p.wq + j / p.sw) * cin, cin, gb, cout, 1.f,
                mine + (i * g.kw + j) * cin * cout, cout, failed);
        }
    }
  }
  if (failed) throw std::runtime_error("dnnl_sgemm failed in the kernel gradient");
  for (int64_t k = 0; k < kk; ++k) {
    float v = 0.f;
    for (int t = 0; t < nthr; ++t) v += acc[size_t(t) * kk + k];
    dk[k] = v;
  }
  g_wgrad_calls.fetch_add(1);
}

// dx (N, H, W, Cin) of one group from dL/dy and the kernel (kh, kw, Cin, Cout); `budget` threads at most.
inline void dgrad(const Geometry& g, const float* gy, const float* k, float* dx, int budget) {
  const Phases p(g);
  const int64_t cin = g.cin, cout = g.cout;
  const int64_t rows = (g.pad_l[0] + g.h + p.sh - 1) / p.sh;  // phase rows that hold rows of dx
  const int64_t band = band_rows(rows);
  const int64_t bands = (rows + band - 1) / band, units = g.n * bands;
  const int nthr = (int)std::max<int64_t>(1, std::min<int64_t>(budget, units));
  // gb: qw zero pixels (what the most shifted view reads before the band), then qh + band rows of dL/dy
  // db: per phase row parity a < ph, the band's phase rows with the sw column phases interleaved (pixel
  // sw c + b of a dxp row at (sw c + b) cin: a dx row is one contiguous run); phases b >= pw stay zero
  const size_t gbn = (p.qw + (p.qh + band) * p.wq) * cout, dn = band * p.wq * p.sw * cin, dbn = size_t(p.ph) * dn;
  // One input channel (the SoNNET's first convs): per phase, one GEMM of all the band's dL/dy pixels with its
  // taps' kernel columns, Z = gb (pixels x cout) K_ab (cout x taps), then each dx pixel sums its taps' shifted
  // entries of Z: dL/dy read once per phase instead of once per tap (a GEMV each)
  const int64_t zr = p.qw + (p.qh + band) * p.wq, ntap = (p.qh + 1) * (p.qw + 1);  // taps per phase, at most
  const bool one = cin == 1 && ntap <= 64;
  Scratch sc;
  std::vector<float> gbs = sc.floats(size_t(nthr) * gbn), dbs = sc.floats(size_t(nthr) * dbn);
  std::vector<float> zs = sc.floats(one ? size_t(nthr) * zr * ntap : 0);
  std::vector<float> ks = sc.floats(one ? size_t(p.ph * p.pw) * cout * ntap : 0);
  if (one)  // K_ab[c][t]: the phase's taps (i, j) in the order the loops below visit them
    for (int64_t a = 0; a < p.ph; ++a)
      for (int64_t b = 0; b < p.pw; ++b) {
        float* kab = ks.data() + (a * p.pw + b) * cout * ntap;
        int64_t tp = 0;
        for (int64_t i = a; i < g.kh; i += p.sh)
          for (int64_t j = b; j < g.kw; j += p.sw, ++tp)
            for (int64_t c = 0; c < cout; ++c) kab[c * ntap + tp] = k[(i * g.kw + j) * cout + c];
      }
  std::atomic<bool> failed{false};
#pragma omp parallel num_threads(nthr)
  {
    const int t = omp_get_thread_num(), nt = omp_get_num_threads();
    float* gb = gbs.data() + size_t(t) * gbn;
    float* db = dbs.data() + size_t(t) * dbn;
    float* z = one ? zs.data() + size_t(t) * zr * ntap : nullptr;
    for (int64_t u = t; u < units; u += nt) {
      const int64_t n = u / bands, r0 = (u % bands) * band, nr = std::min(band, rows - r0);
      // dL/dy rows r0 - qh .. r0 + nr - 1 (zero outside [0, ho)); columns >= wo stay zero from the start
      float* g0 = gb + p.qw * cout;
      for (int64_t q = 0; q < p.qh + nr; ++q) {
        const int64_t h = r0 - p.qh + q;
        float* dst = g0 + q * p.wq * cout;
        if (h >= 0 && h < g.ho)
          std::memcpy(dst, gy + ((n * g.ho + h) * g.wo) * cout, sizeof(float) * g.wo * cout);
        else
          std::fill(dst, dst + g.wo * cout, 0.f);
      }
      for (int64_t a = 0; a < p.ph; ++a)
        for (int64_t b = 0; b < p.pw; ++b) {
          float* d = db + a * dn + b * cin;
          if (one) {
            const int64_t mz = p.qw + (p.qh + nr) * p.wq;
            sgemm('N', 'N', mz, ntap, cout, gb, cout, ks.data() + (a * p.pw + b) * cout * ntap, ntap, 0.f, z, ntap,
                  failed);
            int64_t off[64], tp = 0;  // each tap's shift into z (ntap <= 64)
            for (int64_t i = a; i < g.kh; i += p.sh)
              for (int64_t j = b; j < g.kw; j += p.sw, ++tp)
                off[tp] = (p.qw + (p.qh - i / p.sh) * p.wq - j / p.sw) * ntap + tp;
            for (int64_t m = 0; m < nr * p.wq; ++m) {
              const float* zm = z + m * ntap;
              float v = zm[off[0]];
              for (int64_t q = 1; q < tp; ++q) v += zm[off[q]];
              d[m * p.sw] = v;
            }
            continue;
          }
          bool first = true;
          for (int64_t i = a; i < g.kh; i += p.sh)
            for (int64_t j = b; j < g.kw; j += p.sw) {
              const int64_t qi = i / p.sh, qj = j / p.sw;
              sgemm('N', 'T', nr * p.wq, cin, cout, g0 + ((p.qh - qi) * p.wq - qj) * cout, cout,
                    k + (i * g.kw + j) * cin * cout, cout, first ? 0.f : 1.f, d, p.sw * cin, failed);
              first = false;
            }
        }
      // dx rows sh r + a - pt of the band's phase rows r, interleaved from the phases (zero where none reaches)
      for (int64_t q = 0; q < nr; ++q)
        for (int64_t a = 0; a < p.sh; ++a) {
          const int64_t h = p.sh * (r0 + q) + a - g.pad_l[0];
          if (h < 0 || h >= g.h) continue;
          float* out = dx + ((n * g.h + h) * g.w) * cin;
          if (a >= p.ph) {
            std::fill(out, out + g.w * cin, 0.f);
            continue;
          }
          const int64_t got = std::clamp<int64_t>(p.wq * p.sw - g.pad_l[1], 0, g.w);  // dx columns inside db
          std::memcpy(out, db + a * dn + (q * p.wq * p.sw + g.pad_l[1]) * cin, sizeof(float) * got * cin);
          std::fill(out + got * cin, out + g.w * cin, 0.f);
        }
    }
  }
  if (failed) throw std::runtime_error("dnnl_sgemm failed in the input gradient");
  g_dgrad_calls.fetch_add(1);
}

}  // namespace convgemm
}  // namespace sonnet
