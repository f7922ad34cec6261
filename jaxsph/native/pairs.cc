// jaxsph's native pair kernels: XLA FFI handlers for the CPU (see __init__.py).
//
// Two passes over the real pairs of a neighbour list, each particle a row, as the
// jax.numpy passes of jaxsph.physics.density and jaxsph.physics.forces compute them
// (the same formulas; the sums in another order, so equal to round-off):
//
//   jaxsph_density: the adaptive-h Newton solve from the own-h sums
//       rho_a = sum_b m_b W(r_ab, h_a) and d rho_a / d h_a (self term included), then the
//       sums at the solved h and the relative residual.
//   jaxsph_forces: the grad-h pressure terms (Physics.formulation "gradh"), the Monaghan
//       viscosity (alpha, beta) and the compression work: dv/dt, de/dt and each row's
//       max |mu_ab| inside the support.
//
// and the list's build and its rebuild test:
//
//   jaxsph_list_rows: each particle's listed neighbours (within max(R_a, R_b)) among the
//       particles of its 3^dim cells in jax-md's cell list, in the jax.numpy build's order
//       (jaxsph.neighbors).
//   jaxsph_moved: NeighborSearch.needs_rebuild's decision.
//
// Rows are split over the CPUs this process may run on (parallel_rows). A row reads its
// neighbours' fields by index: idx [n, K] with n on padded slots, and for the rows whose
// neighbours continue past K the further ones in extra [M, K2], found through xrow [n]
// (-1: none).
#include <sched.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <memory>
#include <mutex>
#include <new>
#include <string>
#include <type_traits>
#include <utility>

#if defined(__AVX2__)
#include <immintrin.h>
#endif
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

enum KernelId { kM4 = 0, kM6 = 1, kWendlandC2 = 2 };

template <typename T, int D>
inline T ipow(T x) {
  T out = T(1);
  for (int i = 0; i < D; ++i) out *= x;
  return out;
}

template <typename V>
struct FD {
  V f, df;
};

// max(x, 0) for a scalar or a vector (GCC's vector extensions) of scalars S.
template <typename S, typename V>
inline V clip0(V x) {
  const V zero = x * S(0) - x * S(0);  // zero, of x's type (NaN where x is)
  return x > S(0) ? x : zero;
}

// f(q) and f'(q) of the kernel's shape function (jaxsph.kernels), branch-free so that the
// density's loop runs on whole vectors; zero at and beyond the support. S is the scalar
// type, V either S or a vector of S.
template <int KID, int D, typename S, typename V = S>
inline FD<V> shape(V q) {
  if constexpr (KID == kM4) {
    const V t = clip0<S>(S(2) - q);
    const V inner_f = S(1) - S(1.5) * q * q + S(0.75) * q * q * q;
    const V inner_df = S(-3) * q + S(2.25) * q * q;
    const V outer_f = S(0.25) * t * t * t;
    const V outer_df = S(-0.75) * t * t;
    return {q < S(1) ? inner_f : outer_f, q < S(1) ? inner_df : outer_df};
  } else if constexpr (KID == kM6) {
    const V a = clip0<S>(S(3) - q), b = clip0<S>(S(2) - q), c = clip0<S>(S(1) - q);
    const V a2 = a * a, b2 = b * b, c2 = c * c;
    return {a2 * a2 * a - S(6) * b2 * b2 * b + S(15) * c2 * c2 * c,
            S(-5) * a2 * a2 + S(30) * b2 * b2 - S(75) * c2 * c2};
  } else {
    const V s = clip0<S>(S(1) - S(0.5) * q);
    if constexpr (D == 1) return {s * s * s * (S(1) + S(1.5) * q), S(-3) * q * s * s};
    else return {s * s * s * s * (S(1) + S(2) * q), S(-5) * q * s * s * s};
  }
}

// f'(q)/q, finite at q = 0; inv_q is 1/q where q > 0 (anything where q == 0).
template <int KID, int D, typename T>
inline T df_over_q(T q, T inv_q) {
  if constexpr (KID == kM4) {
    T t = clip0<T>(T(2) - q);
    return q < T(1) ? T(-3) + T(2.25) * q : T(-0.75) * t * t * inv_q;
  } else if constexpr (KID == kM6) {
    return q < T(1) ? T(-120) + T(120) * q * q - T(50) * q * q * q
                    : shape<KID, D, T>(q).df * inv_q;
  } else {
    T s = clip0<T>(T(1) - T(0.5) * q);
    if constexpr (D == 1) return T(-3) * s * s;
    else return T(-5) * s * s * s;
  }
}

// r_a - r_b, minimum image on periodic axes, taken from the lower index to the higher one
// and negated for the other order, so that d_ba == -d_ab bit for bit (as jaxsph.pairs).
template <typename T, int D>
struct Geometry {
  T box[3];
  T inv_box[3];
  int periodic[3];

  inline void displacement(const T* xa, const T* xb, bool a_lower, T* d) const {
    const T* lo = a_lower ? xa : xb;
    const T* hi = a_lower ? xb : xa;
    for (int k = 0; k < D; ++k) {
      T v = lo[k] - hi[k];
      // the wrap changes nothing (floor gives 0) where |v| < L/2: most pairs skip it
      if (periodic[k] && std::fabs(v) >= T(0.5) * box[k])
        v -= box[k] * std::floor(v * inv_box[k] + T(0.5));
      d[k] = a_lower ? v : -v;
    }
  }
};

int allowed_cpus() {
  const char* env = std::getenv("JAXSPH_NATIVE_THREADS");
  if (env != nullptr && std::atoi(env) > 0) return std::atoi(env);
  cpu_set_t set;
  if (sched_getaffinity(0, sizeof(set), &set) == 0) return std::max(1, CPU_COUNT(&set));
  return std::max(1u, std::thread::hardware_concurrency());
}

// Calls body(lo, hi) on contiguous blocks covering [0, n) once, each of at least `grain`
// items where there are enough. Blocks are taken in turn by whichever worker is free, so
// that one slowed by another process does not hold the others up. The workers are the
// calling thread and tasks on XLA's own intra-op threads (`pool`, where XLA gives one):
// threads of our own beside them ran the passes 15-25 % slower inside a larger program on
// 2 CPUs, XLA's idle threads spinning for work. Results do not depend on the workers: each
// row is summed by one of them.
template <typename F>
void parallel_rows(ffi::ThreadPool* pool, int64_t n, F&& body, int64_t grain = 256) {
  const int64_t pool_threads = pool != nullptr ? pool->num_threads() : 0;
  int threads = static_cast<int>(
      std::min<int64_t>(allowed_cpus(), std::max<int64_t>(1, n / grain)));
  if (pool_threads > 0) threads = static_cast<int>(std::min<int64_t>(threads, pool_threads + 1));
  if (threads <= 1) {
    body(int64_t(0), n);
    return;
  }
  struct Shared {
    std::atomic<int64_t> next{0};
    std::atomic<int> running{0};
    int64_t n, block;
  };
  auto shared = std::make_shared<Shared>();
  shared->n = n;
  shared->block = std::max<int64_t>(grain, n / (int64_t(threads) * 16));
  // A task that starts after the last block was taken calls nothing: `body` may be gone.
  auto work = [shared, &body] {
    shared->running.fetch_add(1);
    for (int64_t lo; (lo = shared->next.fetch_add(shared->block)) < shared->n;)
      body(lo, std::min(shared->n, lo + shared->block));
    shared->running.fetch_sub(1);
  };
  std::vector<std::thread> own;
  for (int t = 1; t < threads; ++t) {
    if (pool_threads > 0) pool->Schedule([work] { work(); });
    else own.emplace_back(work);
  }
  for (int64_t lo; (lo = shared->next.fetch_add(shared->block)) < n;)
    body(lo, std::min(n, lo + shared->block));
  for (auto& th : own) th.join();
  while (shared->running.load() > 0) std::this_thread::yield();
}

struct Lists {
  const int32_t* idx;
  int64_t K;
  const int32_t* xrow;
  const int32_t* extra;
  int64_t K2;
  int64_t n;

  // The slots of a row up to its last listed neighbour (the list keeps a row's neighbours
  // first; a padded slot before the last one is still skipped, by its mask).
  static inline int64_t used(const int32_t* row, int64_t width, int64_t n) {
    int64_t cnt = width;
    while (cnt > 0 && row[cnt - 1] >= n) --cnt;
    return cnt;
  }

  // Asks for row a's slots to be brought into the cache ahead of their use: a row is read
  // from its end first (used), which the CPU's own prefetching does not foresee. (GCC 12
  // drops a loop of __builtin_prefetch as dead code, hence the asm.)
  inline void prefetch(int64_t a) const {
    if (a >= n) return;
    const int32_t* row = idx + a * K;
    for (int64_t s = 0; s < K; s += 64 / sizeof(int32_t)) touch(row + s);
    touch(row + K - 1);
  }
  static inline void touch(const int32_t* p) {
#if defined(__x86_64__)
    asm volatile("prefetcht0 %0" : : "m"(*p));
#else
    __builtin_prefetch(p);
#endif
  }

  // Calls fn(slots, count, width) for each segment of row a's slots: its K, then its
  // further ones (K2); count slots up to the last listed one, of width readable (the slots
  // past count are padding, n).
  template <typename F>
  inline void segments(int64_t a, F&& fn) const {
    const int32_t* row = idx + a * K;
    fn(row, used(row, K, n), K);
    int32_t xr = xrow[a];
    if (xr >= 0) {
      const int32_t* more = extra + int64_t(xr) * K2;
      fn(more, used(more, K2, n), K2);
    }
  }
};

// One vector of 32 bytes (AVX2 where the CPU has it): 4 doubles or 8 floats. Rows are
// padded to a multiple of kPad pairs, a whole number of vectors of either.
constexpr int kPad = 8;
typedef double v4d __attribute__((vector_size(32)));
typedef float v8f __attribute__((vector_size(32)));
template <typename T>
struct Lanes;
template <>
struct Lanes<double> {
  using type = v4d;
  static constexpr int count = 4;
};
template <>
struct Lanes<float> {
  using type = v8f;
  static constexpr int count = 8;
};

