// oneDNN 2-D convolution (forward, input gradient, kernel gradient) as XLA FFI custom calls.
//
// Built on demand by sonnet_jax/models/onednn.py (g++ against jaxlib's FFI headers and the
// onednn-devel-cpu-gomp wheel). Layout: x (G..., N, H, W, Cin) NHWC, kernel (G..., kh, kw, Cin,
// Cout) HWIO, y (G..., N, Ho, Wo, Cout); every dimension before the last four is a group (vmapped
// folds) and is looped over here, one dense convolution per group. Attributes: stride, pad_lo,
// pad_hi, dilation (each two int64; dilation in XLA's convention, 1 = none), bf16. Buffers are fp32;
// with bf16 = 1 the operands (x, kernel, incoming gradient) are rounded to bfloat16 inside the
// call and the products accumulated in fp32 (AMX on CPUs that have it); outputs stay fp32.
#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <map>
#include <memory>
#include <mutex>
#include <stdexcept>
#include <string>
#include <tuple>
#include <vector>

#include <immintrin.h>
#include <omp.h>

#include <chrono>

#include "dnnl.hpp"
#include "_winograd.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using dnnl::memory;
using tag = dnnl::memory::format_tag;
using dt = dnnl::memory::data_type;

namespace {

dnnl::engine& cpu_engine() {
  static dnnl::engine eng(dnnl::engine::kind::cpu, 0);
  return eng;
}

// Primitive descriptors and primitives are built once per (op, precision, geometry): building a
// brgemm convolution's descriptor costs milliseconds. The scratchpad is the caller's (allocated
// per call), so one cached primitive may run on several threads at once.
template <typename P>
struct Cached {
  typename P::primitive_desc pd;
  P prim;
};

dnnl::primitive_attr user_scratchpad() {
  dnnl::primitive_attr a;
  a.set_scratchpad_mode(dnnl::scratchpad_mode::user);
  return a;
}

using Key = std::vector<int64_t>;

template <typename P, typename Make>
std::shared_ptr<Cached<P>> cached(const Key& key, Make&& make) {
  static std::mutex mu;
  static std::map<Key, std::shared_ptr<Cached<P>>> cache;
  {
    std::lock_guard<std::mutex> lock(mu);
    auto it = cache.find(key);
    if (it != cache.end()) return it->second;
  }
  auto pd = make();
  auto c = std::make_shared<Cached<P>>(Cached<P>{pd, P(pd)});
  std::lock_guard<std::mutex> lock(mu);
  return cache.emplace(key, c).first->second;
}

struct Geometry {
  int64_t groups = 1, n, h, w, cin, kh, kw, cout, ho, wo;
  memory::dims strides, pad_l, pad_r, dil;
  // elements of one group's x, kernel and y
  int64_t x_size() const { return n * h * w * cin; }
  int64_t k_size() const { return kh * kw * cin * cout; }
  int64_t y_size() const { return n * ho * wo * cout; }
  Key key(int64_t op, int64_t bf16) const {
    return {op, bf16, n, h, w, cin, kh, kw, cout, ho, wo, strides[0], strides[1], pad_l[0], pad_l[1],
            pad_r[0], pad_r[1], dil[0], dil[1]};
  }
};

int64_t prod(ffi::Span<const int64_t> d, size_t upto) {
  int64_t p = 1;
  for (size_t i = 0; i < upto; ++i) p *= d[i];
  return p;
}

ffi::Error geometry(ffi::Span<const int64_t> xd, ffi::Span<const int64_t> kd, ffi::Span<const int64_t> yd,
                    ffi::Span<const int64_t> stride, ffi::Span<const int64_t> pad_lo,
                    ffi::Span<const int64_t> pad_hi, ffi::Span<const int64_t> dilation, Geometry* g) {
  size_t r = xd.size();
  if (r < 4 || kd.size() != r || yd.size() != r)
    return ffi::Error::InvalidArgument("onednn conv: x, kernel and y need the same rank >= 4");
  if (stride.size() != 2 || pad_lo.size() != 2 || pad_hi.size() != 2 || dilation.size() != 2)
    return ffi::Error::InvalidArgument("onednn conv: stride, pad_lo, pad_hi, dilation need 2 values each");
  for (size_t i = 0; i + 4 < r; ++i)
    if (xd[i] != kd[i] || xd[i] != yd[i])
      return ffi::Error::InvalidArgument("onednn conv: group dimensions of x, kernel and y differ");
  g->groups = prod(xd, r - 4);
  g->n = xd[r - 4]; g->h = xd[r - 3]; g->w = xd[r - 2]; g->cin = xd[r - 1];
  g->kh = kd[r - 4]; g->kw = kd[r - 3]; g->cout = kd[r - 1];
  g->ho = yd[r - 3]; g->wo = yd[r - 2];
  if (kd[r - 2] != g->cin || yd[r - 1] != g->cout || yd[r - 4] != g->n)
    return ffi::Error::InvalidArgument("onednn conv: channel or batch sizes of x, kernel and y disagree");
  g->strides = {stride[0], stride[1]};
  g->pad_l = {pad_lo[0], pad_lo[1]};
  g->pad_r = {pad_hi[0], pad_hi[1]};
  g->dil = {dilation[0] - 1, dilation[1] - 1};  // oneDNN counts the gaps
  return ffi::Error::Success();
}

// x, y: the compute type (f32 or bf16) in NHWC; x32, y32, k_user: the fp32 buffers XLA hands over.
struct Descs {
  memory::desc x, y, k_any, x32, y32, k_user;
};

Descs descs(const Geometry& g, dt d) {
  Descs s;
  s.x = memory::desc({g.n, g.cin, g.h, g.w}, d, tag::nhwc);
  s.y = memory::desc({g.n, g.cout, g.ho, g.wo}, d, tag::nhwc);
  s.k_any = memory::desc({g.cout, g.cin, g.kh, g.kw}, d, tag::any);
  s.x32 = memory::desc({g.n, g.cin, g.h, g.w}, dt::f32, tag::nhwc);
  s.y32 = memory::desc({g.n, g.cout, g.ho, g.wo}, dt::f32, tag::nhwc);
  s.k_user = memory::desc({g.cout, g.cin, g.kh, g.kw}, dt::f32, tag::hwio);
  return s;
}

// The forward descriptor the backward primitives take as a hint.
dnnl::convolution_forward::primitive_desc fwd_hint(const Geometry& g, const Descs& s) {
  return dnnl::convolution_forward::primitive_desc(cpu_engine(), dnnl::prop_kind::forward_training,
                                                   dnnl::algorithm::convolution_direct, s.x, s.k_any, s.y, g.strides,
                                                   g.dil, g.pad_l, g.pad_r);
}

// f32 user buffer -> memory of descriptor `want` (a reorder when layout or type differ).
memory as(dnnl::stream& st, const memory::desc& user_md, void* ptr, const memory::desc& want) {
  memory user(user_md, cpu_engine(), ptr);
  if (want == user_md) return user;
  memory out(want, cpu_engine());
  dnnl::reorder(user, out).execute(st, user, out);
  return out;
}

template <typename F>
ffi::Error guarded(F&& f) {
  try {
    return f();
  } catch (const dnnl::error& e) {
    return ffi::Error::Internal(std::string("oneDNN: ") + e.what());
  } catch (const std::exception& e) {
    return ffi::Error::Internal(std::string("onednn conv: ") + e.what());
  }
}

ffi::Error ConvFwdImpl(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> k, ffi::ResultBuffer<ffi::F32> y,
                       ffi::Span<const int64_t> stride, ffi::Span<const int64_t> pad_lo,
                       ffi::Span<const int64_t> pad_hi, ffi::Span<const int64_t> dilation, int64_t bf16) {
  return guarded([&]() -> ffi::Error {
    Geometry g;
    if (auto e = geometry(x.dimensions(), k.dimensions(), y->dimensions(), stride, pad_lo, pad_hi, dilation, &g);
        e.failure())
      return e;
    if (x.element_count() == 0 || y->element_count() == 0) return ffi::Error::Success();
    Descs s = descs(g, bf16 ? dt::bf16 : dt::f32);
    auto c = cached<dnnl::convolution_forward>(g.key(0, bf16), [&] {
      return dnnl::convolution_forward::primitive_desc(cpu_engine(), dnnl::prop_kind::forward_training,
                                                       dnnl::algorithm::convolution_direct, s.x, s.k_any, s.y32,
                                                       g.strides, g.dil, g.pad_l, g.pad_r, user_scratchpad());
    });
    auto& pd = c->pd;
    dnnl::stream st(cpu_engine());
    memory scratch(pd.scratchpad_desc(), cpu_engine());
    const int64_t xs = g.x_size(), ks = g.k_size(), ys = g.y_size();
    for (int64_t i = 0; i < g.groups; ++i) {
      memory X = as(st, s.x32, x.typed_data() + i * xs, pd.src_desc());
      memory K = as(st, s.k_user, k.typed_data() + i * ks, pd.weights_desc());
      memory Y(s.y32, cpu_engine(), y->typed_data() + i * ys);
      c->prim.execute(st, {{DNNL_ARG_SRC, X}, {DNNL_ARG_WEIGHTS, K}, {DNNL_ARG_DST, Y}, {DNNL_ARG_SCRATCHPAD, scratch}});
    }
    st.wait();
    return ffi::Error::Success();
  });
}

// dx from g = dL/dy and the kernel.
ffi::Error ConvBwdDataImpl(ffi::Buffer<ffi::F32> gy, ffi::Buffer<ffi::F32> k, ffi::ResultBuffer<ffi::F32> dx,
                           ffi::Span<const int64_t> stride, ffi::Span<const int64_t> pad_lo,
                           ffi::Span<const int64_t> pad_hi, ffi::Span<const int64_t> dilation, int64_t bf16) {
  return guarded([&]() -> ffi::Error {
    Geometry g;
    if (auto e = geometry(dx->dimensions(), k.dimensions(), gy.dimensions(), stride, pad_lo, pad_hi, dilation, &g);
        e.failure())
      return e;
    if (dx->element_count() == 0) return ffi::Error::Success();
    if (gy.element_count() == 0) {
      std::memset(dx->untyped_data(), 0, dx->size_bytes());
      return ffi::Error::Success();
    }
    Descs s = descs(g, bf16 ? dt::bf16 : dt::f32);
    auto c = cached<dnnl::convolution_backward_data>(g.key(1, bf16), [&] {
      return dnnl::convolution_backward_data::primitive_desc(cpu_engine(), dnnl::algorithm::convolution_direct, s.x32,
                                                             s.k_any, s.y, g.strides, g.dil, g.pad_l, g.pad_r,
                                                             fwd_hint(g, s),
                                                             user_scratchpad());
    });
    auto& pd = c->pd;
    dnnl::stream st(cpu_engine());
    memory scratch(pd.scratchpad_desc(), cpu_engine());
    const int64_t xs = g.x_size(), ks = g.k_size(), ys = g.y_size();
    for (int64_t i = 0; i < g.groups; ++i) {
      memory G = as(st, s.y32, gy.typed_data() + i * ys, pd.diff_dst_desc());
      memory K = as(st, s.k_user, k.typed_data() + i * ks, pd.weights_desc());
      memory DX(s.x32, cpu_engine(), dx->typed_data() + i * xs);
      c->prim.execute(st, {{DNNL_ARG_DIFF_DST, G}, {DNNL_ARG_WEIGHTS, K}, {DNNL_ARG_DIFF_SRC, DX},
                           {DNNL_ARG_SCRATCHPAD, scratch}});
    }
    st.wait();
    return ffi::Error::Success();
  });
}

// The kernel gradient as kh * kw GEMMs, for stride 1, no dilation, fp32 and non-negative pads:
//   dK[i, j] = Xp_ij^T Gp   (Cin x Cout per kernel tap (i, j))
// Gp is dL/dy on the padded grid (Hp, Wp) = (Ho + kh - 1, Wo + kw - 1), zero outside (Ho, Wo); Xp is
// x zero-padded into the same grid; both are flattened over (image, row, column). Xp_ij is Xp shifted
// by i rows and j columns, which in the flat buffer is one offset, (i * Wp + j) rows: a row of Gp
// that holds an output position (h, w) meets the input pixel (h + i, w + j) it saw, and the rows of Gp
// outside (Ho, Wo) are zero, so what their shifted reads meet counts nothing. The pixels are cut
// into bands of 8 output rows of one image, spread over the OpenMP threads, each thread summing its
// bands' kh * kw GEMMs into its own accumulator. Used where oneDNN has no brgemm backward-weights convolution (oneDNN 3.2 on AVX2-only
// CPUs runs its older direct kernel there, about 3x the forward's time).
struct WgradPlan {
  bool gemm = false;
  std::string conv_impl;
};

std::atomic<long> g_wgrad_gemm_calls{0};

bool wgrad_gemm_fits(const Geometry& g, int64_t bf16) {
  return !bf16 && g.strides[0] == 1 && g.strides[1] == 1 && g.dil[0] == 0 && g.dil[1] == 0 && g.pad_l[0] >= 0 &&
         g.pad_l[1] >= 0 && g.pad_r[0] >= 0 && g.pad_r[1] >= 0;
}

// SONNET_JAX_ONEDNN_WGRAD: "conv" (always oneDNN's convolution), "gemm" (the GEMMs wherever they
// fit), "auto" (default: the GEMMs where they fit, both channel counts are >= 16 and oneDNN's
// backward-weights convolution is not a brgemm kernel).
bool wgrad_use_gemm(const Geometry& g, int64_t bf16, const std::string& conv_impl) {
  const char* env = std::getenv("SONNET_JAX_ONEDNN_WGRAD");
  const std::string mode = env ? env : "auto";
  if (mode == "conv" || !wgrad_gemm_fits(g, bf16)) return false;
  if (mode == "gemm") return true;
  return g.cin >= 16 && g.cout >= 16 && conv_impl.find("brg") == std::string::npos;
}

void wgrad_gemm(const Geometry& g, const float* x, const float* gy, float* dk) {
  const int64_t Wp = g.wo + g.kw - 1;
  const int64_t band = 8;  // output rows per work unit: its x and dL/dy bands stay in cache for the kh*kw GEMMs
  const int64_t bands = (g.ho + band - 1) / band, units = g.n * bands;
  const int64_t kk = g.k_size();
  const int nthr = std::max<int64_t>(1, std::min<int64_t>(omp_get_max_threads(), units));
  std::vector<float> acc(size_t(nthr) * kk, 0.f);  // one accumulator per thread, summed at the end
  std::atomic<bool> failed{false};
#pragma omp parallel num_threads(nthr)
  {
    const int t = omp_get_thread_num(), nt = omp_get_num_threads();
    float* mine = acc.data() + size_t(t) * kk;
    // the band's padded input rows, plus the rows the last shifted view reads past them
    std::vector<float> xb(((band + g.kh - 1) * Wp + g.kw) * g.cin), gb(band * Wp * g.cout);
    for (int64_t u = t; u < units; u += nt) {
      const int64_t b = u / bands, h0 = (u % bands) * band, nh = std::min(band, g.ho - h0);
      // gb's columns >= wo are never written (zero from the start); rows >= nh are not read
      for (int64_t r = 0; r < nh; ++r)
        std::memcpy(&gb[r * Wp * g.cout], gy + ((b * g.ho + h0 + r) * g.wo) * g.cout, sizeof(float) * g.wo * g.cout);
      std::fill(xb.begin(), xb.end(), 0.f);  // the rows that fall in the top/bottom padding differ per band
      for (int64_t r = 0; r < nh + g.kh - 1; ++r) {
        const int64_t hin = h0 + r - g.pad_l[0];
        if (hin >= 0 && hin < g.h)
          std::memcpy(&xb[(r * Wp + g.pad_l[1]) * g.cin], x + ((b * g.h + hin) * g.w) * g.cin,
                      sizeof(float) * g.w * g.cin);
      }
      for (int64_t i = 0; i < g.kh; ++i)
        for (int64_t j = 0; j < g.kw; ++j)  // inside this parallel region oneDNN runs each sgemm on one thread
          if (dnnl_sgemm('T', 'N', g.cin, g.cout, nh * Wp, 1.f, &xb[(i * Wp + j) * g.cin], g.cin, gb.data(), g.cout,
                         1.f, mine + (i * g.kw + j) * g.cin * g.cout, g.cout) != dnnl_success)
            failed = true;
    }
  }
  if (failed) throw std::runtime_error("dnnl_sgemm failed in the kernel gradient");
  for (int64_t k = 0; k < kk; ++k) {
    float v = 0.f;
    for (int t = 0; t < nthr; ++t) v += acc[size_t(t) * kk + k];
    dk[k] = v;
  }
  g_wgrad_gemm_calls.fetch_add(1);
}

dnnl::convolution_backward_weights::primitive_desc bwd_weights_pd(const Geometry& g, int64_t bf16) {
  Descs s = descs(g, bf16 ? dt::bf16 : dt::f32);
  memory::desc k_any32({g.cout, g.cin, g.kh, g.kw}, dt::f32, tag::any);
  return dnnl::convolution_backward_weights::primitive_desc(cpu_engine(), dnnl::algorithm::convolution_direct, s.x,
                                                            k_any32, s.y, g.strides, g.dil, g.pad_l, g.pad_r,
                                                            fwd_hint(g, s), user_scratchpad());
}

// dK (HWIO) from x and g = dL/dy.
ffi::Error ConvBwdWeightsImpl(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> gy, ffi::ResultBuffer<ffi::F32> dk,
                              ffi::Span<const int64_t> stride, ffi::Span<const int64_t> pad_lo,
                              ffi::Span<const int64_t> pad_hi, ffi::Span<const int64_t> dilation, int64_t bf16) {
  return guarded([&]() -> ffi::Error {
    Geometry g;
    if (auto e = geometry(x.dimensions(), dk->dimensions(), gy.dimensions(), stride, pad_lo, pad_hi, dilation, &g);
        e.failure())
      return e;
    if (dk->element_count() == 0) return ffi::Error::Success();
    if (x.element_count() == 0 || gy.element_count() == 0) {
      std::memset(dk->untyped_data(), 0, dk->size_bytes());
      return ffi::Error::Success();
    }
    Descs s = descs(g, bf16 ? dt::bf16 : dt::f32);
    auto c = cached<dnnl::convolution_backward_weights>(g.key(2, bf16), [&] { return bwd_weights_pd(g, bf16); });
    auto& pd = c->pd;
    const int64_t xs = g.x_size(), ks = g.k_size(), ys = g.y_size();
    if (wgrad_use_gemm(g, bf16, pd.impl_info_str())) {
      for (int64_t i = 0; i < g.groups; ++i)
        wgrad_gemm(g, x.typed_data() + i * xs, gy.typed_data() + i * ys, dk->typed_data() + i * ks);
      return ffi::Error::Success();
    }
    dnnl::stream st(cpu_engine());
    memory scratch(pd.scratchpad_desc(), cpu_engine());
    const bool direct = pd.diff_weights_desc() == s.k_user;
    memory DKb = direct ? memory() : memory(pd.diff_weights_desc(), cpu_engine());
    for (int64_t i = 0; i < g.groups; ++i) {
      memory X = as(st, s.x32, x.typed_data() + i * xs, pd.src_desc());
      memory G = as(st, s.y32, gy.typed_data() + i * ys, pd.diff_dst_desc());
      memory DK(s.k_user, cpu_engine(), dk->typed_data() + i * ks);
      c->prim.execute(st, {{DNNL_ARG_SRC, X}, {DNNL_ARG_DIFF_DST, G}, {DNNL_ARG_DIFF_WEIGHTS, direct ? DK : DKb},
                           {DNNL_ARG_SCRATCHPAD, scratch}});
      if (!direct) dnnl::reorder(DKb, DK).execute(st, DKb, DK);
    }
    st.wait();
    return ffi::Error::Success();
  });
}


// Whether the CPU runs AVX2 + FMA. SONNET_JAX_CPU_NO_AVX2 set to anything but "" or "0" (read at
// each call) says it does not: the refusal a CPU without them gets, testable on one that has them.
bool cpu_has_avx2_fma() {
  const char* no = std::getenv("SONNET_JAX_CPU_NO_AVX2");
  if (no && *no && std::strcmp(no, "0") != 0) return false;
  return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
}

// Winograd F(m x m, 3x3), m = 2 or 4 (_winograd.h): 3x3 kernels, stride 1, no dilation, fp32,
// channels in multiples of 16, pads 0..2, on a CPU with AVX-512F or AVX2 + FMA (wino::choose_isa:
// *isa gets the one this call runs); anything else is refused here (the Python side sends only
// what fits: onednn.winograd_native_fits).
const char* wino_refusal(const Geometry& g, int64_t tile, int* isa) {
  if (!cpu_has_avx2_fma()) return "the CPU lacks AVX2 + FMA";
  const char* why = nullptr;
  if (!(*isa = wino::choose_isa(&why))) return why;
  if (tile != 2 && tile != 4) return "the tile is not 2 or 4";
  if (g.kh != 3 || g.kw != 3) return "the kernel is not 3x3";
  if (g.strides[0] != 1 || g.strides[1] != 1 || g.dil[0] != 0 || g.dil[1] != 0) return "stride or dilation is not 1";
  if (g.cin % 16 || g.cout % 16) return "channels are not multiples of 16";
  for (int i = 0; i < 2; ++i)
    if (g.pad_l[i] < 0 || g.pad_l[i] > 2 || g.pad_r[i] < 0 || g.pad_r[i] > 2) return "pads are outside 0..2";
  if (g.ho != g.h + g.pad_l[0] + g.pad_r[0] - 2 || g.wo != g.w + g.pad_l[1] + g.pad_r[1] - 2)
    return "the output size does not match the pads";
  return nullptr;
}

// The Winograd handlers' geometry (x, kernel, y dimensions as for oneDNN's), refused where it does not fit.
ffi::Error wino_geometry(ffi::Span<const int64_t> xd, ffi::Span<const int64_t> kd, ffi::Span<const int64_t> yd,
                         ffi::Span<const int64_t> stride, ffi::Span<const int64_t> pad_lo,
                         ffi::Span<const int64_t> pad_hi, ffi::Span<const int64_t> dilation, int64_t tile,
                         Geometry* g, int* isa) {
  if (auto e = geometry(xd, kd, yd, stride, pad_lo, pad_hi, dilation, g); e.failure()) return e;
  if (const char* why = wino_refusal(*g, tile, isa)) return ffi::Error::InvalidArgument(std::string("winograd conv: ") + why);
  return ffi::Error::Success();
}

ffi::Error WinoFwdImpl(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> k, ffi::ResultBuffer<ffi::F32> y,
                       ffi::Span<const int64_t> stride, ffi::Span<const int64_t> pad_lo,
                       ffi::Span<const int64_t> pad_hi, ffi::Span<const int64_t> dilation, int64_t tile) {
  Geometry g;
  int isa = 0;
  if (auto e = wino_geometry(x.dimensions(), k.dimensions(), y->dimensions(), stride, pad_lo, pad_hi, dilation, tile, &g, &isa);
      e.failure())
    return e;
  if (y->element_count() == 0) return ffi::Error::Success();
  wino::Geo wg{g.n, g.h, g.w, g.cin, g.cout, g.ho, g.wo, g.pad_l[0], g.pad_l[1], (int)tile};
  std::vector<float> U((size_t)wg.points() * g.cin * g.cout);
  for (int64_t i = 0; i < g.groups; ++i) {
    wino::kernel_transform(k.typed_data() + i * g.k_size(), g.cin, g.cout, false, wg.m, U.data());
    wino::fwd(wg, x.typed_data() + i * g.x_size(), U.data(), y->typed_data() + i * g.y_size(), isa);
  }
  return ffi::Error::Success();
}

ffi::Error WinoBwdDataImpl(ffi::Buffer<ffi::F32> gy, ffi::Buffer<ffi::F32> k, ffi::ResultBuffer<ffi::F32> dx,
                           ffi::Span<const int64_t> stride, ffi::Span<const int64_t> pad_lo,
                           ffi::Span<const int64_t> pad_hi, ffi::Span<const int64_t> dilation, int64_t tile) {
  Geometry g;
  int isa = 0;
  if (auto e = wino_geometry(dx->dimensions(), k.dimensions(), gy.dimensions(), stride, pad_lo, pad_hi, dilation, tile, &g, &isa);
      e.failure())
    return e;
  if (dx->element_count() == 0) return ffi::Error::Success();
  // dx = dy (padded by 2 - pad) correlated with the kernel flipped in space, Ci and Co swapped
  wino::Geo wg{g.n, g.ho, g.wo, g.cout, g.cin, g.h, g.w, 2 - g.pad_l[0], 2 - g.pad_l[1], (int)tile};
  std::vector<float> U((size_t)wg.points() * g.cin * g.cout);
  for (int64_t i = 0; i < g.groups; ++i) {
    wino::kernel_transform(k.typed_data() + i * g.k_size(), g.cin, g.cout, true, wg.m, U.data());
    wino::fwd(wg, gy.typed_data() + i * g.y_size(), U.data(), dx->typed_data() + i * g.x_size(), isa);
  }
  return ffi::Error::Success();
}

ffi::Error WinoBwdWeightsImpl(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> gy, ffi::ResultBuffer<ffi::F32> dk,
                              ffi::Span<const int64_t> stride, ffi::Span<const int64_t> pad_lo,
                              ffi::Span<const int64_t> pad_hi, ffi::Span<const int64_t> dilation, int64_t tile) {
  Geometry g;
  int isa = 0;
  if (auto e = wino_geometry(x.dimensions(), dk->dimensions(), gy.dimensions(), stride, pad_lo, pad_hi, dilation, tile, &g, &isa);
      e.failure())
    return e;
  if (dk->element_count() == 0) return ffi::Error::Success();
  wino::Geo wg{g.n, g.h, g.w, g.cin, g.cout, g.ho, g.wo, g.pad_l[0], g.pad_l[1], (int)tile};
  for (int64_t i = 0; i < g.groups; ++i)
    wino::wgrad(wg, x.typed_data() + i * g.x_size(), gy.typed_data() + i * g.y_size(), dk->typed_data() + i * g.k_size(), isa);
  return ffi::Error::Success();
}

}  // namespace

