// The k-NN selection and search of the LLR memories as XLA FFI kernels for the CPU.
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
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

#if defined(__SSE2__)
#include <emmintrin.h>
#endif
#if defined(__AVX512F__) && defined(__AVX512BW__) && defined(__AVX512VL__)
#include <immintrin.h>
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


// vgbp_nearest_f32(x, valid, w, q) -> the K nearest valid samples of an LLR memory to each query:
// the indices smallest_k gives on llr.distance_key's keys (invalid slots +inf), the whole search
// in one call, for the planner (not in the paper), whose hundreds of model queries a step were
// most of its time. Three paths, each exact:
//
// * a k-d tree of the memory, kept between calls (nearest_tree, below): a query reads the few
//   leaves near it, a few hundred of 2,500 samples;
// * where there is no tree (fewer than 2K samples, more than 8 inputs): every key, 16 samples at
//   a time with AVX-512, with the minima of 64 interleaved groups in the same pass; the K-th
//   smallest minimum (an upper bound on the K-th key: any K of them are K distinct entries); the
//   few dozen entries at or below it compressed out and ordered (nearest_fast);
// * otherwise (fewer than 128 slots, K above 64, a query or a memory with non-finite values, many
//   ties): every key, then smallest_row (nearest_all).
//
// Ordering picks by (key, slot) makes ties go to the lower slot, as top_k's do. The keys are computed as XLA:CPU computes llr.distance_key on this processor, operation for
// operation: the wrapped offset by two selects, w (x - q) squared, the squares summed by fused
// multiply-adds (XLA's fusion emits them on a processor that has them), in the thread and so the
// floating-point mode XLA runs the call in. So the indices are the same bit for bit (the
// self-test and tests/native compare them with the JAX path).

template <typename T>
inline T wrapped(T d) {
  const T pi = static_cast<T>(3.141592653589793);
  const T two_pi = static_cast<T>(6.283185307179586);
  return d >= pi ? d - two_pi : (d < -pi ? d + two_pi : d);
}

// llr.distance_key (the squared scaled Euclidean distance) of slot i, inputs x n x N row-major.
inline float key_of(const float* x, int64_t size, int64_t n, int64_t i, const float* q,
                    const float* w, uint64_t periodic) {
  float total = 0;
  for (int64_t j = 0; j < n; ++j) {
    float r = x[j * size + i] - q[j];
    if (periodic >> j & 1) r = wrapped(r);
    const float t = w[j] * r;
#if defined(__FMA__)
    total = j == 0 ? t * t : std::fma(t, t, total);
#else
    total = j == 0 ? t * t : total + t * t;
#endif
  }
  return total;
}

// The reference path: every key, then smallest_row.
void nearest_all(const float* x, const bool* valid, int64_t size, int64_t n, const float* q,
                 const float* w, uint64_t periodic, int64_t k, int32_t* out,
                 std::vector<float>& keys, std::vector<Candidate<float>>& scratch) {
  keys.resize(size);
  for (int64_t i = 0; i < size; ++i)
    keys[i] = valid[i] ? key_of(x, size, n, i, q, w, periodic)
                       : std::numeric_limits<float>::infinity();
  smallest_row(keys.data(), size, k, out, scratch);
}

#if defined(__AVX512F__) && defined(__AVX512BW__) && defined(__AVX512VL__)
constexpr bool kFastSearch = true;

inline __m512i order_keys16(__m512 v) {
  const __m512i s = _mm512_castps_si512(v);
  return _mm512_xor_si512(s, _mm512_and_si512(_mm512_srai_epi32(s, 31), _mm512_set1_epi32(0x7fffffff)));
}