// Whether any lane of a comparison's mask is set (one instruction with AVX2).
template <typename M>
inline bool any_lane(M m) {
#if defined(__AVX2__)
  if constexpr (sizeof(M) == 32) return !_mm256_testz_si256((__m256i)m, (__m256i)m);
#endif
  bool any = false;
  for (size_t l = 0; l < sizeof(M) / sizeof(m[0]); ++l) any |= m[l] != 0;
  return any;
}

// The set lanes of a comparison's mask as bits (lane l: bit l).
template <typename M>
inline unsigned lane_bits(M m) {
#if defined(__AVX2__)
  if constexpr (sizeof(M) == 32 && sizeof(m[0]) == 8)
    return static_cast<unsigned>(_mm256_movemask_pd((__m256d)m));
  if constexpr (sizeof(M) == 32 && sizeof(m[0]) == 4)
    return static_cast<unsigned>(_mm256_movemask_ps((__m256)m));
#endif
  unsigned bits = 0;
  for (size_t l = 0; l < sizeof(M) / sizeof(m[0]); ++l) bits |= unsigned(m[l] != 0) << l;
  return bits;
}

// Four consecutive fields f..f+3 of the records rb[0..W-1] as four vectors, out[j][l] =
// rb[l][f + j]: one load of the four a record, then a transpose in registers (with AVX2),
// against four loads and the inserts to build each vector lane by lane.
template <typename T>
inline void gather4(const T* const* rb, int f, typename Lanes<T>::type out[4]) {
  using V = typename Lanes<T>::type;
#if defined(__AVX2__)
  if constexpr (sizeof(T) == 8) {
    const __m256d r0 = _mm256_loadu_pd(reinterpret_cast<const double*>(rb[0] + f));
    const __m256d r1 = _mm256_loadu_pd(reinterpret_cast<const double*>(rb[1] + f));
    const __m256d r2 = _mm256_loadu_pd(reinterpret_cast<const double*>(rb[2] + f));
    const __m256d r3 = _mm256_loadu_pd(reinterpret_cast<const double*>(rb[3] + f));
    const __m256d t0 = _mm256_unpacklo_pd(r0, r1), t1 = _mm256_unpackhi_pd(r0, r1);
    const __m256d t2 = _mm256_unpacklo_pd(r2, r3), t3 = _mm256_unpackhi_pd(r2, r3);
    out[0] = (V)_mm256_permute2f128_pd(t0, t2, 0x20);
    out[1] = (V)_mm256_permute2f128_pd(t1, t3, 0x20);
    out[2] = (V)_mm256_permute2f128_pd(t0, t2, 0x31);
    out[3] = (V)_mm256_permute2f128_pd(t1, t3, 0x31);
    return;
  } else {
    __m256 t[4];
    for (int l = 0; l < 4; ++l) {
      const __m128 lo = _mm_loadu_ps(reinterpret_cast<const float*>(rb[l] + f));
      const __m128 hi = _mm_loadu_ps(reinterpret_cast<const float*>(rb[l + 4] + f));
      t[l] = _mm256_insertf128_ps(_mm256_castps128_ps256(lo), hi, 1);
    }
    const __m256 u0 = _mm256_unpacklo_ps(t[0], t[1]), u1 = _mm256_unpackhi_ps(t[0], t[1]);
    const __m256 u2 = _mm256_unpacklo_ps(t[2], t[3]), u3 = _mm256_unpackhi_ps(t[2], t[3]);
    out[0] = (V)_mm256_shuffle_ps(u0, u2, 0x44);
    out[1] = (V)_mm256_shuffle_ps(u0, u2, 0xEE);
    out[2] = (V)_mm256_shuffle_ps(u1, u3, 0x44);
    out[3] = (V)_mm256_shuffle_ps(u1, u3, 0xEE);
    return;
  }
#endif
  for (int j = 0; j < 4; ++j)
    for (int l = 0; l < Lanes<T>::count; ++l) out[j][l] = rb[l][f + j];
}

// Scratch memory kept between calls. A pass's records (33 MB at 64^3 in f64) were fresh
// pages at every call otherwise, which the kernel zeroes as they are first touched. Holds
// at most kKeep blocks (the largest) once they are given back.
class ScratchPool {
 public:
  void* take(size_t bytes) {
    {
      std::lock_guard<std::mutex> lock(mu_);
      size_t best = free_.size();
      for (size_t i = 0; i < free_.size(); ++i)
        if (free_[i].second >= bytes &&
            (best == free_.size() || free_[i].second < free_[best].second))
          best = i;
      if (best < free_.size()) {
        void* p = free_[best].first;
        sizes_.push_back(free_[best]);
        free_.erase(free_.begin() + static_cast<std::ptrdiff_t>(best));
        return p;
      }
    }
    void* p = std::aligned_alloc(64, bytes);
    if (p == nullptr) throw std::bad_alloc();
    std::lock_guard<std::mutex> lock(mu_);
    sizes_.emplace_back(p, bytes);
    return p;
  }
  void give(void* p) {
    std::lock_guard<std::mutex> lock(mu_);
    for (size_t i = 0; i < sizes_.size(); ++i) {
      if (sizes_[i].first != p) continue;
      free_.push_back(sizes_[i]);
      sizes_.erase(sizes_.begin() + static_cast<std::ptrdiff_t>(i));
      break;
    }
    while (free_.size() > kKeep) {  // the smallest goes
      size_t small = 0;
      for (size_t i = 1; i < free_.size(); ++i)
        if (free_[i].second < free_[small].second) small = i;
      std::free(free_[small].first);
      free_.erase(free_.begin() + static_cast<std::ptrdiff_t>(small));
    }
  }

 private:
  static constexpr size_t kKeep = 2;
  std::mutex mu_;
  std::vector<std::pair<void*, size_t>> free_;   // given back, ready for reuse
  std::vector<std::pair<void*, size_t>> sizes_;  // taken: each block's size
};

ScratchPool& scratch() {
  static ScratchPool* pool = new ScratchPool();  // never destroyed: no order at exit
  return *pool;
}

// Storage of records, aligned to a cache line so that no record's group of four fields
// (gather4) straddles two lines; taken from the scratch pool.
template <typename T>
struct Records {
  T* data = nullptr;
  explicit Records(size_t count) {
    const size_t bytes = std::max<size_t>((count * sizeof(T) + 63) / 64 * 64, 64);
    data = static_cast<T*>(scratch().take(bytes));
  }
  ~Records() { scratch().give(data); }
  Records(const Records&) = delete;
  Records& operator=(const Records&) = delete;
};

// floor of each lane (one instruction with AVX2's instruction set).
template <typename T>
inline typename Lanes<T>::type floor_lanes(typename Lanes<T>::type v) {
#if defined(__AVX2__)
  if constexpr (sizeof(T) == 8) return (typename Lanes<T>::type)_mm256_floor_pd((__m256d)v);
  else return (typename Lanes<T>::type)_mm256_floor_ps((__m256)v);
#else
  for (int l = 0; l < Lanes<T>::count; ++l) v[l] = std::floor(v[l]);
  return v;
#endif
}

// The minimum image of W separations on axis k: unchanged where |v| < L/2, and on an axis
// that is not periodic.
template <typename T, int D>
inline typename Lanes<T>::type wrap_lanes(const Geometry<T, D>& geo, int k,
                                          typename Lanes<T>::type v) {
  if (!geo.periodic[k]) return v;
  return v - geo.box[k] * floor_lanes<T>(v * geo.inv_box[k] + T(0.5));
}

template <typename T>
inline T lane_sum(typename Lanes<T>::type v) {
  T out = T(0);
  for (int l = 0; l < Lanes<T>::count; ++l) out += v[l];
  return out;
}

// (sum m f(q), sum m (d f(q) + q f'(q))) over cnt pairs (a multiple of kPad), q = r / h,
// one vector at a time (GCC's vector extensions). For M4 each of f and d f + q f' is one
// polynomial on either side of q = 1, in Horner's form (equal to shape's to round-off):
// 14 multiplies a vector where shape's took 20, and the loop is bound by them (a second
// set of sums, to break the chain, gained nothing). 32^3 box, positions off the lattice:
// the h solve 1.06x faster in f32, 1.11x in f64 (medians of 15, alternating in one process).
template <int KID, int D, typename T>
inline void own_sums(const T* __restrict r, const T* __restrict m, int64_t cnt, T ih, T& sw_out,
                     T& sdh_out) {
  using V = typename Lanes<T>::type;
  V sw = {}, sdh = {};
  for (int64_t s = 0; s < cnt; s += Lanes<T>::count) {
    V rv, mv;
    std::memcpy(&rv, r + s, sizeof(V));
    std::memcpy(&mv, m + s, sizeof(V));
    const V q = rv * ih;
    if constexpr (KID == kM4) {
      // f and D f + q f' each as one polynomial (Horner) on either side of q = 1
      const V q2 = q * q;
      const V t = clip0<T>(T(2) - q);
      const V qt = T(0.25) * (t * t);
      const V fi = q2 * (T(0.75) * q - T(1.5)) + T(1);
      const V gi = q2 * (T(0.75 * D + 2.25) * q - T(1.5 * D + 3)) + T(D);
      const V fo = qt * t;
      const V go = qt * (T(D) * t - T(3) * q);
      const auto inner = q < T(1);
      sw += mv * (inner ? fi : fo);
      sdh += mv * (inner ? gi : go);
    } else {
      const FD<V> k = shape<KID, D, T, V>(q);
      sw += mv * k.f;
      sdh += mv * (T(D) * k.f + q * k.df);
    }
  }
  sw_out = lane_sum<T>(sw);
  sdh_out = lane_sum<T>(sdh);
}

// Byte shuffles that move the 32-bit lanes set in a 4-bit mask to the front, in lane
// order (one per mask; 0x80 bytes give zero).
alignas(16) const std::array<std::array<uint8_t, 16>, 16> kCompress = [] {
  std::array<std::array<uint8_t, 16>, 16> t{};
  for (int bits = 0; bits < 16; ++bits) {
    int o = 0;
    for (int l = 0; l < 4; ++l) {
      if (!((bits >> l) & 1)) continue;
      for (int byte = 0; byte < 4; ++byte) t[bits][4 * o + byte] = uint8_t(4 * l + byte);
      ++o;
    }
    for (; o < 4; ++o)
      for (int byte = 0; byte < 4; ++byte) t[bits][4 * o + byte] = 0x80;
  }
  return t;
}();

