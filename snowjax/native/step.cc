// One leapfrog step of the contact table as one XLA FFI custom call (CPU).
//
// The arithmetic of snowjax.forces.pair_law and of snowjax.step's leapfrog update, over the
// owned slots of the [K, R] table (each pair once, from its owner's end, with the values of the
// XLA step's canonical order, its force added to both ends). It differs from the XLA step only in rounding: the order of the per-disk sums, and
// reciprocals where the XLA step divides. Loops are branch-free so that GCC vectorises them.
// tests/test_native.py checks both steps against each other; the layout: docs/PERFORMANCE.md.
#include <pthread.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstring>
#include <functional>
#include <mutex>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// Params vector layout (snowjax.native.PARAM_FIELDS).
enum P {
  kE, kEb, kKappa, kMuP, kMuG, kBetaN, kBetaS, kFa, kSigmaB, kTauRatio, kGx, kGy, kWidth, kNP
};

// exp(x) as branch-free arithmetic, so that the smooth rule's loop vectorises (glibc's scalar
// exp does not): x = k ln 2 + r with |r| <= ln 2 / 2, a Taylor polynomial in r (degree 7 for
// float, 13 for double: truncation below 1 ulp), times 2^k built in the exponent bits.
template <typename T> struct ExpConst;
template <> struct ExpConst<float> {
  using I = int32_t;
  static constexpr int kMant = 23, kBias = 127;
  static constexpr float kLo = -87.0f, kHi = 88.0f;
};
template <> struct ExpConst<double> {
  using I = int64_t;
  static constexpr int kMant = 52, kBias = 1023;
  static constexpr double kLo = -708.0, kHi = 709.0;
};

// sum_{d <= degree} r^d / d!: float by Estrin's scheme (4 dependent steps instead of Horner's
// 7, the smooth rule's loop is latency-bound), double by Horner; no division either way
inline float taylor_exp(float r) {
  const float r2 = r * r, r4 = r2 * r2;
  const float p23 = float(1.0 / 2) + float(1.0 / 6) * r;
  const float p45 = float(1.0 / 24) + float(1.0 / 120) * r;
  const float p67 = float(1.0 / 720) + float(1.0 / 5040) * r;
  return 1.0f + ((r + r2 * p23) + r4 * (p45 + r2 * p67));  // the 1 last: the smallest rounding
}
inline double taylor_exp(double r) {
  double c[14];
  c[0] = 1.0;
  for (int d = 1; d <= 13; ++d) c[d] = c[d - 1] / d;  // constants: folded at compile time
  double p = c[13];
  for (int d = 12; d >= 0; --d) p = p * r + c[d];
  return p;
}

template <typename T>
inline T exp_(T x) {
  using C = ExpConst<T>;
  using I = typename C::I;
  x = x < T(C::kLo) ? T(C::kLo) : (x > T(C::kHi) ? T(C::kHi) : x);
  const T k = std::rint(x * T(1.4426950408889634));
  const T r = (x - k * T(0.693145751953125)) - k * T(1.428606820309417232e-6);
  const T p = taylor_exp(r);
  const I bits = (I(k) + I(C::kBias)) << C::kMant;
  T scale;
  std::memcpy(&scale, &bits, sizeof(T));
  return p * scale;
}

template <typename T>
T sigmoid(T x) {
  // jax.nn.sigmoid lowers to XLA's logistic: 1 / (1 + exp(-x))
  return T(1) / (T(1) + exp_(-x));
}

struct Options {
  double dt, length, max_overlap, moment_factor;
  int64_t ball, bond_dashpot, dp_mode, after_breakage, interval, rule;
  int64_t nan_bit, overlap_bit, n_bands, zone_bands;
  double ground_ratio;
};

// The table's rows are cut into kBlocks fixed blocks of consecutive rows, each with its own
// sums of the forces on the other ends: one member's blocks can run on several threads, and
// the sums' order (so the rounding) is the same whatever the thread count.
constexpr int64_t kBlocks = 2;

// Scratch reused across calls (one set per thread and type): no allocation per step.
// a compacted column's arrays (see PairRows): 14 values per slot, and 5 + 5 history columns
constexpr int kCompactFirst = 21 + 3 * kBlocks, kCompactArrays = 24;

template <typename T>
std::vector<T>& scratch(int which, int64_t size) {
  thread_local std::vector<T> buffers[kCompactFirst + kCompactArrays];
  std::vector<T>& b = buffers[which];
  if (int64_t(b.size()) < size) b.resize(size);
  return b;
}

