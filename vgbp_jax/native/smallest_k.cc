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
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

#if defined(__SSE2__)
#include <emmintrin.h>
#endif

#if defined(__AVX__)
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
  auto pick = [&](int64_t m) {  // the k smallest of c[0 .. m), m >= k
    if (m > k) std::nth_element(c, c + (k - 1), c + m);
    std::sort(c, c + k);
    for (int64_t j = 0; j < k; ++j) out[j] = c[j].index;
  };
  const K bound = bound_for(x, n, k), infinite = order_key(std::numeric_limits<T>::infinity());
  if (bound == infinite) {
    // Fewer than k groups with a finite entry: most entries may be +inf (the empty slots of a
    // memory that holds fewer than K samples), and all of them would be candidates. The entries
    // below +inf, then the first +inf ones by index, as the (key, index) order has them; only
    // NaNs (above +inf) need every entry.
    int64_t m = collect(x, 0, n, infinite - 1, c, 0);
    if (m >= k) return pick(m);
    for (int64_t i = 0; i < n && m < k; ++i)
      if (order_key(x[i]) == infinite) c[m++] = {infinite, static_cast<int32_t>(i)};
    if (m == k) return pick(m);
  }
  int64_t m = collect(x, 0, n, bound, c, 0);
  // Fewer than k at or below the bound: the bound came out low. The group minima are float
  // comparisons, and under denormals-are-zero (set in XLA's compute threads) a minimum of
  // denormal entries is +0, which is none of them (hypothesis found it: k = 2 returned index 0
  // twice). Then every entry is a candidate, which is exact whatever the bound.
  if (m < k) m = collect(x, 0, n, std::numeric_limits<K>::max(), c, 0);
  pick(m);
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
// most of its time. Two paths, each exact:
//
// * a k-d tree of the memory, kept between calls (nearest_tree, below): a query reads the few
//   leaves near it, a few hundred of 2,500 samples;
// * where there is no tree or it does not serve (fewer than 2K samples, K above 64, more than 8
//   inputs, a query or a memory with non-finite values, many ties): every key, then smallest_row
//   (nearest_all).
//
// Ordering picks by (key, slot) makes ties go to the lower slot, as top_k's do. The keys are
// computed as XLA:CPU computes llr.distance_key on this processor, operation for operation: the
// wrapped offset by two selects, w (x - q) squared, the squares summed by fused multiply-adds
// (XLA's fusion emits them on a processor that has them), in the thread and so the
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

// ---- The k-d tree: the planner queries one memory hundreds of times before it changes ----
//
// A tree of the memory's valid samples (median splits along the input of the largest scaled
// spread, down to leaves of 1.5K to 3K - 1 samples, each with its bounding box) answers a query
// from the few leaves near it: the three leaves of the smallest distance bounds first, whole,
// whose K-th key bounds the K-th key overall; then every other leaf whose box lies within that
// bound (a box's distance bounds its samples' keys from below: a key's terms are not negative).
// Exact: the same indices as the full search, whatever the tree.
//
// A tree is kept per thread for each position (up to kTrees) of a call's batch of memories, with
// a copy of the memory it was built from. The memory is compared with the copy bit for bit: the
// slots that differ (the samples inserted since, at most kDirty) are left out of the tree and
// searched directly; more, or another shape or K, and the tree is built again. A tree lasts 16
// insertions. The comparison is made once a call, or once for many calls by vgbp_prepare_f32,
// whose token (the tree's version, unique in the process) lets the searches that carry it skip
// it while the tree is unchanged: the planner's 20 calls a step. A call on another thread (or a
// memory at another position, or a stale token) compares and builds its own: slower, never
// wrong.
//
// Its loops run eight lanes at a time in GCC's and Clang's vector types, which the compiler
// emits as the processor's vector instructions (-march=native: AVX2 or AVX-512, NEON), with three
// x86 intrinsics where there is no portable spelling (a fused multiply-add, a comparison's lanes
// as bits, a permute of lanes by index). Keys compare as the bits of their floats, as int32: the
// keys of finite samples are not negative (the tree holds finite samples only, and a query is
// finite), and a left-out sample's key is kTop, above every other.

typedef float v8f __attribute__((vector_size(32)));
typedef int32_t v8i __attribute__((vector_size(32)));
constexpr int64_t kLanes = 8;
constexpr int32_t kTop = std::numeric_limits<int32_t>::max();

inline v8f load8(const float* p) {
  v8f v;
  std::memcpy(&v, p, sizeof v);
  return v;
}
inline v8i load8(const int32_t* p) {
  v8i v;
  std::memcpy(&v, p, sizeof v);
  return v;
}
inline void store8(int32_t* p, v8i v) { std::memcpy(p, &v, sizeof v); }
inline int64_t whole(int64_t m) { return (m + kLanes - 1) / kLanes * kLanes; }