// The lane orders that move the lanes set in an 8-bit mask to the front, in lane order
// (one per mask, 8 KB: the 8-lane keep_lanes's permutations).
alignas(32) const std::array<std::array<int32_t, 8>, 256> kCompress8 = [] {
  std::array<std::array<int32_t, 8>, 256> t{};
  for (int bits = 0; bits < 256; ++bits) {
    int o = 0;
    for (int l = 0; l < 8; ++l)
      if ((bits >> l) & 1) t[bits][o++] = l;
    for (; o < 8; ++o) t[bits][o] = 0;
  }
  return t;
}();

// Stores the values ids[l] of the lanes l set in `bits` at out in lane order (out has
// room for W past them) and returns how many. Eight lanes go with one permutation (AVX2),
// four with one byte shuffle: the 8 lanes of f32 in one, where they went as two sets of 4,
// made the 32^3 force pass 1.10x faster in f32 (the results bit for bit the same).
template <int W>
inline int64_t keep_lanes(const int32_t* ids, unsigned bits, int32_t* out) {
#if defined(__AVX2__)
  if constexpr (W == 8) {
    const __m256i v = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(ids));
    const __m256i ctl =
        _mm256_load_si256(reinterpret_cast<const __m256i*>(kCompress8[bits & 255u].data()));
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(out), _mm256_permutevar8x32_epi32(v, ctl));
    return __builtin_popcount(bits & 255u);
  }
#endif
  int64_t cnt = 0;
  for (int q = 0; q < W; q += 4, bits >>= 4) {
#if defined(__AVX2__)
    const __m128i v = _mm_loadu_si128(reinterpret_cast<const __m128i*>(ids + q));
    const unsigned keep = bits & 15u;
    const __m128i ctl =
        _mm_load_si128(reinterpret_cast<const __m128i*>(kCompress[keep].data()));
    _mm_storeu_si128(reinterpret_cast<__m128i*>(out + cnt), _mm_shuffle_epi8(v, ctl));
    cnt += __builtin_popcount(keep);
#else
    for (int l = 0; l < 4; ++l) {
      out[cnt] = ids[q + l];
      cnt += (bits >> l) & 1u;
    }
#endif
  }
  return cnt;
}

// For the W slots ids[0..W-1]: the byte offsets of their records, min(ids[l], n) * BYTES,
// in off[l], and the lanes below n as bits. With AVX2 one compare and a shift or two for
// them all (where lane by lane the compare took four instructions each). A record's offset
// made once in a vector, where each lane's address was made from its index (three
// instructions a lane, with 8 lanes in f32): the 32^3 force pass 1.03x faster again in
// f32 (with keep_lanes's 8 lanes, 1.135x), the h solve 1.025x; f64 the same (1.00). The
// offsets stay below 2^31 (max_rows).
template <int W, int BYTES>
inline unsigned clamp_offsets(const int32_t* ids, int32_t n, int32_t* off) {
  constexpr int P2 = (BYTES & (BYTES - 1)) == 0 ? BYTES : BYTES / 3;
  static_assert((P2 & (P2 - 1)) == 0 && (P2 == BYTES || 3 * P2 == BYTES),
                "BYTES: a power of two, or three times one");
  constexpr int SH = __builtin_ctz(P2);
#if defined(__AVX2__)
  if constexpr (W == 8) {
    const __m256i v = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(ids));
    const __m256i top = _mm256_set1_epi32(n);
    const __m256i c = _mm256_min_epi32(v, top);
    __m256i o = _mm256_slli_epi32(c, SH);
    if constexpr (P2 != BYTES) o = _mm256_add_epi32(o, _mm256_slli_epi32(c, SH + 1));
    _mm256_store_si256(reinterpret_cast<__m256i*>(off), o);
    return static_cast<unsigned>(
        _mm256_movemask_ps(_mm256_castsi256_ps(_mm256_cmpgt_epi32(top, v))));
  } else if constexpr (W == 4) {
    const __m128i v = _mm_loadu_si128(reinterpret_cast<const __m128i*>(ids));
    const __m128i top = _mm_set1_epi32(n);
    const __m128i c = _mm_min_epi32(v, top);
    __m128i o = _mm_slli_epi32(c, SH);
    if constexpr (P2 != BYTES) o = _mm_add_epi32(o, _mm_slli_epi32(c, SH + 1));
    _mm_store_si128(reinterpret_cast<__m128i*>(off), o);
    return static_cast<unsigned>(_mm_movemask_ps(_mm_castsi128_ps(_mm_cmpgt_epi32(top, v))));
  }
#endif
  unsigned bits = 0;
  for (int l = 0; l < W; ++l) {
    off[l] = std::min(ids[l], n) * BYTES;
    bits |= unsigned(ids[l] < n) << l;
  }
  return bits;
}

// The lanes set in `bits` (lane l: bit l) as a comparison's mask of T's width.
template <typename T>
inline auto lanes_of(unsigned bits) {
  using V = typename Lanes<T>::type;
  using I = std::conditional_t<sizeof(T) == 8, int64_t, int32_t>;
  typedef I VI __attribute__((vector_size(sizeof(V))));
  VI bit;
  for (int l = 0; l < Lanes<T>::count; ++l) bit[l] = I(1) << l;
  return (bit & I(bits)) != 0;
}

// The lanes l where a < ids[l], of ids[0..W-1], as a comparison's mask of T's width.
template <typename T>
inline auto lower_lanes(const int32_t* ids, int32_t a) {
  using V = typename Lanes<T>::type;
  using I = std::conditional_t<sizeof(T) == 8, int64_t, int32_t>;
  typedef I VI __attribute__((vector_size(sizeof(V))));
  VI b;
  for (int l = 0; l < Lanes<T>::count; ++l) b[l] = ids[l];
  return I(a) < b;
}

// The lanes l of ids[0..W-1] equal to `self`, as bits.
template <int W>
inline unsigned same_lanes(const int32_t* ids, int32_t self) {
  unsigned bits = 0;
  for (int q = 0; q < W; q += 4) {
#if defined(__AVX2__)
    const __m128i v = _mm_loadu_si128(reinterpret_cast<const __m128i*>(ids + q));
    bits |= static_cast<unsigned>(_mm_movemask_ps(
                _mm_castsi128_ps(_mm_cmpeq_epi32(v, _mm_set1_epi32(self)))))
            << q;
#else
    for (int l = 0; l < 4; ++l) bits |= unsigned(ids[q + l] == self) << (q + l);
#endif
  }
  return bits;
}

// The h solve of jaxsph.physics.density for rows [lo, hi): per row, the listed pairs'
// distances and masses once, then `iterations` Newton steps of
// g(h) = rho(h) - m (eta / h)^d, each limited to a factor of 2, and the sums at the result.
// (Splitting the pairs as they are read into those inside 1.05 times the support and the
// rest, so that the sums near the first h skip the rest, was tried on the 32^3 box: the
// sums took a quarter less, the split cost more than that. Tried again with the records
// read four fields at a time and the split by shuffles (kept lanes stored together), at
// 1.02 times the support (a third of the pairs out): the pass 5 % slower in f64, 12 % in
// f32.)
template <int KID, int D, typename T>
void density_rows(const Lists& L, const Geometry<T, D>& geo, const T* x, const T* m,
                  const T* xm, const T* h0, T sigma, T eta, int iterations, T* h_out,
                  T* rho_out, T* drho_out, T* rel_out, int64_t lo, int64_t hi) {
  using V = typename Lanes<T>::type;
  constexpr int W = Lanes<T>::count;
  std::vector<T> rs, ms;
  const T f0 = shape<KID, D, T>(T(0)).f;
  const char* const xm_base = reinterpret_cast<const char*>(xm);
  for (int64_t a = lo; a < hi; ++a) {
    L.prefetch(a + 2);
    const size_t most = L.K + (L.xrow[a] >= 0 ? L.K2 : 0) + kPad;
    if (rs.size() < most) {
      rs.resize(most);
      ms.resize(most);
    }
    const T* xa = x + a * D;
    int64_t at = 0;
    const int32_t n32 = static_cast<int32_t>(L.n);
    const V zero = {};
    L.segments(a, [&](const int32_t* slots, int64_t cnt, int64_t width) {
      T* __restrict ro = rs.data() + at;
      T* __restrict mo = ms.data() + at;
      // A padded slot reads the blank record n (no mass) at r = 0: it adds exactly nothing.
      // The last vector runs on into the padding where the row has room, where its slots
      // went one by one (up to 7 a row in f32): the h solve 1.05x faster in f32, 1.03x in
      // f64 at 32^3 (the sums' order changes only in rows with further slots).
      int64_t s = 0;
      for (; s < cnt && s + W <= width; s += W) {  // W pairs at a time, from the records xm
        const T* rbs[W];
        alignas(32) int32_t at[W];
        const unsigned valid = clamp_offsets<W, 4 * sizeof(T)>(slots + s, n32, at);
        for (int l = 0; l < W; ++l) rbs[l] = reinterpret_cast<const T*>(xm_base + at[l]);
        V f[4];
        gather4<T>(rbs, 0, f);
        const V mv = f[3];
        V r2 = {};
        for (int k = 0; k < D; ++k) {
          const V v = wrap_lanes(geo, k, xa[k] - f[k]);
          r2 += v * v;
        }
        // A padded slot at r = 0, one select a vector: where it read particle a itself (a
        // compare and move a lane), the h solve took 1.10x as long in f32, 1.04x in f64.
        r2 = lanes_of<T>(valid) ? r2 : zero;
        std::memcpy(ro + s, &r2, sizeof(V));
        std::memcpy(mo + s, &mv, sizeof(V));
      }
      for (; s < cnt; ++s) {
        const int64_t b0 = slots[s];
        const bool valid = b0 < L.n;
        const int64_t b = valid ? b0 : a;
        T d[D];
        geo.displacement(xa, x + b * D, a < b, d);
        T r2 = T(0);
        for (int k = 0; k < D; ++k) r2 += d[k] * d[k];
        ro[s] = r2;
        mo[s] = valid ? m[b] : T(0);
      }
      at += s;
    });
    // Padded to whole lanes with pairs of no mass at r = 0 (which add exactly nothing).
    for (; at % kPad; ++at) rs[at] = ms[at] = T(0);
    for (int64_t s = 0; s < at; ++s) rs[s] = std::sqrt(rs[s]);  // NaN stays NaN
    const T ma = m[a];
    const int64_t cnt = at;
    // rho = sigma/h^d (m_a f(0) + sum m_b f(q)), drho/dh = -sigma/h^(d+1) (m_a d f(0) +
    // sum m_b (d f(q) + q f'(q))).
    auto sums = [&](T h, T& rho, T& drho) {
      const T ih = T(1) / h;
      T sw, sdh;
      own_sums<KID, D, T>(rs.data(), ms.data(), cnt, ih, sw, sdh);
      const T scale = sigma * ipow<T, D>(ih);
      rho = scale * (ma * f0 + sw);
      drho = -scale * ih * (ma * T(D) * f0 + sdh);
    };
    auto target = [&](T h) { return ma * ipow<T, D>(eta / h); };
    T h = h0[a];
    T rho, drho;
    for (int it = 0; it < iterations; ++it) {
      sums(h, rho, drho);
      const T tg = target(h);
      const T g = rho - tg;
      const T dg = drho + T(D) * tg / h;
      const T step = dg > T(0) ? g / dg : T(0);
      h = std::min(std::max(h - step, T(0.5) * h), T(2) * h);
    }
    sums(h, rho, drho);
    h_out[a] = h;
    rho_out[a] = rho;
    drho_out[a] = drho;
    rel_out[a] = std::fabs(rho - target(h)) / rho;
  }
}

