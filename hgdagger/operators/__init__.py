"""Who takes over from the policy: the browser operator's IK teleoperation, or a simulated operator."""

from hgdagger.operators.scripted import GatingConfig, ScriptedOperator
from hgdagger.operators.teleop import TeleopOperator

__all__ = ["GatingConfig", "ScriptedOperator", "TeleopOperator"]