// Bit l set where lane l of a comparison's result is true (all ones).
inline unsigned lanes_of(v8i c) {
#if defined(__AVX__)
  return static_cast<unsigned>(_mm256_movemask_ps(reinterpret_cast<__m256>(c)));
#else
  unsigned bits = 0;
  for (int l = 0; l < kLanes; ++l) bits |= static_cast<unsigned>(c[l] != 0) << l;
  return bits;
#endif
}

// For each mask of eight lanes, the lanes it selects first (in order), then the others.
struct CompressTable {
  alignas(32) int32_t lanes[256][kLanes];
  constexpr CompressTable() : lanes{} {
    for (int mask = 0; mask < 256; ++mask) {
      int next = 0;
      for (int l = 0; l < kLanes; ++l)
        if (mask >> l & 1) lanes[mask][next++] = l;
      for (int l = 0; l < kLanes; ++l)
        if (!(mask >> l & 1)) lanes[mask][next++] = l;
    }
  }
};
constexpr CompressTable kCompress{};

// The lanes of v that ``in`` selects, moved to the front in order (the rest after them): stored
// at p, the first popcount(in) entries are those lanes. One permute where AVX2 has it.
inline v8i compress(v8i v, unsigned in) {
#if defined(__AVX2__)
  const __m256i lanes = _mm256_load_si256(reinterpret_cast<const __m256i*>(kCompress.lanes[in]));
  return reinterpret_cast<v8i>(_mm256_permutevar8x32_epi32(reinterpret_cast<__m256i>(v), lanes));
#else
  v8i out;
  for (int l = 0; l < kLanes; ++l) out[l] = v[kCompress.lanes[in][l]];
  return out;
#endif
}

// The lanes of a block of which only ``left`` are entries (all eight for left >= 8).
inline unsigned first_lanes(int64_t left) { return left >= kLanes ? 0xffu : (1u << left) - 1; }

inline int32_t lane_min(v8i v) {
  int32_t low = v[0];
  for (int l = 1; l < kLanes; ++l) low = std::min(low, v[l]);
  return low;
}
inline int32_t lane_max(v8i v) {
  int32_t high = v[0];
  for (int l = 1; l < kLanes; ++l) high = std::max(high, v[l]);
  return high;
}

struct Tree {
  std::vector<float> x;         // the memory it was built from (n x N), to recognise it
  std::vector<uint8_t> valid;
  int64_t n = 0, size = 0, k = 0, count = 0, leaves = 0;  // count: the valid samples
  // The valid samples' inputs in leaf order (n x count) and their slots, the top bit (kOut) set
  // for those left out (``dirty``): each padded with a block, a query reads whole blocks.
  std::vector<float> inputs;
  std::vector<int32_t> slots;
  std::vector<int32_t> start;   // leaf l: samples start[l] .. start[l + 1]
  std::vector<float> lo, hi;    // the leaves' boxes (n x leaves)
  std::vector<int32_t> position;  // slot -> its place in the leaves, -1 if none
  // The slots whose sample differs from the one the tree was built from (at most kDirty: more,
  // and the tree is built again). The tree leaves them out; a query computes the keys of the
  // valid ones directly, from ``fresh_inputs`` (n x kDirty).
  std::vector<int32_t> dirty;
  int64_t fresh = 0;
  float fresh_inputs[8 * 16];
  int32_t fresh_slots[16];
  uint64_t version = 0;  // changed whenever the tree is checked against a memory (0: never)
};

constexpr int64_t kDirty = 16;
constexpr int32_t kOut = std::numeric_limits<int32_t>::min();  // a left-out sample's slot bit