// Per-particle record of the force pass: what a row reads of each neighbour, together, in
// three groups of four fields (gather4 reads a group with one load a record). The first
// group holds what the test against the supports reads (the position and h), the others
// the rest. The kernel's factor G = sigma / h^(D+2) is not stored: the pass multiplies it
// out of 1/h as fill_records did; as a fourth group, read lane by lane, it cost more (64^3
// force pass 67.3 -> 65.3 ms in f32, 89.7 -> 88.1 in f64 without it, medians of 9 in one
// process, the results bit for bit the same).
template <int D>
struct Rec {
  static constexpr int X = 0, H = D, V = 4, IH = 4 + D, PA = 5 + D, C = 6 + D, RHO = 7 + D,
                       M = 8 + D;
  static constexpr int SIZE = 12, GROUPS = 3;
};

// The most particles the passes take: each record's byte offset (clamp_offsets), the
// blank record n's included, stays below 2^31 (22 million particles in f64; as
// jaxsph.native.max_particles).
template <typename T>
constexpr int64_t max_rows() {
  static_assert(Rec<1>::SIZE == 12 && Rec<3>::SIZE == 12, "records of 12 fields");
  return std::numeric_limits<int32_t>::max() / (12 * int64_t(sizeof(T))) - 1;
}

// An error naming the limit where n particles are more than max_rows, else success.
template <typename T>
ffi::Error check_rows(int64_t n) {
  if (n <= max_rows<T>()) return ffi::Error::Success();
  return ffi::Error::InvalidArgument("the native passes take at most " +
                                     std::to_string(max_rows<T>()) + " particles");
}

// sigma / h^(D+2) from 1/h, in the order of ipow (bit for bit the same in a vector).
template <int D, typename T, typename S>
inline T kernel_factor(T ih, S sigma) {
  T out = ih;
  for (int i = 1; i < D + 2; ++i) out *= ih;
  return sigma * out;
}

// The grad-h force pass of jaxsph.physics.forces for rows [lo, hi). Per row, phase 1 finds
// the listed neighbours inside either support and stores only their records' byte offsets
// (clamp_offsets; they keep the indices' order, which lower_lanes compares); phase 2
// evaluates their terms. Both go a vector of pairs at a time, reading the neighbours'
// records four fields at a time (gather4); phase 1 keeps its offsets with a shuffle
// (keep_lanes), and a row's slots are asked for two rows ahead (Lists::prefetch). At
// 64^3, against reading the records lane by lane with a branch per kept slot and no
// prefetch: 181 -> 123 ms a pass in f64, 111 -> 84 in f32 (medians of 7, the two in one
// process, 2 CPUs), the results bit for bit the same. Measured earlier on the 32^3 box
// (f64, one CPU): phase 1 copying every field of the kept neighbours into arrays took 33
// of the pass's 37 ms (14 stores a slot, which the CPU retires one a cycle); before that,
// phase 2 pair by pair took 57 ms, one branch-free loop over every slot 65 ms and that
// loop vectorised with AVX2 gathers 72 ms.
template <int KID, int D, typename T>
void force_rows(const Lists& L, const Geometry<T, D>& geometry, const T* rec, T sigma,
                T support, bool viscosity, T alpha, T beta, T* accel, T* dedt, T* mu_max,
                int64_t lo, int64_t hi) {
  using R = Rec<D>;
  using V = typename Lanes<T>::type;
  constexpr int W = Lanes<T>::count;
  const T grow = T(1) + T(16) * std::numeric_limits<T>::epsilon();
  const T visc = viscosity ? T(1) : T(0);
  const int32_t n32 = static_cast<int32_t>(L.n);
  const Geometry<T, D> geo = geometry;  // a copy: the stores to nb cannot change it
  constexpr int kRecBytes = R::SIZE * sizeof(T);
  const char* const base = reinterpret_cast<const char*>(rec);
  std::vector<int32_t> nb;  // the kept neighbours' records, as byte offsets from rec
  for (int64_t a = lo; a < hi; ++a) {
    const int32_t a_off = static_cast<int32_t>(a * kRecBytes);
    const T* ra = rec + a * R::SIZE;
    const T ha = ra[R::H], iha = ra[R::IH], pa_a = ra[R::PA], c_a = ra[R::C],
            rho_a = ra[R::RHO], g_a = kernel_factor<D>(iha, sigma);
    L.prefetch(a + 2);
    const int64_t most = L.K + (L.xrow[a] >= 0 ? L.K2 : 0) + kPad + W;
    if (static_cast<int64_t>(nb.size()) < most) nb.resize(most);
    int64_t cnt = 0;
    L.segments(a, [&](const int32_t* slots, int64_t count, int64_t width) {
      // W slots at a time, their records' first groups; the last vector runs on into the
      // padding where the row has room (the padded lanes are not kept)
      int64_t s = 0;
      for (; s < count && s + W <= width; s += W) {
        const T* rbs[W];
        alignas(32) int32_t at[W];  // a padded slot (n) reads the blank record n
        const unsigned valid = clamp_offsets<W, kRecBytes>(slots + s, n32, at);
        for (int l = 0; l < W; ++l) rbs[l] = reinterpret_cast<const T*>(base + at[l]);
        V f0[4];
        gather4<T>(rbs, 0, f0);
        V r2 = {};
        for (int k = 0; k < D; ++k) {
          const V v = wrap_lanes(geo, k, ra[R::X + k] - f0[R::X + k]);
          r2 += v * v;
        }
        const V hb = f0[R::H];
        const V reach = support * (hb > ha ? hb : ha + V{});
        // outside both supports: all zero (a NaN distance is kept)
        const unsigned in = ~lane_bits(r2 > reach * reach * grow) & valid;
        cnt += keep_lanes<W>(at, in, nb.data() + cnt);
      }
      for (; s < count; ++s) {
        const int64_t b = slots[s];
        if (b >= L.n) continue;
        const T* rb = rec + b * R::SIZE;
        T r2 = T(0);
        for (int k = 0; k < D; ++k) {
          T v = ra[R::X + k] - rb[R::X + k];
          if (geo.periodic[k] && std::fabs(v) >= T(0.5) * geo.box[k])
            v -= geo.box[k] * std::floor(v * geo.inv_box[k] + T(0.5));
          r2 += v * v;
        }
        const T hb = rb[R::H];
        const T reach = support * (ha > hb ? ha : hb);
        nb[cnt] = static_cast<int32_t>(b * kRecBytes);
        cnt += !(r2 > reach * reach * grow);  // outside both supports: all zero (NaN kept)
      }
    });
    const int64_t real = cnt;
    for (; cnt % kPad; ++cnt) nb[cnt] = a_off;  // massless: exactly nothing
    T va[3] = {T(0), T(0), T(0)}, xa[3] = {T(0), T(0), T(0)};
    for (int k = 0; k < D; ++k) {
      va[k] = ra[R::V + k];
      xa[k] = ra[R::X + k];
    }
    const V zero = {};
    V ax = zero, ay = zero, az = zero, de = zero, mu_top = zero;
    for (int64_t p = 0; p < cnt; p += W) {
      const T* rbs[W];
      for (int l = 0; l < W; ++l) rbs[l] = reinterpret_cast<const T*>(base + nb[p + l]);
      V F[4 * R::GROUPS];
      for (int g = 0; g < R::GROUPS; ++g) gather4<T>(rbs, 4 * g, F + 4 * g);
      V d[3] = {zero, zero, zero}, vb[3] = {zero, zero, zero};
      for (int k = 0; k < D; ++k) {
        d[k] = xa[k] - F[R::X + k];
        vb[k] = F[R::V + k];
      }
      const V hb = F[R::H], ihb = F[R::IH];
      const V gb = kernel_factor<D>(ihb, sigma), pab = F[R::PA];
      const V cb = F[R::C], rhob = F[R::RHO];
      V mb = F[R::M];
      if (p + W > real) {  // the padding's lanes carry no mass
        for (int l = 0; l < W; ++l)
          if (p + l >= real) mb[l] = T(0);
      }
      bool wrap = false;
      for (int k = 0; k < D; ++k) {
        if (!geo.periodic[k]) continue;
        wrap |= any_lane((d[k] < T(0) ? -d[k] : d[k]) >= T(0.5) * geo.box[k]);
      }
      if (wrap) {
        // A pair across a periodic side: Geometry::displacement's arithmetic on every lane
        // (the lower index's position less the higher's, wrapped, then turned for a), so
        // that d(a, b) = -d(b, a) exactly. (Lane by lane, with 8 lanes in f32, it took a
        // tenth of the pass at 32^3.)
        const auto lower = lower_lanes<T>(nb.data() + p, a_off);
        for (int k = 0; k < D; ++k) {
          V v = lower ? xa[k] - F[R::X + k] : F[R::X + k] - xa[k];
          if (geo.periodic[k]) {
            const V w = v - geo.box[k] * floor_lanes<T>(v * geo.inv_box[k] + T(0.5));
            v = (v < T(0) ? -v : v) >= T(0.5) * geo.box[k] ? w : v;
          }
          d[k] = lower ? v : -v;
        }
      }
      V r2 = d[0] * d[0];
      if constexpr (D > 1) r2 += d[1] * d[1];
      if constexpr (D > 2) r2 += d[2] * d[2];
      V r;
      for (int l = 0; l < W; ++l) r[l] = std::sqrt(r2[l]);
      const V reach = support * (hb > ha ? hb : ha + zero);
      const V inv_r = T(1) / (r > T(0) ? r : zero + T(1));
      const V q_a = r * iha, q_b = r * ihb;
      V dfa, dfb;
      if constexpr (KID == kM4) {
        const V ta = clip0<T>(T(2) - q_a), tb = clip0<T>(T(2) - q_b);
        dfa = q_a < T(1) ? T(-3) + T(2.25) * q_a : T(-0.75) * ta * ta * (ha * inv_r);
        dfb = q_b < T(1) ? T(-3) + T(2.25) * q_b : T(-0.75) * tb * tb * (hb * inv_r);
      } else {
        for (int l = 0; l < W; ++l) {
          dfa[l] = df_over_q<KID, D, T>(q_a[l], ha * inv_r[l]);
          dfb[l] = df_over_q<KID, D, T>(q_b[l], hb[l] * inv_r[l]);
        }
      }
      const V f_a = g_a * dfa;
      const V f_b = gb * dfb;
      V vr = (va[0] - vb[0]) * d[0];
      if constexpr (D > 1) vr += (va[1] - vb[1]) * d[1];
      if constexpr (D > 2) vr += (va[2] - vb[2]) * d[2];
      const V f_bar = T(0.5) * (f_a + f_b);
      const V h_bar = T(0.5) * (ha + hb);
      const V mu = h_bar * vr / (r2 + T(0.01) * h_bar * h_bar);
      const V c_bar = T(0.5) * (c_a + cb);
      const V rho_bar = T(0.5) * (rho_a + rhob);
      const V pi_raw = (-alpha * c_bar * mu + beta * mu * mu) / rho_bar;
      const V pi = vr < T(0) ? pi_raw * visc : zero;
      const V coef = mb * (pa_a * f_a + pab * f_b) + mb * pi * f_bar;
      de += pa_a * mb * f_a * vr + T(0.5) * mb * pi * f_bar * vr;
      ax -= coef * d[0];
      if constexpr (D > 1) ay -= coef * d[1];
      if constexpr (D > 2) az -= coef * d[2];
      const V amu_raw = (mu < T(0) ? -mu : mu) * visc;
      const V amu = r < reach ? amu_raw : zero;
      mu_top = (amu > mu_top) | (amu != amu) ? amu : mu_top;  // a NaN mu is kept
    }
    const T out[3] = {lane_sum<T>(ax), lane_sum<T>(ay), lane_sum<T>(az)};
    for (int k = 0; k < D; ++k) accel[a * D + k] = out[k];
    dedt[a] = lane_sum<T>(de);
    T top = T(0);
    for (int l = 0; l < W; ++l)
      top = (mu_top[l] > top || mu_top[l] != mu_top[l]) ? mu_top[l] : top;
    mu_max[a] = top;
  }
}