// The handlers' signature: two fp32 operands, one fp32 result, the conv geometry, then one int64
// attribute: "bf16" for oneDNN's convolutions, "tile" for the Winograd ones.
#define SONNET_CONV_BINDING(LAST)                                                                   \
  ffi::Ffi::Bind()                                                                                  \
      .Arg<ffi::Buffer<ffi::F32>>()                                                                 \
      .Arg<ffi::Buffer<ffi::F32>>()                                                                 \
      .Ret<ffi::Buffer<ffi::F32>>()                                                                 \
      .Attr<ffi::Span<const int64_t>>("stride")                                                     \
      .Attr<ffi::Span<const int64_t>>("pad_lo")                                                     \
      .Attr<ffi::Span<const int64_t>>("pad_hi")                                                     \
      .Attr<ffi::Span<const int64_t>>("dilation")                                                   \
      .Attr<int64_t>(LAST)

XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetConvFwd, ConvFwdImpl, SONNET_CONV_BINDING("bf16"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetConvBwdData, ConvBwdDataImpl, SONNET_CONV_BINDING("bf16"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetConvBwdWeights, ConvBwdWeightsImpl, SONNET_CONV_BINDING("bf16"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetWinoFwd, WinoFwdImpl, SONNET_CONV_BINDING("tile"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetWinoBwdData, WinoBwdDataImpl, SONNET_CONV_BINDING("tile"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetWinoBwdWeights, WinoBwdWeightsImpl, SONNET_CONV_BINDING("tile"));

extern "C" int sonnet_onednn_version() {
  const dnnl_version_t* v = dnnl_version();
  return static_cast<int>(v->major * 10000 + v->minor * 100 + v->patch);
}

// How the kernel gradient of a stride-1 (B, H, W, cin) x (kh, kw, cin, cout) conv with pads
// (pt, pl, pb, pr) runs here: writes oneDNN's backward-weights implementation name into buf and
// returns 1 when the GEMM path is taken (SONNET_JAX_ONEDNN_WGRAD as set now), 0 when oneDNN's
// convolution is, -1 on error.
extern "C" int sonnet_onednn_wgrad_plan(int64_t n, int64_t h, int64_t w, int64_t cin, int64_t cout, int64_t kh,
                                        int64_t kw, int64_t pt, int64_t pl, int64_t pb, int64_t pr, char* buf,
                                        int len) {
  try {
    Geometry g;
    g.n = n; g.h = h; g.w = w; g.cin = cin; g.cout = cout; g.kh = kh; g.kw = kw;
    g.ho = h + pt + pb - kh + 1; g.wo = w + pl + pr - kw + 1;
    g.strides = {1, 1}; g.pad_l = {pt, pl}; g.pad_r = {pb, pr}; g.dil = {0, 0};
    const std::string impl = bwd_weights_pd(g, 0).impl_info_str();
    std::snprintf(buf, len, "%s", impl.c_str());
    return wgrad_use_gemm(g, 0, impl) ? 1 : 0;
  } catch (...) {
    return -1;
  }
}

// How many native Winograd passes (per group) ran with the AVX-512F kernels (avx512 != 0) or the
// AVX2 + FMA ones in this process.
extern "C" long sonnet_winograd_isa_calls(int avx512) { return wino::isa_calls[avx512 != 0].load(); }

// How many kernel gradients (per group) the GEMM path computed in this process.
extern "C" long sonnet_onednn_wgrad_gemm_calls() { return g_wgrad_gemm_calls.load(); }

// ---------------------------------------------------------------------------------------------
// The fp32 FMA peak of this CPU, measured: every OpenMP thread runs independent chains of vector
// FMAs (enough of them to cover the FMA latency on two pipes) for about `seconds`. The widest
// vector ISA the CPU reports is used (AVX-512F, else AVX2 + FMA); *isa gets 512, 256 or 0 (none:
// nothing measured, returns 0). Returns GFLOP/s (an FMA is 2 FLOPs) over all threads.
namespace {

__attribute__((target("avx2,fma"))) double fma_chains_avx2(int64_t iters) {
  __m256 a[12];
  for (int j = 0; j < 12; ++j) a[j] = _mm256_set1_ps(1.0f + 1e-3f * j);
  const __m256 m = _mm256_set1_ps(0.999999f), c = _mm256_set1_ps(1e-7f);
  for (int64_t i = 0; i < iters; ++i) {
#pragma GCC unroll 12
    for (int j = 0; j < 12; ++j) a[j] = _mm256_fmadd_ps(a[j], m, c);
  }
  __m256 s = a[0];
  for (int j = 1; j < 12; ++j) s = _mm256_add_ps(s, a[j]);
  float out[8];
  _mm256_storeu_ps(out, s);
  volatile float sink = out[0];
  (void)sink;
  return 2.0 * 8 * 12 * static_cast<double>(iters);
}

__attribute__((target("avx512f"))) double fma_chains_avx512(int64_t iters) {
  __m512 a[16];
  for (int j = 0; j < 16; ++j) a[j] = _mm512_set1_ps(1.0f + 1e-3f * j);
  const __m512 m = _mm512_set1_ps(0.999999f), c = _mm512_set1_ps(1e-7f);
  for (int64_t i = 0; i < iters; ++i) {
#pragma GCC unroll 16
    for (int j = 0; j < 16; ++j) a[j] = _mm512_fmadd_ps(a[j], m, c);
  }
  __m512 s = a[0];
  for (int j = 1; j < 16; ++j) s = _mm512_add_ps(s, a[j]);
  volatile float sink = _mm512_reduce_add_ps(s);
  (void)sink;
  return 2.0 * 16 * 16 * static_cast<double>(iters);
}

}  // namespace

extern "C" double sonnet_fma_peak_gflops(double seconds, int* isa, int* threads) {
  __builtin_cpu_init();
  const int width = __builtin_cpu_supports("avx512f")                                    ? 512
                    : (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) ? 256
                                                                                       : 0;
  *isa = width;
  *threads = omp_get_max_threads();
  if (width == 0) return 0.0;
  double flops = 0.0;
  const auto t0 = std::chrono::steady_clock::now();
#pragma omp parallel reduction(+ : flops)
  {
    const int64_t block = 1 << 20;  // a few ms of FMAs between clock reads
    do {
      flops += width == 512 ? fma_chains_avx512(block) : fma_chains_avx2(block);
    } while (std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() < seconds);
  }
  const double dt = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return flops / dt / 1e9;
}
