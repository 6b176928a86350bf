// Fused post-physics kernels of G1TrackingEnv, registered as the torch.ops.robodreamer_env
// namespace. Built on first use by robodreamer.envs.fused with torch.utils.cpp_extension.load;
// at load, a self-test compares every output with the pure-PyTorch terms of
// robodreamer/envs/mdp/ (which stay the readable definition of the task), and any failure
// falls back to them.
//
// Three ops, one per place the env evaluates its terms:
//   read_robot : (qpos, qvel) of N worlds -> the RobotState tensors, with MuJoCo's own
//                mj_kinematics / mj_comPos / mj_comVel per world on one scratch mjData (the
//                functions and the mjData buffers are passed as addresses, so this file needs
//                no MuJoCo header or link: the loaded mujoco module's library is the one used);
//   score      : rewards (9 terms and the weighted sum), terminations (3 terms) and tracking
//                metrics (8) of the robot against the reference frame;
//   observe    : the 154-d policy and 286-d privileged observations.
// Each replaces ~100-300 small tensor ops (~5-7 us each on this CPU) with one loop over the
// worlds. Math is in double, outputs float32. Shapes and formulas: see the Python term each
// block names. Bump _KERNEL_VERSION in fused.py when an op's schema changes.

#include "g1_common.h"