template <int KID, int D, typename T>
void fill_records(const T* x, const T* v, const T* m, const T* h, const T* rho, const T* pa,
                  const T* c, T* rec, int64_t lo, int64_t hi) {
  using R = Rec<D>;
  for (int64_t a = lo; a < hi; ++a) {
    T* out = rec + a * R::SIZE;
    for (int k = 0; k < D; ++k) {
      out[R::X + k] = x[a * D + k];
      out[R::V + k] = v[a * D + k];
    }
    const T ih = T(1) / h[a];
    out[R::H] = h[a];
    out[R::IH] = ih;
    out[R::PA] = pa[a];
    out[R::C] = c[a];
    out[R::RHO] = rho[a];
    out[R::M] = m[a];
    for (int k = D + 1; k < 4; ++k) out[k] = T(0);
    for (int k = R::M + 1; k < R::SIZE; ++k) out[k] = T(0);
  }
}

template <typename T, int D>
Geometry<T, D> make_geometry(const T* box, int64_t mask) {
  Geometry<T, D> g{};
  for (int k = 0; k < D; ++k) {
    g.box[k] = box[k];
    g.inv_box[k] = T(1) / box[k];
    g.periodic[k] = static_cast<int>((mask >> k) & 1);
  }
  return g;
}

Lists make_lists(const int32_t* idx, int64_t n, int64_t K, const int32_t* xrow,
                 const int32_t* extra, int64_t K2) {
  return Lists{idx, K, xrow, extra, K2, n};
}

// Calls fn(kernel tag, dimension tag) for the run's kernel and dimension.
template <typename F>
ffi::Error dispatch(int64_t kernel, int64_t dim, F&& fn) {
  auto by_dim = [&](auto ktag) -> ffi::Error {
    if (dim == 1) fn(ktag, std::integral_constant<int, 1>{});
    else if (dim == 2) fn(ktag, std::integral_constant<int, 2>{});
    else if (dim == 3) fn(ktag, std::integral_constant<int, 3>{});
    else return ffi::Error::InvalidArgument("dim must be 1, 2 or 3");
    return ffi::Error::Success();
  };
  if (kernel == kM4) return by_dim(std::integral_constant<int, kM4>{});
  if (kernel == kM6) return by_dim(std::integral_constant<int, kM6>{});
  if (kernel == kWendlandC2) return by_dim(std::integral_constant<int, kWendlandC2>{});
  return ffi::Error::InvalidArgument("unknown kernel id");
}

template <ffi::DataType DT>
ffi::Error Density(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> m,
                   ffi::Buffer<DT> h0, ffi::Buffer<ffi::S32> idx, ffi::Buffer<ffi::S32> xrow,
                   ffi::Buffer<ffi::S32> extra, ffi::Buffer<DT> box, int64_t dim,
                   int64_t kernel, double sigma, double support, double eta,
                   int64_t iterations, int64_t periodic, ffi::ResultBuffer<DT> h_out,
                   ffi::ResultBuffer<DT> rho_out, ffi::ResultBuffer<DT> drho_out,
                   ffi::ResultBuffer<DT> rel_out) {
  using T = ffi::NativeType<DT>;
  auto dims = idx.dimensions();
  if (dims.size() != 2) return ffi::Error::InvalidArgument("idx must be [n, K]");
  const int64_t n = dims[0], K = dims[1];
  if (ffi::Error err = check_rows<T>(n); err.failure()) return err;
  Lists L = make_lists(idx.typed_data(), n, K, xrow.typed_data(), extra.typed_data(),
                       extra.dimensions()[1]);
  (void)support;
  return dispatch(kernel, dim, [&](auto ktag, auto dtag) {
    constexpr int KID = decltype(ktag)::value, D = decltype(dtag)::value;
    auto geo = make_geometry<T, D>(box.typed_data(), periodic);
    // one record a particle, and a blank one (index n, no mass) that padded slots read
    Records<T> store(static_cast<size_t>(n + 1) * 4);
    T* xm = store.data;
    std::fill(xm + n * 4, xm + (n + 1) * 4, T(0));
    parallel_rows(&pool, n, [&](int64_t lo, int64_t hi) {
      for (int64_t a = lo; a < hi; ++a) {
        for (int k = 0; k < 4; ++k) xm[a * 4 + k] = k < D ? x.typed_data()[a * D + k] : T(0);
        xm[a * 4 + 3] = m.typed_data()[a];
      }
    });
    parallel_rows(&pool, n, [&](int64_t lo, int64_t hi) {
      density_rows<KID, D, T>(L, geo, x.typed_data(), m.typed_data(), xm, h0.typed_data(),
                              T(sigma), T(eta), static_cast<int>(iterations),
                              h_out->typed_data(), rho_out->typed_data(),
                              drho_out->typed_data(), rel_out->typed_data(), lo, hi);
    });
  });
}

template <ffi::DataType DT>
ffi::Error Forces(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v,
                  ffi::Buffer<DT> m, ffi::Buffer<DT> h, ffi::Buffer<DT> rho,
                  ffi::Buffer<DT> pa, ffi::Buffer<DT> c, ffi::Buffer<ffi::S32> idx,
                  ffi::Buffer<ffi::S32> xrow,
                  ffi::Buffer<ffi::S32> extra, ffi::Buffer<DT> box, ffi::Buffer<DT> alpha,
                  ffi::Buffer<DT> beta, int64_t dim, int64_t kernel, double sigma,
                  double support, int64_t periodic, int64_t viscosity,
                  ffi::ResultBuffer<DT> accel, ffi::ResultBuffer<DT> dedt,
                  ffi::ResultBuffer<DT> mu_max) {
  using T = ffi::NativeType<DT>;
  auto dims = idx.dimensions();
  if (dims.size() != 2) return ffi::Error::InvalidArgument("idx must be [n, K]");
  const int64_t n = dims[0], K = dims[1];
  if (ffi::Error err = check_rows<T>(n); err.failure()) return err;
  Lists L = make_lists(idx.typed_data(), n, K, xrow.typed_data(), extra.typed_data(),
                       extra.dimensions()[1]);
  const T a_v = alpha.typed_data()[0], b_v = beta.typed_data()[0];
  return dispatch(kernel, dim, [&](auto ktag, auto dtag) {
    constexpr int KID = decltype(ktag)::value, D = decltype(dtag)::value;
    auto geo = make_geometry<T, D>(box.typed_data(), periodic);
    // one record a particle, and a blank one (index n) that padded slots read
    Records<T> store(static_cast<size_t>(n + 1) * Rec<D>::SIZE);
    T* rec = store.data;
    std::fill(rec + n * Rec<D>::SIZE, rec + (n + 1) * Rec<D>::SIZE, T(0));
    parallel_rows(&pool, n, [&](int64_t lo, int64_t hi) {
      fill_records<KID, D, T>(x.typed_data(), v.typed_data(), m.typed_data(), h.typed_data(),
                              rho.typed_data(), pa.typed_data(), c.typed_data(), rec, lo,
                              hi);
    });
    parallel_rows(&pool, n, [&](int64_t lo, int64_t hi) {
      force_rows<KID, D, T>(L, geo, rec, T(sigma), T(support), viscosity != 0, a_v, b_v,
                            accel->typed_data(), dedt->typed_data(), mu_max->typed_data(),
                            lo, hi);
    });
  });
}