// The keys of 16 slots from i (the ``live`` ones) as order keys, +inf's for the invalid ones;
// NI inputs, fixed at compile time so that the loop over them unrolls.
template <int NI, bool AllValid = false>
inline __m512i keys16(const float* x, const bool* valid, int64_t size, int64_t i, __mmask16 live,
                      const __m512* q, const __m512* w, uint64_t periodic) {
  const __m512 pi = _mm512_set1_ps(static_cast<float>(3.141592653589793));
  const __m512 minus_pi = _mm512_set1_ps(-static_cast<float>(3.141592653589793));
  const __m512 two_pi = _mm512_set1_ps(static_cast<float>(6.283185307179586));
  __m512 total = _mm512_setzero_ps();
  for (int j = 0; j < NI; ++j) {
    __m512 d = _mm512_sub_ps(_mm512_maskz_loadu_ps(live, x + j * size + i), q[j]);
    if (periodic >> j & 1) {
      const __mmask16 above = _mm512_cmp_ps_mask(d, pi, _CMP_GE_OQ);
      const __mmask16 below = _mm512_cmp_ps_mask(d, minus_pi, _CMP_LT_OQ);
      d = _mm512_mask_add_ps(_mm512_mask_sub_ps(d, above, d, two_pi), below, d, two_pi);
    }
    const __m512 t = _mm512_mul_ps(w[j], d);
    total = j == 0 ? _mm512_mul_ps(t, t) : _mm512_fmadd_ps(t, t, total);
  }
  __mmask16 ok = live;
  if (!AllValid) {
    const __m128i bytes = _mm_maskz_loadu_epi8(live, valid + i);
    ok = _mm512_test_epi32_mask(_mm512_cvtepu8_epi32(bytes), _mm512_set1_epi32(0xff));
  }
  return order_keys16(_mm512_mask_blend_ps(ok, _mm512_set1_ps(std::numeric_limits<float>::infinity()), total));
}

// (key, slot) as one integer, ordered as smallest_row orders candidates.
inline uint64_t pack(int32_t key, int32_t slot) {
  return static_cast<uint64_t>(static_cast<uint32_t>(key) ^ 0x80000000u) << 32 | static_cast<uint32_t>(slot);
}

// The K smallest of the distinct values v[0 .. m), ascending, into ``best`` (m >= K; v padded with
// room to a multiple of 8): each value's rank counted against all, without a branch on the data.
inline void smallest_of(uint64_t* v, int64_t m, int64_t k, uint64_t* best) {
  const int64_t padded = (m + 7) / 8 * 8;
  for (int64_t a = m; a < padded; ++a) v[a] = ~uint64_t{0};
  for (int64_t a = 0; a < m; ++a) {
    const __m512i p = _mm512_set1_epi64(static_cast<long long>(v[a]));
    int rank = 0;
    for (int64_t b = 0; b < padded; b += 8)
      rank += __builtin_popcount(_mm512_cmplt_epu64_mask(_mm512_loadu_si512(v + b), p));
    if (rank < k) best[rank] = v[a];
  }
}

// The full search with AVX-512 for one query; false where it does not apply (then nearest_all).
template <int NI>
bool nearest_fast(const float* x, const bool* valid, int64_t size, const float* q,
                  const float* w, uint64_t periodic, int64_t k, int32_t* out,
                  std::vector<int32_t>& keys, std::vector<int32_t>& picked) {
  constexpr int64_t G = 64, kMaxPicked = 128;
  if (size < 2 * G || k > G) return false;
  keys.resize(size + G);
  picked.resize(size + 16);
  // raw pointers: a vector store may alias anything, the vectors' own pointers included
  int32_t* const key_at = keys.data();
  int32_t* const pick = picked.data();
  __m512 qv[NI], wv[NI];
  for (int j = 0; j < NI; ++j) qv[j] = _mm512_set1_ps(q[j]), wv[j] = _mm512_set1_ps(w[j]);
  const __m512i top = _mm512_set1_epi32(std::numeric_limits<int32_t>::max());
  __m512i lowest[4] = {top, top, top, top};  // the minima of the groups i mod 64
  for (int64_t i = 0; i < size; i += G) {  // the keys, 64 at a time
    for (int g = 0; g < 4; ++g) {
      const int64_t at = i + 16 * g, left = size - at;
      const __mmask16 live = left >= 16 ? 0xffff : left <= 0 ? 0 : static_cast<__mmask16>((1u << left) - 1);
      const __m512i key = keys16<NI>(x, valid, size, at, live, qv, wv, periodic);
      _mm512_storeu_si512(key_at + at, key);
      lowest[g] = _mm512_mask_min_epi32(lowest[g], live, lowest[g], key);
    }
  }
  // The K-th smallest minimum, by bisection of the key range: the least t with at least K minima
  // at or below it (keys are int32; 32 halvings of the signed range).
  int64_t lo = std::numeric_limits<int32_t>::min(), hi = std::numeric_limits<int32_t>::max();
  while (lo < hi) {
    const int64_t mid = lo + ((hi - lo) >> 1);
    const __m512i t = _mm512_set1_epi32(static_cast<int32_t>(mid));
    int at_most = 0;
    for (int g = 0; g < 4; ++g) at_most += __builtin_popcount(_mm512_cmple_epi32_mask(lowest[g], t));
    if (at_most >= k) hi = mid;
    else lo = mid + 1;
  }
  const auto bound = static_cast<int32_t>(lo);
  int64_t m = 0;  // the candidates: every entry at or below the bound
  const __m512i lanes = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
  for (int64_t i = 0; i < size; i += 16) {
    const __mmask16 live = size - i >= 16 ? 0xffff : static_cast<__mmask16>((1u << (size - i)) - 1);
    const __m512i key = _mm512_maskz_loadu_epi32(live, key_at + i);
    const __mmask16 in = _mm512_mask_cmple_epi32_mask(live, key, _mm512_set1_epi32(bound));
    // compressed in a register and stored whole (a compressing store to memory is slow on some
    // processors); ``picked`` has 16 entries to spare
    const __m512i slots = _mm512_add_epi32(lanes, _mm512_set1_epi32(static_cast<int32_t>(i)));
    _mm512_storeu_si512(pick + m, _mm512_maskz_compress_epi32(in, slots));
    m += __builtin_popcount(in);
    if (m > kMaxPicked) return false;
  }
  alignas(64) uint64_t pairs[kMaxPicked + 16], best[G];
  for (int64_t a = 0; a < m; ++a) pairs[a] = pack(key_at[pick[a]], pick[a]);
  smallest_of(pairs, m, k, best);  // m >= K: the K minima are at or below the bound
  for (int64_t j = 0; j < k; ++j) out[j] = static_cast<int32_t>(best[j] & 0xffffffffu);
  return true;
}

