"""MDP terms of the G1 tracking task, one pure function per term.

- ``observations``: policy (154) and privileged (286) observation terms.
- ``rewards``: tracking rewards and penalties (+ :class:`RewardConfig`).
- ``terminations``: anchor height / orientation and end-effector height failures.
- ``metrics``: E_mpkpe, E_mpjpe, E_vel, E_yaw-vel and friends.
- ``events``: reset noise, domain randomisation, pushes, actuation delay.
- ``sampling``: adaptive start-frame sampling.
- ``state``: the robot / reference state containers these terms read.
"""