// snowjax.neighbors.displacement_criterion of the displacement disp [n, 2] [m]: the larger
// of the flowing pairs' bound (twice the largest residual of a flowing disk, its displacement
// less its band's mean x displacement, plus the largest jump of that mean between adjacent
// bands of flowing disks) and ground_ratio times the largest displacement of a flowing disk
// within zone_bands bands of a fixed one.
template <typename T>
T Criterion(int64_t n, int64_t n_bands, int64_t zone_bands, T ground_ratio, const T* disp,
            const T* mob, const int32_t* band) {
  std::vector<T>& total = scratch<T>(19, n_bands);
  std::vector<T>& count = scratch<T>(20, n_bands);
  std::vector<T>& fixed = scratch<T>(18, n_bands);
  std::vector<T>& near = scratch<T>(17, n_bands);
  std::fill(total.begin(), total.begin() + n_bands, T(0));
  std::fill(count.begin(), count.begin() + n_bands, T(0));
  std::fill(fixed.begin(), fixed.begin() + n_bands, T(0));
  // each band's sums in disk order, as a histogram would add them, but in registers while
  // consecutive disks share a band (they mostly do: disks are numbered bottom up), so that
  // the adds do not wait on a store to the same band's slot
  if (n > 0) {
    int32_t cur = band[0];
    T t = T(0), c = T(0), f = T(0);
    for (int64_t d = 0; d < n; ++d) {
      const int32_t b = band[d];
      if (b != cur) {
        total[cur] = t, count[cur] = c, fixed[cur] = f;
        cur = b, t = total[b], c = count[b], f = fixed[b];
      }
      t += mob[d] != T(0) ? disp[2 * d] : T(0);
      c += mob[d];
      f += T(1) - mob[d];
    }
    total[cur] = t, count[cur] = c, fixed[cur] = f;
  }
  for (int64_t b = 0; b < n_bands; ++b) total[b] = total[b] / (count[b] > T(1) ? count[b] : T(1));
  for (int64_t b = 0; b < n_bands; ++b) {  // within zone_bands of a band with a fixed disk
    T hit = T(0);
    for (int64_t o = std::max<int64_t>(0, b - zone_bands);
         o <= std::min<int64_t>(n_bands - 1, b + zone_bands); ++o)
      hit = fixed[o] > T(0) ? T(1) : hit;
    near[b] = hit;
  }
  // max sqrt(r2) = sqrt(max r2) exactly: sqrt is monotonic
  // (r2 >= 0, so a max over a kind's disks equals a max over all with the others as 0; as a
  // plain max reduction the loop vectorises)
  T r2_mobile = T(0), d2_ground = T(0), adj = T(0);
  const T* const mean = total.data();
  const T* const zone = near.data();
#pragma omp simd reduction(max : r2_mobile, d2_ground)
  for (int64_t d = 0; d < n; ++d) {
    const bool m = mob[d] != T(0);
    const T dx0 = disp[2 * d], dy0 = disp[2 * d + 1];  // loaded unconditionally: it vectorises
    const T dx = m ? dx0 : T(0), dy = m ? dy0 : T(0);
    const int32_t b = band[d];
    const T rx = dx - mean[b];
    const T r2 = rx * rx + dy * dy;
    const T r2m = m ? r2 : T(0);
    const T g2 = (m & (zone[b] != T(0))) ? dx * dx + dy * dy : T(0);
    r2_mobile = r2m > r2_mobile ? r2m : r2_mobile;
    d2_ground = g2 > d2_ground ? g2 : d2_ground;
  }
  for (int64_t b = 0; b + 1 < n_bands; ++b) {
    const T a = std::abs(total[b + 1] - total[b]);
    adj = count[b] > T(0) && count[b + 1] > T(0) && a > adj ? a : adj;
  }
  const T flow = T(2) * std::sqrt(r2_mobile) + adj;
  const T ground = std::sqrt(d2_ground) * ground_ratio;
  return flow > ground ? flow : ground;
}

// A persistent pool of worker threads: Run(count, threads, fn) calls fn(i) for every i < count
// on the caller and threads - 1 workers, items taken in turn from a shared counter. A step of
// one member forks and joins once per step, so an idle worker spins for kSpinUs microseconds
// (longer than the work between two steps) before it sleeps, and the caller spins while the
// last items finish. One parallel call at a
// time; a forked child (Dask, multiprocessing) gets a fresh pool, since the parent's threads do
// not exist there.
class Pool {
 public:
  static Pool& Get() {
    static std::once_flag once;
    std::call_once(once, [] { pthread_atfork(nullptr, nullptr, [] { instance_ = nullptr; }); });
    if (instance_ == nullptr) instance_ = new Pool();  // the old one (if forked) is left alone
    return *instance_;
  }

  template <typename F>
  void Run(int64_t count, int64_t threads, F&& fn) {
    threads = std::min<int64_t>(threads, count);
    if (threads <= 1) {
      for (int64_t i = 0; i < count; ++i) fn(i);
      return;
    }
    std::lock_guard<std::mutex> one_call(call_);
    while (int64_t(workers_.size()) < threads - 1) {
      const int64_t id = int64_t(workers_.size());
      workers_.emplace_back([this, id] { Work(id); });
      workers_.back().detach();
    }
    const std::function<void(int64_t)> task = [&fn](int64_t i) { fn(i); };
    fn_ = &task;
    count_ = count;
    next_.store(0, std::memory_order_relaxed);
    helpers_.store(threads - 1, std::memory_order_relaxed);
    pending_.store(threads - 1, std::memory_order_relaxed);
    generation_.fetch_add(1, std::memory_order_release);
    {
      std::lock_guard<std::mutex> g(m_);  // a worker checks the generation under m_ to sleep
      if (sleepers_ > 0) wake_.notify_all();
    }
    Drain();
    while (pending_.load(std::memory_order_acquire) != 0) Relax();
    fn_ = nullptr;
  }

 private:
  static constexpr int64_t kSpinUs = 200;

  static void Relax() {
#if defined(__x86_64__) || defined(__i386__)
    __builtin_ia32_pause();
#endif
  }

  void Drain() {
    for (int64_t i = next_.fetch_add(1); i < count_; i = next_.fetch_add(1)) (*fn_)(i);
  }

  void Work(int64_t id) {
    uint64_t seen = 0;
    for (;;) {
      uint64_t g = generation_.load(std::memory_order_acquire);
      const auto until = std::chrono::steady_clock::now() + std::chrono::microseconds(kSpinUs);
      for (int spin = 1; g == seen; ++spin) {
        Relax();
        g = generation_.load(std::memory_order_acquire);
        if (spin % 64 == 0 && std::chrono::steady_clock::now() > until) break;
      }
      if (g == seen) {
        std::unique_lock<std::mutex> l(m_);
        ++sleepers_;
        wake_.wait(l, [&] { return generation_.load(std::memory_order_acquire) != seen; });
        --sleepers_;
        g = generation_.load(std::memory_order_acquire);
      }
      seen = g;
      if (id >= helpers_.load(std::memory_order_relaxed)) continue;  // not needed this call
      Drain();
      pending_.fetch_sub(1, std::memory_order_release);
    }
  }

