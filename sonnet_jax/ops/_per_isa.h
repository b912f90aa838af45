// Compiles the vector header WINO_SIMD_HEADER (a quoted file name, #defined by the includer) once per instruction
// set, each copy under its #pragma GCC target: WINO_W fp32 lanes in namespace wino::WINO_NS, 8 (avx2: AVX2 + FMA)
// and 16 (avx512: AVX-512F). Included by _winograd.h and _strided.h; no include guard on purpose.
#define WINO_W 8
#define WINO_NS avx2
#pragma GCC push_options
#pragma GCC target("avx2,fma")
#include WINO_SIMD_HEADER
#pragma GCC pop_options
#undef WINO_NS
#undef WINO_W

#define WINO_W 16
#define WINO_NS avx512
#pragma GCC push_options
#pragma GCC target("avx512f,avx2,fma")
#include WINO_SIMD_HEADER
#pragma GCC pop_options
#undef WINO_NS
#undef WINO_W

#undef WINO_SIMD_HEADER
