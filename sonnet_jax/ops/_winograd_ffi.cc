// The native Winograd F(m x m, 3x3) convolutions (_winograd.h) as XLA FFI handlers (conv impl
// "winograd_native", sonnet_jax/ops/onednn.py), and the process-level helpers of the native library:
// the fp32 FMA peak, the thread budget (_native_common.h). Its own translation unit: it needs neither
// oneDNN's headers nor its library, and its x86-only code (the AVX2 / AVX-512 kernels, the CPU flag
// checks) is compiled only for x86-64 (SONNET_X86, _native_common.h); elsewhere the handlers return
// an error saying so.
//
// Layout and attributes as for the oneDNN handlers (_onednn_conv.cc): x (G..., N, H, W, Cin) NHWC,
// kernel (G..., 3, 3, Cin, Cout) HWIO, y (G..., N, Ho, Wo, Cout), one convolution per group; stride,
// pad_lo, pad_hi, dilation (two int64 each), tile (2, 4 or 6). Every handler returns an ffi::Error for
// what it cannot do (a geometry that does not fit, a CPU without AVX2 + FMA, an allocation that
// fails): no exception leaves it.
#include <chrono>
#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

#include "_native_common.h"  // SONNET_X86

#if SONNET_X86
#include <immintrin.h>

#include "_winograd.h"
#endif

namespace ffi = xla::ffi;
using sonnet::Geometry;