  static inline Pool* instance_ = nullptr;
  std::mutex call_, m_;
  std::condition_variable wake_;
  std::vector<std::thread> workers_;
  const std::function<void(int64_t)>* fn_ = nullptr;
  int64_t count_ = 0, sleepers_ = 0;
  std::atomic<int64_t> next_{0}, helpers_{0}, pending_{0};
  std::atomic<uint64_t> generation_{0};
};

// One run of pair slots, each array indexed by slot: the owner's values (per disk, or gathered
// for a compacted column), the other end's (gathered), the table's column and its history.
template <typename T>
struct Slots {
  const T *X, *Y, *VX, *VY, *W, *RAD, *M, *MOB;  // the owner's
  const T* RI;  // the owner's index as T (compacted slots only)
  const T *OX, *OY, *OVX, *OVY, *OW, *ORAD, *OMASS, *OMOB;  // the other end's
  const int32_t* nb;  // the other end's index (padding: n)
  const T* hi[5];
  T* ho[5];
  T *SX, *SY, *ST;  // the owner's sums, added to
  T *FX, *FY, *TA;  // the other end's shares, written
};

// The pair law over slots [s0, s1): branch-free with contiguous loads, so that it vectorises.
// Returns the largest overlap ratio. Its inputs are values copied into locals, not a lambda's
// captures: GCC reloads a captured reference in every iteration (the loop's stores might
// alias it), and the loop then does not vectorise.
template <typename T, bool SMOOTH, bool BOND_DASHPOT, bool COMPACT>
T Law(const Options& o, const T* par, int32_t step, int32_t n32, int32_t s0, int32_t s1,
      const Slots<T> a) {
  const T dt = T(o.dt), L = T(o.length), half = T(0.5), two = T(2), zero = T(0);
  const T floor_ = T(1e-6), eps = T(1e-9), eps2 = T(1e-9 * 1e-9);
  const T E = par[kE], Eb = par[kEb], kappa = par[kKappa], mu_p = par[kMuP], mu_g = par[kMuG];
  const T beta_n = par[kBetaN], beta_s = par[kBetaS], Fa = par[kFa], sigma_b = par[kSigmaB];
  const T tau_b = par[kTauRatio] * sigma_b, w = par[kWidth];
  const T mf = T(o.moment_factor), two_thirds = T(2.0 / 3.0);
  const T inv_L = T(1) / L, inv_kappa = T(1) / kappa, root_inv_kappa = std::sqrt(inv_kappa);
  // the smooth rule's divisions by constants as products (within 1 ulp of the XLA step's)
  const T inv_sigma_b = T(1) / sigma_b, inv_tau_b = T(1) / tau_b, inv_Fa = T(1) / Fa;
  const T inv_w = T(1) / w;
  const bool form_now = o.interval <= 1 || (step % o.interval) == 0;
  const bool ball = o.ball != 0, bond_dashpot = BOND_DASHPOT;
  const bool clamp_fn = o.dp_mode == 1 || o.dp_mode == 3;
  const bool no_slip_damp = o.dp_mode == 2 || o.dp_mode == 3;
  const bool after_breakage = o.after_breakage != 0;
  const T *const X = a.X, *const Y = a.Y, *const VX = a.VX, *const VY = a.VY, *const W = a.W;
  const T *const RAD = a.RAD, *const M = a.M, *const MOB = a.MOB, *const RI = a.RI;
  const T *const OX = a.OX, *const OY = a.OY, *const OVX = a.OVX, *const OVY = a.OVY;
  const T *const OW = a.OW, *const ORAD = a.ORAD, *const OMASS = a.OMASS, *const OMOB = a.OMOB;
  const int32_t* const nb = a.nb;
  const T *const HI0 = a.hi[0], *const HI1 = a.hi[1], *const HI2 = a.hi[2];
  const T *const HI3 = a.hi[3], *const HI4 = a.hi[4];
  T *const HO0 = a.ho[0], *const HO1 = a.ho[1], *const HO2 = a.ho[2], *const HO3 = a.ho[3];
  T *const HO4 = a.ho[4];
  T *const SX = a.SX, *const SY = a.SY, *const ST = a.ST;
  T *const FX = a.FX, *const FY = a.FY, *const TA = a.TA;
  T max_ratio = zero;
#pragma omp simd reduction(max : max_ratio)
  for (int32_t i = s0; i < s1; ++i) {
      // indices as T (exact below 2^24 disks), so that every mask has the width of T
      const T fj = T(nb[i]);
      const bool valid = (fj < T(n32)) & (fj >= zero);
      // The law runs from the owner's end (o: the other end). The XLA step's canonical order
      // puts the lower index at end a; from the other end every difference and every vector
      // built from one is exactly its negative (IEEE rounding is sign-symmetric: the minimum
      // image's rint too), and every sum or product of the two ends' values is the same
      // (commutative), so the canonical values are sgn times the owner's: bit for bit, with
      // one sign instead of a select per value.
      const bool first = (COMPACT ? RI[i] : T(i)) < fj;  // the owner is end a
      const T sgn = first ? T(1) : T(-1);
      T bx = X[i] - OX[i];
      bx = bx - L * std::rint(bx * inv_L);
      const T by = Y[i] - OY[i];
      // --- kinematics
      const T sq = bx * bx + by * by;
      const T root = std::sqrt(sq);
      const T dist = sq > eps2 ? root : eps;
      const T inv_dist = T(1) / dist;
      const T nx = bx * inv_dist, ny = by * inv_dist, tx = -ny, ty = nx;
      // here a and i name the owner's values, b and j the other end's
      const T ra = RAD[i], rb = ORAD[i];
      const T overlap = (ra + rb) - dist;
      const T arm_i = ra - half * overlap, arm_j = rb - half * overlap;
      const T wa = W[i], wb = OW[i];
      const T spin = arm_i * wa + arm_j * wb;
      const T vrx = (VX[i] - OVX[i]) - spin * tx;
      const T vry = (VY[i] - OVY[i]) - spin * ty;
      const T v_n = vrx * nx + vry * ny, v_t = vrx * tx + vry * ty;
      // --- linear contact
      const T ma = M[i], mb = OMASS[i];
      const T mob_a = MOB[i], mob_b = OMOB[i];  // 1 or 0
      const bool ground = mob_a * mob_b == zero;
      const bool touching = (overlap > zero) & valid;
      const T rmin = ra < rb ? ra : rb;
      const T inv_sum = T(1) / (ra + rb);
      const T k_n = E * two * rmin * inv_sum;
      const T k_s = k_n * inv_kappa;
      const T m_red = ma * mb / (ma + mb);
      const T m_c = (ball & ground) ? (mob_a != zero ? ma : mb) : m_red;
      const T area = two * rmin;
      const T inertia_b = two_thirds * (rmin * rmin * rmin);
      const T kbn = Eb * inv_sum;
      const T kbs = kbn * inv_kappa;
      const T gk_n = kbn * area, gk_s = kbs * area, gk_rot = kbn * inertia_b;
      const T bond_old = HI1[i];
      const T k_n_damp = bond_dashpot ? k_n + bond_old * gk_n : k_n;
      const T k_s_damp = bond_dashpot ? k_s + bond_old * gk_s : k_s;
      const T fn_spring = touching ? k_n * (overlap > zero ? overlap : zero) : zero;
      const T root_n = std::sqrt(m_c * k_n_damp);
      const T fn_damp = -(two * beta_n * root_n) * v_n;
      T fn = touching ? fn_spring + fn_damp : zero;
      fn = clamp_fn & (fn < zero) ? zero : fn;
      const T mu = ground ? mu_g : mu_p;
      const T trial = HI0[i] - k_s * v_t * dt;
      const T limit = mu * fn_spring;
      const bool slip = std::abs(trial) > limit;
      const T capped = slip ? std::copysign(limit, trial) : trial;  // slip: trial != 0
      const T fs_spring = touching ? capped : zero;
      const bool sliding = slip & touching;
      // sqrt(m_c k_s) = sqrt(m_c k_n / kappa) without a second root unless bonds add stiffness
      const T root_s = bond_dashpot ? std::sqrt(m_c * k_s_damp) : root_n * root_inv_kappa;
      T fs_damp = -(two * beta_s * root_s) * v_t;
      fs_damp = no_slip_damp & sliding ? zero : fs_damp;
      const T fs = touching ? fs_spring + fs_damp : zero;
      // --- parallel bond
      const T fb_n = HI2[i] - gk_n * v_n * dt;
      const T fb_s = HI3[i] - gk_s * v_t * dt;
      const T m_b = HI4[i] - gk_rot * (sgn * (wa - wb)) * dt;  // canonical: a's minus b's
      const T inv_rmin = T(1) / rmin, inv_area = half * inv_rmin;
      // R_b / I_b = 1.5 / R_b^2
      const T sigma = -fb_n * inv_area + mf * std::abs(m_b) * (T(1.5) * inv_rmin * inv_rmin);
      const T tau = std::abs(fb_s) * inv_area;
      const T cf = std::sqrt(fn * fn + fs * fs);
      T surv, form;
      if constexpr (SMOOTH) {
        surv = sigmoid((T(1) - sigma * inv_sigma_b) * inv_w) *
               sigmoid((T(1) - tau * inv_tau_b) * inv_w);
        form = sigmoid((cf * inv_Fa - T(1)) * inv_w);
      } else {
        surv = (sigma < sigma_b) & (tau < tau_b) ? T(1) : zero;
        form = cf > Fa ? T(1) : zero;
      }
      T kept = bond_old < surv ? bond_old : surv;
      kept = valid ? kept : zero;
      T formed = touching & !ground ? form : zero;
      kept = kept > floor_ ? kept : zero;
      formed = after_breakage ? formed * (T(1) - (bond_old - kept)) : formed;
      formed = form_now ? formed : zero;
      formed = formed > floor_ ? formed : zero;
      const T bond = kept > formed ? kept : formed;
      // --- outputs (padding: zero)
      const T scale = kept > zero ? T(1) : zero;
      HO0[i] = fs_spring;
      HO1[i] = bond;
      HO2[i] = scale * fb_n;
      HO3[i] = scale * fb_s;
      HO4[i] = scale * m_b;
      const T f_normal = fn + kept * fb_n, f_shear = fs + kept * fb_s, m_now = kept * m_b;
      const T ratio = valid ? overlap * inv_rmin : zero;
      max_ratio = ratio > max_ratio ? ratio : max_ratio;
      // the owner's share (row i, contiguous) here; the other end's in pass 2. The bond's
      // moment acts on end a as +m_now: on the owner as sgn m_now.
      const T fx_p = valid ? f_normal * nx + f_shear * tx : zero;
      const T fy_p = valid ? f_normal * ny + f_shear * ty : zero;
      const T m_own = sgn * m_now;
      const T tq_i = valid ? -arm_i * f_shear + m_own : zero;
      const T tq_o = valid ? -arm_j * f_shear - m_own : zero;
      SX[i] += fx_p;
      SY[i] += fy_p;
      ST[i] += tq_i;
      FX[i] = -fx_p;
      FY[i] = -fy_p;
      TA[i] = tq_o;
  }
  return max_ratio;
}

