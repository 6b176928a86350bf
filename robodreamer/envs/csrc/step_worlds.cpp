// One control step of N MuJoCo worlds in C++ threads, with the body kinematics of the new
// states in the same pass: torch.ops.robodreamer_env.step_worlds, used by
// robodreamer.envs.physics.MujocoBatch (built with post_physics.cpp by robodreamer.envs.fused).
//
// Per world it does exactly what mujoco.rollout does for one rollout of `nsub` steps
// (MuJoCo's python/mujoco/rollout.cc, no warm start given): mj_setState(FULLPHYSICS), zero
// qacc_warmstart, clear the warning counters, then per substep stop if any warning was raised,
// else write the controls and mj_step. So the states are bit-identical to the rollout call the
// backend made before (tests/test_physics_native.py); what it saves is the Python binding's
// per-call work, the per-substep state and sensor records, and a second pass over the worlds
// for the contact count and the kinematics.
//
// Worlds are handed to `nthread` threads (one scratch mjData each) by an atomic counter, so a
// world that costs more (contacts) does not hold up a fixed share. MuJoCo functions and mjData
// buffers arrive as addresses from Python (no MuJoCo header or link, like post_physics.cpp).

#include <algorithm>
#include <atomic>
#include <exception>
#include <mutex>
#include <thread>

#include "g1_common.h"