// Finds the slots where the memory differs from the tree's; false if more than kDirty (or
// another shape or K): then the tree must be built again. Compared bit for bit, 64 slots at a
// time (a NaN equals itself, -0 differs from +0).
bool update_dirty(Tree& t, const float* x, const bool* valid, int64_t n, int64_t size, int64_t k) {
  if (t.n != n || t.size != size || t.k != k) return false;
  auto leave_out = [&t](int32_t slot, bool out) {  // a slot's sample in or out of its leaf
    if (t.position[slot] >= 0) t.slots[t.position[slot]] = out ? slot | kOut : slot;
  };
  for (int32_t slot : t.dirty) leave_out(slot, false);
  t.dirty.clear();
  const auto* now = reinterpret_cast<const uint32_t*>(x);
  const auto* then = reinterpret_cast<const uint32_t*>(t.x.data());
  const auto* valid_now = reinterpret_cast<const uint8_t*>(valid);
  constexpr int64_t B = 64;
  uint32_t differs[B];
  for (int64_t i0 = 0; i0 < size; i0 += B) {
    const int64_t e = std::min(B, size - i0);
    for (int64_t i = 0; i < e; ++i) differs[i] = valid_now[i0 + i] ^ t.valid[i0 + i];
    for (int64_t j = 0; j < n; ++j) {
      const uint32_t* a = now + j * size + i0;
      const uint32_t* b = then + j * size + i0;
      for (int64_t i = 0; i < e; ++i) differs[i] |= a[i] ^ b[i];
    }
    uint32_t any = 0;
    for (int64_t i = 0; i < e; ++i) any |= differs[i];
    if (!any) continue;
    for (int64_t i = 0; i < e; ++i) {
      if (!differs[i]) continue;
      if (static_cast<int64_t>(t.dirty.size()) == kDirty) return false;
      t.dirty.push_back(static_cast<int32_t>(i0 + i));
    }
  }
  t.fresh = 0;
  for (int32_t slot : t.dirty) {
    leave_out(slot, true);
    if (!valid[slot] || n > 8) continue;
    for (int64_t j = 0; j < n; ++j)  // a non-finite sample: no tree (its key may be NaN)
      if (!std::isfinite(x[j * size + slot])) return false;
    for (int64_t j = 0; j < n; ++j) t.fresh_inputs[j * kDirty + t.fresh] = x[j * size + slot];
    t.fresh_slots[t.fresh++] = slot;
  }
  return true;
}

void build_tree(Tree& t, const float* x, const bool* valid, int64_t n, int64_t size,
                const float* w, int64_t k) {
  t.n = n, t.size = size, t.k = k;
  t.x.assign(x, x + n * size);
  const auto* valid_bytes = reinterpret_cast<const uint8_t*>(valid);
  t.valid.assign(valid_bytes, valid_bytes + size);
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
    if (b - a < 3 * k) {  // leaves of 1.5K to 3K - 1 samples
      if (b > a) t.start.push_back(static_cast<int32_t>(a));
      continue;
    }
    int64_t along = 0;
    float widest = -1;
    for (int64_t j = 0; j < n; ++j) {
      float lo = std::numeric_limits<float>::infinity(), hi = -lo;
      for (int64_t p = a; p < b; ++p) {
        const float v = x[j * size + order[p]];
        lo = std::min(lo, v), hi = std::max(hi, v);
      }
      const float spread = std::fabs(w[j]) * (hi - lo);
      if (spread > widest) widest = spread, along = j;
    }
    const int64_t mid = a + (b - a) / 2;
    const float* xj = x + along * size;
    std::nth_element(order.begin() + a, order.begin() + mid, order.begin() + b,
                     [xj](int32_t u, int32_t v) {
                       return xj[u] < xj[v] || (xj[u] == xj[v] && u < v);
                     });
    todo.push_back({mid, b});  // the lower half first
    todo.push_back({a, mid});
  }
  t.leaves = static_cast<int64_t>(t.start.size());  // 0 (no sample, or a non-finite one): none
  t.start.push_back(static_cast<int32_t>(t.count));
  t.slots = order;
  t.slots.resize(t.count + kLanes, 0);
  t.position.assign(size, -1);
  for (int64_t p = 0; p < t.count; ++p) t.position[order[p]] = static_cast<int32_t>(p);
  t.dirty.clear();
  t.fresh = 0;
  t.inputs.assign(n * t.count + kLanes, 0.0f);  // the last input's padding
  for (int64_t j = 0; j < n; ++j)
    for (int64_t p = 0; p < t.count; ++p) t.inputs[j * t.count + p] = x[j * size + order[p]];
  t.lo.assign(n * t.leaves, 0.0f);
  t.hi.assign(n * t.leaves, 0.0f);
  for (int64_t l = 0; l < t.leaves; ++l)
    for (int64_t j = 0; j < n; ++j) {
      float lo = std::numeric_limits<float>::infinity(), hi = -lo;
      for (int64_t p = t.start[l]; p < t.start[l + 1]; ++p)
        lo = std::min(lo, t.inputs[j * t.count + p]), hi = std::max(hi, t.inputs[j * t.count + p]);
      t.lo[j * t.leaves + l] = lo, t.hi[j * t.leaves + l] = hi;
    }
}