// What one block of the table's rows reads and writes.
template <typename T>
struct Rows {
  const T *X, *Y, *VX, *VY, *MOB, *omg, *rad, *mass;  // per disk
  const int32_t* nbr;  // the table [K, R], its copies of the other ends' constants, its history
  const T *nb_rad, *nb_mass;
  const bool* nb_mob;
  const T* const* hist;
  T* const* hist_o;
  T *fx_sum, *fy_sum, *t_sum;  // the owners' sums (each block writes its own rows)
  T *ax, *ay, *at;  // this block's own sums of the other ends' shares
};

// A column whose span holds fewer listed pairs than this fraction of its rows is compacted:
// its pairs are gathered into consecutive slots, stepped, and scattered back, so that the
// law skips its padding.
constexpr double kCompactBelow = 0.5;

// The pair law over rows [i0, i1) of every column of the table: the owners' shares into the
// shared sums, the other ends' into the block's own. Returns the largest overlap ratio.
template <typename T, bool SMOOTH, bool BOND_DASHPOT>
T PairRows(const Options& o, const T* par, int32_t step, int64_t n, int64_t K, int64_t R,
           int32_t i0, int32_t i1, const Rows<T> rows) {
  const T zero = T(0);
  const T *const X = rows.X, *const Y = rows.Y, *const VX = rows.VX, *const VY = rows.VY;
  const T *const MOB = rows.MOB, *const omg = rows.omg, *const rad = rows.rad;
  const T* const mass = rows.mass;
  const int32_t* const nbr = rows.nbr;
  const T *const nb_rad = rows.nb_rad, *const nb_mass = rows.nb_mass;
  const bool* const nb_mob = rows.nb_mob;
  T *const fx_sum = rows.fx_sum, *const fy_sum = rows.fy_sum, *const t_sum = rows.t_sum;
  T *const ax = rows.ax, *const ay = rows.ay, *const at = rows.at;
  const int32_t n32 = int32_t(n);
  std::fill(ax, ax + n, zero);
  std::fill(ay, ay + n, zero);
  std::fill(at, at + n, zero);
  // this thread's slot arrays: the other ends' gathers and shares (dense: indexed by row)
  T* FX = scratch<T>(3, R).data();
  T* FY = scratch<T>(4, R).data();
  T* TA = scratch<T>(5, R).data();
  T* OX = scratch<T>(11, R).data();
  T* OY = scratch<T>(12, R).data();
  T* OVX = scratch<T>(13, R).data();
  T* OVY = scratch<T>(14, R).data();
  T* OW = scratch<T>(15, R).data();
  T* OMOB = scratch<T>(16, R).data();
  // and a compacted column's: the owner's gathers, its index, the table's values, the sums
  T* c[kCompactArrays];
  for (int q = 0; q < kCompactArrays; ++q) c[q] = scratch<T>(kCompactFirst + q, R).data();
  int32_t* rows_of = scratch<int32_t>(0, R).data();
  int32_t* c_nb = scratch<int32_t>(1, R).data();
  T max_ratio = zero;
  for (int64_t k = 0; k < K; ++k) {
    const int32_t* nb = nbr + k * R;
    const T* ORAD = nb_rad + k * R;  // the table's copies of the other end's constants
    const T* OMASS = nb_mass + k * R;
    const bool* omob = nb_mob + k * R;
    const T* hist[5];
    T* hist_o[5];
    for (int q = 0; q < 5; ++q) hist[q] = rows.hist[q] + k * R, hist_o[q] = rows.hist_o[q] + k * R;
    // the rows [lo, hi) between this column's first and last listed pair in [i0, i1): the
    // padding outside them gets the law's outputs for padding (zeros) without the law. The
    // table lists a disk's pairs in its first columns, so its last columns are mostly padding.
    int32_t lo = i0, hi = i1;
    while (lo < hi && uint32_t(nb[lo]) >= uint32_t(n32)) ++lo;
    while (hi > lo && uint32_t(nb[hi - 1]) >= uint32_t(n32)) --hi;
    // in place (the history's buffers aliased), the padding already holds zeros: every
    // producer of a history (allocation, rebuild, both steps) writes zeros there
    bool in_place = true;
    for (int q = 0; q < 5; ++q) in_place &= hist[q] == hist_o[q];
    if (!in_place)
      for (T* out : hist_o) {
        std::fill(out + i0, out + lo, zero);
        std::fill(out + hi, out + i1, zero);
      }
    int32_t count = 0;
    for (int32_t i = lo; i < hi; ++i) count += uint32_t(nb[i]) < uint32_t(n32) ? 1 : 0;
    if (count >= kCompactBelow * (hi - lo)) {  // dense: every row of the span
      for (int32_t i = lo; i < hi; ++i) {  // gather the other ends (padding: n)
        const int32_t j = uint32_t(nb[i]) < uint32_t(n32) ? nb[i] : n32 - 1;
        OX[i] = X[j]; OY[i] = Y[j]; OVX[i] = VX[j]; OVY[i] = VY[j]; OW[i] = omg[j];
        OMOB[i] = omob[i] ? T(1) : zero;  // as T: the law loop's masks have the width of T
      }
      const Slots<T> a{X, Y, VX, VY, omg, rad, mass, MOB, nullptr, OX, OY, OVX, OVY, OW, ORAD,
                       OMASS, OMOB, nb, {hist[0], hist[1], hist[2], hist[3], hist[4]},
                       {hist_o[0], hist_o[1], hist_o[2], hist_o[3], hist_o[4]},
                       fx_sum, fy_sum, t_sum, FX, FY, TA};
      const T r = Law<T, SMOOTH, BOND_DASHPOT, false>(o, par, step, n32, lo, hi, a);
      max_ratio = r > max_ratio ? r : max_ratio;
      // the other end's share (padding adds zeros to disk n - 1), branch-free
      for (int32_t i = lo; i < hi; ++i) {
        const int32_t j = uint32_t(nb[i]) < uint32_t(n32) ? nb[i] : n32 - 1;
        ax[j] += FX[i]; ay[j] += FY[i]; at[j] += TA[i];
      }
      continue;
    }
    // compacted: the listed pairs' rows, in order, and their values in consecutive slots
    int32_t m = 0;
    for (int32_t i = lo; i < hi; ++i) {
      rows_of[m] = i;
      m += uint32_t(nb[i]) < uint32_t(n32) ? 1 : 0;
    }
    T *const CX = c[0], *const CY = c[1], *const CVX = c[2], *const CVY = c[3], *const CW = c[4];
    T *const CR = c[5], *const CM = c[6], *const CMOB = c[7], *const CRI = c[8];
    T *const CORAD = c[9], *const COMASS = c[10];
    T *const CSX = c[11], *const CSY = c[12], *const CST = c[13];
    T* const* const CH = c + 14;  // the history, in and out
    T* const* const CHO = c + 19;
    for (int32_t s = 0; s < m; ++s) {
      const int32_t i = rows_of[s], j = nb[i];
      CX[s] = X[i]; CY[s] = Y[i]; CVX[s] = VX[i]; CVY[s] = VY[i]; CW[s] = omg[i];
      CR[s] = rad[i]; CM[s] = mass[i]; CMOB[s] = MOB[i]; CRI[s] = T(i);
      OX[s] = X[j]; OY[s] = Y[j]; OVX[s] = VX[j]; OVY[s] = VY[j]; OW[s] = omg[j];
      OMOB[s] = omob[i] ? T(1) : zero;
      CORAD[s] = ORAD[i]; COMASS[s] = OMASS[i]; c_nb[s] = j;
      for (int q = 0; q < 5; ++q) CH[q][s] = hist[q][i];
      CSX[s] = zero; CSY[s] = zero; CST[s] = zero;
    }
    const Slots<T> a{CX, CY, CVX, CVY, CW, CR, CM, CMOB, CRI, OX, OY, OVX, OVY, OW, CORAD,
                     COMASS, OMOB, c_nb, {CH[0], CH[1], CH[2], CH[3], CH[4]},
                     {CHO[0], CHO[1], CHO[2], CHO[3], CHO[4]},
                     CSX, CSY, CST, FX, FY, TA};
    const T r = Law<T, SMOOTH, BOND_DASHPOT, true>(o, par, step, n32, 0, m, a);
    max_ratio = r > max_ratio ? r : max_ratio;
    if (!in_place)
      for (T* out : hist_o) std::fill(out + lo, out + hi, zero);
    for (int32_t s = 0; s < m; ++s) {  // back to the rows, in row order as the dense path
      const int32_t i = rows_of[s], j = c_nb[s];
      for (int q = 0; q < 5; ++q) hist_o[q][i] = CHO[q][s];
      fx_sum[i] += CSX[s]; fy_sum[i] += CSY[s]; t_sum[i] += CST[s];
      ax[j] += FX[s]; ay[j] += FY[s]; at[j] += TA[s];
    }
  }
  return max_ratio;
}