// ---- The k-d tree: the planner queries one memory hundreds of times before it changes ----
//
// A tree of the memory's valid samples (median splits along the input of the largest scaled
// spread, down to leaves of K to 2K - 1 samples, each with its bounding box) answers a query from
// the few leaves near it: the three leaves of the smallest distance bounds first, whole, whose
// K-th key bounds the K-th key overall; then every other leaf whose box lies within that bound
// (a box's distance bounds its samples' keys from below: a key's terms are not negative). Exact:
// the same indices as the full search, whatever the tree.
//
// A tree is kept per thread for each position (up to kTrees) of a call's batch of memories, with
// a copy of the memory it was built from. A later call compares its memory there with the copy
// bit for bit: the slots that differ (the samples inserted since, at most kDirty) are left out of
// the tree and searched directly; more, or another shape, and the tree is built again. So the
// planner's 20 calls a step share one tree per memory, and a tree lasts 16 insertions. A call on
// another thread (or a memory at another position) builds its own: slower, never wrong.

struct Tree {
  std::vector<float> x;         // the memory it was built from (n x N), to recognise it
  std::vector<uint8_t> valid;
  int64_t n = 0, size = 0, count = 0, leaves = 0;  // count: the valid samples
  std::vector<float> inputs;    // the valid samples' inputs in leaf order (n x count)
  std::vector<int32_t> slots;   // their slots
  std::vector<int32_t> start;   // leaf l: samples start[l] .. start[l + 1]
  std::vector<float> lo, hi;    // the leaves' boxes (n x leaves, padded to 16)
  std::vector<int32_t> position;  // slot -> its place in the leaves, -1 if none
  // The slots whose sample differs from the one the tree was built from (at most kDirty: more,
  // and the tree is built again). The tree skips them (``dead``, by place); a query computes
  // the keys of the valid ones directly.
  std::vector<int32_t> dirty;
  std::vector<uint8_t> dead;
  // The valid dirty slots and their inputs now (n x 16), for a query's keys in one pass.
  int64_t fresh = 0;
  alignas(64) float fresh_inputs[8 * 16];
  alignas(64) int32_t fresh_slots[16];
};

constexpr int64_t kDirty = 16;