// The keys (their bits) of the eight samples from p of inputs n x stride to the query: key_of's
// operations in the same order, the wrap as selects.
template <int NI>
inline v8i keys8(const float* inputs, int64_t stride, int64_t p, const float* q, const float* w,
                 uint64_t periodic) {
  const v8f zero = v8f{}, pi = zero + static_cast<float>(3.141592653589793),
            two_pi = zero + static_cast<float>(6.283185307179586);
  v8f total = zero;
  for (int j = 0; j < NI; ++j) {
    const v8f d = load8(inputs + j * stride + p) - q[j];
    const v8f wrapped = d >= pi ? d - two_pi : (d < -pi ? d + two_pi : d);
    const v8f t = w[j] * ((periodic >> j & 1) ? wrapped : d);
#if defined(__FMA__)
    total = j == 0 ? t * t : _mm256_fmadd_ps(t, t, total);
#else
    total = j == 0 ? t * t : total + t * t;
#endif
  }
  return reinterpret_cast<v8i>(total);
}

// Every key of a memory (x n x N), eight at a time as the tree's (keys8), the rest one by one.
template <int NI>
void all_keys(const float* x, int64_t size, const float* q, const float* w, uint64_t periodic,
              float* keys) {
  int64_t i = 0;
  for (; i + kLanes <= size; i += kLanes) {
    const v8i bits = keys8<NI>(x, size, i, q, w, periodic);
    std::memcpy(keys + i, &bits, sizeof bits);
  }
  for (; i < size; ++i) keys[i] = key_of(x, size, NI, i, q, w, periodic);
}

// The path without a tree: every key (invalid slots +inf), then smallest_row.
void nearest_all(const float* x, const bool* valid, int64_t size, int64_t n, const float* q,
                 const float* w, uint64_t periodic, int64_t k, int32_t* out,
                 std::vector<float>& keys, std::vector<Candidate<float>>& scratch) {
  keys.resize(size);
  float* const key = keys.data();
  switch (n) {  // the common input counts, their loops unrolled
    case 1: all_keys<1>(x, size, q, w, periodic, key); break;
    case 2: all_keys<2>(x, size, q, w, periodic, key); break;
    case 3: all_keys<3>(x, size, q, w, periodic, key); break;
    case 4: all_keys<4>(x, size, q, w, periodic, key); break;
    case 5: all_keys<5>(x, size, q, w, periodic, key); break;
    case 6: all_keys<6>(x, size, q, w, periodic, key); break;
    case 7: all_keys<7>(x, size, q, w, periodic, key); break;
    case 8: all_keys<8>(x, size, q, w, periodic, key); break;
    default:
      for (int64_t i = 0; i < size; ++i) key[i] = key_of(x, size, n, i, q, w, periodic);
  }
  for (int64_t i = 0; i < size; ++i)
    key[i] = valid[i] ? key[i] : std::numeric_limits<float>::infinity();
  smallest_row(key, size, k, out, scratch);
}

// The pool of a query: the (key, slot) pairs of the samples it has read, in blocks of kLanes
// (the entries past ``m`` are padding).
struct Pool {
  int32_t* keys;
  int32_t* slots;
  int64_t m = 0;

  // Pads the last block with keys above every key (kTop), which no count below counts.
  void pad() {
    for (int64_t i = m; i < whole(m); ++i) keys[i] = kTop;
  }
  // The number of keys at or below t (t < kTop).
  int32_t at_most(int32_t t) const {
    v8i count = {};
    for (int64_t i = 0; i < m; i += kLanes) count -= load8(keys + i) <= t;
    int32_t total = 0;
    for (int l = 0; l < kLanes; ++l) total += count[l];
    return total;
  }
  // The least and the largest key (m >= 1).
  std::pair<int32_t, int32_t> range() const {
    const v8i top = v8i{} + kTop;
    v8i low = top, high = -top;
    const int64_t blocks = m / kLanes * kLanes;
    for (int64_t i = 0; i < blocks; i += kLanes) {
      const v8i key = load8(keys + i);
      low = key < low ? key : low, high = key > high ? key : high;
    }
    int32_t least = lane_min(low), largest = lane_max(high);
    for (int64_t i = blocks; i < m; ++i)
      least = std::min(least, keys[i]), largest = std::max(largest, keys[i]);
    return {least, largest};
  }
  // An upper bound on the K-th smallest key (m >= K, padded), in one pass: the largest of the
  // minima of at least K disjoint groups (lane l of every ceil(K / 8)-th block), which are K
  // distinct entries. Cutting to it before the bisection makes each of its passes shorter.
  int32_t group_bound(int64_t k) const {
    const int64_t groups = (k + kLanes - 1) / kLanes;  // blocks of lanes, at most 8 (K <= 64)
    v8i low[8];
    for (int64_t g = 0; g < groups; ++g) low[g] = v8i{} + kTop;
    for (int64_t i = 0, g = 0; i < m; i += kLanes, g = g + 1 < groups ? g + 1 : 0) {
      const v8i key = load8(keys + i);
      low[g] = key < low[g] ? key : low[g];
    }
    v8i high = low[0];
    for (int64_t g = 1; g < groups; ++g) high = low[g] > high ? low[g] : high;
    return lane_max(high);
  }
  // An upper bound on the K-th smallest key (m >= K) by bisection of [lo, hi] (at most lo - 1
  // is below, at most hi is at least K): the least with K at or below it (``coarse``: once the
  // range is below 2^15, about 0.4% of the key, its upper end).
  int32_t kth(int64_t k, int32_t lo, int32_t hi, bool coarse) const {
    while (lo < hi && !(coarse && int64_t{hi} - lo < (1 << 15))) {
      const int32_t mid = static_cast<int32_t>(lo + ((int64_t{hi} - lo) >> 1));
      if (at_most(mid) >= k) hi = mid;
      else lo = mid + 1;
    }
    return hi;
  }
  // Keeps the entries whose key is at most ``kth``, in order.
  void keep(int32_t kth) {
    int64_t kept = 0;
    for (int64_t i = 0; i < m; i += kLanes) {
      const v8i key = load8(keys + i), slot = load8(slots + i);
      const unsigned in = lanes_of(key <= kth) & first_lanes(m - i);
      store8(keys + kept, compress(key, in));  // kept <= i: these lanes are read already
      store8(slots + kept, compress(slot, in));
      kept += __builtin_popcount(in);
    }
    m = kept;
    pad();
  }
};

