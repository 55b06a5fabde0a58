// The native backend's control step as an XLA FFI handler (mjx_fable/physics/native_ffi.py builds and
// registers it): one custom call per control step steps the whole batch in C++, with no Python between
// XLA and MuJoCo.
//
// It does what native.Stepper.step_words does (the pure_callback path), bit for bit:
//   words (..., 2 nstate + (n_u + 2) w) uint32: each robot's float64 full-physics state, then its torque
//   (n_u = nu held over the substeps, or substeps * nu one row per substep), hip damping and ground
//   friction as floats of w uint32 words (w = 1: float32, 2: float64)
//   -> (..., 2 nstate + (nq + nv) w) uint32: the new state, then its qpos and qvel as those floats.
// Each robot is stepped as mujoco.rollout steps one rollout of `substeps` steps with mjSTATE_CTRL controls
// (python/mujoco/rollout.cc, _unsafe_rollout): user inputs cleared, the state set, a zero warm start, the
// warnings cleared, and a stop at the first warning (MuJoCo reset the robot), after which the state stays.
// Then the same checks: a clock that fell behind, a non-finite damping, friction, first control row or
// state gives the robot a NaN state.
//
// A Stepper (opened once per distinct model, indices, substeps and thread count, by a key the Python
// side derives from their content) owns a copy of the model, one model copy per (damping, friction)
// pair, one mjData per thread and the threads. Steppers live as long as the process.

#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstring>
#include <functional>
#include <limits>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <utility>
#include <vector>

#include <mujoco/mujoco.h>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr size_t kMaxCachedModels = 4096;  // as native.MAX_CACHED_MODELS

// Runs a job on the calling thread and `extra` worker threads at once.
class Pool {
 public:
  explicit Pool(int extra) {
    for (int i = 1; i <= extra; i++) threads_.emplace_back([this, i] { Work(i); });
  }
  ~Pool() {
    {
      std::lock_guard<std::mutex> lock(mu_);
      stop_ = true;
    }
    wake_.notify_all();
    for (auto& t : threads_) t.join();
  }
  int size() const { return static_cast<int>(threads_.size()) + 1; }

  // fn(worker) on workers 0 (this thread) .. n - 1, n <= size(); returns when all are done.
  void Run(int n, const std::function<void(int)>& fn) {
    if (n <= 1) {
      fn(0);
      return;
    }
    {
      std::lock_guard<std::mutex> lock(mu_);
      job_ = &fn;
      active_ = n;
      pending_ = n - 1;
      generation_++;
    }
    wake_.notify_all();
    fn(0);
    std::unique_lock<std::mutex> lock(mu_);
    done_.wait(lock, [this] { return pending_ == 0; });
    job_ = nullptr;
  }

 private:
  void Work(int i) {
    uint64_t seen = 0;
    for (;;) {
      const std::function<void(int)>* job;
      {
        std::unique_lock<std::mutex> lock(mu_);
        wake_.wait(lock, [&] { return stop_ || generation_ != seen; });
        if (stop_) return;
        seen = generation_;
        if (i >= active_) continue;
        job = job_;
      }
      (*job)(i);
      {
        std::lock_guard<std::mutex> lock(mu_);
        pending_--;
      }
      done_.notify_one();
    }
  }

  std::vector<std::thread> threads_;
  std::mutex mu_;
  std::condition_variable wake_, done_;
  const std::function<void(int)>* job_ = nullptr;
  uint64_t generation_ = 0;
  int active_ = 0;
  int pending_ = 0;
  bool stop_ = false;
};

struct ModelKey {
  uint64_t damping, friction;  // the bits of the doubles
  bool operator<(const ModelKey& o) const {
    return damping < o.damping || (damping == o.damping && friction < o.friction);
  }
};

uint64_t Bits(double x) {
  uint64_t b;
  std::memcpy(&b, &x, sizeof b);
  return b;
}

class Stepper {
 public:
  Stepper(const mjModel* m, std::vector<int> hip_dof, std::vector<int> friction_geoms, int substeps,
          int nthread)
      : base_(mj_copyModel(nullptr, m)),
        hip_dof_(std::move(hip_dof)),
        friction_geoms_(std::move(friction_geoms)),
        substeps_(substeps),
        pool_(nthread - 1) {
    for (int i = 0; i < nthread; i++) datas_.push_back(mj_makeData(base_));
  }
  ~Stepper() {
    for (mjData* d : datas_) mj_deleteData(d);
    for (auto& kv : models_) mj_deleteModel(kv.second);
    mj_deleteModel(base_);
  }