// Finds the slots where the memory differs from the tree's; false if more than kDirty (or
// another shape): then the tree must be built again.
bool update_dirty(Tree& t, const float* x, const bool* valid, int64_t n, int64_t size) {
  if (t.n != n || t.size != size) return false;
  for (int32_t slot : t.dirty)
    if (t.position[slot] >= 0) t.dead[t.position[slot]] = 0;
  t.dirty.clear();
  const uint32_t* now = reinterpret_cast<const uint32_t*>(x);
  const uint32_t* then = reinterpret_cast<const uint32_t*>(t.x.data());
  for (int64_t i = 0; i < size; i += 16) {
    const int64_t left = size - i;
    const __mmask16 live = left >= 16 ? 0xffff : static_cast<__mmask16>((1u << left) - 1);
    __mmask16 changed = _mm_mask_cmpneq_epi8_mask(live, _mm_maskz_loadu_epi8(live, valid + i),
                                                  _mm_maskz_loadu_epi8(live, t.valid.data() + i));
    for (int64_t j = 0; j < n; ++j)  // bit for bit (a NaN equals itself, -0 differs from +0)
      changed |= _mm512_mask_cmpneq_epi32_mask(live, _mm512_maskz_loadu_epi32(live, now + j * size + i),
                                               _mm512_maskz_loadu_epi32(live, then + j * size + i));
    while (changed) {
      const int e = __builtin_ctz(changed);
      changed &= changed - 1;
      if (static_cast<int64_t>(t.dirty.size()) == kDirty) return false;
      t.dirty.push_back(static_cast<int32_t>(i + e));
    }
  }
  t.fresh = 0;
  for (int32_t slot : t.dirty) {
    if (t.position[slot] >= 0) t.dead[t.position[slot]] = 1;
    if (!valid[slot] || n > 8) continue;
    for (int64_t j = 0; j < n; ++j) t.fresh_inputs[j * 16 + t.fresh] = x[j * size + slot];
    t.fresh_slots[t.fresh++] = slot;
  }
  return true;
}

void build_tree(Tree& t, const float* x, const bool* valid, int64_t n, int64_t size,
                const float* w, int64_t k) {
  t.n = n, t.size = size;
  t.x.assign(x, x + n * size);
  t.valid.assign(reinterpret_cast<const uint8_t*>(valid), reinterpret_cast<const uint8_t*>(valid) + size);
  std::vector<int32_t> order;
  for (int64_t i = 0; i < size; ++i)
    if (valid[i]) order.push_back(static_cast<int32_t>(i));
  bool finite = true;  // a non-finite input has no box (its key may be NaN): no tree then
  for (int64_t j = 0; j < n; ++j)
    for (int32_t i : order) finite = finite && std::isfinite(x[j * size + i]);
  if (!finite) order.clear();
  t.count = static_cast<int64_t>(order.size());
  t.start.clear();
  std::vector<std::pair<int64_t, int64_t>> todo = {{0, t.count}};  // depth first, leaves in order
  while (!todo.empty()) {
    const auto [a, b] = todo.back();
    todo.pop_back();
    if (b - a < 2 * k) {
      if (b > a) t.start.push_back(static_cast<int32_t>(a));
      continue;
    }
    int64_t along = 0;
    float widest = -1;
    for (int64_t j = 0; j < n; ++j) {
      float lo = std::numeric_limits<float>::infinity(), hi = -lo;
      for (int64_t p = a; p < b; ++p) lo = std::min(lo, x[j * size + order[p]]), hi = std::max(hi, x[j * size + order[p]]);
      const float spread = std::fabs(w[j]) * (hi - lo);
      if (spread > widest) widest = spread, along = j;
    }
    const int64_t mid = a + (b - a) / 2;
    const float* xj = x + along * size;
    std::nth_element(order.begin() + a, order.begin() + mid, order.begin() + b,
                     [xj](int32_t u, int32_t v) { return xj[u] < xj[v] || (xj[u] == xj[v] && u < v); });
    todo.push_back({mid, b});  // the lower half first
    todo.push_back({a, mid});
  }
  t.leaves = static_cast<int64_t>(t.start.size());  // 0 (no sample, or a non-finite one): none
  t.start.push_back(static_cast<int32_t>(t.count));
  t.slots = order;
  t.position.assign(size, -1);
  for (int64_t p = 0; p < t.count; ++p) t.position[order[p]] = static_cast<int32_t>(p);
  t.dead.assign(t.count + 16, 0);
  t.dirty.clear();
  t.fresh = 0;
  t.inputs.resize(n * t.count + 16);
  for (int64_t j = 0; j < n; ++j)
    for (int64_t p = 0; p < t.count; ++p) t.inputs[j * t.count + p] = x[j * size + order[p]];
  const int64_t padded = (t.leaves + 15) / 16 * 16;
  t.lo.assign(n * padded, std::numeric_limits<float>::infinity());  // padding: never near
  t.hi.assign(n * padded, std::numeric_limits<float>::infinity());
  for (int64_t l = 0; l < t.leaves; ++l)
    for (int64_t j = 0; j < n; ++j) {
      float lo = std::numeric_limits<float>::infinity(), hi = -lo;
      for (int64_t p = t.start[l]; p < t.start[l + 1]; ++p)
        lo = std::min(lo, t.inputs[j * t.count + p]), hi = std::max(hi, t.inputs[j * t.count + p]);
      t.lo[j * padded + l] = lo, t.hi[j * padded + l] = hi;
    }
}

