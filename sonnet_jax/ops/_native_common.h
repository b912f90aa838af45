// What the native convolution translation units share (_onednn_conv.cc, _winograd_ffi.cc): the conv
// geometry of an FFI call, the handlers' exception guard, the scratch allocator and the OpenMP
// thread budget. Portable C++17 (no x86 intrinsics, no oneDNN).
//
// Thread budget: each native conv runs its OpenMP team with its share of the process's budget:
// SONNET_JAX_NATIVE_THREADS (read at each call) or else sonnet_native_set_threads(n) or else
// omp_get_max_threads() (OMP_NUM_THREADS, else all cores). A call takes as many threads as it has
// units of work, up to the budget. Calls that XLA runs at the same time (independent custom calls on
// several of its threads) never oversubscribe the budget: a call that finds too few threads free
// waits (asleep, on a condition variable) until the running calls hand theirs back. Splitting the
// budget instead left two OpenMP teams on the same cores, whose barriers then waited on a preempted
// thread: a strided oneDNN input gradient that takes 40 ms alone took 260 ms beside a kernel
// gradient in the SoNNET step.
//
// Scratch: every buffer a handler needs is taken (sonnet::scratch) before its parallel region, never
// inside one; SONNET_JAX_NATIVE_SCRATCH_MB (read at each call) caps one call's scratch, beyond which
// the call fails with std::bad_alloc, which the guard turns into an error for XLA (as any real
// allocation failure).
#pragma once
#include <omp.h>

// The x86-64 code (intrinsics, CPU flag checks) is compiled where this is 1; SONNET_NO_X86 leaves it
// out on x86-64 too (how the tests build what another CPU gets).
#if defined(__x86_64__) && !defined(SONNET_NO_X86)
#define SONNET_X86 1
#else
#define SONNET_X86 0
#endif

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <cstdlib>
#include <mutex>
#include <new>
#include <stdexcept>
#include <string>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace sonnet {

namespace ffi = xla::ffi;

struct Geometry {
  int64_t groups = 1, n, h, w, cin, kh, kw, cout, ho, wo;
  std::vector<int64_t> strides, pad_l, pad_r, dil;  // dil: oneDNN's convention (0 = no dilation)
  // elements of one group's x, kernel and y
  int64_t x_size() const { return n * h * w * cin; }
  int64_t k_size() const { return kh * kw * cin * cout; }
  int64_t y_size() const { return n * ho * wo * cout; }
  std::vector<int64_t> key(int64_t op, int64_t bf16) const {
    return {op, bf16, n, h, w, cin, kh, kw, cout, ho, wo, strides[0], strides[1], pad_l[0], pad_l[1],
            pad_r[0], pad_r[1], dil[0], dil[1]};
  }
};

inline int64_t prod(ffi::Span<const int64_t> d, size_t upto) {
  int64_t p = 1;
  for (size_t i = 0; i < upto; ++i) p *= d[i];
  return p;
}

// x (G..., N, H, W, Cin), kernel (G..., kh, kw, Cin, Cout), y (G..., N, Ho, Wo, Cout); every
// dimension before the last four is a group (vmapped folds).
inline ffi::Error geometry(ffi::Span<const int64_t> xd, ffi::Span<const int64_t> kd, ffi::Span<const int64_t> yd,
                           ffi::Span<const int64_t> stride, ffi::Span<const int64_t> pad_lo,
                           ffi::Span<const int64_t> pad_hi, ffi::Span<const int64_t> dilation, Geometry* g) {
  size_t r = xd.size();
  if (r < 4 || kd.size() != r || yd.size() != r)
    return ffi::Error::InvalidArgument("native conv: x, kernel and y need the same rank >= 4");
  if (stride.size() != 2 || pad_lo.size() != 2 || pad_hi.size() != 2 || dilation.size() != 2)
    return ffi::Error::InvalidArgument("native conv: stride, pad_lo, pad_hi, dilation need 2 values each");
  for (size_t i = 0; i + 4 < r; ++i)
    if (xd[i] != kd[i] || xd[i] != yd[i])
      return ffi::Error::InvalidArgument("native conv: group dimensions of x, kernel and y differ");
  g->groups = prod(xd, r - 4);
  g->n = xd[r - 4]; g->h = xd[r - 3]; g->w = xd[r - 2]; g->cin = xd[r - 1];
  g->kh = kd[r - 4]; g->kw = kd[r - 3]; g->cout = kd[r - 1];
  g->ho = yd[r - 3]; g->wo = yd[r - 2];
  if (kd[r - 2] != g->cin || yd[r - 1] != g->cout || yd[r - 4] != g->n)
    return ffi::Error::InvalidArgument("native conv: channel or batch sizes of x, kernel and y disagree");
  g->strides = {stride[0], stride[1]};
  g->pad_l = {pad_lo[0], pad_lo[1]};
  g->pad_r = {pad_hi[0], pad_hi[1]};
  g->dil = {dilation[0] - 1, dilation[1] - 1};  // oneDNN counts the gaps
  return ffi::Error::Success();
}