  ffi::Error Step(int64_t n_u, int64_t width, ffi::Buffer<ffi::U32> words,
                  ffi::Result<ffi::Buffer<ffi::U32>> out) {
    const mjModel* m = base_;
    const int nstate = mj_stateSize(m, mjSTATE_FULLPHYSICS);
    const int nu = m->nu, nq = m->nq, nv = m->nv;
    const int64_t n_bits = 2 * nstate;
    const int64_t n_in = n_bits + (n_u + 2) * width;
    const int64_t n_out = n_bits + (nq + nv) * width;
    auto dims = words.dimensions();
    if (dims.size() < 1 || dims.back() != n_in || (width != 1 && width != 2) ||
        (n_u != nu && n_u != static_cast<int64_t>(substeps_) * nu)) {
      return ffi::Error::InvalidArgument("mjx_fable native step: words of an unexpected shape");
    }
    const int64_t b = words.element_count() / n_in;
    if (out->element_count() != b * n_out) {
      return ffi::Error::InvalidArgument("mjx_fable native step: result of an unexpected shape");
    }
    const uint32_t* in = words.typed_data();
    uint32_t* res = out->typed_data();
    const bool held = n_u == nu;

    std::lock_guard<std::mutex> lock(mu_);
    // The float64 inputs of every robot, then its model.
    x_.resize(b * nstate);
    u_.resize(b * n_u);
    dm_.resize(b * 2);
    models_for_.resize(b);
    if (models_.size() + b > kMaxCachedModels) Clear();
    for (int64_t r = 0; r < b; r++) {
      const uint32_t* w = in + r * n_in;
      std::memcpy(&x_[r * nstate], w, sizeof(double) * nstate);
      for (int64_t k = 0; k < n_u + 2; k++) {
        double v = Number(w + n_bits, k, width);
        if (k < n_u) {
          u_[r * n_u + k] = v;
        } else {
          dm_[r * 2 + (k - n_u)] = v;
        }
      }
      models_for_[r] = ModelFor(dm_[r * 2], dm_[r * 2 + 1]);
    }
    std::atomic<int64_t> next(0);
    const int n = static_cast<int>(std::min<int64_t>(pool_.size(), b));
    const double dt = m->opt.timestep;
    pool_.Run(n, [&](int worker) {
      mjData* d = datas_[worker];
      std::vector<double> x1(nstate);
      for (int64_t r; (r = next.fetch_add(1)) < b;) {
        const double* x0 = &x_[r * nstate];
        const double* u = &u_[r * n_u];
        StepOne(models_for_[r], d, x0, u, held, x1.data());
        // The checks of native.Stepper.step_words.
        bool bad = std::fabs(x1[0] - (x0[0] + substeps_ * dt)) > 0.5 * dt;
        bad = bad || !std::isfinite(dm_[r * 2]) || !std::isfinite(dm_[r * 2 + 1]);
        for (int k = 0; k < nu; k++) bad = bad || !std::isfinite(u[k]);
        for (int k = 0; k < nstate; k++) bad = bad || !std::isfinite(x0[k]);
        if (bad) std::fill(x1.begin(), x1.end(), std::numeric_limits<double>::quiet_NaN());
        uint32_t* o = res + r * n_out;
        std::memcpy(o, x1.data(), sizeof(double) * nstate);
        for (int k = 0; k < nq + nv; k++) {
          const double v = x1[1 + k];  // time first, then qpos, qvel
          if (width == 1) {
            const float f = static_cast<float>(v);
            std::memcpy(o + n_bits + k, &f, sizeof f);
          } else {
            std::memcpy(o + n_bits + 2 * k, &v, sizeof v);
          }
        }
      }
    });
    return ffi::Error::Success();
  }

 private:
  static double Number(const uint32_t* w, int64_t k, int64_t width) {
    if (width == 1) {
      float f;
      std::memcpy(&f, w + k, sizeof f);
      return static_cast<double>(f);
    }
    double v;
    std::memcpy(&v, w + 2 * k, sizeof v);
    return v;
  }

  void Clear() {
    for (auto& kv : models_) mj_deleteModel(kv.second);
    models_.clear();
  }