// The K-th smallest of the non-negative int32 keys[0 .. m) (m >= K): bisection of the key range,
// each step a count over the keys, without a branch on the data.
// ``coarse``: stop once the range is below 2^15, an upper bound on it within 1% (the float's
// exponent and 7 bits of its mantissa).
inline int32_t kth_smallest(const int32_t* keys, int64_t m, int64_t k, bool coarse = false) {
  int64_t lo = 0, hi = std::numeric_limits<int32_t>::max();
  while (lo < hi && !(coarse && hi - lo < (1 << 15))) {
    const int64_t mid = lo + ((hi - lo) >> 1);
    const __m512i t = _mm512_set1_epi32(static_cast<int32_t>(mid));
    int64_t at_most = 0;
    for (int64_t i = 0; i < m; i += 16) {
      const int64_t left = m - i;
      const __mmask16 live = left >= 16 ? 0xffff : static_cast<__mmask16>((1u << left) - 1);
      at_most += __builtin_popcount(_mm512_mask_cmple_epi32_mask(live, _mm512_loadu_si512(keys + i), t));
    }
    const bool enough = at_most >= k;
    hi = enough ? mid : hi;
    lo = enough ? lo : mid + 1;
  }
  return static_cast<int32_t>(coarse ? hi : lo);  // hi: at least K keys at or below it
}

// Keeps the entries of keys and slots [0 .. m) whose key is at most ``kth``, in order; their
// number.
inline int64_t compact(int32_t* keys, int32_t* slots, int64_t m, int32_t kth) {
  int64_t kept = 0;
  for (int64_t i = 0; i < m; i += 16) {
    const int64_t left = m - i;
    const __mmask16 live = left >= 16 ? 0xffff : static_cast<__mmask16>((1u << left) - 1);
    const __m512i key = _mm512_maskz_loadu_epi32(live, keys + i);
    const __m512i slot = _mm512_maskz_loadu_epi32(live, slots + i);
    const __mmask16 in = _mm512_mask_cmple_epi32_mask(live, key, _mm512_set1_epi32(kth));
    _mm512_storeu_si512(keys + kept, _mm512_maskz_compress_epi32(in, key));  // kept <= i
    _mm512_storeu_si512(slots + kept, _mm512_maskz_compress_epi32(in, slot));
    kept += __builtin_popcount(in);
  }
  return kept;
}