// Each leaf's bound, into ``bound`` (whole blocks, the padding +inf): sum_j (|w_j| (gap_j -
// margin_j))^2, shrunk, with gap_j the distance from q_j to the box (round the circle too for an
// angle) and the margins the roundings of the keys' offsets; a bound below 1e-30 counts as 0
// (denormals flush to zero in XLA's threads). It bounds the keys of the box's samples from below.
template <int NI>
void leaf_bounds(const Tree& t, const float* q, const float* w, uint64_t periodic, float* bound) {
  const float eps = std::numeric_limits<float>::epsilon();
  const float two_pi = static_cast<float>(6.283185307179586);
  const int64_t leaves = t.leaves;
  for (int64_t l = 0; l < whole(leaves); ++l) bound[l] = 0.0f;
  for (int j = 0; j < NI; ++j) {
    const float* lo = t.lo.data() + j * leaves;
    const float* hi = t.hi.data() + j * leaves;
    const float qj = q[j], wj = std::fabs(w[j]), scale = 16 * eps * (std::fabs(q[j]) + 16.0f);
    const bool angle = periodic >> j & 1;
    for (int64_t l = 0; l < leaves; ++l) {
      float gap = std::max(0.0f, std::max(lo[l] - qj, qj - hi[l]));
      const float up = std::max(0.0f, std::max(lo[l] + two_pi - qj, qj - (hi[l] + two_pi)));
      const float down = std::max(0.0f, std::max(lo[l] - two_pi - qj, qj - (hi[l] - two_pi)));
      gap = angle ? std::min(gap, std::min(up, down)) : gap;
      const float margin = std::fma(std::max(std::fabs(lo[l]), std::fabs(hi[l])), 16 * eps, scale);
      const float tj = wj * std::max(0.0f, gap - margin);
      bound[l] = std::fma(tj, tj, bound[l]);
    }
  }
  const float shrink = 1.0f - (4 * NI + 16) * eps;
  for (int64_t l = 0; l < leaves; ++l) {
    const float b = bound[l] * shrink;
    bound[l] = b >= 1e-30f ? b : 0.0f;
  }
  for (int64_t l = leaves; l < whole(leaves); ++l)
    bound[l] = std::numeric_limits<float>::infinity();
}

// The first leaf of the least bound (bounds in whole blocks), -1 if none is finite.
inline int64_t nearest_leaf(const float* bound, int64_t leaves) {
  v8f low = load8(bound);
  for (int64_t l = kLanes; l < whole(leaves); l += kLanes) {
    const v8f b = load8(bound + l);
    low = b < low ? b : low;
  }
  float least = low[0];
  for (int l = 1; l < kLanes; ++l) least = std::min(least, low[l]);
  if (!std::isfinite(least)) return -1;
  for (int64_t l = 0;; l += kLanes)
    if (const unsigned at = lanes_of(load8(bound + l) == least)) return l + __builtin_ctz(at);
}