  // The model with this hip damping and ground friction (native.Stepper.model_for). -0.0 and 0.0 are
  // one key, as in the Python dict.
  const mjModel* ModelFor(double damping, double friction) {
    ModelKey key{Bits(damping + 0.0), Bits(friction + 0.0)};
    auto it = models_.find(key);
    if (it != models_.end()) return it->second;
    mjModel* m = mj_copyModel(nullptr, base_);
    for (int dof : hip_dof_) m->dof_damping[dof] = damping;
    for (int g : friction_geoms_) m->geom_friction[3 * g] = friction;
    models_.emplace(key, m);
    return m;
  }

  // One rollout of `substeps` steps, as mujoco.rollout's _unsafe_rollout with mjSTATE_CTRL controls.
  void StepOne(const mjModel* m, mjData* d, const double* x0, const double* u, bool held,
               double* x1) const {
    const int nv = m->nv, nbody = m->nbody, nu = m->nu;
    mju_zero(d->qfrc_applied, nv);
    mju_zero(d->xfrc_applied, 6 * nbody);
    for (int i = 0; i < nbody; i++) {
      const int id = m->body_mocapid[i];
      if (id >= 0) {
        mju_copy3(d->mocap_pos + 3 * id, m->body_pos + 3 * i);
        mju_copy4(d->mocap_quat + 4 * id, m->body_quat + 4 * i);
      }
    }
    for (int i = 0; i < m->neq; i++) d->eq_active[i] = m->eq_active0[i];
    mj_setState(m, d, x0, mjSTATE_FULLPHYSICS);
    mju_zero(d->qacc_warmstart, nv);
    for (int i = 0; i < mjNWARNING; i++) d->warning[i].number = 0;
    for (int t = 0; t < substeps_; t++) {
      bool warned = false;
      for (int i = 0; i < mjNWARNING; i++) warned = warned || d->warning[i].number;
      if (warned) break;
      mj_setState(m, d, u + (held ? 0 : t * nu), mjSTATE_CTRL);
      mj_step(m, d);
    }
    mj_getState(m, d, x1, mjSTATE_FULLPHYSICS);
  }

  mjModel* base_;
  std::vector<int> hip_dof_, friction_geoms_;
  int substeps_;
  Pool pool_;
  std::vector<mjData*> datas_;
  std::map<ModelKey, mjModel*> models_;
  std::vector<const mjModel*> models_for_;
  std::vector<double> x_, u_, dm_;
  std::mutex mu_;
};

std::mutex registry_mu;
std::map<int64_t, std::unique_ptr<Stepper>>& Registry() {
  static auto* registry = new std::map<int64_t, std::unique_ptr<Stepper>>();  // never destroyed
  return *registry;
}

ffi::Error Step(int64_t key, int64_t n_u, int64_t width, ffi::Buffer<ffi::U32> words,
                ffi::Result<ffi::Buffer<ffi::U32>> out) {
  Stepper* stepper;
  {
    std::lock_guard<std::mutex> lock(registry_mu);
    auto it = Registry().find(key);
    if (it == Registry().end()) {
      return ffi::Error::Internal("mjx_fable native step: no stepper open for key " + std::to_string(key));
    }
    stepper = it->second.get();
  }
  return stepper->Step(n_u, width, words, out);
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(MjxFableNativeStep, Step,
                              ffi::Ffi::Bind()
                                  .Attr<int64_t>("key")
                                  .Attr<int64_t>("n_u")
                                  .Attr<int64_t>("width")
                                  .Arg<ffi::Buffer<ffi::U32>>()
                                  .Ret<ffi::Buffer<ffi::U32>>());

// Opens the stepper of `key` (a copy of model `m`; a no-op if it is open already). Returns 0.
extern "C" int mjx_fable_native_open(int64_t key, const void* m, const int* hip_dof, int n_hip,
                                     const int* friction_geoms, int n_geoms, int substeps, int nthread) {
  std::lock_guard<std::mutex> lock(registry_mu);
  auto& registry = Registry();
  if (registry.count(key)) return 0;
  registry.emplace(key, std::make_unique<Stepper>(
                            static_cast<const mjModel*>(m), std::vector<int>(hip_dof, hip_dof + n_hip),
                            std::vector<int>(friction_geoms, friction_geoms + n_geoms), substeps,
                            nthread < 1 ? 1 : nthread));
  return 0;
}