// The tree's search for one query; false where it does not apply (then the full search).
template <int NI>
bool nearest_tree(const Tree& t, const float* x, const bool* valid, const float* q,
                  const float* w, uint64_t periodic, int64_t k, int32_t* out) {
  constexpr int64_t kMaxLeaves = 1024, kEarly = 3;
  if (t.leaves < 1 || t.leaves > kMaxLeaves || t.count < k || k > 64) return false;
  for (int j = 0; j < NI; ++j)
    if (!std::isfinite(q[j]) || !std::isfinite(w[j])) return false;
  const int64_t padded = (t.leaves + 15) / 16 * 16;
  // Each leaf's bound: sum_j (|w_j| (gap_j - margin_j))^2, shrunk, with gap_j the distance from
  // q_j to the box (round the circle too for an angle) and the margins the roundings of the
  // keys' offsets; a bound below 1e-30 counts as 0 (denormals flush to zero in XLA's threads).
  alignas(64) float bound[kMaxLeaves];
  const float eps = std::numeric_limits<float>::epsilon();
  const __m512 zero = _mm512_setzero_ps(), two_pi = _mm512_set1_ps(static_cast<float>(6.283185307179586));
  for (int64_t l = 0; l < padded; l += 16) {
    __m512 total = zero;
    for (int j = 0; j < NI; ++j) {
      const __m512 lo = _mm512_loadu_ps(t.lo.data() + j * padded + l);
      const __m512 hi = _mm512_loadu_ps(t.hi.data() + j * padded + l);
      const __m512 qj = _mm512_set1_ps(q[j]);
      __m512 gap = _mm512_max_ps(zero, _mm512_max_ps(_mm512_sub_ps(lo, qj), _mm512_sub_ps(qj, hi)));
      if (periodic >> j & 1) {
        const __m512 up = _mm512_max_ps(zero, _mm512_max_ps(_mm512_sub_ps(_mm512_add_ps(lo, two_pi), qj), _mm512_sub_ps(qj, _mm512_add_ps(hi, two_pi))));
        const __m512 down = _mm512_max_ps(zero, _mm512_max_ps(_mm512_sub_ps(_mm512_sub_ps(lo, two_pi), qj), _mm512_sub_ps(qj, _mm512_sub_ps(hi, two_pi))));
        gap = _mm512_min_ps(gap, _mm512_min_ps(up, down));
      }
      const float scale = std::fabs(q[j]) + 16.0f;
      const __m512 margin = _mm512_fmadd_ps(_mm512_max_ps(_mm512_abs_ps(lo), _mm512_abs_ps(hi)), _mm512_set1_ps(16 * eps), _mm512_set1_ps(16 * eps * scale));
      const __m512 tj = _mm512_mul_ps(_mm512_set1_ps(std::fabs(w[j])), _mm512_max_ps(zero, _mm512_sub_ps(gap, margin)));
      total = _mm512_fmadd_ps(tj, tj, total);
    }
    total = _mm512_mul_ps(total, _mm512_set1_ps(1.0f - (4 * NI + 16) * eps));
    total = _mm512_maskz_mov_ps(_mm512_cmp_ps_mask(total, _mm512_set1_ps(1e-30f), _CMP_GE_OQ), total);
    const int64_t real = t.leaves - l;  // the padding's lanes: +inf (their boxes give NaN)
    const __mmask16 leaf = real >= 16 ? 0xffff : static_cast<__mmask16>((1u << real) - 1);
    _mm512_store_ps(bound + l, _mm512_mask_blend_ps(leaf, _mm512_set1_ps(std::numeric_limits<float>::infinity()), total));
  }
  __m512 qv[NI], wv[NI];
  for (int j = 0; j < NI; ++j) qv[j] = _mm512_set1_ps(q[j]), wv[j] = _mm512_set1_ps(w[j]);
  // The pool: the samples scanned, at or below the K-th key found before them.
  thread_local std::vector<int32_t> pool_keys, pool_slots;
  pool_keys.resize(t.count + kDirty + 32);  // room for a last whole vector
  pool_slots.resize(t.count + kDirty + 32);
  int32_t* const keys = pool_keys.data();
  int32_t* const slots = pool_slots.data();
  int64_t m = 0;
  int32_t kth = std::numeric_limits<int32_t>::max();
  auto visit = [&](int64_t l) {
    for (int64_t i = t.start[l]; i < t.start[l + 1]; i += 16) {
      const int64_t left = t.start[l + 1] - i;
      const __mmask16 live = left >= 16 ? 0xffff : static_cast<__mmask16>((1u << left) - 1);
      const __m512i key = keys16<NI, true>(t.inputs.data(), nullptr, t.count, i, live, qv, wv, periodic);
      const __mmask16 alive = _mm_mask_cmpeq_epi8_mask(live, _mm_loadu_si128(reinterpret_cast<const __m128i*>(t.dead.data() + i)), _mm_setzero_si128());
      const __mmask16 in = _mm512_mask_cmple_epi32_mask(alive, key, _mm512_set1_epi32(kth));
      const __m512i slot = _mm512_maskz_loadu_epi32(live, t.slots.data() + i);
      _mm512_storeu_si512(keys + m, _mm512_maskz_compress_epi32(in, key));
      _mm512_storeu_si512(slots + m, _mm512_maskz_compress_epi32(in, slot));
      m += __builtin_popcount(in);
    }
  };
  // The slots changed since the tree was built, directly.
  if (t.fresh > 0) {
    const __mmask16 live = static_cast<__mmask16>((1u << t.fresh) - 1);
    _mm512_storeu_si512(keys, keys16<NI, true>(t.fresh_inputs, nullptr, 16, 0, live, qv, wv, periodic));
    _mm512_storeu_si512(slots, _mm512_load_si512(t.fresh_slots));
    m = t.fresh;
  }
  // The few leaves of the smallest bounds first, whole (a leaf holds K samples at least): the
  // K-th key among them bounds the K-th key overall, closely. Then every other leaf whose box
  // lies within it.
  alignas(64) float left_out[kMaxLeaves];
  std::copy(bound, bound + padded, left_out);
  for (int64_t e = 0; e < std::min<int64_t>(kEarly, t.leaves); ++e) {
    __m512 low = _mm512_set1_ps(std::numeric_limits<float>::infinity());
    for (int64_t l = 0; l < padded; l += 16) low = _mm512_min_ps(low, _mm512_load_ps(left_out + l));
    const __m512 least = _mm512_set1_ps(_mm512_reduce_min_ps(low));
    int64_t nearest = -1;
    for (int64_t l = 0; l < padded && nearest < 0; l += 16) {
      const __mmask16 at = _mm512_cmp_ps_mask(_mm512_load_ps(left_out + l), least, _CMP_EQ_OQ);
      if (at) nearest = l + __builtin_ctz(at);
    }
    if (nearest < 0 || nearest >= t.leaves) break;  // no leaf left
    visit(nearest);
    left_out[nearest] = std::numeric_limits<float>::infinity();
  }
  if (m < k) return false;  // (dead samples in them)
  kth = kth_smallest(keys, m, k, true);  // within 1% above the K-th key of these samples
  float kth_value;
  std::memcpy(&kth_value, &kth, sizeof kth_value);  // keys are not negative: their bits
  if (!std::isfinite(kth_value)) return false;
  m = compact(keys, slots, m, kth);
  for (int64_t l = 0; l < t.leaves; ++l)
    if (left_out[l] <= kth_value) visit(l);
  if (m > k + 8) m = compact(keys, slots, m, kth_smallest(keys, m, k));  // K, and any ties
  // The K samples of the smallest (key, slot) among them.
  if (m > 2 * 64) return false;  // a tie of many: the full search
  alignas(64) uint64_t pairs[2 * 64 + 8], best[64];
  const int64_t chosen = m;
  for (int64_t i = 0; i < chosen; ++i) pairs[i] = pack(keys[i], slots[i]);
  smallest_of(pairs, chosen, k, best);
  for (int64_t j = 0; j < k; ++j) out[j] = static_cast<int32_t>(best[j] & 0xffffffffu);
  return true;
}

