"""RoboDreamer: masked-history temporal policies for humanoid motion tracking (TorchRL + MuJoCo)."""

__version__ = "0.1.0"