// jax_md.space.periodic_displacement on one axis: mod(d + L/2, L) - L/2, with jnp.mod's
// sign convention (the remainder takes the sign of L).
template <typename T>
inline T min_image_jaxmd(T d, T L) {
  const T t = d + L * T(0.5);
  if (t >= T(0) && t < L) return t - T(0.5) * L;  // fmod(t, L) is t itself: skip it
  T v = std::fmod(t, L);
  if (v != T(0) && ((v < T(0)) != (L < T(0)))) v += L;
  return v - T(0.5) * L;
}

// min_image_jaxmd lane by lane, out of line: the vector stays in registers in the caller's
// loop (taking its lanes' addresses there spilled it to the stack at every vector).
template <typename T>
__attribute__((noinline)) typename Lanes<T>::type min_image_lanes(typename Lanes<T>::type d,
                                                                  T L) {
  for (int l = 0; l < Lanes<T>::count; ++l) d[l] = min_image_jaxmd(d[l], L);
  return d;
}

// The 3^dim cell shifts of the jax.numpy build, in its order (meshgrid "ij": the last
// axis fastest); a grid axis past the physical ones (a 1-D line's) stays at 0.
inline int cell_shifts(int dim, int gdim, int shifts[27][3]) {
  int ns = 1;
  for (int k = 0; k < dim; ++k) ns *= 3;
  for (int s = 0; s < ns; ++s) {
    int rest = s;
    for (int k = std::min(gdim, 3) - 1; k >= 0; --k) {
      if (k < dim) {
        shifts[s][k] = rest % 3 - 1;
        rest /= 3;
      } else {
        shifts[s][k] = 0;
      }
    }
  }
  return ns;
}

// Rows lo..hi-1 of the list's small rows (see list_cells), one by one from each row's own
// cell coordinates.
template <typename T>
void list_rows(const T* x, const T* reach, const int32_t* cell_id, const int32_t* ids,
               const T* box, int dim, int gdim, const int64_t* cells, int64_t capacity,
               int periodic, int64_t n, int64_t K, int32_t* counts, int32_t* idx, int64_t lo,
               int64_t hi) {
  int shifts[27][3];
  const int ns = cell_shifts(dim, gdim, shifts);
  int64_t mult[3] = {1, cells[0], cells[0] * (gdim > 1 ? cells[1] : 1)};
  for (int64_t a = lo; a < hi; ++a) {
    int32_t* row = idx + a * K;
    int64_t cnt = 0;
    const T ra = reach[a];
    for (int s = 0; s < ns; ++s) {
      int64_t flat = 0;
      for (int k = 0; k < gdim; ++k) {
        int64_t c = (int64_t(cell_id[a * gdim + k]) + shifts[s][k]) % cells[k];
        if (c < 0) c += cells[k];
        flat += c * mult[k];
      }
      const int32_t* slot = ids + flat * capacity;
      for (int64_t j = 0; j < capacity; ++j) {
        const int64_t b = slot[j];
        if (b >= n || b == a) continue;
        T r2 = T(0);
        for (int k = 0; k < dim; ++k) {
          T d = x[a * dim + k] - x[b * dim + k];
          if ((periodic >> k) & 1) d = min_image_jaxmd(d, box[k]);
          r2 += d * d;
        }
        const T rb = reach[b];
        const T lim = ra > rb ? ra : rb;
        if (r2 < lim * lim) {
          if (cnt < K) row[cnt] = static_cast<int32_t>(b);
          ++cnt;
        }
      }
    }
    for (int64_t j = cnt; j < K; ++j) row[j] = static_cast<int32_t>(n);
    counts[a] = static_cast<int32_t>(cnt);
  }
}

// The grid's cells as the list build's tests use them: each axis's origin, cell side and
// tolerance (1e-4 of a side) of a particle's place in its cell, and whether the cell faces
// can bound a distance there (3 or more cells).
template <typename T>
struct CellFaces {
  T org[3] = {T(0), T(0), T(0)}, side_c[3] = {T(0), T(0), T(0)}, tol[3] = {T(0), T(0), T(0)};
  bool faces[3] = {false, false, false};
  CellFaces(int dim, const int64_t* cells, const double* origin, const double* size) {
    for (int k = 0; k < dim; ++k) {
      org[k] = static_cast<T>(origin[k]);
      side_c[k] = static_cast<T>(size[k]);
      tol[k] = T(1e-4) * side_c[k];
      faces[k] = cells[k] >= 3 && side_c[k] > T(0);
    }
  }
};

// Cell f's coordinates on the grid (the first axis fastest, as jax-md numbers them).
inline std::array<int64_t, 3> cell_coord(int64_t f, const int64_t* cells, int gdim) {
  return {f % cells[0], (f / cells[0]) % (gdim > 1 ? cells[1] : 1),
          gdim > 2 ? f / (cells[0] * cells[1]) : 0};
}

// The particles in cell order (each cell's slots in their order): positions, reaches and
// indices, each cell's range of them (start[c] to start[c + 1]), its largest reach and
// whether all its particles lie inside it (to the tolerance: false for a NaN position).
template <typename T>
struct CellSorted {
  std::unique_ptr<T[]> x[3], reach;
  std::unique_ptr<int32_t[]> id;
  std::vector<int64_t> start;
  std::vector<T> top;
  std::vector<char> in;
};

// The cells [c_lo, c_hi) of `cs` (start already made), their particles marked visited.
template <typename T>
void sort_cells(const T* x, const T* reach, const int32_t* ids, int dim, int gdim,
                const int64_t* cells, const double* origin, const double* size,
                int64_t capacity, int64_t n, CellSorted<T>& cs, char* visited, int64_t c_lo,
                int64_t c_hi) {
  const auto& [org, side_c, tol, faces] = CellFaces<T>(dim, cells, origin, size);
  for (int64_t f = c_lo; f < c_hi; ++f) {
    const auto coord = cell_coord(f, cells, gdim);
    T lo_face[3] = {T(0), T(0), T(0)};
    for (int k = 0; k < dim; ++k) lo_face[k] = org[k] + T(coord[k]) * side_c[k];
    int64_t m = cs.start[f];
    T top = T(0);
    bool in = true;
    const int32_t* slot = ids + f * capacity;
    for (int64_t j = 0; j < capacity; ++j) {
      const int32_t b = slot[j];
      if (b >= n) continue;
      visited[b] = 1;
      for (int k = 0; k < dim; ++k) {
        const T v = x[int64_t(b) * dim + k];
        cs.x[k][m] = v;
        // false for NaN: a NaN position never lets its cell be skipped
        in &= (!faces[k]) | ((v >= lo_face[k] - tol[k]) & (v <= lo_face[k] + side_c[k] + tol[k]));
      }
      const T r = reach[b];
      top = (r > top || r != r) ? r : top;
      cs.reach[m] = r;
      cs.id[m] = b;
      ++m;
    }
    cs.top[f] = top;
    cs.in[f] = in;
  }
}

