// The k-NN selection of the LLR memories as an XLA FFI kernel for the CPU.
//
// vgbp_smallest_k_{f32,f64}: for each row of x (the distances of a query to the N samples of a
// memory), the indices of its k smallest entries, ordered exactly as lax.top_k(-x, k) orders
// them: by the IEEE total order of the value (-NaN < -inf < ... < -0 < +0 < ... < inf < NaN),
// ties by the lower index. The same indices as top_k, so a run's numbers do not change (tested
// bit for bit).
//
// Why: XLA:CPU's top_k partially sorts an index array through a comparator, about 3 us for one
// row of 2500 samples. Here an upper bound on the k-th smallest comes from the minima of 64 or
// more groups (groups i mod G: any k of them are k distinct entries, so their k-th smallest
// bounds the row's from above), one vectorised pass keeps the few entries below it (a few
// dozen of 2500 in a run), and only those are sorted.

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

#if defined(__SSE2__)
#include <emmintrin.h>
#endif

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// A signed integer in the order of the float's IEEE total order.
inline int32_t order_key(float v) {
  int32_t s;
  std::memcpy(&s, &v, sizeof s);
  return s ^ ((s >> 31) & 0x7fffffff);
}
inline int64_t order_key(double v) {
  int64_t s;
  std::memcpy(&s, &v, sizeof s);
  return s ^ ((s >> 63) & 0x7fffffffffffffffLL);
}

template <typename T>
struct Candidate {
  decltype(order_key(T{})) key;
  int32_t index;
  bool operator<(const Candidate& o) const {
    return key < o.key || (key == o.key && index < o.index);
  }
};

// An upper bound on the k-th smallest key of x[0..n): the k-th smallest of the minima of G
// interleaved groups (i mod G). Needs k <= G <= n. The minimum of a group is one of its entries
// whichever it picks among equal or unordered values, so the bound holds for any input.
template <int64_t G, typename T>
auto key_bound(const T* x, int64_t n, int64_t k) {
  alignas(64) T lowest[G];
  std::copy(x, x + G, lowest);
  const int64_t full = n / G * G;
  for (int64_t i = G; i < full; i += G)
    for (int64_t j = 0; j < G; ++j) lowest[j] = x[i + j] < lowest[j] ? x[i + j] : lowest[j];
  for (int64_t i = full; i < n; ++i)
    lowest[i - full] = x[i] < lowest[i - full] ? x[i] : lowest[i - full];
  decltype(order_key(T{})) keys[G];
  for (int64_t j = 0; j < G; ++j) keys[j] = order_key(lowest[j]);
  std::nth_element(keys, keys + (k - 1), keys + G);
  return keys[k - 1];
}

// The bound with at least 2k groups (64 at least: the paper's K of 9 to 30 over 2,000 to 2,500
// samples keep about 39 candidates that way) and groups of two entries or more; without one,
// the largest key, so that every entry is a candidate.
template <typename T>
auto bound_for(const T* x, int64_t n, int64_t k) {
  if (k <= 32 && n >= 128) return key_bound<64>(x, n, k);
  if (k <= 64 && n >= 256) return key_bound<128>(x, n, k);
  if (k <= 128 && n >= 512) return key_bound<256>(x, n, k);
  if (k <= 256 && n >= 1024) return key_bound<512>(x, n, k);
  return std::numeric_limits<decltype(order_key(T{}))>::max();
}

// Appends the entries of x[begin..n) with key <= bound; returns the new count.
template <typename T, typename K>
int64_t collect(const T* x, int64_t begin, int64_t n, K bound, Candidate<T>* out, int64_t m) {
  for (int64_t i = begin; i < n; ++i) {
    const K key = order_key(x[i]);
    if (key <= bound) out[m++] = {key, static_cast<int32_t>(i)};
  }
  return m;
}

#if defined(__SSE2__)
inline __m128i keys4(const float* p) {
  const __m128i s = _mm_loadu_si128(reinterpret_cast<const __m128i*>(p));
  return _mm_xor_si128(s, _mm_and_si128(_mm_srai_epi32(s, 31), _mm_set1_epi32(0x7fffffff)));
}

// The same for float, 16 entries at a time: a mask of the entries at or below the bound.
int64_t collect(const float* x, int64_t begin, int64_t n, int32_t bound, Candidate<float>* out,
                int64_t m) {
  int64_t i = begin;
  if (bound < std::numeric_limits<int32_t>::max()) {
    const __m128i above = _mm_set1_epi32(bound + 1);
    for (; i + 16 <= n; i += 16) {
      int mask = 0;
      for (int j = 0; j < 4; ++j)
        mask |= _mm_movemask_ps(_mm_castsi128_ps(_mm_cmpgt_epi32(above, keys4(x + i + 4 * j))))
                << (4 * j);
      while (mask) {
        const int j = __builtin_ctz(mask);
        mask &= mask - 1;
        out[m++] = {order_key(x[i + j]), static_cast<int32_t>(i + j)};
      }
    }
  }
  return collect<float, int32_t>(x, i, n, bound, out, m);
}
#endif

template <typename T>
void smallest_row(const T* x, int64_t n, int64_t k, int32_t* out,
                  std::vector<Candidate<T>>& scratch) {
  using K = decltype(order_key(T{}));
  scratch.resize(n);
  Candidate<T>* c = scratch.data();
  int64_t m = collect(x, 0, n, bound_for(x, n, k), c, 0);
  // Fewer than k at or below the bound: the bound came out low. The group minima are float
  // comparisons, and under denormals-are-zero (set in XLA's compute threads) a minimum of
  // denormal entries is +0, which is none of them (hypothesis found it: k = 2 returned index 0
  // twice). Then every entry is a candidate, which is exact whatever the bound.
  if (m < k) m = collect(x, 0, n, std::numeric_limits<K>::max(), c, 0);
  if (m > k) std::nth_element(c, c + (k - 1), c + m);
  std::sort(c, c + k);
  for (int64_t j = 0; j < k; ++j) out[j] = c[j].index;
}

template <ffi::DataType D>
ffi::Error smallest_k(ffi::Buffer<D> x, ffi::ResultBuffer<ffi::S32> out) {
  using T = ffi::NativeType<D>;
  const auto xd = x.dimensions();
  const auto od = out->dimensions();
  if (xd.size() == 0 || od.size() != xd.size())
    return ffi::Error::InvalidArgument("smallest_k: x and the result need the same rank >= 1");
  const int64_t n = xd.back(), k = od.back();
  if (k < 1 || k > n || n > std::numeric_limits<int32_t>::max())
    return ffi::Error::InvalidArgument("smallest_k: k must be in 1 .. n");
  int64_t rows = 1;
  for (size_t d = 0; d + 1 < xd.size(); ++d) rows *= xd[d];
  thread_local std::vector<Candidate<T>> scratch;  // devices call from their own threads
  const T* xp = x.typed_data();
  int32_t* op = out->typed_data();
  for (int64_t r = 0; r < rows; ++r) smallest_row(xp + r * n, n, k, op + r * k, scratch);
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(vgbp_smallest_k_f32, smallest_k<ffi::F32>,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(vgbp_smallest_k_f64, smallest_k<ffi::F64>,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F64>>()
                                  .Ret<ffi::Buffer<ffi::S32>>());
