// oneDNN 2-D convolution (forward, input gradient, kernel gradient) as XLA FFI custom calls, with the
// native strided kernels (_strided.h) in its place where they fit (SONNET_JAX_NATIVE_STRIDED, below).
//
// Built on demand by sonnet_jax/ops/native.py (g++ against jaxlib's FFI headers and the
// onednn-devel-cpu-gomp wheel), into one library with _winograd_ffi.cc (the native Winograd
// handlers, which need no oneDNN). Portable: no x86 intrinsics here (the native strided kernels are compiled for
// x86-64 only, SONNET_X86). Layout: x (G..., N, H, W, Cin) NHWC, kernel (G..., kh, kw, Cin,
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

#include <omp.h>

#include "_conv_gemm.h"
#include "_native_common.h"
#include "dnnl.hpp"
#include "xla/ffi/api/ffi.h"
#if SONNET_X86
#include "_strided.h"
#endif

namespace ffi = xla::ffi;
using sonnet::Geometry;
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

using sonnet::geometry;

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

// A handler body with no exception escaping it (sonnet::guarded), oneDNN's errors named as such,
// and oneDNN's OpenMP team on this thread set to the call's share of the thread budget.
template <typename F>
ffi::Error guarded(F&& f) noexcept {
  return sonnet::guarded("onednn conv", [&]() -> ffi::Error {
    try {
      sonnet::Team team(sonnet::thread_budget());
      const int before = omp_get_max_threads();
      omp_set_num_threads(team.size());  // this (XLA) thread's next parallel regions: oneDNN's
      struct Restore {
        int n;
        ~Restore() { omp_set_num_threads(n); }  // the thread's own setting back, however f ends
      } restore{before};
      return f(team.size());
    } catch (const dnnl::error& e) {
      return ffi::Error::Internal(std::string("oneDNN: ") + e.what());
    }
  });
}

// The native strided kernels (_strided.h: 3x3, stride 2, VALID, fp32, channels in multiples of 16, the SoNNET's
// conv_ar / conv_cr) in place of oneDNN's convolution, per pass: SONNET_JAX_NATIVE_STRIDED, read at each call =
// auto (default: the forward and the kernel gradient on CPUs with AVX-512F, where they were measured faster) | 1
// (all three passes wherever they fit: AVX2 + FMA CPUs too) | 0 (never). A backward pass whose
// SONNET_JAX_ONEDNN_DGRAD / _WGRAD is set to gemm or conv runs as that says. oneDNN 3.2 runs these convs with its
// older direct kernels (jit:avx512_core). On a 2-core Zen 5 EPYC, B = 32, 32 -> 16 channels (w = 1), each pass alone
// through XLA (bench_winograd --strided 1): forward 3.9 against oneDNN's 5.3 ms, kernel gradient 3.8-4.0 against
// 5.8-6.0, input gradient 5.9-6.8 against 5.7-6.2 (so auto keeps oneDNN's there; docs/models.md). The kernels' ISA:
// wino::choose_isa (SONNET_JAX_WINOGRAD_ISA). Returns the ISA (0: oneDNN's convolution or the GEMMs) or -1 for a
// value that is not one of these. auto_pass: whether auto takes this pass.
int strided_isa(const Geometry& g, int64_t bf16, const char* pass_env = nullptr, bool auto_pass = true) {
  const char* env = std::getenv("SONNET_JAX_NATIVE_STRIDED");
  const std::string mode = env && *env ? env : "auto";
  if (mode != "auto" && mode != "0" && mode != "1") return -1;
  if (pass_env) {
    const char* pe = std::getenv(pass_env);
    if (pe && *pe && std::string(pe) != "auto") return 0;  // the pass's own switch decides
  }
#if SONNET_X86
  if (mode == "0" || bf16 || g.dil[0] || g.dil[1] || g.pad_l[0] || g.pad_l[1] || g.pad_r[0] || g.pad_r[1]) return 0;
  if (!wino::strided_fits(g.kh, g.kw, g.strides[0], g.strides[1], g.cin, g.cout, g.ho, g.wo)) return 0;
  if (g.ho != (g.h - 3) / 2 + 1 || g.wo != (g.w - 3) / 2 + 1) return 0;
  const char* why = nullptr;
  const int isa = wino::choose_isa(&why);  // 0 where the CPU lacks AVX2 + FMA (or the ISA switch asks for more)
  return mode == "1" || (auto_pass && isa == wino::ISA_AVX512) ? isa : 0;
#else
  return 0;
#endif
}