// The list's small rows (jaxsph.neighbors._build): every particle's candidates are the
// particles of the 3^dim cells around its own in jax-md's cell list, in the order the
// jax.numpy build takes them (cell shifts with the last axis fastest, then the cell's
// slots); a candidate is listed where it lies within max(R_a, R_b) (and is not a itself).
// Writes each row's count of listed pairs and its first K of them (n past the count).
//
// The work goes cell by cell: the particles of its 3^dim neighbouring cells (in shift
// order) are copied out once from the cell-sorted copy (sort_cells), one run padded to
// whole vectors at its end, and every particle of the cell tests them a vector at a time:
// first the tests alone, each vector's matches kept as bits, then the indices of the
// matches stored in that order without a branch (one shuffle per 4 lanes). Threads take
// whole cells (a row is written by its cell's thread only). A member skips the runs of the
// neighbouring cells whose faces lie beyond its reach and the run's largest (about a
// quarter of the candidates: corner and edge cells); whole vectors are still tested, so a
// skipped run's lanes that share one with a tested run are tested, and fail.
//
// Measured (medians, 2 CPUs, the list the same entry for entry): a branch per match found
// took 55 ms a build at 32^3 (mispredicted: 12 % of the candidates match); padding each
// run instead of the whole, a fifth longer at 64^3; the skip, 418 -> 339 ms a build at
// 64^3 in f64. Then, with each neighbouring cell's image taken from its shift where every
// particle lies in its cell (the fast path below), the tests apart from the stores (in one
// loop, about 30 cycles a vector of 8, perf placing them on the shuffles' table loads;
// the cause was not found), the periodic offsets loaded only on the axes where a run
// wraps, and the candidates copied from the cell-sorted copy (each particle's fields
// gathered once a build, where they were gathered once for each of 27 cells): 64^3 288 ->
// 190 ms in f64, 272 -> 141 in f32; 32^3 30.4 -> 19.7 and 26.5 -> 12.8 (the two in one
// process). Tried and dropped: the vectors to test found from bits (a word of them a run,
// or-ed over the runs not skipped) in place of the runs' loop, 232 against 212 ms at 64^3
// in f32.
template <typename T, int DIM>
void list_cells(const CellSorted<T>& cs, const T* x, const T* reach, const T* box, int,
                int gdim, const int64_t* cells, const double* origin, const double* size,
                int64_t capacity, int periodic, int64_t n, int64_t K, int32_t* counts,
                int32_t* idx, int64_t c_lo, int64_t c_hi) {
  using V = typename Lanes<T>::type;
  constexpr int W = Lanes<T>::count;
  constexpr int dim = DIM;
  int shifts[27][3];
  const int ns = cell_shifts(dim, gdim, shifts);
  const int64_t mult[3] = {1, cells[0], cells[0] * (gdim > 1 ? cells[1] : 1)};
  const int64_t room = ns * ((capacity + W - 1) / W * W);
  std::vector<T> bx[3];
  for (auto& v : bx) v.assign(room, T(0));
  std::vector<T> bo[3];  // each candidate's image offset on the periodic axes (the fast path)
  for (auto& v : bo) v.assign(room, T(0));
  std::vector<T> br(room, T(0));
  std::vector<int32_t> bi(room, static_cast<int32_t>(n));
  std::vector<int32_t> found(room + W);
  std::vector<int32_t> tested_j(room / W + 1);
  std::vector<uint32_t> tested_bits(room / W + 1);
  std::vector<int64_t> members;
  members.reserve(capacity);
  // Each neighbouring cell's run of candidates: where it starts and ends, its largest
  // reach, and whether all its particles lie in that cell (so that the cell's faces bound
  // their distance from a member).
  int64_t run_lo[27], run_hi[27];
  T run_reach[27];
  bool run_in[27];
  const auto& [org, side_c, tol, faces] = CellFaces<T>(dim, cells, origin, size);
  T half[3] = {T(0), T(0), T(0)};  // L/2 on the periodic axes, 0 on the others
  T side[3] = {T(0), T(0), T(0)};  // the box, copied (see `out` below)
  bool per[3] = {false, false, false};
  // The fast path (see below) needs 3 or more cells on every axis (no cell comes twice
  // among the 3^dim) and 4 or more on the periodic ones.
  bool fast_grid = true;
  for (int k = 0; k < dim; ++k) {
    per[k] = (periodic >> k) & 1;
    half[k] = per[k] ? T(0.5) * box[k] : T(0);
    side[k] = box[k];
    fast_grid &= cells[k] >= (per[k] ? 4 : 3) && side_c[k] > T(0);
  }
  for (int64_t f = c_lo; f < c_hi; ++f) {
    members.clear();
    for (int64_t i = cs.start[f]; i < cs.start[f + 1]; ++i) members.push_back(cs.id[i]);
    if (members.empty()) continue;
    const auto coord = cell_coord(f, cells, gdim);
    int64_t m = 0;
    for (int s = 0; s < ns; ++s) {
      int64_t flat = 0;
      T off[3] = {T(0), T(0), T(0)};  // the image of this cell nearest the member's
      for (int k = 0; k < gdim; ++k) {
        const int64_t raw = coord[k] + shifts[s][k];
        int64_t c = raw % cells[k];
        if (c < 0) c += cells[k];
        flat += c * mult[k];
        if (k < dim && per[k]) off[k] = raw < 0 ? side[k] : (raw >= cells[k] ? -side[k] : T(0));
      }
      run_lo[s] = m;
      const int64_t lo = cs.start[flat], count = cs.start[flat + 1] - lo;
      for (int k = 0; k < dim; ++k) {
        std::memcpy(bx[k].data() + m, cs.x[k].get() + lo, sizeof(T) * count);
        if (per[k]) std::fill(bo[k].data() + m, bo[k].data() + m + count, off[k]);
      }
      std::memcpy(br.data() + m, cs.reach.get() + lo, sizeof(T) * count);
      std::memcpy(bi.data() + m, cs.id.get() + lo, sizeof(int32_t) * count);
      m += count;
      run_hi[s] = m;
      run_reach[s] = cs.top[flat];
      run_in[s] = cs.in[flat];
    }
    bool cell_fast = fast_grid;
    for (int s = 0; s < ns; ++s) cell_fast &= run_in[s];
    bool wraps[3] = {false, false, false};  // axes on which a run takes another image
    for (int s = 0; s < ns; ++s)
      for (int k = 0; k < dim; ++k)
        wraps[k] |= per[k] && (coord[k] + shifts[s][k] < 0 || coord[k] + shifts[s][k] >= cells[k]);
    const int64_t own_at = run_lo[(ns - 1) / 2];  // the first member's place: shift 0
    for (; m % W; ++m) {  // padded once, at the end: NaN positions are never within reach
      for (int k = 0; k < dim; ++k) {
        bx[k][m] = std::numeric_limits<T>::quiet_NaN();
        bo[k][m] = T(0);
      }
      br[m] = T(0);
      bi[m] = static_cast<int32_t>(n);
    }
    // locals, not members: keep_lanes's stores may alias anything, so values read
    // through memory would be read again after each of them
    const T* const bxk[3] = {bx[0].data(), bx[1].data(), bx[2].data()};
    const T* const bok[3] = {bo[0].data(), bo[1].data(), bo[2].data()};
    const T* const brd = br.data();
    const int32_t* const bid = bi.data();
    int32_t* const out = found.data();
    T own_lo[3] = {T(0), T(0), T(0)};
    for (int k = 0; k < dim; ++k) own_lo[k] = org[k] + T(coord[k]) * side_c[k];
    for (size_t i = 0; i < members.size(); ++i) {
      const int64_t a = members[i];
      const T ra = reach[a];
      T xa[3] = {T(0), T(0), T(0)};
      for (int k = 0; k < dim; ++k) xa[k] = x[a * dim + k];
      // The gap from a to the cells one below (0), level with (1) and one above (2) its
      // own on each axis: a lower bound on the distance to any particle in them (through
      // the periodic wrap too: with 3 or more cells an axis, the adjacent image is the
      // nearest), less the tolerance of the particles' place in their cells.
      T gap[3][3] = {};
      for (int k = 0; k < dim; ++k) {
        const T u = xa[k] - own_lo[k];
        if (!faces[k] || !(u >= -tol[k] && u <= side_c[k] + tol[k])) continue;
        gap[k][0] = std::max(u - T(2) * tol[k], T(0));
        gap[k][2] = std::max(side_c[k] - u - T(2) * tol[k], T(0));
      }
      bool skip[27];
      for (int s = 0; s < ns; ++s) {
        T d2 = T(0);
        for (int k = 0; k < dim; ++k) d2 += gap[k][shifts[s][k] + 1] * gap[k][shifts[s][k] + 1];
        const T lim = run_reach[s] > ra ? run_reach[s] : ra;
        skip[s] = run_in[s] && d2 > lim * lim * T(1.0001);  // false for a NaN reach
      }
      // The fast path, where the grid allows it and every candidate of a's cell (a among
      // them) lies in its cell, to the tolerance: on a periodic axis, a candidate's image
      // nearest a is the one its cell's shift gives (bo: 0 or -+L). For a pair within reach
      // (|d| < reach <= a cell, at most a quarter of the box) that is jax-md's choice, so
      // its mod(d + L/2, L) - L/2 is (d + L/2 + bo) - L/2, in the same arithmetic; where
      // the shift's image is not the nearest, it lies at least L/2 away, beyond reach, and
      // the pair fails either way. (A coordinate at the box's far side, L, lies outside
      // the cell it is listed in: its neighbourhood takes the other path.) And a's own
      // lane is found by its place (own_at + i: the shift-0 run copies its cell's members
      // in order). Elsewhere, every lane's displacement as jax-md's and a's lanes by index.
      const int64_t self_at = own_at + static_cast<int64_t>(i);
      int64_t cnt = 0;
      int64_t nt = 0;
      auto scan = [&](auto fast_tag) {
        constexpr bool Fast = decltype(fast_tag)::value;
        int64_t next = 0;  // the first candidate not yet tested
        for (int s = 0; s < ns; ++s) {
          if (skip[s] || run_hi[s] <= next) continue;
          // whole vectors from the one holding the run's start: the lanes of a skipped run
          // that share them are tested too, and fail
          int64_t j = std::max(next, run_lo[s] / W * W);
          for (; j < run_hi[s]; j += W) {
            V d[3];
#pragma GCC unroll 3
            for (int k = 0; k < dim; ++k) {
              V xb;
              std::memcpy(&xb, bxk[k] + j, sizeof(V));
              d[k] = xa[k] - xb;
              if (!per[k]) continue;
              const V t = d[k] + half[k];
              if constexpr (Fast) {
                if (wraps[k]) {  // (the same cells' runs: the branch goes one way)
                  V o;
                  std::memcpy(&o, bok[k] + j, sizeof(V));
                  d[k] = (t + o) - half[k];
                } else {
                  d[k] = t - half[k];
                }
              } else if (any_lane((t < -side[k]) | (t >= T(2) * side[k]))) {
                d[k] = min_image_lanes<T>(d[k], side[k]);
              } else {
                // jax-md's mod(d + L/2, L) - L/2 without fmod: for t = d + L/2 in [-L, 2L),
                // fmod(t, L) is t - L (exact) at or past L and t itself below it, and
                // jnp.mod adds L to a negative remainder; elsewhere lane by lane, as
                // jax-md does.
                d[k] = (t >= side[k] ? t - side[k] : (t < T(0) ? t + side[k] : t)) - half[k];
              }
            }
            V r2 = d[0] * d[0];
            if constexpr (DIM > 1) r2 += d[1] * d[1];
            if constexpr (DIM > 2) r2 += d[2] * d[2];
            V rb;
            std::memcpy(&rb, brd + j, sizeof(V));
            const V lim = rb > ra ? rb : rb * T(0) + ra;
            unsigned bits = lane_bits(r2 < lim * lim);
            if constexpr (Fast) {
              const uint64_t at = static_cast<uint64_t>(self_at - j);
              if (at < W) bits &= ~(1u << at);
            } else {
              bits &= ~same_lanes<W>(bid + j, static_cast<int32_t>(a));
            }
            tested_j[nt] = static_cast<int32_t>(j);
            tested_bits[nt] = bits;
            nt += bits != 0;
          }
          next = j;
        }
        for (int64_t q = 0; q < nt; ++q)
          cnt += keep_lanes<W>(bid + tested_j[q], tested_bits[q], out + cnt);
      };
      if (cell_fast) scan(std::true_type{});
      else scan(std::false_type{});
      int32_t* const row = idx + a * K;
      std::memcpy(row, out, sizeof(int32_t) * std::min(cnt, K));
      std::fill(row + std::min(cnt, K), row + K, static_cast<int32_t>(n));
      counts[a] = static_cast<int32_t>(cnt);
    }
  }
}

