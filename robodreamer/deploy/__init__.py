"""Deployment: export (ONNX / TorchScript), robot interfaces (simulated G1, Unitree bridge stub), 50 Hz runner.

    from robodreamer.deploy import export_policy, MujocoRobot, Runner, run_policy
    export_policy("runs/main/student_masked/student.pt", "student.onnx")      # + student.onnx.json
    report = run_policy("student.onnx", mode="chunk:3", seconds=10, latency_ms=30, dropout=0.1)

See ``docs/deployment.md``.
"""

from robodreamer.deploy.export import export_policy, read_metadata
from robodreamer.deploy.interfaces import MujocoRobot, ReplayRobot, RobotInterface, RobotState, UnitreeBridge
from robodreamer.deploy.runner import Runner, format_report, load_backend, parse_mode, run_policy

__all__ = [
    "export_policy",
    "read_metadata",
    "MujocoRobot",
    "ReplayRobot",
    "RobotInterface",
    "RobotState",
    "UnitreeBridge",
    "Runner",
    "format_report",
    "load_backend",
    "parse_mode",
    "run_policy",
]
