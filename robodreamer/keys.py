"""Every TensorDict key the library reads or writes, in one place.

Shapes use N for the env batch (any number of leading dims in practice), h for the
history length, D_pol = 154, D_priv = 286, A = 29.
"""

# --- environment outputs (G1TrackingEnv)
POLICY_OBS = "policy"  # (N, 154) actor observation, no state estimation (docs/task_spec.md §3)
PRIVILEGED_OBS = "privileged"  # (N, 286) critic / teacher observation, never noisy
TEACHER_OBS = "teacher_obs"  # (N, 440) clean policy obs ++ privileged obs: one teacher token
REWARD = "reward"  # (N, 1) sum of weighted terms, scaled by dt
REWARD_TERMS = (
    "reward_terms"  # (N, 9) unweighted reward terms, columns envs.REWARD_TERM_NAMES (named by reward_term_columns)
)
METRICS = (
    "metrics"  # (N, 12) per-step tracking errors (SI units) and flags, columns envs.ENV_METRICS (envs.metric_columns)
)
DONE, TERMINATED, TRUNCATED = "done", "terminated", "truncated"  # (N, 1) bool
ACTION = "action"  # (N, 29) raw policy action (before scale / offset)

# --- transforms (robodreamer.envs.transforms)
POLICY_WINDOW = "policy_window"  # (N, h, 154) last h policy observations, oldest first
POLICY_WINDOW_VALID = "policy_window_valid"  # (N, h) bool, False for slots before the episode start
POLICY_WINDOW_MASK = "policy_window_mask"  # (N, h) bool, True where the slot is replaced by [M]
TEACHER_WINDOW = "teacher_window"  # (N, h, 440)
TEACHER_WINDOW_VALID = "teacher_window_valid"  # (N, h) bool
CLEAN_WINDOW = "clean_window"  # (N, h, 440) clean teacher tokens over the STUDENT's history: consistency target
CLEAN_WINDOW_VALID = "clean_window_valid"  # (N, h) bool
TEACHER_WINDOW_MASK = "teacher_window_mask"  # (N, h) bool, evaluation-time masking of the teacher window

# --- policy / objectives
LOC, SCALE = "loc", "scale"  # (N, 29) Gaussian parameters of the last window position
ACTION_LOG_PROB = "action_log_prob"  # (N,) summed over action dims
ACTION_SEQUENCE = "action_sequence"  # (N, h, 29) per-position action means
PRED_NEXT_OBS = "pred_next_obs"  # (N, h, 154) observation head Psi, per position
STATE_VALUE = "state_value"  # (N, 1) critic output
TEACHER_ACTION = "teacher_action"  # (N, 29) frozen teacher's deterministic action (DAgger label)
TEACHER_ACTION_WINDOW = "teacher_action_window"  # (N, h, 29) the teacher's labels for the policy-window slots
TEACHER_ACTION_WINDOW_VALID = "teacher_action_window_valid"  # (N, h) bool
BETA_MASK = "beta_mask"  # (N, 1) bool, True where the teacher's action was executed