inline std::atomic<int> g_set_threads{0};  // sonnet_native_set_threads
inline std::atomic<int> g_last_team{0};  // the team size the last call ran with (for tests and reports)
inline std::mutex g_team_mu;
inline std::condition_variable g_team_cv;
inline int g_threads_in_use = 0;  // under g_team_mu
inline std::atomic<int> g_peak_in_use{0};  // the most threads the calls held at once (for tests)
inline std::atomic<long> g_team_waits{0};  // how many calls waited for threads

// OMP_NUM_THREADS, else the cores: OpenMP's default team as the process started, read once, before
// any call lowered a thread's own setting (the oneDNN handlers set theirs with omp_set_num_threads,
// which stays with that XLA thread: reading omp_get_max_threads() there later would shrink the
// budget of every later call on it to that call's share).
inline int process_threads() {
  static const int n = std::max(1, omp_get_max_threads());
  return n;
}

// The process's thread budget for the native convs (see the top of this file).
inline int thread_budget() {
  if (const char* e = std::getenv("SONNET_JAX_NATIVE_THREADS")) {
    const int n = std::atoi(e);
    if (n > 0) return n;
  }
  const int set = g_set_threads.load();
  return set > 0 ? set : process_threads();
}

// One call's threads, held while it lives: `want` (its units of work), at most the budget, at least
// 1; taken once the calls running now leave that many free (waiting until they do).
class Team {
 public:
  explicit Team(int64_t want) {
    const int budget = thread_budget();
    n_ = (int)std::max<int64_t>(1, std::min<int64_t>(budget, want));
    std::unique_lock<std::mutex> lock(g_team_mu);
    if (g_threads_in_use > 0 && g_threads_in_use + n_ > budget) {
      g_team_waits.fetch_add(1);
      // a running call always finishes (no call waits while it holds threads), so this wait ends
      g_team_cv.wait(lock, [&] { return g_threads_in_use == 0 || g_threads_in_use + n_ <= thread_budget(); });
    }
    g_threads_in_use += n_;
    g_peak_in_use.store(std::max(g_peak_in_use.load(), g_threads_in_use));
    g_last_team.store(n_);
  }
  ~Team() {
    {
      std::lock_guard<std::mutex> lock(g_team_mu);
      g_threads_in_use -= n_;
    }
    g_team_cv.notify_all();
  }
  Team(const Team&) = delete;
  Team& operator=(const Team&) = delete;
  int size() const { return n_; }

 private:
  int n_;
};

// A call's scratch: `count` floats (zeroed), or std::bad_alloc beyond SONNET_JAX_NATIVE_SCRATCH_MB.
class Scratch {
 public:
  void check(size_t more) {
    bytes_ += more * sizeof(float);
    if (const char* e = std::getenv("SONNET_JAX_NATIVE_SCRATCH_MB")) {
      const double mb = std::atof(e);
      if (mb > 0 && bytes_ > mb * 1048576.0) throw std::bad_alloc();
    }
  }
  std::vector<float> floats(size_t count) {
    check(count);
    return std::vector<float>(count, 0.f);
  }

 private:
  size_t bytes_ = 0;
};

// The batch norm's biased batch mean and variance of R values from their sum s and sum of squares q (in
// double), rounded to fp32: what the fused batch norm's forward (_bn_relu.cc) and the native Winograd
// forward with statistics (_winograd_ffi.cc) return, and what both passes' coefficients are computed from.
inline void bn_moments(double s, double q, int64_t R, float* mean, float* var) {
  const double m = R ? s / R : 0.0;
  double v = R ? q / R - m * m : 0.0;
  v = v < 0.0 ? 0.0 : v;  // (a NaN stays NaN)
  *mean = (float)m;
  *var = (float)v;
}

// Runs a handler body; an exception (std::bad_alloc, a oneDNN error, ...) becomes an error for XLA,
// never an exception through the FFI boundary (which would end the process).
template <typename F>
ffi::Error guarded(const char* what, F&& f) noexcept {
  try {
    return f();
  } catch (const std::bad_alloc&) {
    return ffi::Error(ffi::ErrorCode::kResourceExhausted,
                      std::string(what) + ": out of memory for its scratch buffers (std::bad_alloc)");
  } catch (const std::exception& e) {
    return ffi::Error::Internal(std::string(what) + ": " + e.what());
  } catch (...) {
    return ffi::Error::Internal(std::string(what) + ": an unknown C++ exception");
  }
}

}  // namespace sonnet

// The handlers' signature: two fp32 operands, one fp32 result, the conv geometry, then one int64 attribute
// LAST ("bf16" for oneDNN's, "tile" for the Winograd kernels).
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
