// Shared by the env's C++ ops (post_physics.cpp, step_worlds.cpp): the G1 sizes, the
// quaternion helpers (as robodreamer/utils/quat.py), input checks and the RobotState row of one
// world from MuJoCo's kinematics. Header-only; every function is static inline.
#pragma once

#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>
#include <cmath>
#include <cstdint>
#include <vector>

namespace rdenv {

using at::Tensor;

constexpr int NJ = 29;       // hinge joints
constexpr int NB = 30;       // robot bodies (MuJoCo bodies 1..30)
constexpr int NT = 14;       // tracked bodies
constexpr int NTERMS = 9;    // reward terms, RewardConfig.weights() order
constexpr int NFAILS = 3;    // TERMINATION_TERMS order
constexpr int NMETRICS = 8;  // METRIC_NAMES order
constexpr int POLICY_DIM = 154;
constexpr int PRIV_DIM = 286;

// ------------------------------------------------------------------ quaternion helpers
// (w, x, y, z), Hamilton, as robodreamer/utils/quat.py.
struct Q { double w, x, y, z; };
struct V { double x, y, z; };

static inline Q qload(const float* p) { return {p[0], p[1], p[2], p[3]}; }
static inline V vload(const float* p) { return {p[0], p[1], p[2]}; }
static inline V vsub(V a, V b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
static inline V vadd(V a, V b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
static inline V vscale(V a, double s) { return {a.x * s, a.y * s, a.z * s}; }
static inline double vdot(V a, V b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
static inline V vcross(V a, V b) { return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x}; }
static inline Q qconj(Q q) { return {q.w, -q.x, -q.y, -q.z}; }
static inline Q qmul(Q a, Q b) {
  return {a.w * b.w - a.x * b.x - a.y * b.y - a.z * b.z, a.w * b.x + a.x * b.w + a.y * b.z - a.z * b.y,
          a.w * b.y - a.x * b.z + a.y * b.w + a.z * b.x, a.w * b.z + a.x * b.y - a.y * b.x + a.z * b.w};
}
// quat_apply: v + w t + xyz x t, t = 2 xyz x v
static inline V qapply(Q q, V v) {
  V u{q.x, q.y, q.z};
  V t = vscale(vcross(u, v), 2.0);
  return vadd(vadd(v, vscale(t, q.w)), vcross(u, t));
}
static inline V qapply_inv(Q q, V v) { return qapply(qconj(q), v); }
// quat_to_matrix (homogeneous form), row-major
static inline void qmatrix(Q q, double R[9]) {
  double w = q.w, x = q.x, y = q.y, z = q.z;
  R[0] = w * w + x * x - y * y - z * z; R[1] = 2 * (x * y - w * z);         R[2] = 2 * (x * z + w * y);
  R[3] = 2 * (x * y + w * z);         R[4] = w * w - x * x + y * y - z * z; R[5] = 2 * (y * z - w * x);
  R[6] = 2 * (x * z - w * y);         R[7] = 2 * (y * z + w * x);         R[8] = w * w - x * x - y * y + z * z;
}
// matrix_to_6d(Aᵀ B): first two columns of Aᵀ B, row by row
static inline void rel_6d(const double A[9], const double B[9], float* out) {
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 2; ++c)
      out[2 * r + c] = (float)(A[r] * B[c] + A[3 + r] * B[3 + c] + A[6 + r] * B[6 + c]);
}
// quat_error_angle: 4 atan2(min(|a-b|, |a+b|), max(...))
static inline double qangle(Q a, Q b) {
  double d = std::sqrt((a.w - b.w) * (a.w - b.w) + (a.x - b.x) * (a.x - b.x) + (a.y - b.y) * (a.y - b.y) +
                       (a.z - b.z) * (a.z - b.z));
  double s = std::sqrt((a.w + b.w) * (a.w + b.w) + (a.x + b.x) * (a.x + b.x) + (a.y + b.y) * (a.y + b.y) +
                       (a.z + b.z) * (a.z + b.z));
  return 4.0 * std::atan2(std::min(d, s), std::max(d, s));
}
// yaw_quat
static inline Q qyaw(Q q) {
  double half = 0.5 * std::atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z));
  return {std::cos(half), 0.0, 0.0, std::sin(half)};
}

// a per-world float32 input: (n, ...) with `last` values per world
static inline void check_f32(const Tensor& t, const char* name, int64_t n, int64_t last) {
  TORCH_CHECK(t.scalar_type() == at::kFloat && t.device().is_cpu(), name, " must be float32 on the CPU");
  TORCH_CHECK(t.dim() >= 1 && t.size(0) == n && t.numel() == n * last, name, " must hold ", last, " floats per world");
}
// a float32 constant of `count` values
static inline void check_const(const Tensor& t, const char* name, int64_t count) {
  TORCH_CHECK(t.scalar_type() == at::kFloat && t.device().is_cpu() && t.numel() == count, name, " must be ", count,
              " float32 values on the CPU");
}

