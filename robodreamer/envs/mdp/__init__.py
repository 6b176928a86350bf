"""MDP terms of the G1 tracking task, one pure function per term.

- ``observations``: policy (154) and privileged (286) observation terms.
- ``rewards``: tracking rewards and penalties (+ :class:`RewardConfig`).
- ``terminations``: anchor height / orientation and end-effector height failures.
- ``metrics``: E_mpkpe, E_mpjpe, E_vel, E_yaw-vel and friends.
- ``events``: reset noise, domain randomisation, pushes, actuation delay.
- ``sampling``: adaptive start-frame sampling.
- ``state``: the robot / reference state containers these terms read.

These functions define the task. On the CPU the env computes the kinematics, observation,
reward, termination and metric terms through the fused kernel of ``robodreamer.envs.fused``
by default (``G1TrackingConfig.fused_terms``), which tests hold to these functions' values.
"""