template <typename T, bool SMOOTH, bool BOND_DASHPOT>
int32_t Step(const Options& o, int64_t n, int64_t K, int64_t R, const T* pos, const T* vel,
             const T* omg, const T* disp, const T* rad, const T* mass, const T* inert,
             const int32_t* mobile, const int32_t* nbr, const T* nb_rad, const T* nb_mass,
             const bool* nb_mob, const T* const* hist, const T* par,
             int32_t step, const int32_t* band, T* pos_o, T* vel_o, T* omg_o, T* disp_o,
             T* const* hist_o, T* criterion, int64_t block_threads) {
  const T dt = T(o.dt), L = T(o.length), zero = T(0), inv_L = T(1) / L;
  // shared by the blocks: the owners' sums, the per-disk columns (structure of arrays), and
  // each block's sums of the other ends' shares
  T* fx_sum = scratch<T>(0, n).data();
  T* fy_sum = scratch<T>(1, n).data();
  T* t_sum = scratch<T>(2, n).data();
  T* X = scratch<T>(6, n).data();
  T* Y = scratch<T>(7, n).data();
  T* VX = scratch<T>(8, n).data();
  T* VY = scratch<T>(9, n).data();
  T* MOB = scratch<T>(10, n).data();
  T* acc[kBlocks][3];
  for (int64_t b = 0; b < kBlocks; ++b)
    for (int c = 0; c < 3; ++c) acc[b][c] = scratch<T>(int(21 + 3 * b + c), n).data();
#pragma omp simd
  for (int64_t d = 0; d < n; ++d) {
    X[d] = pos[2 * d]; Y[d] = pos[2 * d + 1]; VX[d] = vel[2 * d]; VY[d] = vel[2 * d + 1];
    MOB[d] = mobile[d] != 0 ? T(1) : zero;
    fx_sum[d] = zero; fy_sum[d] = zero; t_sum[d] = zero;
  }
  T ratios[kBlocks];
  const int32_t R32 = int32_t(R), n32 = int32_t(n);
  auto block = [&](int64_t blk) {  // rows [i0, i1) of the table
    const Rows<T> rows{X, Y, VX, VY, MOB, omg, rad, mass, nbr, nb_rad, nb_mass, nb_mob, hist,
                       hist_o, fx_sum, fy_sum, t_sum, acc[blk][0], acc[blk][1], acc[blk][2]};
    ratios[blk] = PairRows<T, SMOOTH, BOND_DASHPOT>(o, par, step, n, K, R,
                                                    int32_t(blk * R / kBlocks),
                                                    int32_t((blk + 1) * R / kBlocks), rows);
  };
  Pool::Get().Run(kBlocks, block_threads, block);
  T max_ratio = zero;
  for (int64_t b = 0; b < kBlocks; ++b) max_ratio = ratios[b] > max_ratio ? ratios[b] : max_ratio;
  for (int64_t b = 0; b < kBlocks; ++b) {  // the blocks' sums, in block order
    const T *const ax = acc[b][0], *const ay = acc[b][1], *const at = acc[b][2];
#pragma omp simd
    for (int64_t d = 0; d < n; ++d) {
      fx_sum[d] += ax[d]; fy_sum[d] += ay[d]; t_sum[d] += at[d];
    }
  }
  T bad = zero, below = zero;
  const T gx = par[kGx], gy = par[kGy];
#pragma omp simd reduction(+ : bad, below)
  for (int32_t d = 0; d < n32; ++d) {
    const bool mob = MOB[d] != zero;
    const bool rowed = d < R32;  // disks beyond the table's rows get no force (as the XLA step)
    const T fxd = rowed ? fx_sum[d] : zero, fyd = rowed ? fy_sum[d] : zero;
    const T td = rowed ? t_sum[d] : zero;
    const T inv_m = T(1) / mass[d];
    const T ax = fxd * inv_m + gx, ay = fyd * inv_m + gy;
    const T alpha = td / inert[d];
    const T vx = mob ? VX[d] + dt * ax : zero, vy = mob ? VY[d] + dt * ay : zero;
    const T wn = mob ? omg[d] + dt * alpha : zero;
    const T dx = dt * vx, dy = dt * vy;
    T x = X[d] + dx;
    x = x - L * std::floor(x * inv_L);
    const T y = Y[d] + dy;
    pos_o[2 * d] = x; pos_o[2 * d + 1] = y;
    vel_o[2 * d] = vx; vel_o[2 * d + 1] = vy;
    omg_o[d] = wn;
    disp_o[2 * d] = disp[2 * d] + dx; disp_o[2 * d + 1] = disp[2 * d + 1] + dy;
    // x - x is 0 for a finite x and NaN for inf or NaN
    const T probe = (x - x) + (y - y) + (vx - vx) + (vy - vy);
    bad += probe == zero ? zero : T(1);
    below += (mob & (y < zero)) ? T(1) : zero;
  }
  int32_t err = 0;
  if (bad > zero) err |= int32_t(o.nan_bit);
  if (max_ratio > T(o.max_overlap) || below > zero) err |= int32_t(o.overlap_bit);
  criterion[0] = Criterion<T>(n, o.n_bands, o.zone_bands, T(o.ground_ratio), disp_o, MOB, band);
  return err;
}