constexpr int64_t kTrees = 64;  // memories per thread: the micro-batches' runs, and more

// The tree's search where there is a tree and it serves, else the full vectorised search; false
// where neither applies (then nearest_all).
template <int NI>
bool search_fast(const Tree* tree, const float* x, const bool* valid, int64_t size,
                 const float* q, const float* w, uint64_t periodic, int64_t k, int32_t* out,
                 std::vector<int32_t>& keys, std::vector<int32_t>& picked) {
  return (tree && nearest_tree<NI>(*tree, x, valid, q, w, periodic, k, out)) ||
         nearest_fast<NI>(x, valid, size, q, w, periodic, k, out, keys, picked);
}

#else
constexpr bool kFastSearch = false;
#endif

// The leading (batch) dimensions of an argument: those before its last ``base`` ones. Under
// vmap_method="expand_dims" every argument has as many as the result, each of the result's size
// or 1 (an argument the vmap did not batch).
struct Batch {
  std::vector<int64_t> stride;  // per leading dimension, in rows of the argument; 0: broadcast
  bool ok = true;
};

template <typename Dims>
Batch batch_of(const Dims& dims, size_t base, const std::vector<int64_t>& lead) {
  Batch b;
  if (dims.size() != lead.size() + base) return b.ok = false, b;
  b.stride.assign(lead.size(), 0);
  int64_t rows = 1;
  for (size_t d = lead.size(); d-- > 0;) {
    if (dims[d] != lead[d] && dims[d] != 1) return b.ok = false, b;
    b.stride[d] = dims[d] == 1 ? 0 : rows;
    rows *= dims[d];
  }
  return b;
}

inline int64_t row_of(const Batch& b, const std::vector<int64_t>& index) {
  int64_t r = 0;
  for (size_t d = 0; d < index.size(); ++d) r += index[d] * b.stride[d];
  return r;
}

inline void next_index(std::vector<int64_t>& index, const std::vector<int64_t>& lead) {
  for (size_t d = lead.size(); d-- > 0;) {
    if (++index[d] < lead[d]) return;
    index[d] = 0;
  }
}