namespace rdenv {

typedef void (*mj_state_fn)(const void* m, void* d, double* state, int sig);  // mj_setState / mj_getState
typedef void (*mj_step_fn)(const void* m, void* d);

// Addresses in one thread's scratch mjData, in the order Python passes them.
enum Buf { QPOS, QVEL, CTRL, WARMSTART, SENSORDATA, WARNING, XPOS, XQUAT, CVEL, SUBTREE_COM, NBUF };

// Advance every world by nsub physics steps.
//   fns: mj_setState, mj_getState, mj_step, mj_kinematics, mj_comPos, mj_comVel.
//   models: N mjModel addresses (a world's randomised copy); kin_model: the model whose
//     kinematics give the RobotState (the nominal one, as read_robot).
//   datas: T scratch mjData addresses (T threads); bufs: T x NBUF buffer addresses.
//   state: (N, nstate) float64 FULLPHYSICS states (time, qpos, qvel), updated in place.
//   targets: (N, nsub, nu) float64 controls per substep. contact_adr: sensordata addresses of
//     3-d contact-force sensors; a world's count is how many of them exceed contact_threshold
//     (norm) in any substep. warning_stride: ints between mjData.warning[i].number entries.
//   imu_offset: (3,) float32 to also return the RobotState of the new states, or None.
// Returns [contact_count (N,) int64] + the eight RobotState tensors when imu_offset is given.
// The sizes are checked against each other here; against the model (nstate = 1 + nq + nv,
// nu, the sensor addresses) they are checked by the caller, MujocoBatch, which builds them
// from it: this op is its internal step, not a public API.
std::vector<Tensor> step_worlds(std::vector<int64_t> fns, std::vector<int64_t> models, int64_t kin_model,
                                std::vector<int64_t> datas, std::vector<int64_t> bufs, Tensor state,
                                const Tensor& targets_in, const Tensor& contact_adr_in, double contact_threshold,
                                int64_t state_sig, int64_t nv, int64_t nwarning, int64_t warning_stride,
                                const c10::optional<Tensor>& imu_offset) {
  const int64_t T = (int64_t)datas.size();
  TORCH_CHECK(fns.size() == 6, "step_worlds: 6 function addresses");
  TORCH_CHECK(T >= 1 && (int64_t)bufs.size() == T * NBUF, "step_worlds: at least one mjData and ", NBUF,
              " buffer addresses per mjData");
  TORCH_CHECK(state.scalar_type() == at::kDouble && state.device().is_cpu() && state.dim() == 2 &&
              state.is_contiguous(), "step_worlds: state must be a contiguous (N, nstate) float64 CPU tensor");
  const int64_t N = state.size(0), nstate = state.size(1);
  TORCH_CHECK((int64_t)models.size() == N, "step_worlds: one model per world");
  Tensor targets = targets_in.contiguous();
  TORCH_CHECK(targets.scalar_type() == at::kDouble && targets.dim() == 3 && targets.size(0) == N,
              "step_worlds: targets must be (N, nsub, nu) float64");
  const int64_t nsub = targets.size(1), nu = targets.size(2);
  Tensor adr_t = contact_adr_in.contiguous().to(at::kLong);
  const int64_t nc = adr_t.numel();
  TORCH_CHECK(nc <= 64, "step_worlds: at most 64 contact sensors");
  const bool read = imu_offset.has_value();
  const int64_t nq = nstate - 1 - nv;
  if (read) {
    TORCH_CHECK(nq == 7 + NJ && nv == 6 + NJ, "step_worlds: the kinematics need the G1 (nq 36, nv 35)");
    check_const(*imu_offset, "imu_offset", 3);
  }
  Tensor count = at::empty({N}, state.options().dtype(at::kLong));
  std::vector<Tensor> out{count};
  RobotRows rows{};
  V imu_off{0, 0, 0};
  if (read) {
    std::vector<Tensor> robot = alloc_robot_rows(N, state.options().dtype(at::kFloat), rows);
    out.insert(out.end(), robot.begin(), robot.end());
    Tensor imu = imu_offset->contiguous();
    const float* io = imu.data_ptr<float>();
    imu_off = V{io[0], io[1], io[2]};
  }
  mj_state_fn set_state = (mj_state_fn)fns[0], get_state = (mj_state_fn)fns[1];
  mj_step_fn step = (mj_step_fn)fns[2];
  mj_fn kin = (mj_fn)fns[3], compos = (mj_fn)fns[4], comvel = (mj_fn)fns[5];
  double* ps = state.data_ptr<double>();
  const double* pt = targets.data_ptr<double>();
  const int64_t* adr = adr_t.data_ptr<int64_t>();
  int64_t* pc = count.data_ptr<int64_t>();
  const int sig = (int)state_sig;

  std::atomic<int64_t> next{0};
  std::exception_ptr failure = nullptr;
  std::mutex failure_lock;
  auto work = [&](int64_t t) {
    try {
      void* d = (void*)datas[t];
      const int64_t* b = bufs.data() + t * NBUF;
      double* ctrl = (double*)b[CTRL];
      double* warm = (double*)b[WARMSTART];
      const double* sens = (const double*)b[SENSORDATA];
      int* warn = (int*)b[WARNING];
      for (int64_t k; (k = next.fetch_add(1)) < N;) {
        const void* m = (const void*)models[k];
        double* s = ps + k * nstate;
        set_state(m, d, s, sig);
        for (int64_t i = 0; i < nv; ++i) warm[i] = 0.0;
        for (int64_t i = 0; i < nwarning; ++i) warn[i * warning_stride] = 0;
        uint64_t touched = 0;
        for (int64_t j = 0; j < nsub; ++j) {
          bool warned = false;  // rollout keeps a world that raised a warning where it is
          for (int64_t i = 0; i < nwarning; ++i) warned |= warn[i * warning_stride] != 0;
          if (warned) break;
          const double* u = pt + (k * nsub + j) * nu;
          for (int64_t i = 0; i < nu; ++i) ctrl[i] = u[i];
          step(m, d);
          for (int64_t c = 0; c < nc; ++c) {
            const double* f = sens + adr[c];
            if (std::sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2]) > contact_threshold) touched |= 1ull << c;
          }
        }
        get_state(m, d, s, sig);
        pc[k] = __builtin_popcountll(touched);
        if (read) {
          const void* mk = (const void*)kin_model;
          kin(mk, d);
          compos(mk, d);
          comvel(mk, d);
          write_robot_row((const double*)b[QPOS], (const double*)b[QVEL], (const double*)b[XPOS],
                          (const double*)b[XQUAT], (const double*)b[CVEL], (const double*)b[SUBTREE_COM], imu_off,
                          rows, k);
        }
      }
    } catch (...) {
      std::lock_guard<std::mutex> lock(failure_lock);
      if (!failure) failure = std::current_exception();
      next.store(N);  // the other threads stop at their next world
    }
  };
  std::vector<std::thread> pool;
  const int64_t spawn = std::min(T, N) - 1;
  for (int64_t t = 1; t <= spawn; ++t) pool.emplace_back(work, t);
  work(0);
  for (auto& th : pool) th.join();
  if (failure) std::rethrow_exception(failure);
  return out;
}

}  // namespace rdenv

TORCH_LIBRARY_FRAGMENT(robodreamer_env, m) {
  m.def("step_worlds(int[] fns, int[] models, int kin_model, int[] datas, int[] bufs, Tensor(a!) state, "
        "Tensor targets, Tensor contact_adr, float contact_threshold, int state_sig, int nv, int nwarning, "
        "int warning_stride, Tensor? imu_offset) -> Tensor[]", &rdenv::step_worlds);
}