ffi::Error StepImpl(ffi::AnyBuffer pos, ffi::AnyBuffer vel, ffi::AnyBuffer omg,
                    ffi::AnyBuffer disp, ffi::AnyBuffer rad, ffi::AnyBuffer mass,
                    ffi::AnyBuffer inert, ffi::Buffer<ffi::S32> mobile,
                    ffi::Buffer<ffi::S32> nbr, ffi::AnyBuffer nb_rad, ffi::AnyBuffer nb_mass,
                    ffi::Buffer<ffi::PRED> nb_mob, ffi::AnyBuffer h0, ffi::AnyBuffer h1,
                    ffi::AnyBuffer h2, ffi::AnyBuffer h3, ffi::AnyBuffer h4, ffi::AnyBuffer par,
                    ffi::Buffer<ffi::S32> step, ffi::Buffer<ffi::S32> band,
                    ffi::Result<ffi::AnyBuffer> pos_o,
                    ffi::Result<ffi::AnyBuffer> vel_o, ffi::Result<ffi::AnyBuffer> omg_o,
                    ffi::Result<ffi::AnyBuffer> disp_o, ffi::Result<ffi::AnyBuffer> g0,
                    ffi::Result<ffi::AnyBuffer> g1, ffi::Result<ffi::AnyBuffer> g2,
                    ffi::Result<ffi::AnyBuffer> g3, ffi::Result<ffi::AnyBuffer> g4,
                    ffi::Result<ffi::Buffer<ffi::S32>> err, ffi::Result<ffi::AnyBuffer> crit,
                    double dt, double length,
                    double max_overlap, double moment_factor, int64_t ball, int64_t bond_dashpot,
                    int64_t dp_mode, int64_t after_breakage, int64_t interval, int64_t rule,
                    int64_t nan_bit, int64_t overlap_bit, int64_t n_bands,
                    int64_t zone_bands, double ground_ratio, int64_t threads) {
  const Options o{dt, length, max_overlap, moment_factor, ball, bond_dashpot, dp_mode,
                  after_breakage, interval, rule, nan_bit, overlap_bit, n_bands, zone_bands,
                  ground_ratio};
  // Leading axes are members (vmap_method="broadcast_all": every input has them), each
  // member's arrays contiguous; they run on `threads` threads (Pool), one after the other when
  // threads is 1.
  const auto pd = pos.dimensions(), nd = nbr.dimensions();
  if (pd.size() < 2 || pd[pd.size() - 1] != 2) return ffi::Error::InvalidArgument("pos must be [..., N, 2]");
  if (nd.size() != pd.size()) return ffi::Error::InvalidArgument("nbr must be [..., K, R]");
  int64_t members = 1;
  for (size_t d = 0; d + 2 < pd.size(); ++d) members *= pd[d];
  const int64_t n = pd[pd.size() - 2], K = nd[nd.size() - 2], R = nd[nd.size() - 1];
  if (n_bands < 1) return ffi::Error::InvalidArgument("n_bands must be positive");
  if (zone_bands < 0) return ffi::Error::InvalidArgument("zone_bands must be >= 0");
  if (threads < 1) return ffi::Error::InvalidArgument("threads must be positive");
  if (members < 1) return ffi::Error::Success();
  const int64_t slots = K * R;
  auto per = [&](const auto& buf, int64_t size) { return buf.element_count() == members * size; };
  if (!per(par, kNP)) return ffi::Error::InvalidArgument("params vector size");
  if (!per(vel, 2 * n) || !per(disp, 2 * n) || !per(omg, n) || !per(rad, n) || !per(mass, n) ||
      !per(inert, n) || !per(mobile, n) || !per(band, n) || !per(step, 1))
    return ffi::Error::InvalidArgument("the per-disk arrays differ in size");
  if (!per(nb_rad, slots) || !per(nb_mass, slots) || !per(nb_mob, slots) || !per(h0, slots) ||
      !per(h1, slots) || !per(h2, slots) || !per(h3, slots) || !per(h4, slots))
    return ffi::Error::InvalidArgument("the table's [K, R] arrays differ in size");
  auto run = [&](auto zero) {  // the same call for T = float and T = double
    using T = decltype(zero);
    // the rule and the bonded dashpot as template arguments: no select computes both sides
    auto step_fn = o.rule == 0 ? (o.bond_dashpot ? Step<T, false, true> : Step<T, false, false>)
                               : (o.bond_dashpot ? Step<T, true, true> : Step<T, true, false>);
    // threads over members when there are enough of them, else over each member's blocks
    const bool by_member = members >= threads;
    const int64_t member_threads = by_member ? threads : 1, block_threads = by_member ? 1 : threads;
    Pool::Get().Run(members, member_threads, [&](int64_t m) {
      const int64_t v = 2 * n * m, d = n * m, s = slots * m;
      const T* hist[5] = {h0.typed_data<T>() + s, h1.typed_data<T>() + s,
                          h2.typed_data<T>() + s, h3.typed_data<T>() + s,
                          h4.typed_data<T>() + s};
      T* hist_o[5] = {g0->typed_data<T>() + s, g1->typed_data<T>() + s,
                      g2->typed_data<T>() + s, g3->typed_data<T>() + s,
                      g4->typed_data<T>() + s};
      err->typed_data()[m] = step_fn(
          o, n, K, R, pos.typed_data<T>() + v, vel.typed_data<T>() + v,
          omg.typed_data<T>() + d, disp.typed_data<T>() + v, rad.typed_data<T>() + d,
          mass.typed_data<T>() + d, inert.typed_data<T>() + d, mobile.typed_data() + d,
          nbr.typed_data() + s, nb_rad.typed_data<T>() + s, nb_mass.typed_data<T>() + s,
          nb_mob.typed_data() + s, hist, par.typed_data<T>() + kNP * m,
          step.typed_data()[m], band.typed_data() + d, pos_o->typed_data<T>() + v,
          vel_o->typed_data<T>() + v, omg_o->typed_data<T>() + d,
          disp_o->typed_data<T>() + v, hist_o, crit->typed_data<T>() + m, block_threads);
    });
    return ffi::Error::Success();
  };
  switch (pos.element_type()) {
    case ffi::F32:
      return run(0.0f);
    case ffi::F64:
      return run(0.0);
    default:
      return ffi::Error::InvalidArgument("snowjax_step: float32 or float64 only");
  }
}

}  // namespace