#if SONNET_X86
wino::SGeo strided_geo(const Geometry& g) { return {g.n, g.h, g.w, g.cin, g.cout, g.ho, g.wo}; }
#endif

ffi::Error strided_refused() {
  return ffi::Error::InvalidArgument("SONNET_JAX_NATIVE_STRIDED is not one of auto, 0, 1");
}

ffi::Error ConvFwdImpl(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> k, ffi::ResultBuffer<ffi::F32> y,
                       ffi::Span<const int64_t> stride, ffi::Span<const int64_t> pad_lo,
                       ffi::Span<const int64_t> pad_hi, ffi::Span<const int64_t> dilation, int64_t bf16) {
  return guarded([&](int nthr) -> ffi::Error {
    Geometry g;
    if (auto e = geometry(x.dimensions(), k.dimensions(), y->dimensions(), stride, pad_lo, pad_hi, dilation, &g);
        e.failure())
      return e;
    if (x.element_count() == 0 || y->element_count() == 0) return ffi::Error::Success();
    const int sisa = strided_isa(g, bf16);
    if (sisa < 0) return strided_refused();
#if SONNET_X86
    if (sisa) {
      const wino::SGeo sg = strided_geo(g);
      for (int64_t i = 0; i < g.groups; ++i)
        wino::strided_fwd(sg, x.typed_data() + i * g.x_size(), k.typed_data() + i * g.k_size(),
                          y->typed_data() + i * g.y_size(), sisa, nthr);
      return ffi::Error::Success();
    }
#endif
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

// The backward passes as per-tap GEMMs (_conv_gemm.h). SONNET_JAX_ONEDNN_WGRAD (kernel gradient) and
// SONNET_JAX_ONEDNN_DGRAD (input gradient), read at each call: "conv" (always oneDNN's convolution),
// "gemm" (the GEMMs wherever they fit: fp32, no dilation, non-negative pads), "auto" (default: where
// measured faster, below).
bool gemm_mode(const char* env_name, const Geometry& g, int64_t bf16, bool* forced) {
  const char* env = std::getenv(env_name);
  const std::string mode = env ? env : "auto";
  *forced = mode != "auto";
  return mode != "conv" && sonnet::convgemm::fits(g, bf16);
}
// auto: the kernel gradient by GEMMs where they fit, oneDNN's backward-weights kernel is not a brgemm
// one and the channels are >= 16 (stride 1) or >= 32 (strided). oneDNN 3.2 (the wheel) has brgemm
// backward-weights kernels for AVX-512 and AMX CPUs only; its older direct kernels (jit:avx2, and
// jit:avx512_core for 3x3 stride-2 convs on AVX-512) took 2.4x the GEMMs' time at the SoNNET's strided
// 64 -> 32 conv on Zen 5, but less at 32 -> 16 (docs/benchmarks.md).
bool wgrad_use_gemm(const Geometry& g, int64_t bf16, const std::string& impl) {
  bool forced;
  if (!gemm_mode("SONNET_JAX_ONEDNN_WGRAD", g, bf16, &forced)) return false;
  if (forced) return true;
  const bool strided = g.strides[0] > 1 || g.strides[1] > 1;
  const int64_t least = strided ? 32 : 16;
  return g.cin >= least && g.cout >= least && impl.find("brg") == std::string::npos;
}
// auto: the input gradient by GEMMs only for a one-channel input with >= 32 output channels (the SoNNET's
// first conv at w >= 1), whose dx oneDNN's kernels write one float at a time: on Zen 5, B = 32 at the
// paper window, the GEMMs took 0.29x oneDNN's time at 1 -> 64 channels and 0.34x at 1 -> 32 (bench_winograd
// --first 2,1; per-tap GEMMs: about as long at 1 -> 16, slower below and at 2..8 -> 64). Elsewhere oneDNN's
// kernels: slower than its jit:avx512_core for the SoNNET's strided convs (and than its brgemm kernels at
// stride 1).
bool dgrad_use_gemm(const Geometry& g, int64_t bf16, const std::string&) {
  bool forced;
  if (!gemm_mode("SONNET_JAX_ONEDNN_DGRAD", g, bf16, &forced)) return false;
  return forced || (g.cin == 1 && g.cout >= 32);
}

dnnl::convolution_backward_data::primitive_desc bwd_data_pd(const Geometry& g, int64_t bf16) {
  Descs s = descs(g, bf16 ? dt::bf16 : dt::f32);
  return dnnl::convolution_backward_data::primitive_desc(cpu_engine(), dnnl::algorithm::convolution_direct, s.x32,
                                                         s.k_any, s.y, g.strides, g.dil, g.pad_l, g.pad_r,
                                                         fwd_hint(g, s), user_scratchpad());
}

// dx from g = dL/dy and the kernel.
ffi::Error ConvBwdDataImpl(ffi::Buffer<ffi::F32> gy, ffi::Buffer<ffi::F32> k, ffi::ResultBuffer<ffi::F32> dx,
                           ffi::Span<const int64_t> stride, ffi::Span<const int64_t> pad_lo,
                           ffi::Span<const int64_t> pad_hi, ffi::Span<const int64_t> dilation, int64_t bf16) {
  return guarded([&](int nthr) -> ffi::Error {
    Geometry g;
    if (auto e = geometry(dx->dimensions(), k.dimensions(), gy.dimensions(), stride, pad_lo, pad_hi, dilation, &g);
        e.failure())
      return e;
    if (dx->element_count() == 0) return ffi::Error::Success();
    if (gy.element_count() == 0) {
      std::memset(dx->untyped_data(), 0, dx->size_bytes());
      return ffi::Error::Success();
    }
    const int sisa = strided_isa(g, bf16, "SONNET_JAX_ONEDNN_DGRAD", false);
    if (sisa < 0) return strided_refused();
#if SONNET_X86
    if (sisa) {
      const wino::SGeo sg = strided_geo(g);
      sonnet::Scratch sc;
      std::vector<float> buf = sc.floats(wino::strided_dgrad_floats(sg, nthr));
      for (int64_t i = 0; i < g.groups; ++i)
        wino::strided_dgrad(sg, gy.typed_data() + i * g.y_size(), k.typed_data() + i * g.k_size(),
                            dx->typed_data() + i * g.x_size(), sisa, nthr, buf.data());
      return ffi::Error::Success();
    }
#endif
    Descs s = descs(g, bf16 ? dt::bf16 : dt::f32);
    auto c = cached<dnnl::convolution_backward_data>(g.key(1, bf16), [&] { return bwd_data_pd(g, bf16); });
    if (dgrad_use_gemm(g, bf16, c->pd.impl_info_str())) {
      const int64_t xs = g.x_size(), ks = g.k_size(), ys = g.y_size();
      for (int64_t i = 0; i < g.groups; ++i)
        sonnet::convgemm::dgrad(g, gy.typed_data() + i * ys, k.typed_data() + i * ks, dx->typed_data() + i * xs,
                                nthr);
      return ffi::Error::Success();
    }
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
  return guarded([&](int nthr) -> ffi::Error {
    Geometry g;
    if (auto e = geometry(x.dimensions(), dk->dimensions(), gy.dimensions(), stride, pad_lo, pad_hi, dilation, &g);
        e.failure())
      return e;
    if (dk->element_count() == 0) return ffi::Error::Success();
    if (x.element_count() == 0 || gy.element_count() == 0) {
      std::memset(dk->untyped_data(), 0, dk->size_bytes());
      return ffi::Error::Success();
    }
    const int sisa = strided_isa(g, bf16, "SONNET_JAX_ONEDNN_WGRAD");
    if (sisa < 0) return strided_refused();
#if SONNET_X86
    if (sisa) {
      const wino::SGeo sg = strided_geo(g);
      sonnet::Scratch sc;
      std::vector<float> acc = sc.floats(wino::strided_wgrad_floats(sg));
      for (int64_t i = 0; i < g.groups; ++i)
        wino::strided_wgrad(sg, x.typed_data() + i * g.x_size(), gy.typed_data() + i * g.y_size(),
                            dk->typed_data() + i * g.k_size(), sisa, nthr, acc.data());
      return ffi::Error::Success();
    }
#endif
    Descs s = descs(g, bf16 ? dt::bf16 : dt::f32);
    auto c = cached<dnnl::convolution_backward_weights>(g.key(2, bf16), [&] { return bwd_weights_pd(g, bf16); });
    auto& pd = c->pd;
    const int64_t xs = g.x_size(), ks = g.k_size(), ys = g.y_size();
    if (wgrad_use_gemm(g, bf16, pd.impl_info_str())) {
      for (int64_t i = 0; i < g.groups; ++i)
        sonnet::convgemm::wgrad(g, x.typed_data() + i * xs, gy.typed_data() + i * ys, dk->typed_data() + i * ks,
                                nthr);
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


}  // namespace


XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetConvFwd, ConvFwdImpl, SONNET_CONV_BINDING("bf16"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetConvBwdData, ConvBwdDataImpl, SONNET_CONV_BINDING("bf16"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetConvBwdWeights, ConvBwdWeightsImpl, SONNET_CONV_BINDING("bf16"));

extern "C" int sonnet_onednn_version() {
  const dnnl_version_t* v = dnnl_version();
  return static_cast<int>(v->major * 10000 + v->minor * 100 + v->patch);
}

// How a backward pass (op 1: input gradient, 2: kernel gradient) of an fp32 (B, H, W, cin) x (kh, kw,
// cin, cout) conv with strides (sh, sw) and pads (pt, pl, pb, pr) runs here: writes oneDNN's
// implementation name for the pass into buf and returns 1 when the GEMM path is taken
// (SONNET_JAX_ONEDNN_DGRAD / _WGRAD as set now), 0 when oneDNN's convolution is, -1 on error.
extern "C" int sonnet_onednn_gemm_plan(int op, int64_t n, int64_t h, int64_t w, int64_t cin, int64_t cout,
                                       int64_t kh, int64_t kw, int64_t sh, int64_t sw, int64_t pt, int64_t pl,
                                       int64_t pb, int64_t pr, char* buf, int len) {
  try {
    Geometry g;
    g.n = n; g.h = h; g.w = w; g.cin = cin; g.cout = cout; g.kh = kh; g.kw = kw;
    g.ho = (h + pt + pb - kh) / sh + 1; g.wo = (w + pl + pr - kw) / sw + 1;
    g.strides = {sh, sw}; g.pad_l = {pt, pl}; g.pad_r = {pb, pr}; g.dil = {0, 0};
    const int sisa = strided_isa(g, 0, op == 1 ? "SONNET_JAX_ONEDNN_DGRAD" : "SONNET_JAX_ONEDNN_WGRAD", op != 1);
    if (sisa < 0) return -1;
    if (sisa) {  // the native strided kernels take the pass
      std::snprintf(buf, len, "native strided %s", sisa == 512 ? "avx512" : "avx2");
      return 0;
    }
    const std::string impl = op == 1 ? bwd_data_pd(g, 0).impl_info_str() : bwd_weights_pd(g, 0).impl_info_str();
    std::snprintf(buf, len, "%s", impl.c_str());
    return (op == 1 ? dgrad_use_gemm(g, 0, impl) : wgrad_use_gemm(g, 0, impl)) ? 1 : 0;
  } catch (...) {
    return -1;
  }
}

// How many kernel / input gradients (per group) the GEMM paths computed in this process.
extern "C" long sonnet_onednn_wgrad_gemm_calls() { return sonnet::convgemm::g_wgrad_calls.load(); }
extern "C" long sonnet_onednn_dgrad_gemm_calls() { return sonnet::convgemm::g_dgrad_calls.load(); }

// How many passes (per group: forward 0, input gradient 1, kernel gradient 2) the native strided kernels of an ISA
// (avx512 1: AVX-512F, 0: AVX2) ran in this process; -1 where they are not compiled (not x86-64).
extern "C" long sonnet_strided_calls(int pass, int avx512) {
#if SONNET_X86
  return pass >= 0 && pass < 3 ? wino::strided_calls[avx512 != 0][pass].load() : -1;
#else
  return -1;
#endif
}

// Whether the native strided kernels take a pass (0 forward, 1 input gradient, 2 kernel gradient) of an fp32
// (B, H, W, cin) x (kh, kw, cin, cout) conv with strides (sh, sw) and pads (pt, pl, pb, pr) here, with the switches
// as set now: their ISA (512, 256), 0 where oneDNN's convolution or the GEMMs run it, -1 for a bad switch value.
extern "C" int sonnet_strided_plan(int pass, int64_t n, int64_t h, int64_t w, int64_t cin, int64_t cout, int64_t kh,
                                   int64_t kw, int64_t sh, int64_t sw, int64_t pt, int64_t pl, int64_t pb,
                                   int64_t pr) {
  Geometry g;
  g.n = n; g.h = h; g.w = w; g.cin = cin; g.cout = cout; g.kh = kh; g.kw = kw;
  g.ho = (h + pt + pb - kh) / sh + 1; g.wo = (w + pl + pr - kw) / sw + 1;
  g.strides = {sh, sw}; g.pad_l = {pt, pl}; g.pad_r = {pb, pr}; g.dil = {0, 0};
  return strided_isa(g, 0, pass == 1 ? "SONNET_JAX_ONEDNN_DGRAD" : pass == 2 ? "SONNET_JAX_ONEDNN_WGRAD" : nullptr,
                     pass != 1);
}