// ------------------------------------------------------------------ the RobotState of one world
// Output pointers of the eight RobotState tensors of N worlds (float32): joint_pos, joint_vel
// (N, 29); body_pos_w, body_quat_w (N, 30, 3 / 4); body_lin_vel_w, body_ang_vel_w (N, 30, 3);
// root_ang_vel_b, root_lin_vel_b (N, 3).
struct RobotRows { float *jp, *jv, *pos, *quat, *lin, *ang, *wb, *vb; };

// Allocates the eight tensors of N worlds and points `rows` at them.
static inline std::vector<Tensor> alloc_robot_rows(int64_t N, at::TensorOptions f32, RobotRows& rows) {
  std::vector<Tensor> out = {at::empty({N, NJ}, f32), at::empty({N, NJ}, f32), at::empty({N, NB, 3}, f32),
                             at::empty({N, NB, 4}, f32), at::empty({N, NB, 3}, f32), at::empty({N, NB, 3}, f32),
                             at::empty({N, 3}, f32), at::empty({N, 3}, f32)};
  rows = {out[0].data_ptr<float>(), out[1].data_ptr<float>(), out[2].data_ptr<float>(), out[3].data_ptr<float>(),
          out[4].data_ptr<float>(), out[5].data_ptr<float>(), out[6].data_ptr<float>(), out[7].data_ptr<float>()};
  return out;
}

// Row k of `rows` from the world's qpos (36), qvel (35) and the mjData buffers that MuJoCo's
// mj_kinematics / mj_comPos / mj_comVel filled for it (xpos, xquat, cvel, subtree_com; body 0
// is the world). Body velocities are of the body ORIGIN in the world frame; every body's cvel is
// expressed at the tree root's subtree com (body 1's). root_lin_vel_b = R_pelvisᵀ v_pelvis +
// ω_b × imu_offset, from the float32 pelvis quaternion, velocity and gyro as the torch path.
static inline void write_robot_row(const double* q, const double* v, const double* xpos, const double* xquat,
                                   const double* cvel, const double* com_all, V imu_off, const RobotRows& r,
                                   int64_t k) {
  V com{com_all[3], com_all[4], com_all[5]};
  for (int b = 0; b < NB; ++b) {
    const double* xp = xpos + 3 * (b + 1);
    const double* xq = xquat + 4 * (b + 1);
    const double* cv = cvel + 6 * (b + 1);
    V p{xp[0], xp[1], xp[2]};
    V w{cv[0], cv[1], cv[2]};
    V l = vsub(V{cv[3], cv[4], cv[5]}, vcross(w, vsub(com, p)));
    float* o = r.pos + (k * NB + b) * 3;
    o[0] = (float)p.x; o[1] = (float)p.y; o[2] = (float)p.z;
    float* oq = r.quat + (k * NB + b) * 4;
    for (int c = 0; c < 4; ++c) oq[c] = (float)xq[c];
    float* ol = r.lin + (k * NB + b) * 3;
    ol[0] = (float)l.x; ol[1] = (float)l.y; ol[2] = (float)l.z;
    float* oa = r.ang + (k * NB + b) * 3;
    oa[0] = (float)w.x; oa[1] = (float)w.y; oa[2] = (float)w.z;
  }
  for (int j = 0; j < NJ; ++j) {
    r.jp[k * NJ + j] = (float)q[7 + j];
    r.jv[k * NJ + j] = (float)v[6 + j];
  }
  const float* q0 = r.quat + k * NB * 4;
  const float* l0 = r.lin + k * NB * 3;
  V w_b{(double)(float)v[3], (double)(float)v[4], (double)(float)v[5]};
  V v_b = vadd(qapply_inv(qload(q0), vload(l0)), vcross(w_b, imu_off));
  r.wb[k * 3 + 0] = (float)w_b.x; r.wb[k * 3 + 1] = (float)w_b.y; r.wb[k * 3 + 2] = (float)w_b.z;
  r.vb[k * 3 + 0] = (float)v_b.x; r.vb[k * 3 + 1] = (float)v_b.y; r.vb[k * 3 + 2] = (float)v_b.z;
}

// mj_kinematics, mj_comPos, mj_comVel: void f(const mjModel*, mjData*)
typedef void (*mj_fn)(const void* m, void* d);

}  // namespace rdenv