// The kernel's exp on n values, for tests of its accuracy (snowjax.native.kernel_exp)
extern "C" void SnowjaxExpF32(const float* x, float* out, int64_t n) {
  for (int64_t i = 0; i < n; ++i) out[i] = exp_(x[i]);
}
extern "C" void SnowjaxExpF64(const double* x, double* out, int64_t n) {
  for (int64_t i = 0; i < n; ++i) out[i] = exp_(x[i]);
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(
    SnowjaxStep, StepImpl,
    ffi::Ffi::Bind()
        .Arg<ffi::AnyBuffer>()  // position
        .Arg<ffi::AnyBuffer>()  // velocity
        .Arg<ffi::AnyBuffer>()  // angular velocity
        .Arg<ffi::AnyBuffer>()  // displacement
        .Arg<ffi::AnyBuffer>()  // radius
        .Arg<ffi::AnyBuffer>()  // mass
        .Arg<ffi::AnyBuffer>()  // inertia
        .Arg<ffi::Buffer<ffi::S32>>()  // mobile
        .Arg<ffi::Buffer<ffi::S32>>()  // nbr [K, R]
        .Arg<ffi::AnyBuffer>()  // nb_radius [K, R]
        .Arg<ffi::AnyBuffer>()  // nb_mass [K, R]
        .Arg<ffi::Buffer<ffi::PRED>>()  // nb_mobile [K, R]
        .Arg<ffi::AnyBuffer>()  // history: shear
        .Arg<ffi::AnyBuffer>()  // bond
        .Arg<ffi::AnyBuffer>()  // bond_normal
        .Arg<ffi::AnyBuffer>()  // bond_shear
        .Arg<ffi::AnyBuffer>()  // bond_moment
        .Arg<ffi::AnyBuffer>()  // params vector
        .Arg<ffi::Buffer<ffi::S32>>()  // step
        .Arg<ffi::Buffer<ffi::S32>>()  // band [N]
        .Ret<ffi::AnyBuffer>()
        .Ret<ffi::AnyBuffer>()
        .Ret<ffi::AnyBuffer>()
        .Ret<ffi::AnyBuffer>()
        .Ret<ffi::AnyBuffer>()
        .Ret<ffi::AnyBuffer>()
        .Ret<ffi::AnyBuffer>()
        .Ret<ffi::AnyBuffer>()
        .Ret<ffi::AnyBuffer>()
        .Ret<ffi::Buffer<ffi::S32>>()  // error bits
        .Ret<ffi::AnyBuffer>()  // criterion of the new displacement [m]
        .Attr<double>("dt")
        .Attr<double>("length")
        .Attr<double>("max_overlap")
        .Attr<double>("moment_factor")
        .Attr<int64_t>("ball")
        .Attr<int64_t>("bond_dashpot")
        .Attr<int64_t>("dp_mode")
        .Attr<int64_t>("after_breakage")
        .Attr<int64_t>("interval")
        .Attr<int64_t>("rule")
        .Attr<int64_t>("nan_bit")
        .Attr<int64_t>("overlap_bit")
        .Attr<int64_t>("n_bands")
        .Attr<int64_t>("zone_bands")
        .Attr<double>("ground_ratio")
        .Attr<int64_t>("threads"));