// The slots of the K smallest (key, slot) pairs among m with distinct slots, ascending by key
// and then slot as smallest_row orders candidates, into ``out`` (m >= K, the arrays readable to
// a whole block): the ranks of eight pairs at a time, each counted against all, without a
// branch on the data.
inline void smallest_of(const int32_t* keys, const int32_t* slots, int64_t m, int64_t k,
                        int32_t* out) {
  for (int64_t a = 0; a < m; a += kLanes) {
    const v8i ka = load8(keys + a), sa = load8(slots + a);
    v8i rank = {};
    for (int64_t b = 0; b < m; ++b) {
      const v8i kb = v8i{} + keys[b], sb = v8i{} + slots[b];
      rank -= (kb < ka) | ((kb == ka) & (sb < sa));
    }
    for (int64_t l = 0; l < kLanes && a + l < m; ++l)
      if (rank[l] < k) out[rank[l]] = slots[a + l];
  }
}

// Asks the processor to bring a leaf's samples into the cache (their inputs and slots),
// before they are read: the leaves a query reads are known before it reads them.
inline void fetch_leaf(const Tree& t, int64_t l) {
  const int64_t a = t.start[l], b = t.start[l + 1];
  auto lines = [a, b](const void* base, int64_t bytes) {
    const char* p = static_cast<const char*>(base);
    for (int64_t o = a * bytes; o < b * bytes; o += 64) __builtin_prefetch(p + o);
  };
  for (int64_t j = 0; j < t.n; ++j) lines(t.inputs.data() + j * t.count, sizeof(float));
  lines(t.slots.data(), sizeof(int32_t));
}

// The keys of the tree's eight samples from place p, kTop for those left out.
template <int NI>
inline v8i leaf_keys8(const Tree& t, int64_t p, const float* q, const float* w, uint64_t periodic) {
  const v8i out = load8(t.slots.data() + p) >> 31;  // all ones where the sample is left out
  return keys8<NI>(t.inputs.data(), t.count, p, q, w, periodic) | (out & kTop);
}

// The tree's search for one query; false where it does not apply (then the full search).
template <int NI>
bool nearest_tree(const Tree& t, const float* q, const float* w, uint64_t periodic, int64_t k,
                  int32_t* out) {
  constexpr int64_t kMaxLeaves = 1024, kEarly = 3, kMaxK = 64;
  if (t.leaves < 1 || t.leaves > kMaxLeaves || t.count < k || k > kMaxK) return false;
  for (int j = 0; j < NI; ++j)
    if (!std::isfinite(q[j]) || !std::isfinite(w[j])) return false;
  alignas(32) float bound[kMaxLeaves + kLanes];
  leaf_bounds<NI>(t, q, w, periodic, bound);
  thread_local std::vector<int32_t> pool_keys, pool_slots;
  pool_keys.resize(t.count + kDirty + 2 * kLanes);  // every sample at most once, and a block
  pool_slots.resize(t.count + kDirty + 2 * kLanes);
  Pool pool{pool_keys.data(), pool_slots.data()};
  // The slots changed since the tree was built, directly.
  for (int64_t i = 0; i < t.fresh; i += kLanes) {
    store8(pool.keys + i, keys8<NI>(t.fresh_inputs, kDirty, i, q, w, periodic));
    store8(pool.slots + i, load8(t.fresh_slots + i));
  }
  pool.m = t.fresh;
  // The few leaves of the smallest bounds first, whole (a leaf holds K samples at least): the
  // K-th key among them bounds the K-th key overall, closely.
  int64_t early[kEarly];
  const int64_t n_early = std::min(kEarly, t.leaves);
  for (int64_t e = 0; e < n_early; ++e) {
    early[e] = nearest_leaf(bound, t.leaves);
    if (early[e] < 0) return false;
    bound[early[e]] = std::numeric_limits<float>::infinity();  // visited
    fetch_leaf(t, early[e]);
  }
  for (int64_t e = 0; e < n_early; ++e) {
    const int64_t l = early[e];
    for (int64_t p = t.start[l]; p < t.start[l + 1]; p += kLanes) {
      store8(pool.keys + pool.m, leaf_keys8<NI>(t, p, q, w, periodic));
      store8(pool.slots + pool.m, load8(t.slots.data() + p));
      pool.m += std::min(kLanes, t.start[l + 1] - p);
    }
  }
  if (pool.m < k) return false;  // (a tree built for a smaller K)
  pool.pad();
  pool.keep(pool.group_bound(k));  // (keeps these samples' K smallest)
  const auto [lo, hi] = pool.range();
  const int32_t kth = pool.kth(k, lo, hi, true);  // within 0.4% above these samples' K-th key
  float kth_value;
  std::memcpy(&kth_value, &kth, sizeof kth_value);
  if (!std::isfinite(kth_value)) return false;  // (fewer than K samples in them: left out)
  pool.keep(kth);
  // Then every other leaf whose box lies within that bound: its samples at or below it.
  int32_t near[kMaxLeaves];
  int64_t n_near = 0;
  for (int64_t l0 = 0; l0 < t.leaves; l0 += kLanes) {
    unsigned in = lanes_of(load8(bound + l0) <= kth_value);
    while (in) {
      near[n_near++] = static_cast<int32_t>(l0 + __builtin_ctz(in));
      in &= in - 1;
    }
  }
  for (int64_t i = 0; i < n_near; ++i) fetch_leaf(t, near[i]);
  for (int64_t i = 0; i < n_near; ++i) {
    const int64_t l = near[i];
    for (int64_t p = t.start[l]; p < t.start[l + 1]; p += kLanes) {
      const v8i key = leaf_keys8<NI>(t, p, q, w, periodic);
      const unsigned in = lanes_of(key <= kth) & first_lanes(t.start[l + 1] - p);
      store8(pool.keys + pool.m, compress(key, in));
      store8(pool.slots + pool.m, compress(load8(t.slots.data() + p), in));
      pool.m += __builtin_popcount(in);
    }
  }
  pool.pad();
  if (pool.m > k + 8) {  // the K-th key, closely, then exactly where many are close to it
    const int32_t near_kth = pool.kth(k, pool.range().first, kth, true);
    pool.keep(near_kth);
    if (pool.m > k + 8) pool.keep(pool.kth(k, pool.range().first, near_kth, false));
  }
  // The K samples of the smallest (key, slot) among them (K and any tied at the K-th key).
  if (pool.m > 2 * kMaxK) return false;  // a tie of many: the full search
  smallest_of(pool.keys, pool.slots, pool.m, k, out);
  return true;
}