ffi::Error nearest(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::PRED> valid, ffi::Buffer<ffi::F32> w,
                   ffi::Buffer<ffi::F32> q, ffi::ResultBuffer<ffi::S32> out, int64_t periodic) {
  const auto od = out->dimensions(), xd = x.dimensions();
  if (od.size() < 1 || xd.size() != od.size() + 1)
    return ffi::Error::InvalidArgument("nearest: x needs rank >= 2, the result one less");
  const int64_t k = od.back(), n = xd[xd.size() - 2], size = xd.back();
  const std::vector<int64_t> lead(od.begin(), od.end() - 1);
  const Batch bx = batch_of(xd, 2, lead), bv = batch_of(valid.dimensions(), 1, lead),
              bw = batch_of(w.dimensions(), 1, lead), bq = batch_of(q.dimensions(), 1, lead);
  if (!(bx.ok && bv.ok && bw.ok && bq.ok) || n < 1 || n > 64 || k < 1 || k > size ||
      size > std::numeric_limits<int32_t>::max() - 16 || valid.dimensions().back() != size ||
      w.dimensions().back() != n || q.dimensions().back() != n)
    return ffi::Error::InvalidArgument("nearest: inconsistent shapes");
  int64_t rows = 1;
  for (int64_t d : lead) rows *= d;
  thread_local std::vector<float> keys;  // devices call from their own threads
  thread_local std::vector<int32_t> order_keys, picked;
  thread_local std::vector<Candidate<float>> scratch;
#if defined(__AVX512F__) && defined(__AVX512BW__) && defined(__AVX512VL__)
  thread_local std::vector<Tree> trees(kTrees);
  std::vector<char> checked(kTrees, 0);  // the memories (by row) whose tree this call checked
#endif
  std::vector<int64_t> index(lead.size(), 0);
  for (int64_t r = 0; r < rows; ++r, next_index(index, lead)) {
    const int64_t rx = row_of(bx, index), rv = row_of(bv, index);
    const float* xr = x.typed_data() + rx * n * size;
    const bool* vr = valid.typed_data() + rv * size;
    const float* wr = w.typed_data() + row_of(bw, index) * n;
    const float* qr = q.typed_data() + row_of(bq, index) * n;
    int32_t* o = out->typed_data() + r * k;
    const auto ps = static_cast<uint64_t>(periodic);
#if defined(__AVX512F__) && defined(__AVX512BW__) && defined(__AVX512VL__)
    Tree* tree = nullptr;  // this position's tree, if it can serve
    if (rx < kTrees && rv == rx && k <= 64 && n <= 8) {
      tree = &trees[rx];
      if (!checked[rx]) {  // this position's memory of the last calls, a few slots changed?
        if (!update_dirty(*tree, xr, vr, n, size)) build_tree(*tree, xr, vr, n, size, wr, k);
        checked[rx] = 1;
      }
    }
    bool done = false;
    switch (n) {  // the common input counts, each compiled with its loops unrolled
      case 1: done = search_fast<1>(tree, xr, vr, size, qr, wr, ps, k, o, order_keys, picked); break;
      case 2: done = search_fast<2>(tree, xr, vr, size, qr, wr, ps, k, o, order_keys, picked); break;
      case 3: done = search_fast<3>(tree, xr, vr, size, qr, wr, ps, k, o, order_keys, picked); break;
      case 4: done = search_fast<4>(tree, xr, vr, size, qr, wr, ps, k, o, order_keys, picked); break;
      case 5: done = search_fast<5>(tree, xr, vr, size, qr, wr, ps, k, o, order_keys, picked); break;
      case 6: done = search_fast<6>(tree, xr, vr, size, qr, wr, ps, k, o, order_keys, picked); break;
      case 7: done = search_fast<7>(tree, xr, vr, size, qr, wr, ps, k, o, order_keys, picked); break;
      case 8: done = search_fast<8>(tree, xr, vr, size, qr, wr, ps, k, o, order_keys, picked); break;
      default: break;
    }
    if (done) continue;
#endif
    nearest_all(xr, vr, size, n, qr, wr, ps, k, o, keys, scratch);
  }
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

XLA_FFI_DEFINE_HANDLER_SYMBOL(vgbp_nearest_f32, nearest,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>()
                                  .Attr<int64_t>("periodic"));

// Whether vgbp_nearest_f32 has its fast path here (it is compiled for this processor).
extern "C" int vgbp_nearest_fast() { return kFastSearch; }