namespace {

#if SONNET_X86
// Whether the CPU runs AVX2 + FMA. SONNET_JAX_CPU_NO_AVX2 set to anything but "" or "0" (read at
// each call) says it does not: the refusal a CPU without them gets, testable on one that has them.
bool cpu_has_avx2_fma() {
  const char* no = std::getenv("SONNET_JAX_CPU_NO_AVX2");
  if (no && *no && std::strcmp(no, "0") != 0) return false;
  return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
}

// Winograd F(m x m, 3x3), m = 2, 4 or 6: 3x3 kernels, stride 1, no dilation, fp32, channels in
// multiples of 16, pads 0..2, on a CPU with AVX-512F or AVX2 + FMA (wino::choose_isa: *isa gets the
// one this call runs); anything else is refused here (the Python side sends only what fits:
// onednn.winograd_native_fits).
const char* wino_refusal(const Geometry& g, int64_t tile, int* isa) {
  if (!cpu_has_avx2_fma()) return "the CPU lacks AVX2 + FMA";
  const char* why = nullptr;
  if (!(*isa = wino::choose_isa(&why))) return why;
  if (tile != 2 && tile != 4 && tile != 6) return "the tile is not 2, 4 or 6";
  if (g.kh != 3 || g.kw != 3) return "the kernel is not 3x3";
  if (g.strides[0] != 1 || g.strides[1] != 1 || g.dil[0] != 0 || g.dil[1] != 0) return "stride or dilation is not 1";
  if (g.cin % 16 || g.cout % 16) return "channels are not multiples of 16";
  for (int i = 0; i < 2; ++i)
    if (g.pad_l[i] < 0 || g.pad_l[i] > 2 || g.pad_r[i] < 0 || g.pad_r[i] > 2) return "pads are outside 0..2";
  if (g.ho != g.h + g.pad_l[0] + g.pad_r[0] - 2 || g.wo != g.w + g.pad_l[1] + g.pad_r[1] - 2)
    return "the output size does not match the pads";
  return nullptr;
}
#else
const char* wino_refusal(const Geometry&, int64_t, int*) { return "the native Winograd kernels need an x86-64 CPU"; }
#endif

// The Winograd handlers' geometry (x, kernel, y dimensions as for oneDNN's), refused where it does not fit.
ffi::Error wino_geometry(ffi::Span<const int64_t> xd, ffi::Span<const int64_t> kd, ffi::Span<const int64_t> yd,
                         ffi::Span<const int64_t> stride, ffi::Span<const int64_t> pad_lo,
                         ffi::Span<const int64_t> pad_hi, ffi::Span<const int64_t> dilation, int64_t tile,
                         Geometry* g, int* isa) {
  if (auto e = sonnet::geometry(xd, kd, yd, stride, pad_lo, pad_hi, dilation, g); e.failure()) return e;
  if (const char* why = wino_refusal(*g, tile, isa)) return ffi::Error::InvalidArgument(std::string("winograd conv: ") + why);
  return ffi::Error::Success();
}

#if SONNET_X86
// The kernels' geometry of a conv: the forward's (x -> y; also the kernel gradient's), and the input
// gradient's (dy -> dx: the forward of dy with the flipped kernel, pads mirrored)
wino::Geo fwd_geo(const Geometry& g, int64_t tile) {
  return {g.n, g.h, g.w, g.cin, g.cout, g.ho, g.wo, g.pad_l[0], g.pad_l[1], (int)tile};
}
wino::Geo dgrad_geo(const Geometry& g, int64_t tile) {
  return {g.n, g.ho, g.wo, g.cout, g.cin, g.h, g.w, 2 - g.pad_l[0], 2 - g.pad_l[1], (int)tile};
}

// wg's tiles per block (wino::choose_tb) and prefetch (wino::choose_prefetch) for this call, before any scratch
// is sized from them.
ffi::Error wino_blocks(int isa, wino::Geo* wg) {
  const char* why = nullptr;
  if (!(wg->tbk = wino::choose_tb(*wg, isa, &why)))
    return ffi::Error::InvalidArgument(std::string("winograd conv: ") + why + ", got '" +
                                       std::getenv("SONNET_JAX_WINOGRAD_TB") + "'");
  const int pf = wino::choose_prefetch(&why);
  if (!pf)
    return ffi::Error::InvalidArgument(std::string("winograd conv: ") + why + ", got '" +
                                       std::getenv("SONNET_JAX_WINOGRAD_PREFETCH") + "'");
  wg->pf = pf == 2;
  return ffi::Error::Success();
}

// One pass over the groups: the forward (or, flip, the input gradient: the same kernel on dL/dy with
// the kernel flipped in space and Ci, Co swapped) of each group's input `in` with kernel k into out. h given
// (the forward only): also the fused batch norm's mean and var of max(out + h, 0) per group and channel
// (wino::fwd_stats, sonnet::bn_moments), h, mean and var advancing by Cout per group.
ffi::Error wino_forward(const wino::Geo& wg, const Geometry& g, bool flip, const wino::Src& in, int64_t in_size,
                        const float* k, float* out, int64_t out_size, int isa, const float* h = nullptr,
                        float* mean = nullptr, float* var = nullptr) {
  sonnet::Scratch sc;
  sonnet::Team team((wg.tiles() + wg.tb() - 1) / wg.tb());
  std::vector<float> U = sc.floats((size_t)wg.points() * g.cin * g.cout);
  std::vector<float> work = sc.floats((size_t)team.size() * wg.work_floats());
  std::vector<float> bs = sc.floats(h ? (size_t)team.size() * 2 * g.cout : 0);
  const size_t nbs = h ? wino::stats_doubles(wg) : 0;
  sc.check(2 * nbs);  // doubles, in floats
  std::vector<double> bstats(nbs), s(h ? g.cout : 0), q(h ? g.cout : 0);
  const int64_t R = g.n * g.ho * g.wo;
  for (int64_t i = 0; i < g.groups; ++i) {
    wino::kernel_transform(k + i * g.k_size(), g.cin, g.cout, flip, wg.m, U.data(), team.size(), isa);
    if (!h) {
      wino::fwd(wg, in.group(i, in_size, wg.ci), U.data(), out + i * out_size, isa, team.size(), work.data());
      continue;
    }
    wino::fwd_stats(wg, in.group(i, in_size, wg.ci), U.data(), out + i * out_size, h + i * g.cout, s.data(), q.data(), isa,
                    team.size(), work.data(), bstats.data(), bs.data());
    for (int64_t c = 0; c < g.cout; ++c) sonnet::bn_moments(s[c], q[c], R, mean + i * g.cout + c, var + i * g.cout + c);
  }
  return ffi::Error::Success();
}
#endif

// A conv input given as addends (wino::Src; the attribute "addends"): 1 x alone, 2 x + x2, 3 (xb + x) + x2, x2
// of x's dimensions and xb of x's with one channel; the unused ones are ignored. nullptr, or the refusal.
const char* addends_refusal(int64_t addends, ffi::Span<const int64_t> xd, ffi::Span<const int64_t> x2d,
                            ffi::Span<const int64_t> xbd) {
  if (addends < 1 || addends > 3) return "addends must be 1, 2 or 3";
  auto same = [&](ffi::Span<const int64_t> d, bool one_channel) {
    if (d.size() != xd.size()) return false;
    for (size_t i = 0; i + 1 < d.size(); ++i)
      if (d[i] != xd[i]) return false;
    return d.back() == (one_channel ? 1 : xd.back());
  };
  if (addends >= 2 && !same(x2d, false)) return "the second addend must have the input's dimensions";
  if (addends == 3 && !same(xbd, true)) return "the broadcast addend must have the input's dimensions with one channel";
  return nullptr;
}
#if SONNET_X86
wino::Src addends_src(int64_t addends, const float* x, const float* x2, const float* xb) {
  return {x, addends >= 2 ? x2 : nullptr, addends == 3 ? xb : nullptr};
}
#endif

// The fused batch norm's per-channel operands of a forward with statistics: the conv bias h (read), mean and var
// (written), each (groups..., Cout)
struct StatsArgs {
  const float* h;
  float *mean, *var;
  size_t h_n, mean_n, var_n;  // their element counts
};

// The forward handlers' body: y = conv(x, k), and with st the batch statistics of max(y + h, 0) (WinoFwdStatsImpl)
ffi::Error forward_call(ffi::Buffer<ffi::F32>& x, ffi::Buffer<ffi::F32>& k, ffi::ResultBuffer<ffi::F32>& y,
                        ffi::Span<const int64_t> stride, ffi::Span<const int64_t> pad_lo,
                        ffi::Span<const int64_t> pad_hi, ffi::Span<const int64_t> dilation, int64_t tile,
                        const StatsArgs* st, int64_t addends = 1, const float* x2 = nullptr,
                        const float* xb = nullptr) {
  Geometry g;
  int isa = 0;
  if (auto e = wino_geometry(x.dimensions(), k.dimensions(), y->dimensions(), stride, pad_lo, pad_hi, dilation, tile,
                             &g, &isa);
      e.failure())
    return e;
  const size_t pc = (size_t)(g.groups * g.cout);
  if (st && (st->h_n != pc || st->mean_n != pc || st->var_n != pc))
    return ffi::Error::InvalidArgument("winograd conv: the bias, mean and variance must have (groups..., Cout)");
  if (y->element_count() == 0) {  // no pixels (with st: the statistics of none)
    for (size_t c = 0; st && c < pc; ++c) sonnet::bn_moments(0.0, 0.0, 0, st->mean + c, st->var + c);
    return ffi::Error::Success();
  }
#if SONNET_X86
  wino::Geo wg = fwd_geo(g, tile);
  if (auto e = wino_blocks(isa, &wg); e.failure()) return e;
  return wino_forward(wg, g, false, addends_src(addends, x.typed_data(), x2, xb), g.x_size(), k.typed_data(),
                      y->typed_data(), g.y_size(), isa, st ? st->h : nullptr, st ? st->mean : nullptr,
                      st ? st->var : nullptr);
#else
  return ffi::Error::Internal("winograd conv: not built for this CPU");
#endif
}

ffi::Error WinoFwdImpl(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> k, ffi::ResultBuffer<ffi::F32> y,
                       ffi::Span<const int64_t> stride, ffi::Span<const int64_t> pad_lo,
                       ffi::Span<const int64_t> pad_hi, ffi::Span<const int64_t> dilation, int64_t tile) {
  return sonnet::guarded("winograd conv", [&]() -> ffi::Error {
    return forward_call(x, k, y, stride, pad_lo, pad_hi, dilation, tile, nullptr);
  });
}

// The forward with the fused batch norm's statistics (wino::fwd_stats): y, and the biased batch mean and variance
// of z = max(y + h, 0) per group and channel (sonnet::bn_moments), h the conv's bias (G..., Cout): the values
// the fused batch norm's forward computes from y (_bn_relu.cc), without its pass over y. The input is the sum of
// `addends` of x, x2 and xb (addends_refusal): a block's input sum, never written.
ffi::Error WinoFwdStatsImpl(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> x2, ffi::Buffer<ffi::F32> xb,
                            ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> h, ffi::ResultBuffer<ffi::F32> y,
                            ffi::ResultBuffer<ffi::F32> mean, ffi::ResultBuffer<ffi::F32> var,
                            ffi::Span<const int64_t> stride, ffi::Span<const int64_t> pad_lo,
                            ffi::Span<const int64_t> pad_hi, ffi::Span<const int64_t> dilation, int64_t tile,
                            int64_t addends) {
  return sonnet::guarded("winograd conv", [&]() -> ffi::Error {
    if (const char* why = addends_refusal(addends, x.dimensions(), x2.dimensions(), xb.dimensions()))
      return ffi::Error::InvalidArgument(std::string("winograd conv: ") + why);
    const StatsArgs st{h.typed_data(),     mean->typed_data(),     var->typed_data(),
                       h.element_count(), mean->element_count(), var->element_count()};
    return forward_call(x, k, y, stride, pad_lo, pad_hi, dilation, tile, &st, addends, x2.typed_data(),
                        xb.typed_data());
  });
}

ffi::Error WinoBwdDataImpl(ffi::Buffer<ffi::F32> gy, ffi::Buffer<ffi::F32> k, ffi::ResultBuffer<ffi::F32> dx,
                           ffi::Span<const int64_t> stride, ffi::Span<const int64_t> pad_lo,
                           ffi::Span<const int64_t> pad_hi, ffi::Span<const int64_t> dilation, int64_t tile) {
  return sonnet::guarded("winograd conv", [&]() -> ffi::Error {
    Geometry g;
    int isa = 0;
    if (auto e = wino_geometry(dx->dimensions(), k.dimensions(), gy.dimensions(), stride, pad_lo, pad_hi, dilation,
                               tile, &g, &isa);
        e.failure())
      return e;
    if (dx->element_count() == 0) return ffi::Error::Success();
#if SONNET_X86
    // dx = dy (padded by 2 - pad) correlated with the kernel flipped in space, Ci and Co swapped
    wino::Geo wg = dgrad_geo(g, tile);
    if (auto e = wino_blocks(isa, &wg); e.failure()) return e;
    return wino_forward(wg, g, true, gy.typed_data(), g.y_size(), k.typed_data(), dx->typed_data(), g.x_size(), isa);
#else
    return ffi::Error::Internal("winograd conv: not built for this CPU");
#endif
  });
}

ffi::Error WinoBwdWeightsImpl(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> gy, ffi::ResultBuffer<ffi::F32> dk,
                              ffi::Span<const int64_t> stride, ffi::Span<const int64_t> pad_lo,
                              ffi::Span<const int64_t> pad_hi, ffi::Span<const int64_t> dilation, int64_t tile) {
  return sonnet::guarded("winograd conv", [&]() -> ffi::Error {
    Geometry g;
    int isa = 0;
    if (auto e = wino_geometry(x.dimensions(), dk->dimensions(), gy.dimensions(), stride, pad_lo, pad_hi, dilation,
                               tile, &g, &isa);
        e.failure())
      return e;
    if (dk->element_count() == 0) return ffi::Error::Success();
#if SONNET_X86
    wino::Geo wg = fwd_geo(g, tile);
    if (auto e = wino_blocks(isa, &wg); e.failure()) return e;
    sonnet::Scratch sc;
    sonnet::Team team((wg.tiles() + wg.tb() - 1) / wg.tb());
    std::vector<float> work = sc.floats((size_t)team.size() * wg.work_floats());
    std::vector<float> dU = sc.floats(wino::wgrad_acc_floats(wg, team.size()));
    for (int64_t i = 0; i < g.groups; ++i) {
      if (i) std::fill(dU.begin(), dU.end(), 0.f);
      wino::wgrad(wg, x.typed_data() + i * g.x_size(), gy.typed_data() + i * g.y_size(),
                  dk->typed_data() + i * g.k_size(), isa, team.size(), dU.data(), work.data());
    }
    return ffi::Error::Success();
#else
    return ffi::Error::Internal("winograd conv: not built for this CPU");
#endif
  });
}

// The input and the kernel gradient in one call (wino::bwd: one sweep over the tile blocks, dy read from
// memory once), the same values as WinoBwdDataImpl's and WinoBwdWeightsImpl's, bit for bit. The input is the sum
// of `addends` of x, x2 and xb, as for WinoFwdStatsImpl; dx is the gradient of that sum (of each full addend).
ffi::Error WinoBwdImpl(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> x2, ffi::Buffer<ffi::F32> xb,
                       ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> gy, ffi::ResultBuffer<ffi::F32> dx,
                       ffi::ResultBuffer<ffi::F32> dk, ffi::Span<const int64_t> stride, ffi::Span<const int64_t> pad_lo,
                       ffi::Span<const int64_t> pad_hi, ffi::Span<const int64_t> dilation, int64_t tile,
                       int64_t addends) {
  return sonnet::guarded("winograd conv", [&]() -> ffi::Error {
    if (const char* why = addends_refusal(addends, x.dimensions(), x2.dimensions(), xb.dimensions()))
      return ffi::Error::InvalidArgument(std::string("winograd conv: ") + why);
    Geometry g;
    int isa = 0;
    if (auto e = wino_geometry(x.dimensions(), k.dimensions(), gy.dimensions(), stride, pad_lo, pad_hi, dilation, tile,
                               &g, &isa);
        e.failure())
      return e;
    if (dx->element_count() == 0 && dk->element_count() == 0) return ffi::Error::Success();
#if SONNET_X86
    wino::Geo gw = fwd_geo(g, tile);
    wino::Geo gd = dgrad_geo(g, tile);
    if (auto e = wino_blocks(isa, &gw); e.failure()) return e;
    if (auto e = wino_blocks(isa, &gd); e.failure()) return e;
    sonnet::Scratch sc;
    sonnet::Team team(std::max((gw.tiles() + gw.tb() - 1) / gw.tb(), (gd.tiles() + gd.tb() - 1) / gd.tb()));
    std::vector<float> U = sc.floats((size_t)gw.points() * g.cin * g.cout);
    std::vector<float> work = sc.floats((size_t)team.size() * wino::bwd_work_floats(gw, gd));
    std::vector<float> dU = sc.floats(wino::wgrad_acc_floats(gw, team.size()));
    const wino::Src src = addends_src(addends, x.typed_data(), x2.typed_data(), xb.typed_data());
    for (int64_t i = 0; i < g.groups; ++i) {
      if (i) std::fill(dU.begin(), dU.end(), 0.f);
      wino::kernel_transform(k.typed_data() + i * g.k_size(), g.cin, g.cout, true, gw.m, U.data(), team.size(),
                             isa);
      wino::bwd(gw, gd, src.group(i, g.x_size(), g.cin), gy.typed_data() + i * g.y_size(), U.data(),
                dx->typed_data() + i * g.x_size(), dk->typed_data() + i * g.k_size(), isa, team.size(), dU.data(),
                work.data());
    }
    return ffi::Error::Success();
#else
    return ffi::Error::Internal("winograd conv: not built for this CPU");
#endif
  });
}

}  // namespace


XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetWinoFwd, WinoFwdImpl, SONNET_CONV_BINDING("tile"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetWinoFwdStats, WinoFwdStatsImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // x
                                  .Arg<ffi::Buffer<ffi::F32>>()  // x2 (addends >= 2)
                                  .Arg<ffi::Buffer<ffi::F32>>()  // xb (addends 3)
                                  .Arg<ffi::Buffer<ffi::F32>>()  // kernel
                                  .Arg<ffi::Buffer<ffi::F32>>()  // the conv bias h
                                  .Ret<ffi::Buffer<ffi::F32>>()  // y (without the bias)
                                  .Ret<ffi::Buffer<ffi::F32>>()  // mean of max(y + h, 0)
                                  .Ret<ffi::Buffer<ffi::F32>>()  // its variance
                                  .Attr<ffi::Span<const int64_t>>("stride")
                                  .Attr<ffi::Span<const int64_t>>("pad_lo")
                                  .Attr<ffi::Span<const int64_t>>("pad_hi")
                                  .Attr<ffi::Span<const int64_t>>("dilation")
                                  .Attr<int64_t>("tile")
                                  .Attr<int64_t>("addends"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetWinoBwdData, WinoBwdDataImpl, SONNET_CONV_BINDING("tile"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetWinoBwdWeights, WinoBwdWeightsImpl, SONNET_CONV_BINDING("tile"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetWinoBwd, WinoBwdImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // x
                                  .Arg<ffi::Buffer<ffi::F32>>()  // x2 (addends >= 2)
                                  .Arg<ffi::Buffer<ffi::F32>>()  // xb (addends 3)
                                  .Arg<ffi::Buffer<ffi::F32>>()  // kernel
                                  .Arg<ffi::Buffer<ffi::F32>>()  // dL/dy
                                  .Ret<ffi::Buffer<ffi::F32>>()  // dL/dx
                                  .Ret<ffi::Buffer<ffi::F32>>()  // dL/dkernel
                                  .Attr<ffi::Span<const int64_t>>("stride")
                                  .Attr<ffi::Span<const int64_t>>("pad_lo")
                                  .Attr<ffi::Span<const int64_t>>("pad_hi")
                                  .Attr<ffi::Span<const int64_t>>("dilation")
                                  .Attr<int64_t>("tile")
                                  .Attr<int64_t>("addends"));

// How many native Winograd calls (per group) ran with the AVX-512F kernels (avx512 != 0) or the
// AVX2 + FMA ones in this process.
extern "C" long sonnet_winograd_isa_calls(int avx512) {
#if SONNET_X86
  return wino::isa_calls[avx512 != 0].load();
#else
  (void)avx512;
  return 0;
#endif
}

// The tiles per block (wino::choose_tb) of the last native Winograd pass in this process (0: none ran yet).
extern "C" int sonnet_winograd_last_tile_block() {
#if SONNET_X86
  return wino::last_tb.load();
#else
  return 0;
#endif
}

// Whether the last native Winograd pass in this process prefetched its tiles' input (wino::choose_prefetch): 1, 0;
// -1: none ran yet.
extern "C" int sonnet_winograd_last_prefetch() {
#if SONNET_X86
  return wino::last_pf.load();
#else
  return -1;
#endif
}

// The thread budget of the native convs (_native_common.h): set (n > 0) or cleared (n = 0, back to
// OMP_NUM_THREADS / all cores); returns the budget now.
extern "C" int sonnet_native_set_threads(int n) {
  sonnet::g_set_threads.store(n > 0 ? n : 0);
  return sonnet::thread_budget();
}

// The OpenMP team size the last native conv call ran with (0: none ran yet).
extern "C" int sonnet_native_last_team() { return sonnet::g_last_team.load(); }

// The most threads the native calls held at once since the last reset (reset = 1 sets it to 0), and
// how many calls waited for threads to come free.
extern "C" int sonnet_native_peak_threads(int reset) {
  return reset ? sonnet::g_peak_in_use.exchange(0) : sonnet::g_peak_in_use.load();
}
extern "C" long sonnet_native_team_waits() { return sonnet::g_team_waits.load(); }

// ---------------------------------------------------------------------------------------------
// The fp32 FMA peak of this CPU, measured: every thread of the budget runs independent chains of
// vector FMAs (enough of them to cover the FMA latency on two pipes) for about `seconds`. The widest
// vector ISA the CPU reports is used (AVX-512F, else AVX2 + FMA); *isa gets 512, 256 or 0 (none, or
// not x86-64: nothing measured, returns 0). Returns GFLOP/s (an FMA is 2 FLOPs) over all threads.
#if SONNET_X86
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
#endif

extern "C" double sonnet_fma_peak_gflops(double seconds, int* isa, int* threads) {
  *threads = sonnet::thread_budget();
#if SONNET_X86
  __builtin_cpu_init();
  const int width = __builtin_cpu_supports("avx512f")                                    ? 512
                    : (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) ? 256
                                                                                       : 0;
#else
  const int width = 0;
#endif
  *isa = width;
  if (width == 0) return 0.0;
  double flops = 0.0;
#if SONNET_X86
  const auto t0 = std::chrono::steady_clock::now();
#pragma omp parallel num_threads(*threads) reduction(+ : flops)
  {
    const int64_t block = 1 << 20;  // a few ms of FMAs between clock reads
    do {
      flops += width == 512 ? fma_chains_avx512(block) : fma_chains_avx2(block);
    } while (std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() < seconds);
  }
  const double dt = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return flops / dt / 1e9;
#else
  return flops;
#endif
}