constexpr int64_t kTrees = 64;  // memories per thread: the micro-batches' runs, and more

// The tree's search with the input count fixed at compile time (its loops unrolled); false where
// there is no tree or it does not serve (then nearest_all).
bool search_tree(const Tree* tree, int64_t n, const float* q, const float* w, uint64_t periodic,
                 int64_t k, int32_t* out) {
  if (!tree) return false;
  switch (n) {
    case 1: return nearest_tree<1>(*tree, q, w, periodic, k, out);
    case 2: return nearest_tree<2>(*tree, q, w, periodic, k, out);
    case 3: return nearest_tree<3>(*tree, q, w, periodic, k, out);
    case 4: return nearest_tree<4>(*tree, q, w, periodic, k, out);
    case 5: return nearest_tree<5>(*tree, q, w, periodic, k, out);
    case 6: return nearest_tree<6>(*tree, q, w, periodic, k, out);
    case 7: return nearest_tree<7>(*tree, q, w, periodic, k, out);
    case 8: return nearest_tree<8>(*tree, q, w, periodic, k, out);
    default: return false;
  }
}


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

// The trees of this thread, by position in a call's batch of memories.
std::vector<Tree>& trees_here() {
  thread_local std::vector<Tree> trees(kTrees);  // devices call from their own threads
  return trees;
}

// Versions of trees, unique in the process: a token names one tree in one state.
std::atomic<uint64_t> next_version{1};

// The tree of position rx made to match the memory (patched or built again); a new version.
Tree& checked_tree(int64_t rx, const float* x, const bool* valid, int64_t n, int64_t size,
                   const float* w, int64_t k) {
  Tree& t = trees_here()[rx];
  if (!update_dirty(t, x, valid, n, size, k)) build_tree(t, x, valid, n, size, w, k);
  t.version = next_version.fetch_add(1);
  return t;
}

inline bool tree_serves(int64_t rx, int64_t rv, int64_t n, int64_t k) {
  return rx < kTrees && rv == rx && k <= 64 && n <= 8;
}

inline uint64_t token_of(const int32_t* t) {
  return static_cast<uint64_t>(static_cast<uint32_t>(t[0])) << 32 | static_cast<uint32_t>(t[1]);
}