template <ffi::DataType DT>
ffi::Error ListRows(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> reach,
                    ffi::Buffer<ffi::S32> cell_id, ffi::Buffer<ffi::S32> ids,
                    ffi::Buffer<DT> box, int64_t dim, int64_t gdim,
                    int64_t cells0, int64_t cells1, int64_t cells2, int64_t capacity,
                    int64_t periodic, double origin0, double origin1, double origin2,
                    double size0, double size1, double size2,
                    ffi::ResultBuffer<ffi::S32> counts,
                    ffi::ResultBuffer<ffi::S32> idx) {
  using T = ffi::NativeType<DT>;
  const int64_t n = reach.dimensions()[0];
  auto odims = idx->dimensions();
  const int64_t K = odims[1];
  if (dim < 1 || dim > 3 || gdim < dim || gdim > 3)
    return ffi::Error::InvalidArgument("bad grid dimensions");
  const int64_t cells[3] = {cells0, cells1, cells2};
  const double origin[3] = {origin0, origin1, origin2}, size[3] = {size0, size1, size2};
  int32_t* cnt = counts->typed_data();
  int32_t* out = idx->typed_data();
  // every row is written whole below: by its cell's thread or, left out of a full cell, by
  // list_rows
  const int64_t ncells = cells0 * (gdim > 1 ? cells1 : 1) * (gdim > 2 ? cells2 : 1);
  std::vector<char> visited(n, 0);
  CellSorted<T> cs;
  cs.start.assign(ncells + 1, 0);
  const int32_t* slots = ids.typed_data();
  for (int64_t f = 0; f < ncells; ++f) {
    int64_t c = 0;
    for (int64_t j = 0; j < capacity; ++j) c += slots[f * capacity + j] < n;
    cs.start[f + 1] = cs.start[f] + c;
  }
  const int64_t sorted = cs.start[ncells];
  for (int k = 0; k < dim; ++k) cs.x[k].reset(new T[std::max<int64_t>(sorted, 1)]);
  cs.reach.reset(new T[std::max<int64_t>(sorted, 1)]);
  cs.id.reset(new int32_t[std::max<int64_t>(sorted, 1)]);
  cs.top.assign(ncells, T(0));
  cs.in.assign(ncells, 0);
  parallel_rows(&pool, ncells, [&](int64_t lo, int64_t hi) {
    sort_cells<T>(x.typed_data(), reach.typed_data(), slots, static_cast<int>(dim),
                  static_cast<int>(gdim), cells, origin, size, capacity, n, cs,
                  visited.data(), lo, hi);
  });
  auto run = [&](auto dtag) {
    constexpr int D = decltype(dtag)::value;
    parallel_rows(&pool, ncells, [&](int64_t lo, int64_t hi) {
      list_cells<T, D>(cs, x.typed_data(), reach.typed_data(), box.typed_data(), D,
                       static_cast<int>(gdim), cells, origin, size, capacity,
                       static_cast<int>(periodic), n, K, cnt, out, lo, hi);
    });
  };
  if (dim == 1) run(std::integral_constant<int, 1>{});
  else if (dim == 2) run(std::integral_constant<int, 2>{});
  else run(std::integral_constant<int, 3>{});
  // Particles a full cell left out of its slots (the build reports CELLS_FULL): their rows
  // one by one from their own cell coordinates, as the jax.numpy build takes them.
  for (int64_t a = 0; a < n; ++a)
    if (!visited[a])
      list_rows<T>(x.typed_data(), reach.typed_data(), cell_id.typed_data(), ids.typed_data(),
                   box.typed_data(), static_cast<int>(dim), static_cast<int>(gdim), cells,
                   capacity, static_cast<int>(periodic), n, K, cnt, out, a, a + 1);
  return ffi::Error::Success();
}

// jaxsph.neighbors.NeighborSearch.needs_rebuild: whether a particle moved past half its
// skin since the build, measured from the mid-range of all the displacements, or its h
// one step ahead at its present rate passes sqrt(margin) times its h at the build. The
// jax.numpy test's arithmetic in its order (the displacement as jax-md's, min_image_jaxmd;
// a NaN compares false, and a NaN displacement on an axis makes that axis's mid-range NaN,
// as jnp.max and jnp.min do). One pass to find the mid-range, one to test.
template <ffi::DataType DT>
ffi::Error Moved(ffi::Buffer<DT> x, ffi::Buffer<DT> x0, ffi::Buffer<DT> h, ffi::Buffer<DT> h0,
                 ffi::Buffer<DT> h_last, ffi::Buffer<DT> margin, ffi::Buffer<DT> box,
                 int64_t periodic, double half_skin, ffi::ResultBuffer<ffi::S32> out) {
  using T = ffi::NativeType<DT>;
  auto dims = x.dimensions();
  if (dims.size() != 2 || dims[1] < 1 || dims[1] > 3)
    return ffi::Error::InvalidArgument("position must be [n, dim], dim 1 to 3");
  const int64_t n = dims[0], D = dims[1];
  const T* xp = x.typed_data();
  const T* x0p = x0.typed_data();
  T side[3] = {T(0), T(0), T(0)};
  for (int64_t k = 0; k < D; ++k) side[k] = box.typed_data()[k];
  const T nan = std::numeric_limits<T>::quiet_NaN();
  auto disp = [&](int64_t a, int64_t k) {
    const T v = xp[a * D + k] - x0p[a * D + k];
    return ((periodic >> k) & 1) ? min_image_jaxmd(v, side[k]) : v;
  };
  T top[3], low[3];
  bool bad[3] = {false, false, false};
  for (int64_t k = 0; k < D; ++k) {
    top[k] = -std::numeric_limits<T>::infinity();
    low[k] = std::numeric_limits<T>::infinity();
  }
  for (int64_t a = 0; a < n; ++a)
    for (int64_t k = 0; k < D; ++k) {
      const T v = disp(a, k);
      bad[k] |= v != v;
      top[k] = v > top[k] ? v : top[k];
      low[k] = v < low[k] ? v : low[k];
    }
  T mid[3] = {T(0), T(0), T(0)};
  for (int64_t k = 0; k < D; ++k) mid[k] = bad[k] ? nan : T(0.5) * (top[k] + low[k]);
  const T c = static_cast<T>(half_skin);
  const T* hp = h.typed_data();
  const T* h0p = h0.typed_data();
  const T* hl = h_last.typed_data();
  const T* mp = margin.typed_data();
  bool any = false;
  for (int64_t a = 0; a < n && !any; ++a) {
    T moved2 = T(0);
    for (int64_t k = 0; k < D; ++k) {
      const T v = disp(a, k) - mid[k];
      moved2 += v * v;
    }
    const T half = c * mp[a] * h0p[a];
    const T rate = hp[a] / hl[a];
    const T ahead = hp[a] * (rate != rate ? nan : (rate > T(1) ? rate : T(1)));
    any = (moved2 > half * half) || (ahead > std::sqrt(mp[a]) * h0p[a]);
  }
  out->typed_data()[0] = any ? 1 : 0;
  return ffi::Error::Success();
}

}  // namespace

#define JAXSPH_DENSITY(NAME, DT)                                                         \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(NAME, Density<DT>,                                      \
                                ffi::Ffi::Bind()                                        \
                                    .Ctx<ffi::ThreadPool>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<ffi::S32>>()                       \
                                    .Arg<ffi::Buffer<ffi::S32>>()                       \
                                    .Arg<ffi::Buffer<ffi::S32>>()                       \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Attr<int64_t>("dim")                               \
                                    .Attr<int64_t>("kernel")                            \
                                    .Attr<double>("sigma")                              \
                                    .Attr<double>("support")                            \
                                    .Attr<double>("eta")                                \
                                    .Attr<int64_t>("iterations")                        \
                                    .Attr<int64_t>("periodic")                          \
                                    .Ret<ffi::Buffer<DT>>()                             \
                                    .Ret<ffi::Buffer<DT>>()                             \
                                    .Ret<ffi::Buffer<DT>>()                             \
                                    .Ret<ffi::Buffer<DT>>())

#define JAXSPH_FORCES(NAME, DT)                                                          \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(NAME, Forces<DT>,                                       \
                                ffi::Ffi::Bind()                                        \
                                    .Ctx<ffi::ThreadPool>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<ffi::S32>>()                       \
                                    .Arg<ffi::Buffer<ffi::S32>>()                       \
                                    .Arg<ffi::Buffer<ffi::S32>>()                       \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Attr<int64_t>("dim")                               \
                                    .Attr<int64_t>("kernel")                            \
                                    .Attr<double>("sigma")                              \
                                    .Attr<double>("support")                            \
                                    .Attr<int64_t>("periodic")                          \
                                    .Attr<int64_t>("viscosity")                         \
                                    .Ret<ffi::Buffer<DT>>()                             \
                                    .Ret<ffi::Buffer<DT>>()                             \
                                    .Ret<ffi::Buffer<DT>>())

JAXSPH_DENSITY(jaxsph_density_f64, ffi::F64);
JAXSPH_DENSITY(jaxsph_density_f32, ffi::F32);
JAXSPH_FORCES(jaxsph_forces_f64, ffi::F64);
JAXSPH_FORCES(jaxsph_forces_f32, ffi::F32);

#define JAXSPH_LIST(NAME, DT)                                                            \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(NAME, ListRows<DT>,                                     \
                                ffi::Ffi::Bind()                                        \
                                    .Ctx<ffi::ThreadPool>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<ffi::S32>>()                       \
                                    .Arg<ffi::Buffer<ffi::S32>>()                       \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Attr<int64_t>("dim")                               \
                                    .Attr<int64_t>("gdim")                              \
                                    .Attr<int64_t>("cells0")                            \
                                    .Attr<int64_t>("cells1")                            \
                                    .Attr<int64_t>("cells2")                            \
                                    .Attr<int64_t>("capacity")                          \
                                    .Attr<int64_t>("periodic")                          \
                                    .Attr<double>("origin0")                            \
                                    .Attr<double>("origin1")                            \
                                    .Attr<double>("origin2")                            \
                                    .Attr<double>("size0")                              \
                                    .Attr<double>("size1")                              \
                                    .Attr<double>("size2")                              \
                                    .Ret<ffi::Buffer<ffi::S32>>()                       \
                                    .Ret<ffi::Buffer<ffi::S32>>())

JAXSPH_LIST(jaxsph_list_rows_f64, ffi::F64);
JAXSPH_LIST(jaxsph_list_rows_f32, ffi::F32);

#define JAXSPH_MOVED(NAME, DT)                                                           \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(NAME, Moved<DT>,                                        \
                                ffi::Ffi::Bind()                                        \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                             \
                                    .Attr<int64_t>("periodic")                          \
                                    .Attr<double>("half_skin")                          \
                                    .Ret<ffi::Buffer<ffi::S32>>())

JAXSPH_MOVED(jaxsph_moved_f64, ffi::F64);
JAXSPH_MOVED(jaxsph_moved_f32, ffi::F32);
