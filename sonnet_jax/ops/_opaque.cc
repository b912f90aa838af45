// An opaque identity as an XLA FFI custom call, for sonnet_jax/ops/opaque.py: its results are its operands, aliased
// (input_output_aliases), so the call does no work, but XLA cannot see through it: a value passed through it is
// computed once, where it is made, and never recomputed inside its consumers' fusions. jax.lax.optimization_barrier
// would say the same, but XLA's CPU pipeline removes it before fusion. Its own translation unit of the native
// library (sonnet_jax/ops/native.py), built with or without oneDNN. Portable C++17.
#include <cstring>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace opaque {

// Each result is its operand's buffer (aliased); were XLA to give a result a buffer of its own, the operand is
// copied there.
ffi::Error Identity(ffi::RemainingArgs args, ffi::RemainingRets rets) {
  if (args.size() != rets.size()) return ffi::Error::InvalidArgument("opaque: as many results as operands");
  for (size_t i = 0; i < args.size(); ++i) {
    auto a = args.get<ffi::AnyBuffer>(i);
    auto r = rets.get<ffi::AnyBuffer>(i);
    if (a.has_error() || r.has_error()) return ffi::Error::InvalidArgument("opaque: operands and results are arrays");
    if (a->size_bytes() != (*r)->size_bytes())
      return ffi::Error::InvalidArgument("opaque: each result has its operand's shape and type");
    if (a->untyped_data() != (*r)->untyped_data())
      std::memcpy((*r)->untyped_data(), a->untyped_data(), a->size_bytes());
  }
  return ffi::Error::Success();
}

}  // namespace opaque

XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetOpaque, opaque::Identity, ffi::Ffi::Bind().RemainingArgs().RemainingRets());