// vgbp_prepare_f32(x, valid, w) -> token: checks (or builds) the tree of each memory of the batch
// once, for the many searches that follow before it changes (the planner's 20 calls a step).
// The token is the tree's version; a search given it skips the check as long as the tree is
// still in that version (``nearest``). Token 0 is never issued.
ffi::Error prepare(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::PRED> valid, ffi::Buffer<ffi::F32> w,
                   ffi::ResultBuffer<ffi::S32> out, int64_t k) {
  const auto od = out->dimensions(), xd = x.dimensions();
  if (od.size() < 1 || od.back() != 2 || xd.size() != od.size() + 1)
    return ffi::Error::InvalidArgument("prepare: x needs rank >= 2, the token (..., 2)");
  const int64_t n = xd[xd.size() - 2], size = xd.back();
  const std::vector<int64_t> lead(od.begin(), od.end() - 1);
  const Batch bx = batch_of(xd, 2, lead), bv = batch_of(valid.dimensions(), 1, lead),
              bw = batch_of(w.dimensions(), 1, lead);
  if (!(bx.ok && bv.ok && bw.ok) || n < 1 || n > 64 || k < 1 || k > size ||
      size > std::numeric_limits<int32_t>::max() - 16 || valid.dimensions().back() != size ||
      w.dimensions().back() != n)
    return ffi::Error::InvalidArgument("prepare: inconsistent shapes");
  int64_t rows = 1;
  for (int64_t d : lead) rows *= d;
  std::vector<int64_t> index(lead.size(), 0);
  for (int64_t r = 0; r < rows; ++r, next_index(index, lead)) {
    const int64_t rx = row_of(bx, index), rv = row_of(bv, index);
    uint64_t version = 0;
    if (tree_serves(rx, rv, n, k)) {
      const float* wr = w.typed_data() + row_of(bw, index) * n;
      version = checked_tree(rx, x.typed_data() + rx * n * size, valid.typed_data() + rv * size, n,
                             size, wr, k).version;
    }
    out->typed_data()[2 * r] = static_cast<int32_t>(version >> 32);
    out->typed_data()[2 * r + 1] = static_cast<int32_t>(version & 0xffffffffu);
  }
  return ffi::Error::Success();
}

ffi::Error nearest(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::PRED> valid, ffi::Buffer<ffi::F32> w,
                   ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::S32> token,
                   ffi::ResultBuffer<ffi::S32> out, int64_t periodic) {
  const auto od = out->dimensions(), xd = x.dimensions();
  if (od.size() < 1 || xd.size() != od.size() + 1)
    return ffi::Error::InvalidArgument("nearest: x needs rank >= 2, the result one less");
  const int64_t k = od.back(), n = xd[xd.size() - 2], size = xd.back();
  const std::vector<int64_t> lead(od.begin(), od.end() - 1);
  const Batch bx = batch_of(xd, 2, lead), bv = batch_of(valid.dimensions(), 1, lead),
              bw = batch_of(w.dimensions(), 1, lead), bq = batch_of(q.dimensions(), 1, lead),
              bt = batch_of(token.dimensions(), 1, lead);
  if (!(bx.ok && bv.ok && bw.ok && bq.ok && bt.ok) || n < 1 || n > 64 || k < 1 || k > size ||
      size > std::numeric_limits<int32_t>::max() - 16 || valid.dimensions().back() != size ||
      w.dimensions().back() != n || q.dimensions().back() != n || token.dimensions().back() != 2)
    return ffi::Error::InvalidArgument("nearest: inconsistent shapes");
  int64_t rows = 1;
  for (int64_t d : lead) rows *= d;
  thread_local std::vector<float> keys;
  thread_local std::vector<Candidate<float>> scratch;
  std::vector<Tree>& trees = trees_here();
  std::vector<char> checked(kTrees, 0);  // the memories (by row) whose tree this call checked
  std::vector<int64_t> index(lead.size(), 0);
  for (int64_t r = 0; r < rows; ++r, next_index(index, lead)) {
    const int64_t rx = row_of(bx, index), rv = row_of(bv, index);
    const float* xr = x.typed_data() + rx * n * size;
    const bool* vr = valid.typed_data() + rv * size;
    const float* wr = w.typed_data() + row_of(bw, index) * n;
    const float* qr = q.typed_data() + row_of(bq, index) * n;
    int32_t* o = out->typed_data() + r * k;
    const auto ps = static_cast<uint64_t>(periodic);
    Tree* tree = nullptr;  // this position's tree, if it can serve
    if (tree_serves(rx, rv, n, k)) {
      // The tree as ``prepare`` left it for this memory (the token names its version), or this
      // position's memory of the last calls, checked once a call.
      const int32_t* issued = token.typed_data() + 2 * row_of(bt, index);
      const bool prepared = trees[rx].version == token_of(issued);
      if (!prepared && !checked[rx]) checked_tree(rx, xr, vr, n, size, wr, k);
      checked[rx] = 1;
      tree = &trees[rx];
    }
    if (!search_tree(tree, n, qr, wr, ps, k, o))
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
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>()
                                  .Attr<int64_t>("periodic"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(vgbp_prepare_f32, prepare,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>()
                                  .Attr<int64_t>("k"));