namespace rdenv {

// Values per world of the state fields, in read_robot's order: joint_pos, joint_vel (29),
// body_pos_w (30 x 3), body_quat_w (30 x 4), body_lin_vel_w, body_ang_vel_w (30 x 3),
// root_ang_vel_b, root_lin_vel_b (3). A reference frame has the first six.
constexpr int64_t STATE_SIZES[8] = {NJ, NJ, NB * 3, NB * 4, NB * 3, NB * 3, 3, 3};

// `fields` (the first fields.size() state fields of N worlds) made contiguous and checked.
static void prepare_states(std::vector<Tensor>& fields, int64_t N, const char* name) {
  for (size_t i = 0; i < fields.size(); ++i) {
    fields[i] = fields[i].contiguous();
    check_f32(fields[i], name, N, STATE_SIZES[i]);
  }
}

// The row of each world's reference frame in the reference tables (T rows): starts[clip] +
// clamp(frame, 0, lengths[clip] - 1), the row MotionLibrary.get_frames gathers.
static std::vector<int64_t> frame_rows(const Tensor& clip_in, const Tensor& frame_in, const Tensor& starts_in,
                                       const Tensor& lengths_in, int64_t N, int64_t T) {
  Tensor clip = clip_in.contiguous().to(at::kLong), frame = frame_in.contiguous().to(at::kLong);
  Tensor starts = starts_in.contiguous().to(at::kLong), lengths = lengths_in.contiguous().to(at::kLong);
  TORCH_CHECK(clip.device().is_cpu() && frame.device().is_cpu() && starts.device().is_cpu() && lengths.device().is_cpu(),
              "reference frames: index tensors must be on the CPU");
  TORCH_CHECK(clip.numel() == N && frame.numel() == N, "reference frames: clip_ids and frame_ids must hold one value per world");
  const int64_t C = starts.numel();
  TORCH_CHECK(C > 0 && lengths.numel() == C, "reference frames: starts and lengths must hold one value per clip");
  const int64_t *c = clip.data_ptr<int64_t>(), *f = frame.data_ptr<int64_t>();
  const int64_t *st = starts.data_ptr<int64_t>(), *len = lengths.data_ptr<int64_t>();
  std::vector<int64_t> rows(N);
  for (int64_t k = 0; k < N; ++k) {
    TORCH_CHECK(c[k] >= 0 && c[k] < C, "reference frames: clip id ", c[k], " of world ", k, " is not in [0, ", C, ")");
    const int64_t r = st[c[k]] + std::min(std::max<int64_t>(f[k], 0), len[c[k]] - 1);
    TORCH_CHECK(r >= 0 && r < T, "reference frames: row ", r, " of world ", k, " is outside the tables' ", T, " rows");
    rows[k] = r;
  }
  return rows;
}

// ------------------------------------------------------------------ read_robot
// The RobotState of N worlds (robodreamer.envs.g1_tracking.G1TrackingEnv._read_robot), in
// write_robot_row's layout, from their states on one scratch mjData.
// fns = [mj_kinematics, mj_comPos, mj_comVel]; bufs = addresses of the scratch mjData's qpos,
// qvel, xpos, xquat, cvel, subtree_com (fixed for that mjData's lifetime).
std::vector<Tensor> read_robot(std::vector<int64_t> fns, int64_t model, int64_t data, std::vector<int64_t> bufs,
                               const Tensor& qpos_in, const Tensor& qvel_in, const Tensor& imu_offset_in) {
  TORCH_CHECK(fns.size() == 3 && bufs.size() == 6, "read_robot: 3 function and 6 buffer addresses");
  TORCH_CHECK(qpos_in.scalar_type() == at::kDouble && qvel_in.scalar_type() == at::kDouble && qpos_in.device().is_cpu() &&
              qvel_in.device().is_cpu(), "read_robot: qpos, qvel must be float64 on the CPU");
  Tensor qpos = qpos_in.contiguous(), qvel = qvel_in.contiguous(), imu = imu_offset_in.contiguous();
  const int64_t N = qpos.size(0), nq = qpos.size(1), nv = qvel.size(1);
  TORCH_CHECK(qvel.size(0) == N && nq == 7 + NJ && nv == 6 + NJ, "read_robot: qpos (N, 36), qvel (N, 35)");
  check_const(imu, "imu_offset", 3);
  RobotRows rows;
  std::vector<Tensor> out = alloc_robot_rows(N, qpos.options().dtype(at::kFloat), rows);
  mj_fn kin = (mj_fn)fns[0], compos = (mj_fn)fns[1], comvel = (mj_fn)fns[2];
  const void* m = (const void*)model;
  void* d = (void*)data;
  double* d_qpos = (double*)bufs[0];
  double* d_qvel = (double*)bufs[1];
  const double* qp = qpos.data_ptr<double>();
  const double* qv = qvel.data_ptr<double>();
  const float* io = imu.data_ptr<float>();
  V imu_off{io[0], io[1], io[2]};
  for (int64_t k = 0; k < N; ++k) {
    const double* q = qp + k * nq;
    const double* v = qv + k * nv;
    for (int64_t i = 0; i < nq; ++i) d_qpos[i] = q[i];
    for (int64_t i = 0; i < nv; ++i) d_qvel[i] = v[i];
    kin(m, d);
    compos(m, d);
    comvel(m, d);
    write_robot_row(q, v, (const double*)bufs[2], (const double*)bufs[3], (const double*)bufs[4],
                    (const double*)bufs[5], imu_off, rows, k);
  }
  return out;
}

// ------------------------------------------------------------------ reference alignment
// make_reference (robodreamer/envs/mdp/state.py): the 14 tracked reference bodies moved so the
// reference anchor sits at the robot anchor's xy and heading, keeping the reference heights.
struct Aligned { V pos[NT]; Q quat[NT]; };

static inline void align(const float* ref_pos, const float* ref_quat, const int64_t* tracked, int anchor,
                         V robot_anchor_pos, Q robot_anchor_quat, Aligned& out) {
  V ra_pos = vload(ref_pos + 3 * anchor);
  Q ra_quat = qload(ref_quat + 4 * anchor);
  Q dq = qyaw(qmul(robot_anchor_quat, qconj(ra_quat)));
  V dp{robot_anchor_pos.x, robot_anchor_pos.y, ra_pos.z};
  for (int i = 0; i < NT; ++i) {
    int b = (int)tracked[i];
    out.pos[i] = vadd(dp, qapply(dq, vsub(vload(ref_pos + 3 * b), ra_pos)));
    out.quat[i] = qmul(dq, qload(ref_quat + 4 * b));
  }
}

// ------------------------------------------------------------------ score
// Rewards (robodreamer/envs/mdp/rewards.py: compute_rewards, total_reward), terminations
// (terminations.py: compute_terminations) and metrics (metrics.py: tracking_metrics).
// robot: [joint_pos, joint_vel, body_pos_w, body_quat_w, body_lin_vel_w, body_ang_vel_w] (the
// first six RobotState fields); ref: the same six fields as tables of T reference frames (T, ...),
// world k's frame at row ref_starts[ref_clip[k]] + clamp(ref_frame[k], 0, ref_lengths[clip] - 1)
// (frame_rows; a motion library's own tables, or N gathered frames with rows 0..N-1).
// reward_params (float64, 15): sigmas of body_pos, body_ori, body_lin_vel, body_ang_vel,
// anchor_pos, anchor_ori, then the 9 weights (already × dt when scaled).
// term_params (float64, 6): anchor height, anchor xy (<= 0: off), gravity gap, end-effector
// height thresholds, enabled, end_effector (0 / 1).
// Returns terms (N, 9), reward (N,), fails (N, 3) bool, metrics (N, 8).
std::vector<Tensor> score(std::vector<Tensor> robot, std::vector<Tensor> ref, const Tensor& ref_clip,
                          const Tensor& ref_frame, const Tensor& ref_starts, const Tensor& ref_lengths, const Tensor& action_in,
                          const Tensor& last_action_in, const Tensor& soft_limits_in, const Tensor& contacts_in,
                          const Tensor& reward_params_in, const Tensor& term_params_in, const Tensor& tracked_in,
                          const Tensor& ee_in, int64_t anchor) {
  TORCH_CHECK(robot.size() == 6 && ref.size() == 6, "score: 6 robot and 6 reference tensors");
  const int64_t N = robot[0].size(0);
  prepare_states(robot, N, "robot state");
  const int64_t TR = ref[0].size(0);
  prepare_states(ref, TR, "reference table");
  const std::vector<int64_t> rows = frame_rows(ref_clip, ref_frame, ref_starts, ref_lengths, N, TR);
  Tensor action = action_in.contiguous(), last_action = last_action_in.contiguous();
  Tensor limits = soft_limits_in.contiguous(), contacts = contacts_in.contiguous().to(at::kLong);
  Tensor rp = reward_params_in.contiguous().to(at::kDouble), tp = term_params_in.contiguous().to(at::kDouble);
  Tensor tracked = tracked_in.contiguous().to(at::kLong), ee = ee_in.contiguous().to(at::kLong);
  check_f32(action, "action", N, NJ);
  check_f32(last_action, "last_action", N, NJ);
  check_const(limits, "soft_limits", NJ * 2);
  TORCH_CHECK(contacts.numel() == N && rp.numel() == 6 + NTERMS && tp.numel() == 6 && tracked.numel() == NT,
              "score: contacts (N,), reward_params (15,), term_params (6,), tracked (14,)");
  const int64_t nee = ee.numel();
  auto f32 = action.options();
  Tensor terms = at::empty({N, NTERMS}, f32), reward = at::empty({N}, f32);
  Tensor fails = at::zeros({N, NFAILS}, f32.dtype(at::kBool)), metrics = at::empty({N, NMETRICS}, f32);
  const double* P = rp.data_ptr<double>();
  const double* T = tp.data_ptr<double>();
  const int64_t* trk = tracked.data_ptr<int64_t>();
  const int64_t* eei = ee.data_ptr<int64_t>();
  const float *r_jp = robot[0].data_ptr<float>(), *r_jv = robot[1].data_ptr<float>();
  const float *r_pos = robot[2].data_ptr<float>(), *r_quat = robot[3].data_ptr<float>();
  const float *r_lin = robot[4].data_ptr<float>(), *r_ang = robot[5].data_ptr<float>();
  const float *f_jp = ref[0].data_ptr<float>(), *f_jv = ref[1].data_ptr<float>();
  const float *f_pos = ref[2].data_ptr<float>(), *f_quat = ref[3].data_ptr<float>();
  const float *f_lin = ref[4].data_ptr<float>(), *f_ang = ref[5].data_ptr<float>();
  const float *act = action.data_ptr<float>(), *lact = last_action.data_ptr<float>(), *lim = limits.data_ptr<float>();
  const int64_t* cnt = contacts.data_ptr<int64_t>();
  float *o_terms = terms.data_ptr<float>(), *o_rew = reward.data_ptr<float>(), *o_met = metrics.data_ptr<float>();
  bool* o_fail = fails.data_ptr<bool>();
  for (int64_t k = 0; k < N; ++k) {
    const float *rp3 = r_pos + k * NB * 3, *rq4 = r_quat + k * NB * 4, *rl3 = r_lin + k * NB * 3;
    const int64_t fr = rows[k];  // the world's reference frame
    const float *ra3 = r_ang + k * NB * 3, *fp3 = f_pos + fr * NB * 3, *fq4 = f_quat + fr * NB * 4;
    const float *fl3 = f_lin + fr * NB * 3, *fa3 = f_ang + fr * NB * 3;
    V a_pos = vload(rp3 + 3 * anchor), fa_pos = vload(fp3 + 3 * anchor);
    Q a_quat = qload(rq4 + 4 * anchor), fa_quat = qload(fq4 + 4 * anchor);
    Aligned al;
    align(fp3, fq4, trk, (int)anchor, a_pos, a_quat, al);
    double e_pos = 0, e_ori = 0, e_lin = 0, e_ang = 0, mpkpe = 0, r_mpkpe = 0;
    for (int i = 0; i < NT; ++i) {
      int b = (int)trk[i];
      V p = vload(rp3 + 3 * b), p_ref = vload(fp3 + 3 * b);
      V d = vsub(al.pos[i], p);
      e_pos += vdot(d, d);
      double ang_err = qangle(al.quat[i], qload(rq4 + 4 * b));
      e_ori += ang_err * ang_err;
      V dl = vsub(vload(fl3 + 3 * b), vload(rl3 + 3 * b));
      e_lin += vdot(dl, dl);
      V da = vsub(vload(fa3 + 3 * b), vload(ra3 + 3 * b));
      e_ang += vdot(da, da);
      V dm = vsub(p, p_ref);
      mpkpe += std::sqrt(vdot(dm, dm));
      r_mpkpe += std::sqrt(vdot(d, d));
    }
    V gap = vsub(fa_pos, a_pos);
    double anchor_err2 = vdot(gap, gap);
    double anchor_ang = qangle(fa_quat, a_quat);
    double rate = 0, limit = 0, mpjpe = 0, jv2 = 0;
    for (int j = 0; j < NJ; ++j) {
      double da = (double)act[k * NJ + j] - lact[k * NJ + j];
      rate += da * da;
      double q = r_jp[k * NJ + j];
      limit += std::max(0.0, (double)lim[2 * j] - q) + std::max(0.0, q - (double)lim[2 * j + 1]);
      mpjpe += std::fabs(q - (double)f_jp[fr * NJ + j]);
      double dv = (double)r_jv[k * NJ + j] - f_jv[fr * NJ + j];
      jv2 += dv * dv;
    }
    double v[NTERMS] = {
        std::exp(-(e_pos / NT) / (P[0] * P[0])), std::exp(-(e_ori / NT) / (P[1] * P[1])),
        std::exp(-(e_lin / NT) / (P[2] * P[2])), std::exp(-(e_ang / NT) / (P[3] * P[3])),
        std::exp(-anchor_err2 / (P[4] * P[4])),  std::exp(-(anchor_ang * anchor_ang) / (P[5] * P[5])),
        rate, limit, (double)cnt[k]};
    double total = 0;
    for (int t = 0; t < NTERMS; ++t) {
      float vf = (float)v[t];
      o_terms[k * NTERMS + t] = vf;
      if (std::isfinite(vf)) total += P[6 + t] * vf;
    }
    o_rew[k] = (float)total;
    if (T[4] != 0.0) {
      bool f_anchor = std::fabs(gap.z) > T[0];
      if (T[1] > 0.0) f_anchor = f_anchor || std::sqrt(gap.x * gap.x + gap.y * gap.y) > T[1];
      // projected gravity z = 2 (x² + y²) − 1
      double g_ref = 2.0 * (fa_quat.x * fa_quat.x + fa_quat.y * fa_quat.y) - 1.0;
      double g_rob = 2.0 * (a_quat.x * a_quat.x + a_quat.y * a_quat.y) - 1.0;
      bool f_ori = std::fabs(g_ref - g_rob) > T[2];
      bool f_ee = false;
      if (T[5] != 0.0)
        for (int64_t e = 0; e < nee; ++e) {
          int i = (int)eei[e];
          f_ee = f_ee || std::fabs(al.pos[i].z - (double)rp3[3 * trk[i] + 2]) > T[3];
        }
      o_fail[k * NFAILS + 0] = f_anchor;
      o_fail[k * NFAILS + 1] = f_ori;
      o_fail[k * NFAILS + 2] = f_ee;
    }
    double vx = (double)rl3[0] - fl3[0], vy = (double)rl3[1] - fl3[1];
    double met[NMETRICS] = {mpkpe / NT,
                            r_mpkpe / NT,
                            mpjpe / NJ,
                            std::sqrt(vx * vx + vy * vy),
                            std::fabs((double)ra3[2] - fa3[2]),
                            std::sqrt(anchor_err2),
                            anchor_ang,
                            std::sqrt(jv2 / NJ)};
    for (int t = 0; t < NMETRICS; ++t) o_met[k * NMETRICS + t] = (float)met[t];
  }
  return {terms, reward, fails, metrics};
}

// ------------------------------------------------------------------ observe
// policy_observation and privileged_observation (robodreamer/envs/mdp/observations.py),
// noise-free. robot: the eight RobotState fields in read_robot's order; ref and its rows as
// in score. Returns policy (N, 154), privileged (N, 286).
std::vector<Tensor> observe(std::vector<Tensor> robot, std::vector<Tensor> ref, const Tensor& ref_clip,
                            const Tensor& ref_frame, const Tensor& ref_starts, const Tensor& ref_lengths,
                            const Tensor& last_action_in,
                            const Tensor& default_joint_pos_in, const Tensor& encoder_bias_in, const Tensor& tracked_in,
                            int64_t anchor) {
  TORCH_CHECK(robot.size() == 8 && ref.size() == 6, "observe: 8 robot and 6 reference tensors");
  const int64_t N = robot[0].size(0);
  prepare_states(robot, N, "robot state");
  const int64_t TR = ref[0].size(0);
  prepare_states(ref, TR, "reference table");
  const std::vector<int64_t> rows = frame_rows(ref_clip, ref_frame, ref_starts, ref_lengths, N, TR);
  Tensor last_action = last_action_in.contiguous(), q0 = default_joint_pos_in.contiguous();
  Tensor bias = encoder_bias_in.contiguous(), tracked = tracked_in.contiguous().to(at::kLong);
  check_f32(last_action, "last_action", N, NJ);
  check_f32(bias, "encoder_bias", N, NJ);
  check_const(q0, "default_joint_pos", NJ);
  TORCH_CHECK(tracked.numel() == NT, "observe: tracked (14,)");
  auto f32 = last_action.options();
  Tensor pol = at::empty({N, POLICY_DIM}, f32), priv = at::empty({N, PRIV_DIM}, f32);
  const int64_t* trk = tracked.data_ptr<int64_t>();
  const float *r_jp = robot[0].data_ptr<float>(), *r_jv = robot[1].data_ptr<float>();
  const float *r_pos = robot[2].data_ptr<float>(), *r_quat = robot[3].data_ptr<float>();
  const float *r_wb = robot[6].data_ptr<float>(), *r_vb = robot[7].data_ptr<float>();
  const float *f_jp = ref[0].data_ptr<float>(), *f_jv = ref[1].data_ptr<float>();
  const float *f_pos = ref[2].data_ptr<float>(), *f_quat = ref[3].data_ptr<float>();
  const float *lact = last_action.data_ptr<float>(), *dq0 = q0.data_ptr<float>(), *eb = bias.data_ptr<float>();
  float *o_pol = pol.data_ptr<float>(), *o_priv = priv.data_ptr<float>();
  for (int64_t k = 0; k < N; ++k) {
    const float *rp3 = r_pos + k * NB * 3, *rq4 = r_quat + k * NB * 4;
    const int64_t fr = rows[k];  // the world's reference frame
    const float *fp3 = f_pos + fr * NB * 3, *fq4 = f_quat + fr * NB * 4;
    float* po = o_pol + k * POLICY_DIM;
    float* pr = o_priv + k * PRIV_DIM;
    V a_pos = vload(rp3 + 3 * anchor);
    Q a_quat = qload(rq4 + 4 * anchor);
    double Ra[9], Rf[9];
    qmatrix(a_quat, Ra);
    qmatrix(qload(fq4 + 4 * anchor), Rf);
    float ori6[6];
    rel_6d(Ra, Rf, ori6);
    // command: reference joint positions then velocities (58)
    for (int j = 0; j < NJ; ++j) {
      po[j] = pr[j] = f_jp[fr * NJ + j];
      po[NJ + j] = pr[NJ + j] = f_jv[fr * NJ + j];
    }
    // policy: anchor ori 6, gyro 3, (q + b) − q0 29, q̇ 29, last action 29
    for (int c = 0; c < 6; ++c) po[58 + c] = ori6[c];
    for (int c = 0; c < 3; ++c) po[64 + c] = r_wb[k * 3 + c];
    for (int j = 0; j < NJ; ++j) {
      po[67 + j] = (r_jp[k * NJ + j] + eb[k * NJ + j]) - dq0[j];
      po[96 + j] = r_jv[k * NJ + j];
      po[125 + j] = lact[k * NJ + j];
    }
    // privileged: anchor pos 3, anchor ori 6, body pos 42, body ori 84, velocimeter 3, gyro 3,
    // q − q0 29, q̇ 29, last action 29
    V apos_b = qapply_inv(a_quat, vsub(vload(fp3 + 3 * anchor), a_pos));
    pr[58] = (float)apos_b.x; pr[59] = (float)apos_b.y; pr[60] = (float)apos_b.z;
    for (int c = 0; c < 6; ++c) pr[61 + c] = ori6[c];
    for (int i = 0; i < NT; ++i) {
      int b = (int)trk[i];
      V rel = qapply_inv(a_quat, vsub(vload(rp3 + 3 * b), a_pos));
      pr[67 + 3 * i] = (float)rel.x; pr[68 + 3 * i] = (float)rel.y; pr[69 + 3 * i] = (float)rel.z;
      double Ri[9];
      qmatrix(qload(rq4 + 4 * b), Ri);
      rel_6d(Ra, Ri, pr + 109 + 6 * i);
    }
    for (int c = 0; c < 3; ++c) {
      pr[193 + c] = r_vb[k * 3 + c];
      pr[196 + c] = r_wb[k * 3 + c];
    }
    for (int j = 0; j < NJ; ++j) {
      pr[199 + j] = r_jp[k * NJ + j] - dq0[j];
      pr[228 + j] = r_jv[k * NJ + j];
      pr[257 + j] = lact[k * NJ + j];
    }
  }
  return {pol, priv};
}

}  // namespace rdenv

TORCH_LIBRARY(robodreamer_env, m) {
  m.def("read_robot(int[] fns, int model, int data, int[] bufs, Tensor qpos, Tensor qvel, Tensor imu_offset) "
        "-> Tensor[]", &rdenv::read_robot);
  m.def("score(Tensor[] robot, Tensor[] ref, Tensor ref_clip, Tensor ref_frame, Tensor ref_starts, "
        "Tensor ref_lengths, Tensor action, Tensor last_action, Tensor soft_limits, "
        "Tensor contacts, Tensor reward_params, Tensor term_params, Tensor tracked, Tensor ee, int anchor) "
        "-> Tensor[]", &rdenv::score);
  m.def("observe(Tensor[] robot, Tensor[] ref, Tensor ref_clip, Tensor ref_frame, Tensor ref_starts, "
        "Tensor ref_lengths, Tensor last_action, Tensor default_joint_pos, "
        "Tensor encoder_bias, Tensor tracked, int anchor) -> Tensor[]", &rdenv::observe);
}
