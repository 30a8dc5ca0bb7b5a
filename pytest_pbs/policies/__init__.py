"""Policy interface (and, later, adapters that wrap LeRobot or remote policies)."""

from pytest_pbs.policies.base import Observation, Policy

__all__ = ["Observation", "Policy"]
